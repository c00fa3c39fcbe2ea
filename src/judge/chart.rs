//! PNG charts (run time against error, speedup against ranks), drawn with plotters and the
//! DejaVu Sans Mono font shipped in `assets/fonts` (so no system font is needed).

use crate::store::write_atomic;
use plotters::prelude::*;
use std::path::Path;
use std::sync::Once;

/// How a series is drawn.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Mark {
    /// Lines between points.
    Line,
    /// Points alone.
    Points,
    /// Lines and points.
    LinePoints,
    /// A dashed reference line (as "ideal").
    Dashed,
}

/// One named series of points.
#[derive(Clone, Debug)]
pub struct Series {
    /// Its name in the legend.
    pub name: String,
    /// (x, y) points; non-finite ones are not drawn.
    pub points: Vec<(f64, f64)>,
    /// How it is drawn.
    pub mark: Mark,
}

/// A chart that could not be drawn or written.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ChartError {
    /// Drawing failed (the detail names the chart).
    #[error("{detail}")]
    Draw {
        /// What failed.
        detail: String,
    },
    /// The chart could not be written.
    #[error("{}: {source}", file.display())]
    Io {
        /// The file.
        file: std::path::PathBuf,
        /// What failed.
        source: std::io::Error,
    },
}

/// A line chart written as PNG.
#[derive(Clone, Debug)]
pub struct Chart {
    /// Title and axis labels.
    pub title: String,
    /// See `title`.
    pub x_label: String,
    /// See `title`.
    pub y_label: String,
    /// A logarithmic x axis.
    pub log_x: bool,
    /// The series drawn.
    pub series: Vec<Series>,
    /// Size in pixels.
    pub size: (u32, u32),
}

impl Chart {
    /// An empty chart of 900 by 600 pixels.
    pub fn new(title: &str, x_label: &str, y_label: &str) -> Chart {
        Chart { title: title.into(), x_label: x_label.into(), y_label: y_label.into(), log_x: false, series: Vec::new(), size: (900, 600) }
    }

    /// Adds a series.
    pub fn add(&mut self, name: &str, points: Vec<(f64, f64)>, mark: Mark) -> &mut Chart {
        self.series.push(Series { name: name.into(), points, mark });
        self
    }

    /// Draws the chart as PNG bytes.
    pub(crate) fn to_png(&self) -> Result<Vec<u8>, String> {
        static FONT: Once = Once::new();
        FONT.call_once(|| {
            // The bytes are a valid font (a test draws a chart); a failure here would only
            // leave labels undrawn.
            let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, include_bytes!("../../assets/fonts/DejaVuSansMono.ttf"));
        });
        let (w, h) = self.size;
        let mut rgb = vec![255u8; (w * h * 3) as usize];
        self.draw(&mut rgb).map_err(|e| format!("drawing chart {:?}: {e}", self.title))?;
        let img = image::RgbImage::from_raw(w, h, rgb).ok_or("chart buffer size")?;
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Png).map_err(|e| e.to_string())?;
        Ok(out.into_inner())
    }

    /// Draws the chart and writes it to `path` as PNG, atomically.
    pub fn write(&self, path: &Path) -> Result<(), ChartError> {
        let png = self.to_png().map_err(|detail| ChartError::Draw { detail })?;
        write_atomic(path, &png).map_err(|source| ChartError::Io { file: path.to_path_buf(), source })
    }

    fn draw(&self, rgb: &mut [u8]) -> Result<(), Box<dyn std::error::Error>> {
        let root = BitMapBackend::with_buffer(rgb, self.size).into_drawing_area();
        root.fill(&WHITE)?;
        let finite = |p: &&(f64, f64)| p.0.is_finite() && p.1.is_finite() && (!self.log_x || p.0 > 0.0);
        let all: Vec<(f64, f64)> = self.series.iter().flat_map(|s| s.points.iter().filter(finite).copied()).collect();
        let (mut x0, mut x1, mut y0, mut y1) = all.iter().fold((f64::MAX, f64::MIN, f64::MAX, f64::MIN), |(a, b, c, d), &(x, y)| (a.min(x), b.max(x), c.min(y), d.max(y)));
        if all.is_empty() {
            (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
        }
        let pad = |lo: f64, hi: f64| {
            let d = if hi > lo { (hi - lo) * 0.05 } else { lo.abs().max(1.0) * 0.05 };
            (lo - d, hi + d)
        };
        let (y0, y1) = pad(y0, y1);
        let mut builder = ChartBuilder::on(&root);
        builder.caption(&self.title, ("sans-serif", 22)).margin(14).x_label_area_size(44).y_label_area_size(64);
        let colours = [RGBColor(31, 119, 180), RGBColor(214, 39, 40), RGBColor(44, 160, 44), RGBColor(148, 103, 189), RGBColor(255, 127, 14), RGBColor(23, 190, 207), RGBColor(140, 86, 75), RGBColor(227, 119, 194), RGBColor(127, 127, 127), RGBColor(188, 189, 34), RGBColor(0, 0, 0), RGBColor(120, 60, 0), RGBColor(0, 70, 140), RGBColor(160, 0, 100), RGBColor(0, 120, 90)];
        macro_rules! body {
            ($chart:expr) => {{
                let mut chart = $chart;
                chart.configure_mesh().x_desc(&self.x_label).y_desc(&self.y_label).label_style(("sans-serif", 14)).draw()?;
                for (i, s) in self.series.iter().enumerate() {
                    let c = colours[i % colours.len()];
                    let pts: Vec<(f64, f64)> = s.points.iter().filter(finite).copied().collect();
                    let style = ShapeStyle { color: c.to_rgba(), filled: true, stroke_width: 2 };
                    let anno = match s.mark {
                        Mark::Points => chart.draw_series(pts.iter().map(|&p| Circle::new(p, 4, style)))?,
                        Mark::Line => chart.draw_series(LineSeries::new(pts.clone(), style))?,
                        Mark::Dashed => chart.draw_series(DashedLineSeries::new(pts.clone(), 8, 6, ShapeStyle { color: c.to_rgba(), filled: false, stroke_width: 1 }))?,
                        Mark::LinePoints => {
                            chart.draw_series(pts.iter().map(|&p| Circle::new(p, 4, style)))?;
                            chart.draw_series(LineSeries::new(pts.clone(), style))?
                        }
                    };
                    anno.label(&s.name).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
                }
                chart.configure_series_labels().position(SeriesLabelPosition::UpperLeft).label_font(("sans-serif", 14)).background_style(WHITE.mix(0.85)).border_style(BLACK).draw()?;
            }};
        }
        if self.log_x {
            body!(builder.build_cartesian_2d((x0 * 0.9..x1 * 1.1).log_scale(), y0..y1)?);
        } else {
            let (x0, x1) = pad(x0, x1);
            body!(builder.build_cartesian_2d(x0..x1, y0..y1)?);
        }
        root.present()?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_a_png_with_labels() {
        let mut c = Chart::new("speedup", "ranks", "speedup");
        c.add("ideal", vec![(1.0, 1.0), (128.0, 128.0)], Mark::Dashed).add("median", vec![(8.0, 7.5), (128.0, 100.0)], Mark::LinePoints);
        let png = c.to_png().unwrap();
        let img = image::load_from_memory(&png).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (900, 600));
        // Text and lines are drawn: plenty of non-white pixels, and some dark ones (labels).
        let dark = img.pixels().filter(|p| p.0.iter().all(|&v| v < 80)).count();
        assert!(dark > 500, "{dark} dark pixels");
        let mut log = Chart::new("pareto", "seconds", "PSNR (dB)");
        log.log_x = true;
        log.add("a", vec![(0.01, 20.0), (1.0, 40.0), (f64::NAN, 3.0)], Mark::Points);
        assert!(log.to_png().is_ok());
    }
}
