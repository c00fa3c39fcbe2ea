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

fn gcd(a: i32, b: i32) -> i32 {
    if b == 0 { a.abs() } else { gcd(b, a % b) }
}

/// Direction `d` of order `m` reduced to its shortest lattice step `d / g` and the number of
/// samples `m / g` taken along one such step (g, the components' gcd, divides m).
pub fn reduce(d: [i32; 3], m: usize) -> ([i32; 3], usize) {
    let g = gcd(gcd(d[0], d[1]), d[2]).max(1);
    (d.map(|c| c / g), m / g as usize)
}

/// The extinction a lattice step `d` gathers, as a stencil: the samples at `v + j d / n`,
/// j = 1..n, each trilinear between voxels, merged into (offset x, offset y, slices ahead
/// along d_z, weight). For n = 1 it is the one voxel `v + d`.
fn stencil(d: [i32; 3], n: usize) -> Vec<(i64, i64, usize, f64)> {
    let mut taps: Vec<(i64, i64, usize, f64)> = Vec::new();
    for j in 1..=n {
        let p = [0, 1, 2].map(|a| j as f64 * d[a] as f64 / n as f64);
        for corner in 0..8 {
            let mut o = [0i64; 3];
            let mut w = 1.0;
            for a in 0..3 {
                let lo = p[a].floor();
                let f = p[a] - lo;
                let hi = corner >> a & 1 == 1;
                w *= if hi { f } else { 1.0 - f };
                o[a] = lo as i64 + hi as i64;
            }
            if w <= 0.0 {
                continue;
            }
            let k = o[2].unsigned_abs() as usize; // d_z and the offset share a sign
            match taps.iter_mut().find(|t| (t.0, t.1, t.2) == (o[0], o[1], k)) {
                Some(t) => t.3 += w,
                None => taps.push((o[0], o[1], k, w)),
            }
        }
    }
    taps
}

/// The state of one direction's sweep: the last slices of optical depths (f64), advanced one
/// z-slice at a time in the direction's sweep order (far end of `d` first). Streaming pack
/// feeds it slices from disk; [`sweep_direction`] from memory.
///
/// A direction `d` of order `m` (see [`Set`](super::directions::Set)) is swept in whole
/// lattice steps `d' = d / gcd(d)`, so the recurrence never interpolates optical depth:
/// `tau(v) = l * sum_{j=1..n} sigma~(v + j d' / n) + tau(v + d')`, n = m / gcd(d), where
/// `sigma~` is trilinear between voxels (zero outside) and `l` the world length of `d' / n`.
/// That is exactly the march `sum_{k>=1} sigma~(v + k d / m) l` of [`tau_direct_rational`]:
/// the ray through the voxel, sampled once per voxel along its dominant axis. For the paper's
/// 26 (n = 1) it is `sigma(v + d) l + tau(v + d)`. A step reaches back up to |d'_z| slices,
/// so as many are kept.
pub struct DirectionSweep {
    d: [i32; 3],
    dims: [usize; 3],
    l: f64,
    /// Optical depths of the last |d'_z| slices, the most recent last.
    ring: std::collections::VecDeque<Vec<f64>>,
    cur: Vec<f64>,
    xs: Vec<usize>,
    ys: Vec<usize>,
    /// For directions of denser sets (n > 1): the extinction a step gathers.
    stencil: Option<Vec<(i64, i64, usize, f64)>>,
}

impl DirectionSweep {
    /// Direction `d` of the set of order `m`.
    pub fn rational(d: [i32; 3], m: usize, info: &VolumeInfo) -> Self {
        let [nx, ny, _] = info.dims;
        let (d, n) = reduce(d, m);
        let l = rational_step_length(d, n, info.spacing);
        let stencil = (n > 1).then(|| stencil(d, n));
        // Within a slice, a direction reads the same slice further along it: visit that end first.
        let ys: Vec<usize> = if d[1] > 0 { (0..ny).rev().collect() } else { (0..ny).collect() };
        let xs: Vec<usize> = if d[0] > 0 { (0..nx).rev().collect() } else { (0..nx).collect() };
        DirectionSweep { d, dims: info.dims, l, ring: Default::default(), cur: Vec::new(), xs, ys, stencil }
    }

    /// How many slices ahead along d_z a step reads (extinction and depth): |d'_z|.
    pub fn reach(&self) -> usize {
        self.d[2].unsigned_abs() as usize
    }

    /// The z-slices in the order this direction must visit them.
    pub fn z_order(&self) -> Box<dyn Iterator<Item = usize>> {
        z_order(self.d[2], self.dims[2])
    }

    /// Computes the next slice of the sweep order. `window[k]` is the extinction of slice
    /// `z + k sign(d_z)` for k = 0..=[`reach`](Self::reach) (slice z itself first); slices
    /// past the volume's end are simply missing. Returns the optical depths.
    pub fn step(&mut self, window: &[&[f32]]) -> &[f64] {
        let reach = self.reach();
        let len = self.dims[0] * self.dims[1];
        if reach > 0 && !self.cur.is_empty() {
            self.ring.push_back(std::mem::take(&mut self.cur));
        }
        // Recycle the slice that fell out of reach.
        let mut out = if self.ring.len() > reach { self.ring.pop_front().unwrap() } else { std::mem::take(&mut self.cur) };
        out.resize(len, 0.0);
        // The depth slice a step lands in: `reach` slices back (none yet: outside the volume).
        let behind: Option<&[f64]> = (reach > 0 && self.ring.len() == reach).then(|| &self.ring[0][..]);
        match &self.stencil {
            None => whole_step(&mut out, self.d, self.dims, self.l, window, behind, &self.xs, &self.ys),
            Some(st) => stencil_step(&mut out, self.d, self.dims, self.l, st, window, behind, &self.xs, &self.ys),
        }
        self.cur = out;
        &self.cur
    }
}

/// The order in which a sweep of a direction with z component `dz` visits `nz` slices: the far
/// end of the direction first (descending z when it points up the slices).
pub fn z_order(dz: i32, nz: usize) -> Box<dyn Iterator<Item = usize>> {
    if dz > 0 {
        Box::new((0..nz).rev())
    } else {
        Box::new(0..nz)
    }
}

/// A unit lattice step (the paper's 26): `tau(v) = sigma(v + d) l + tau(v + d)`.
#[allow(clippy::too_many_arguments)]
fn whole_step(out: &mut [f64], d: [i32; 3], dims: [usize; 3], l: f64, window: &[&[f32]], behind: Option<&[f64]>, xs: &[usize], ys: &[usize]) {
    let [nx, ny, _] = dims;
    let [dx, dy, dz] = d;
    let ahead = if dz == 0 { window.first() } else { window.get(1) };
    let (Some(ahead), true) = (ahead, dz == 0 || behind.is_some()) else {
        out.fill(0.0);
        return;
    };
    // Columns whose neighbour along d lies inside the slice: a contiguous range.
    let (xa, xb) = match dx {
        1 => (0, nx.saturating_sub(1)),
        -1 => (1.min(nx), nx),
        _ => (0, nx),
    };
    for &y in ys {
        let row = nx * y;
        let y2 = y as i64 + dy as i64;
        if y2 < 0 || y2 as usize >= ny {
            out[row..row + nx].fill(0.0);
            continue;
        }
        let src_row = (nx as i64 * y2 + dx as i64) as usize; // index of (x + dx, y2) minus x
        out[row..row + xa].fill(0.0);
        out[row + xb..row + nx].fill(0.0);
        if let Some(behind) = behind {
            // Reads the previous slice only: no dependency within the row.
            let b = &behind[src_row + xa..src_row + xb];
            let sig = &ahead[src_row + xa..src_row + xb];
            for ((c, &b), &s) in out[row + xa..row + xb].iter_mut().zip(b).zip(sig) {
                *c = s as f64 * l + b;
            }
        } else if dy != 0 {
            // Reads another row of this slice, already finished (rows go far end first).
            for x in xa..xb {
                let j = src_row + x;
                out[row + x] = ahead[j] as f64 * l + out[j];
            }
        } else {
            // Along the row itself: visit the far end first.
            for &x in xs {
                if x >= xa && x < xb {
                    let j = src_row + x;
                    out[row + x] = ahead[j] as f64 * l + out[j];
                }
            }
        }
    }
}

/// A lattice step of a denser set: the stencil's extinction plus the depth where it lands.
#[allow(clippy::too_many_arguments)]
fn stencil_step(out: &mut [f64], d: [i32; 3], dims: [usize; 3], l: f64, st: &[(i64, i64, usize, f64)], window: &[&[f32]], behind: Option<&[f64]>, xs: &[usize], ys: &[usize]) {
    let [nx, ny, _] = dims;
    let [dx, dy, dz] = d;
    let inside = |x: i64, y: i64| x >= 0 && y >= 0 && x < nx as i64 && y < ny as i64;
    let cell = |x: usize, y: usize, out: &mut [f64]| {
        let mut sigma = 0.0;
        for &(ox, oy, k, w) in st {
            let (x2, y2) = (x as i64 + ox, y as i64 + oy);
            if let (true, Some(slice)) = (inside(x2, y2), window.get(k)) {
                sigma += w * slice[x2 as usize + nx * y2 as usize] as f64;
            }
        }
        let (x2, y2) = (x as i64 + dx as i64, y as i64 + dy as i64);
        let rest = if !inside(x2, y2) {
            0.0
        } else if dz == 0 {
            out[x2 as usize + nx * y2 as usize]
        } else {
            behind.map_or(0.0, |b| b[x2 as usize + nx * y2 as usize])
        };
        out[x + nx * y] = sigma * l + rest;
    };
    if dz == 0 && dy == 0 {
        // Lands in this row: visit its far end first.
        for y in 0..ny {
            for &x in xs {
                cell(x, y, out);
            }
        }
    } else {
        // Lands in another row of this slice (rows far end first) or in an earlier slice.
        for &y in ys {
            for x in 0..nx {
                cell(x, y, out);
            }
        }
    }
}

/// A sparse twin of [`DirectionSweep`] for the unit lattice steps (the paper's 26, and any
/// direction of a denser set that reduces to one): the optical depth is kept per ray, not per
/// voxel, so a slice costs only its voxels with material.
///
/// Every voxel of a slice lies on its own ray of direction `d`, and the ray through `v` meets
/// the next slice in sweep order at `v - d`. Indexing the state by ray, sheared with the
/// slice (`slot(v) = (x - d_x d_s s) mod n_x, ...`, where `s` is the coordinate the sweep
/// advances along and `d_s = +-1` its step), makes the shift between slices free: the slot of
/// `v` holds `tau(v)` when `v` is reached, and adding `sigma(v) l` to it gives `tau(v - d)`.
/// The sums are the dense sweep's, term for term in the same order (a voxel without material
/// adds nothing there, `0 * l + tau = tau` exactly), so the optical depths are the same bits.
/// Rays entering the volume reuse the slots of rays that left it, which are reset first.
pub struct ShearedSweep {
    d: [i32; 3],
    dims: [usize; 3],
    l: f64,
    /// One slot per ray crossing a slice (or a row, for directions within a slice).
    state: Vec<f64>,
    started: bool,
}

impl ShearedSweep {
    /// Direction `d` of order `m`, if it reduces to a unit lattice step (`None` otherwise: the
    /// dense [`DirectionSweep`] interpolates those).
    pub fn rational(d: [i32; 3], m: usize, info: &VolumeInfo) -> Option<Self> {
        let (d, n) = reduce(d, m);
        if n != 1 || d.iter().any(|c| c.abs() > 1) || d == [0; 3] {
            return None;
        }
        let l = rational_step_length(d, n, info.spacing);
        let [nx, ny, _] = info.dims;
        let slots = if d[2] != 0 { nx * ny } else { nx };
        Some(ShearedSweep { d, dims: info.dims, l, state: vec![0.0; slots], started: false })
    }

    /// The z-slices in the order this direction must visit them (the far end of `d` first).
    pub fn z_order(&self) -> Box<dyn Iterator<Item = usize>> {
        z_order(self.d[2], self.dims[2])
    }

    /// Slice `z` (the next in [`z_order`](Self::z_order)) given its voxels with material:
    /// their coordinates `xs`, `ys` and extinctions, in increasing index order (y, then x).
    /// Writes the optical depth of each into `tau` (same order).
    pub fn step(&mut self, z: usize, xs: &[u32], ys: &[u32], sigma: &[f32], tau: &mut Vec<f64>) {
        let [nx, ny, _] = self.dims;
        let [dx, dy, dz] = self.d;
        let l = self.l;
        tau.clear();
        tau.resize(sigma.len(), 0.0);
        let st = &mut self.state;
        if dz != 0 {
            if !self.started {
                self.started = true;
            } else {
                // Rays entering through the side faces take the slots of the rays that left.
                if dx != 0 {
                    let xe = if dx > 0 { nx - 1 } else { 0 };
                    let sx = shear(xe, dx * dz, z, nx);
                    for y in 0..ny {
                        st[sx + nx * y] = 0.0;
                    }
                }
                if dy != 0 {
                    let ye = if dy > 0 { ny - 1 } else { 0 };
                    let sy = shear(ye, dy * dz, z, ny);
                    st[nx * sy..nx * sy + nx].fill(0.0);
                }
            }
            let ox = shear(0, dx * dz, z, nx);
            let oy = shear(0, dy * dz, z, ny);
            for j in 0..sigma.len() {
                let mut sx = xs[j] as usize + ox;
                if sx >= nx {
                    sx -= nx;
                }
                let mut sy = ys[j] as usize + oy;
                if sy >= ny {
                    sy -= ny;
                }
                let s = &mut st[sx + nx * sy];
                let t = *s;
                tau[j] = t;
                *s = sigma[j] as f64 * l + t;
            }
        } else if dy != 0 {
            // Rows of the slice in order, far row first; the slots are sheared along y.
            st.fill(0.0);
            let xe = if dx > 0 { nx - 1 } else { 0 };
            let mut visit = |j: usize, last_row: &mut Option<u32>| {
                let y = ys[j];
                if dx != 0 && *last_row != Some(y) {
                    // Every row between holds no material: the entering slots of all of them.
                    let from = match *last_row {
                        None => y as i64,
                        Some(r) => r as i64 - dy as i64,
                    };
                    let mut r = from;
                    loop {
                        st[shear(xe, dx * dy, r as usize, nx)] = 0.0;
                        if r == y as i64 {
                            break;
                        }
                        r -= dy as i64;
                    }
                }
                *last_row = Some(y);
                let s = &mut st[shear(xs[j] as usize, dx * dy, y as usize, nx)];
                let t = *s;
                tau[j] = t;
                *s = sigma[j] as f64 * l + t;
            };
            let mut last_row = None;
            if dy > 0 {
                (0..sigma.len()).rev().for_each(|j| visit(j, &mut last_row));
            } else {
                (0..sigma.len()).for_each(|j| visit(j, &mut last_row));
            }
        } else {
            // Along each row, far end first.
            let mut visit = |j: usize, row: &mut (Option<u32>, f64)| {
                if row.0 != Some(ys[j]) {
                    *row = (Some(ys[j]), 0.0);
                }
                tau[j] = row.1;
                row.1 += sigma[j] as f64 * l;
            };
            let mut row = (None, 0.0);
            if dx > 0 {
                (0..sigma.len()).rev().for_each(|j| visit(j, &mut row));
            } else {
                (0..sigma.len()).for_each(|j| visit(j, &mut row));
            }
        }
    }
}

/// The slot of coordinate `c` at sweep position `s` for a shear of `k = d_c d_s`:
/// `(c - k s) mod n`.
fn shear(c: usize, k: i32, s: usize, n: usize) -> usize {
    (c as i64 - k as i64 * s as i64).rem_euclid(n as i64) as usize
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
    let sz = d[2].signum() as i64;
    for z in sweep.z_order() {
        let window: Vec<&[f32]> = (0..=sweep.reach() as i64)
            .map(|k| z as i64 + k * sz)
            .take_while(|&z2| z2 >= 0 && z2 < nz as i64)
            .map(|z2| &sigma[z2 as usize * slice..(z2 as usize + 1) * slice])
            .collect();
        let t = sweep.step(&window);
        sink(z, t);
    }
}

/// Extinction at the continuous index point `p` (voxel centres at whole coordinates),
/// trilinear between voxels and zero outside the volume; `sigma_at` reads one voxel.
pub fn sigma_between(sigma_at: &dyn Fn([usize; 3]) -> f32, dims: [usize; 3], p: [f64; 3]) -> f64 {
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
pub fn march_rational(sigma_at: &dyn Fn([usize; 3]) -> f32, info: &VolumeInfo, v: [usize; 3], d: [i32; 3], m: usize) -> f64 {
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

/// The brute-force twin of [`sweep_rational`] for one voxel of the dense grid `sigma`.
pub fn tau_direct_rational(sigma: &[f32], info: &VolumeInfo, v: [usize; 3], d: [i32; 3], m: usize) -> f64 {
    let n = info.dims;
    march_rational(&|c: [usize; 3]| sigma[c[0] + n[0] * (c[1] + n[1] * c[2])], info, v, d, m)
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
        Self::build_classified(vol, tf, crate::model::classify::DEFAULT_SAMPLES, progress)
    }

    /// [`FreeVoxels::build`] with `samples` TF samples per axis over each voxel's box
    /// ([`crate::model::classify`]; 1: at the centre), as `fvtool pack --classify-samples`.
    pub fn build_classified(vol: &Volume, tf: &CompiledTf, samples: usize, progress: &(dyn Fn(u64, u64) + Sync)) -> Result<Self, String> {
        let info = vol.info.clone();
        let n = info.voxel_count();
        if n > u32::MAX as usize {
            return Err(format!("{n} voxels is too many to render in memory; pack the volume first"));
        }
        let classifier = crate::model::classify::Classifier::new(tf, samples)?;
        let [nx, ny, nz] = info.dims;
        let slice = nx * ny;
        // Voxel `i`'s extinction and colour, from its slice and the slices on either side.
        let classify = |i: usize| {
            let z = i / slice.max(1);
            let at = |z: usize| &vol.data[z * slice..(z + 1) * slice];
            classifier.voxel(at(z.saturating_sub(1)), at(z), at((z + 1).min(nz - 1)), nx, ny, i % nx, (i / nx) % ny)
        };
        let mut sigma_grid = vec![0f32; n];
        sigma_grid.par_chunks_mut(nx.max(1)).enumerate().for_each_init(
            || (Vec::new(), Vec::new()),
            |(lo, hi), (r, row)| {
                let (z, y) = (r / ny, r % ny);
                let at = |z: usize| &vol.data[z * slice..(z + 1) * slice];
                classifier.row(at(z.saturating_sub(1)), at(z), at((z + 1).min(nz - 1)), nx, ny, y, (lo, hi), |x, sigma, _| row[x] = sigma as f32);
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

    /// The sheared sweep gives the dense sweep's optical depths bit for bit, at every voxel
    /// with material, for every unit direction of every set and grids thin in any axis.
    #[test]
    fn the_sheared_sweep_gives_the_dense_sweep_s_bits() {
        use crate::model::directions::Set;
        let mut checked = 0;
        for dims in [[7, 5, 6], [1, 4, 3], [5, 1, 4], [6, 3, 1], [2, 9, 5]] {
            // Sparse material: about a third of the voxels, some whole rows and slices empty.
            let (sigma, info) = grid(dims, |x, y, z| {
                let h = (x * 31 + y * 17 + z * 7 + x * y * 3) % 13;
                if h < 5 && y != 1 && z != 2 { 0.05 + h as f32 * 0.11 } else { 0.0 }
            });
            let [nx, ny, nz] = dims;
            let slice = nx * ny;
            for m in 1..=crate::model::directions::MAX_ORDER {
                for &d in Set::of_order(m).unwrap().vectors() {
                    let Some(mut sheared) = ShearedSweep::rational(d, m, &info) else { continue };
                    let mut dense = vec![0.0; slice * nz];
                    sweep_rational(&sigma, &info, d, m, |z, t| dense[z * slice..(z + 1) * slice].copy_from_slice(t));
                    let mut tau = Vec::new();
                    for z in sheared.z_order() {
                        let idx: Vec<usize> = (0..slice).filter(|&i| sigma[z * slice + i] > 0.0).collect();
                        let xs: Vec<u32> = idx.iter().map(|&i| (i % nx) as u32).collect();
                        let ys: Vec<u32> = idx.iter().map(|&i| (i / nx) as u32).collect();
                        let s: Vec<f32> = idx.iter().map(|&i| sigma[z * slice + i]).collect();
                        sheared.step(z, &xs, &ys, &s, &mut tau);
                        for (j, &i) in idx.iter().enumerate() {
                            assert_eq!(tau[j].to_bits(), dense[z * slice + i].to_bits(), "d {d:?} m {m} dims {dims:?} voxel {i} slice {z}");
                            checked += 1;
                        }
                    }
                }
            }
        }
        assert!(checked > 1000);
        // Only unit steps are sheared: the paper's 26 all are.
        let info = grid([2, 2, 2], |_, _, _| 0.0).1;
        assert!(directions::DIRECTIONS.iter().all(|&d| ShearedSweep::rational(d, 1, &info).is_some()));
        assert!(ShearedSweep::rational([2, 1, 0], 2, &info).is_none());
    }

    #[test]
    fn denser_sets_sweep_like_the_direct_march() {
        use crate::model::directions::Set;
        let (sigma, info) = grid([7, 5, 6], |x, y, z| ((x * 31 + y * 17 + z * 7) % 11) as f32 * 0.03);
        let [nx, ny, _] = info.dims;
        for m in 1..=crate::model::directions::MAX_ORDER {
            let set = Set::of_order(m).unwrap();
            for (di, &d) in set.vectors().iter().enumerate() {
                let mut seen = 0;
                sweep_rational(&sigma, &info, d, m, |z, t| {
                    seen += 1;
                    for y in 0..ny {
                        for x in 0..nx {
                            let want = tau_direct_rational(&sigma, &info, [x, y, z], d, m);
                            assert!((t[x + nx * y] - want).abs() < 1e-9, "order {m} dir {di} {d:?} at ({x},{y},{z}): {} vs {want}", t[x + nx * y]);
                        }
                    }
                });
                assert_eq!(seen, 6);
            }
        }
        // Order 1 through the twin is the paper's march.
        for d in directions::DIRECTIONS {
            assert!((tau_direct_rational(&sigma, &info, [3, 2, 4], d, 1) - tau_direct(&sigma, &info, [3, 2, 4], d)).abs() < 1e-12);
        }
    }

    #[test]
    fn a_fractional_ray_through_a_uniform_medium_counts_its_samples() {
        // A ray of (2, 1, 0) / 2 through a uniform medium takes one sample per voxel of x;
        // while it stays inside, each sample is the medium's.
        let n = 12;
        let s = 0.1f32;
        let (sigma, mut info) = grid([n, n, n], |_, _, _| s);
        info.spacing = [1.0, 2.0, 0.5];
        for (d, m) in [([2i32, 1, 0], 2usize), ([-3, 1, 2], 3), ([1, -2, 4], 4), ([3, 3, -1], 3), ([4, 2, 2], 4)] {
            let a = (0..3).max_by_key(|&k| (d[k].abs(), k)).unwrap();
            let l = rational_step_length(d, m, info.spacing);
            let mut checked = 0;
            sweep_rational(&sigma, &info, d, m, |z, tau| {
                for y in 0..n {
                    for x in 0..n {
                        let v = [x, y, z];
                        let steps = if d[a] > 0 { n - 1 - v[a] } else { v[a] };
                        let end = |k: usize| v[k] as f64 + d[k] as f64 / m as f64 * steps as f64;
                        if (0..3).all(|k| end(k) >= 0.0 && end(k) <= (n - 1) as f64) {
                            let want = s as f64 * l * steps as f64;
                            assert!((tau[x + n * y] - want).abs() < 1e-9, "{d:?}/{m} at {v:?}: {} vs {want}", tau[x + n * y]);
                            checked += 1;
                        }
                    }
                }
            });
            assert!(checked > 100, "{d:?}: only {checked} voxels checked");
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
