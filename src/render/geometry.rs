//! Index and world space: voxel centres and edges, directions and points between the two, and
//! the screen covariance of a block's kernel.

use crate::model::volume::VolumeInfo;
use crate::render::SHAPE_TILE;
use crate::render::SplatOptions;
use super::camera::Camera;
use glam::DVec3;

/// Edge of the cube a voxel counts as: the cube root of its volume.
#[inline]
pub(crate) fn voxel_edge(info: &VolumeInfo) -> f64 {
    (info.spacing[0] * info.spacing[1] * info.spacing[2]).cbrt()
}

#[cfg(test)]
/// World position of the centre of voxel `c`.
#[inline]
pub(crate) fn voxel_centre(info: &VolumeInfo, c: [usize; 3]) -> DVec3 {
    DVec3::new(
        info.origin[0] + (c[0] as f64 + 0.5) * info.spacing[0],
        info.origin[1] + (c[1] as f64 + 0.5) * info.spacing[1],
        info.origin[2] + (c[2] as f64 + 0.5) * info.spacing[2],
    )
}

/// The exponent `l` of `x = 2^l` (`l >= 0`), if `x` is one.
#[inline]
pub(crate) fn power_of_two(x: f64) -> Option<u32> {
    let bits = x.to_bits();
    (x >= 1.0 && x.is_finite() && bits & ((1u64 << 52) - 1) == 0).then(|| ((bits >> 52) - 1023) as u32)
}

/// The screen covariance (pixels^2) of a Gaussian of per-axis world variances `v` at world
/// point `p`: the camera's Jacobian applied to it.
#[inline]
pub(crate) fn screen_cov(cam: &Camera, p: DVec3, v: [f64; 3]) -> [f64; 3] {
    cov_through(cam.jacobian(p), v)
}

/// The screen covariance of per-axis world variances `v` through the Jacobian `j`.
#[inline]
pub(crate) fn cov_through(j: [DVec3; 2], v: [f64; 3]) -> [f64; 3] {
    [
        j[0].x * j[0].x * v[0] + j[0].y * j[0].y * v[1] + j[0].z * j[0].z * v[2],
        j[0].x * j[1].x * v[0] + j[0].y * j[1].y * v[1] + j[0].z * j[1].z * v[2],
        j[1].x * j[1].x * v[0] + j[1].y * j[1].y * v[1] + j[1].z * j[1].z * v[2],
    ]
}

/// Per-axis world variances of the kernel of a block `scale` voxels wide.
#[inline]
pub(crate) fn kernel_variances(info: &VolumeInfo, opts: &SplatOptions, scale: f64) -> [f64; 3] {
    let s = info.spacing;
    let k = opts.kernel_sigma * scale;
    [(k * s[0]).powi(2), (k * s[1]).powi(2), (k * s[2]).powi(2)]
}

/// The shape tile (see [`SHAPE_TILE`]) of the block at `g` (block coordinates of its level).
#[inline]
pub(crate) fn tile_of(g: [usize; 3]) -> [usize; 3] {
    g.map(|x| x / SHAPE_TILE)
}

/// A world direction expressed in index space (steps of one voxel per unit), normalised.
#[inline]
pub(crate) fn to_index_dir(info: &VolumeInfo, w: DVec3) -> DVec3 {
    DVec3::new(w.x / info.spacing[0], w.y / info.spacing[1], w.z / info.spacing[2]).normalize()
}

/// Index-space position of a world point.
#[inline]
pub(crate) fn to_index_pos(info: &VolumeInfo, p: DVec3) -> DVec3 {
    DVec3::new(
        (p.x - info.origin[0]) / info.spacing[0],
        (p.y - info.origin[1]) / info.spacing[1],
        (p.z - info.origin[2]) / info.spacing[2],
    )
}

pub(crate) fn eye_inside(info: &VolumeInfo, camera: &Camera) -> bool {
    let p = to_index_pos(info, camera.eye);
    (0..3).all(|a| p[a] >= 0.0 && p[a] <= info.dims[a] as f64)
}
