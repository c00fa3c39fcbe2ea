use super::*;

/// The cells within one cell (on every axis) of material: those [`Cells::NearMaterial`]
/// promises.
pub(crate) fn near_material(sigma: &[f32], dims: [usize; 3]) -> Vec<bool> {
    let mut near = vec![false; sigma.len()];
    for (i, _) in sigma.iter().enumerate().filter(|(_, &s)| s > 0.0) {
        let v = [i % dims[0], i / dims[0] % dims[1], i / (dims[0] * dims[1])];
        for z in v[2].saturating_sub(1)..(v[2] + 2).min(dims[2]) {
            for y in v[1].saturating_sub(1)..(v[1] + 2).min(dims[1]) {
                for x in v[0].saturating_sub(1)..(v[0] + 2).min(dims[0]) {
                    near[x + dims[0] * (y + dims[1] * z)] = true;
                }
            }
        }
    }
    near
}

#[test]
fn the_tap_range_is_the_one_a_search_over_every_tap_gives() {
    // Taps at spreads below, at and above one column a tap, clamped at both ends, against
    // material intervals inside, across and past the taps' reach, from every start.
    for (n, count, ratio, shift) in [(40usize, 40usize, 1.0, 0.0), (40, 55, 0.7, 3.2), (30, 20, 1.6, -4.7), (12, 12, 1.0, 20.0), (12, 1, 1.0, 5.5)] {
        let taps: Vec<PadTap> = (0..count).map(|i| PadTap::at((i as f64 + 0.5) * ratio + shift, n)).collect();
        for l in 0..=n as u32 + 1 {
            for h in l..=n as u32 + 2 {
                for end in [count, count / 2] {
                    for from in 0..=end {
                        let t = &taps[..end];
                        let a = t.partition_point(|t| t.i1 < l).max(from);
                        let want = (a, t.partition_point(|t| t.i0 < h).max(a));
                        assert_eq!(tap_range(t, from, l, h), want, "n {n} count {count} l {l} h {h} end {end} from {from}");
                        // Looked up by a column tap table, the same.
                        let cols = ColumnTaps::new(taps.clone(), n);
                        assert_eq!(cols.range(from, end, l, h), want, "table: n {n} count {count} l {l} h {h} end {end} from {from}");
                        if want.0 < want.1 {
                            assert_eq!(cols.run_of[want.0] as usize, cols.runs.partition_point(|r| r.1 <= want.0));
                        }
                    }
                }
            }
        }
    }
}

/// Appends a copy of `rays` to the last `keep` snapshots, reusing the oldest one's buffer once
/// `keep` are held (no allocation per slice).
fn push_snapshot(snapshots: &mut std::collections::VecDeque<Vec<f64>>, rays: &[f64], keep: usize) {
    let mut buf = if snapshots.len() >= keep { snapshots.pop_front().unwrap() } else { Vec::with_capacity(rays.len()) };
    buf.clear();
    buf.extend_from_slice(rays);
    snapshots.push_back(buf);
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

/// The far field of a cell from a `w x h` plane of rays (rows of `w`) at taps `tx`, `ty`:
/// the depth of the mean transmittance of the four rays around it, ray (x, y)'s depth
/// scaled by `s(x, y)` (rays outside at depth 0).
fn far_sample(p: &[f64], w: usize, h: usize, tx: Tap, ty: Tap, s: impl Fn(i64, i64) -> f64) -> f64 {
    let (mut ws, mut taus, mut missing) = (vec![], vec![], 0.0);
    for (y, wy) in [(ty.i0, ty.w0), (ty.i0 + 1, ty.w1)] {
        for (x, wx) in [(tx.i0, tx.w0), (tx.i0 + 1, tx.w1)] {
            if y >= 0 && y < h as i64 && x >= 0 && x < w as i64 {
                ws.push(wx * wy);
                taus.push(p[y as usize * w + x as usize] * s(x, y));
            } else {
                missing += wx * wy;
            }
        }
    }
    depth_of_mean_transmittance(&ws, &taus, missing)
}

/// The brute-force twin of a [`Sweep`] toward a point (its first form: `f64`, cell by cell).
/// Optical depth from every cell of `sigma` (x fastest; per world length; cells of size
/// `spacing`) to the point `eye` (index space: cell `i` spans `[i, i + 1]`): the perspective
/// twin of a sweep toward a direction, for the eye anywhere, inside the volume included.
///
/// The cells are split into the six pyramids of directions from the eye (dominant axis and
/// sign). Each is swept slice by slice away from the eye by a fan of rays through the eye,
/// one per cell of the farthest slice (so rays are never sparser than cells); a ray's depth
/// is the sum of extinction sampled bilinearly where it crosses each slice. A cell takes its
/// own ray exactly over the nearest slices toward the eye ([`near_slices`]) and beyond them the
/// bilinear interpolation of the fan's rays around its own: rays through one point keep their
/// relative position, so the weights are exact at every depth. The cell itself is excluded.
pub(crate) fn twin_toward_point(sigma: &[f32], dims: [usize; 3], spacing: [f64; 3], eye: DVec3) -> TauField {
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
                        let step = ((db / delta * spacing[b]).powi(2) + (dc / delta * spacing[c]).powi(2) + spacing[a].powi(2)).sqrt();
                        let ray_step = |j: i64, k: i64| (((ub + j as f64 + 0.5 - e[b]) / far * spacing[b]).powi(2) + ((uc + k as f64 + 0.5 - e[c]) / far * spacing[c]).powi(2) + spacing[a].powi(2)).sqrt();
                        let mut sum = if far_ok { far_sample(&snapshots[0], rb, rc, taps_b[0][ib], taps_c[0][ic], ray_step) / step } else { 0.0 };
                        for j in 1..=near {
                            sum += sample_plane(&planes[planes.len() - j].0, nb, nc, taps_b[j][ib], taps_c[j][ic]);
                        }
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

/// Adds to every cell `(i, j)` of `dst` (`dw` wide, rows of `dw`) the bilinear sample of `src`
/// (`sw x sh`, zero outside) at `(i + shift_x, j + shift_y)`. One shift for the whole plane, so
/// the weights are computed once; rows in parallel.
fn add_shifted_f64(src: &[f64], sw: usize, sh: usize, dst: &mut [f64], dw: usize, shift_x: f64, shift_y: f64) {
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

/// The brute-force twin of a [`Sweep`] toward a direction (the form it was first written in,
/// `f64`, a plane at a time, every cell): optical depth along `toward` for every
/// cell of `sigma` (x fastest; per world length), cells of size `spacing`.
pub(crate) fn twin_true_direction(sigma: &[f32], dims: [usize; 3], spacing: [f64; 3], toward: DVec3) -> TauField {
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
            let (tx, ty) = (tf * sb - ub0 as f64, tf * sc - uc0 as f64);
            cells.par_chunks_mut(nb).enumerate().for_each(|(ic, row)| {
                for (ib, o) in row.iter_mut().enumerate() {
                    *o = far_sample(&snapshots[0], rb, rc, Tap::at(ib as f64 + 0.5 + tx), Tap::at(ic as f64 + 0.5 + ty), |_, _| 1.0);
                }
            });
        }
        for j in 1..=t.min(near) {
            add_shifted_f64(&planes[planes.len() - j], nb, nc, &mut cells, nb, j as f64 * sb, j as f64 * sc);
        }
        let mut plane = if planes.len() == near { planes.pop_front().unwrap() } else { vec![0f64; nb * nc] };
        for ic in 0..nc {
            for ib in 0..nb {
                out[idx(ia, ib, ic)] = cells[ib + nb * ic] as f32;
                plane[ib + nb * ic] = sigma[idx(ia, ib, ic)] as f64 * l;
            }
        }
        // Every ray gathers this slice where it crosses it.
        add_shifted_f64(&plane, nb, nc, &mut rays, rb, ub0 as f64 - tf * sb, uc0 as f64 - tf * sc);
        planes.push_back(plane);
    }
    TauField { dims, data: out }
}

use crate::model::attenuation::refined::fan::{pyramid_of, tap_range, ColumnTaps, PadTap};
use crate::model::attenuation::refined::math::{depth_of_mean_transmittance, exp_nonpositive, ln_positive};
use crate::model::attenuation::refined::rows::{far_row_fan, far_row_shifted};
use crate::model::directions::{vector, COUNT, DIRECTIONS};
use crate::model::volume::VolumeInfo;
use crate::testing::tau_direct;

/// Two blobs and a line of material with empty rows around: sparse enough that the fast
/// sweeps skip rows and columns.
fn sparse_blobs(dims: [usize; 3]) -> Vec<f32> {
    (0..dims[0] * dims[1] * dims[2])
        .map(|i| {
            let (x, y, z) = (i % dims[0], (i / dims[0]) % dims[1], i / (dims[0] * dims[1]));
            let blob = |c: [f64; 3], r: f64| ((x as f64 - c[0]).powi(2) + (y as f64 - c[1]).powi(2) + (z as f64 - c[2]).powi(2)) < r * r;
            if blob([10.0, 8.0, 9.0], 6.0) || blob([27.0, 20.0, 25.0], 4.5) || (x == 30 && y == 3) {
                0.05 + ((i * 37) % 11) as f32 * 0.03
            } else {
                0.0
            }
        })
        .collect()
}

/// The fast sweep's fields (every cell, and only near material) against the twin's: the
/// same within 1e-5 relative, the sparse one at every cell within one cell of material.
fn agrees_with_twin(sigma: &[f32], dims: [usize; 3], want: &TauField, all: &TauField, sparse: &TauField, case: &str) {
    let near_material = |v: [usize; 3]| {
        (0..27).any(|k| {
            let o = [k % 3, (k / 3) % 3, k / 9];
            let q: Vec<i64> = (0..3).map(|a| v[a] as i64 + o[a] as i64 - 1).collect();
            (0..3).all(|a| q[a] >= 0 && q[a] < dims[a] as i64) && sigma[q[0] as usize + dims[0] * (q[1] as usize + dims[1] * q[2] as usize)] > 0.0
        })
    };
    for i in 0..sigma.len() {
        let v = [i % dims[0], (i / dims[0]) % dims[1], i / (dims[0] * dims[1])];
        let w = want.data[i];
        let tol = 1e-5 + 1e-5 * w.abs();
        assert!((all.data[i] - w).abs() <= tol, "{case}: cell {v:?}: {} vs the twin's {w}", all.data[i]);
        if near_material(v) {
            assert!((sparse.data[i] - w).abs() <= tol, "{case}: cell {v:?} near material: {} vs the twin's {w}", sparse.data[i]);
        }
    }
}

#[test]
fn the_batched_sweep_reads_no_stale_columns_where_material_narrows() {
    // An octahedron of material: along every axis its rows' spans widen, then narrow, over
    // four batches, so a narrow row lands in a batch buffer that held a wider one two
    // batches before. A step reads its rows' material and a cell either side: copying
    // less leaves stale material there.
    let dims = [50, 50, 50];
    let sigma: Vec<f32> = (0..50 * 50 * 50)
        .map(|i| {
            let v = [i % 50, (i / 50) % 50, i / 2500];
            let r: i64 = v.iter().map(|&c| (c as i64 - 25).abs()).sum();
            if r < 24 { 0.02 + ((i * 13) % 7) as f32 * 0.01 } else { 0.0 }
        })
        .collect();
    for a in 0..3 {
        for sign in [1.0, -1.0] {
            let mut d = [0.31, -0.17, 0.23];
            d[a] = sign;
            let dir = DVec3::from_array(d).normalize();
            let want = twin_true_direction(&sigma, dims, [1.0; 3], dir);
            let all = Sweep::new(Grid::new(&sigma, dims, [1.0; 3]), Toward::Direction(dir)).cells(Cells::All).run();
            let sparse = Sweep::new(Grid::new(&sigma, dims, [1.0; 3]), Toward::Direction(dir)).cells(Cells::NearMaterial).run();
            agrees_with_twin(&sigma, dims, &want, &all, &sparse, &format!("{dir}"));
        }
    }
}

#[test]
fn the_batched_sweep_equals_its_twin_on_every_axis_both_ways() {
    // Slices more than a batch along every axis; sparse material (blobs and empty rows),
    // so that the skipped rows and columns are exercised; anisotropic cells.
    let dims = [37, 29, 34];
    let spacing = [1.0, 0.8, 1.3];
    let sigma = sparse_blobs(dims);
    let mut dirs = vec![];
    for a in 0..3 {
        for sign in [1.0, -1.0] {
            // Off-axis, and near the axis (a longer near field), and 45 degrees (a tie).
            for (u, w) in [(0.37, -0.21), (0.05, 0.02), (1.0, 0.3)] {
                let mut d = [u, w, w];
                d[(a + 1) % 3] = u;
                d[(a + 2) % 3] = w;
                d[a] = sign;
                dirs.push(DVec3::from_array(d).normalize());
            }
        }
    }
    for dir in dirs {
        let want = twin_true_direction(&sigma, dims, spacing, dir);
        let all = Sweep::new(Grid::new(&sigma, dims, spacing), Toward::Direction(dir)).cells(Cells::All).run();
        let sparse = Sweep::new(Grid::new(&sigma, dims, spacing), Toward::Direction(dir)).cells(Cells::NearMaterial).run();
        agrees_with_twin(&sigma, dims, &want, &all, &sparse, &format!("{dir}"));
    }
}

#[test]
fn the_batched_fan_equals_its_twin_eye_outside_and_inside() {
    let dims = [37, 29, 34];
    let spacing = [1.0, 0.8, 1.3];
    let sigma = sparse_blobs(dims);
    // Outside beyond each face pair, off a corner, inside, and on a cell boundary.
    let eyes = [
        DVec3::new(18.0, 14.0, 120.0),
        DVec3::new(18.0, 14.0, -60.0),
        DVec3::new(-70.0, 20.0, 10.0),
        DVec3::new(90.0, -40.0, 17.0),
        DVec3::new(-50.0, -45.0, -40.0),
        DVec3::new(19.3, 13.7, 16.2),
        DVec3::new(9.0, 8.0, 20.0),
        // Inside material: the first slice stands for the stretch to the eye too.
        DVec3::new(9.3, 8.2, 9.6),
    ];
    for eye in eyes {
        let want = twin_toward_point(&sigma, dims, spacing, eye);
        let all = Sweep::new(Grid::new(&sigma, dims, spacing), Toward::Point(eye)).cells(Cells::All).run();
        let sparse = Sweep::new(Grid::new(&sigma, dims, spacing), Toward::Point(eye)).cells(Cells::NearMaterial).run();
        agrees_with_twin(&sigma, dims, &want, &all, &sparse, &format!("eye {eye}"));
    }
}

/// Two fields of depth, bit for bit.
fn same_bits(one: &TauField, other: &TauField, case: &str) {
    assert!(one.data.iter().any(|&v| v > 0.0), "{case}: the field has depth");
    let differ = one.data.iter().zip(&other.data).filter(|(x, y)| x.to_bits() != y.to_bits()).count();
    assert_eq!(differ, 0, "{case}: {differ} cells differ");
}

/// The orthographic sweep's steps taken one at a time and a batch at a time: the same bits
/// at every cell, along each axis both ways, for grids with many bands of rays.
#[test]
fn an_orthographic_sweep_a_step_at_a_time_or_a_batch_at_a_time_is_the_same() {
    let dims = [43, 51, 39];
    let spacing = [1.0, 0.8, 1.3];
    let sigma = sparse_blobs(dims);
    for toward in [DVec3::new(0.3, -0.5, 0.81), DVec3::new(-0.9, 0.2, -0.38), DVec3::new(0.1, 0.95, 0.29), DVec3::new(0.0, 0.0, -1.0)] {
        let toward = toward.normalize();
        for cells in [Cells::All, Cells::NearMaterial] {
            let one = Sweep::new(Grid::new(&sigma, dims, spacing), Toward::Direction(toward)).cells(cells).reusing(Vec::new(), false, &GridSpans::default()).ring_bytes(1).run();
            let batch = Sweep::new(Grid::new(&sigma, dims, spacing), Toward::Direction(toward)).cells(cells).reusing(Vec::new(), false, &GridSpans::default()).ring_bytes(usize::MAX).run();
            same_bits(&one, &batch, &format!("toward {toward}, {cells:?}"));
        }
    }
}

/// The steps of a sweep toward a point taken one at a time (a ring of one slot more than
/// the near field) and a batch at a time, bands of rays carrying the row after them: the
/// same bits at every cell, for eyes whose fans have many bands of rays.
#[test]
fn a_fan_swept_a_step_at_a_time_or_a_batch_at_a_time_is_the_same() {
    let dims = [41, 53, 37];
    let spacing = [1.0, 0.8, 1.3];
    let sigma = sparse_blobs(dims);
    for eye in [DVec3::new(20.0, 26.0, 140.0), DVec3::new(-45.0, 70.0, 12.0), DVec3::new(18.3, 30.2, 15.6), DVec3::new(70.0, -20.0, -30.0)] {
        for cells in [Cells::All, Cells::NearMaterial] {
            let one = Sweep::new(Grid::new(&sigma, dims, spacing), Toward::Point(eye)).cells(cells).reusing(Vec::new(), false, &GridSpans::default()).ring_bytes(1).run();
            let batch = Sweep::new(Grid::new(&sigma, dims, spacing), Toward::Point(eye)).cells(cells).reusing(Vec::new(), false, &GridSpans::default()).ring_bytes(usize::MAX).run();
            same_bits(&one, &batch, &format!("eye {eye}, {cells:?}"));
        }
    }
}

/// A sweep toward a point into the buffer the previous one left, unzeroed, with the spans
/// kept from the first: the same bits as a fresh sweep at every cell it promises (all of
/// them with `Cells::All`; with `NearMaterial` those near material, as the others may hold
/// an earlier eye's depth: each pyramid computes its rows' bounding runs, which depend on
/// its axis), for a run of eyes outside, inside, at a cell's centre (its cell in no
/// pyramid) and on a boundary.
#[test]
fn a_point_sweep_into_the_last_one_s_buffer_is_a_fresh_one() {
    let dims = [37, 29, 34];
    let spacing = [1.0, 0.8, 1.3];
    let sigma = sparse_blobs(dims);
    let near = near_material(&sigma, dims);
    let eyes = [
        DVec3::new(18.0, 14.0, 120.0),
        // At the centre of cell (9, 8, 9), in material.
        DVec3::new(9.5, 8.5, 9.5),
        DVec3::new(-70.0, 20.0, 10.0),
        DVec3::new(19.3, 13.7, 16.2),
        DVec3::new(9.0, 8.0, 20.0),
        DVec3::new(9.3, 8.2, 9.6),
        DVec3::new(90.0, -40.0, 17.0),
    ];
    let centre_cell = 9 + dims[0] * (8 + dims[1] * 9);
    assert!(near[centre_cell]);
    for cells in [Cells::NearMaterial, Cells::All] {
        let spans = GridSpans::default();
        let mut buf = Vec::new();
        let mut at_centre = 0.0;
        for (i, eye) in eyes.into_iter().enumerate() {
            let fresh = Sweep::new(Grid::new(&sigma, dims, spacing), Toward::Point(eye)).cells(cells).run();
            let reused = Sweep::new(Grid::new(&sigma, dims, spacing), Toward::Point(eye)).cells(cells).reusing(buf, i > 0, &spans).run();
            let promised = |k: usize| cells == Cells::All || near[k];
            let differ = (0..sigma.len()).filter(|&k| promised(k) && fresh.data[k].to_bits() != reused.data[k].to_bits()).count();
            assert_eq!(differ, 0, "{cells:?}, eye {eye} after {}: cells differ", if i > 0 { format!("{}", eyes[i - 1]) } else { "none".into() });
            if i == 0 {
                // The eye-centre cell held a depth for the eye before (the test's point).
                at_centre = reused.data[centre_cell];
            }
            buf = reused.data;
        }
        assert!(at_centre > 0.0, "{cells:?}: the cell at the next eye's centre has a depth from the first");
    }
}

#[test]
fn along_lattice_directions_it_is_the_stored_attenuation() {
    let dims = [9, 7, 6];
    let sigma: Vec<f32> = (0..9 * 7 * 6).map(|i| ((i * 37) % 13) as f32 * 0.02).collect();
    let info = VolumeInfo { dims, spacing: [1.0, 0.7, 1.4], origin: [0.0; 3] };
    for d in 0..COUNT {
        let f = Sweep::new(Grid::new(&sigma, dims, info.spacing), Toward::Direction(vector(d).normalize())).run();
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
        let f = Sweep::new(Grid::new(&sigma, dims, spacing), Toward::Point(eye)).run();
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
    let ortho = Sweep::new(Grid::new(&sigma, dims, [1.0; 3]), Toward::Direction(dir)).run();
    let persp = Sweep::new(Grid::new(&sigma, dims, [1.0; 3]), Toward::Point(centre + dir * 1e7)).run();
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
    let levels = coarsen(&field, &[1.0, 1.0], usize::MAX, &GridSpans::default());
    assert_eq!(levels.len(), 1);
    let t = (-(levels[0].data[0] as f64)).exp();
    assert!((t - (1.0 + (-4f64).exp()) / 2.0).abs() < 1e-6, "{t}");
    // Material only in the back cell: its transmittance alone.
    let levels = coarsen(&field, &[0.0, 2.0], usize::MAX, &GridSpans::default());
    assert!((levels[0].data[0] - 4.0).abs() < 1e-5);
    // Odd dims round up and end at one cell.
    let f = TauField { dims: [5, 3, 1], data: vec![1.0; 15] };
    let mut sigma = [0.0; 15];
    sigma[14] = 0.5;
    let l = coarsen(&f, &sigma, usize::MAX, &GridSpans::default());
    assert_eq!(l.iter().map(|l| l.dims).collect::<Vec<_>>(), vec![[3, 2, 1], [2, 1, 1], [1, 1, 1]]);
    // As many levels as asked for, the same ones.
    assert_eq!(coarsen(&f, &sigma, 2, &GridSpans::default()).iter().map(|l| l.dims).collect::<Vec<_>>(), vec![[3, 2, 1], [2, 1, 1]]);
    assert!(coarsen(&f, &sigma, 0, &GridSpans::default()).is_empty());
    // The cells over the material (the last one) keep its depth; the others, never read,
    // are 0.
    for lv in &l {
        let last = lv.data.len() - 1;
        assert!((lv.data[last] - 1.0).abs() < 1e-6, "{:?}", lv.data);
        assert!(lv.data[..last].iter().all(|&v| v == 0.0), "{:?}", lv.data);
    }
}

#[test]
fn the_vector_exp_and_log_are_within_their_stated_error() {
    let mut worst = (0f64, 0f64);
    for k in 0..200_000 {
        let x = -(k as f64) * 87.0 / 200_000.0 - ((k * 7919) % 1000) as f64 * 1e-6;
        let got = exp_nonpositive(x as f32) as f64;
        let want = (x as f32 as f64).exp();
        worst.0 = worst.0.max((got - want).abs() / want);
    }
    for k in 1..200_000 {
        // From 1e-37 to 1, log-spaced, and exact powers of two.
        let y = (10f64.powf(-37.0 * (1.0 - k as f64 / 200_000.0)) as f32).max(f32::MIN_POSITIVE);
        let got = ln_positive(y) as f64;
        worst.1 = worst.1.max((got - (y as f64).ln()).abs() / (y as f64).ln().abs().max(1.0));
    }
    assert_eq!(exp_nonpositive(0.0), 1.0);
    assert_eq!(ln_positive(1.0), 0.0);
    assert!(exp_nonpositive(-200.0) > 0.0 && exp_nonpositive(-200.0) < 2e-38);
    assert!(worst.0 < 3e-7 && worst.1 < 2e-7, "exp {:.2e} relative, ln {:.2e}", worst.0, worst.1);
}

#[test]
fn the_far_field_s_mean_transmittance_is_its_exact_value() {
    // Rows of rays at depths 0 to 120 (past f32's exponent range), bilinear weights, cells
    // over the rows' edges: an orthographic far-field row within 2e-6 (relative) of the
    // f64 value, or both deep; and a fan's, at per-ray and per-cell scales, its rays
    // denser than its cells (2.3 a cell) or nearly as sparse (1.2).
    let mut s = 12345u64;
    let mut next = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s % 1_000_000) as f64 / 1e6
    };
    let close = |got: f32, want: f64, what: &str| {
        let got = got as f64;
        // (A tap past depth 87 counts as 87: a mean depth past 70 is only known to be
        // deep, a transmittance below 1e-30.)
        assert!((got - want).abs() <= 2e-6 * want.max(1.0) || got > 60.0 && want > 70.0, "{what}: {got} vs {want}");
    };
    for case in 0..300 {
        let depth = [0.5, 4.0, 30.0, 120.0][case % 4];
        let rb = 40;
        let rays: Vec<Vec<f32>> = (0..2).map(|_| (0..rb).map(|_| (next() * depth) as f32).collect()).collect();
        let (fx, fy) = (next(), next());
        let w = [(1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy].map(|w| w as f32);
        let ox = (next() * 10.0) as i64 - 5;
        let mut row = vec![0f32; 40];
        let mut scratch = Vec::new();
        far_row_shifted(&mut row, 0, 40, Some(&rays[0]), Some(&rays[1]), ox, w, &mut scratch);
        for (i, &got) in row.iter().enumerate() {
            let x = i as i64 + ox;
            let taps = [(0, x), (0, x + 1), (1, x), (1, x + 1)].map(|(q, x)| (x >= 0 && x < rb as i64).then(|| rays[q][x as usize] as f64));
            let missing: f64 = taps.iter().zip(w).filter(|(t, _)| t.is_none()).map(|(_, w)| w as f64).sum();
            let ws: Vec<f64> = taps.iter().zip(w).filter(|(t, _)| t.is_some()).map(|(_, w)| w as f64).collect();
            let ts: Vec<f64> = taps.iter().flatten().copied().collect();
            close(got, depth_of_mean_transmittance(&ws, &ts, missing), &format!("orthographic case {case} cell {i}"));
        }
        let kn = if case % 2 == 0 { 1.2 } else { 2.3 };
        let n = 12;
        let taps: Vec<PadTap> = (0..n).map(|ib| PadTap::at(3.0 + (ib as f64 + 0.5) * kn, rb)).collect();
        let ray_sb2: Vec<f32> = (0..rb).map(|j| (0.01 * j as f64).powi(2) as f32).collect();
        let ray_sc2 = [1.1f32, 1.3];
        let step_b: Vec<f32> = (0..n).map(|i| (0.02 * i as f64).powi(2) as f32).collect();
        let wy = [(1.0 - fy) as f32, fy as f32];
        let mut row = vec![0f32; n];
        far_row_fan(&mut row, 0, n, [&rays[0], &rays[1]], [0, 1], wy, &taps, &step_b, 1.05, (&ray_sb2, &ray_sc2), &mut scratch);
        for (i, &got) in row.iter().enumerate() {
            let t = taps[i];
            let mut ws = vec![];
            let mut ts = vec![];
            for (q, wq) in [(0, wy[0]), (1, wy[1])] {
                for (j, wj) in [(t.i0, t.w0), (t.i1, t.w1)] {
                    ws.push((wq * wj) as f64);
                    ts.push(rays[q][j as usize] as f64 * ((ray_sb2[j as usize] + ray_sc2[q]) as f64).sqrt());
                }
            }
            let s_cell = ((step_b[i] + 1.05) as f64).sqrt();
            close(got * s_cell as f32, depth_of_mean_transmittance(&ws, &ts, 0.0), &format!("fan case {case} cell {i}"));
        }
    }
}

#[test]
fn the_shadow_of_a_sharp_edge_is_not_darkened_on_average() {
    // An opaque plate over half the grid, seen obliquely: behind its edge the lattice rays
    // around a cell's own differ by the plate's whole depth. Interpolated in depth, the far
    // field darkened the cells there (exp of the mean depth is below the mean of exp); in
    // transmittance, the mean light behind the edge is the marched one's.
    let dims = [48, 40, 44];
    let sigma: Vec<f32> = (0..dims[0] * dims[1] * dims[2]).map(|i| if i % dims[0] < 24 && (i / (dims[0] * dims[1])) >= 36 && (i / (dims[0] * dims[1])) < 38 { 3.0 } else { 0.0 }).collect();
    let toward = DVec3::new(0.37, 0.21, 1.0).normalize();
    let eye = DVec3::new(24.0, 20.0, 22.0) + toward * 400.0;
    for point in [false, true] {
        let f = if point { Sweep::new(Grid::new(&sigma, dims, [1.0; 3]), Toward::Point(eye)).run() } else { Sweep::new(Grid::new(&sigma, dims, [1.0; 3]), Toward::Direction(toward)).run() };
        // Cells well behind the plate (past the near field) whose rays pass within three
        // cells of its edge.
        let (mut got, mut want, mut n) = (0.0, 0.0, 0.0);
        for z in 4..26 {
            for y in 8..32 {
                for x in 0..48 {
                    let dir = if point { eye - DVec3::new(x as f64 + 0.5, y as f64 + 0.5, z as f64 + 0.5) } else { toward };
                    let cross = x as f64 + 0.5 + dir.x / dir.z * (36.5 - z as f64);
                    if (cross - 24.0).abs() > 3.0 {
                        continue;
                    }
                    got += (-(f.data[x + 48 * (y + 40 * z)] as f64)).exp();
                    want += (-marched(&sigma, dims, [1.0; 3], [x, y, z], if point { eye } else { toward }, point)).exp();
                    n += 1.0;
                }
            }
        }
        let (got, want) = (got / n, want / n);
        // (Interpolated in depth the orthographic field gave 0.380 against 0.424; now
        // 0.414: what is left is the plate's edge sampled bilinearly.)
        assert!(n > 500.0 && (got - want).abs() < 0.015, "point {point}: mean transmittance {got:.4} behind the edge, marched {want:.4} ({n} cells)");
    }
}

#[test]
fn a_uniform_slab_has_the_closed_form_at_any_angle() {
    // Infinite-looking slab along x and y, 10 cells thick in z: optical depth from a cell
    // toward a direction with z component dz is sigma * (cells above) / dz.
    let dims = [64, 64, 10];
    let sigma = vec![0.1f32; 64 * 64 * 10];
    let dir = DVec3::new(0.3, 0.2, 1.0).normalize();
    let f = Sweep::new(Grid::new(&sigma, dims, [1.0; 3]), Toward::Direction(dir)).run();
    let (x, y) = (20, 20);
    for z in 0..10 {
        let want = 0.1 * (9 - z) as f64 / dir.z;
        let got = f.data[x + 64 * (y + 64 * z)] as f64;
        assert!((got - want).abs() < 1e-4, "z {z}: {got} vs {want}");
    }
}

#[cfg(test)]
mod timing {
    use super::*;
    #[test]
    #[ignore]
    fn time_sweeps() {
        // FV_TIME_DIMS=512,512,150 to time another shape; a sparse grid (a ball of material).
        let dims: Vec<usize> = std::env::var("FV_TIME_DIMS").unwrap_or("256,256,256".into()).split(',').map(|v| v.parse().unwrap()).collect();
        let dims = [dims[0], dims[1], dims[2]];
        let c = dims.map(|n| n as f64 / 2.0);
        let r = dims.iter().copied().min().unwrap() as f64 * 0.4;
        let mut sigma = vec![0f32; dims[0] * dims[1] * dims[2]];
        for z in 0..dims[2] {
            for y in 0..dims[1] {
                for x in 0..dims[0] {
                    let q = DVec3::new(x as f64 - c[0], y as f64 - c[1], z as f64 - c[2]);
                    if q.length() < r {
                        sigma[x + dims[0] * (y + dims[1] * z)] = ((x * 31 + y * 7 + z) % 17) as f32 * 0.001;
                    }
                }
            }
        }
        for (name, d) in [("z", DVec3::new(0.38, 0.25, 0.89)), ("y", DVec3::new(0.38, 0.89, 0.25)), ("x", DVec3::new(0.89, 0.38, 0.25))] {
            let t = std::time::Instant::now();
            let _ = Sweep::new(Grid::new(&sigma, dims, [1.0; 3]), Toward::Direction(d.normalize())).run();
            eprintln!("ortho {name} {:.3}", t.elapsed().as_secs_f64());
            let t = std::time::Instant::now();
            let _ = Sweep::new(Grid::new(&sigma, dims, [1.0; 3]), Toward::Direction(d.normalize())).cells(Cells::NearMaterial).run();
            eprintln!("ortho {name} near material {:.3}", t.elapsed().as_secs_f64());
        }
        let t = std::time::Instant::now();
        let _ = Sweep::new(Grid::new(&sigma, dims, [1.0; 3]), Toward::Point(DVec3::new(444.0, 342.0, 889.0))).run();
        eprintln!("persp {:.3}", t.elapsed().as_secs_f64());
    }
}

/// The slices `range` along axis `a` of a grid, as a grid of their own.
pub(crate) fn slices_of(data: &[f32], dims: [usize; 3], a: usize, range: &std::ops::Range<usize>) -> Vec<f32> {
    let mut sub = dims;
    sub[a] = range.len();
    let mut out = vec![0.0; sub.iter().product()];
    copy_slices(data, dims, range.start, &mut out, sub, 0, range.len(), a);
    out
}

/// An orthographic field swept a slab of `thick` slices at a time, the slabs' own slices put
/// together; every slab's other cells are checked to be zero.
fn swept_in_slabs(sigma: &[f32], dims: [usize; 3], spacing: [f64; 3], toward: Toward, cells: Cells, thick: usize) -> TauField {
    let mut sweep = SlabSweep::new(dims, spacing, toward, cells).expect("a sweep that goes slab by slab");
    let a = sweep.axis();
    let mut slabs: Vec<std::ops::Range<usize>> = (0..dims[a]).step_by(thick).map(|lo| lo..(lo + thick).min(dims[a])).collect();
    if sweep.falling() {
        slabs.reverse();
    }
    let mut data = vec![f32::NAN; sigma.len()];
    for own in slabs {
        let input = sweep.input(&own);
        assert!(input.start <= own.start && own.end <= input.end);
        let part = sweep.run(&own, &slices_of(sigma, dims, a, &input), Vec::new());
        for (i, &v) in part.data.iter().enumerate() {
            let mut g = [i % part.dims[0], i / part.dims[0] % part.dims[1], i / (part.dims[0] * part.dims[1])];
            g[a] += input.start;
            if own.contains(&g[a]) {
                data[g[0] + dims[0] * (g[1] + dims[1] * g[2])] = v;
            } else {
                assert_eq!(v, 0.0, "a cell of the slab's input outside it is left at zero");
            }
        }
    }
    TauField { dims, data }
}

/// The sweep taken slab by slab gives every cell the bits of the whole sweep: along each axis
/// both ways, off the axes and near them (a longer near field, reaching over several slabs
/// of one slice), for every cell and near material only, with slabs thinner and thicker than
/// a batch, the last one partial.
#[test]
fn a_sweep_slab_by_slab_is_the_whole_sweep() {
    let dims = [43, 51, 39];
    let spacing = [1.0, 0.8, 1.3];
    let sigma = sparse_blobs(dims);
    let mut dirs = vec![];
    for a in 0..3 {
        for sign in [1.0, -1.0] {
            for (u, w) in [(0.37, -0.21), (0.05, 0.02)] {
                let mut d = [0.0; 3];
                d[(a + 1) % 3] = u;
                d[(a + 2) % 3] = w;
                d[a] = sign;
                dirs.push(DVec3::from_array(d).normalize());
            }
        }
    }
    for toward in dirs {
        for cells in [Cells::All, Cells::NearMaterial] {
            let whole = Sweep::new(Grid::new(&sigma, dims, spacing), Toward::Direction(toward)).cells(cells).run();
            for thick in [1, 5, 16, 21] {
                let slabs = swept_in_slabs(&sigma, dims, spacing, Toward::Direction(toward), cells, thick);
                same_bits(&whole, &slabs, &format!("toward {toward}, {cells:?}, slabs of {thick}"));
            }
        }
    }
}

/// Toward an eye outside the grid that sees all of it within one pyramid, the fan swept slab
/// by slab gives every cell the bits of the whole fan: beyond each face both ways, near the
/// axis (the longest near field) and off it, the slices read in place and gathered (along x).
#[test]
fn a_fan_swept_slab_by_slab_is_the_whole_fan() {
    let dims = [43, 51, 39];
    let spacing = [1.0, 0.8, 1.3];
    let sigma = sparse_blobs(dims);
    let eyes = [
        DVec3::new(21.0, 25.0, 150.0),
        DVec3::new(30.0, 18.0, -90.0),
        DVec3::new(-100.0, 25.0, 19.0),
        DVec3::new(150.0, 33.0, 10.0),
        DVec3::new(20.0, -120.0, 20.0),
        DVec3::new(22.3, 400.0, 19.1),
        DVec3::new(24.0, 28.0, 92.0),
    ];
    for eye in eyes {
        assert!(fan::single_pyramid(dims, eye.to_array()).is_some(), "eye {eye}: one pyramid");
        for cells in [Cells::All, Cells::NearMaterial] {
            let whole = Sweep::new(Grid::new(&sigma, dims, spacing), Toward::Point(eye)).cells(cells).run();
            for thick in [1, 5, 16, 21] {
                let slabs = swept_in_slabs(&sigma, dims, spacing, Toward::Point(eye), cells, thick);
                same_bits(&whole, &slabs, &format!("eye {eye}, {cells:?}, slabs of {thick}"));
            }
        }
    }
    // Near a corner, or inside the grid's span, the grid lies in several pyramids.
    for eye in [DVec3::new(-60.0, -70.0, 19.0), DVec3::new(21.0, 25.0, 20.0), DVec3::new(21.0, 25.0, 38.0)] {
        assert!(SlabSweep::new(dims, spacing, Toward::Point(eye), Cells::All).is_none(), "eye {eye}");
    }
}
