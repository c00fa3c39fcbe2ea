//! FreeVoxel attenuation: for every voxel and lattice direction `delta`, the optical depth
//! `tau_v(delta) = sum_{k>=1} sigma_{v + k delta} * |delta * spacing|` (DESIGN 2: the voxel
//! itself excluded, diagonal steps opacity-corrected by their true length, `A = exp(-tau)`).
//!
//! - [`lattice`]: the sweeps that compute one stored direction in one pass over z-slices,
//!   holding two slices of state (the structure streaming pack also uses, DESIGN 4).
//! - [`refined`]: view-refined attenuation, swept every frame along the true rays toward the
//!   eye and each light.
//! - [`oracle`]: attenuation marched ray by ray, the brute-force twin the others are held to.
//!
//! [`FreeVoxels`] is the in-memory level 0: the voxels with non-zero opacity, their colour,
//! extinction and normal, and 26 planes of optical depth, one per direction.

pub mod lattice;
pub mod oracle;
pub mod refined;

use crate::model::attenuation::lattice::sweep_direction;
use crate::model::classify::SliceWindow;
use crate::model::directions::{self, COUNT};
use crate::model::tf::CompiledTf;
use crate::model::volume::{Volume, VolumeInfo};
use rayon::prelude::*;

/// Why level 0 could not be built in memory.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum BuildError {
    /// Voxels are indexed by `u32` in memory.
    #[error("{0} voxels is too many to render in memory; pack the volume first")]
    TooLarge(usize),
    /// A classification sample count out of range.
    #[error(transparent)]
    Samples(#[from] crate::model::classify::SamplesOutOfRange),
}

/// Level 0 in memory: the voxels that emit or absorb, with everything a splat needs.
pub struct FreeVoxels {
    /// The volume's geometry.
    pub info: VolumeInfo,
    /// Linear index (x fastest) of each voxel with non-zero extinction, increasing.
    pub active: Vec<u32>,
    /// Transfer-function colour of each active voxel.
    pub colour: Vec<[f32; 3]>,
    /// Extinction (per world length) of each active voxel.
    pub sigma: Vec<f32>,
    /// Unit normal (minus the scalar gradient) of each active voxel; zero where flat.
    pub normal: Vec<[f32; 3]>,
    /// `tau[d][i]`: optical depth of active voxel `i` along lattice direction `d`.
    pub tau: Vec<Vec<f32>>,
    /// Dense extinction grid: for the eye-inside division and the oracle method.
    pub sigma_grid: Vec<f32>,
}

impl FreeVoxels {
    /// Builds level 0 from a volume, all cores, calling `progress(done, total)` as directions
    /// finish (total = 26).
    pub fn build(vol: &Volume, tf: &CompiledTf, progress: &(dyn Fn(u64, u64) + Sync)) -> Result<Self, BuildError> {
        Self::build_classified(vol, tf, crate::model::classify::DEFAULT_SAMPLES, progress)
    }

    /// [`FreeVoxels::build`] with `samples` TF samples per axis over each voxel's box
    /// ([`crate::model::classify`]; 1: at the centre), as `fvtool pack --classify-samples`.
    pub fn build_classified(vol: &Volume, tf: &CompiledTf, samples: usize, progress: &(dyn Fn(u64, u64) + Sync)) -> Result<Self, BuildError> {
        let info = vol.info.clone();
        let n = info.voxel_count();
        if n > u32::MAX as usize {
            return Err(BuildError::TooLarge(n));
        }
        let classifier = crate::model::classify::Classifier::new(tf, samples)?;
        let [nx, ny, nz] = info.dims;
        let slice = nx * ny;
        // Voxel `i`'s extinction and colour, from its slice and the slices on either side.
        let classify = |i: usize| {
            let z = i / slice.max(1);
            let at = |z: usize| &vol.data[z * slice..(z + 1) * slice];
            classifier.voxel(&SliceWindow { below: at(z.saturating_sub(1)), cur: at(z), above: at((z + 1).min(nz - 1)), nx, ny }, i % nx, (i / nx) % ny)
        };
        let mut sigma_grid = vec![0f32; n];
        sigma_grid.par_chunks_mut(nx.max(1)).enumerate().for_each_init(
            || (Vec::new(), Vec::new()),
            |(lo, hi), (r, row)| {
                let (z, y) = (r / ny, r % ny);
                let at = |z: usize| &vol.data[z * slice..(z + 1) * slice];
                classifier.row(&SliceWindow { below: at(z.saturating_sub(1)), cur: at(z), above: at((z + 1).min(nz - 1)), nx, ny }, y, (lo, hi), |x, sigma, _| row[x] = sigma as f32);
            },
        );
        let active: Vec<u32> = (0..n as u32).filter(|&i| sigma_grid[i as usize] > 0.0).collect();
        let colour = active
            .par_iter()
            .map(|&i| {
                let c = classify(i as usize).1;
                [c[0] as f32, c[1] as f32, c[2] as f32]
            })
            .collect();
        let sigma = active.iter().map(|&i| sigma_grid[i as usize]).collect();
        let normal = active.par_iter().map(|&i| normal_at(vol, i as usize)).collect();
        // Where each slice's active voxels start, so a sweep can pick them out.
        let mut slice_start = vec![0usize; nz + 1];
        for &i in &active {
            slice_start[i as usize / slice + 1] += 1;
        }
        for z in 0..nz {
            slice_start[z + 1] += slice_start[z];
        }
        let done = std::sync::atomic::AtomicU64::new(0);
        let tau: Vec<Vec<f32>> = (0..COUNT)
            .into_par_iter()
            .map(|d| {
                let mut plane = vec![0f32; active.len()];
                sweep_direction(&sigma_grid, &info, directions::DIRECTIONS[d], |z, t| {
                    for r in slice_start[z]..slice_start[z + 1] {
                        plane[r] = t[active[r] as usize - z * slice] as f32;
                    }
                });
                let k = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                progress(k, COUNT as u64);
                plane
            })
            .collect();
        let _ = ny;
        Ok(FreeVoxels { info, active, colour, sigma, normal, tau, sigma_grid })
    }

    /// Voxels with material.
    pub fn len(&self) -> usize {
        self.active.len()
    }

    /// Whether no voxel has material.
    pub fn is_empty(&self) -> bool {
        self.active.is_empty()
    }

    /// Index-space coordinates of active voxel `r`.
    #[inline]
    pub fn coord(&self, r: usize) -> [usize; 3] {
        let i = self.active[r] as usize;
        let [nx, ny, _] = self.info.dims;
        [i % nx, (i / nx) % ny, i / (nx * ny)]
    }
}

/// Unit normal at voxel `i`: minus the central-difference gradient in world units (one-sided
/// at the border), zero where the gradient vanishes.
pub(crate) fn normal_at(vol: &Volume, i: usize) -> [f32; 3] {
    let [nx, ny, nz] = vol.info.dims;
    let c = [i % nx, (i / nx) % ny, i / (nx * ny)];
    let n = [nx, ny, nz];
    let mut g = [0f64; 3];
    for a in 0..3 {
        if n[a] < 2 {
            continue;
        }
        let (mut lo, mut hi) = (c, c);
        lo[a] = c[a].saturating_sub(1);
        hi[a] = (c[a] + 1).min(n[a] - 1);
        let span = (hi[a] - lo[a]) as f64 * vol.info.spacing[a];
        g[a] = (vol.at(hi[0], hi[1], hi[2]) as f64 - vol.at(lo[0], lo[1], lo[2]) as f64) / span;
    }
    let len = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
    if len <= 1e-12 || !len.is_finite() {
        return [0.0; 3];
    }
    [(-g[0] / len) as f32, (-g[1] / len) as f32, (-g[2] / len) as f32]
}

#[cfg(test)]
mod tests;
