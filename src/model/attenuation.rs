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

/// World length of one step `d / m` of direction `d` of order `m`.
pub fn rational_step_length(d: [i32; 3], m: usize, spacing: [f64; 3]) -> f64 {
    let v = [0, 1, 2].map(|a| d[a] as f64 / m as f64 * spacing[a]);
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

/// Where a step `d / m` lands when some of its components are fractional: up to four taps
/// (offset in voxels, bilinear weight) around `v + d / m`, on the plane one voxel further along
/// the dominant axis.
#[derive(Clone, Debug)]
struct Taps {
    /// The axis stepped by one whole voxel (z when |d_z| = m, else y when |d_y| = m, else x).
    axis: usize,
    taps: Vec<([i64; 3], f64)>,
}

impl Taps {
    fn new(d: [i32; 3], m: usize) -> Taps {
        let m = m as i32;
        let axis = if d[2].abs() == m { 2 } else if d[1].abs() == m { 1 } else { 0 };
        let mut taps = vec![([0i64; 3], 1.0f64)];
        for a in 0..3 {
            let s = d[a] as f64 / m as f64;
            let parts: Vec<(i64, f64)> = if s == s.trunc() {
                vec![(s as i64, 1.0)]
            } else if s > 0.0 {
                vec![(0, 1.0 - s), (1, s)]
            } else {
                vec![(-1, -s), (0, 1.0 + s)]
            };
            taps = taps.iter().flat_map(|(o, w)| parts.iter().map(move |&(k, wk)| {
                let mut o = *o;
                o[a] = k;
                (o, w * wk)
            })).collect();
        }
        Taps { axis, taps }
    }
}

/// The state of one direction's sweep: one slice of optical depths (f64), advanced one
/// z-slice at a time in the direction's sweep order (far end of `d` first). Streaming pack
/// feeds it slices from disk; [`sweep_direction`] from memory.
///
/// A direction `d` of order `m` (see [`Set`](super::directions::Set)) steps by `d / m`; where
/// that is a whole voxel (the paper's 26, and their multiples in denser sets) the optical depth
/// of a voxel is the next voxel's extinction times the step plus the next voxel's depth, exactly;
/// where a component is fractional, both are interpolated bilinearly where the step lands
/// (`tau(v) = sum_t w_t (sigma(v + o_t) l + tau(v + o_t))`, outside the volume zero), on the
/// plane one voxel further along the dominant axis. That plane is the previous slice (dominant
/// z) or a row or column of this slice and the previous one, finished before it is read.
pub struct DirectionSweep {
    d: [i32; 3],
    dims: [usize; 3],
    l: f64,
    prev: Vec<f64>,
    cur: Vec<f64>,
    xs: Vec<usize>,
    ys: Vec<usize>,
    taps: Option<Taps>,
}

impl DirectionSweep {
    /// A direction of the paper's 26 (a unit lattice step).
    pub fn new(d: [i32; 3], info: &VolumeInfo) -> Self {
        Self::rational(d, 1, info)
    }

    /// Direction `d` of the set of order `m`.
    pub fn rational(d: [i32; 3], m: usize, info: &VolumeInfo) -> Self {
        let [nx, ny, _] = info.dims;
        let whole = d.iter().all(|&c| c % m as i32 == 0);
        let l = rational_step_length(d, m, info.spacing);
        let (taps, d) = if whole { (None, d.map(|c| c / m as i32)) } else { (Some(Taps::new(d, m)), d.map(|c| c.signum())) };
        // Within a slice, a direction reads the same slice further along it: visit that end first.
        let ys: Vec<usize> = if d[1] > 0 { (0..ny).rev().collect() } else { (0..ny).collect() };
        let xs: Vec<usize> = if d[0] > 0 { (0..nx).rev().collect() } else { (0..nx).collect() };
        DirectionSweep { d, dims: info.dims, l, prev: vec![0.0; nx * ny], cur: vec![0.0; nx * ny], xs, ys, taps }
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

    /// Computes slice `z` from the extinction of slice `z` (`here`) and of `ahead`, the slice
    /// `z + sign(d_z)` (for d_z = 0, slice `z` itself; ignored when that slice is outside the
    /// volume). Returns the optical depths.
    pub fn step(&mut self, z: usize, here: &[f32], ahead: &[f32]) -> &[f64] {
        std::mem::swap(&mut self.prev, &mut self.cur);
        if let Some(taps) = self.taps.take() {
            self.step_fractional(z, &taps, here, ahead);
            self.taps = Some(taps);
            return &self.cur;
        }
        let [nx, ny, nz] = self.dims;
        let [dx, dy, dz] = self.d;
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
                    self.cur[row + x] = here[j] as f64 * l + self.cur[j];
                }
            } else {
                // Along the row itself: visit the far end first.
                for &x in &self.xs {
                    if x >= xa && x < xb {
                        let j = src_row + x;
                        self.cur[row + x] = here[j] as f64 * l + self.cur[j];
                    }
                }
            }
        }
        &self.cur
    }

    fn step_fractional(&mut self, z: usize, taps: &Taps, here: &[f32], ahead: &[f32]) {
        let [nx, ny, nz] = self.dims;
        let l = self.l;
        let (prev, cur) = (&self.prev, &mut self.cur);
        let cell = |x: usize, y: usize, cur: &mut Vec<f64>| {
            let mut t = 0.0;
            for &(o, w) in &taps.taps {
                let (x2, y2, z2) = (x as i64 + o[0], y as i64 + o[1], z as i64 + o[2]);
                if x2 < 0 || y2 < 0 || z2 < 0 || x2 >= nx as i64 || y2 >= ny as i64 || z2 >= nz as i64 {
                    continue;
                }
                let j = x2 as usize + nx * y2 as usize;
                t += w * if o[2] == 0 { here[j] as f64 * l + cur[j] } else { ahead[j] as f64 * l + prev[j] };
            }
            cur[x + nx * y] = t;
        };
        if taps.axis == 0 {
            // Reads the column one further along x, in this slice too: columns far end first.
            for &x in &self.xs {
                for y in 0..ny {
                    cell(x, y, cur);
                }
            }
        } else {
            // Dominant y reads the row one further along y; dominant z the previous slice only.
            for &y in &self.ys {
                for x in 0..nx {
                    cell(x, y, cur);
                }
            }
        }
    }
}

/// Sweeps direction `d` over the dense extinction grid `sigma` (x fastest), calling
/// `sink(z, tau)` with each finished slice of optical depths, in the sweep's z order (far end
/// of `d` first). Accumulates in f64.
pub fn sweep_direction(sigma: &[f32], info: &VolumeInfo, d: [i32; 3], sink: impl FnMut(usize, &[f64])) {
    sweep_rational(sigma, info, d, 1, sink)
}

/// [`sweep_direction`] for direction `d` of the set of order `m`.
pub fn sweep_rational(sigma: &[f32], info: &VolumeInfo, d: [i32; 3], m: usize, mut sink: impl FnMut(usize, &[f64])) {
    let [nx, ny, nz] = info.dims;
    let slice = nx * ny;
    let mut sweep = DirectionSweep::rational(d, m, info);
    for z in sweep.z_order() {
        let za = (z as i64 + d[2].signum() as i64).clamp(0, nz as i64 - 1) as usize;
        let t = sweep.step(z, &sigma[z * slice..(z + 1) * slice], &sigma[za * slice..(za + 1) * slice]);
        sink(z, t);
    }
}

/// The brute-force twin of [`sweep_rational`]: the same recurrence over the whole grid, plane
/// by plane along the dominant axis (no slices, no sweep state). Returns the optical depth of
/// every voxel, x fastest.
pub fn tau_rational_planes(sigma: &[f32], info: &VolumeInfo, d: [i32; 3], m: usize) -> Vec<f64> {
    let [nx, ny, nz] = info.dims;
    let n = [nx, ny, nz];
    let l = rational_step_length(d, m, info.spacing);
    let taps = Taps::new(d, m);
    let a = taps.axis;
    let s_a = d[a].signum() as i64;
    let mut tau = vec![0f64; sigma.len()];
    let far_first: Vec<usize> = if s_a > 0 { (0..n[a]).rev().collect() } else { (0..n[a]).collect() };
    for ia in far_first {
        for z in 0..nz {
            for y in 0..ny {
                for x in 0..nx {
                    let v = [x, y, z];
                    if v[a] != ia {
                        continue;
                    }
                    let mut t = 0.0;
                    for &(o, w) in &taps.taps {
                        let q = [0, 1, 2].map(|k| v[k] as i64 + o[k]);
                        if (0..3).any(|k| q[k] < 0 || q[k] >= n[k] as i64) {
                            continue;
                        }
                        let j = q[0] as usize + nx * (q[1] as usize + ny * q[2] as usize);
                        t += w * (sigma[j] as f64 * l + tau[j]);
                    }
                    tau[x + nx * (y + ny * z)] = t;
                }
            }
        }
    }
    tau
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
    fn denser_sets_sweep_like_their_plane_by_plane_twin() {
        use crate::model::directions::Set;
        let (sigma, info) = grid([7, 5, 6], |x, y, z| ((x * 31 + y * 17 + z * 7) % 11) as f32 * 0.03);
        let [nx, ny, _] = info.dims;
        for m in 1..=crate::model::directions::MAX_ORDER {
            let set = Set::of_order(m).unwrap();
            for (di, &d) in set.vectors().iter().enumerate() {
                let want = tau_rational_planes(&sigma, &info, d, m);
                let mut seen = 0;
                sweep_rational(&sigma, &info, d, m, |z, t| {
                    seen += 1;
                    for i in 0..nx * ny {
                        assert!((t[i] - want[z * nx * ny + i]).abs() < 1e-12, "order {m} dir {di} {d:?} at {i} of slice {z}: {} vs {}", t[i], want[z * nx * ny + i]);
                    }
                });
                assert_eq!(seen, 6);
            }
        }
        // Order 1 through the twin is the paper's march.
        for d in directions::DIRECTIONS {
            let want = tau_rational_planes(&sigma, &info, d, 1);
            assert!((want[3 + nx * (2 + ny * 4)] - tau_direct(&sigma, &info, [3, 2, 4], d)).abs() < 1e-12);
        }
    }

    #[test]
    fn fractional_steps_through_a_uniform_medium_count_whole_steps() {
        // Away from the sides, a ray of (2, 1, 0) / 2 through a uniform medium crosses one
        // step per voxel of x until it leaves: its depth is exactly that many steps.
        let n = 12;
        let s = 0.1f32;
        let (sigma, mut info) = grid([n, n, n], |_, _, _| s);
        info.spacing = [1.0, 2.0, 0.5];
        for (d, m) in [([2, 1, 0], 2), ([-3, 1, 2], 3), ([1, -2, 4], 4), ([3, 3, -1], 3)] {
            let tau = tau_rational_planes(&sigma, &info, d, m);
            let a = (0..3).max_by_key(|&k| (d[k].abs(), k)).unwrap();
            let l = rational_step_length(d, m, info.spacing);
            let mut checked = 0;
            for z in 0..n {
                for y in 0..n {
                    for x in 0..n {
                        let v = [x, y, z];
                        let steps = if d[a] > 0 { n - 1 - v[a] } else { v[a] };
                        // Every path of the interpolation (it spreads like a binomial, each
                        // step landing on the voxel below or above the ray) stays inside.
                        let inside = (0..3).all(|k| {
                            let sk = d[k] as f64 / m as f64;
                            let (lo, hi) = (v[k] as f64 + sk.floor() * steps as f64, v[k] as f64 + sk.ceil() * steps as f64);
                            k == a || (lo >= 0.0 && hi <= (n - 1) as f64)
                        });
                        if inside {
                            let want = s as f64 * l * steps as f64;
                            assert!((tau[x + n * (y + n * z)] - want).abs() < 1e-6 * want.max(1.0), "{d:?}/{m} at {v:?}: {} vs {want}", tau[x + n * (y + n * z)]);
                            checked += 1;
                        }
                    }
                }
            }
            assert!(checked > 50, "{d:?}: only {checked} voxels checked");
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
