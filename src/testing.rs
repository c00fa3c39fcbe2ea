//! Brute-force twins that the tests hold the fast paths to: not part of the library's API
//! (hidden from its documentation), here because the integration tests call them.

use crate::model::attenuation::lattice::step_length;
use crate::model::attenuation::oracle::march_rational;
use crate::model::volume::VolumeInfo;

/// Switches from a fast path to its brute-force twin (in [`crate::render::stream::StreamOptions`]):
/// the two give the same bytes.
#[derive(Clone, Copy, Debug, Default)]
pub struct Twins {
    /// Every block through the general per-block path, also where the fast path applies
    /// (refined attenuation, unlit: `FrameContext::fast_level`).
    pub general_path: bool,
    /// The refined grid from every brick with material, also those whose material no
    /// rendered block's ray to the eye can meet (the partial grid's twin).
    pub full_grid: bool,
}

/// The brute-force twin of `sweep_rational` for one voxel of the dense grid `sigma`.
pub fn tau_direct_rational(sigma: &[f32], info: &VolumeInfo, v: [usize; 3], d: [i32; 3], m: usize) -> f64 {
    let n = info.dims;
    march_rational(&|c: [usize; 3]| sigma[c[0] + n[0] * (c[1] + n[1] * c[2])], info, v, d, m)
}

/// The brute-force twin of [`crate::model::attenuation::lattice::sweep_direction`] for one voxel: walks the ray and sums.
pub fn tau_direct(sigma: &[f32], info: &VolumeInfo, v: [usize; 3], d: [i32; 3]) -> f64 {
    let [nx, ny, nz] = info.dims;
    let l = step_length(d, info.spacing);
    let mut p = [v[0] as i64, v[1] as i64, v[2] as i64];
    let mut tau = 0.0;
    loop {
        for a in 0..3 {
            p[a] += d[a] as i64;
        }
        if p[0] < 0 || p[1] < 0 || p[2] < 0 || p[0] >= nx as i64 || p[1] >= ny as i64 || p[2] >= nz as i64 {
            return tau;
        }
        tau += sigma[p[0] as usize + nx * (p[1] as usize + ny * p[2] as usize)] as f64 * l;
    }
}
