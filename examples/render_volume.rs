//! Renders a volume file (NRRD, NIfTI or a synthetic one) in memory to a PNG.
//!
//! cargo run --release --example render_volume -- data/bonsai.nii.gz bonsai.png

use freevoxel::RenderJob;
use freevoxel::model::tf::TransferFunction;
use freevoxel::model::volume::{open_volume, Volume};
use freevoxel::store::image::{write_image, PngDepth, RgbImage};
use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let input = PathBuf::from(args.next().unwrap_or_else(|| "data/bonsai.nii.gz".into()));
    let output = PathBuf::from(args.next().unwrap_or_else(|| "target/example-volume.png".into()));
    let mut reader = open_volume(&input, None)?;
    let volume = Volume::read_all(reader.as_mut())?;
    let (lo, hi) = volume.range();
    let tf = TransferFunction::preset("ct8")?.resolve(lo as f64, hi as f64).compile(volume.info.min_spacing())?;
    let job = RenderJob::builder().size(256, 256).orbit(30.0, 20.0).build()?;
    let rgb = job.render_volume(&volume, &tf, &|_, _| {})?;
    write_image(&output, &RgbImage { width: job.width, height: job.height, data: rgb }, PngDepth::Eight)?;
    println!("{}", output.display());
    Ok(())
}
