//! `fvtool render` and `fvtool demo`: a volume in memory with any method, or a packed file
//! streamed (LOD, culling, the cache; turntables, repeated frames, partial images, MPI ranks).

use crate::cli::{is_gif, numbered, parse_input, parse_size, peak_rss_bytes, progress_bar, rss_anon_bytes, triple, write_float, write_gif, Input, InputArgs};
use anyhow::{anyhow, bail, Context, Result};
use clap::{Args, Parser, ValueEnum};
use freevoxel::cluster::partial::Partial;
use freevoxel::cluster::partition::Part;
use freevoxel::model::directions::Lookup;
use freevoxel::model::tf::TransferFunction;
use freevoxel::model::volume::{self, Volume};
use freevoxel::render::camera::{Camera, DEFAULT_FOV_DEG};
use freevoxel::render::light::{Light, Lighting};
use freevoxel::render::stream::StreamOptions;
use freevoxel::render::{DEFAULT_KERNEL_SIGMA, Emission};
use freevoxel::store::image::{write_image, PngDepth, RgbImage};
use freevoxel::store::reader::FvFile;
use freevoxel::{Method, RenderJob};
use glam::DVec3;
use indicatif::ProgressBar;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Args)]
pub struct DemoArgs {
    /// Output PNG.
    #[arg(short, long, default_value = "demo.png")]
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
    /// .fv input, refined attenuation: the most cells the extinction grid may have whole (8
    /// bytes a cell while a frame is swept). A volume over it is read and swept at level 0 a
    /// slab of bricks at a time where the view allows (orthographic, unlit, the eye plane
    /// clear of the volume); otherwise it is swept on the finest level within this, with less
    /// accurate shadows of thin structures.
    #[arg(long, default_value_t = freevoxel::render::stream::REFINE_MAX_CELLS)]
    pub grid_cells: u64,
    /// .fv input, refined attenuation: sweep the fields this many levels finer than the
    /// finest level the view renders (down to level 0). At 0 a coarser view reads and sweeps
    /// less at each step, each coarse cell shading itself as a homogeneous block; 1 sweeps 8
    /// times the cells for 0.8 to 3.4 dB more on coarse views of the shipped CTs (BENCHMARKS.md,
    /// "Coarse views"); a large value always sweeps level 0.
    #[arg(long, default_value_t = 0)]
    pub field_finer: usize,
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
pub(crate) fn demo_args(output: &Path) -> RenderArgs {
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

pub(crate) fn parse_render(a: &RenderArgs) -> Result<RenderCmd> {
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
        .field_finer(a.field_finer)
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

/// The volume shipped in the binary for `fvtool demo` (bonsai CT, see data/README.md).
pub(crate) static DEMO_VOLUME: &[u8] = include_bytes!("../../../data/bonsai.nii.gz");

pub(crate) fn demo(output: PathBuf) -> Result<()> {
    let mut reader = volume::nifti_from_bytes(Path::new("bonsai.nii.gz (built in)"), DEMO_VOLUME)?;
    let vol = Volume::read_all(&mut reader)?;
    let mut job = parse_render(&demo_args(&output))?;
    job.input.label = "bonsai (built in)".into();
    run_render(&vol, &job)?;
    eprintln!("wrote {}", output.display());
    Ok(())
}

pub(crate) fn render_cmd(a: RenderArgs) -> Result<()> {
    let job = parse_render(&a)?;
    if job.input.is_fv() {
        return render_fv(&job);
    }
    if job.orbit.is_some() {
        bail!("--orbit renders .fv files (fvtool pack the volume first)");
    }
    if job.repeat.is_some() {
        bail!("--repeat renders .fv files (fvtool pack the volume first)");
    }
    let mut reader = job.input.open()?;
    let vol = Volume::read_all(reader.as_mut()).with_context(|| format!("reading {}", job.input.label))?;
    run_render(&vol, &job)
}

pub(crate) fn run_render(vol: &Volume, cmd: &RenderCmd) -> Result<()> {
    let t_all = Instant::now();
    let job = &cmd.job;
    let (lo, hi) = vol.range();
    let tf = cmd.tf.resolve(lo as f64, hi as f64).compile(vol.info.min_spacing())?;
    let pool = rayon::ThreadPoolBuilder::new().num_threads(job.threads).build()?;
    let mut stats = serde_json::Map::new();
    let rgb = pool.install(|| -> Result<Vec<f32>> {
        let t = Instant::now();
        let bar = if job.method == Method::Reference { ProgressBar::hidden() } else { progress_bar(26, "attenuation") };
        let img = job.render_volume(vol, &tf, &|done, _| bar.set_position(done))?;
        bar.finish_and_clear();
        stats.insert("seconds_render".into(), t.elapsed().as_secs_f64().into());
        stats.insert("voxels".into(), vol.info.voxel_count().into());
        Ok(img)
    })?;
    let img = RgbImage { width: job.width, height: job.height, data: rgb };
    write_image(&cmd.output, &img, cmd.png_depth)?;
    if let Some(f) = &cmd.float_out {
        write_float(f, &img)?;
    }
    stats.insert("seconds".into(), t_all.elapsed().as_secs_f64().into());
    stats.insert("peak_rss_bytes".into(), peak_rss_bytes().into());
    stats.insert("rss_anon_bytes".into(), rss_anon_bytes().into());
    stats.insert("method".into(), job.method.name().into());
    stats.insert("input".into(), cmd.input.label.clone().into());
    let json = serde_json::Value::Object(stats);
    if cmd.stats {
        eprintln!("{}", serde_json::to_string_pretty(&json)?);
    }
    if let Some(p) = &cmd.stats_json {
        freevoxel::store::write_atomic(p, serde_json::to_string_pretty(&json)?.as_bytes())
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}

/// Streams a packed file: level of detail, culling, the brick cache, loaders and workers.
pub(crate) fn render_fv(job: &RenderCmd) -> Result<()> {
    // Under mpirun the ranks come from MPI; otherwise --part, or the whole job.
    let cluster = crate::cluster::Cluster::join()?;
    let result = render_fv_ranks(job, cluster.as_ref());
    if let (Err(e), Some(c)) = (&result, &cluster) {
        // A rank that stops while others wait in a collective call would hang the job (and
        // MPI_Finalize with it): say why, then end every rank.
        eprintln!("fvtool: error: {e:#}");
        c.abort();
    }
    result
}

pub(crate) fn render_fv_ranks(cmd: &RenderCmd, cluster: Option<&crate::cluster::Cluster>) -> Result<()> {
    use freevoxel::render::stream::CachedFile;
    let t_all = Instant::now();
    let path = cmd.input.path.as_ref().context("no input")?;
    if cmd.job.method != Method::Freevoxel {
        return Err(freevoxel::JobError::MethodNeedsVolume(cmd.job.method.name()).into());
    }
    if cmd.input.raw.is_some() || cmd.input.spacing_override.is_some() {
        bail!("{}: a .fv file carries its own geometry; drop --dims, --dtype and --spacing", path.display());
    }
    let file = std::sync::Arc::new(FvFile::open(path)?);
    let info = freevoxel::store::format::volume_info(&file.header);
    let cache = CachedFile::new(file.clone(), cmd.job.cache_bytes);
    let part = match (cluster, cmd.part) {
        (Some(_), Some(_)) => bail!("--part and mpirun both share out the bricks: use one"),
        (Some(c), None) => c.part(),
        (None, p) => p.unwrap_or(Part::WHOLE),
    };
    let job = freevoxel::RenderJob { part, ..cmd.job.clone() };
    let root = cluster.is_none_or(|c| c.is_root());
    let frames = cmd.orbit.or(cmd.repeat).unwrap_or(1);
    let bar = if root { progress_bar(0, "render") } else { ProgressBar::hidden() };
    let b2 = bar.clone();
    let progress = freevoxel::render::stream::Progress(std::sync::Arc::new(move |done, total| {
        b2.set_length(total);
        b2.set_position(done);
    }));
    let opts = job.stream_options(Some(progress));
    let mut images = Vec::new();
    let mut frame_seconds = Vec::new();
    let mut last = None;
    let mut rank_stats = None;
    let mut spare_rgb: Vec<f32> = Vec::new();
    for i in 0..frames {
        let t = Instant::now();
        let camera = if cmd.orbit.is_some() { job.turntable_camera(&info, i, frames)? } else { job.camera(&info)? };
        bar.set_message(if frames > 1 { format!("frame {}/{frames}", i + 1) } else { "render".into() });
        let rendered = freevoxel::render::stream::render_stream(&cache, &camera, &opts).with_context(|| format!("rendering {}", path.display()));
        let (mut film, st) = match cluster {
            Some(c) => {
                // Every rank reaches this point, so no rank is left waiting on one that failed.
                let (film, st) = c.settle(rendered)?;
                rank_stats = c.gather_stats(&st, &cache.stats());
                match c.reduce(&film) {
                    Some(f) => (f, st),
                    None => {
                        last = Some(st);
                        continue;
                    }
                }
            }
            None => rendered?,
        };
        if cmd.part.is_some() {
            let key = job_key(&file, &camera, &opts);
            Partial { part, job: key, film }.write(&cmd.output)?;
            frame_seconds.push(t.elapsed().as_secs_f64());
            last = Some(st);
            continue;
        }
        // Into the last frame's image memory, when that was not kept.
        let mut data = std::mem::take(&mut spare_rgb);
        film.to_rgb_clearing_into(&mut data);
        let img = RgbImage { width: camera.width, height: camera.height, data };
        cache.keep_film(film.counts, true);
        frame_seconds.push(t.elapsed().as_secs_f64());
        if cmd.repeat.is_some() && i + 1 < frames {
            // Only the last of the repeated frames is written.
            spare_rgb = img.data;
        } else if frames == 1 || cmd.repeat.is_some() {
            write_image(&cmd.output, &img, cmd.png_depth)?;
            if let Some(f) = &cmd.float_out {
                write_float(f, &img)?;
            }
        } else if is_gif(&cmd.output) {
            images.push(img);
        } else {
            write_image(&numbered(&cmd.output, i, frames), &img, cmd.png_depth)?;
            spare_rgb = img.data;
        }
        last = Some(st);
    }
    bar.finish_and_clear();
    if !root {
        return Ok(());
    }
    if frames > 1 && is_gif(&cmd.output) {
        write_gif(&cmd.output, &images)?;
    }
    let st = last.expect("at least one frame");
    let cache_stats = cache.stats();
    let mut warm: Vec<f64> = frame_seconds.iter().skip(1).copied().collect();
    warm.sort_by(f64::total_cmp);
    let json = serde_json::json!({
        "input": cmd.input.label,
        "frames": frames,
        "bricks_considered": st.bricks_considered,
        "bricks_rendered": st.bricks_rendered,
        "bricks_culled": st.bricks_culled,
        "bricks_per_level": st.bricks_per_level,
        "blocks_splatted": st.blocks_splatted,
        "blocks_occluded": st.blocks_occluded,
        "planes_requested": st.planes_requested,
        "cache_hits": cache_stats.hits,
        "cache_misses": cache_stats.misses,
        "cache_evictions": cache_stats.evictions,
        "cache_peak_bytes": cache_stats.peak_bytes,
        "bytes_read": cache_stats.bytes_read,
        "bytes_decoded": cache_stats.bytes_decoded,
        "grid_bricks": st.grid_bricks,
        "grid_bricks_left_out": st.grid_bricks_left_out,
        "grid_level": st.grid_level,
        "grid_slabs": st.grid_slabs,
        "seconds_select": st.seconds_select,
        "seconds_refine_read": st.seconds_refine_read,
        "seconds_refine_sweep": st.seconds_refine_sweep,
        "seconds_render": st.seconds_render,
        "seconds_first_frame": frame_seconds[0],
        "seconds_warm_frame_median": warm.get(warm.len() / 2).copied(),
        "seconds": t_all.elapsed().as_secs_f64(),
        "peak_rss_bytes": peak_rss_bytes(),
        "rss_anon_bytes": rss_anon_bytes(),
        "part": part,
        "ranks": rank_stats,
    });
    if cmd.stats {
        eprintln!("{}", serde_json::to_string_pretty(&json)?);
    }
    if let Some(p) = &cmd.stats_json {
        freevoxel::store::write_atomic(p, serde_json::to_string_pretty(&json)?.as_bytes()).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}

/// A key for everything that shapes a partial image (the file's content, the camera, the
/// splatting and level-of-detail settings), so that partials of different jobs are not summed.
pub(crate) fn job_key(file: &FvFile, camera: &Camera, opts: &StreamOptions) -> u64 {
    let text = format!("{:016x} {camera:?} {:?} {:?} {:?}", file.content_key(), opts.splat, opts.lod, opts.distribution);
    xxhash_rust::xxh3::xxh3_64(text.as_bytes())
}
