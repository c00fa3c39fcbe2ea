//! The stored lattice directions' optical depth, swept one direction at a time in one pass
//! over z-slices: whole steps for the 26 directions, a stencil (or a sheared pass) for the
//! rational directions of denser sets.

use crate::model::volume::VolumeInfo;

/// World length of one step along lattice direction `d`.
pub fn step_length(d: [i32; 3], spacing: [f64; 3]) -> f64 {
    let v = [d[0] as f64 * spacing[0], d[1] as f64 * spacing[1], d[2] as f64 * spacing[2]];
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

/// World length of one step `d / m` of direction `d` of order `m`.
pub(crate) fn rational_step_length(d: [i32; 3], m: usize, spacing: [f64; 3]) -> f64 {
    let v = [0, 1, 2].map(|a| d[a] as f64 / m as f64 * spacing[a]);
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

pub(crate) fn gcd(a: i32, b: i32) -> i32 {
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
pub(crate) fn stencil(d: [i32; 3], n: usize) -> Vec<(i64, i64, usize, f64)> {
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
/// That is exactly the march `sum_{k>=1} sigma~(v + k d / m) l` of [`crate::testing::tau_direct_rational`]:
/// the ray through the voxel, sampled once per voxel along its dominant axis. For the paper's
/// 26 (n = 1) it is `sigma(v + d) l + tau(v + d)`. A step reaches back up to |d'_z| slices,
/// so as many are kept.
pub struct DirectionSweep {
    pub(crate) d: [i32; 3],
    pub(crate) dims: [usize; 3],
    pub(crate) l: f64,
    /// Optical depths of the last |d'_z| slices, the most recent last.
    pub(crate) ring: std::collections::VecDeque<Vec<f64>>,
    pub(crate) cur: Vec<f64>,
    pub(crate) xs: Vec<usize>,
    pub(crate) ys: Vec<usize>,
    /// For directions of denser sets (n > 1): the extinction a step gathers.
    pub(crate) stencil: Option<Vec<(i64, i64, usize, f64)>>,
}

impl DirectionSweep {
    /// Direction `d` of the set of order `m`.
    pub(crate) fn rational(d: [i32; 3], m: usize, info: &VolumeInfo) -> Self {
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
    pub(crate) fn z_order(&self) -> Box<dyn Iterator<Item = usize>> {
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
pub(crate) fn z_order(dz: i32, nz: usize) -> Box<dyn Iterator<Item = usize>> {
    if dz > 0 {
        Box::new((0..nz).rev())
    } else {
        Box::new(0..nz)
    }
}

/// A unit lattice step (the paper's 26): `tau(v) = sigma(v + d) l + tau(v + d)`.
#[expect(clippy::too_many_arguments, reason = "a slice step of the lattice sweep, called per slice with the sweep's own state")]
pub(crate) fn whole_step(out: &mut [f64], d: [i32; 3], dims: [usize; 3], l: f64, window: &[&[f32]], behind: Option<&[f64]>, xs: &[usize], ys: &[usize]) {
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
#[expect(clippy::too_many_arguments, reason = "a slice step of the lattice sweep, called per slice with the sweep's own state")]
pub(crate) fn stencil_step(out: &mut [f64], d: [i32; 3], dims: [usize; 3], l: f64, st: &[(i64, i64, usize, f64)], window: &[&[f32]], behind: Option<&[f64]>, xs: &[usize], ys: &[usize]) {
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
    pub(crate) d: [i32; 3],
    pub(crate) dims: [usize; 3],
    pub(crate) l: f64,
    /// One slot per ray crossing a slice (or a row, for directions within a slice).
    pub(crate) state: Vec<f64>,
    pub(crate) started: bool,
}

impl ShearedSweep {
    /// Direction `d` of order `m`, if it reduces to a unit lattice step (`None` otherwise: the
    /// dense [`DirectionSweep`] interpolates those).
    pub(crate) fn rational(d: [i32; 3], m: usize, info: &VolumeInfo) -> Option<Self> {
        let (d, n) = reduce(d, m);
        if n != 1 || d.iter().any(|c| c.abs() > 1) || d == [0; 3] {
            return None;
        }
        let l = rational_step_length(d, n, info.spacing);
        let [nx, ny, _] = info.dims;
        let slots = if d[2] != 0 { nx * ny } else { nx };
        Some(ShearedSweep { d, dims: info.dims, l, state: vec![0.0; slots], started: false })
    }

    #[cfg(test)]
    /// The z-slices in the order this direction must visit them (the far end of `d` first).
    pub(crate) fn z_order(&self) -> Box<dyn Iterator<Item = usize>> {
        z_order(self.d[2], self.dims[2])
    }

    /// Slice `z` (the next in `z_order`) given its voxels with material:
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
pub(crate) fn shear(c: usize, k: i32, s: usize, n: usize) -> usize {
    (c as i64 - k as i64 * s as i64).rem_euclid(n as i64) as usize
}

/// Sweeps direction `d` over the dense extinction grid `sigma` (x fastest), calling
/// `sink(z, tau)` with each finished slice of optical depths, in the sweep's z order (far end
/// of `d` first). Accumulates in f64.
pub fn sweep_direction(sigma: &[f32], info: &VolumeInfo, d: [i32; 3], sink: impl FnMut(usize, &[f64])) {
    sweep_rational(sigma, info, d, 1, sink)
}

/// [`sweep_direction`] for direction `d` of the set of order `m`.
pub(crate) fn sweep_rational(sigma: &[f32], info: &VolumeInfo, d: [i32; 3], m: usize, mut sink: impl FnMut(usize, &[f64])) {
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
