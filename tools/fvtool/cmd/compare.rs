//! `fvtool compare` and `fvtool composite`: image metrics, and the sum of ranks' partial images.

use crate::cli::{load_any_image, write_float};
use anyhow::Result;
use clap::Args;
use freevoxel::cluster::partial::{composite, Partial};
use freevoxel::judge::metrics;
use freevoxel::store::image::{write_image, PngDepth, RgbImage};
use std::path::PathBuf;

#[derive(Args)]
pub struct CompareArgs {
    /// Reference image.
    pub a: PathBuf,
    /// Test image.
    pub b: PathBuf,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
pub struct CompositeArgs {
    /// The partial images, one per rank, in any order.
    #[arg(required = true)]
    pub parts: Vec<PathBuf>,
    /// Output image (PNG, EXR or PFM).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Also write linear floats (EXR or PFM).
    #[arg(long)]
    pub float_out: Option<PathBuf>,
    /// Write a 16-bit PNG.
    #[arg(long)]
    pub png16: bool,
}

pub(crate) fn composite_cmd(a: CompositeArgs) -> Result<()> {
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

pub(crate) fn compare_cmd(a: CompareArgs) -> Result<()> {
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
