//! `fvtool pack`: a volume and a transfer function into a `.fv` file.

use crate::cli::{parse_input, peak_rss_bytes, progress_bar, InputArgs};
use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use freevoxel::model::directions::Set;
use freevoxel::model::tf::TransferFunction;
use freevoxel::store::format::{Filter, Quant};
use freevoxel::store::pack::{pack, PackOptions};
use std::path::PathBuf;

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
    /// Memory (MiB) the attenuation sweeps plan for; less means more passes over the scratch file
    /// (and the directions' frames in another order in the file, the same content). Default 512,
    /// or half the memory limit of the process's control group where that is less.
    #[arg(long)]
    pub memory_mb: Option<u64>,
    /// Worker threads (0: all cores).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Print a JSON report on stdout.
    #[arg(long)]
    pub json: bool,
}

/// The sweeps' memory budget in bytes: the user's, else 512 MiB or half the control group's
/// memory limit, whichever is less (a pack under a limit then fits it without a flag).
fn memory_budget(user_mb: Option<u64>) -> u64 {
    const DEFAULT: u64 = 512 << 20;
    if let Some(mb) = user_mb {
        return mb << 20;
    }
    match cgroup_memory_limit() {
        Some(limit) if limit / 2 < DEFAULT => {
            let budget = (limit / 2).max(16 << 20);
            eprintln!("note: a memory limit of {} MiB: the attenuation sweeps plan for {} MiB (--memory-mb to choose)", limit >> 20, budget >> 20);
            budget
        }
        _ => DEFAULT,
    }
}

/// The tightest memory limit over this process's control group and its ancestors (cgroup v1's
/// memory.limit_in_bytes, v2's memory.max), if any.
fn cgroup_memory_limit() -> Option<u64> {
    let groups = std::fs::read_to_string("/proc/self/cgroup").ok()?;
    let mut best: Option<u64> = None;
    for line in groups.lines() {
        let mut parts = line.splitn(3, ':');
        let (_, controllers, path) = (parts.next()?, parts.next()?, parts.next()?);
        let (root, file) = match controllers {
            "" => ("/sys/fs/cgroup", "memory.max"),
            c if c.split(',').any(|k| k == "memory") => ("/sys/fs/cgroup/memory", "memory.limit_in_bytes"),
            _ => continue,
        };
        let mut dir = std::path::PathBuf::from(format!("{root}{path}"));
        loop {
            if let Some(v) = std::fs::read_to_string(dir.join(file)).ok().and_then(|t| t.trim().parse::<u64>().ok()) {
                // cgroup v1 writes "no limit" as a number near 2^63.
                if v < 1 << 60 {
                    best = Some(best.map_or(v, |b| b.min(v)));
                }
            }
            if dir.as_os_str().len() <= root.len() || !dir.pop() {
                break;
            }
        }
    }
    best
}

pub(crate) fn pack_cmd(a: PackArgs) -> Result<()> {
    let input = parse_input(&a.input)?;
    if input.is_fv() {
        bail!("{}: already a .fv file", input.label);
    }
    let tf = TransferFunction::from_arg(&a.tf).with_context(|| format!("--tf {}", a.tf))?;
    let pool = rayon::ThreadPoolBuilder::new().num_threads(a.threads).build()?;
    pool.install(|| -> Result<()> {
        let tf = if tf.relative {
            // A relative transfer function needs the data range: one more streaming pass.
            let mut r = input.open()?;
            let info = r.info().clone();
            let bar = progress_bar(info.dims[2] as u64, "range");
            let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
            let mut slab = vec![0f32; info.slice_len()];
            for z in 0..info.dims[2] {
                r.read_slices(&mut slab).with_context(|| format!("reading {}", input.label))?;
                for &v in &slab {
                    lo = lo.min(v);
                    hi = hi.max(v);
                }
                bar.set_position(z as u64 + 1);
            }
            bar.finish_and_clear();
            tf.resolve(lo as f64, hi as f64)
        } else {
            tf
        };
        let mut reader = input.open()?;
        let ctf = tf.compile(reader.info().min_spacing())?;
        let opts = PackOptions::builder()
            .brick(a.brick)
            .quant(match a.quant {
                QuantArg::U8 => Quant::U8,
                QuantArg::U16 => Quant::U16,
            })
            .filter(match a.filter {
                FilterArg::Geometric => Filter::Geometric,
                FilterArg::Energy => Filter::EnergyPreserving,
            })
            .zstd_level(a.zstd_level)
            .memory_budget(memory_budget(a.memory_mb))
            .directions(Set::of_order(a.direction_order as usize).expect("clap checks the range"))
            .classify_samples(a.classify_samples as usize)
            .build()?;
        let bar = progress_bar(4 * reader.info().dims[2] as u64, "pack");
        let report = pack(reader.as_mut(), &ctf, &a.output, &opts, &|done, total| {
            bar.set_length(total);
            bar.set_position(done);
        })
        .with_context(|| format!("packing {} into {}", input.label, a.output.display()))?;
        bar.finish_and_clear();
        let mvps = report.voxels as f64 / report.seconds / 1e6;
        if a.json {
            let mut v = serde_json::to_value(&report)?;
            v["voxels_per_second"] = mvps.mul_add(1e6, 0.0).into();
            v["peak_rss_bytes"] = peak_rss_bytes().into();
            println!("{v}");
        } else {
            eprintln!(
                "packed {} voxels into {} ({} bricks, {} empty, {:.2} bytes per voxel) in {:.2} s: {:.1} M voxels/s, peak RSS {:.0} MiB",
                report.voxels,
                a.output.display(),
                report.bricks,
                report.empty_bricks,
                report.file_bytes as f64 / report.voxels as f64,
                report.seconds,
                mvps,
                peak_rss_bytes() as f64 / 1048576.0
            );
        }
        Ok(())
    })
}
