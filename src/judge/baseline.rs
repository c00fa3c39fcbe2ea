//! The baselines FreeVoxel is measured against, with the same voxels, kernels and lighting:
//!
//! - `blend`: classic splatting, voxels sorted back to front and alpha-blended; each splat
//!   covers a pixel with opacity `alpha * area * weight` (its kernel's share of the pixel).
//!   Overlapping kernels of adjacent voxels compound their opacities: attenuation leakage
//!   (paper figure 4).
//! - `wboit`: weighted-blended order-independent transparency (McGuire and Bavoil 2013):
//!   order-free, but its colour is a depth-weighted average, not a composite.
//!
//! Both run on one thread in a fixed order, so they are deterministic.

use crate::model::attenuation::FreeVoxels;
use crate::render::camera::Camera;
use crate::render::splat::for_each_coverage;
use crate::render::{FrameContext, RenderError, SplatOptions, VoxelSplat};

fn prepared(fv: &FreeVoxels, ctx: &FrameContext) -> Vec<VoxelSplat> {
    (0..fv.len()).filter_map(|r| ctx.prepare(fv, r)).collect()
}

/// Sorted back-to-front alpha-blended splatting. Returns linear RGB.
pub fn render_blend(fv: &FreeVoxels, camera: &Camera, opts: &SplatOptions) -> Result<Vec<f32>, RenderError> {
    let ctx = FrameContext::new(fv, camera, opts)?;
    let mut voxels = prepared(fv, &ctx);
    // Far first; the sort is stable, so equal depths keep voxel order.
    voxels.sort_by(|a, b| b.depth.total_cmp(&a.depth));
    let (w, h) = (camera.width, camera.height);
    let mut img = vec![0f64; w * h * 3];
    let mut scratch = crate::render::splat::Scratch::default();
    for v in &voxels {
        for_each_coverage(&v.kernel, w, h, &mut scratch, |i, k| {
            let a = (v.alpha * k).min(1.0);
            for c in 0..3 {
                img[3 * i + c] = img[3 * i + c] * (1.0 - a) + v.colour[c] * a;
            }
        });
    }
    Ok(img.into_iter().map(|v| v as f32).collect())
}

/// Weighted-blended OIT with McGuire and Bavoil's depth weight (their equation 9, on depth
/// normalised to the volume's extent). Returns linear RGB.
pub(crate) fn render_wboit(fv: &FreeVoxels, camera: &Camera, opts: &SplatOptions) -> Result<Vec<f32>, RenderError> {
    let ctx = FrameContext::new(fv, camera, opts)?;
    let voxels = prepared(fv, &ctx);
    let (zmin, zmax) = voxels.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v.depth), b.max(v.depth)));
    let span = (zmax - zmin).max(1e-12);
    let (w, h) = (camera.width, camera.height);
    let mut accum = vec![0f64; w * h * 4];
    let mut reveal = vec![1f64; w * h];
    let mut scratch = crate::render::splat::Scratch::default();
    for v in &voxels {
        // Depth in [1, 2] stands in for view-space z in the weight, nearer weighs more.
        let z = 1.0 + (v.depth - zmin) / span;
        let wz = (10.0 / (1e-5 + (z / 5.0).powi(2) + (z / 200.0).powi(6))).clamp(1e-2, 3e3);
        for_each_coverage(&v.kernel, w, h, &mut scratch, |i, k| {
            let a = (v.alpha * k).min(1.0);
            for c in 0..3 {
                accum[4 * i + c] += v.colour[c] * a * wz;
            }
            accum[4 * i + 3] += a * wz;
            reveal[i] *= 1.0 - a;
        });
    }
    let mut out = vec![0f32; w * h * 3];
    for i in 0..w * h {
        let wsum = accum[4 * i + 3].max(1e-12);
        for c in 0..3 {
            out[3 * i + c] = (accum[4 * i + c] / wsum * (1.0 - reveal[i])) as f32;
        }
    }
    Ok(out)
}
