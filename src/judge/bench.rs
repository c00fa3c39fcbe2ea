//! The LOD-quality benchmark: run time against error (`fvtool bench`).
//!
//! For each dataset and view it renders the reference once, then every variant over its knob,
//! and measures each image against the reference (RMSE, PSNR, SSIM, mean FLIP) with its cost
//! (median time of `runs`, bytes read, bricks and blocks). Variants:
//! - streamed from a `.fv` file over `--lod-pixels`: interpolated and nearest direction
//!   lookup, view-refined attenuation (orthographic views), the paper's geometric-mean filter
//!   against the energy-preserving one, 16-bit against 8-bit attenuation, and denser stored
//!   direction sets (98, 218, 386 directions, interpolated; `Config::direction_orders`);
//! - the kernel width (level 0, interpolated);
//! - in memory: the oracle (attenuation marched along the true direction), the sorted
//!   alpha-blended splatter, FreeVoxel at level 0 without quantisation;
//! - the reference itself at coarser steps.
//!
//! It also splits the error of the default image into its sources (DESIGN 2), each as the PSNR
//! between two images that differ by that source alone:
//! - reconstruction: reference against the oracle (the splat kernel and pre-classification);
//! - angular: the oracle against stored 26-direction attenuation, in memory;
//! - quantisation: in memory against the file's level 0 (8 and 16 bits);
//! - level of detail: the file's level 0 against each `--lod-pixels`.

use crate::judge::chart::{Chart, Mark};
use crate::model::attenuation::FreeVoxels;
use crate::model::directions::{Lookup, Set};
use crate::model::tf::CompiledTf;
use crate::model::volume::Volume;
use crate::render::camera::{bounds, Camera, Projection};
use crate::render::light::{Light, Lighting};
use crate::render::lod::LodOptions;
use crate::render::stream::{render_stream, CachedFile, StreamOptions, StreamStats};
use crate::render::{render, Attenuation, DEFAULT_KERNEL_SIGMA, SplatOptions};
use crate::store::format::{Filter, Quant};
use crate::store::pack::{pack, PackOptions};
use crate::store::reader::FvFile;
use super::{baseline, metrics, reference};
use glam::DVec3;
use std::fmt::Write as _;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

/// A volume with its transfer function (resolved and compiled).
pub struct Dataset {
    /// Its name in the tables.
    pub name: String,
    /// The volume.
    pub volume: Volume,
    /// Its transfer function.
    pub tf: CompiledTf,
}

/// Where a benchmark view's camera is.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ViewKind {
    /// The orbit camera (degrees).
    #[allow(missing_docs, reason = "the variant's doc says what its fields are")]
    Orbit { azimuth: f64, elevation: f64, perspective: bool },
    /// Perspective, the eye inside the volume a quarter of the way from the centre to the +x
    /// face, looking back through the centre.
    EyeInside,
}

/// A benchmark view.
#[derive(Clone, Debug)]
pub struct View {
    /// Its name in the tables.
    pub name: String,
    /// Its camera.
    pub kind: ViewKind,
    /// A directional light off the lattice (shadows), or emission only.
    pub lit: bool,
}

impl View {
    fn orbit(name: &str, azimuth: f64, elevation: f64, perspective: bool) -> View {
        View { name: name.into(), kind: ViewKind::Orbit { azimuth, elevation, perspective }, lit: false }
    }

    /// The view's lights.
    pub fn lighting(&self) -> Lighting {
        if self.lit {
            Lighting { lights: vec![Light::from_angles(40.0, -30.0, [1.0, 0.95, 0.9])], ambient: 0.25 }
        } else {
            Lighting::default()
        }
    }

    /// The view's camera for `vol`, `size` pixels square.
    pub fn camera(&self, vol: &Volume, size: usize) -> Camera {
        match self.kind {
            ViewKind::Orbit { azimuth, elevation, perspective } => Camera::orbit(&vol.info, azimuth, elevation, 1.0, perspective.then_some(30.0), size, size),
            ViewKind::EyeInside => {
                let (centre, _) = bounds(&vol.info);
                let half_x = vol.info.dims[0] as f64 * vol.info.spacing[0] / 2.0;
                let eye = centre + DVec3::new(0.25 * half_x, 0.0, 0.0);
                Camera::look_at(eye, centre, DVec3::Y, Projection::Perspective { fov_y: 60f64.to_radians() }, size, size).expect("a valid camera")
            }
        }
    }
}

/// Along a lattice direction; 10, 22.5 and 35 degrees off it (azimuth, about +y: 35 is 10 from
/// the face diagonal), orthographic and perspective; the eye inside; lit by a light off the
/// lattice (shadows), seen from off the lattice.
pub fn standard_views() -> Vec<View> {
    let mut lit = View::orbit("lit-22.5", 22.5, 0.0, false);
    lit.lit = true;
    vec![
        View::orbit("lattice", 0.0, 0.0, false),
        View::orbit("off-10", 10.0, 0.0, false),
        View::orbit("off-22.5", 22.5, 0.0, false),
        View::orbit("off-35", 35.0, 0.0, false),
        View::orbit("persp-10", 10.0, 0.0, true),
        View::orbit("persp-22.5", 22.5, 0.0, true),
        View::orbit("persp-35", 35.0, 0.0, true),
        View { name: "eye-inside".into(), kind: ViewKind::EyeInside, lit: false },
        lit,
    ]
}

/// What the benchmark measures.
#[derive(Clone, Debug)]
pub struct Config {
    /// Image size (square).
    pub size: usize,
    /// The knobs' values: `--lod-pixels`, kernel widths, reference steps.
    pub lod_pixels: Vec<f64>,
    /// See `lod_pixels`.
    pub kernels: Vec<f64>,
    /// See `lod_pixels`.
    pub reference_steps: Vec<f64>,
    /// Timing repetitions (the median is kept).
    pub runs: usize,
    /// Denser stored direction sets to pack and render with the interpolated lookup (orders
    /// 2 to 4: 98, 218, 386 directions).
    pub direction_orders: Vec<usize>,
    /// Where the packed variants go (removed by the caller).
    pub work_dir: PathBuf,
}

impl Config {
    /// The full benchmark.
    pub fn full(work_dir: PathBuf) -> Config {
        Config { size: 320, lod_pixels: vec![0.0, 1.0, 2.0, 4.0, 8.0], kernels: vec![0.8, 1.0], reference_steps: vec![0.5, 1.0], runs: 2, direction_orders: vec![2, 3, 4], work_dir }
    }

    /// The quick benchmark, for CI.
    pub fn quick(work_dir: PathBuf) -> Config {
        Config { size: 128, lod_pixels: vec![0.0, 2.0, 4.0], kernels: vec![0.8], reference_steps: vec![1.0], runs: 1, direction_orders: vec![2], work_dir }
    }
}

/// One rendered image against the reference.
#[derive(Clone, Debug, serde::Serialize)]
#[allow(missing_docs, reason = "CSV columns, named as in the header of their file")]
pub struct Row {
    pub dataset: String,
    pub view: String,
    pub variant: String,
    /// The knob this row varies (`lod_pixels`, `kernel_sigma`, `step`, or `-`).
    pub knob: String,
    pub value: f64,
    pub seconds: f64,
    pub bytes_read: u64,
    pub bricks: u64,
    pub blocks: u64,
    pub rmse: f64,
    pub psnr: f64,
    pub ssim: f64,
    pub flip: f64,
}

/// The error of the default image split into its sources (PSNR in dB between two images that
/// differ by one source; higher is smaller).
#[derive(Clone, Debug, serde::Serialize)]
#[allow(missing_docs, reason = "CSV columns, named as in the header of their file")]
pub struct Sources {
    pub dataset: String,
    pub view: String,
    /// Reference against the default (refined) image at level 0, and against the stored
    /// directions' (interpolated).
    pub total: f64,
    pub total_interpolate: f64,
    pub reconstruction: f64,
    /// The oracle against stored directions (in memory), and against refined attenuation
    /// (from the file, level 0).
    pub angular: f64,
    pub angular_refined: f64,
    pub quantisation_u8: f64,
    pub quantisation_u16: f64,
    /// (lod_pixels, PSNR against level 0) for each knob above 0, of the default (refined).
    pub lod: Vec<(f64, f64)>,
}

/// What a packed variant costs.
#[derive(Clone, Debug, serde::Serialize)]
#[allow(missing_docs, reason = "CSV columns, named as in the header of their file")]
pub struct PackRow {
    pub dataset: String,
    pub variant: String,
    pub file_bytes: u64,
    pub bytes_per_voxel: f64,
    pub seconds: f64,
}

/// Everything a run measured.
#[derive(Clone, Debug, Default)]
pub struct Results {
    /// One row per image.
    pub rows: Vec<Row>,
    /// The error split into its sources, per dataset and view.
    pub sources: Vec<Sources>,
    /// What each packed variant costs.
    pub packs: Vec<PackRow>,
    /// The views, in order.
    pub views: Vec<String>,
}

/// The variant (and packed file) of a denser stored direction set.
pub(crate) fn dense_name(set: Set) -> String {
    format!("interpolate {}", set.count())
}

/// The packed variants: (name, filter, quantisation).
const PACKS: [(&str, Filter, Quant); 3] = [("energy-u8", Filter::EnergyPreserving, Quant::U8), ("geometric-u8", Filter::Geometric, Quant::U8), ("energy-u16", Filter::EnergyPreserving, Quant::U16)];

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Runs `f` `runs` times; returns its last result and the median time.
fn timed<T>(runs: usize, mut f: impl FnMut() -> Result<T, String>) -> Result<(T, f64), String> {
    let mut times = Vec::new();
    let mut last = None;
    for _ in 0..runs.max(1) {
        let t = Instant::now();
        last = Some(f()?);
        times.push(t.elapsed().as_secs_f64());
    }
    Ok((last.unwrap(), median(times)))
}

/// Renders a packed file with a fresh cache (the page cache may be warm).
fn stream(file: &Arc<FvFile>, cam: &Camera, splat: &SplatOptions, lod_pixels: f64) -> Result<(Vec<f32>, StreamStats), String> {
    let cache = CachedFile::new(file.clone(), 4 << 30);
    let opts = StreamOptions { splat: splat.clone(), lod: LodOptions { lod_pixels, ..LodOptions::default() }, ..StreamOptions::default() };
    let (film, mut st) = render_stream(&cache, cam, &opts).map_err(|e| e.to_string())?;
    st.cache = cache.stats();
    Ok((film.to_rgb(), st))
}

/// Why the benchmark did not complete.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum BenchError {
    /// A pack, render or measurement failed (the message names the dataset and step).
    #[error("{0}")]
    Run(String),
    /// Earlier results (`fvtool bench --replot`) that do not parse.
    #[error("{0}")]
    Csv(String),
}

/// Runs the benchmark. `progress(message)` is called before each step.
/// Runs the benchmark: every dataset, view, knob and variant, timed and measured against the
/// reference.
pub fn run(datasets: &[Dataset], views: &[View], cfg: &Config, progress: &dyn Fn(&str)) -> Result<Results, BenchError> {
    run_all(datasets, views, cfg, progress).map_err(BenchError::Run)
}

fn run_all(datasets: &[Dataset], views: &[View], cfg: &Config, progress: &dyn Fn(&str)) -> Result<Results, String> {
    let mut out = Results { views: views.iter().map(|v| v.name.clone()).collect(), ..Results::default() };
    std::fs::create_dir_all(&cfg.work_dir).map_err(|e| format!("{}: {e}", cfg.work_dir.display()))?;
    let (w, h) = (cfg.size, cfg.size);
    for ds in datasets {
        let vol = &ds.volume;
        progress(&format!("{}: packing {} variants", ds.name, PACKS.len() + cfg.direction_orders.len()));
        let mut files = Vec::new();
        let dense: Vec<(String, Set)> = cfg
            .direction_orders
            .iter()
            .map(|&m| Set::of_order(m).map(|set| (dense_name(set), set)).ok_or_else(|| format!("direction order {m}: must be 1 to 4")))
            .collect::<Result<_, _>>()?;
        let packs = PACKS.iter().map(|&(name, filter, quant)| (name.to_string(), filter, quant, Set::PAPER)).chain(dense.iter().map(|(name, set)| (name.clone(), Filter::EnergyPreserving, Quant::U8, *set)));
        for (name, filter, quant, directions) in packs {
            let path = cfg.work_dir.join(format!("{}-{}.fv", ds.name, name.replace(' ', "-")));
            let opts = PackOptions { filter, quant, directions, ..PackOptions::default() };
            let report = pack(&mut vol.slabs(), &ds.tf, &path, &opts, &|_, _| {}).map_err(|e| format!("{}: {e}", ds.name))?;
            out.packs.push(PackRow {
                dataset: ds.name.clone(),
                variant: name,
                file_bytes: report.file_bytes,
                bytes_per_voxel: report.file_bytes as f64 / report.voxels as f64,
                seconds: report.seconds,
            });
            files.push(Arc::new(FvFile::open(&path).map_err(|e| e.to_string())?));
        }
        progress(&format!("{}: attenuation in memory", ds.name));
        let fv = FreeVoxels::build(vol, &ds.tf, &|_, _| {}).map_err(|e| e.to_string())?;
        for view in views {
            progress(&format!("{}: {} (reference)", ds.name, view.name));
            let lighting = view.lighting();
            let with = |attenuation| SplatOptions { attenuation, lighting: lighting.clone(), ..SplatOptions::default() };
            let lattice = |l| with(Attenuation::Lattice(l));
            let cam = view.camera(vol, cfg.size);
            // With the eye inside, blocks near the eye cover much of the image and one splatted
            // frame costs many ordinary ones: level 0 only, one run, no knob sweeps.
            let inside = view.kind == ViewKind::EyeInside;
            let reference = reference::render(vol, &ds.tf, &cam, &reference::ReferenceOptions { lighting: lighting.clone(), ..reference::ReferenceOptions::default() });
            let mut push = |variant: &str, knob: &str, value: f64, img: &[f32], seconds: f64, st: Option<&StreamStats>| {
                let m = metrics::compare(&reference, img, w, h);
                out.rows.push(Row {
                    dataset: ds.name.clone(),
                    view: view.name.clone(),
                    variant: variant.into(),
                    knob: knob.into(),
                    value,
                    seconds,
                    bytes_read: st.map_or(0, |s| s.cache.bytes_read),
                    bricks: st.map_or(0, |s| s.bricks_rendered),
                    blocks: st.map_or(0, |s| s.blocks_splatted),
                    rmse: m.rmse,
                    psnr: m.psnr,
                    ssim: m.ssim,
                    flip: m.flip,
                });
            };
            progress(&format!("{}: {} (variants)", ds.name, view.name));
            // In memory: the oracle, blend, and stored attenuation without quantisation.
            // (Diagnostics: one run each, their time is not the point.)
            let oracle_opts = with(Attenuation::Oracle);
            let (oracle, t) = timed(1, || render(&fv, &cam, &oracle_opts, None).map(|f| f.to_rgb()).map_err(|e| e.to_string()))?;
            push("oracle (memory)", "-", 0.0, &oracle, t, None);
            let (memory, t) = timed(1, || render(&fv, &cam, &lattice(Lookup::Interpolate), None).map(|f| f.to_rgb()).map_err(|e| e.to_string()))?;
            push("interpolate (memory)", "-", 0.0, &memory, t, None);
            let (blend, t) = timed(1, || baseline::render_blend(&fv, &cam, &lattice(Lookup::Interpolate)).map_err(|e| e.to_string()))?;
            push("blend (memory)", "-", 0.0, &blend, t, None);
            for &step in if inside { &[][..] } else { &cfg.reference_steps[..] } {
                let opts = reference::ReferenceOptions { step, lighting: lighting.clone() };
                let (img, t) = timed(1, || Ok(reference::render(vol, &ds.tf, &cam, &opts)))?;
                push("reference", "step", step, &img, t, None);
            }
            // Streamed from the file, over the level-of-detail knob.
            let (mut level0, mut interp0, mut u16_level0) = (None, None, None);
            let mut lod_images = Vec::new();
            let mut variants: Vec<(&str, usize, SplatOptions)> = vec![
                ("refined", 0, with(Attenuation::Refined)),
                ("interpolate", 0, lattice(Lookup::Interpolate)),
                ("nearest", 0, lattice(Lookup::Nearest)),
                ("geometric filter", 1, lattice(Lookup::Interpolate)),
                ("u16", 2, lattice(Lookup::Interpolate)),
            ];
            for (k, (name, _)) in dense.iter().enumerate() {
                variants.push((name, PACKS.len() + k, lattice(Lookup::Interpolate)));
            }
            let (lods, runs): (&[f64], usize) = if inside { (&[0.0], 1) } else { (&cfg.lod_pixels, cfg.runs) };
            for (name, file, splat) in &variants {
                for &lp in lods {
                    let ((img, st), t) = timed(runs, || stream(&files[*file], &cam, splat, lp))?;
                    push(name, "lod_pixels", lp, &img, t, Some(&st));
                    match (*name, lp == 0.0) {
                        ("refined", true) => level0 = Some(img),
                        ("refined", false) => lod_images.push((lp, img)),
                        ("interpolate", true) => interp0 = Some(img),
                        ("u16", true) => u16_level0 = Some(img),
                        _ => {}
                    }
                }
            }
            for &k in if inside { &[][..] } else { &cfg.kernels[..] } {
                let splat = SplatOptions { kernel_sigma: k, ..with(Attenuation::Refined) };
                let ((img, st), t) = timed(cfg.runs, || stream(&files[0], &cam, &splat, 0.0))?;
                push("refined", "kernel_sigma", k, &img, t, Some(&st));
            }
            let (Some(level0), Some(interp0)) = (level0, interp0) else { return Err("the level-of-detail knobs must include 0".into()) };
            let p = |a: &[f32], b: &[f32]| metrics::psnr(a, b);
            out.sources.push(Sources {
                dataset: ds.name.clone(),
                view: view.name.clone(),
                total: p(&reference, &level0),
                total_interpolate: p(&reference, &interp0),
                reconstruction: p(&reference, &oracle),
                angular: p(&oracle, &memory),
                angular_refined: p(&oracle, &level0),
                quantisation_u8: p(&memory, &interp0),
                quantisation_u16: u16_level0.as_ref().map_or(f64::NAN, |u| p(&memory, u)),
                lod: lod_images.iter().map(|(lp, img)| (*lp, p(&level0, img))).collect(),
            });
        }
    }
    Ok(out)
}

fn num(v: f64) -> String {
    if v.is_finite() {
        format!("{v:.2}")
    } else if v > 0.0 {
        "inf".into()
    } else {
        "nan".into()
    }
}

impl Results {
    /// `results.csv`.
    pub fn csv(&self) -> String {
        let mut s = String::from("dataset,view,variant,knob,value,seconds,bytes_read,bricks,blocks,rmse,psnr,ssim,flip\n");
        for r in &self.rows {
            let _ = writeln!(
                s,
                "{},{},{},{},{},{:.5},{},{},{},{:.6},{:.3},{:.5},{:.5}",
                r.dataset, r.view, r.variant, r.knob, r.value, r.seconds, r.bytes_read, r.bricks, r.blocks, r.rmse, r.psnr, r.ssim, r.flip
            );
        }
        s
    }

    /// `sources.csv`.
    pub fn sources_csv(&self) -> String {
        let mut s = String::from("dataset,view,total,total_interpolate,reconstruction,angular,angular_refined,quantisation_u8,quantisation_u16,lod_pixels,lod\n");
        for r in &self.sources {
            let lod = |i: usize| r.lod.get(i).map_or(("-".to_string(), "-".to_string()), |(k, v)| (k.to_string(), format!("{v:.3}")));
            for i in 0..r.lod.len().max(1) {
                let (k, v) = lod(i);
                let _ = writeln!(
                    s,
                    "{},{},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{k},{v}",
                    r.dataset, r.view, r.total, r.total_interpolate, r.reconstruction, r.angular, r.angular_refined, r.quantisation_u8, r.quantisation_u16
                );
            }
        }
        s
    }

    /// The rows and error sources back from [`Results::csv`] and [`Results::sources_csv`] (no
    /// packs or views: what the charts need), to chart a run again from its files. An error
    /// names the file's line and what is wrong with it.
    pub fn from_csv(results: &str, sources: &str) -> Result<Results, BenchError> {
        Self::parse_csv(results, sources).map_err(BenchError::Csv)
    }

    fn parse_csv(results: &str, sources: &str) -> Result<Results, String> {
        fn fields<'a>(line: &'a str, n: usize, what: &str, at: usize) -> Result<Vec<&'a str>, String> {
            let f: Vec<&str> = line.split(',').collect();
            if f.len() != n {
                return Err(format!("{what} line {at}: {} fields, expected {n}", f.len()));
            }
            Ok(f)
        }
        fn num<T: std::str::FromStr>(v: &str, what: &str, at: usize, col: &str) -> Result<T, String> {
            v.parse().map_err(|_| format!("{what} line {at}: {col} {v:?} is not a number"))
        }
        let mut lines = results.lines().enumerate();
        let head = "dataset,view,variant,knob,value,seconds,bytes_read,bricks,blocks,rmse,psnr,ssim,flip";
        if lines.next().map(|l| l.1) != Some(head) {
            return Err(format!("results.csv: the first line is not {head:?}"));
        }
        let mut rows = Vec::new();
        for (i, line) in lines.filter(|l| !l.1.is_empty()) {
            let (at, w) = (i + 1, "results.csv");
            let f = fields(line, 13, w, at)?;
            rows.push(Row {
                dataset: f[0].into(),
                view: f[1].into(),
                variant: f[2].into(),
                knob: f[3].into(),
                value: num(f[4], w, at, "value")?,
                seconds: num(f[5], w, at, "seconds")?,
                bytes_read: num(f[6], w, at, "bytes_read")?,
                bricks: num(f[7], w, at, "bricks")?,
                blocks: num(f[8], w, at, "blocks")?,
                rmse: num(f[9], w, at, "rmse")?,
                psnr: num(f[10], w, at, "psnr")?,
                ssim: num(f[11], w, at, "ssim")?,
                flip: num(f[12], w, at, "flip")?,
            });
        }
        let mut lines = sources.lines().enumerate();
        let head = "dataset,view,total,total_interpolate,reconstruction,angular,angular_refined,quantisation_u8,quantisation_u16,lod_pixels,lod";
        if lines.next().map(|l| l.1) != Some(head) {
            return Err(format!("sources.csv: the first line is not {head:?}"));
        }
        let mut out: Vec<Sources> = Vec::new();
        for (i, line) in lines.filter(|l| !l.1.is_empty()) {
            let (at, w) = (i + 1, "sources.csv");
            let f = fields(line, 11, w, at)?;
            let lod = if f[9] == "-" { None } else { Some((num(f[9], w, at, "lod_pixels")?, num(f[10], w, at, "lod")?)) };
            // A view's sources take a line per level-of-detail knob, one after the other.
            if let Some(last) = out.last_mut().filter(|s| s.dataset == f[0] && s.view == f[1]) {
                last.lod.extend(lod);
                continue;
            }
            let col = |k: usize, name: &str| num::<f64>(f[k], w, at, name);
            out.push(Sources {
                dataset: f[0].into(),
                view: f[1].into(),
                total: col(2, "total")?,
                total_interpolate: col(3, "total_interpolate")?,
                reconstruction: col(4, "reconstruction")?,
                angular: col(5, "angular")?,
                angular_refined: col(6, "angular_refined")?,
                quantisation_u8: col(7, "quantisation_u8")?,
                quantisation_u16: col(8, "quantisation_u16")?,
                lod: lod.into_iter().collect(),
            });
        }
        Ok(Results { rows, sources: out, packs: Vec::new(), views: Vec::new() })
    }

    fn datasets(&self) -> Vec<String> {
        let mut v: Vec<String> = Vec::new();
        for r in &self.rows {
            if !v.contains(&r.dataset) {
                v.push(r.dataset.clone());
            }
        }
        v
    }

    /// Per dataset, per variant and knob: (knob value, median seconds, mean PSNR, mean FLIP,
    /// mean bytes read, views) over the views that have it.
    fn fronts(&self, dataset: &str) -> Vec<(String, Vec<(f64, f64, f64, f64, f64, usize)>)> {
        let mut keys: Vec<(String, String)> = Vec::new();
        for r in self.rows.iter().filter(|r| r.dataset == dataset) {
            let k = (r.variant.clone(), r.knob.clone());
            if !keys.contains(&k) {
                keys.push(k);
            }
        }
        keys.into_iter()
            .map(|(variant, knob)| {
                let rows: Vec<&Row> = self.rows.iter().filter(|r| r.dataset == dataset && r.variant == variant && r.knob == knob).collect();
                let mut values: Vec<f64> = rows.iter().map(|r| r.value).collect();
                values.sort_by(f64::total_cmp);
                values.dedup();
                let points = values
                    .iter()
                    .map(|&v| {
                        let rs: Vec<&&Row> = rows.iter().filter(|r| r.value == v).collect();
                        let n = rs.len() as f64;
                        (v, median(rs.iter().map(|r| r.seconds).collect()), rs.iter().map(|r| r.psnr).sum::<f64>() / n, rs.iter().map(|r| r.flip).sum::<f64>() / n, rs.iter().map(|r| r.bytes_read as f64).sum::<f64>() / n, rs.len())
                    })
                    .collect();
                let label = if knob == "-" { variant } else { format!("{variant} / {knob}") };
                (label, points)
            })
            .collect()
    }

    /// Per dataset: run time against PSNR, one front per variant; and the error sources.
    pub fn charts(&self) -> Vec<(String, Chart)> {
        let mut charts = Vec::new();
        for ds in self.datasets() {
            let mut c = Chart::new(&format!("{ds}: run time against error (mean over views)"), "seconds (median over views)", "PSNR against the reference (dB)");
            c.log_x = true;
            for (label, pts) in self.fronts(&ds) {
                let mark = if pts.len() > 1 { Mark::LinePoints } else { Mark::Points };
                c.add(&label, pts.iter().map(|p| (p.1, p.2)).collect(), mark);
            }
            charts.push((format!("pareto_{ds}.png"), c));
            let src: Vec<&Sources> = self.sources.iter().filter(|s| s.dataset == ds).collect();
            let names: Vec<String> = src.iter().enumerate().map(|(i, s)| format!("{}={}", i + 1, s.view)).collect();
            let mut c = Chart::new(&format!("{ds}: error sources (PSNR of each alone; lower is larger)"), &format!("view ({})", names.join(", ")), "PSNR (dB)");
            let series = |f: &dyn Fn(&Sources) -> f64| src.iter().enumerate().map(|(i, s)| ((i + 1) as f64, f(s))).collect::<Vec<_>>();
            c.add("total (refined, level 0)", series(&|s| s.total), Mark::LinePoints);
            c.add("total (interpolated, level 0)", series(&|s| s.total_interpolate), Mark::LinePoints);
            c.add("angular (26 directions)", series(&|s| s.angular), Mark::LinePoints);
            c.add("angular left by refined", series(&|s| s.angular_refined), Mark::LinePoints);
            c.add("reconstruction (kernel)", series(&|s| s.reconstruction), Mark::LinePoints);
            c.add("quantisation (u8)", series(&|s| s.quantisation_u8), Mark::LinePoints);
            if let Some(&(lp, _)) = src.first().and_then(|s| s.lod.first()) {
                c.add(&format!("level of detail ({lp} px)"), series(&|s| s.lod.first().map_or(f64::NAN, |l| l.1)), Mark::LinePoints);
            }
            charts.push((format!("sources_{ds}.png"), c));
        }
        charts
    }

    /// The report: per dataset the fronts, the error sources, and the comparisons that choose
    /// the defaults.
    pub fn markdown(&self, cfg: &Config) -> String {
        let mut md = String::new();
        let _ = writeln!(md, "Images {}x{}, median of {} run(s) per point; PSNR and FLIP against the reference ray caster (step 0.25), averaged over the views that have the variant (of {}; refined: orthographic ones only), time the median over them.\n", cfg.size, cfg.size, cfg.runs, self.views.join(", "));
        for ds in self.datasets() {
            let _ = writeln!(md, "### {ds}\n");
            let _ = writeln!(md, "| variant | knob | value | views | seconds | PSNR dB | FLIP | MB read |\n|---|---|---|---|---|---|---|---|");
            for (label, pts) in self.fronts(&ds) {
                let (variant, knob) = label.split_once(" / ").unwrap_or((&label, "-"));
                for p in pts {
                    let _ = writeln!(md, "| {variant} | {knob} | {} | {} | {:.3} | {} | {:.4} | {:.2} |", p.0, p.5, p.1, num(p.2), p.3, p.4 / 1e6);
                }
            }
            let _ = writeln!(md, "\nError sources (PSNR in dB of each source alone; of the default image's, the largest in bold; LOD columns are the refined image against its level 0):\n");
            let lod_names: Vec<String> = self.sources.iter().find(|s| s.dataset == ds).map(|s| s.lod.iter().map(|l| format!("LOD {} px", l.0)).collect()).unwrap_or_default();
            let _ = writeln!(
                md,
                "| view | total refined | total interpolated | angular (stored) | angular (refined) | reconstruction | quantisation u8 | quantisation u16 | {} |",
                lod_names.join(" | ")
            );
            let _ = writeln!(md, "|---|---|---|---|---|---|---|---|{}", "---|".repeat(lod_names.len()));
            for s in self.sources.iter().filter(|s| s.dataset == ds) {
                // The largest error of the default (refined) image, in bold.
                let cells = [s.angular_refined, s.reconstruction, s.quantisation_u8];
                let worst = cells.iter().copied().fold(f64::INFINITY, f64::min);
                let cell = |v: f64| if v == worst { format!("**{}**", num(v)) } else { num(v) };
                let lods: Vec<String> = s.lod.iter().map(|l| num(l.1)).collect();
                let _ = writeln!(
                    md,
                    "| {} | {} | {} | {} | {} | {} | {} | {} | {} |",
                    s.view,
                    num(s.total),
                    num(s.total_interpolate),
                    num(s.angular),
                    cell(s.angular_refined),
                    cell(s.reconstruction),
                    cell(s.quantisation_u8),
                    num(s.quantisation_u16),
                    lods.join(" | ")
                );
            }
            md.push('\n');
        }
        md.push_str(&self.defaults());
        md
    }

    /// Mean PSNR difference of variant `a` minus `b` (same dataset, view, knob and value).
    fn delta(&self, a: &str, b: &str, knob: &str, filter: &dyn Fn(&Row) -> bool) -> Option<(f64, f64, usize)> {
        let mut d = Vec::new();
        let mut f = Vec::new();
        for ra in self.rows.iter().filter(|r| r.variant == a && r.knob == knob && filter(r)) {
            if let Some(rb) = self.rows.iter().find(|r| r.variant == b && r.knob == knob && r.dataset == ra.dataset && r.view == ra.view && r.value == ra.value) {
                if ra.psnr.is_finite() && rb.psnr.is_finite() {
                    d.push(ra.psnr - rb.psnr);
                    f.push(ra.flip - rb.flip);
                }
            }
        }
        (!d.is_empty()).then(|| (d.iter().sum::<f64>() / d.len() as f64, f.iter().sum::<f64>() / f.len() as f64, d.len()))
    }

    /// The comparisons that choose the defaults, stated from the numbers.
    pub(crate) fn defaults(&self) -> String {
        let mut md = String::from("### What the numbers choose\n\n");
        let off = |r: &Row| r.view != "lattice";
        let say = |md: &mut String, what: &str, d: Option<(f64, f64, usize)>| {
            if let Some((dp, df, n)) = d {
                let _ = writeln!(md, "- {what}: {dp:+.2} dB PSNR, {df:+.4} FLIP on average over {n} images.");
            }
        };
        say(&mut md, "interpolate minus nearest (views off the lattice, every LOD)", self.delta("interpolate", "nearest", "lod_pixels", &off));
        say(&mut md, "energy-preserving minus geometric filter (coarser levels only)", self.delta("interpolate", "geometric filter", "lod_pixels", &|r| r.value > 0.0));
        say(&mut md, "u16 minus u8 attenuation (every LOD)", self.delta("u16", "interpolate", "lod_pixels", &|_| true));
        say(&mut md, "refined minus interpolate (views off the lattice, every LOD)", self.delta("refined", "interpolate", "lod_pixels", &off));
        say(&mut md, "refined minus interpolate (level 0, views off the lattice)", self.delta("refined", "interpolate", "lod_pixels", &|r| off(r) && r.value == 0.0));
        // Against the oracle (refined attenuation should come within 1 dB of it): refined at level 0.
        let mut worst: Option<(f64, f64, String)> = None;
        for r in self.rows.iter().filter(|r| r.variant == "refined" && r.knob == "lod_pixels" && r.value == 0.0) {
            if let Some(o) = self.rows.iter().find(|o| o.variant == "oracle (memory)" && o.dataset == r.dataset && o.view == r.view) {
                let (dp, df) = (o.psnr - r.psnr, r.flip - o.flip);
                if worst.as_ref().is_none_or(|w| dp > w.0) {
                    worst = Some((dp, df, format!("{} {}", r.dataset, r.view)));
                }
            }
        }
        if let Some((dp, df, at)) = worst {
            let _ = writeln!(md, "- refined (level 0) against the oracle: at worst {dp:.2} dB below it ({at}; FLIP {df:+.4} there).");
        }
        // Kernel: the default (0.6, from the level-0 interpolate row) against the others.
        for r in self.rows.iter().filter(|r| r.knob == "kernel_sigma").map(|r| r.value).fold(Vec::new(), |mut v, x| {
            if !v.contains(&x) {
                v.push(x);
            }
            v
        }) {
            let mut d = Vec::new();
            for rk in self.rows.iter().filter(|x| x.knob == "kernel_sigma" && x.value == r) {
                if let Some(r0) = self.rows.iter().find(|x| x.variant == "refined" && x.knob == "lod_pixels" && x.value == 0.0 && x.dataset == rk.dataset && x.view == rk.view) {
                    d.push(rk.psnr - r0.psnr);
                }
            }
            if !d.is_empty() {
                let _ = writeln!(md, "- kernel sigma {r} minus {DEFAULT_KERNEL_SIGMA} (level 0): {:+.2} dB PSNR on average over {} images.", d.iter().sum::<f64>() / d.len() as f64, d.len());
            }
        }
        let bytes = |v: &str| self.packs.iter().filter(|p| p.variant == v).map(|p| p.file_bytes).sum::<u64>();
        let pack_s = |v: &str| self.packs.iter().filter(|p| p.variant == v).map(|p| p.seconds).sum::<f64>();
        let (b8, b16) = (bytes("energy-u8"), bytes("energy-u16"));
        if b8 > 0 {
            let _ = writeln!(md, "- u16 files are {:.2} times the size of u8 ones.", b16 as f64 / b8 as f64);
        }
        // Denser stored direction sets against the paper's 26 (both interpolated).
        for m in 2..=crate::model::directions::MAX_ORDER {
            let name = dense_name(Set::of_order(m).unwrap());
            if bytes(&name) == 0 {
                continue;
            }
            let at0 = |r: &Row| off(r) && r.value == 0.0;
            let dp = self.delta(&name, "interpolate", "lod_pixels", &at0);
            let dr = self.delta("refined", &name, "lod_pixels", &at0);
            let time = |v: &str| {
                let t: Vec<f64> = self.rows.iter().filter(|r| r.variant == v && r.knob == "lod_pixels" && at0(r)).map(|r| r.seconds).collect();
                if t.is_empty() { f64::NAN } else { median(t) }
            };
            if let (Some((dp, df, n)), Some((drp, _, _))) = (dp, dr) {
                let _ = writeln!(
                    md,
                    "- {name} stored directions minus the 26 (level 0, views off the lattice): {dp:+.2} dB PSNR, {df:+.4} FLIP over {n} images; refined is {drp:+.2} dB above it; files {:.2} times the size, pack {:.2} times the time, frame {:.2} times (median level-0 seconds {:.3} against {:.3}).",
                    bytes(&name) as f64 / b8 as f64,
                    pack_s(&name) / pack_s("energy-u8"),
                    time(&name) / time("interpolate"),
                    time(&name),
                    time("interpolate")
                );
            }
        }
        md
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::synth::{Synth, SynthKind};
    use crate::model::tf::TransferFunction;

    #[test]
    fn a_small_run_measures_every_variant_and_splits_the_error() {
        let vol = Volume::read_all(&mut Synth::new(SynthKind::Blobs, 24).unwrap()).unwrap();
        let (lo, hi) = vol.range();
        let tf = TransferFunction::preset("ramp").unwrap().resolve(lo as f64, hi as f64).compile(1.0).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let cfg = Config { size: 48, lod_pixels: vec![0.0, 4.0], kernels: vec![0.8], reference_steps: vec![1.0], runs: 1, direction_orders: vec![3], work_dir: dir.path().to_path_buf() };
        let views = vec![View::orbit("lattice", 0.0, 0.0, false), View::orbit("off-22.5", 22.5, 0.0, false), View { name: "eye-inside".into(), kind: ViewKind::EyeInside, lit: false }];
        let res = run(&[Dataset { name: "blobs".into(), volume: vol, tf }], &views, &cfg, &|_| {}).unwrap();
        // Per orthographic view: oracle, memory, blend, 1 reference step, 6 variants x 2 LODs,
        // 1 kernel; with the eye inside: oracle, memory, blend and the 6 variants at level 0.
        assert_eq!(res.rows.len(), 2 * (4 + 6 * 2 + 1) + (3 + 6));
        assert_eq!(res.packs.len(), 4);
        // The 218 stored directions lie closer to the view 22.5 degrees off the lattice.
        let at = |variant: &str| res.rows.iter().find(|r| r.variant == variant && r.view == "off-22.5" && r.value == 0.0).unwrap().psnr;
        assert!(at("interpolate 218") > at("interpolate"), "{} vs {}", at("interpolate 218"), at("interpolate"));
        assert_eq!(res.sources.len(), 3);
        let lattice = &res.sources[0];
        let off = &res.sources[1];
        // Along the lattice the stored attenuation is the oracle's up to the discrete model
        // (the DDA along an exact direction); off it the angular error grows.
        assert!(lattice.angular > off.angular, "{lattice:?} {off:?}");
        // Refined attenuation leaves far less angular error than the stored directions.
        assert!(off.angular_refined > off.angular + 3.0, "{off:?}");
        assert!(lattice.quantisation_u16 > lattice.quantisation_u8, "{lattice:?}");
        assert!(res.rows.iter().all(|r| r.psnr > 10.0 && r.flip < 0.5), "{:?}", res.rows);
        assert!(res.csv().lines().count() == res.rows.len() + 1);
        // The files read back give the same files (and so the same charts).
        let back = Results::from_csv(&res.csv(), &res.sources_csv()).unwrap();
        assert_eq!((back.csv(), back.sources_csv()), (res.csv(), res.sources_csv()));
        assert!(Results::from_csv(&res.csv().replace(",lattice,", ",lattice,x,"), &res.sources_csv()).unwrap_err().to_string().contains("fields, expected 13"));
        assert!(Results::from_csv(&res.csv(), "nope\n").unwrap_err().to_string().contains("sources.csv: the first line"));
        let md = res.markdown(&cfg);
        assert!(md.contains("### blobs") && md.contains("interpolate minus nearest") && md.contains("interpolate 218 stored directions minus the 26"), "{md}");
        for (name, chart) in res.charts() {
            assert!(chart.to_png().is_ok(), "{name}");
        }
    }
}
