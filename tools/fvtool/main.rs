//! `fvtool`: the command line. Thin glue: parse and validate flags into a plain render job,
//! show progress, print results. The library does the work.

#![allow(rustdoc::broken_intra_doc_links, reason = "flag docs are clap's help text, where brackets mean optional parts")]

mod args;
mod balance;
mod cluster;
mod pack;

use anyhow::{bail, Context, Result};
use args::{Cli, Command, CompareArgs, RenderArgs};
use clap::Parser;
use freevoxel::Method;
use freevoxel::cluster::partial::{composite, Partial};
use freevoxel::cluster::partition::Part;
use freevoxel::judge::metrics;
use freevoxel::model::volume::{self, Volume};
use freevoxel::render::camera::Camera;
use freevoxel::render::stream::StreamOptions;
use freevoxel::store::image::{read_image, write_image, PngDepth, RgbImage};
use freevoxel::store::reader::FvFile;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The volume shipped in the binary for `fvtool demo` (bonsai CT, see data/README.md).
static DEMO_VOLUME: &[u8] = include_bytes!("../../data/bonsai.nii.gz");

fn main() {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Demo(a) => demo(a.output),
        Command::Render(a) => render_cmd(*a),
        Command::Compare(a) => compare_cmd(a),
        Command::Composite(a) => composite_cmd(a),
        Command::Balance(a) => balance::balance_cmd(a),
        Command::Bench(a) => bench_cmd(a),
        Command::Pack(a) => pack::pack_cmd(*a),
        Command::Info(a) => pack::info_cmd(a),
        Command::Verify(a) => pack::verify_cmd(a),
        Command::Synth(a) => pack::synth_cmd(a),
        Command::Convert(a) => pack::convert_cmd(*a),
    };
    if let Err(e) = result {
        eprintln!("fvtool: error: {e}");
        // Library errors repeat their source in their own message; print each cause once.
        let mut last = e.to_string();
        for cause in e.chain().skip(1) {
            let text = cause.to_string();
            if !last.contains(&text) {
                eprintln!("  caused by: {text}");
            }
            last = text;
        }
        std::process::exit(1);
    }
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

fn demo(output: PathBuf) -> Result<()> {
    let mut reader = volume::nifti_from_bytes(Path::new("bonsai.nii.gz (built in)"), DEMO_VOLUME)?;
    let vol = Volume::read_all(&mut reader)?;
    let mut job = args::parse_render(&args::demo_args(&output))?;
    job.input.label = "bonsai (built in)".into();
    run_render(&vol, &job)?;
    eprintln!("wrote {}", output.display());
    Ok(())
}

fn render_cmd(a: RenderArgs) -> Result<()> {
    let job = args::parse_render(&a)?;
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

fn run_render(vol: &Volume, cmd: &args::RenderCmd) -> Result<()> {
    let t_all = Instant::now();
    let job = &cmd.job;
    let (lo, hi) = vol.range();
    let tf = cmd.tf.resolve(lo as f64, hi as f64).compile(vol.info.min_spacing())?;
    let camera = job.camera(&vol.info)?;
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
    let img = RgbImage { width: camera.width, height: camera.height, data: rgb };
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
fn render_fv(job: &args::RenderCmd) -> Result<()> {
    // Under mpirun the ranks come from MPI; otherwise --part, or the whole job.
    let cluster = cluster::Cluster::join()?;
    let result = render_fv_ranks(job, cluster.as_ref());
    if let (Err(e), Some(c)) = (&result, &cluster) {
        // A rank that stops while others wait in a collective call would hang the job (and
        // MPI_Finalize with it): say why, then end every rank.
        eprintln!("fvtool: error: {e:#}");
        c.abort();
    }
    result
}

fn render_fv_ranks(cmd: &args::RenderCmd, cluster: Option<&cluster::Cluster>) -> Result<()> {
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

/// The benchmark's datasets: name, file under --data (None: built in or synthetic), preset.
const BENCH_DATASETS: [(&str, Option<&str>, &str); 6] = [
    ("synthetic", None, "ramp"),
    ("bonsai", None, "ct8"),
    ("engine", Some("engine.nhdr"), "ct8"),
    ("cranium", Some("cranium.nhdr"), "ct-bone"),
    ("mni152", Some("mni152_t1.nii.gz"), "mri"),
    ("vhf_pelvis", Some("vhf_pelvis.nhdr"), "ct-bone"),
];

fn bench_cmd(a: args::BenchArgs) -> Result<()> {
    use freevoxel::judge::bench;
    use freevoxel::model::tf::TransferFunction;
    if a.replot {
        let given: Vec<&str> = [("--quick", a.quick), ("--datasets", a.datasets.is_some()), ("--size", a.size.is_some()), ("--runs", a.runs.is_some()), ("--direction-orders", a.direction_orders.is_some())].into_iter().filter(|f| f.1).map(|f| f.0).collect();
        if !given.is_empty() {
            bail!("--replot renders nothing, so {} would be ignored: leave {} out", given.join(", "), if given.len() > 1 { "them" } else { "it" });
        }
        let read = |name: &str| std::fs::read_to_string(a.output.join(name)).with_context(|| format!("--replot: reading {}", a.output.join(name).display()));
        let results = bench::Results::from_csv(&read("results.csv")?, &read("sources.csv")?).map_err(anyhow::Error::msg)?;
        for (name, chart) in results.charts() {
            chart.write(&a.output.join(&name)).map_err(anyhow::Error::msg)?;
            eprintln!("wrote {}", a.output.join(&name).display());
        }
        return Ok(());
    }
    let names: Vec<String> = match &a.datasets {
        Some(list) => list.split(',').map(|s| s.trim().to_string()).collect(),
        None if a.quick => vec!["synthetic".into(), "bonsai".into()],
        None => BENCH_DATASETS.iter().map(|d| d.0.to_string()).collect(),
    };
    let work = a.output.join(".work");
    let mut cfg = if a.quick { bench::Config::quick(work.clone()) } else { bench::Config::full(work.clone()) };
    if let Some(s) = a.size {
        if s == 0 || s > 4096 {
            bail!("--size {s}: between 1 and 4096");
        }
        cfg.size = s;
    }
    if let Some(r) = a.runs {
        if r == 0 || r > 100 {
            bail!("--runs {r}: between 1 and 100");
        }
        cfg.runs = r;
    }
    if let Some(list) = &a.direction_orders {
        cfg.direction_orders = if list == "none" {
            Vec::new()
        } else {
            list.split(',')
                .map(|s| match s.trim().parse::<usize>() {
                    Ok(m) if (2..=4).contains(&m) => Ok(m),
                    _ => Err(anyhow::anyhow!("--direction-orders: '{s}' is not an order from 2 to 4 (or 'none')")),
                })
                .collect::<Result<_>>()?
        };
    }
    let mut views = bench::standard_views();
    if a.quick {
        views.retain(|v| ["lattice", "off-22.5", "persp-22.5", "lit-22.5"].contains(&v.name.as_str()));
    }
    std::fs::create_dir_all(&a.output).with_context(|| format!("creating {}", a.output.display()))?;
    let mut datasets = Vec::new();
    for name in &names {
        let &(_, file, preset) = BENCH_DATASETS.iter().find(|d| d.0 == name).with_context(|| {
            format!("--datasets: no dataset {name:?} (choose from {})", BENCH_DATASETS.iter().map(|d| d.0).collect::<Vec<_>>().join(", "))
        })?;
        let vol = match (name.as_str(), file) {
            ("synthetic", _) => {
                let n = if a.quick { 40 } else { 64 };
                Volume::read_all(&mut freevoxel::model::synth::Synth::new(freevoxel::model::synth::SynthKind::MarschnerLobb, n)?)?
            }
            ("bonsai", _) => Volume::read_all(&mut volume::nifti_from_bytes(Path::new("bonsai.nii.gz (built in)"), DEMO_VOLUME)?)?,
            (_, Some(f)) => {
                let path = a.data.join(f);
                volume::load_volume(&path, None).with_context(|| format!("dataset {name}: reading {} (give the folder with --data)", path.display()))?
            }
            _ => unreachable!("every dataset has a source"),
        };
        let (lo, hi) = vol.range();
        let tf = TransferFunction::preset(preset)?.resolve(lo as f64, hi as f64).compile(vol.info.min_spacing())?;
        datasets.push(bench::Dataset { name: name.clone(), volume: vol, tf });
    }
    let steps = datasets.len() as u64 * (2 * views.len() as u64 + 2);
    let bar = progress_bar(steps, "bench");
    let t = Instant::now();
    // Without a terminal (a log file, CI) the bar is hidden: print the steps instead.
    let log = !std::io::IsTerminal::is_terminal(&std::io::stderr());
    let results = bench::run(&datasets, &views, &cfg, &|msg| {
        bar.inc(1);
        bar.set_message(msg.to_string());
        if log {
            eprintln!("[{:>6.0} s] {msg}", t.elapsed().as_secs_f64());
        }
    });
    bar.finish_and_clear();
    let _ = std::fs::remove_dir_all(&work);
    let results = results.map_err(anyhow::Error::msg)?;
    let write = |name: &str, bytes: &[u8]| freevoxel::store::write_atomic(&a.output.join(name), bytes).with_context(|| format!("writing {name}"));
    write("results.csv", results.csv().as_bytes())?;
    write("sources.csv", results.sources_csv().as_bytes())?;
    write("packs.json", serde_json::to_string_pretty(&results.packs)?.as_bytes())?;
    let mut report = format!("# LOD-quality benchmark ({})\n\n", if a.quick { "quick" } else { "full" });
    report.push_str(&results.markdown(&cfg));
    let _ = std::fmt::Write::write_fmt(&mut report, format_args!("\n{} images in {:.0} s.\n", results.rows.len(), t.elapsed().as_secs_f64()));
    write("report.md", report.as_bytes())?;
    for (name, chart) in results.charts() {
        chart.write(&a.output.join(&name)).map_err(anyhow::Error::msg)?;
    }
    eprintln!("wrote results.csv, sources.csv, report.md and charts in {} ({} images, {:.0} s)", a.output.display(), results.rows.len(), t.elapsed().as_secs_f64());
    Ok(())
}

/// A key for everything that shapes a partial image (the file's content, the camera, the
/// splatting and level-of-detail settings), so that partials of different jobs are not summed.
fn job_key(file: &FvFile, camera: &Camera, opts: &StreamOptions) -> u64 {
    let text = format!("{:016x} {camera:?} {:?} {:?} {:?}", file.content_key(), opts.splat, opts.lod, opts.distribution);
    xxhash_rust::xxh3::xxh3_64(text.as_bytes())
}

fn composite_cmd(a: args::CompositeArgs) -> Result<()> {
    let parts = a.parts.iter().map(|p| Ok((p.clone(), Partial::read(p)?))).collect::<Result<Vec<_>>>()?;
    let film = composite(&parts)?;
    let img = RgbImage { width: film.width, height: film.height, data: film.to_rgb() };
    write_image(&a.output, &img, if a.png16 { PngDepth::Sixteen } else { PngDepth::Eight })?;
    if let Some(f) = &a.float_out {
        write_float(f, &img)?;
    }
    eprintln!("wrote {} from {} partial images", a.output.display(), parts.len());
    Ok(())
}

fn is_gif(p: &Path) -> bool {
    p.extension().is_some_and(|e| e.eq_ignore_ascii_case("gif"))
}

/// `turn.png` -> `turn_007.png`.
fn numbered(p: &Path, i: usize, n: usize) -> std::path::PathBuf {
    let digits = (n - 1).max(1).to_string().len();
    let stem = p.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
    let ext = p.extension().map(|e| e.to_string_lossy().to_string()).unwrap_or_else(|| "png".into());
    p.with_file_name(format!("{stem}_{i:0digits$}.{ext}"))
}

fn write_gif(path: &Path, frames: &[RgbImage]) -> Result<()> {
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

fn write_float(path: &Path, img: &RgbImage) -> Result<()> {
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

fn load_any_image(p: &Path) -> Result<RgbImage> {
    let ext = p.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
    if ext == "exr" {
        let img = image::open(p).with_context(|| format!("reading {}", p.display()))?.to_rgb32f();
        return Ok(RgbImage { width: img.width() as usize, height: img.height() as usize, data: img.into_raw() });
    }
    Ok(read_image(p)?)
}

fn compare_cmd(a: CompareArgs) -> Result<()> {
    let (x, y) = (load_any_image(&a.a)?, load_any_image(&a.b)?);
    if (x.width, x.height) != (y.width, y.height) {
        return Err(metrics::SizeMismatch(x.width, x.height, y.width, y.height).into());
    }
    let m = metrics::compare(&x.data, &y.data, x.width, x.height);
    if a.json {
        let psnr = if m.psnr.is_finite() { serde_json::json!(m.psnr) } else { serde_json::json!("inf") };
        println!("{}", serde_json::json!({"rmse": m.rmse, "psnr": psnr, "ssim": m.ssim, "flip": m.flip}));
    } else {
        println!("rmse {:.6}  psnr {:.2} dB  ssim {:.5}  flip {:.5}", m.rmse, m.psnr, m.ssim, m.flip);
    }
    Ok(())
}
