//! `fvtool synth` and `fvtool convert`: volumes written as NRRD, slice by slice.

use crate::cli::{parse_input, progress_bar, InputArgs};
use anyhow::{anyhow, bail, Context, Result};
use clap::Args;
use freevoxel::model::synth::{Synth, SynthKind};
use std::path::PathBuf;

#[derive(Args)]
pub struct ConvertArgs {
    #[command(flatten)]
    pub input: InputArgs,
    /// Output: a NRRD header (.nhdr; float32 samples go beside it as .raw), or a folder
    /// ending in .zarr for a multiscale OME-Zarr 0.4 image.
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

pub(crate) fn synth_cmd(a: SynthArgs) -> Result<()> {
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

pub(crate) fn convert_cmd(a: ConvertArgs) -> Result<()> {
    let input = parse_input(&a.input)?;
    if input.is_fv() {
        bail!("{}: a .fv file holds attenuation, not the scalar volume", input.label);
    }
    let mut r = input.open()?;
    let bar = progress_bar(r.info().dims[2] as u64, "convert");
    let zarr = a.output.to_string_lossy().trim_end_matches('/').to_ascii_lowercase().ends_with(".zarr");
    if zarr {
        write_zarr(&a.output, r.as_mut(), &input.label, &|d, _| bar.set_position(d))?;
    } else {
        freevoxel::store::write_nrrd(&a.output, r.as_mut(), &|d, _| bar.set_position(d)).with_context(|| format!("writing {}", a.output.display()))?;
    }
    bar.finish_and_clear();
    Ok(())
}

#[cfg(feature = "zarr")]
fn write_zarr(out: &std::path::Path, r: &mut dyn freevoxel::model::volume::SlabReader, name: &str, progress: &dyn Fn(u64, u64)) -> Result<()> {
    freevoxel::store::ome_zarr::write_ome_zarr(out, r, name, progress).with_context(|| format!("writing {}", out.display()))?;
    Ok(())
}

#[cfg(not(feature = "zarr"))]
fn write_zarr(out: &std::path::Path, _: &mut dyn freevoxel::model::volume::SlabReader, _: &str, _: &dyn Fn(u64, u64)) -> Result<()> {
    bail!("{}: this build was made without the 'zarr' feature", out.display())
}
