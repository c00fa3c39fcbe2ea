//! Packs a volume into a `.fv` file of octree bricks, then streams a view of it with level of
//! detail through the brick cache, and a short turntable with the cache kept between frames.
//!
//! cargo run --release --example pack_and_stream -- data/bonsai.nii.gz target/bonsai.fv

use freevoxel::RenderJob;
use freevoxel::model::tf::TransferFunction;
use freevoxel::model::volume::open_volume;
use freevoxel::render::stream::CachedFile;
use freevoxel::store::format::volume_info;
use freevoxel::store::image::{write_image, PngDepth, RgbImage};
use freevoxel::store::pack::{pack, PackOptions};
use freevoxel::store::reader::FvFile;
use std::path::PathBuf;
use std::sync::Arc;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let input = PathBuf::from(args.next().unwrap_or_else(|| "data/bonsai.nii.gz".into()));
    let packed = PathBuf::from(args.next().unwrap_or_else(|| "target/example.fv".into()));
    // Pack: the transfer function is resolved against the data range, which the header gives
    // only after a pass; a preset in physical units (ct-bone) needs none.
    let mut reader = open_volume(&input, None)?;
    let info = reader.info().clone();
    let tf = TransferFunction::preset("ct8")?.resolve(0.0, 255.0).compile(info.min_spacing())?;
    let opts = PackOptions::builder().brick(32).zstd_level(3).build()?;
    let report = pack(reader.as_mut(), &tf, &packed, &opts, &|_, _| {})?;
    println!("packed {} bricks into {}", report.bricks, packed.display());

    // Stream: a view at --lod-pixels 2, then four turntable frames from the same cache.
    let file = Arc::new(FvFile::open(&packed)?);
    let info = volume_info(&file.header);
    let source = CachedFile::new(file, 256 << 20);
    let job = RenderJob::builder().size(256, 256).orbit(30.0, 20.0).lod_pixels(2.0).build()?;
    for i in 0..4 {
        let camera = job.turntable_camera(&info, i, 4)?;
        let (film, stats) = job.render_file(&source, &camera, None)?;
        let out = packed.with_extension(format!("{i}.png"));
        write_image(&out, &RgbImage { width: job.width, height: job.height, data: film.to_rgb() }, PngDepth::Eight)?;
        println!("{}: {} bricks, {} read so far", out.display(), stats.bricks_rendered, source.stats().bytes_read);
    }
    Ok(())
}
