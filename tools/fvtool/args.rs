//! Flags in two steps (as ripgrep does): clap parses raw flags, [`parse_render`] validates them
//! into the library's [`RenderJob`] and the command's own settings ([`RenderCmd`]), so nothing downstream sees a string.

use anyhow::{anyhow, bail, Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};
use freevoxel::cluster::partition::Part;
use freevoxel::model::directions::Lookup;
use freevoxel::model::synth::{Synth, SynthKind};
use freevoxel::model::tf::TransferFunction;
use freevoxel::model::volume::{self, Endian, RawOptions, SampleType, SlabReader, VolumeError, VolumeInfo};
use freevoxel::render::DEFAULT_KERNEL_SIGMA;
use freevoxel::render::Emission;
use freevoxel::render::camera::DEFAULT_FOV_DEG;
use freevoxel::render::light::{Light, Lighting};
use freevoxel::store::image::PngDepth;
use freevoxel::{Method, RenderJob};
use glam::DVec3;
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
    /// Describe a .fv file: levels, bricks, bytes.
    Info(FileArgs),
    /// Check every checksum and frame of a .fv file (exit status 0 only if all hold).
    Verify(FileArgs),
    /// Write a procedural volume of any size as NRRD, slice by slice.
    Synth(SynthArgs),
    /// Convert any input volume to a detached float32 NRRD (for other tools), slice by slice.
    Convert(Box<ConvertArgs>),
}

#[derive(Args)]
pub struct DemoArgs {
    /// Output PNG.
    #[arg(short, long, default_value = "demo.png")]
    pub output: PathBuf,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum QuantArg {
    U8,
    U16,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum FilterArg {
    /// The paper's: geometric mean of the children's attenuation.
    Geometric,
    /// Emission-weighted arithmetic mean: keeps each block's energy.
    Energy,
}

#[derive(Args)]
pub struct PackArgs {
    #[command(flatten)]
    pub input: InputArgs,
    /// Output .fv file.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Transfer function: a preset or a JSON file (stored in the file).
    #[arg(long)]
    pub tf: String,
    /// Blocks per brick side (a power of two).
    #[arg(long, default_value_t = 32)]
    pub brick: u32,
    /// Quantisation of stored attenuation.
    #[arg(long, value_enum, default_value = "u8")]
    pub quant: QuantArg,
    /// Hierarchy filter for attenuation.
    #[arg(long, value_enum, default_value = "energy")]
    pub filter: FilterArg,
    /// zstd compression level (1 to 22).
    #[arg(long, default_value_t = 3)]
    pub zstd_level: i32,
    /// Stored direction set: the cube-face lattice of this order (1: the paper's 26; 2: 98,
    /// 3: 218, 4: 386 directions). Denser sets make the stored lookup more accurate off the 26
    /// directions at the cost of pack time and disk; refined attenuation needs none of them.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u8).range(1..=4))]
    pub direction_order: u8,
    /// Transfer-function samples per axis over each voxel's box: a voxel takes their mean
    /// extinction and extinction-weighted colour (1: the TF at the voxel's centre only, the
    /// paper's way; 2, the default, gives surfaces under sharp TFs without voxel steps).
    #[arg(long, default_value_t = freevoxel::model::classify::DEFAULT_SAMPLES as u8, value_parser = clap::value_parser!(u8).range(1..=4))]
    pub classify_samples: u8,
    /// Memory (MiB) the attenuation sweeps plan for; less means more passes over the scratch file.
    #[arg(long, default_value_t = 512)]
    pub memory_mb: u64,
    /// Worker threads (0: all cores).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Print a JSON report on stdout.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
pub struct FileArgs {
    /// A .fv file.
    pub file: PathBuf,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
pub struct ConvertArgs {
    #[command(flatten)]
    pub input: InputArgs,
    /// Output NRRD header (.nhdr; float32 samples go beside it as .raw).
    #[arg(short, long)]
    pub output: PathBuf,
}

#[derive(Args)]
pub struct SynthArgs {
    /// shells, blobs or marschner-lobb.
    pub kind: String,
    /// Voxels per side.
    #[arg(long)]
    pub size: usize,
    /// Output NRRD header (.nhdr; the samples go beside it as .raw, float32).
    #[arg(short, long)]
    pub output: PathBuf,
}

#[derive(Args)]
pub struct CompareArgs {
    /// Reference image.
    pub a: PathBuf,
    /// Test image.
    pub b: PathBuf,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
pub struct CompositeArgs {
    /// The partial images, one per rank, in any order.
    #[arg(required = true)]
    pub parts: Vec<PathBuf>,
    /// Output image (PNG, EXR or PFM).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Also write linear floats (EXR or PFM).
    #[arg(long)]
    pub float_out: Option<PathBuf>,
    /// Write a 16-bit PNG.
    #[arg(long)]
    pub png16: bool,
}

#[derive(Args)]
pub struct BenchArgs {
    /// A small run (the synthetic volume and bonsai; lattice, 22.5 degrees off orthographic,
    /// perspective and lit; 128^2): a minute or two.
    #[arg(long)]
    pub quick: bool,
    /// Output directory.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Render nothing: draw the charts again from the results.csv and sources.csv an earlier
    /// run left in the output directory.
    #[arg(long)]
    pub replot: bool,
    /// Where the real volumes are (engine, cranium, mni152, vhf_pelvis; bonsai is built in).
    #[arg(long, default_value = "../shared/data")]
    pub data: PathBuf,
    /// Only these datasets (comma-separated: synthetic, bonsai, engine, cranium, mni152,
    /// vhf_pelvis).
    #[arg(long)]
    pub datasets: Option<String>,
    /// Image size (default 320, quick 128).
    #[arg(long)]
    pub size: Option<usize>,
    /// Timing runs per point (default 2, quick 1).
    #[arg(long)]
    pub runs: Option<usize>,
    /// Denser stored direction sets to pack and measure, by order (2: 98, 3: 218, 4: 386
    /// directions; default 2,3,4, quick 2; "none" for none).
    #[arg(long)]
    pub direction_orders: Option<String>,
}

#[derive(Args)]
pub struct BalanceArgs {
    /// A packed .fv file.
    pub input: PathBuf,
    /// Rank counts, comma-separated.
    #[arg(long, default_value = "8,16,32,64,96,128")]
    pub ranks: String,
    /// Random viewpoints (uniform over the sphere).
    #[arg(long, default_value_t = 300)]
    pub views: usize,
    /// Image size of each view.
    #[arg(long, default_value_t = 1024)]
    pub size: usize,
    /// Perspective views (field of view 30 degrees) instead of orthographic ones.
    #[arg(long)]
    pub perspective: bool,
    /// Zoom of the orbit camera.
    #[arg(long, default_value_t = 1.0)]
    pub zoom: f64,
    /// Level-of-detail knob, as for render.
    #[arg(long, default_value_t = 1.0)]
    pub lod_pixels: f64,
    /// Occlusion threshold, as for render.
    #[arg(long, default_value_t = 1.0 / 1024.0)]
    pub occlusion: f64,
    /// Seed of the viewpoints.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Output directory: balance.csv (a row per view and rank count), balance.png (the chart),
    /// balance.md (the table).
    #[arg(short, long)]
    pub output: PathBuf,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum MethodArg {
    /// FreeVoxel splatting with stored lattice attenuation.
    Freevoxel,
    /// The reference ray caster (f64, trilinear, TF after interpolation).
    Reference,
    /// Sorted back-to-front alpha-blended splatting (the classic baseline).
    Blend,
    /// Weighted-blended order-independent transparency.
    Wboit,
    /// FreeVoxel splatting with attenuation marched along the true direction (diagnostic).
    Oracle,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum DirectionsArg {
    /// The nearest of the 26 stored directions (the paper).
    Nearest,
    /// Bilinear in optical depth on the cube-face lattice of stored directions.
    Interpolate,
    /// View-refined: attenuation swept along each true ray every frame (view and lights).
    Refined,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum EmissionArg {
    /// The paper's: each voxel's opacity over one voxel edge, for every view.
    Voxel,
    /// Each voxel's opacity over its step along the true ray (refined and oracle attenuation):
    /// exact for a uniform medium seen through the faces across the view's dominant axis,
    /// where the paper's is too bright off the axes (9% at 30,20 for opacity 0.6 a voxel),
    /// darker through the other faces.
    Chord,
    /// Chord where the block's surface (its normal) faces the view's dominant axis, the
    /// paper's elsewhere (refined and oracle attenuation).
    Facing,
    /// The light leaves through the three faces toward the viewer, each with the
    /// transmittance from its centre, marched (`--method oracle` only, a diagnostic; with
    /// exact depths, exact for opaque media through any face).
    Faces,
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
    /// Input: a volume (.nrrd, .nhdr, .nii, .nii.gz, or raw with --dims and --dtype); for
    /// render also a packed .fv file.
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
}

/// A validated input.
pub struct Input {
    pub label: String,
    pub path: Option<PathBuf>,
    pub synthetic: Option<(SynthKind, usize)>,
    pub raw: Option<RawOptions>,
    pub spacing_override: Option<[f64; 3]>,
}

impl Input {
    pub fn is_fv(&self) -> bool {
        self.path.as_ref().is_some_and(|p| p.extension().is_some_and(|e| e == "fv"))
    }

    /// Opens the volume for streaming.
    pub fn open(&self) -> Result<Box<dyn SlabReader>> {
        let mut reader: Box<dyn SlabReader> = match (&self.synthetic, &self.path) {
            (Some((kind, n)), _) => Box::new(Synth::new(*kind, *n)?),
            (None, Some(p)) => volume::open_volume(p, self.raw.as_ref()).with_context(|| format!("reading {}", p.display()))?,
            (None, None) => bail!("no input volume"),
        };
        if let Some(s) = self.spacing_override {
            let mut info = reader.info().clone();
            info.spacing = s;
            reader = Box::new(Respaced { inner: reader, info });
        }
        Ok(reader)
    }
}

/// A reader whose spacing the user overrode.
struct Respaced {
    inner: Box<dyn SlabReader>,
    info: VolumeInfo,
}

impl SlabReader for Respaced {
    fn info(&self) -> &VolumeInfo {
        &self.info
    }
    fn path(&self) -> &Path {
        self.inner.path()
    }
    fn remaining_slices(&self) -> usize {
        self.inner.remaining_slices()
    }
    fn read_slices(&mut self, out: &mut [f32]) -> Result<(), VolumeError> {
        self.inner.read_slices(out)
    }
}

pub fn parse_input(a: &InputArgs) -> Result<Input> {
    let spacing_override = a.spacing.as_deref().map(|s| triple("spacing", s)).transpose()?;
    if let Some(s) = spacing_override {
        if s.iter().any(|&v| v <= 0.0) {
            bail!("--spacing: every spacing must be positive");
        }
    }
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
    Ok(Input { label, path: a.input.clone(), synthetic, raw: if synthetic.is_some() { None } else { raw }, spacing_override })
}

#[derive(Args, Clone)]
pub struct RenderArgs {
    #[command(flatten)]
    pub input: InputArgs,
    /// Output image (.png, or .pfm for linear floats).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Transfer function: a preset (ct-bone, ct-skin-bone, ct8, mri, ramp) or a JSON file.
    #[arg(long, default_value = "ramp")]
    pub tf: String,
    /// Image size W or WxH in pixels.
    #[arg(long, default_value = "512")]
    pub size: String,
    /// Orbit camera: degrees about +y (0 looks along -z from the +z side).
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub azimuth: f64,
    /// Orbit camera: degrees above the horizontal.
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub elevation: f64,
    /// Zoom: 1 fits the bounding sphere to the image height.
    #[arg(long, default_value_t = 1.0)]
    pub zoom: f64,
    /// Perspective projection (orthographic by default).
    #[arg(long)]
    pub perspective: bool,
    /// Perspective vertical field of view in degrees.
    #[arg(long, default_value_t = DEFAULT_FOV_DEG)]
    pub fov: f64,
    /// Explicit camera: eye position X,Y,Z in index space (voxel units).
    #[arg(long, allow_hyphen_values = true)]
    pub eye: Option<String>,
    /// Explicit camera: point looked at, in index space (default: the volume centre).
    #[arg(long = "look-at", allow_hyphen_values = true)]
    pub look_at: Option<String>,
    /// Explicit camera: up vector (default 0,1,0).
    #[arg(long, allow_hyphen_values = true)]
    pub up: Option<String>,
    /// Rendering method.
    #[arg(long, value_enum, default_value = "freevoxel")]
    pub method: MethodArg,
    /// Where a block's attenuation toward the eye and the lights comes from: refined (swept
    /// along each true ray every frame: accurate at any angle, the default), or the 26 stored
    /// directions, interpolated or nearest (the paper's; faster, exact only along them).
    #[arg(long, value_enum, default_value = "refined")]
    pub directions: DirectionsArg,
    /// Directional light AZ,EL[,R,G,B] (orbit convention, world-fixed); repeatable.
    #[arg(long, allow_hyphen_values = true)]
    pub light: Vec<String>,
    /// Ambient term when lights are on.
    #[arg(long, default_value_t = 0.25)]
    pub ambient: f64,
    /// Worker threads (0: all cores).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// .fv input: largest projected block size in pixels before finer levels are used
    /// (0: level 0 everywhere).
    #[arg(long, default_value_t = 1.0)]
    pub lod_pixels: f64,
    /// .fv input: brick cache budget in MiB.
    #[arg(long, default_value_t = 1024)]
    pub cache_mb: u64,
    /// .fv input, refined attenuation: the most cells the extinction grid may have; it is the
    /// finest level within this (8 bytes a cell while a frame is swept). A volume over it is
    /// swept on a coarser level, with less accurate shadows of thin structures.
    #[arg(long, default_value_t = freevoxel::render::stream::REFINE_MAX_CELLS)]
    pub grid_cells: u64,
    /// .fv input: attenuation toward the viewer below which a brick (stored lookup) or a
    /// block (refined attenuation) counts as occluded and is skipped (0: no occlusion culling).
    /// VTK's fixed-point ray caster ends its rays at 255/32767 (0.0077822).
    #[arg(long, default_value_t = 1.0 / 1024.0)]
    pub occlusion: f64,
    /// Render a turntable of N frames (azimuth stepping by 360/N): numbered PNGs, or an
    /// animated GIF when the output ends in .gif. The brick cache is kept between frames.
    #[arg(long)]
    pub orbit: Option<usize>,
    /// .fv input: render the same view N times, keeping the brick cache, and write the last
    /// frame (for timing warm frames: `seconds_warm_frame_median` in the statistics).
    #[arg(long)]
    pub repeat: Option<usize>,
    /// .fv input: loader threads.
    #[arg(long, default_value_t = 1)]
    pub loaders: usize,
    /// Splat kernel standard deviation, in voxel spacings.
    #[arg(long, default_value_t = DEFAULT_KERNEL_SIGMA)]
    pub kernel_sigma: f64,
    /// Perspective: every block's footprint from its own centre's Jacobian, instead of one per
    /// tile of 4^3 blocks far from the eye (slower; the images differ by well under the
    /// splatting's own error).
    #[arg(long)]
    pub exact_footprints: bool,
    /// A block's emission for attenuation along true rays (refined and oracle): its opacity
    /// over one voxel edge (voxel, the paper's), over its step along the ray (chord), chord
    /// where its surface faces the view's dominant axis (facing), or its light through its
    /// three front faces (faces: the oracle's diagnostic).
    #[arg(long, value_enum, default_value_t = EmissionArg::Voxel)]
    pub emission: EmissionArg,
    /// Volume input, splatting methods: transfer-function samples per axis over each voxel's
    /// box, as `fvtool pack --classify-samples` (default 2; a .fv file keeps its pack's).
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=4))]
    pub classify_samples: Option<u8>,
    /// Reference ray caster step, in units of the smallest spacing.
    #[arg(long, default_value_t = 0.25)]
    pub step: f64,
    /// Linear float image beside the PNG (.exr or .pfm).
    #[arg(long)]
    pub float_out: Option<PathBuf>,
    /// Write 16-bit PNG.
    #[arg(long)]
    pub png16: bool,
    /// Print statistics to stderr.
    #[arg(long)]
    pub stats: bool,
    /// Write statistics as JSON to FILE.
    #[arg(long)]
    pub stats_json: Option<PathBuf>,
    /// Render only rank R's share of a .fv file's bricks (R/N, ranks from 0; a static
    /// round-robin deal) and write it to -o as a partial image, for `fvtool composite` to sum.
    /// Under mpirun (a build with the `mpi` feature) the ranks come from MPI instead.
    #[arg(long)]
    pub part: Option<String>,
    /// How bricks are dealt to ranks (--part and mpirun): weighted (largest voxel frame first,
    /// to the least-loaded rank) or round-robin in index order (the paper's figure 5).
    #[arg(long, value_enum, default_value = "weighted")]
    pub distribution: DistributionArg,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum DistributionArg {
    Weighted,
    RoundRobin,
}

impl From<DistributionArg> for freevoxel::cluster::partition::Distribution {
    fn from(d: DistributionArg) -> Self {
        match d {
            DistributionArg::Weighted => Self::Weighted,
            DistributionArg::RoundRobin => Self::RoundRobin,
        }
    }
}

/// A validated `fvtool render`: the library's render job, and what the command reads and
/// writes around it.
pub struct RenderCmd {
    pub input: Input,
    pub output: PathBuf,
    pub tf: TransferFunction,
    pub job: RenderJob,
    pub orbit: Option<usize>,
    pub repeat: Option<usize>,
    pub float_out: Option<PathBuf>,
    pub png_depth: PngDepth,
    pub stats: bool,
    pub stats_json: Option<PathBuf>,
    /// `--part`: write this rank's partial image.
    pub part: Option<Part>,
}

impl From<MethodArg> for Method {
    fn from(m: MethodArg) -> Self {
        match m {
            MethodArg::Freevoxel => Method::Freevoxel,
            MethodArg::Reference => Method::Reference,
            MethodArg::Blend => Method::Blend,
            MethodArg::Wboit => Method::Wboit,
            MethodArg::Oracle => Method::Oracle,
        }
    }
}

/// The arguments `fvtool demo` renders with.
pub fn demo_args(output: &Path) -> RenderArgs {
    let mut a = RenderArgs::parse_from_defaults();
    a.output = output.to_path_buf();
    a.tf = "ct8".into();
    // Bonsai grows along +z; this elevation puts +z near the top of the image.
    a.azimuth = 25.0;
    a.elevation = -75.0;
    a.light = vec!["40,-40".into()];
    a
}

impl RenderArgs {
    fn parse_from_defaults() -> RenderArgs {
        #[derive(Parser)]
        struct Wrapper {
            #[command(flatten)]
            args: RenderArgs,
        }
        Wrapper::parse_from(["fvtool", "--synthetic", "blobs:1", "-o", "demo.png"]).args
    }
}

fn triple(flag: &str, s: &str) -> Result<[f64; 3]> {
    let v: Vec<f64> = s
        .split(',')
        .map(|t| t.trim().parse::<f64>().map_err(|_| anyhow!("--{flag} {s}: '{t}' is not a number")))
        .collect::<Result<_>>()?;
    if v.len() != 3 || v.iter().any(|x| !x.is_finite()) {
        bail!("--{flag} {s}: expected three finite numbers X,Y,Z");
    }
    Ok([v[0], v[1], v[2]])
}

fn parse_size(s: &str) -> Result<(usize, usize)> {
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

fn parse_dims(s: &str) -> Result<[usize; 3]> {
    let v: Vec<usize> = s
        .split(['x', 'X'])
        .map(|t| t.trim().parse::<usize>().map_err(|_| anyhow!("--dims {s}: '{t}' is not a whole number")))
        .collect::<Result<_>>()?;
    if v.len() != 3 || v.contains(&0) {
        bail!("--dims {s}: expected NXxNYxNZ, each at least 1");
    }
    Ok([v[0], v[1], v[2]])
}

pub fn parse_render(a: &RenderArgs) -> Result<RenderCmd> {
    let (width, height) = parse_size(&a.size)?;
    let input = parse_input(&a.input)?;
    let tf = TransferFunction::from_arg(&a.tf).with_context(|| format!("--tf {}", a.tf))?;
    if !(a.fov > 0.0 && a.fov < 180.0) {
        bail!("--fov {}: must lie strictly between 0 and 180 degrees", a.fov);
    }
    if let Some(n) = a.orbit {
        if n == 0 || n > 3600 {
            bail!("--orbit {n}: between 1 and 3600 frames");
        }
        if a.eye.is_some() {
            bail!("--orbit turns the orbit camera; it does not combine with --eye");
        }
    }
    if let Some(n) = a.repeat {
        if n == 0 || n > 3600 {
            bail!("--repeat {n}: between 1 and 3600 frames");
        }
        if a.orbit.is_some() {
            bail!("--repeat renders one view again and again; it does not combine with --orbit");
        }
    }
    let mut b = RenderJob::builder().size(width, height).zoom(a.zoom);
    if a.perspective {
        b = b.perspective(a.fov);
    }
    b = match &a.eye {
        Some(e) => b.look_from(
            DVec3::from_array(triple("eye", e)?),
            a.look_at.as_deref().map(|s| triple("look-at", s)).transpose()?.map(DVec3::from_array),
            DVec3::from_array(a.up.as_deref().map(|s| triple("up", s)).transpose()?.unwrap_or([0.0, 1.0, 0.0])),
        ),
        None => {
            if a.look_at.is_some() || a.up.is_some() {
                bail!("--look-at and --up need --eye");
            }
            b.orbit(a.azimuth, a.elevation)
        }
    };
    let lights = a.light.iter().map(|s| Light::parse(s).map_err(anyhow::Error::msg)).collect::<Result<Vec<_>>>()?;
    // Outputs are written after the render: a missing directory is an error before it.
    for (flag, out) in [("-o", Some(&a.output)), ("--float-out", a.float_out.as_ref()), ("--stats-json", a.stats_json.as_ref())] {
        if let Some(dir) = out.and_then(|o| o.parent()).filter(|d| !d.as_os_str().is_empty()) {
            if !dir.is_dir() {
                bail!("{flag} {}: the directory {} does not exist", out.unwrap().display(), dir.display());
            }
        }
    }
    if a.classify_samples.is_some() && input.is_fv() {
        bail!("--classify-samples: a .fv file was classified when it was packed (fvtool pack --classify-samples)");
    }
    let part = a.part.as_deref().map(|s| Part::parse(s).map_err(|e| anyhow!("--part {e}"))).transpose()?;
    if part.is_some() {
        if !input.is_fv() {
            bail!("--part shares out the bricks of a .fv file (fvtool pack the volume first)");
        }
        if a.orbit.is_some() || a.repeat.is_some() {
            bail!("--part writes the partial image of one frame; it does not combine with --orbit or --repeat");
        }
        if a.float_out.is_some() || a.png16 {
            bail!("--part writes a partial image; give --float-out and --png16 to fvtool composite");
        }
    }
    b = match a.directions {
        DirectionsArg::Nearest => b.stored_directions(Lookup::Nearest),
        DirectionsArg::Interpolate => b.stored_directions(Lookup::Interpolate),
        DirectionsArg::Refined => b,
    };
    let job = b
        .method(a.method.into())
        .lighting(Lighting { lights, ambient: a.ambient })
        .threads(a.threads)
        .lod_pixels(a.lod_pixels)
        .occlusion(a.occlusion)
        .cache_bytes(a.cache_mb << 20)
        .grid_cells(a.grid_cells)
        .loaders(a.loaders)
        .kernel_sigma(a.kernel_sigma)
        .exact_footprints(a.exact_footprints)
        .emission(match a.emission {
            EmissionArg::Chord => Emission::Chord,
            EmissionArg::Voxel => Emission::Voxel,
            EmissionArg::Faces => Emission::Faces,
            EmissionArg::Facing => Emission::Facing,
        })
        .classify_samples(a.classify_samples.map_or(freevoxel::model::classify::DEFAULT_SAMPLES, usize::from))
        .step(a.step)
        .part(part.unwrap_or(Part::WHOLE), a.distribution.into())
        .build()?;
    Ok(RenderCmd {
        input,
        output: a.output.clone(),
        tf,
        job,
        orbit: a.orbit,
        repeat: a.repeat,
        float_out: a.float_out.clone(),
        png_depth: if a.png16 { PngDepth::Sixteen } else { PngDepth::Eight },
        stats: a.stats,
        stats_json: a.stats_json.clone(),
        part,
    })
}

