//! The command line's shared parts: the subcommands (`Cli`, `Command`), flags in two steps as
//! ripgrep does (clap parses raw flags; the `parse_*` functions validate them into plain objects,
//! so nothing downstream sees a string), the input every command reads, progress bars and the
//! image outputs.

use crate::cmd::balance::BalanceArgs;
use crate::cmd::bench::BenchArgs;
use crate::cmd::compare::{CompareArgs, CompositeArgs};
use crate::cmd::info::{FileArgs, InfoArgs};
use crate::cmd::pack::PackArgs;
use crate::cmd::render::{DemoArgs, RenderArgs};
use crate::cmd::volume::{ConvertArgs, SynthArgs};
use anyhow::{anyhow, bail, Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};
use freevoxel::model::synth::{Synth, SynthKind};
use freevoxel::model::volume::{self, Endian, OpenOptions, RawOptions, SampleType, SlabReader};
use freevoxel::store::image::{read_image, write_image, PngDepth, RgbImage};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};

#[derive(Parser)]
#[command(name = "fvtool", version, about = "FreeVoxel volume renderer: order-independent, attenuation-leakage-free splatting")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand)]
pub enum Command {
    /// Render the volume shipped in the repository (bonsai CT) to a PNG.
    Demo(DemoArgs),
    /// Render a packed .fv file (streamed: LOD, culling, cache) or a volume (.nrrd, .nhdr, .nii,
    /// .nii.gz, or raw with --dims and --dtype; in memory, every method).
    Render(Box<RenderArgs>),
    /// Compare two images (PNG, EXR or PFM): RMSE, PSNR, SSIM and mean FLIP.
    Compare(CompareArgs),
    /// Sum the partial images of `fvtool render --part r/N` (every rank once) into the image.
    Composite(CompositeArgs),
    /// The LOD-quality benchmark: run time against error for datasets x views x knobs x
    /// variants, with the error split into its sources (results.csv, sources.csv, report.md,
    /// PNG charts in DIR).
    Bench(BenchArgs),
    /// The paper's figure 8: each rank's work under the static distribution, from the real LOD
    /// selection and culling over random views, and the speedup it allows.
    Balance(BalanceArgs),
    /// Pack a volume and a transfer function into a .fv file of octree bricks.
    Pack(Box<PackArgs>),
    /// Describe a .fv file (levels, bricks, bytes) or a source volume (format, geometry, value
    /// range).
    Info(InfoArgs),
    /// Check every checksum and frame of a .fv file (exit status 0 only if all hold).
    Verify(FileArgs),
    /// Write a procedural volume of any size as NRRD, slice by slice.
    Synth(SynthArgs),
    /// Convert any input volume to a detached float32 NRRD or a multiscale OME-Zarr (for other
    /// tools), slice by slice.
    Convert(Box<ConvertArgs>),
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum DtypeArg {
    U8,
    U16,
    I16,
    F32,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum EndianArg {
    Little,
    Big,
}

/// Where a volume comes from: a file, raw with its geometry, or a synthetic volume.
#[derive(Args, Clone)]
pub struct InputArgs {
    /// Input: a volume (.nrrd, .nhdr, .nii, .nii.gz, a DICOM series (its folder or one of its
    /// files), a TIFF stack (a multi-page .tif or a folder of slices), an OME-Zarr image or Zarr
    /// array, or raw with --dims and --dtype); for render also a packed .fv file.
    #[arg(required_unless_present = "synthetic")]
    pub input: Option<PathBuf>,
    /// A procedural volume instead of a file: KIND:N (shells, blobs, marschner-lobb; N^3 voxels).
    #[arg(long, conflicts_with = "input")]
    pub synthetic: Option<String>,
    /// Raw input: dimensions NXxNYxNZ.
    #[arg(long)]
    pub dims: Option<String>,
    /// Raw input: sample type.
    #[arg(long, value_enum)]
    pub dtype: Option<DtypeArg>,
    /// Raw input: byte order.
    #[arg(long, value_enum, default_value = "little")]
    pub endian: EndianArg,
    /// Voxel spacing SX,SY,SZ (raw input; overrides the header otherwise).
    #[arg(long)]
    pub spacing: Option<String>,
    /// DICOM: the series to read (SeriesInstanceUID) when the folder holds several.
    #[arg(long)]
    pub series: Option<String>,
    /// DICOM: resample uneven slice gaps onto the most common gap instead of refusing them.
    #[arg(long)]
    pub allow_uneven: bool,
    /// OME-Zarr: the stored scale to read (0: full resolution).
    #[arg(long, default_value_t = 0)]
    pub scale: usize,
    /// OME-Zarr: the channel of an image with a channel axis.
    #[arg(long, default_value_t = 0)]
    pub channel: usize,
    /// OME-Zarr: the time point of an image with a time axis.
    #[arg(long, default_value_t = 0)]
    pub time: usize,
    /// Zarr without OME metadata: the array's axes, slowest first (such as zyx or czyx).
    #[arg(long)]
    pub axes: Option<String>,
}

/// A validated input.
pub struct Input {
    pub label: String,
    pub path: Option<PathBuf>,
    pub synthetic: Option<(SynthKind, usize)>,
    pub raw: Option<RawOptions>,
    pub spacing_override: Option<[f64; 3]>,
    pub open: OpenOptions,
    /// Whether the reader's notes were printed (a command may open its input twice).
    notes_shown: std::sync::atomic::AtomicBool,
}

impl Input {
    pub fn is_fv(&self) -> bool {
        self.path.as_ref().is_some_and(|p| p.extension().is_some_and(|e| e == "fv"))
    }

    /// Refuses a format's flags given for an input of another format (they would be ignored).
    fn check_format_flags(&self, p: &Path) -> Result<()> {
        let o = &self.open;
        let format = if self.raw.is_some() { None } else { volume::detect_format(p) };
        let given = |dicom: bool| -> Vec<&str> {
            let flags: [(&str, bool, bool); 6] = [
                ("--series", o.series.is_some(), true),
                ("--allow-uneven", o.allow_uneven, true),
                ("--scale", o.scale != 0, false),
                ("--channel", o.channel != 0, false),
                ("--time", o.time != 0, false),
                ("--axes", o.axes.is_some(), false),
            ];
            flags.iter().filter(|f| f.1 && f.2 != dicom).map(|f| f.0).collect()
        };
        let wrong = match format {
            Some(volume::Format::Dicom) => given(true),
            Some(volume::Format::Zarr) => given(false),
            _ => given(true).into_iter().chain(given(false)).collect(),
        };
        if let Some(flag) = wrong.first() {
            let kind = if ["--series", "--allow-uneven"].contains(flag) { "a DICOM series" } else { "Zarr" };
            bail!("{flag} is for {kind}; {} is not one", p.display());
        }
        Ok(())
    }

    /// Opens the volume for streaming.
    pub fn open(&self) -> Result<Box<dyn SlabReader>> {
        let mut reader: Box<dyn SlabReader> = match (&self.synthetic, &self.path) {
            (Some((kind, n)), _) => Box::new(Synth::new(*kind, *n)?),
            (None, Some(p)) => {
                self.check_format_flags(p)?;
                volume::open_volume_with(p, &OpenOptions { raw: self.raw.clone(), ..self.open.clone() }).with_context(|| format!("reading {}", p.display()))?
            }
            (None, None) => bail!("no input volume"),
        };
        if let Some(s) = self.spacing_override {
            reader = Box::new(volume::Respaced::new(reader, s));
        }
        if !self.notes_shown.swap(true, std::sync::atomic::Ordering::Relaxed) {
            for note in reader.notes() {
                eprintln!("note: {note}");
            }
        }
        Ok(reader)
    }
}

pub(crate) fn parse_input(a: &InputArgs) -> Result<Input> {
    let spacing_override = a.spacing.as_deref().map(|s| triple("spacing", s)).transpose()?;
    if let Some(s) = spacing_override {
        if s.iter().any(|&v| v <= 0.0) {
            bail!("--spacing: every spacing must be positive");
        }
    }
    if let Some(axes) = &a.axes {
        let mut seen = std::collections::HashSet::new();
        if axes.is_empty() || !axes.chars().all(|c| "tczyx".contains(c.to_ascii_lowercase()) && seen.insert(c.to_ascii_lowercase())) {
            bail!("--axes {axes}: expected distinct letters of t, c, z, y, x, slowest first (such as zyx)");
        }
    }
    let open = OpenOptions { raw: None, series: a.series.clone(), allow_uneven: a.allow_uneven, scale: a.scale, channel: a.channel, time: a.time, axes: a.axes.clone() };
    let raw = match (&a.dims, a.dtype) {
        (Some(d), Some(t)) => Some(RawOptions {
            dims: parse_dims(d)?,
            dtype: match t {
                DtypeArg::U8 => SampleType::U8,
                DtypeArg::U16 => SampleType::U16,
                DtypeArg::I16 => SampleType::I16,
                DtypeArg::F32 => SampleType::F32,
            },
            endian: match a.endian {
                EndianArg::Little => Endian::Little,
                EndianArg::Big => Endian::Big,
            },
            spacing: spacing_override.unwrap_or([1.0; 3]),
            skip: 0,
        }),
        (None, None) => None,
        _ => bail!("raw input needs both --dims and --dtype"),
    };
    let synthetic = match &a.synthetic {
        Some(s) => {
            let (k, n) = s.split_once(':').ok_or_else(|| anyhow!("--synthetic {s}: expected KIND:N"))?;
            let kind = SynthKind::parse(k).ok_or_else(|| anyhow!("--synthetic {s}: unknown kind '{k}' (known: {})", SynthKind::NAMES))?;
            let n: usize = n.parse().map_err(|_| anyhow!("--synthetic {s}: '{n}' is not a whole number"))?;
            if n == 0 || n > 10240 {
                bail!("--synthetic {s}: N must be between 1 and 10240");
            }
            Some((kind, n))
        }
        None => None,
    };
    let label = match (&synthetic, &a.input) {
        (Some((k, n)), _) => format!("synthetic {k:?} {n}^3"),
        (None, Some(p)) => p.display().to_string(),
        (None, None) => bail!("no input volume"),
    };
    // Raw input carries its spacing; other inputs take --spacing as an override.
    let spacing_override = if raw.is_some() { None } else { spacing_override };
    Ok(Input { label, path: a.input.clone(), synthetic, raw: if synthetic.is_some() { None } else { raw }, spacing_override, open, notes_shown: Default::default() })
}

pub(crate) fn triple(flag: &str, s: &str) -> Result<[f64; 3]> {
    let v: Vec<f64> = s
        .split(',')
        .map(|t| t.trim().parse::<f64>().map_err(|_| anyhow!("--{flag} {s}: '{t}' is not a number")))
        .collect::<Result<_>>()?;
    if v.len() != 3 || v.iter().any(|x| !x.is_finite()) {
        bail!("--{flag} {s}: expected three finite numbers X,Y,Z");
    }
    Ok([v[0], v[1], v[2]])
}

pub(crate) fn parse_size(s: &str) -> Result<(usize, usize)> {
    let parse = |t: &str| t.trim().parse::<usize>().map_err(|_| anyhow!("--size {s}: '{t}' is not a whole number"));
    let (w, h) = match s.split_once(['x', 'X']) {
        Some((w, h)) => (parse(w)?, parse(h)?),
        None => (parse(s)?, parse(s)?),
    };
    if w == 0 || h == 0 || w > 65536 || h > 65536 {
        bail!("--size {s}: width and height must be between 1 and 65536");
    }
    Ok((w, h))
}

pub(crate) fn parse_dims(s: &str) -> Result<[usize; 3]> {
    let v: Vec<usize> = s
        .split(['x', 'X'])
        .map(|t| t.trim().parse::<usize>().map_err(|_| anyhow!("--dims {s}: '{t}' is not a whole number")))
        .collect::<Result<_>>()?;
    if v.len() != 3 || v.contains(&0) {
        bail!("--dims {s}: expected NXxNYxNZ, each at least 1");
    }
    Ok([v[0], v[1], v[2]])
}

pub(crate) fn progress_bar(len: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template("{msg:>12} [{bar:40}] {pos}/{len} {elapsed_precise} eta {eta}")
            .unwrap()
            .progress_chars("=> "),
    );
    bar.set_message(what.to_string());
    bar
}

pub(crate) fn is_gif(p: &Path) -> bool {
    p.extension().is_some_and(|e| e.eq_ignore_ascii_case("gif"))
}

/// `turn.png` -> `turn_007.png`.
pub(crate) fn numbered(p: &Path, i: usize, n: usize) -> std::path::PathBuf {
    let digits = (n - 1).max(1).to_string().len();
    let stem = p.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
    let ext = p.extension().map(|e| e.to_string_lossy().to_string()).unwrap_or_else(|| "png".into());
    p.with_file_name(format!("{stem}_{i:0digits$}.{ext}"))
}

pub(crate) fn write_gif(path: &Path, frames: &[RgbImage]) -> Result<()> {
    let mut bytes = Vec::new();
    {
        let mut enc = image::codecs::gif::GifEncoder::new_with_speed(&mut bytes, 10);
        enc.set_repeat(image::codecs::gif::Repeat::Infinite)?;
        for f in frames {
            let rgba: Vec<u8> = f.data.chunks_exact(3).flat_map(|p| {
                let q = |v: f32| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
                [q(p[0]), q(p[1]), q(p[2]), 255]
            }).collect();
            let buf = image::RgbaImage::from_raw(f.width as u32, f.height as u32, rgba).context("frame size")?;
            enc.encode_frame(image::Frame::from_parts(buf, 0, 0, image::Delay::from_numer_denom_ms(80, 1)))?;
        }
    }
    freevoxel::store::write_atomic(path, &bytes).with_context(|| format!("writing {}", path.display()))
}

pub(crate) fn write_float(path: &Path, img: &RgbImage) -> Result<()> {
    let ext = path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
    match ext.as_str() {
        "pfm" => write_image(path, img, PngDepth::Eight)?,
        "exr" => {
            let buf = image::Rgb32FImage::from_raw(img.width as u32, img.height as u32, img.data.clone())
                .context("image buffer size")?;
            let mut bytes = std::io::Cursor::new(Vec::new());
            image::DynamicImage::ImageRgb32F(buf).write_to(&mut bytes, image::ImageFormat::OpenExr)?;
            freevoxel::store::write_atomic(path, bytes.get_ref()).with_context(|| format!("writing {}", path.display()))?;
        }
        _ => bail!("--float-out {}: use a .exr or .pfm file", path.display()),
    }
    Ok(())
}

/// Anonymous resident memory now (RssAnon): the process's own memory without mapped files,
/// which VmHWM (the peak) counts.
pub(crate) fn rss_anon_bytes() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("RssAnon:")).and_then(|l| l.split_whitespace().nth(1)?.parse::<u64>().ok()))
        .map_or(0, |kb| kb * 1024)
}

pub(crate) fn peak_rss_bytes() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| l.split_whitespace().nth(1)?.parse::<u64>().ok()))
        .map_or(0, |kb| kb * 1024)
}

pub(crate) fn load_any_image(p: &Path) -> Result<RgbImage> {
    let ext = p.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
    if ext == "exr" {
        let img = image::open(p).with_context(|| format!("reading {}", p.display()))?.to_rgb32f();
        return Ok(RgbImage { width: img.width() as usize, height: img.height() as usize, data: img.into_raw() });
    }
    Ok(read_image(p)?)
}
