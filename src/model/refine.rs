//! View-refined attenuation: optical depth along the true viewing direction for every cell of
//! an extinction grid, in one pass (issue 7). The 26 stored directions are exact only for views
//! along them; off them a voxel's attenuation is taken along the wrong ray.
//!
//! For an orthographic view every ray is parallel, so the grid is crossed slice by slice
//! (along the direction's dominant axis, from the viewer's side) by a lattice of rays, one per
//! cell of an extended slice. Each ray sums extinction sampled bilinearly where it crosses each
//! slice (on cell centres for a lattice direction). A cell's optical depth is its own ray's,
//! sampled exactly over the first few slices toward the viewer ([`near_slices`]: the near field,
//! where occluders are sharp), plus beyond them the bilinear interpolation of the four lattice
//! rays around its own (the far field). Every depth is interpolated once, not once per slice: a
//! sweep that interpolated the accumulated depth slice after slice would blur shadows by several
//! voxels over a few hundred slices.
//!
//! Pure: a grid in, a grid out. Splatting stays order-free: the field is computed before any
//! splat and only read after.

use glam::DVec3;
use rayon::prelude::*;

/// Optical depth toward the viewer at the centres of a grid's cells.
pub struct TauField {
    pub dims: [usize; 3],
    pub data: Vec<f32>,
}

/// Slices toward the viewer over which a cell's own ray is sampled exactly.
pub const NEAR_SLICES: usize = 3;
const _: () = assert!(NEAR_SLICES >= 1);
/// Most slices of near field: near a lattice direction a ray drifts slowly across the cells,
/// so the near field is stretched until the drift reaches a whole cell, up to this many.
pub const MAX_NEAR_SLICES: usize = 8;

/// Near-field slices for a ray drifting `drift` cells per slice (the larger lateral component).
pub fn near_slices(drift: f64) -> usize {
    if drift <= 0.0 {
        return NEAR_SLICES;
    }
    ((1.0 / drift).ceil() as usize).clamp(NEAR_SLICES, MAX_NEAR_SLICES)
}

/// Adds to every cell `(i, j)` of `dst` (`dw` wide, rows of `dw`) the bilinear sample of `src`
/// (`sw x sh`, zero outside) at `(i + shift_x, j + shift_y)`. One shift for the whole plane, so
/// the weights are computed once; rows in parallel.
fn add_shifted(src: &[f64], sw: usize, sh: usize, dst: &mut [f64], dw: usize, shift_x: f64, shift_y: f64) {
    let (ox, oy) = (shift_x.floor(), shift_y.floor());
    let (fx, fy) = (shift_x - ox, shift_y - oy);
    let (ox, oy) = (ox as i64, oy as i64);
    let w = [(1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy];
    dst.par_chunks_mut(dw).enumerate().for_each(|(j, row)| {
        let y0 = j as i64 + oy;
        let rows = [y0, y0 + 1].map(|y| (y >= 0 && y < sh as i64).then(|| &src[y as usize * sw..(y as usize + 1) * sw]));
        for (k, r) in rows.iter().enumerate() {
            let Some(r) = r else { continue };
            let (wl, wr) = (w[2 * k], w[2 * k + 1]);
            // Source columns x0 = i + ox and x0 + 1; interior where both are inside.
            let lo = (-ox).clamp(0, dw as i64) as usize; // first i with x0 >= 0
            let hi = (sw as i64 - 1 - ox).clamp(0, dw as i64) as usize; // first i with x0 + 1 >= sw
            if lo < hi {
                // Slices of equal length, so the loop has no bounds checks and vectorises.
                let x0 = (lo as i64 + ox) as usize;
                let (left, right) = (&r[x0..x0 + hi - lo], &r[x0 + 1..x0 + 1 + hi - lo]);
                for ((d, &a), &b) in row[lo..hi].iter_mut().zip(left).zip(right) {
                    *d += wl * a + wr * b;
                }
            }
            // Edges: one of the two columns outside.
            for i in (0..lo.min(dw)).chain(hi.max(lo)..dw) {
                let x0 = i as i64 + ox;
                let mut v = 0.0;
                if x0 >= 0 && x0 < sw as i64 {
                    v += wl * r[x0 as usize];
                }
                if x0 + 1 >= 0 && x0 + 1 < sw as i64 {
                    v += wr * r[(x0 + 1) as usize];
                }
                row[i] += v;
            }
        }
    });
}

/// Appends a copy of `rays` to the last `keep` snapshots, reusing the oldest one's buffer once
/// `keep` are held (no allocation per slice).
fn push_snapshot(snapshots: &mut std::collections::VecDeque<Vec<f64>>, rays: &[f64], keep: usize) {
    let mut buf = if snapshots.len() >= keep { snapshots.pop_front().unwrap() } else { Vec::with_capacity(rays.len()) };
    buf.clear();
    buf.extend_from_slice(rays);
    snapshots.push_back(buf);
}

/// Optical depth along the unit index-space direction `toward` (toward the viewer) for every
/// cell of `sigma` (x fastest; per world length), cells of size `spacing`.
pub fn sweep_true_direction(sigma: &[f32], dims: [usize; 3], spacing: [f64; 3], toward: DVec3) -> TauField {
    let d = toward.to_array();
    let a = (0..3).max_by(|&i, &j| d[i].abs().total_cmp(&d[j].abs())).unwrap();
    let (b, c) = ((a + 1) % 3, (a + 2) % 3);
    // One slice along a toward the viewer moves (sb, sc) in the slice.
    let s = [d[0] / d[a].abs(), d[1] / d[a].abs(), d[2] / d[a].abs()];
    let l = ((s[0] * spacing[0]).powi(2) + (s[1] * spacing[1]).powi(2) + (s[2] * spacing[2]).powi(2)).sqrt();
    let (na, nb, nc) = (dims[a], dims[b], dims[c]);
    let (sb, sc) = (s[b], s[c]);
    let idx = |ia: usize, ib: usize, ic: usize| {
        let mut p = [0usize; 3];
        p[a] = ia;
        p[b] = ib;
        p[c] = ic;
        p[0] + dims[0] * (p[1] + dims[1] * p[2])
    };
    // Slices from the viewer's side; step t is slice order[t]. A ray with start (u, w) crosses
    // step t's slice at (u - t sb, w - t sc); the cell (ib, ic) of step t starts its own ray at
    // (ib + t sb, ic + t sc).
    let order: Vec<usize> = if s[a] > 0.0 { (0..na).rev().collect() } else { (0..na).collect() };
    let span = (na as f64 - 1.0).max(0.0);
    let (ub0, ub1) = ((span * sb).min(0.0).floor() as i64 - 1, (nb as f64 - 1.0 + (span * sb).max(0.0)).ceil() as i64 + 1);
    let (uc0, uc1) = ((span * sc).min(0.0).floor() as i64 - 1, (nc as f64 - 1.0 + (span * sc).max(0.0)).ceil() as i64 + 1);
    let (rb, rc) = ((ub1 - ub0 + 1) as usize, (uc1 - uc0 + 1) as usize);
    let mut rays = vec![0f64; rb * rc];
    let mut out = vec![0f32; sigma.len()];
    // The last `near` planes of extinction times step (most recent last), and the ray
    // depths as they were before each of the last `near` + 1 steps (oldest first).
    let mut planes: std::collections::VecDeque<Vec<f64>> = std::collections::VecDeque::new();
    let mut snapshots: std::collections::VecDeque<Vec<f64>> = std::collections::VecDeque::new();
    let mut cells = vec![0f64; nb * nc];
    let near = near_slices(sb.abs().max(sc.abs()));
    for (t, &ia) in order.iter().enumerate() {
        let tf = t as f64;
        push_snapshot(&mut snapshots, &rays, near + 1);
        // Far field: the lattice rays' depth before step t - near, where the cell's own
        // ray crosses that slice; near field: its own ray over the slices in between.
        cells.fill(0.0);
        if t >= near {
            add_shifted(&snapshots[0], rb, rc, &mut cells, nb, tf * sb - ub0 as f64, tf * sc - uc0 as f64);
        }
        for j in 1..=t.min(near) {
            add_shifted(&planes[planes.len() - j], nb, nc, &mut cells, nb, j as f64 * sb, j as f64 * sc);
        }
        let mut plane = if planes.len() == near { planes.pop_front().unwrap() } else { vec![0f64; nb * nc] };
        for ic in 0..nc {
            for ib in 0..nb {
                out[idx(ia, ib, ic)] = cells[ib + nb * ic] as f32;
                plane[ib + nb * ic] = sigma[idx(ia, ib, ic)] as f64 * l;
            }
        }
        // Every ray gathers this slice where it crosses it.
        add_shifted(&plane, nb, nc, &mut rays, rb, ub0 as f64 - tf * sb, uc0 as f64 - tf * sc);
        planes.push_back(plane);
    }
    TauField { dims, data: out }
}

/// One bilinear tap along an axis of `n` cell-centred samples (zero outside).
#[derive(Clone, Copy)]
struct Tap {
    i0: i64,
    w0: f64,
    w1: f64,
}

impl Tap {
    /// At index-space coordinate `x` (cell `i` spans `[i, i + 1]`, its centre at `i + 0.5`).
    #[inline]
    fn at(x: f64) -> Tap {
        let g = x - 0.5;
        // floor without a libm call (the default target has no rounding instruction).
        let t = g as i64;
        let i0 = if (t as f64) > g { t - 1 } else { t };
        let f = g - i0 as f64;
        Tap { i0, w0: 1.0 - f, w1: f }
    }
}

/// Bilinear sample of a `w x h` plane (rows of `w`), zero outside.
#[inline]
fn sample_plane(p: &[f64], w: usize, h: usize, tx: Tap, ty: Tap) -> f64 {
    let mut v = 0.0;
    for (y, wy) in [(ty.i0, ty.w0), (ty.i0 + 1, ty.w1)] {
        if y < 0 || y >= h as i64 || wy == 0.0 {
            continue;
        }
        let row = &p[y as usize * w..(y as usize + 1) * w];
        for (x, wx) in [(tx.i0, tx.w0), (tx.i0 + 1, tx.w1)] {
            if x >= 0 && x < w as i64 {
                v += wx * wy * row[x as usize];
            }
        }
    }
    v
}

/// The pyramid of a cell seen from the eye: the axis along which its offset `d` from the eye is
/// largest (ties to the lower axis) and the sign of that component. The eye's own point has
/// none.
#[inline]
fn pyramid_of(d: [f64; 3]) -> Option<(usize, bool)> {
    let a = (0..3).fold(0, |m, k| if d[k].abs() > d[m].abs() { k } else { m });
    (d[a] != 0.0).then_some((a, d[a] > 0.0))
}

/// Optical depth from every cell of `sigma` (x fastest; per world length; cells of size
/// `spacing`) to the point `eye` (index space: cell `i` spans `[i, i + 1]`): the perspective
/// twin of [`sweep_true_direction`], for the eye anywhere, inside the volume included.
///
/// The cells are split into the six pyramids of directions from the eye (dominant axis and
/// sign). Each is swept slice by slice away from the eye by a fan of rays through the eye,
/// one per cell of the farthest slice (so rays are never sparser than cells); a ray's depth
/// is the sum of extinction sampled bilinearly where it crosses each slice. A cell takes its
/// own ray exactly over the nearest slices toward the eye ([`near_slices`]) and beyond them the
/// bilinear interpolation of the fan's rays around its own: rays through one point keep their
/// relative position, so the weights are exact at every depth. The cell itself is excluded.
pub fn sweep_toward_point(sigma: &[f32], dims: [usize; 3], spacing: [f64; 3], eye: DVec3) -> TauField {
    let e = eye.to_array();
    let mut out = vec![0f32; sigma.len()];
    let idx = |p: [usize; 3]| p[0] + dims[0] * (p[1] + dims[1] * p[2]);
    for a in 0..3 {
        let (b, c) = ((a + 1) % 3, (a + 2) % 3);
        let (na, nb, nc) = (dims[a], dims[b], dims[c]);
        for positive in [true, false] {
            // Slices away from the eye, with their distance from it along a, that the pyramid
            // meets: its cross-section at distance delta, |offset| <= delta on b and c, must
            // touch the slice (cells reach half a cell beyond their centres).
            let meets = |delta: f64, n: usize, ec: f64| ec - delta <= n as f64 + 0.5 && ec + delta >= -0.5;
            let mut slices: Vec<(usize, f64)> = (0..na)
                .map(|ia| (ia, if positive { ia as f64 + 0.5 - e[a] } else { e[a] - ia as f64 - 0.5 }))
                .filter(|&(_, delta)| delta > 0.0 && meets(delta, nb, e[b]) && meets(delta, nc, e[c]))
                .collect();
            slices.sort_by(|x, y| x.1.total_cmp(&y.1));
            let Some(&(_, far)) = slices.last() else { continue };
            // The fan: a ray per lattice point (u, w) of the farthest slice's plane; at distance
            // delta it crosses the plane at e + (u - e) * delta / far. Its extent covers every
            // cell of the pyramid (|offset| <= delta on both axes, so |u - e| <= far).
            let extent = |n: usize, ec: f64| {
                let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
                for &(_, delta) in &slices {
                    let k = far / delta;
                    lo = lo.min(ec + ((ec - delta).max(-0.5) - ec) * k);
                    hi = hi.max(ec + ((ec + delta).min(n as f64 + 0.5) - ec) * k);
                }
                let lo = lo.max(ec - far).floor() - 1.0;
                let hi = hi.min(ec + far).ceil() + 1.0;
                (lo, ((hi - lo).max(0.0) as usize) + 1)
            };
            let ((ub, rb), (uc, rc)) = (extent(nb, e[b]), extent(nc, e[c]));
            let mut rays = vec![0f64; rb * rc];
            // Near-field depth from the drift of the ray toward the volume's centre (the
            // pyramid's rays drift more toward its edges, and need fewer slices there).
            let centre = dims.map(|n| n as f64 / 2.0);
            let drift = ((centre[b] - e[b]).abs().max((centre[c] - e[c]).abs()) / (centre[a] - e[a]).abs().max(1e-9)).min(1.0);
            let near_max = near_slices(drift);
            let mut planes: std::collections::VecDeque<(Vec<f64>, f64)> = std::collections::VecDeque::new();
            let mut snapshots: std::collections::VecDeque<Vec<f64>> = std::collections::VecDeque::new();
            for (t, &(ia, delta)) in slices.iter().enumerate() {
                push_snapshot(&mut snapshots, &rays, near_max + 1);
                let k = far / delta;
                // Cells of this slice in this pyramid: far field from the fan, near field from
                // the planes in front, times the cell's own step length per slice. A cell's
                // crossing of another plane moves along b with ib only and along c with ic
                // only, so the taps are per column and per row.
                let near = t.min(near_max);
                let ratio = |j: usize| if j == 0 { k } else { planes[planes.len() - j].1 / delta };
                let origin = |j: usize, ec: f64, u0: f64| if j == 0 { ec - u0 } else { ec };
                let taps_b: Vec<Vec<Tap>> = (0..=near).map(|j| (0..nb).map(|ib| Tap::at(origin(j, e[b], ub) + (ib as f64 + 0.5 - e[b]) * ratio(j))).collect()).collect();
                let taps_c: Vec<Vec<Tap>> = (0..=near).map(|j| (0..nc).map(|ic| Tap::at(origin(j, e[c], uc) + (ic as f64 + 0.5 - e[c]) * ratio(j))).collect()).collect();
                let far_ok = t >= near_max;
                let mut slice_out = vec![f32::NAN; nb * nc];
                slice_out.par_chunks_mut(nb).enumerate().for_each(|(ic, row)| {
                    let dc = ic as f64 + 0.5 - e[c];
                    if dc.abs() > delta {
                        return; // outside the pyramid
                    }
                    for (ib, o) in row.iter_mut().enumerate() {
                        let db = ib as f64 + 0.5 - e[b];
                        if db.abs() > delta {
                            continue;
                        }
                        let mut d = [0.0; 3];
                        d[a] = if positive { delta } else { -delta };
                        d[b] = db;
                        d[c] = dc;
                        if pyramid_of(d) != Some((a, positive)) {
                            continue;
                        }
                        let mut sum = if far_ok { sample_plane(&snapshots[0], rb, rc, taps_b[0][ib], taps_c[0][ic]) } else { 0.0 };
                        for j in 1..=near {
                            sum += sample_plane(&planes[planes.len() - j].0, nb, nc, taps_b[j][ib], taps_c[j][ic]);
                        }
                        let step = ((db / delta * spacing[b]).powi(2) + (dc / delta * spacing[c]).powi(2) + spacing[a].powi(2)).sqrt();
                        *o = (sum * step) as f32;
                    }
                });
                let mut plane = if planes.len() == near_max { planes.pop_front().unwrap().0 } else { vec![0f64; nb * nc] };
                for ic in 0..nc {
                    for ib in 0..nb {
                        let v = slice_out[ib + nb * ic];
                        if !v.is_nan() {
                            let mut p = [0usize; 3];
                            p[a] = ia;
                            p[b] = ib;
                            p[c] = ic;
                            out[idx(p)] = v;
                        }
                    }
                }
                // Each slice stands for the slab of one cell around it; the first one also for
                // the stretch between the eye and its slab when the eye is inside the volume's
                // span along a (the extinction there taken as this slice's).
                let weight = if t == 0 && e[a] > 0.0 && e[a] < na as f64 { delta + 0.5 } else { 1.0 };
                for ic in 0..nc {
                    for ib in 0..nb {
                        let mut p = [0usize; 3];
                        p[a] = ia;
                        p[b] = ib;
                        p[c] = ic;
                        plane[ib + nb * ic] = sigma[idx(p)] as f64 * weight;
                    }
                }
                // Every ray of the fan gathers this slice where it crosses it (only those
                // whose crossing can touch the slice).
                let inv = 1.0 / k;
                let ray_range = |n: usize, ec: f64, u0: f64, count: usize| {
                    // Ray j sits at u = u0 + j + 0.5; its crossing x = ec + (u - ec) / k must lie
                    // in [-0.5, n + 0.5].
                    let lo = ((ec + (-0.5 - ec) * k - u0 - 0.5).floor().max(0.0)) as usize;
                    let hi = ((ec + (n as f64 + 0.5 - ec) * k - u0 - 0.5).ceil().max(0.0) as usize + 1).min(count);
                    lo.min(hi)..hi
                };
                let (jb, jc) = (ray_range(nb, e[b], ub, rb), ray_range(nc, e[c], uc, rc));
                let taps_b: Vec<Tap> = jb.clone().map(|j| Tap::at(e[b] + (ub + j as f64 + 0.5 - e[b]) * inv)).collect();
                rays.par_chunks_mut(rb).enumerate().skip(jc.start).take(jc.len()).for_each(|(j, row)| {
                    let ty = Tap::at(e[c] + (uc + j as f64 + 0.5 - e[c]) * inv);
                    for (i, tx) in jb.clone().zip(&taps_b) {
                        row[i] += sample_plane(&plane, nb, nc, *tx, ty);
                    }
                });
                planes.push_back((plane, delta));
            }
        }
    }
    TauField { dims, data: out }
}

/// Coarser levels of a field for the blocks of coarser octree levels: a block of level `L`
/// takes the extinction-weighted mean *transmittance* of the cells it covers (its emitters are
/// where its material is, and the mean of `exp(-tau)`, not of `tau`, is what keeps the light
/// of a block whose front hides its back), as the energy-preserving filter does for stored
/// attenuation. Level `k` of the result has cells `2^(k + 1)` of the field's wide; cells with
/// no material take the plain mean. Stops at a single cell, or after `max_levels` levels.
pub fn coarsen(field: &TauField, sigma: &[f32], max_levels: usize) -> Vec<TauField> {
    // Per cell of the level being built: (sum of weight * transmittance, sum of weight, sum of
    // transmittance, count); each level is built from the one below, planes in parallel.
    fn halve(dims: [usize; 3], at: &(dyn Fn(usize) -> [f32; 4] + Sync)) -> ([usize; 3], Vec<[f32; 4]>) {
        let nd = dims.map(|n| n.div_ceil(2));
        let mut next = vec![[0f32; 4]; nd[0] * nd[1] * nd[2]];
        next.par_chunks_mut(nd[0] * nd[1]).enumerate().for_each(|(z2, plane)| {
            for z in 2 * z2..(2 * z2 + 2).min(dims[2]) {
                for y in 0..dims[1] {
                    for x in 0..dims[0] {
                        let a = at(x + dims[0] * (y + dims[1] * z));
                        let n = &mut plane[x / 2 + nd[0] * (y / 2)];
                        for k in 0..4 {
                            n[k] += a[k];
                        }
                    }
                }
            }
        });
        (nd, next)
    }
    let finish = |dims: [usize; 3], acc: &[[f32; 4]]| TauField {
        dims,
        data: acc.iter().map(|a| -(if a[1] > 0.0 { a[0] / a[1] } else { a[2] / a[3] }).max(1e-30).ln()).collect(),
    };
    let mut levels = Vec::new();
    if field.dims.iter().all(|&n| n <= 1) || max_levels == 0 {
        return levels;
    }
    let (mut dims, mut acc) = halve(field.dims, &|i| {
        let tr = (-field.data[i]).exp();
        [sigma[i] * tr, sigma[i], tr, 1.0]
    });
    levels.push(finish(dims, &acc));
    while dims.iter().any(|&n| n > 1) && levels.len() < max_levels {
        let prev = acc;
        (dims, acc) = halve(dims, &|i| prev[i]);
        levels.push(finish(dims, &acc));
    }
    levels
}

impl TauField {
    /// Trilinear optical depth at grid index-space point `p` (cell centres at +0.5), clamped.
    pub fn sample(&self, p: DVec3) -> f64 {
        trilinear(&self.data, self.dims, p)
    }
}

/// Trilinear sample of a grid of cell-centred values (x fastest) at index-space point `p`
/// (cell centres at +0.5), clamped to the edge values. The fast path's one interpolator; the
/// reference ray caster keeps its own on purpose.
pub fn trilinear(data: &[f32], dims: [usize; 3], p: DVec3) -> f64 {
    let mut i0 = [0usize; 3];
    let mut i1 = [0usize; 3];
    let mut f = [0f64; 3];
    for k in 0..3 {
        let g = (p[k] - 0.5).clamp(0.0, (dims[k] - 1) as f64);
        i0[k] = g.floor() as usize;
        i1[k] = (i0[k] + 1).min(dims[k] - 1);
        f[k] = g - i0[k] as f64;
    }
    let v = |x: usize, y: usize, z: usize| data[x + dims[0] * (y + dims[1] * z)] as f64;
    let lerp = |a: f64, b: f64, t: f64| a + (b - a) * t;
    lerp(
        lerp(lerp(v(i0[0], i0[1], i0[2]), v(i1[0], i0[1], i0[2]), f[0]), lerp(v(i0[0], i1[1], i0[2]), v(i1[0], i1[1], i0[2]), f[0]), f[1]),
        lerp(lerp(v(i0[0], i0[1], i1[2]), v(i1[0], i0[1], i1[2]), f[0]), lerp(v(i0[0], i1[1], i1[2]), v(i1[0], i1[1], i1[2]), f[0]), f[1]),
        f[2],
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::attenuation::tau_direct;
    use crate::model::directions::{vector, COUNT, DIRECTIONS};
    use crate::model::volume::VolumeInfo;

    #[test]
    fn along_lattice_directions_it_is_the_stored_attenuation() {
        let dims = [9, 7, 6];
        let sigma: Vec<f32> = (0..9 * 7 * 6).map(|i| ((i * 37) % 13) as f32 * 0.02).collect();
        let info = VolumeInfo { dims, spacing: [1.0, 0.7, 1.4], origin: [0.0; 3] };
        for d in 0..COUNT {
            let f = sweep_true_direction(&sigma, dims, info.spacing, vector(d).normalize());
            for z in 0..dims[2] {
                for y in 0..dims[1] {
                    for x in 0..dims[0] {
                        let want = tau_direct(&sigma, &info, [x, y, z], DIRECTIONS[d]);
                        let got = f.data[x + 9 * (y + 7 * z)] as f64;
                        assert!((got - want).abs() < 1e-5, "direction {d} at ({x},{y},{z}): {got} vs {want}");
                    }
                }
            }
        }
    }

    /// Zero-padded trilinear extinction (the sweeps' convention: nothing outside the grid).
    fn padded(sigma: &[f32], dims: [usize; 3], q: DVec3) -> f64 {
        let g = [q.x - 0.5, q.y - 0.5, q.z - 0.5];
        let i0 = g.map(|v| v.floor());
        let mut v = 0.0;
        for k in 0..8 {
            let mut w = 1.0;
            let mut idx = [0i64; 3];
            for a in 0..3 {
                let hi = k >> a & 1 == 1;
                let f = g[a] - i0[a];
                w *= if hi { f } else { 1.0 - f };
                idx[a] = i0[a] as i64 + hi as i64;
            }
            if (0..3).all(|a| idx[a] >= 0 && idx[a] < dims[a] as i64) {
                v += w * sigma[idx[0] as usize + dims[0] * (idx[1] as usize + dims[1] * idx[2] as usize)] as f64;
            }
        }
        v
    }

    /// Optical depth from cell `v` toward `toward` (a point, or a direction when `point` is
    /// false), by fine marching through zero-padded trilinear extinction, starting one slice
    /// step away (the cell itself is excluded).
    fn marched(sigma: &[f32], dims: [usize; 3], spacing: [f64; 3], v: [usize; 3], toward: DVec3, point: bool) -> f64 {
        let p = DVec3::new(v[0] as f64 + 0.5, v[1] as f64 + 0.5, v[2] as f64 + 0.5);
        let dir = if point { toward - p } else { toward * 1e4 };
        let len_total = if point { dir.length() } else { 1e4 };
        let unit = dir / len_total;
        let n = 8000;
        let reach = len_total.min(2.0 * (dims[0] + dims[1] + dims[2]) as f64);
        let h = reach / n as f64;
        let world = (unit * DVec3::from_array(spacing)).length() * h;
        // Skip the cell's own half-step: the sweep counts slices from the next one.
        let a = (0..3).fold(0, |m, k| if unit[k].abs() > unit[m].abs() { k } else { m });
        let skip = 0.5 / unit[a].abs();
        (0..n).map(|k| (k as f64 + 0.5) * h).filter(|&t| t > skip).map(|t| padded(sigma, dims, p + unit * t) * world).sum()
    }

    /// A smooth extinction field (interpolation schemes agree on it).
    fn smooth(dims: [usize; 3]) -> Vec<f32> {
        (0..dims[0] * dims[1] * dims[2])
            .map(|i| {
                let (x, y, z) = ((i % dims[0]) as f64, ((i / dims[0]) % dims[1]) as f64, (i / (dims[0] * dims[1])) as f64);
                (0.02 + 0.015 * ((x * 0.21).sin() * (y * 0.17).cos() + (z * 0.13).sin()).abs()) as f32
            })
            .collect()
    }

    #[test]
    fn toward_a_point_it_follows_the_marched_depth_eye_outside_and_inside() {
        // A smooth field: the sweep's piecewise-bilinear path and a fine march agree closely
        // (both exclude nothing of the ray but the cell's own half-step and the interpolation).
        let dims = [40, 36, 32];
        let spacing = [1.0, 0.8, 1.25];
        let sigma = smooth(dims);
        for eye in [DVec3::new(20.0, 18.0, 90.0), DVec3::new(-30.0, 50.0, -10.0), DVec3::new(21.3, 17.2, 15.9), DVec3::new(3.0, 30.0, 28.0)] {
            let f = sweep_toward_point(&sigma, dims, spacing, eye);
            let (mut worst, mut sum, mut n) = (0f64, 0.0, 0.0);
            for z in (0..32).step_by(3) {
                for y in (0..36).step_by(5) {
                    for x in (0..40).step_by(4) {
                        let got = f.data[x + 40 * (y + 36 * z)] as f64;
                        let want = marched(&sigma, dims, spacing, [x, y, z], eye, true);
                        // In transmitted light; the sum over slices and the march differ most
                        // where a ray leaves through a face (half a cell of zero padding).
                        let err = ((-got).exp() - (-want).exp()).abs();
                        worst = worst.max(err);
                        sum += err;
                        n += 1.0;
                    }
                }
            }
            assert!(worst < 0.05 && sum / n < 0.004, "eye {eye}: transmittance off by {worst:.4} at worst, {:.4} on average", sum / n);
        }
    }

    #[test]
    fn a_distant_eye_gives_the_orthographic_field() {
        let dims = [24, 20, 16];
        let sigma: Vec<f32> = smooth(dims).iter().map(|s| s * 4.0).collect();
        let dir = DVec3::new(0.3, -0.4, 1.0).normalize();
        let centre = DVec3::new(12.0, 10.0, 8.0);
        let ortho = sweep_true_direction(&sigma, dims, [1.0; 3], dir);
        let persp = sweep_toward_point(&sigma, dims, [1.0; 3], centre + dir * 1e7);
        // The two sweeps place their lattices differently (the orthographic one at the slice
        // nearest the viewer, the fan at the farthest), and interpolating between rays of which
        // one has left through a face and the other not is where both err most: they agree
        // within 5% of transmitted light at worst, 0.2% on average.
        let mut sum = 0.0;
        for (i, (&a, &b)) in ortho.data.iter().zip(&persp.data).enumerate() {
            let v = [i % 24, (i / 24) % 20, i / 480];
            let m = marched(&sigma, dims, [1.0; 3], v, dir, false);
            let t = |x: f64| (-x).exp();
            let (a, b) = (a as f64, b as f64);
            assert!((t(a) - t(b)).abs() < 0.05 && (t(b) - t(m)).abs() < 0.05, "cell {v:?}: orthographic {a}, fan {b}, marched {m}");
            sum += (t(a) - t(b)).abs();
        }
        let mean = sum / ortho.data.len() as f64;
        assert!(mean < 0.002, "mean difference {mean}");
    }

    #[test]
    fn coarser_levels_average_transmittance_where_the_material_is() {
        // Two cells: an opaque-ish front (tau 0) and a back behind it (tau 4), equal material:
        // the pair's level keeps the mean light, (1 + e^-4) / 2, not e^-2.
        let field = TauField { dims: [2, 1, 1], data: vec![0.0, 4.0] };
        let levels = coarsen(&field, &[1.0, 1.0], usize::MAX);
        assert_eq!(levels.len(), 1);
        let t = (-(levels[0].data[0] as f64)).exp();
        assert!((t - (1.0 + (-4f64).exp()) / 2.0).abs() < 1e-6, "{t}");
        // Material only in the back cell: its transmittance alone.
        let levels = coarsen(&field, &[0.0, 2.0], usize::MAX);
        assert!((levels[0].data[0] - 4.0).abs() < 1e-5);
        // Odd dims round up and end at one cell.
        let f = TauField { dims: [5, 3, 1], data: vec![1.0; 15] };
        let l = coarsen(&f, &[0.0; 15], usize::MAX);
        assert_eq!(l.iter().map(|l| l.dims).collect::<Vec<_>>(), vec![[3, 2, 1], [2, 1, 1], [1, 1, 1]]);
        // As many levels as asked for, the same ones.
        assert_eq!(coarsen(&f, &[0.0; 15], 2).iter().map(|l| l.dims).collect::<Vec<_>>(), vec![[3, 2, 1], [2, 1, 1]]);
        assert!(coarsen(&f, &[0.0; 15], 0).is_empty());
        assert!(l.iter().all(|l| l.data.iter().all(|&v| (v - 1.0).abs() < 1e-6)));
    }

    #[test]
    fn a_uniform_slab_has_the_closed_form_at_any_angle() {
        // Infinite-looking slab along x and y, 10 cells thick in z: optical depth from a cell
        // toward a direction with z component dz is sigma * (cells above) / dz.
        let dims = [64, 64, 10];
        let sigma = vec![0.1f32; 64 * 64 * 10];
        let dir = DVec3::new(0.3, 0.2, 1.0).normalize();
        let f = sweep_true_direction(&sigma, dims, [1.0; 3], dir);
        let (x, y) = (20, 20);
        for z in 0..10 {
            let want = 0.1 * (9 - z) as f64 / dir.z;
            let got = f.data[x + 64 * (y + 64 * z)] as f64;
            assert!((got - want).abs() < 1e-4, "z {z}: {got} vs {want}");
        }
    }
}
#[cfg(test)]
mod timing {
    use super::*;
    #[test]
    #[ignore]
    fn time_sweeps() {
        let dims = [256, 256, 256];
        let sigma: Vec<f32> = (0..256 * 256 * 256).map(|i| ((i * 31) % 17) as f32 * 0.001).collect();
        let t = std::time::Instant::now();
        let _ = sweep_true_direction(&sigma, dims, [1.0; 3], DVec3::new(0.38, 0.25, 0.89).normalize());
        eprintln!("ortho {:.3}", t.elapsed().as_secs_f64());
        let t = std::time::Instant::now();
        let _ = sweep_toward_point(&sigma, dims, [1.0; 3], DVec3::new(444.0, 342.0, 889.0));
        eprintln!("persp {:.3}", t.elapsed().as_secs_f64());
        let t = std::time::Instant::now();
        let _ = sweep_toward_point(&sigma, dims, [1.0; 3], DVec3::new(128.3, 127.6, 130.1));
        eprintln!("inside {:.3}", t.elapsed().as_secs_f64());
    }
}
