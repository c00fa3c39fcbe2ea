//! Attenuation marched along a ray through the extinction grid: the brute-force twins that the
//! stored and refined attenuation are measured against, and the oracle renderer's depths.

use crate::model::attenuation::lattice::rational_step_length;
use crate::model::directions::Set;
use crate::model::volume::VolumeInfo;
use glam::DVec3;

/// Optical depth field of direction `d` of `set` at a continuous index-space point: trilinear
/// between the voxel centres around it, each marched directly through `sigma_at` in steps of
/// `d / m` (extinction interpolated where a step lands between voxels, zero outside).
pub(crate) fn tau_at_point(sigma_at: &dyn Fn([usize; 3]) -> f32, info: &VolumeInfo, p: DVec3, set: Set, d: usize) -> f64 {
    let mut base = [0usize; 3];
    let mut frac = [0f64; 3];
    for a in 0..3 {
        let g = (p[a] - 0.5).clamp(0.0, (info.dims[a] - 1) as f64);
        let i = (g.floor() as usize).min(info.dims[a].saturating_sub(2));
        base[a] = i;
        frac[a] = if info.dims[a] > 1 { g - i as f64 } else { 0.0 };
    }
    let mut acc = 0.0;
    for corner in 0..8 {
        let mut c = base;
        let mut w = 1.0;
        for a in 0..3 {
            let hi = corner >> a & 1 == 1;
            if hi {
                c[a] = (c[a] + 1).min(info.dims[a] - 1);
            }
            w *= if hi { frac[a] } else { 1.0 - frac[a] };
        }
        if w > 0.0 {
            // March from the corner voxel along d, the voxel itself excluded.
            acc += w * march_rational(sigma_at, info, c, set.vector(d), set.order());
        }
    }
    acc
}

/// Trilinear extinction at a continuous index-space point (clamped to the edge samples).
#[inline]
pub(crate) fn sigma_trilinear(sigma: &[f32], info: &VolumeInfo, p: DVec3) -> f64 {
    crate::model::attenuation::refined::trilinear(sigma, info.dims, p)
}

/// The oracle: optical depth from index-space point `p` along unit index direction `dir`,
/// sampling extinction every voxel step of the dominant axis (on voxel centres for lattice
/// directions, where it equals the stored value), up to `max_len` world units.
pub(crate) fn tau_marched(sigma: &[f32], info: &VolumeInfo, p: DVec3, dir: DVec3, max_len: f64) -> f64 {
    let m = dir.x.abs().max(dir.y.abs()).max(dir.z.abs());
    let step = dir / m;
    let l = DVec3::new(step.x * info.spacing[0], step.y * info.spacing[1], step.z * info.spacing[2]).length();
    let n = DVec3::new(info.dims[0] as f64, info.dims[1] as f64, info.dims[2] as f64);
    let mut tau = 0.0;
    let mut k = 1.0;
    loop {
        let q = p + step * k;
        if q.x < 0.0 || q.y < 0.0 || q.z < 0.0 || q.x > n.x || q.y > n.y || q.z > n.z || k * l > max_len {
            return tau;
        }
        tau += sigma_trilinear(sigma, info, q) * l;
        k += 1.0;
    }
}

/// Extinction at the continuous index point `p` (voxel centres at whole coordinates),
/// trilinear between voxels and zero outside the volume; `sigma_at` reads one voxel.
pub(crate) fn sigma_between(sigma_at: &dyn Fn([usize; 3]) -> f32, dims: [usize; 3], p: [f64; 3]) -> f64 {
    let mut s = 0.0;
    for corner in 0..8 {
        let mut w = 1.0;
        let mut c = [0i64; 3];
        for a in 0..3 {
            let lo = p[a].floor();
            let hi = corner >> a & 1 == 1;
            w *= if hi { p[a] - lo } else { 1.0 - (p[a] - lo) };
            c[a] = lo as i64 + hi as i64;
        }
        if w > 0.0 && (0..3).all(|a| c[a] >= 0 && c[a] < dims[a] as i64) {
            s += w * sigma_at([c[0] as usize, c[1] as usize, c[2] as usize]) as f64;
        }
    }
    s
}

/// Optical depth from voxel `v` along direction `d` of order `m`, marched: the ray
/// `v + k d / m`, k >= 1, sampled trilinearly through `sigma_at` (zero outside) until it has
/// left the volume.
pub(crate) fn march_rational(sigma_at: &dyn Fn([usize; 3]) -> f32, info: &VolumeInfo, v: [usize; 3], d: [i32; 3], m: usize) -> f64 {
    let n = info.dims;
    let l = rational_step_length(d, m, info.spacing);
    let mut tau = 0.0;
    for k in 1.. {
        let p = [0, 1, 2].map(|a| v[a] as f64 + k as f64 * d[a] as f64 / m as f64);
        // The dominant axis moves a whole voxel per step: it decides when the ray leaves.
        if (0..3).any(|a| p[a] <= -1.0 || p[a] >= n[a] as f64) {
            break;
        }
        tau += sigma_between(sigma_at, n, p) * l;
    }
    tau
}
