//! `fvtool info` and `fvtool verify`: what a `.fv` file (or a source volume) holds, and
//! whether every checksum of a `.fv` file does.

use crate::cli::{parse_input, progress_bar, InputArgs};
use anyhow::Result;
use clap::Args;
use freevoxel::store::reader::FvFile;
use std::path::PathBuf;

#[derive(Args)]
pub struct InfoArgs {
    #[command(flatten)]
    pub input: InputArgs,
    /// Print one JSON object.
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

pub(crate) fn info_cmd(a: InfoArgs) -> Result<()> {
    let input = parse_input(&a.input)?;
    match &input.path {
        Some(p) if input.is_fv() => fv_info(FileArgs { file: p.clone(), json: a.json }),
        _ => source_info(&input, a.json),
    }
}

/// A source volume: its geometry, how it was read, and its value range (one pass over it, in
/// bounded memory), which a transfer function is made for.
fn source_info(input: &crate::cli::Input, json_out: bool) -> Result<()> {
    let mut r = input.open()?;
    let info = r.info().clone();
    let format = input.path.as_deref().and_then(freevoxel::model::volume::detect_format).map(|f| format!("{f:?}").to_lowercase()).unwrap_or_else(|| if input.raw.is_some() { "raw".into() } else { "synthetic".into() });
    let bar = progress_bar(info.dims[2] as u64, "reading");
    let mut slab = vec![0f32; info.slice_len() * 8.min(info.dims[2])];
    let (mut lo, mut hi, mut sum) = (f32::INFINITY, f32::NEG_INFINITY, 0f64);
    let mut done = 0;
    while done < info.dims[2] {
        let n = 8.min(info.dims[2] - done);
        let s = &mut slab[..n * info.slice_len()];
        r.read_slices(s)?;
        for &v in s.iter() {
            lo = lo.min(v);
            hi = hi.max(v);
            sum += v as f64;
        }
        done += n;
        bar.set_position(done as u64);
    }
    bar.finish_and_clear();
    let voxels = info.voxel_count();
    let json = serde_json::json!({
        "input": input.label, "format": format, "dims": info.dims, "spacing": info.spacing, "origin": info.origin,
        "voxels": voxels, "min": lo, "max": hi, "mean": sum / voxels as f64, "notes": r.notes(),
    });
    if json_out {
        println!("{json}");
    } else {
        println!("{}: {} volume, {}x{}x{} voxels, spacing {:?}, origin {:?}", input.label, format, info.dims[0], info.dims[1], info.dims[2], info.spacing, info.origin);
        println!("  values {lo} to {hi}, mean {:.4}", sum / voxels as f64);
    }
    Ok(())
}

fn fv_info(a: FileArgs) -> Result<()> {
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

pub(crate) fn verify_cmd(a: FileArgs) -> Result<()> {
    let f = FvFile::open(&a.file)?;
    let frames = f.verify()?;
    if a.json {
        println!("{}", serde_json::json!({"ok": true, "frames": frames}));
    } else {
        println!("{}: ok, {} bricks, {} frames verified", a.file.display(), f.entries.len(), frames);
    }
    Ok(())
}
