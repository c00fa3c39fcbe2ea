//! `fvtool balance`: the paper's figure 8 from the real selection. For random viewpoints, the
//! LOD selection and culling of `fvtool render` pick the bricks; each is charged to the rank
//! that owns it under the static distribution (`partition::owner`), with its work (blocks
//! splatted) and its bytes (the voxel frame and the direction planes the view reads). The
//! slowest rank bounds the frame, so the speedup a rank count allows is total / max.

use anyhow::{bail, Context, Result};
use clap::Args;
use freevoxel::cluster::partition::{Assignment, Distribution};
use freevoxel::judge::chart::{Chart, Mark};
use freevoxel::render::camera::Camera;
use freevoxel::render::lod::{select, LodOptions};
use freevoxel::render::{FrameContext, SplatOptions};
use freevoxel::store::reader::FvFile;
use glam::DVec3;
use rayon::prelude::*;
use std::fmt::Write as _;
use std::path::PathBuf;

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

pub(crate) fn balance_cmd(a: BalanceArgs) -> Result<()> {
    let ranks: Vec<u32> = a
        .ranks
        .split(',')
        .map(|s| s.trim().parse::<u32>().ok().filter(|&r| (1..=1 << 20).contains(&r)).with_context(|| format!("--ranks: {s:?} is not a rank count from 1 to 2^20")))
        .collect::<Result<_>>()?;
    if a.views == 0 || a.views > 100_000 {
        bail!("--views {}: between 1 and 100000", a.views);
    }
    if a.size == 0 || a.size > 16384 {
        bail!("--size {}: between 1 and 16384", a.size);
    }
    if !(a.zoom.is_finite() && a.zoom > 0.0) {
        bail!("--zoom {}: must be a positive number", a.zoom);
    }
    let file = FvFile::open(&a.input)?;
    let info = freevoxel::store::format::volume_info(&file.header);
    // Work per brick: its non-empty blocks (what the workers splat).
    let bar = crate::cli::progress_bar(file.entries.len() as u64, "count");
    let blocks: Vec<u64> = (0..file.entries.len() as u64)
        .into_par_iter()
        .map(|b| {
            bar.inc(1);
            if file.entries[b as usize].is_empty() {
                return Ok(0);
            }
            Ok(file.voxels(b)?.active().len() as u64)
        })
        .collect::<Result<_, freevoxel::store::reader::ReadError>>()?;
    bar.finish_and_clear();
    let lod = LodOptions { lod_pixels: a.lod_pixels, occlusion: a.occlusion };
    let splat = SplatOptions::default();
    const DEALS: [(Distribution, &str); 2] = [(Distribution::Weighted, "weighted"), (Distribution::RoundRobin, "round-robin")];
    let deals: Vec<Vec<Assignment>> = DEALS.iter().map(|&(d, _)| ranks.iter().map(|&r| Assignment::new(&file.layout, &file.entries, r, d)).collect()).collect();
    let mut csv = String::from("view,azimuth,elevation,distribution,ranks,bricks,blocks_total,blocks_max,blocks_mean,imbalance,speedup_blocks,bytes_total,bytes_max,speedup_bytes\n");
    // Per rank count, per view: the speedup allowed by blocks and by bytes.
    let mut speedups: Vec<Vec<Vec<(f64, f64)>>> = vec![vec![Vec::new(); ranks.len()]; DEALS.len()];
    let mut rng = a.seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    let mut uniform = move || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        (rng >> 11) as f64 / (1u64 << 53) as f64
    };
    let bar = crate::cli::progress_bar(a.views as u64, "views");
    for v in 0..a.views {
        // Uniform over the sphere: azimuth uniform, sin(elevation) uniform.
        let azimuth = 360.0 * uniform() - 180.0;
        let elevation = (2.0 * uniform() - 1.0).asin().to_degrees();
        let cam = Camera::orbit(&info, azimuth, elevation, a.zoom, a.perspective.then_some(30.0), a.size, a.size);
        let ctx = FrameContext::for_volume(&info, &cam, &splat, file.header.directions, &|_| 0.0)?;
        let sel = select(&file, &cam, &ctx, &lod);
        let mut dirs = Vec::new();
        let cost: Vec<(u64, u64, u64)> = sel
            .bricks
            .iter()
            .map(|&b| {
                let e = &file.entries[b as usize];
                let (l, c) = file.layout.brick_at(b);
                let (lo, hi) = freevoxel::render::lod::brick_box(&file.layout, l, c);
                let centre = DVec3::from_array([0, 1, 2].map(|k| info.origin[k] + (lo[k] + hi[k]) / 2.0 * info.spacing[k]));
                dirs.clear();
                ctx.directions_at(centre, &mut dirs);
                dirs.sort_unstable();
                dirs.dedup();
                let bytes = e.frames[0].len as u64 + dirs.iter().map(|&d| e.frames[1 + d].len as u64).sum::<u64>();
                (b, blocks[b as usize], bytes)
            })
            .collect();
        let (blocks_total, bytes_total) = cost.iter().fold((0, 0), |(x, y), c| (x + c.1, y + c.2));
        for (j, (_, dname)) in DEALS.iter().enumerate() {
            for (k, &r) in ranks.iter().enumerate() {
                let mut per = vec![(0u64, 0u64); r as usize];
                for &(b, n, by) in &cost {
                    let o = deals[j][k].owner(b) as usize;
                    per[o].0 += n;
                    per[o].1 += by;
                }
                let max_blocks = per.iter().map(|p| p.0).max().unwrap_or(0);
                let max_bytes = per.iter().map(|p| p.1).max().unwrap_or(0);
                let mean = blocks_total as f64 / r as f64;
                let ratio = |t: u64, m: u64| if m == 0 { r as f64 } else { t as f64 / m as f64 };
                let (sb, sy) = (ratio(blocks_total, max_blocks), ratio(bytes_total, max_bytes));
                speedups[j][k].push((sb, sy));
                let imbalance = if mean > 0.0 { max_blocks as f64 / mean } else { 1.0 };
                writeln!(csv, "{v},{azimuth:.3},{elevation:.3},{dname},{r},{},{blocks_total},{max_blocks},{mean:.1},{imbalance:.4},{sb:.3},{bytes_total},{max_bytes},{sy:.3}", cost.len())?;
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    std::fs::create_dir_all(&a.output).with_context(|| format!("creating {}", a.output.display()))?;
    freevoxel::store::write_atomic(&a.output.join("balance.csv"), csv.as_bytes())?;
    let quantile = |v: &mut Vec<f64>, q: f64| {
        v.sort_by(f64::total_cmp);
        v[((v.len() - 1) as f64 * q).round() as usize]
    };
    let name = a.input.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
    let mut md = format!(
        "Static distribution of `{name}`: {} random {} views at {}x{}, --lod-pixels {}, --occlusion {}.\n\
         Speedup = total work / the busiest rank's work (blocks splatted; bytes read); median, 5th \
         percentile and worst over the views.\n\n\
         | ranks | weighted: median | 5th pct | worst | by bytes, median | round-robin: median | 5th pct | worst | by bytes, median |\n|---|---|---|---|---|---|---|---|---|\n",
        a.views,
        if a.perspective { "perspective" } else { "orthographic" },
        a.size,
        a.size,
        a.lod_pixels,
        a.occlusion
    );
    let top = *ranks.iter().max().unwrap() as f64;
    let mut chart = Chart::new(&format!("Speedup the static distribution allows ({name}, {} views)", a.views), "ranks", "speedup (total / busiest rank)");
    chart.add("ideal", vec![(0.0, 0.0), (top, top)], Mark::Dashed);
    let mut curves = vec![(Vec::new(), Vec::new()); DEALS.len()];
    for (k, &r) in ranks.iter().enumerate() {
        write!(md, "| {r} ")?;
        for (j, curve) in curves.iter_mut().enumerate() {
            let mut s: Vec<f64> = speedups[j][k].iter().map(|x| x.0).collect();
            let mut y: Vec<f64> = speedups[j][k].iter().map(|x| x.1).collect();
            let (m, q5, mn) = (quantile(&mut s, 0.5), quantile(&mut s, 0.05), quantile(&mut s, 0.0));
            write!(md, "| {m:.1} | {q5:.1} | {mn:.1} | {:.1} ", quantile(&mut y, 0.5))?;
            curve.0.push((r as f64, m));
            curve.1.push((r as f64, mn));
        }
        md.push_str("|\n");
    }
    for ((_, dname), (med, worst)) in DEALS.iter().zip(curves) {
        chart.add(&format!("{dname}: median"), med, Mark::LinePoints).add(&format!("{dname}: worst view"), worst, Mark::LinePoints);
    }
    freevoxel::store::write_atomic(&a.output.join("balance.md"), md.as_bytes())?;
    chart.write(&a.output.join("balance.png")).map_err(anyhow::Error::msg)?;
    print!("{md}");
    eprintln!("wrote balance.csv, balance.md, balance.png in {}", a.output.display());
    Ok(())
}
