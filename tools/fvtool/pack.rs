//! `fvtool pack`, `info`, `verify` and `synth`.

use crate::args::{parse_input, ConvertArgs, FileArgs, FilterArg, PackArgs, QuantArg, SynthArgs};
use crate::{peak_rss_bytes, progress_bar};
use anyhow::{anyhow, bail, Context, Result};
use freevoxel::model::synth::{Synth, SynthKind};
use freevoxel::model::tf::TransferFunction;
use freevoxel::model::directions::Set;
use freevoxel::store::format::{Filter, Quant};
use freevoxel::store::pack::{pack, PackOptions};
use freevoxel::store::reader::FvFile;

pub fn pack_cmd(a: PackArgs) -> Result<()> {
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
        let opts = PackOptions {
            brick: a.brick,
            quant: match a.quant {
                QuantArg::U8 => Quant::U8,
                QuantArg::U16 => Quant::U16,
            },
            filter: match a.filter {
                FilterArg::Geometric => Filter::Geometric,
                FilterArg::Energy => Filter::EnergyPreserving,
            },
            zstd_level: a.zstd_level,
            memory_budget: a.memory_mb << 20,
            directions: Set::of_order(a.direction_order as usize).expect("clap checks the range"),
            classify_samples: a.classify_samples as usize,
        };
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

pub fn info_cmd(a: FileArgs) -> Result<()> {
    let f = FvFile::open(&a.file)?;
    let h = &f.header;
    let voxels = h.dims.iter().map(|&d| d as u64).product::<u64>();
    let mut levels = Vec::new();
    let (mut voxel_bytes, mut dir_bytes, mut raw_bytes) = (0u64, 0u64, 0u64);
    for l in 0..f.layout.levels() {
        let range = f.layout.level_start[l] as usize..f.layout.level_start[l + 1] as usize;
        let entries = &f.entries[range];
        let empty = entries.iter().filter(|e| e.is_empty()).count();
        let vb: u64 = entries.iter().map(|e| e.frames[0].len as u64).sum();
        let db: u64 = entries.iter().map(|e| e.frames[1..].iter().map(|r| r.len as u64).sum::<u64>()).sum();
        let full = (entries.len() - empty) as u64;
        raw_bytes += full * (0..h.frames_per_brick()).map(|k| h.frame_len(k) as u64).sum::<u64>();
        voxel_bytes += vb;
        dir_bytes += db;
        let d = f.layout.level_dims[l];
        levels.push(serde_json::json!({
            "level": l, "blocks": d, "bricks": entries.len(), "empty_bricks": empty,
            "voxel_frame_bytes": vb, "direction_frame_bytes": db,
        }));
    }
    let file_bytes = f.file_len();
    let json = serde_json::json!({
        "file": a.file.display().to_string(),
        "dims": h.dims, "spacing": h.spacing, "origin": h.origin,
        "levels": h.levels, "brick_size": h.brick, "bricks": h.brick_count,
        "empty_bricks": f.entries.iter().filter(|e| e.is_empty()).count(),
        "quantisation": format!("{:?}", h.quant).to_lowercase(),
        "filter": format!("{:?}", h.filter).to_lowercase(),
        "direction_order": h.directions.order(), "directions": h.directions.count(),
        "tf": f.tf,
        "classify_samples": f.classify_samples,
        "file_bytes": file_bytes,
        "bytes_per_voxel": file_bytes as f64 / voxels as f64,
        "voxel_frame_bytes": voxel_bytes, "direction_frame_bytes": dir_bytes,
        "compression_ratio": if voxel_bytes + dir_bytes > 0 { raw_bytes as f64 / (voxel_bytes + dir_bytes) as f64 } else { 0.0 },
        "per_level": levels,
    });
    if a.json {
        println!("{json}");
    } else {
        println!("{}: {}x{}x{} voxels, spacing {:?}", a.file.display(), h.dims[0], h.dims[1], h.dims[2], h.spacing);
        println!("  {} levels of {}^3-block bricks, {} directions (order {}), attenuation {:?}, filter {:?}, zstd", h.levels, h.brick, h.directions.count(), h.directions.order(), h.quant, h.filter);
        println!("  classified with {} transfer-function sample(s) per axis over each voxel", f.classify_samples);
        println!("  {} bytes: {:.3} bytes per voxel (the paper stores 27), compression {:.1}x", file_bytes, json["bytes_per_voxel"].as_f64().unwrap(), json["compression_ratio"].as_f64().unwrap());
        println!("  frames: voxels {} bytes, directions {} bytes", voxel_bytes, dir_bytes);
        println!("  level  blocks             bricks  empty  voxel-bytes  direction-bytes");
        for l in &levels {
            let b = &l["blocks"];
            println!(
                "  {:>5}  {:>18}  {:>6}  {:>5}  {:>11}  {:>15}",
                l["level"], format!("{}x{}x{}", b[0], b[1], b[2]), l["bricks"], l["empty_bricks"], l["voxel_frame_bytes"], l["direction_frame_bytes"]
            );
        }
    }
    Ok(())
}

pub fn verify_cmd(a: FileArgs) -> Result<()> {
    let f = FvFile::open(&a.file)?;
    let frames = f.verify()?;
    if a.json {
        println!("{}", serde_json::json!({"ok": true, "frames": frames}));
    } else {
        println!("{}: ok, {} bricks, {} frames verified", a.file.display(), f.entries.len(), frames);
    }
    Ok(())
}

pub fn synth_cmd(a: SynthArgs) -> Result<()> {
    let kind = SynthKind::parse(&a.kind).ok_or_else(|| anyhow!("unknown synthetic kind '{}' (known: {})", a.kind, SynthKind::NAMES))?;
    if a.size == 0 || a.size > 10240 {
        bail!("--size {}: must be between 1 and 10240", a.size);
    }
    let mut s = Synth::new(kind, a.size)?;
    let bar = progress_bar(a.size as u64, "synth");
    freevoxel::store::write_nrrd(&a.output, &mut s, &|d, _| bar.set_position(d)).with_context(|| format!("writing {}", a.output.display()))?;
    bar.finish_and_clear();
    eprintln!("wrote {} and its .raw", a.output.display());
    Ok(())
}

pub fn convert_cmd(a: ConvertArgs) -> Result<()> {
    let input = parse_input(&a.input)?;
    if input.is_fv() {
        bail!("{}: a .fv file holds attenuation, not the scalar volume", input.label);
    }
    let mut r = input.open()?;
    let bar = progress_bar(r.info().dims[2] as u64, "convert");
    freevoxel::store::write_nrrd(&a.output, r.as_mut(), &|d, _| bar.set_position(d)).with_context(|| format!("writing {}", a.output.display()))?;
    bar.finish_and_clear();
    Ok(())
}
