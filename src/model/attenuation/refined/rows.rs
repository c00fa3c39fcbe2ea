//! Row kernels of the sweeps: shifted rows added with bilinear weights, and the far field's
//! rows interpolated in transmittance.

use crate::model::attenuation::refined::fan::PadTap;
use crate::model::attenuation::refined::math::{depth_of, depth_of_mean_transmittance, exp_nonpositive, max_f, min_f};

/// `dst[i] += wl * src[i + ox] + wr * src[i + ox + 1]` for `i` in `lo..hi`, `src` zero outside.
#[inline]
pub(crate) fn add_row(dst: &mut [f32], lo: usize, hi: usize, src: &[f32], ox: i64, wl: f32, wr: f32) {
    add_row_scaled::<false>(dst, lo, hi, src, ox, wl, wr, 1.0);
}

/// [`add_row`] of `src` times `scale` (each sample scaled first, as a copy scaled beforehand
/// would hold it) when `SCALED`.
#[inline]
#[expect(clippy::too_many_arguments, reason = "a row kernel inlined into the sweeps' loops; its arguments are the loop's locals, a struct would be rebuilt per row")]
pub(crate) fn add_row_scaled<const SCALED: bool>(dst: &mut [f32], lo: usize, hi: usize, src: &[f32], ox: i64, wl: f32, wr: f32, scale: f32) {
    let at = |x: f32| if SCALED { x * scale } else { x };
    let sw = src.len() as i64;
    // Interior: both source columns inside.
    let ilo = ((-ox).max(lo as i64)).min(hi as i64).max(lo as i64) as usize;
    let ihi = ((sw - 1 - ox).min(hi as i64)).max(ilo as i64) as usize;
    if ilo < ihi {
        let x0 = (ilo as i64 + ox) as usize;
        let n = ihi - ilo;
        let (left, right) = (&src[x0..x0 + n], &src[x0 + 1..x0 + 1 + n]);
        for ((d, &a), &b) in dst[ilo..ihi].iter_mut().zip(left).zip(right) {
            *d += wl * at(a) + wr * at(b);
        }
    }
    for i in (lo..ilo).chain(ihi.max(lo)..hi) {
        let x0 = i as i64 + ox;
        let mut v = 0.0;
        if x0 >= 0 && x0 < sw {
            v += wl * at(src[x0 as usize]);
        }
        if x0 + 1 >= 0 && x0 + 1 < sw {
            v += wr * at(src[(x0 + 1) as usize]);
        }
        dst[i] += v;
    }
}

with_avx2! {
    /// The far-field depths `out[i]` of an orthographic sweep's cells from two rows of rays `r0`
    /// and `r1` (`n + 1` each; cell `i` reads columns `i` and `i + 1` of both), bilinear weights
    /// `w`, in transmittance. Neighbouring cells share their taps, so each ray's transmittance is
    /// taken once, into `scratch` (not relative to the least of a cell's depths: a depth past 87
    /// then counts as 87, which is opaque all the same).
    pub(crate) fn far_cells_shifted(out: &mut [f32], r: [&[f32]; 2], w: [f32; 4], scratch: &mut Vec<f32>) {
        let n = out.len();
        let (r0, r1) = (&r[0][..n + 1], &r[1][..n + 1]);
        scratch.clear();
        scratch.resize(2 * (n + 1), 0.0);
        let (t0, t1) = scratch.split_at_mut(n + 1);
        for (t, &x) in t0.iter_mut().zip(r0) {
            *t = exp_nonpositive(-x);
        }
        for (t, &x) in t1.iter_mut().zip(r1) {
            *t = exp_nonpositive(-x);
        }
        let (t0, t1) = (&t0[..n + 1], &t1[..n + 1]);
        for i in 0..n {
            let (a, b, c, d) = (r0[i], r0[i + 1], r1[i], r1[i + 1]);
            let mu = (w[0] * a + w[1] * b) + (w[2] * c + w[3] * d);
            let sum = (w[0] * t0[i] + w[1] * t0[i + 1]) + (w[2] * t1[i] + w[3] * t1[i + 1]);
            out[i] = min_f(max_f(depth_of(sum), min_f(min_f(a, b), min_f(c, d))), mu);
        }
    }
}

with_avx2! {
    /// `out[j] = e^(-sqrt(sb2[j] + sc2) * r[j])`: the transmittance of a row of a fan's rays,
    /// each along its own direction (`sb2[j] + sc2`: its step length per slice, squared).
    pub(crate) fn fan_transmittance(out: &mut [f32], r: &[f32], sb2: &[f32], sc2: f32) {
        for ((o, &r), &sb2) in out.iter_mut().zip(r).zip(sb2) {
            *o = exp_nonpositive(-((sb2 + sc2).sqrt() * r));
        }
    }
}

with_avx2! {
    /// `d[i] = -ln(sum[i]) / sqrt(step_b[i] + dc2)` (the sum floored at 1e-37): a fan's cells'
    /// far fields from their mean transmittance, unscaled by their own step lengths.
    pub(crate) fn fan_depths(d: &mut [f32], step_b: &[f32], dc2: f32) {
        for (d, &sb2) in d.iter_mut().zip(step_b) {
            let sum = *d;
            *d = depth_of(sum) / (sb2 + dc2).sqrt();
        }
    }
}

/// [`depth_of_mean_transmittance`] of four taps in `f64` terms: where some weight lies past the
/// lattice.
pub(crate) fn exact_depth(t: [f32; 4], w: [f32; 4], missing: f32) -> f32 {
    depth_of_mean_transmittance(&w.map(|w| w as f64), &t.map(|t| t as f64), missing as f64) as f32
}

/// The far field of `row[lo..hi]` from ray rows `r0` and `r1` (`None`: past the lattice's
/// edge, depth 0) read at columns `i + ox` and `i + ox + 1` (0 outside), bilinear weights `w`
/// (row `r0`'s two, then `r1`'s), in transmittance ([`depth_of_mean_transmittance`]).
#[expect(clippy::too_many_arguments, reason = "a row kernel inlined into the sweeps' loops; its arguments are the loop's locals, a struct would be rebuilt per row")]
pub(crate) fn far_row_shifted(row: &mut [f32], lo: usize, hi: usize, r0: Option<&[f32]>, r1: Option<&[f32]>, ox: i64, w: [f32; 4], scratch: &mut Vec<f32>) {
    let rb = r0.or(r1).map_or(0, |r| r.len()) as i64;
    // Interior: both rows, both columns inside (vectorised).
    let (ilo, ihi) = match (r0, r1) {
        (Some(_), Some(_)) => {
            let ilo = (-ox).clamp(lo as i64, hi as i64) as usize;
            let ihi = (rb - 1 - ox).clamp(ilo as i64, hi as i64) as usize;
            (ilo, ihi)
        }
        _ => (lo, lo),
    };
    if let (Some(r0), Some(r1), true) = (r0, r1, ilo < ihi) {
        let (x0, n) = ((ilo as i64 + ox) as usize, ihi - ilo);
        far_cells_shifted(&mut row[ilo..ihi], [&r0[x0..x0 + n + 1], &r1[x0..x0 + n + 1]], w, scratch);
    }
    // Edges: taps outside at depth 0 with their weight.
    for i in (lo..ilo).chain(ihi.max(lo)..hi) {
        let at = |r: Option<&[f32]>, x: i64| r.filter(|_| x >= 0 && x < rb).map(|r| r[x as usize]);
        let x0 = i as i64 + ox;
        let taps = [at(r0, x0), at(r0, x0 + 1), at(r1, x0), at(r1, x0 + 1)];
        let missing: f32 = taps.iter().zip(w).filter(|(t, _)| t.is_none()).map(|(_, w)| w).sum();
        let w = [0, 1, 2, 3].map(|k| if taps[k].is_some() { w[k] } else { 0.0 });
        row[i] = exact_depth(taps.map(|t| t.unwrap_or(0.0)), w, missing);
    }
}

/// The far field of a fan's cells `row[lo..hi]` from ray rows `r0` and `r1` (rows `k` of the
/// lattice) at row weights `wy` and column taps `taps`, in transmittance
/// ([`depth_of_mean_transmittance`]): each ray's depth along its own direction (the rays hold
/// sums of extinction; `ray_sb2[j] + ray_sc2[k]` is ray (j, k)'s squared step length per
/// slice), the mean's depth divided by each cell's own step length `sqrt(step_b[i] + dc2)`,
/// which multiplies the far and near fields together later. Weight past the lattice's edge
/// counts at depth 0. Each ray the row reads takes one exponential (into `scratch`), not one
/// per cell that reads it, unless the taps skip most rays (near the eye).
#[expect(clippy::too_many_arguments, reason = "a row kernel inlined into the sweeps' loops; its arguments are the loop's locals, a struct would be rebuilt per row")]
pub(crate) fn far_row_fan(row: &mut [f32], lo: usize, hi: usize, r: [&[f32]; 2], k: [usize; 2], wy: [f32; 2], taps: &[PadTap], step_b: &[f32], dc2: f32, (ray_sb2, ray_sc2): (&[f32], &[f32]), scratch: &mut Vec<f32>) {
    if lo >= hi {
        return;
    }
    let taps = &taps[lo..hi];
    let (j0, j1) = (taps[0].i0 as usize, taps[hi - lo - 1].i1 as usize + 1);
    let lost = |t: &PadTap| {
        let l = 1.0 - (wy[0] + wy[1]) * (t.w0 + t.w1);
        if l > 1e-4 {
            l
        } else {
            0.0
        }
    };
    scratch.clear();
    if j1 - j0 <= 2 * (hi - lo) + 2 {
        // The rays from j0 to j1 of both rows, then each cell's four.
        let m = j1 - j0;
        scratch.resize(2 * m, 0.0);
        let (t0, t1) = scratch.split_at_mut(m);
        fan_transmittance(t0, &r[0][j0..j1], &ray_sb2[j0..j1], ray_sc2[k[0]]);
        fan_transmittance(t1, &r[1][j0..j1], &ray_sb2[j0..j1], ray_sc2[k[1]]);
        for (o, t) in row[lo..hi].iter_mut().zip(taps) {
            let (i0, i1) = (t.i0 as usize - j0, t.i1 as usize - j0);
            *o = (wy[0] * (t.w0 * t0[i0] + t.w1 * t0[i1]) + wy[1] * (t.w0 * t1[i0] + t.w1 * t1[i1])) + lost(t);
        }
    } else {
        // Each cell's four rays on their own (the same values, ray by ray).
        let tr = |q: usize, j: usize| exp_nonpositive(-((ray_sb2[j] + ray_sc2[k[q]]).sqrt() * r[q][j]));
        for (o, t) in row[lo..hi].iter_mut().zip(taps) {
            let (i0, i1) = (t.i0 as usize, t.i1 as usize);
            *o = (wy[0] * (t.w0 * tr(0, i0) + t.w1 * tr(0, i1)) + wy[1] * (t.w0 * tr(1, i0) + t.w1 * tr(1, i1))) + lost(t);
        }
    }
    fan_depths(&mut row[lo..hi], &step_b[lo..hi], dc2);
}

/// A constant shift of a plane: its integer parts and bilinear weights.
pub(crate) type Shift = (i64, i64, [f32; 4]);

/// The integer part and bilinear weights of a constant shift: `[(1-fx)(1-fy), fx(1-fy),
/// (1-fx)fy, fx fy]`.
pub(crate) fn shift_weights(sx: f64, sy: f64) -> Shift {
    let (ox, oy) = (sx.floor(), sy.floor());
    let (fx, fy) = (sx - ox, sy - oy);
    (ox as i64, oy as i64, [((1.0 - fx) * (1.0 - fy)) as f32, (fx * (1.0 - fy)) as f32, ((1.0 - fx) * fy) as f32, (fx * fy) as f32])
}

/// Columns `i` of a destination row for which a source row with material in `span` (columns
/// `[lo, hi)`), read at `i + ox` and `i + ox + 1`, can contribute, within `lo..hi`.
#[inline]
pub(crate) fn reach_of(span: (u32, u32), ox: i64, lo: usize, hi: usize) -> (usize, usize) {
    if span.0 >= span.1 {
        return (lo, lo);
    }
    let a = (span.0 as i64 - 1 - ox).max(lo as i64).min(hi as i64) as usize;
    let b = (span.1 as i64 - ox).max(a as i64).min(hi as i64) as usize;
    (a, b)
}
