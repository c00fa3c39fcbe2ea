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
            .memory_budget(a.memory_mb << 20)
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
