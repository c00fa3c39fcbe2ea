//! FreeVoxel attenuation: for every voxel and lattice direction `delta`, the optical depth
//! `tau_v(delta) = sum_{k>=1} sigma_{v + k delta} * |delta * spacing|` (DESIGN 2: the voxel
//! itself excluded, diagonal steps opacity-corrected by their true length, `A = exp(-tau)`).
//!
//! [`sweep_direction`] computes one direction by one pass over z-slices, holding two slices of
//! f64 state, the structure that streaming pack also uses (DESIGN 4). [`FreeVoxels`] is the
//! in-memory level 0: the voxels with non-zero opacity, their colour, extinction and normal, and
//! 26 planes of optical depth, one per direction. [`tau_direct`] is the brute-force twin that
//! tests hold the sweep to.

use super::directions::{self, COUNT};
use super::tf::CompiledTf;
use super::volume::{Volume, VolumeInfo};
use rayon::prelude::*;

/// World length of one step along lattice direction `d`.
pub fn step_length(d: [i32; 3], spacing: [f64; 3]) -> f64 {
    let v = [d[0] as f64 * spacing[0], d[1] as f64 * spacing[1], d[2] as f64 * spacing[2]];
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

/// The state of one direction's sweep: one slice of optical depths (f64), advanced one
/// z-slice at a time in the direction's sweep order (far end of `d` first). Streaming pack
/// feeds it slices from disk; [`sweep_direction`] from memory.
pub struct DirectionSweep {
    d: [i32; 3],
    dims: [usize; 3],
    l: f64,
    prev: Vec<f64>,
    cur: Vec<f64>,
    xs: Vec<usize>,
    ys: Vec<usize>,
}

impl DirectionSweep {
    pub fn new(d: [i32; 3], info: &VolumeInfo) -> Self {
        let [nx, ny, _] = info.dims;
        // Within a slice, a dz = 0 direction reads the same slice, so visit the far end first.
        let ys: Vec<usize> = if d[1] > 0 { (0..ny).rev().collect() } else { (0..ny).collect() };
        let xs: Vec<usize> = if d[0] > 0 { (0..nx).rev().collect() } else { (0..nx).collect() };
        DirectionSweep { d, dims: info.dims, l: step_length(d, info.spacing), prev: vec![0.0; nx * ny], cur: vec![0.0; nx * ny], xs, ys }
    }

    /// The z-slices in the order this direction must visit them.
    pub fn z_order(&self) -> Box<dyn Iterator<Item = usize>> {
        let nz = self.dims[2];
        if self.d[2] > 0 {
            Box::new((0..nz).rev())
        } else {
            Box::new(0..nz)
        }
    }

    /// Computes slice `z` from `ahead`, the extinction slice `z + d_z` (for d_z = 0, slice `z`
    /// itself; ignored when that slice is outside the volume). Returns the optical depths.
    pub fn step(&mut self, z: usize, ahead: &[f32]) -> &[f64] {
        let [nx, ny, nz] = self.dims;
        let [dx, dy, dz] = self.d;
        std::mem::swap(&mut self.prev, &mut self.cur);
        let z2 = z as i64 + dz as i64;
        let z_in = z2 >= 0 && (z2 as usize) < nz;
        let l = self.l;
        // Columns whose neighbour along d lies inside the slice: a contiguous range.
        let (xa, xb) = match dx {
            1 => (0, nx.saturating_sub(1)),
            -1 => (1.min(nx), nx),
            _ => (0, nx),
        };
        for &y in &self.ys {
            let row = nx * y;
            let y2 = y as i64 + dy as i64;
            if !z_in || y2 < 0 || y2 as usize >= ny {
                self.cur[row..row + nx].fill(0.0);
                continue;
            }
            let src_row = (nx as i64 * y2 + dx as i64) as usize; // index of (x + dx, y2) minus x
            self.cur[row..row + xa].fill(0.0);
            self.cur[row + xb..row + nx].fill(0.0);
            if dz != 0 {
                // Reads the previous slice only: no dependency within the row.
                let behind = &self.prev[src_row + xa..src_row + xb];
                let sig = &ahead[src_row + xa..src_row + xb];
                for ((c, &b), &s) in self.cur[row + xa..row + xb].iter_mut().zip(behind).zip(sig) {
                    *c = s as f64 * l + b;
                }
            } else if dy != 0 {
                // Reads another row of this slice, already finished (rows go far end first).
                for x in xa..xb {
                    let j = src_row + x;
                    self.cur[row + x] = ahead[j] as f64 * l + self.cur[j];
                }
            } else {
                // Along the row itself: visit the far end first.
                for &x in &self.xs {
                    if x >= xa && x < xb {
                        let j = src_row + x;
                        self.cur[row + x] = ahead[j] as f64 * l + self.cur[j];
                    }
                }
            }
        }
        &self.cur
    }
}

/// Sweeps direction `d` over the dense extinction grid `sigma` (x fastest), calling
/// `sink(z, tau)` with each finished slice of optical depths, in the sweep's z order (far end
/// of `d` first). Accumulates in f64.
pub fn sweep_direction(sigma: &[f32], info: &VolumeInfo, d: [i32; 3], mut sink: impl FnMut(usize, &[f64])) {
    let [nx, ny, nz] = info.dims;
    let slice = nx * ny;
    let mut sweep = DirectionSweep::new(d, info);
    for z in sweep.z_order() {
        let za = (z as i64 + d[2] as i64).clamp(0, nz as i64 - 1) as usize;
        let t = sweep.step(z, &sigma[za * slice..(za + 1) * slice]);
        sink(z, t);
    }
}

/// The brute-force twin of [`sweep_direction`] for one voxel: walks the ray and sums.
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

/// Level 0 in memory: the voxels that emit or absorb, with everything a splat needs.
pub struct FreeVoxels {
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
    pub fn build(vol: &Volume, tf: &CompiledTf, progress: &(dyn Fn(u64, u64) + Sync)) -> Result<Self, String> {
        let info = vol.info.clone();
        let n = info.voxel_count();
        if n > u32::MAX as usize {
            return Err(format!("{n} voxels is too many to render in memory; pack the volume first"));
        }
        let sigma_grid: Vec<f32> = vol.data.par_iter().map(|&s| tf.sigma(s as f64) as f32).collect();
        let active: Vec<u32> = (0..n as u32).filter(|&i| sigma_grid[i as usize] > 0.0).collect();
        let [nx, ny, nz] = info.dims;
        let slice = nx * ny;
        let colour = active
            .par_iter()
            .map(|&i| {
                let c = tf.colour(vol.data[i as usize] as f64);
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

    pub fn len(&self) -> usize {
        self.active.len()
    }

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
pub fn normal_at(vol: &Volume, i: usize) -> [f32; 3] {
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
mod tests {
    use super::*;

    fn grid(dims: [usize; 3], f: impl Fn(usize, usize, usize) -> f32) -> (Vec<f32>, VolumeInfo) {
        let info = VolumeInfo { dims, spacing: [1.0, 0.8, 1.5], origin: [0.0; 3] };
        let mut v = Vec::new();
        for z in 0..dims[2] {
            for y in 0..dims[1] {
                for x in 0..dims[0] {
                    v.push(f(x, y, z));
                }
            }
        }
        (v, info)
    }

    #[test]
    fn sweep_equals_direct_march_for_every_direction() {
        let (sigma, info) = grid([7, 5, 6], |x, y, z| ((x * 31 + y * 17 + z * 7) % 11) as f32 * 0.03);
        for (di, d) in directions::DIRECTIONS.iter().enumerate() {
            let [nx, ny, _] = info.dims;
            sweep_direction(&sigma, &info, *d, |z, t| {
                for y in 0..ny {
                    for x in 0..nx {
                        let want = tau_direct(&sigma, &info, [x, y, z], *d);
                        assert!((t[x + nx * y] - want).abs() < 1e-12, "dir {di} at ({x},{y},{z})");
                    }
                }
            });
        }
    }

    #[test]
    fn uniform_cube_has_closed_form_attenuation() {
        let n = 9;
        let s = 0.2f32;
        let (sigma, mut info) = grid([n, n, n], |_, _, _| s);
        info.spacing = [1.0; 3];
        for d in [[0, 0, 1], [1, 0, 0], [1, 1, 0], [-1, 1, 1], [0, -1, -1]] {
            sweep_direction(&sigma, &info, d, |z, t| {
                for y in 0..n {
                    for x in 0..n {
                        // Voxels strictly further along d before leaving the cube.
                        let c = [x, y, z];
                        let steps = (0..3)
                            .map(|a| match d[a] {
                                1 => n - 1 - c[a],
                                -1 => c[a],
                                _ => usize::MAX,
                            })
                            .min()
                            .unwrap();
                        let l = step_length(d, info.spacing);
                        let want = (-(s as f64) * l * steps as f64).exp();
                        let got = (-t[x + n * y]).exp();
                        assert!((got - want).abs() < 1e-6, "{d:?} at {c:?}: {got} vs {want}");
                    }
                }
            });
        }
    }
}
