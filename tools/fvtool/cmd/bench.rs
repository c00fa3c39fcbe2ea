//! `fvtool bench`: the LOD-quality benchmark (run time against error).

use crate::cli::progress_bar;
use crate::cmd::render::DEMO_VOLUME;
use anyhow::{bail, Context, Result};
use clap::Args;
use freevoxel::model::volume::{self, Volume};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Args)]
pub struct BenchArgs {
    /// A small run (the synthetic volume and bonsai at half resolution; lattice, 22.5 degrees
    /// off orthographic, perspective and lit; 128^2): under a minute.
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

/// The benchmark's datasets: name, file under --data (None: built in or synthetic), preset.
pub(crate) const BENCH_DATASETS: [(&str, Option<&str>, &str); 6] = [
    ("synthetic", None, "ramp"),
    ("bonsai", None, "ct8"),
    ("engine", Some("engine.nhdr"), "ct8"),
    ("cranium", Some("cranium.nhdr"), "ct-bone"),
    ("mni152", Some("mni152_t1.nii.gz"), "mri"),
    ("vhf_pelvis", Some("vhf_pelvis.nhdr"), "ct-bone"),
];

pub(crate) fn bench_cmd(a: BenchArgs) -> Result<()> {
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
            ("bonsai", _) => {
                let v = Volume::read_all(&mut volume::nifti_from_bytes(Path::new("bonsai.nii.gz (built in)"), DEMO_VOLUME)?)?;
                if a.quick { v.halved() } else { v }
            }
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
