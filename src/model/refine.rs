//! View-refined attenuation: optical depth along the true viewing direction for every cell of
//! an extinction grid, in one pass (issue 7). The 26 stored directions are exact only for views
//! along them; off them a voxel's attenuation is taken along the wrong ray.
//!
//! For an orthographic view every ray is parallel, so the grid is crossed slice by slice
//! (along the direction's dominant axis, from the viewer's side) by a lattice of rays, one per
//! cell of an extended slice. Each ray sums extinction sampled bilinearly where it crosses each
//! slice (on cell centres for a lattice direction). A cell's optical depth is its own ray's,
//! sampled exactly over the first few slices toward the viewer ([`near_slices`]: the near field,
//! where occluders are sharp), plus beyond them the four lattice rays around its own,
//! interpolated bilinearly in transmittance (the far field: [`depth_of_mean_transmittance`];
//! in depth, it darkened the cells behind occluders' edges). Every depth is interpolated once,
//! not once per slice: a sweep that interpolated the accumulated depth slice after slice would
//! blur shadows by several voxels over a few hundred slices.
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


/// Which cells a sweep gives a depth to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Cells {
    /// Every cell of the grid.
    All,
    /// Only the cells within one cell (on every axis) of material, extinction above zero; the
    /// others are left at zero (or, by a sweep toward a point into a reused buffer, as an
    /// earlier such sweep left them). That is every cell a renderer reads when it samples the
    /// field trilinearly at blocks that hold material, at the field's level or a finer one.
    NearMaterial,
}

/// Slices gathered (and written back) at a time: one cache line of `f32` along the fastest
/// axis, so that a sweep along it reads and writes each line once, not once per slice.
const BATCH: usize = 16;
const _: () = assert!(MAX_NEAR_SLICES <= BATCH, "the near field reaches back one batch at most");
/// Rows of rays a task of a sweep takes through a group of steps.
const BAND: usize = 16;
/// Most bytes of far-field slots a sweep keeps (the slots of up to a batch of steps taken
/// together, and of the near field's depth).
const RING_BYTES: usize = 32 << 20;

/// `dst[i] += wl * src[i + ox] + wr * src[i + ox + 1]` for `i` in `lo..hi`, `src` zero outside.
#[inline]
fn add_row(dst: &mut [f32], lo: usize, hi: usize, src: &[f32], ox: i64, wl: f32, wr: f32) {
    add_row_scaled::<false>(dst, lo, hi, src, ox, wl, wr, 1.0);
}

/// [`add_row`] of `src` times `scale` (each sample scaled first, as a copy scaled beforehand
/// would hold it) when `SCALED`.
#[inline]
#[allow(clippy::too_many_arguments)]
fn add_row_scaled<const SCALED: bool>(dst: &mut [f32], lo: usize, hi: usize, src: &[f32], ox: i64, wl: f32, wr: f32, scale: f32) {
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

/// Defines `fn $name(args) body` compiled twice: for the baseline target, and with AVX2, which
/// is picked at run time where the CPU has it. The same IEEE operations in wider registers (no
/// fused multiply-adds: the compiler never contracts), so the same bits either way.
macro_rules! with_avx2 {
    ($(#[$m:meta])* fn $name:ident($($a:ident: $t:ty),* $(,)?) $body:block) => {
        $(#[$m])*
        fn $name($($a: $t),*) {
            #[inline(always)]
            fn body($($a: $t),*) $body
            #[cfg(target_arch = "x86_64")]
            if std::is_x86_feature_detected!("avx2") {
                #[target_feature(enable = "avx2")]
                unsafe fn wide($($a: $t),*) {
                    body($($a),*)
                }
                // SAFETY: the CPU has AVX2 (detected just above).
                return unsafe { wide($($a),*) };
            }
            body($($a),*)
        }
    };
}

/// The depth of the mean transmittance of taps at depths `tau` weighted by `w`, with `missing`
/// more weight at depth 0 (taps past the lattice's edge): `-ln(sum w e^-tau + missing)`, in
/// `f64`. A cell's far field is interpolated between the rays around its own in
/// transmittance, not in depth: where the rays differ (one past an occluder's edge, one
/// through it) the depth of the mean depth is darker than the mean of what they let through,
/// by Jensen's inequality, and the image came out dark along edges (vhf_pelvis at 30,20:
/// 35.31 dB against the reference, the oracle's 36.74). The sweeps' twins use this; the
/// sweeps the same in `f32` ([`far_row_shifted`], [`far_row_fan`]).
pub fn depth_of_mean_transmittance(w: &[f64], tau: &[f64], missing: f64) -> f64 {
    // Around the least depth that has weight, so that no term underflows all at once.
    let m = w.iter().zip(tau).filter(|(&w, _)| w > 0.0).map(|(_, &t)| t).fold(if missing > 0.0 { 0.0 } else { f64::INFINITY }, f64::min);
    if m == f64::INFINITY {
        return 0.0;
    }
    let s: f64 = w.iter().zip(tau).map(|(&w, &t)| w * (m - t).exp()).sum::<f64>() + missing * m.exp();
    m - s.ln()
}

/// `e^x` for `x <= 0` in `f32`, branch-free (so that a loop of it vectorises): within 3e-7
/// relative of the exact value down to `x = -87`, and `e^-87` (1.6e-38, still a normal `f32`)
/// below it (tested against `f64`).
#[inline(always)]
pub fn exp_nonpositive(x: f32) -> f32 {
    let x = if x > -87.0 { x } else { -87.0 };
    // x = n ln 2 + r, |r| <= ln 2 / 2, n rounded to nearest with the 1.5 * 2^23 trick.
    // The integer n is then in the low bits of the rounded sum (its unit in the last place is
    // 1): read from them, not converted (a conversion with its saturation does not vectorise).
    const MAGIC: f32 = 12_582_912.0;
    let z = x * std::f32::consts::LOG2_E + MAGIC;
    let n = z - MAGIC;
    let ni = z.to_bits() as i32 - MAGIC.to_bits() as i32;
    let r = (x - n * 0.693_145_75) - n * 1.428_606_8e-6;
    let p = 1.0 + r * (1.0 + r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    f32::from_bits(((ni + 127) << 23) as u32) * p
}

/// `ln y` for normal `y > 0` in `f32`, branch-free: within 2e-7 absolute for `y` in `(0, 1]`
/// (tested against `f64`).
#[inline(always)]
pub fn ln_positive(y: f32) -> f32 {
    let bits = y.to_bits() as i32;
    // y = 2^e * m with m in [sqrt(1/2), sqrt(2)).
    let shifted = bits - 0x3f35_04f3; // the bits of sqrt(1/2)
    let e = shifted >> 23;
    let m = f32::from_bits((bits - (e << 23)) as u32);
    // ln m = 2 atanh(s), s = (m - 1) / (m + 1), |s| <= 0.1716.
    let s = (m - 1.0) / (m + 1.0);
    let s2 = s * s;
    let l = 2.0 * s * (1.0 + s2 * (1.0 / 3.0 + s2 * (1.0 / 5.0 + s2 * (1.0 / 7.0 + s2 * (1.0 / 9.0)))));
    e as f32 * std::f32::consts::LN_2 + l
}

/// The depth `-ln t` of a mean transmittance `t`, floored at 1e-37 (a depth of 85: opaque).
#[inline(always)]
fn depth_of(t: f32) -> f32 {
    0.0 - ln_positive(if t > 1e-37 { t } else { 1e-37 })
}

#[inline(always)]
fn min_f(a: f32, b: f32) -> f32 {
    if a < b {
        a
    } else {
        b
    }
}

#[inline(always)]
fn max_f(a: f32, b: f32) -> f32 {
    if a > b {
        a
    } else {
        b
    }
}

with_avx2! {
    /// The far-field depths `out[i]` of an orthographic sweep's cells from two rows of rays `r0`
    /// and `r1` (`n + 1` each; cell `i` reads columns `i` and `i + 1` of both), bilinear weights
    /// `w`, in transmittance. Neighbouring cells share their taps, so each ray's transmittance is
    /// taken once, into `scratch` (not relative to the least of a cell's depths: a depth past 87
    /// then counts as 87, which is opaque all the same).
    fn far_cells_shifted(out: &mut [f32], r: [&[f32]; 2], w: [f32; 4], scratch: &mut Vec<f32>) {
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
    fn fan_transmittance(out: &mut [f32], r: &[f32], sb2: &[f32], sc2: f32) {
        for ((o, &r), &sb2) in out.iter_mut().zip(r).zip(sb2) {
            *o = exp_nonpositive(-((sb2 + sc2).sqrt() * r));
        }
    }
}

with_avx2! {
    /// `d[i] = -ln(sum[i]) / sqrt(step_b[i] + dc2)` (the sum floored at 1e-37): a fan's cells'
    /// far fields from their mean transmittance, unscaled by their own step lengths.
    fn fan_depths(d: &mut [f32], step_b: &[f32], dc2: f32) {
        for (d, &sb2) in d.iter_mut().zip(step_b) {
            let sum = *d;
            *d = depth_of(sum) / (sb2 + dc2).sqrt();
        }
    }
}

/// [`depth_of_mean_transmittance`] of four taps in `f64` terms: where some weight lies past the
/// lattice.
fn exact_depth(t: [f32; 4], w: [f32; 4], missing: f32) -> f32 {
    depth_of_mean_transmittance(&w.map(|w| w as f64), &t.map(|t| t as f64), missing as f64) as f32
}

/// The far field of `row[lo..hi]` from ray rows `r0` and `r1` (`None`: past the lattice's
/// edge, depth 0) read at columns `i + ox` and `i + ox + 1` (0 outside), bilinear weights `w`
/// (row `r0`'s two, then `r1`'s), in transmittance ([`depth_of_mean_transmittance`]).
#[allow(clippy::too_many_arguments)]
fn far_row_shifted(row: &mut [f32], lo: usize, hi: usize, r0: Option<&[f32]>, r1: Option<&[f32]>, ox: i64, w: [f32; 4], scratch: &mut Vec<f32>) {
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
#[allow(clippy::too_many_arguments)]
fn far_row_fan(row: &mut [f32], lo: usize, hi: usize, r: [&[f32]; 2], k: [usize; 2], wy: [f32; 2], taps: &[PadTap], step_b: &[f32], dc2: f32, (ray_sb2, ray_sc2): (&[f32], &[f32]), scratch: &mut Vec<f32>) {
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
type Shift = (i64, i64, [f32; 4]);

/// The integer part and bilinear weights of a constant shift: `[(1-fx)(1-fy), fx(1-fy),
/// (1-fx)fy, fx fy]`.
fn shift_weights(sx: f64, sy: f64) -> Shift {
    let (ox, oy) = (sx.floor(), sy.floor());
    let (fx, fy) = (sx - ox, sy - oy);
    (ox as i64, oy as i64, [((1.0 - fx) * (1.0 - fy)) as f32, (fx * (1.0 - fy)) as f32, ((1.0 - fx) * fy) as f32, (fx * fy) as f32])
}

/// Columns `i` of a destination row for which a source row with material in `span` (columns
/// `[lo, hi)`), read at `i + ox` and `i + ox + 1`, can contribute, within `lo..hi`.
#[inline]
fn reach_of(span: (u32, u32), ox: i64, lo: usize, hi: usize) -> (usize, usize) {
    if span.0 >= span.1 {
        return (lo, lo);
    }
    let a = (span.0 as i64 - 1 - ox).max(lo as i64).min(hi as i64) as usize;
    let b = (span.1 as i64 - ox).max(a as i64).min(hi as i64) as usize;
    (a, b)
}

/// Per slice `ia` and row `ic` of a sweep's slices, the columns `[lo, hi)` holding material
/// (`lo >= hi`: none).
#[derive(Debug)]
struct Spans {
    data: Vec<(u32, u32)>,
    na: usize,
    nb: usize,
    nc: usize,
}

impl Spans {
    #[inline]
    fn of(&self, ia: usize, ic: usize) -> (u32, u32) {
        self.data[ia * self.nc + ic]
    }

    /// Columns of row `ic` of slice `ia` whose depth `cells` asks for: all of them, or those
    /// within one cell (on every axis) of material.
    fn wanted(&self, cells: Cells, ia: usize, ic: usize) -> (usize, usize) {
        if cells == Cells::All {
            return (0, self.nb);
        }
        let (mut lo, mut hi) = (u32::MAX, 0u32);
        for ja in ia.saturating_sub(1)..(ia + 2).min(self.na) {
            for jc in ic.saturating_sub(1)..(ic + 2).min(self.nc) {
                let (l, h) = self.of(ja, jc);
                if l < h {
                    lo = lo.min(l);
                    hi = hi.max(h);
                }
            }
        }
        if lo >= hi {
            (0, 0)
        } else {
            (lo.saturating_sub(1) as usize, (hi as usize + 1).min(self.nb))
        }
    }
}

/// A grid's spans (per slice and row, the columns holding material) along each slice axis, computed when a sweep first asks: the sweeps of
/// a frame share them (a sweep toward a point uses all three axes), and later frames swept
/// from the same grid reuse them (whoever keeps one must keep it with its grid: it is a pass
/// over the whole grid to build, a sixth of a warm perspective frame on the pelvis).
#[derive(Default)]
pub struct GridSpans([std::sync::OnceLock<Spans>; 3]);

impl GridSpans {
    fn along(&self, ax: &SliceAxes, sigma: &[f32]) -> &Spans {
        self.0[ax.a].get_or_init(|| ax.spans(sigma))
    }
}

impl std::fmt::Debug for GridSpans {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let built: Vec<bool> = self.0.iter().map(|s| s.get().is_some()).collect();
        f.debug_struct("GridSpans").field("built", &built).finish()
    }
}

/// How a sweep left a depth field's buffer, for a later frame's sweep of the same grid to
/// reuse it without zeroing: every cell the sweep does not ask for is still zero.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SweepTag {
    /// An orthographic sweep along this slice axis, for these cells.
    Along(usize, Cells),
    /// A sweep toward a point (any point), for these cells.
    TowardPoint(Cells),
}

/// The storage layout seen by a sweep along axis `a`: slices of `a`, each with rows of `c` made
/// of cells along `b`, where `b` is the faster storage axis of the other two (so rows are
/// contiguous unless `a` is x).
struct SliceAxes {
    a: usize,
    b: usize,
    c: usize,
    dims: [usize; 3],
}

impl SliceAxes {
    fn new(a: usize, dims: [usize; 3]) -> SliceAxes {
        let (b, c) = match a {
            0 => (1, 2),
            1 => (0, 2),
            _ => (0, 1),
        };
        SliceAxes { a, b, c, dims }
    }

    /// Per slice and row, the columns holding material, from one parallel pass over the grid.
    fn spans(&self, sigma: &[f32]) -> Spans {
        let [d0, d1, d2] = self.dims;
        let (na, nc) = (self.dims[self.a], self.dims[self.c]);
        // Each storage z-plane yields its spans: a = z gives one slice's rows; otherwise z is
        // the row index c and the plane gives that row of every slice.
        let per_plane: Vec<Vec<(u32, u32)>> = (0..d2)
            .into_par_iter()
            .map(|z| {
                let plane = &sigma[d0 * d1 * z..d0 * d1 * (z + 1)];
                match self.a {
                    2 | 1 => {
                        // Rows along x: one span per y.
                        (0..d1)
                            .map(|y| {
                                let row = &plane[d0 * y..d0 * (y + 1)];
                                // An empty row is scanned once.
                                match row.iter().position(|&v| v > 0.0) {
                                    Some(lo) => (lo as u32, row.iter().rposition(|&v| v > 0.0).unwrap_or(lo) as u32 + 1),
                                    None => (0, 0),
                                }
                            })
                            .collect()
                    }
                    _ => {
                        // Slices along x, rows along y: per x, the range of y.
                        let mut s = vec![(u32::MAX, 0u32); d0];
                        for y in 0..d1 {
                            for (x, &v) in plane[d0 * y..d0 * (y + 1)].iter().enumerate() {
                                if v > 0.0 {
                                    s[x].0 = s[x].0.min(y as u32);
                                    s[x].1 = y as u32 + 1;
                                }
                            }
                        }
                        s.into_iter().map(|(lo, hi)| if lo >= hi { (0, 0) } else { (lo, hi) }).collect()
                    }
                }
            })
            .collect();
        let mut spans = vec![(0u32, 0u32); na * nc];
        let nb = self.dims[self.b];
        for (z, p) in per_plane.into_iter().enumerate() {
            match self.a {
                // Slice z, rows y.
                2 => spans[z * nc..(z + 1) * nc].copy_from_slice(&p),
                // Row z of slice y (or x).
                _ => {
                    for (ia, s) in p.into_iter().enumerate() {
                        spans[ia * nc + z] = s;
                    }
                }
            }
        }
        Spans { data: spans, na, nb, nc }
    }

    /// Copies the columns `cols(ia, ic)` of each row of the slices `ias` (at most [`BATCH`]) of
    /// `grid`, times `scale`, into `buf` laid out row-major as `[c][k][b]` (row `ic` of the
    /// `k`-th slice at `(ic * BATCH + k) * nb`); the rest of `buf` is left as it was. With the
    /// x-slices' transposed layout, the union of the batch's columns in each row.
    fn gather_cols(&self, grid: &[f32], ias: &[usize], scale: f32, buf: &mut [f32], cols: &(dyn Fn(usize, usize) -> (usize, usize) + Sync)) {
        let [d0, d1, _] = self.dims;
        let nb = self.dims[self.b];
        let a = self.a;
        buf.par_chunks_mut(BATCH * nb).enumerate().for_each(|(ic, rows)| match a {
            0 => {
                // c = z, b = y: each x-run holds all the batch's slices.
                let (lo, hi) = ias.iter().map(|&ia| cols(ia, ic)).filter(|(l, h)| l < h).fold((nb, 0), |(l, h), (l2, h2)| (l.min(l2), h.max(h2)));
                let n = ias.len();
                // A pyramid's slices are consecutive, rising or falling: then the batch is one
                // run of x per y, and eight y at a time are transposed through a block (eight
                // contiguous reads, n writes of eight), not scattered a value at a time.
                let first = ias.first().copied().unwrap_or(0);
                let rising = ias.iter().enumerate().all(|(k, &ia)| ia == first + k);
                let falling = ias.iter().enumerate().all(|(k, &ia)| first >= k && ia == first - k);
                let mut y = lo;
                if n == BATCH && (rising || falling) && lo < hi {
                    let x0 = if rising { first } else { first + 1 - BATCH };
                    let mut blk = [[0f32; BATCH]; 8];
                    while y + 8 <= hi {
                        for (j, b) in blk.iter_mut().enumerate() {
                            b.copy_from_slice(&grid[d0 * (y + j + d1 * ic) + x0..][..BATCH]);
                        }
                        for k in 0..BATCH {
                            let kk = if rising { k } else { BATCH - 1 - k };
                            let out = &mut rows[k * nb + y..][..8];
                            for (o, b) in out.iter_mut().zip(&blk) {
                                *o = b[kk] * scale;
                            }
                        }
                        y += 8;
                    }
                }
                for y in y..hi {
                    let base = d0 * (y + d1 * ic);
                    for (k, &ia) in ias.iter().enumerate() {
                        rows[k * nb + y] = grid[base + ia] * scale;
                    }
                }
            }
            1 => {
                for (k, &ia) in ias.iter().enumerate() {
                    let (lo, hi) = cols(ia, ic);
                    if lo < hi {
                        let src = &grid[d0 * (ia + d1 * ic)..][lo..hi];
                        rows[k * nb + lo..k * nb + hi].iter_mut().zip(src).for_each(|(d, &s)| *d = s * scale);
                    }
                }
            }
            _ => {
                for (k, &ia) in ias.iter().enumerate() {
                    let (lo, hi) = cols(ia, ic);
                    if lo < hi {
                        let src = &grid[d0 * (ic + d1 * ia)..][lo..hi];
                        rows[k * nb + lo..k * nb + hi].iter_mut().zip(src).for_each(|(d, &s)| *d = s * scale);
                    }
                }
            }
        });
    }

    /// Where the rows `ic` of the slices `ias` (at most [`BATCH`], distinct) go in `grid`, a
    /// target per `ic`: with `c` = z, the storage plane `z = ic` (which holds row `ic` of every
    /// slice); with `a` = z, row `ic` of each slice's plane. Tasks over `ic` write their rows
    /// straight into the grid.
    fn out_rows<'g>(&self, grid: &'g mut [f32], ias: &[usize]) -> Vec<RowsOut<'g>> {
        let [d0, d1, _] = self.dims;
        match self.a {
            0 | 1 => grid.chunks_mut(d0 * d1).map(RowsOut::Plane).collect(),
            _ => {
                let mut planes: Vec<Option<&mut [f32]>> = grid.chunks_mut(d0 * d1).map(Some).collect();
                let mut rows: Vec<Vec<&mut [f32]>> = (0..d1).map(|_| Vec::with_capacity(ias.len())).collect();
                for &ia in ias {
                    let plane = planes[ia].take().expect("the slices of a batch are distinct");
                    for (r, row) in rows.iter_mut().zip(plane.chunks_mut(d0)) {
                        r.push(row);
                    }
                }
                rows.into_iter().map(RowsOut::Rows).collect()
            }
        }
    }

    /// Row `ic` of each slice of `ias` (distinct), as `[k][ic]` for the `k`-th slice asked
    /// for: rows are contiguous unless `a` is x, which this is not for.
    fn slice_rows<'g>(&self, grid: &'g mut [f32], ias: &[usize]) -> Vec<Vec<&'g mut [f32]>> {
        let [d0, d1, _] = self.dims;
        assert!(self.a != 0, "rows of x-slices are not contiguous");
        let mut out: Vec<Vec<&mut [f32]>> = ias.iter().map(|_| Vec::new()).collect();
        if self.a == 2 {
            let mut planes: Vec<Option<&mut [f32]>> = grid.chunks_mut(d0 * d1).map(Some).collect();
            for (k, &ia) in ias.iter().enumerate() {
                out[k] = planes[ia].take().expect("distinct slices").chunks_mut(d0).collect();
            }
        } else {
            // c = z: storage plane z holds row z of every y-slice.
            for plane in grid.chunks_mut(d0 * d1) {
                let mut rows: Vec<Option<&mut [f32]>> = plane.chunks_mut(d0).map(Some).collect();
                for (k, &ia) in ias.iter().enumerate() {
                    out[k].push(rows[ia].take().expect("distinct slices"));
                }
            }
        }
        out
    }
}

/// The cells of row `ic` of some slices in a grid (see [`SliceAxes::out_rows`]).
enum RowsOut<'g> {
    /// The storage plane z = ic: row `ic` of slice `ia` is `plane[d0 * ia..]` (a = y) or the
    /// column `plane[d0 * y + ia]` (a = x).
    Plane(&'g mut [f32]),
    /// Row `ic` of each slice, in the order of the slices asked for (a = z).
    Rows(Vec<&'g mut [f32]>),
}

impl RowsOut<'_> {
    /// Writes cells `lo..hi` of `row` as the row of slice `ia`, the `k`-th asked for.
    #[inline]
    fn put(&mut self, ax: &SliceAxes, k: usize, ia: usize, lo: usize, hi: usize, row: &[f32]) {
        let d0 = ax.dims[0];
        match self {
            RowsOut::Plane(plane) if ax.a == 0 => {
                if lo < hi {
                    for (cell, &v) in plane[d0 * lo + ia..].iter_mut().step_by(d0).zip(&row[lo..hi]) {
                        *cell = v;
                    }
                }
            }
            RowsOut::Plane(plane) => plane[d0 * ia + lo..d0 * ia + hi].copy_from_slice(&row[lo..hi]),
            RowsOut::Rows(rows) => rows[k][lo..hi].copy_from_slice(&row[lo..hi]),
        }
    }
}

/// Optical depth along the unit index-space direction `toward` (toward the viewer) for the
/// `cells` asked of `sigma` (x fastest; per world length), cells of size `spacing`.
///
/// Rays are updated a band of rows at a time through a group of steps (a band stays in
/// cache). Slices along y or z are read where they are, and a cell is finished in the step
/// that gives its far field (its near field needs only the slices in front), by the band that
/// owns its row, straight into the grid; slices along x are gathered in batches of [`BATCH`]
/// (a sweep along x would otherwise touch a cache line per cell and slice), their far fields
/// kept in slots until their step. The arithmetic is in `f32` (sums of a few thousand
/// positive terms: a relative error near 1e-4 at most), and with [`Cells::NearMaterial`] only
/// rows near material are computed, and rays gather only planes' rows that hold material. The
/// brute-force twin in the tests keeps the `f64`, cell-by-cell form.
pub fn sweep_true_direction_cells(sigma: &[f32], dims: [usize; 3], spacing: [f64; 3], toward: DVec3, cells: Cells) -> TauField {
    sweep_true_direction_reusing(sigma, dims, spacing, toward, cells, Vec::new(), false, &GridSpans::default())
}

/// Scratch buffers of the sweeps, kept between calls (at most [`POOL_BYTES`]): each frame's
/// sweeps would otherwise map fresh zero pages, a page fault each with a TLB shootdown on every
/// core (about 3000 a warm bonsai frame at 512^2). Their contents never matter: [`scratch`]
/// zeroes what it hands out.
static POOL: std::sync::Mutex<Vec<Vec<f32>>> = std::sync::Mutex::new(Vec::new());
const POOL_BYTES: usize = 256 << 20;

/// A buffer of `n` values from the pool, its contents whatever they were (for buffers every
/// read of which follows a write), else a fresh one.
fn scratch_any(n: usize) -> Vec<f32> {
    let mut v = {
        let mut pool = POOL.lock().expect("pool lock");
        let best = pool.iter().enumerate().filter(|(_, v)| v.capacity() >= n).min_by_key(|(_, v)| v.capacity()).map(|(i, _)| i);
        best.map(|i| pool.swap_remove(i)).unwrap_or_default()
    };
    v.truncate(n);
    v.resize(n, 0.0);
    if cfg!(test) {
        // A read before a write shows in the unit tests' fields.
        v.fill(f32::NAN);
    }
    v
}

/// `n` zeros in the smallest pooled buffer that holds them, else a fresh one.
fn scratch(n: usize) -> Vec<f32> {
    let v = {
        let mut pool = POOL.lock().expect("pool lock");
        let best = pool.iter().enumerate().filter(|(_, v)| v.capacity() >= n).min_by_key(|(_, v)| v.capacity()).map(|(i, _)| i);
        best.map(|i| pool.swap_remove(i)).unwrap_or_default()
    };
    zeroed(v, n)
}

/// Hands scratch buffers back to the pool, keeping the largest that fit its budget.
fn recycle(bufs: impl IntoIterator<Item = Vec<f32>>) {
    let mut pool = POOL.lock().expect("pool lock");
    pool.extend(bufs);
    pool.sort_unstable_by_key(|v| std::cmp::Reverse(v.capacity()));
    let mut total = 0;
    pool.retain(|v| {
        total += 4 * v.capacity();
        total <= POOL_BYTES
    });
}

/// A buffer of `n` zeros made from `v` (any contents; reused when large enough, zeroed in
/// parallel), else freshly allocated.
fn zeroed(mut v: Vec<f32>, n: usize) -> Vec<f32> {
    if v.capacity() < n {
        return vec![0f32; n];
    }
    v.truncate(n);
    v.par_chunks_mut(1 << 16).for_each(|c| c.fill(0.0));
    v.resize(n, 0.0);
    v
}

/// The slice axis of an orthographic sweep toward `toward` (its largest component, ties to the
/// higher axis: `max_by` returns the last of equal maxima).
pub fn slice_axis(toward: DVec3) -> usize {
    let d = toward.to_array();
    (0..3).max_by(|&i, &j| d[i].abs().total_cmp(&d[j].abs())).unwrap()
}

/// [`sweep_true_direction_cells`] into `out`'s memory (its contents do not matter: a frame
/// reusing the last frame's buffer is spared a page fault every 4 KiB). With `clean`, `out` is
/// what an earlier orthographic sweep of the same `sigma` along the same [`slice_axis`] for the
/// same `cells` left, and is not zeroed first: such a sweep writes every cell it asks for (zeros included) and nothing else, so the
/// cells it does not ask for are still the zeros the first of them started from.
#[allow(clippy::too_many_arguments)]
pub fn sweep_true_direction_reusing(sigma: &[f32], dims: [usize; 3], spacing: [f64; 3], toward: DVec3, cells: Cells, out: Vec<f32>, clean: bool, spans: &GridSpans) -> TauField {
    sweep_true_direction_ring(sigma, dims, spacing, toward, cells, out, clean, spans, RING_BYTES)
}

/// [`sweep_true_direction_reusing`] with groups of steps of the size that keeps at most
/// `ring_bytes` of far-field slots (at least the near field's depth and one more: a group of
/// one step; slots are kept only for x-slices). The group's size changes the order in which
/// rows are visited, never a cell's arithmetic.
#[allow(clippy::too_many_arguments)]
fn sweep_true_direction_ring(sigma: &[f32], dims: [usize; 3], spacing: [f64; 3], toward: DVec3, cells: Cells, out: Vec<f32>, clean: bool, spans: &GridSpans, ring_bytes: usize) -> TauField {
    let d = toward.to_array();
    let a = slice_axis(toward);
    let ax = SliceAxes::new(a, dims);
    let (b, c) = (ax.b, ax.c);
    let s = [d[0] / d[a].abs(), d[1] / d[a].abs(), d[2] / d[a].abs()];
    let l = ((s[0] * spacing[0]).powi(2) + (s[1] * spacing[1]).powi(2) + (s[2] * spacing[2]).powi(2)).sqrt();
    let (na, nb, nc) = (dims[a], dims[b], dims[c]);
    let (sb, sc) = (s[b], s[c]);
    let mut out = if clean && out.len() == sigma.len() { out } else { zeroed(out, sigma.len()) };
    if sigma.is_empty() {
        return TauField { dims, data: out };
    }
    let order: Vec<usize> = if s[a] > 0.0 { (0..na).rev().collect() } else { (0..na).collect() };
    let span = (na as f64 - 1.0).max(0.0);
    let (ub0, ub1) = ((span * sb).min(0.0).floor() as i64 - 1, (nb as f64 - 1.0 + (span * sb).max(0.0)).ceil() as i64 + 1);
    let (uc0, uc1) = ((span * sc).min(0.0).floor() as i64 - 1, (nc as f64 - 1.0 + (span * sc).max(0.0)).ceil() as i64 + 1);
    let (rb, rc) = ((ub1 - ub0 + 1) as usize, (uc1 - uc0 + 1) as usize);
    let spans = spans.along(&ax, sigma);
    let span_of = |ia: usize, ic: usize| spans.of(ia, ic);
    let near = near_slices(sb.abs().max(sc.abs()));
    let wanted = |ia: usize, ic: usize| spans.wanted(cells, ia, ic);
    // The ray depths, updated in place as the sweep goes; for the slices `near` steps ahead,
    // the far field their cells take from the rays as they are before step t - near, computed
    // at that step (so no copy of the rays is kept); two batches of extinction planes (the
    // near field reaches back into the previous one); output rows go straight into `out`.
    let mut rays = scratch(rb * rc);
    // Steps are taken `group` at a time (fewer when a slot is large); the far fields wait in a
    // ring of slots, each written at step t - near and read at step t.
    let group = (ring_bytes / (4 * nb * nc)).saturating_sub(near).clamp(1, BATCH);
    let ring = group + near;
    let nears: Vec<Shift> = (1..=near).map(|j| shift_weights(j as f64 * sb, j as f64 * sc)).collect();
    let in_place = a != 0;
    let mut pending: Vec<Vec<f32>> = (0..if in_place { 0 } else { ring }).map(|_| scratch_any(nb * nc)).collect();
    let plane_len = if in_place { 0 } else { nc * BATCH * nb };
    let mut planes = [scratch_any(plane_len), scratch_any(plane_len)];
    if in_place {
        // Slices whose rows are contiguous in `sigma` (a is not x) are read where they are (a
        // step reads only columns within one of a row's material, as from a gathered copy),
        // each sample scaled by the step length as it is read, and a cell is finished in the
        // step that gives its far field, by the band of rays that owns its row, straight into
        // the grid (as in the sweep toward a point); the first `near` slices have no far field.
        let plane_row = |u: usize, y: usize| -> &[f32] {
            let ia = order[u];
            let at = if a == 1 { dims[0] * (ia + dims[1] * y) } else { dims[0] * (y + dims[1] * ia) };
            &sigma[at..][..nb]
        };
        // `dst += (wl, wr)` taps of row `y` of slice `u` at column shift `ox`, over the part of
        // `lo..hi` that reaches its material.
        let add_plane_row = |dst: &mut [f32], lo: usize, hi: usize, u: usize, y: i64, (ox, wl, wr): (i64, f32, f32)| {
            if y >= 0 && y < nc as i64 {
                let (l2, h2) = reach_of(span_of(order[u], y as usize), ox, lo, hi);
                if l2 < h2 {
                    add_row_scaled::<true>(dst, l2, h2, plane_row(u, y as usize), ox, wl, wr, l as f32);
                }
            }
        };
        let near_field = |row: &mut [f32], lo: usize, hi: usize, u: usize, ic: usize| {
            for (j, &(ox, oy, w)) in nears.iter().enumerate().take(u.min(near)) {
                for (dy, wl, wr) in [(0, w[0], w[1]), (1, w[2], w[3])] {
                    add_plane_row(row, lo, hi, u - j - 1, ic as i64 + oy + dy, (ox, wl, wr));
                }
            }
        };
        for u in 0..near.min(na) {
            ax.slice_rows(&mut out, &[order[u]]).pop().expect("one slice").into_par_iter().enumerate().with_min_len(8).for_each(|(ic, row)| {
                let (lo, hi) = wanted(order[u], ic);
                if lo < hi {
                    row[lo..hi].fill(0.0);
                    near_field(row, lo, hi, u, ic);
                }
            });
        }
        let steps_needed = na.saturating_sub(near);
        for g0 in (0..steps_needed).step_by(group) {
            let ts = g0..steps_needed.min(g0 + group);
            let fars: Vec<Shift> = ts.clone().map(|t| shift_weights((t + near) as f64 * sb - ub0 as f64, (t + near) as f64 * sc - uc0 as f64)).collect();
            let gathers: Vec<Shift> = ts.clone().map(|t| shift_weights(ub0 as f64 - t as f64 * sb, uc0 as f64 - t as f64 * sc)).collect();
            let bands = rc.div_ceil(BAND);
            let us: Vec<usize> = ts.clone().map(|t| order[t + near]).collect();
            let mut per_band: Vec<Vec<(usize, Vec<&mut [f32]>)>> = (0..bands).map(|_| Vec::with_capacity(ts.len())).collect();
            for (&(_, oy, _), rows) in fars.iter().zip(ax.slice_rows(&mut out, &us)) {
                let mut rows = rows.into_iter();
                let mut from = 0;
                for (p, to) in per_band.iter_mut().zip(shifted_band_ends(oy, bands, nc)) {
                    p.push((from, rows.by_ref().take(to - from).collect()));
                    from = to;
                }
            }
            let ghosts = band_ghosts(&rays, rb, rc);
            rays.par_chunks_mut(BAND * rb).zip(per_band).zip(ghosts).enumerate().for_each_init(Vec::new, |scratch, (m, ((band, mut pieces), mut ghost))| {
                let r0 = m * BAND;
                for (s, (ic0, rows)) in pieces.iter_mut().enumerate() {
                    let (t, (ox, oy, w)) = (ts.start + s, fars[s]);
                    let u = t + near;
                    let row_at = |y: usize| band_row(band, &ghost, r0, rb, y);
                    for (i, row) in rows.iter_mut().enumerate() {
                        let ic = *ic0 + i;
                        let (lo, hi) = wanted(order[u], ic);
                        if lo >= hi {
                            continue;
                        }
                        let ray_row = |dy: i64| Some(ic as i64 + oy + dy).filter(|&y| y >= 0 && y < rc as i64).map(|y| row_at(y as usize));
                        far_row_shifted(row, lo, hi, ray_row(0), ray_row(1), ox, w, scratch);
                        near_field(row, lo, hi, u, ic);
                    }
                    // The rays need slice t only for the far fields of later slices.
                    if u + 1 < na {
                        let (gx, gy, gw) = gathers[s];
                        let gather = |row: &mut [f32], j: usize| {
                            for (dy, wl, wr) in [(0, gw[0], gw[1]), (1, gw[2], gw[3])] {
                                add_plane_row(row, 0, rb, t, j as i64 + gy + dy, (gx, wl, wr));
                            }
                        };
                        for (j, row) in band.chunks_mut(rb).enumerate() {
                            gather(row, r0 + j);
                        }
                        if let Some(g) = &mut ghost {
                            gather(g, r0 + BAND);
                        }
                    }
                }
            });
        }
    }
    let batches: Vec<&[usize]> = order.chunks(BATCH).collect();
    for (bi, ias) in batches.iter().enumerate().filter(|_| !in_place) {
        let (prev, cur) = if bi % 2 == 0 { let (x, y) = planes.split_at_mut(1); (&y[0], &mut x[0]) } else { let (x, y) = planes.split_at_mut(1); (&x[0], &mut y[0]) };
        // Only the columns a sweep step reads: a row's material and one cell either side
        // (`reach_of`); the rest of the buffer is stale and never read.
        ax.gather_cols(sigma, ias, l as f32, cur, &|ia, ic| {
            let (lo, hi) = span_of(ia, ic);
            if lo >= hi {
                (0, 0)
            } else {
                ((lo as usize).saturating_sub(1), (hi as usize + 1).min(nb))
            }
        });
        let cur: &[f32] = cur;
        // `dst += wl * plane[i + ox] + wr * plane[i + ox + 1]` over `lo..hi` for row `ic` of
        // the plane of step `t` (within this batch or the one before), scaled by the step
        // length when gathered.
        let t0 = bi * BATCH;
        let add_plane_row = |dst: &mut [f32], lo: usize, hi: usize, t: usize, ic: usize, ox: i64, wl: f32, wr: f32| {
            let (buf, k): (&[f32], usize) = if t >= t0 { (cur, t - t0) } else { (prev.as_slice(), t + BATCH - t0) };
            add_row(dst, lo, hi, &buf[(ic * BATCH + k) * nb..][..nb], ox, wl, wr);
        };
        // Ray `j` gathers step `t`'s slice (`ia`) at its shift.
        let gather_ray = |row: &mut [f32], j: usize, t: usize, ia: usize, (ox, oy, w): Shift| {
            for (dy, wl, wr) in [(0, w[0], w[1]), (1, w[2], w[3])] {
                let y = j as i64 + oy + dy;
                if y >= 0 && y < nc as i64 {
                    let (l2, h2) = reach_of(span_of(ia, y as usize), ox, 0, rb);
                    if l2 < h2 {
                        add_plane_row(row, l2, h2, t, y as usize, ox, wl, wr);
                    }
                }
            }
        };
        for g0 in (0..ias.len()).step_by(group) {
            let ts = t0 + g0..t0 + ias.len().min(g0 + group);
            // Per step: the far field of slice t + near (its slice and shift), from the rays
            // before step t; the shift at which the rays gather slice t.
            let fars: Vec<Option<(usize, Shift)>> = ts.clone().map(|t| (t + near < na).then(|| (order[t + near], shift_weights((t + near) as f64 * sb - ub0 as f64, (t + near) as f64 * sc - uc0 as f64)))).collect();
            let gathers: Vec<Shift> = ts.clone().map(|t| shift_weights(ub0 as f64 - t as f64 * sb, uc0 as f64 - t as f64 * sc)).collect();
            // The rays a band of rows at a time through the group's steps, as in the sweep
            // toward a point: a cell row belongs to the band of its first ray row, and the
            // row after the band is carried along as a copy.
            let bands = rc.div_ceil(BAND);
            let mut slots: Vec<Option<&mut Vec<f32>>> = pending.iter_mut().map(Some).collect();
            let mut per_band: Vec<Vec<Option<(usize, &mut [f32])>>> = (0..bands).map(|_| Vec::with_capacity(ts.len())).collect();
            for (t, far) in ts.clone().zip(&fars) {
                let Some((_, (_, oy, _))) = far else {
                    per_band.iter_mut().for_each(|p| p.push(None));
                    continue;
                };
                let slot = slots[(t + near) % ring].take().expect("a group's far fields go to distinct slots");
                let mut rest: &mut [f32] = &mut slot[..nb * nc];
                let mut from = 0;
                for (p, to) in per_band.iter_mut().zip(shifted_band_ends(*oy, bands, nc)) {
                    let (piece, r) = std::mem::take(&mut rest).split_at_mut((to - from) * nb);
                    rest = r;
                    p.push(Some((from, piece)));
                    from = to;
                }
            }
            let ghosts = band_ghosts(&rays, rb, rc);
            rays.par_chunks_mut(BAND * rb).zip(per_band).zip(ghosts).enumerate().for_each_init(Vec::new, |scratch, (m, ((band, mut pieces), mut ghost))| {
                let r0 = m * BAND;
                for (s, piece) in pieces.iter_mut().enumerate() {
                    let t = ts.start + s;
                    if let (Some((ia_n, (ox, oy, w))), Some((ic0, piece))) = (fars[s], piece) {
                        let row_at = |y: usize| band_row(band, &ghost, r0, rb, y);
                        for (i, far_row) in piece.chunks_mut(nb).enumerate() {
                            let ic = *ic0 + i;
                            // Only the cells asked for are read back from the slot (at step
                            // t + near, the same slice's cells): clear those, not the row.
                            let (lo, hi) = wanted(ia_n, ic);
                            if lo >= hi {
                                continue;
                            }
                            let ray_row = |dy: i64| Some(ic as i64 + oy + dy).filter(|&y| y >= 0 && y < rc as i64).map(|y| row_at(y as usize));
                            far_row_shifted(far_row, lo, hi, ray_row(0), ray_row(1), ox, w, scratch);
                        }
                    }
                    for (j, row) in band.chunks_mut(rb).enumerate() {
                        gather_ray(row, r0 + j, t, order[t], gathers[s]);
                    }
                    if let Some(g) = &mut ghost {
                        gather_ray(g, r0 + BAND, t, order[t], gathers[s]);
                    }
                }
            });
            // The output of each slice: its far field (computed at step t - near) and the near
            // field from the planes of the steps in between, the cells asked for of each row
            // (zeros included: see `clean`) straight into the grid.
            let pending: &[Vec<f32>] = &pending;
            ax.out_rows(&mut out, &order[ts.clone()]).into_par_iter().enumerate().with_min_len(2).for_each_init(|| vec![0f32; nb], |row, (ic, mut target)| {
                for (k, t) in ts.clone().enumerate() {
                    let ia = order[t];
                    let (lo, hi) = wanted(ia, ic);
                    if lo >= hi {
                        continue;
                    }
                    if t >= near {
                        row[lo..hi].copy_from_slice(&pending[t % ring][ic * nb + lo..ic * nb + hi]);
                    } else {
                        row[lo..hi].fill(0.0);
                    }
                    for (j, &(ox, oy, w)) in nears.iter().enumerate().take(t.min(near)) {
                        let tj = t - j - 1;
                        for (dy, wl, wr) in [(0, w[0], w[1]), (1, w[2], w[3])] {
                            let y = ic as i64 + oy + dy;
                            if y >= 0 && y < nc as i64 {
                                let (l2, h2) = reach_of(span_of(order[tj], y as usize), ox, lo, hi);
                                if l2 < h2 {
                                    add_plane_row(row, l2, h2, tj, y as usize, ox, wl, wr);
                                }
                            }
                        }
                    }
                    target.put(&ax, k, ia, lo, hi, row);
                }
            });
        }
    }
    let [p0, p1] = planes;
    recycle(pending.into_iter().chain([rays, p0, p1]));
    TauField { dims, data: out }
}

/// Optical depth along the unit index-space direction `toward` (toward the viewer) for every
/// cell of `sigma` (x fastest; per world length), cells of size `spacing`.
pub fn sweep_true_direction(sigma: &[f32], dims: [usize; 3], spacing: [f64; 3], toward: DVec3) -> TauField {
    sweep_true_direction_cells(sigma, dims, spacing, toward, Cells::All)
}

/// The pyramid of a cell seen from the eye: the axis along which its offset `d` from the eye is
/// largest (ties to the lower axis) and the sign of that component. The eye's own point has
/// none.
#[inline]
fn pyramid_of(d: [f64; 3]) -> Option<(usize, bool)> {
    let a = (0..3).fold(0, |m, k| if d[k].abs() > d[m].abs() { k } else { m });
    (d[a] != 0.0).then_some((a, d[a] > 0.0))
}

/// One bilinear tap along an axis, branch-free: `w0 * row[i0] + w1 * row[i1]`, indices clamped
/// into the row and weights zero where the cell-centred sample falls outside (zero padding).
#[derive(Clone, Copy)]
struct PadTap {
    i0: u32,
    i1: u32,
    w0: f32,
    w1: f32,
}

impl PadTap {
    /// At index-space coordinate `x` of an axis of `n` cells (cell `i` spans `[i, i + 1]`).
    #[inline]
    fn at(x: f64, n: usize) -> PadTap {
        let g = x - 0.5;
        let t = g as i64;
        let i0 = if (t as f64) > g { t - 1 } else { t };
        let f = g - i0 as f64;
        let inside = |i: i64| i >= 0 && i < n as i64;
        let clamp = |i: i64| i.clamp(0, n as i64 - 1) as u32;
        PadTap {
            i0: clamp(i0),
            i1: clamp(i0 + 1),
            w0: if inside(i0) { (1.0 - f) as f32 } else { 0.0 },
            w1: if inside(i0 + 1) { f as f32 } else { 0.0 },
        }
    }

    /// The first of the two samples' rows or columns that lies inside, if either does.
    #[inline]
    fn rows(&self) -> [(u32, f32); 2] {
        [(self.i0, self.w0), (self.i1, self.w1)]
    }
}

/// Column taps with their weights apart and their runs: stretches of columns whose two
/// samples are the next two columns at one offset (`i0 = ib + off`, `i1 = i0 + 1`), which a
/// tap loop reads as two slices, not gathered per column. Taps that are clamped at an end are
/// runs of their own without an offset.
///
/// The taps sample a slice of `n` columns; which of them reach a row's material `[l, h)` is
/// looked up (`first_reaching[l]`, `first_past[h]`: what [`tap_range`]'s searches give), as is
/// the run each tap is in: every row of a step asks, twice per near slice.
struct ColumnTaps {
    taps: Vec<PadTap>,
    w0: Vec<f32>,
    w1: Vec<f32>,
    runs: Vec<(usize, usize, Option<isize>)>,
    first_reaching: Vec<u32>,
    first_past: Vec<u32>,
    run_of: Vec<u32>,
}

impl ColumnTaps {
    fn new(taps: Vec<PadTap>, n: usize) -> ColumnTaps {
        let mut runs: Vec<(usize, usize, Option<isize>)> = Vec::new();
        for (ib, t) in taps.iter().enumerate() {
            let off = (t.i1 == t.i0 + 1).then_some(t.i0 as isize - ib as isize);
            match runs.last_mut() {
                Some((_, end, Some(o))) if off == Some(*o) => *end = ib + 1,
                _ => runs.push((ib, ib + 1, off)),
            }
        }
        let w0 = taps.iter().map(|t| t.w0).collect();
        let w1 = taps.iter().map(|t| t.w1).collect();
        // Tap indices rise along the slice: one walk each.
        let walk = |key: fn(&PadTap) -> u32| {
            let mut k = 0;
            (0..=n as u32)
                .map(|c| {
                    while k < taps.len() && key(&taps[k]) < c {
                        k += 1;
                    }
                    k as u32
                })
                .collect()
        };
        let (first_reaching, first_past) = (walk(|t| t.i1), walk(|t| t.i0));
        let run_of = runs.iter().enumerate().flat_map(|(r, &(s, e, _))| std::iter::repeat_n(r as u32, e - s)).collect();
        ColumnTaps { taps, w0, w1, runs, first_reaching, first_past, run_of }
    }

    /// [`tap_range`] of `taps[..hi]` from `from` for columns `[l, h)`, looked up.
    #[inline]
    fn range(&self, from: usize, hi: usize, l: u32, h: u32) -> (usize, usize) {
        let at = |t: &[u32], c: u32| t.get(c as usize).map_or(self.taps.len(), |&k| k as usize);
        let a = at(&self.first_reaching, l).min(hi).max(from);
        (a, at(&self.first_past, h).min(hi).max(a))
    }
}

/// Adds to `row[lo..hi]` the bilinear samples of a plane given by its rows (`None`: a row
/// without material; else the row and the columns `[l, h)` outside which it is zero) at row tap
/// `tc` and column taps `cols`, read by runs.
#[inline]
fn add_column_taps<'s>(row: &mut [f32], lo: usize, hi: usize, row_at: impl Fn(usize) -> Option<(&'s [f32], u32, u32)>, tc: PadTap, cols: &ColumnTaps) {
    for (y, wy) in tc.rows() {
        if wy == 0.0 {
            continue;
        }
        let Some((r, l, h)) = row_at(y as usize) else { continue };
        let (lo, hi) = cols.range(lo, hi, l, h);
        if lo >= hi {
            continue;
        }
        let first = cols.run_of[lo] as usize;
        for &(s, e, off) in &cols.runs[first..] {
            if s >= hi {
                break;
            }
            let (a, z) = (s.max(lo), e.min(hi));
            match off {
                Some(o) => {
                    let i0 = (a as isize + o) as usize;
                    let n = z - a;
                    let (r0, r1) = (&r[i0..i0 + n], &r[i0 + 1..i0 + 1 + n]);
                    for ((((o, &w0), &w1), &x0), &x1) in row[a..z].iter_mut().zip(&cols.w0[a..z]).zip(&cols.w1[a..z]).zip(r0).zip(r1) {
                        *o += wy * (w0 * x0 + w1 * x1);
                    }
                }
                None => {
                    for (o, t) in row[a..z].iter_mut().zip(&cols.taps[a..z]) {
                        *o += wy * (t.w0 * r[t.i0 as usize] + t.w1 * r[t.i1 as usize]);
                    }
                }
            }
        }
    }
}

/// Where each band of [`BAND`] rays' rows ends in the cell rows of a far field read through
/// the row taps `tc` (rising): a cell row belongs to the band of its first tap's row.
fn band_ends(tc: &[PadTap], bands: usize) -> impl Iterator<Item = usize> + '_ {
    (0..bands).map(move |m| if m + 1 == bands { tc.len() } else { tc.partition_point(|tp| (tp.i0 as usize) < (m + 1) * BAND) })
}

/// Where each band of [`BAND`] rays' rows ends in the cell rows of a far field read at row
/// shift `oy` (cell row `ic` reads ray rows `ic + oy` and the next): a cell row belongs to the
/// band of its first ray row, the rows before the first ray row to the first band.
fn shifted_band_ends(oy: i64, bands: usize, nc: usize) -> impl Iterator<Item = usize> {
    let mut from = 0;
    (0..bands).map(move |m| {
        let to = if m + 1 == bands { nc } else { (((m + 1) * BAND) as i64 - oy).clamp(from as i64, nc as i64) as usize };
        from = to;
        to
    })
}

/// Copies of the row of rays after each band (none after the last): what a band's far-field
/// taps read beyond it, updated by the band alongside its own rows.
fn band_ghosts(rays: &[f32], rb: usize, rc: usize) -> Vec<Option<Vec<f32>>> {
    (0..rc.div_ceil(BAND)).map(|m| ((m + 1) * BAND < rc).then(|| rays[(m + 1) * BAND * rb..][..rb].to_vec())).collect()
}

/// Ray row `y` as the band whose first row is `r0` holds it: one of its own rows, or its copy
/// of the row after it.
#[inline]
fn band_row<'b>(band: &'b [f32], ghost: &'b Option<Vec<f32>>, r0: usize, rb: usize, y: usize) -> &'b [f32] {
    match ghost {
        Some(g) if y == r0 + BAND => g,
        _ => &band[(y - r0) * rb..][..rb],
    }
}

/// A fan ray's row of rays `row` (the columns that cross the slice) gathers the slice at row
/// tap `ty` and column taps `ray_taps`, over the material of the rows `plane(y)` gives (`None`
/// without).
#[inline]
fn fan_gather<'s>(row: &mut [f32], ty: PadTap, ray_taps: &[PadTap], plane: impl Fn(usize) -> Option<(&'s [f32], u32, u32)>) {
    for (y, wy) in ty.rows() {
        if wy == 0.0 {
            continue;
        }
        let Some((r, l, h)) = plane(y as usize) else { continue };
        let (a, b) = tap_range(ray_taps, 0, l, h);
        for (o, tx) in row[a..b].iter_mut().zip(&ray_taps[a..b]) {
            *o += wy * (tx.w0 * r[tx.i0 as usize] + tx.w1 * r[tx.i1 as usize]);
        }
    }
}

/// The rest of a fan sweep's cells `lo..hi` of row `ic` once `row` holds their far field: the
/// near field from the slices in front (`nears[j]`: the column and row taps into the slice
/// `j + 1` steps nearer the eye, whose rows `plane(j, y)` gives with their material, `None`
/// without), then each cell's step length (`step_b` along b, `dc2` the rest, squared).
#[allow(clippy::too_many_arguments)]
#[inline]
fn fan_near_and_scale<'s>(row: &mut [f32], lo: usize, hi: usize, ic: usize, nears: &[(ColumnTaps, Vec<PadTap>)], step_b: &[f32], dc2: f32, plane: impl Fn(usize, usize) -> Option<(&'s [f32], u32, u32)>) {
    for (j, (taps_b, taps_c)) in nears.iter().enumerate() {
        add_column_taps(row, lo, hi, |y| plane(j, y), taps_c[ic], taps_b);
    }
    for (o, &sb2) in row[lo..hi].iter_mut().zip(&step_b[lo..hi]) {
        *o *= (sb2 + dc2).sqrt();
    }
}

/// Of the taps `taps[from..]` (their indices rise along the slice), the range whose two
/// samples can touch columns `[l, h)`: the others sample only columns outside it.
#[inline]
fn tap_range(taps: &[PadTap], from: usize, l: u32, h: u32) -> (usize, usize) {
    // Searched only where the material ends within the taps (a full row of rays never does).
    let a = match taps.get(from) {
        Some(t) if t.i1 < l => from + taps[from..].partition_point(|t| t.i1 < l),
        _ => from,
    };
    let b = match taps.last() {
        Some(t) if t.i0 >= h => a + taps[a.min(taps.len())..].partition_point(|t| t.i0 < h),
        _ => taps.len().max(a),
    };
    (a, b)
}

/// Optical depth from the `cells` asked of `sigma` (x fastest; per world length; cells of size
/// `spacing`) to the point `eye` (index space: cell `i` spans `[i, i + 1]`): the perspective
/// twin of [`sweep_true_direction_cells`], for the eye anywhere, inside the volume included.
///
/// The cells are split into the six pyramids of directions from the eye (dominant axis and
/// sign). Each is swept slice by slice away from the eye by a fan of rays through the eye,
/// one per cell of the farthest slice (so rays are never sparser than cells); a ray's depth
/// is the sum of extinction sampled bilinearly where it crosses each slice. A cell takes its
/// own ray exactly over the nearest slices toward the eye ([`near_slices`]) and beyond them the
/// bilinear interpolation of the fan's rays around its own: rays through one point keep their
/// relative position, so the weights are exact at every depth. The cell itself is excluded.
///
/// Slices are read and written as in [`sweep_true_direction_cells`] (in place and cells
/// finished with their far field along y and z, unless the eye lies within the volume's span
/// along the slice axis; gathered in batches otherwise), in `f32`, with branch-free taps; rows
/// and rays that meet no material are skipped. The brute-force twin in the tests is the
/// cell-by-cell `f64` form.
pub fn sweep_toward_point_cells(sigma: &[f32], dims: [usize; 3], spacing: [f64; 3], eye: DVec3, cells: Cells) -> TauField {
    sweep_toward_point_into(sigma, dims, spacing, eye, cells, Vec::new(), false, &GridSpans::default())
}

/// [`sweep_toward_point_cells`] into `out`'s memory. Its contents do not matter unless
/// `clean`: then `out` is what an earlier sweep toward a point (any point) of the same `sigma`
/// for the same `cells` left, and is not zeroed. Such a sweep writes every cell it asks for,
/// zeros included (each in the one pyramid of the eye it belongs to; the eye's own cell, in
/// none, is set to zero), and nothing else, so the cells it does not ask for are still the zeros
/// the first of them started from. `spans` are `sigma`'s.
#[allow(clippy::too_many_arguments)]
pub fn sweep_toward_point_into(sigma: &[f32], dims: [usize; 3], spacing: [f64; 3], eye: DVec3, cells: Cells, out: Vec<f32>, clean: bool, grid_spans: &GridSpans) -> TauField {
    sweep_toward_point_ring(sigma, dims, spacing, eye, cells, out, clean, grid_spans, RING_BYTES)
}

/// [`sweep_toward_point_into`] with groups of steps of the size that keeps at most
/// `ring_bytes` of far-field slots (at least the near field's depth and one more: a group of
/// one step; slots are kept only where slices are gathered). The group's size changes the
/// order in which rows are visited, never a cell's arithmetic.
#[allow(clippy::too_many_arguments)]
fn sweep_toward_point_ring(sigma: &[f32], dims: [usize; 3], spacing: [f64; 3], eye: DVec3, cells: Cells, out: Vec<f32>, clean: bool, grid_spans: &GridSpans, ring_bytes: usize) -> TauField {
    let e = eye.to_array();
    let mut out = if clean && out.len() == sigma.len() { out } else { zeroed(out, sigma.len()) };
    if sigma.is_empty() {
        return TauField { dims, data: out };
    }
    for a in 0..3 {
        let ax = SliceAxes::new(a, dims);
        let (b, c) = (ax.b, ax.c);
        let (na, nb, nc) = (dims[a], dims[b], dims[c]);
        let mut spans: Option<&Spans> = None;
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
            let spans = *spans.get_or_insert_with(|| grid_spans.along(&ax, sigma));
            let span_of = |ia: usize, ic: usize| spans.of(ia, ic);
            let wanted = |ia: usize, ic: usize| spans.wanted(cells, ia, ic);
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
            // Each ray's squared step length per slice, along b (per column of the lattice)
            // and the rest (per row).
            let ray_sb2: Vec<f32> = (0..rb).map(|j| ((ub + j as f64 + 0.5 - e[b]) / far * spacing[b]).powi(2) as f32).collect();
            let ray_sc2: Vec<f32> = (0..rc).map(|k| (((uc + k as f64 + 0.5 - e[c]) / far * spacing[c]).powi(2) + spacing[a].powi(2)) as f32).collect();
            let ray_steps = (&ray_sb2[..], &ray_sc2[..]);
            // Near-field depth from the drift of the ray toward the volume's centre (the
            // pyramid's rays drift more toward its edges, and need fewer slices there).
            let centre = dims.map(|n| n as f64 / 2.0);
            let drift = ((centre[b] - e[b]).abs().max((centre[c] - e[c]).abs()) / (centre[a] - e[a]).abs().max(1e-9)).min(1.0);
            let near_max = near_slices(drift);
            // The fan's depths, updated in place; for the slices near_max steps ahead, their
            // far field (taken from the rays as they are then), and the batches as in the
            // orthographic sweep.
            let mut rays = scratch(rb * rc);
            // Steps are taken `group` at a time (fewer when a slot is large), and the far fields
            // wait in a ring of slots, each written at step t - near_max and read at step t.
            let group = (ring_bytes / (4 * nb * nc)).saturating_sub(near_max).clamp(1, BATCH);
            let ring = group + near_max;
            // Each slice stands for the slab of one cell around it; the first one also for the
            // stretch between the eye and its slab when the eye is inside the volume's span
            // along a (the extinction there taken as this slice's, weighted in a gathered
            // copy). Otherwise, when the slices' rows are contiguous in `sigma` (a is not x),
            // they are read where they are: a tap reads only columns within one of a row's
            // material, where a gathered copy holds the same values.
            let eye_in_span = e[a] > 0.0 && e[a] < na as f64;
            let in_place = a != 0 && !eye_in_span;
            let plane_len = if in_place { 0 } else { nc * BATCH * nb };
            let mut planes = [scratch_any(plane_len), scratch_any(plane_len)];
            let mut pending: Vec<Vec<f32>> = (0..if in_place { 0 } else { ring }).map(|_| scratch_any(nb * nc)).collect();
            let ia_of: Vec<usize> = slices.iter().map(|s| s.0).collect();
            let mut t_of = vec![usize::MAX; na];
            for (t, &ia) in ia_of.iter().enumerate() {
                t_of[ia] = t;
            }
            // The cells of row `ic` of step `t`'s slice in this pyramid and asked for: |db| <=
            // delta (an interval), the pyramid's own among ties, none if |dc| > delta.
            let pyramid_row = |t: usize, ic: usize| -> Option<(usize, usize)> {
                let (ia, delta) = slices[t];
                let dc = ic as f64 + 0.5 - e[c];
                if dc.abs() > delta {
                    return None;
                }
                let (lo, hi) = wanted(ia, ic);
                let mine = |ib: usize| {
                    let mut d = [0.0; 3];
                    d[a] = if positive { delta } else { -delta };
                    d[b] = ib as f64 + 0.5 - e[b];
                    d[c] = dc;
                    d[b].abs() <= delta && pyramid_of(d) == Some((a, positive))
                };
                // The cells with |db| <= delta, from their closed form (within a cell of it
                // when rounded), then walked to the exact ends of the pyramid's own.
                let (lo0, hi0) = (lo, hi);
                let walked = || -> Option<(usize, usize)> {
                    if lo0 >= hi0 {
                        return None;
                    }
                    let at = |x: f64| (x.max(lo0 as f64) as usize).min(hi0);
                    let mut lo = at((e[b] - delta - 0.5).ceil() - 2.0);
                    while lo > lo0 && mine(lo - 1) {
                        lo -= 1;
                    }
                    while lo < hi0 && !mine(lo) {
                        lo += 1;
                    }
                    if lo == hi0 {
                        return None;
                    }
                    let mut hi = at((e[b] + delta - 0.5).floor() + 3.0).max(lo + 1);
                    while hi > lo + 1 && !mine(hi - 1) {
                        hi -= 1;
                    }
                    while hi < hi0 && mine(hi) {
                        hi += 1;
                    }
                    Some((lo, hi))
                };
                let row = walked();
                if cfg!(test) {
                    // The twin: a walk over the whole row.
                    let twin = (lo0..hi0).find(|&ib| mine(ib)).map(|l| (l, (l..hi0).rev().find(|&ib| mine(ib)).unwrap() + 1));
                    assert_eq!(row, twin, "pyramid row {ic} of step {t}");
                }
                row
            };
            // What a step needs besides the planes: its near field's taps per slice in front
            // (column taps, row taps), the fan's taps for the far field of slice t + near_max,
            // the cells' squared step lengths along b, and the rays that cross the slice with
            // their column taps.
            struct FanStep {
                t: usize,
                ia: usize,
                // The slice whose cells the step finishes (t, or t + near_max when its cells
                // are finished as soon as their far field is known), with its near field's
                // taps and step lengths (none past the last slice).
                u: usize,
                nears: Vec<(ColumnTaps, Vec<PadTap>)>,
                far: Option<(Vec<PadTap>, Vec<PadTap>)>,
                step_b: Vec<f32>,
                // The squared step lengths along b of the slice whose far field the step gives
                // (t + near_max), when that is not u.
                far_step_b: Option<Vec<f32>>,
                jb: std::ops::Range<usize>,
                jc: std::ops::Range<usize>,
                ray_taps: Vec<PadTap>,
                inv: f64,
            }
            // The squared step lengths along b of slice u's cells.
            let step_b_of = |u: usize| -> Vec<f32> {
                let delta = slices[u].1;
                (0..nb).map(|ib| ((ib as f64 + 0.5 - e[b]) / delta * spacing[b]).powi(2) as f32).collect()
            };
            // The near field's taps of slice u's cells and their squared step lengths along b.
            let cells_of = |u: usize| -> (Vec<(ColumnTaps, Vec<PadTap>)>, Vec<f32>) {
                if u >= slices.len() {
                    return (Vec::new(), Vec::new());
                }
                let delta = slices[u].1;
                // A cell's crossing of another plane moves along b with ib only and along c
                // with ic only, so the taps are per column and per row.
                let ratio = |j: usize| slices[u - j].1 / delta;
                let nears = (1..=u.min(near_max))
                    .map(|j| {
                        let r = ratio(j);
                        let tb = ColumnTaps::new((0..nb).map(|ib| PadTap::at(e[b] + (ib as f64 + 0.5 - e[b]) * r, nb)).collect(), nb);
                        let tc = (0..nc).map(|ic| PadTap::at(e[c] + (ic as f64 + 0.5 - e[c]) * r, nc)).collect();
                        (tb, tc)
                    })
                    .collect();
                (nears, step_b_of(u))
            };
            // The rest of a cell's step length, squared: along c and a.
            let dc2_of = |u: usize, ic: usize| {
                let dc = ic as f64 + 0.5 - e[c];
                ((dc / slices[u].1 * spacing[c]).powi(2) + spacing[a].powi(2)) as f32
            };
            let step_of = |t: usize, u: usize| -> FanStep {
                let (ia, delta) = slices[t];
                let k = far / delta;
                let (nears, step_b) = cells_of(u);
                let tn = t + near_max;
                let far = (tn < slices.len()).then(|| {
                    let kn = far / slices[tn].1;
                    let tb: Vec<PadTap> = (0..nb).map(|ib| PadTap::at(e[b] - ub + (ib as f64 + 0.5 - e[b]) * kn, rb)).collect();
                    let tc: Vec<PadTap> = (0..nc).map(|ic| PadTap::at(e[c] - uc + (ic as f64 + 0.5 - e[c]) * kn, rc)).collect();
                    (tb, tc)
                });
                let inv = 1.0 / k;
                let ray_range = |n: usize, ec: f64, u0: f64, count: usize| {
                    // Ray j sits at u = u0 + j + 0.5; its crossing x = ec + (u - ec) / k must
                    // lie in [-0.5, n + 0.5].
                    let lo = ((ec + (-0.5 - ec) * k - u0 - 0.5).floor().max(0.0)) as usize;
                    let hi = ((ec + (n as f64 + 0.5 - ec) * k - u0 - 0.5).ceil().max(0.0) as usize + 1).min(count);
                    lo.min(hi)..hi
                };
                let (jb, jc) = (ray_range(nb, e[b], ub, rb), ray_range(nc, e[c], uc, rc));
                let ray_taps = jb.clone().map(|j| PadTap::at(e[b] + (ub + j as f64 + 0.5 - e[b]) * inv, nb)).collect();
                let far_step_b = (tn < slices.len() && tn != u).then(|| step_b_of(tn));
                FanStep { t, ia, u, nears, far, step_b, far_step_b, jb, jc, ray_taps, inv }
            };
            if in_place {
                // Slices whose rows are contiguous in `sigma` (a is not x), read where they are
                // (a tap reads only columns within one of a row's material, where a gathered
                // copy would hold the same values), and a cell is finished in the step that
                // gives its far field: its near field needs only the planes in front. So the
                // steps run a group at a time, each band of rays through the group's steps, at
                // each finishing the cells of slice t + near_max whose first far tap row is the
                // band's (straight into the grid), then gathering slice t; the first near_max
                // slices have no far field.
                let plane_at = |u: usize, y: usize| -> Option<(&[f32], u32, u32)> {
                    let ia = ia_of[u];
                    let (l, h) = span_of(ia, y);
                    let at = if a == 1 { dims[0] * (ia + dims[1] * y) } else { dims[0] * (y + dims[1] * ia) };
                    (l < h).then(|| (&sigma[at..][..nb], l, h))
                };
                for u in 0..near_max.min(slices.len()) {
                    let (nears, step_b) = cells_of(u);
                    ax.slice_rows(&mut out, &[ia_of[u]]).pop().expect("one slice").into_par_iter().enumerate().with_min_len(8).for_each(|(ic, row)| {
                        if let Some((lo, hi)) = pyramid_row(u, ic) {
                            row[lo..hi].fill(0.0);
                            fan_near_and_scale(row, lo, hi, ic, &nears, &step_b, dc2_of(u, ic), |j, y| plane_at(u - j - 1, y));
                        }
                    });
                }
                let steps_needed = slices.len().saturating_sub(near_max);
                // A group's steps (their taps: a tenth of the work, in small tasks) are built
                // while the group before runs, filling the gaps its uneven bands leave.
                let build = |g0: usize| -> Vec<FanStep> { (g0..steps_needed.min(g0 + group)).into_par_iter().map(|t| step_of(t, t + near_max)).collect() };
                let mut next = build(0);
                for g0 in (0..steps_needed).step_by(group) {
                    let steps = std::mem::take(&mut next);
                    let (built, ()) = rayon::join(|| build(g0 + group), || {
                        let us: Vec<usize> = steps.iter().map(|st| ia_of[st.u]).collect();
                        let bands = rc.div_ceil(BAND);
                        let mut per_band: Vec<Vec<(usize, Vec<&mut [f32]>)>> = (0..bands).map(|_| Vec::with_capacity(steps.len())).collect();
                        for (st, rows) in steps.iter().zip(ax.slice_rows(&mut out, &us)) {
                            let (_, tc) = st.far.as_ref().expect("a finishing step has a far field");
                            let mut rows = rows.into_iter();
                            let mut from = 0;
                            for (p, to) in per_band.iter_mut().zip(band_ends(tc, bands)) {
                                p.push((from, rows.by_ref().take(to - from).collect()));
                                from = to;
                            }
                        }
                        let ghosts = band_ghosts(&rays, rb, rc);
                        rays.par_chunks_mut(BAND * rb).zip(per_band).zip(ghosts).enumerate().for_each_init(Vec::new, |scratch, (m, ((band, mut pieces), mut ghost))| {
                            let r0 = m * BAND;
                            for (st, (ic0, rows)) in steps.iter().zip(pieces.iter_mut()) {
                                let (tb, tc) = st.far.as_ref().expect("a finishing step has a far field");
                                let row_at = |y: usize| band_row(band, &ghost, r0, rb, y);
                                for (i, row) in rows.iter_mut().enumerate() {
                                    let ic = *ic0 + i;
                                    if let Some((lo, hi)) = pyramid_row(st.u, ic) {
                                        let (t, dc2) = (tc[ic], dc2_of(st.u, ic));
                                        far_row_fan(row, lo, hi, [row_at(t.i0 as usize), row_at(t.i1 as usize)], [t.i0 as usize, t.i1 as usize], [t.w0, t.w1], tb, &st.step_b, dc2, ray_steps, scratch);
                                        fan_near_and_scale(row, lo, hi, ic, &st.nears, &st.step_b, dc2, |j, y| plane_at(st.u - j - 1, y));
                                    }
                                }
                                // The rays need slice t only for the far fields of later slices.
                                if st.u + 1 < slices.len() {
                                    let gather = |row: &mut [f32], j: usize| {
                                        if st.jc.contains(&j) {
                                            let ty = PadTap::at(e[c] + (uc + j as f64 + 0.5 - e[c]) * st.inv, nc);
                                            fan_gather(&mut row[st.jb.clone()], ty, &st.ray_taps, |y| plane_at(st.t, y));
                                        }
                                    };
                                    for (j, row) in band.chunks_mut(rb).enumerate() {
                                        gather(row, r0 + j);
                                    }
                                    if let Some(g) = &mut ghost {
                                        gather(g, r0 + BAND);
                                    }
                                }
                            }
                        });
                    });
                    next = built;
                }
            }
            for (bi, ias) in ia_of.chunks(BATCH).enumerate().filter(|_| !in_place) {
                let (prev, cur) = if bi % 2 == 0 { let (x, y) = planes.split_at_mut(1); (&y[0], &mut x[0]) } else { let (x, y) = planes.split_at_mut(1); (&x[0], &mut y[0]) };
                let t0 = bi * BATCH;
                // Only the columns of each row that taps can read: its material and one column
                // either side (a tap's two samples straddle the span's ends; rows without
                // material are never read).
                ax.gather_cols(sigma, ias, 1.0, cur, &|ia, ic| {
                    let (l, h) = span_of(ia, ic);
                    if l < h {
                        ((l as usize).saturating_sub(1), (h as usize + 1).min(nb))
                    } else {
                        (0, 0)
                    }
                });
                if eye_in_span && t0 == 0 {
                    let weight = (slices[0].1 + 0.5) as f32;
                    for ic in 0..nc {
                        cur[ic * BATCH * nb..][..nb].iter_mut().for_each(|v| *v *= weight);
                    }
                }
                let cur: &[f32] = cur;
                // Row `y` of slice t's plane with its material, if it has some.
                let plane_at = |t: usize, y: usize| -> Option<(&[f32], u32, u32)> {
                    let (l, h) = span_of(ia_of[t], y);
                    let (buf, k): (&[f32], usize) = if t >= t0 { (cur, t - t0) } else { (prev.as_slice(), t + BATCH - t0) };
                    (l < h).then(|| (&buf[(y * BATCH + k) * nb..][..nb], l, h))
                };
                let gather_ray = |row: &mut [f32], j: usize, st: &FanStep| {
                    if st.jc.contains(&j) {
                        let ty = PadTap::at(e[c] + (uc + j as f64 + 0.5 - e[c]) * st.inv, nc);
                        fan_gather(&mut row[st.jb.clone()], ty, &st.ray_taps, |y| plane_at(st.t, y));
                    }
                };
                for g0 in (0..ias.len()).step_by(group) {
                    let steps: Vec<FanStep> = (t0 + g0..t0 + ias.len().min(g0 + group)).into_par_iter().map(|t| step_of(t, t)).collect();
                    // The rays, a band of rows at a time through all the group's steps: at
                    // each, first the far field of slice t + near_max from the rays as they
                    // are (the rows whose first tap row is the band's; the second may be the
                    // row after the band, which the band carries along as its own copy), then
                    // every ray gathers slice t where it crosses it.
                    let bands = rc.div_ceil(BAND);
                    let mut slots: Vec<Option<&mut Vec<f32>>> = pending.iter_mut().map(Some).collect();
                    let mut per_band: Vec<Vec<Option<(usize, &mut [f32])>>> = (0..bands).map(|_| Vec::with_capacity(steps.len())).collect();
                    for st in &steps {
                        let Some((_, tc)) = &st.far else {
                            per_band.iter_mut().for_each(|p| p.push(None));
                            continue;
                        };
                        let slot = slots[(st.t + near_max) % ring].take().expect("a group's far fields go to distinct slots");
                        let mut rest: &mut [f32] = &mut slot[..nb * nc];
                        let mut from = 0;
                        for (p, to) in per_band.iter_mut().zip(band_ends(tc, bands)) {
                            let (piece, r) = std::mem::take(&mut rest).split_at_mut((to - from) * nb);
                            rest = r;
                            p.push(Some((from, piece)));
                            from = to;
                        }
                    }
                    let ghosts = band_ghosts(&rays, rb, rc);
                    rays.par_chunks_mut(BAND * rb).zip(per_band).zip(ghosts).enumerate().for_each_init(Vec::new, |scratch, (m, ((band, mut pieces), mut ghost))| {
                        let r0 = m * BAND;
                        for (st, piece) in steps.iter().zip(pieces.iter_mut()) {
                            if let (Some((tb, tc)), Some((ic0, piece))) = (&st.far, piece) {
                                let row_at = |y: usize| band_row(band, &ghost, r0, rb, y);
                                let tn = st.t + near_max;
                                let step_b = st.far_step_b.as_deref().expect("a step with a far field has its slice's step lengths");
                                for (i, far_row) in piece.chunks_mut(nb).enumerate() {
                                    let ic = *ic0 + i;
                                    if let Some((lo, hi)) = pyramid_row(tn, ic) {
                                        let t = tc[ic];
                                        far_row_fan(far_row, lo, hi, [row_at(t.i0 as usize), row_at(t.i1 as usize)], [t.i0 as usize, t.i1 as usize], [t.w0, t.w1], tb, step_b, dc2_of(tn, ic), ray_steps, scratch);
                                    }
                                }
                            }
                            for (j, row) in band.chunks_mut(rb).enumerate() {
                                gather_ray(row, r0 + j, st);
                            }
                            if let Some(g) = &mut ghost {
                                gather_ray(g, r0 + BAND, st);
                            }
                        }
                    });
                    // The cells of each row through the group's slices: far field from its
                    // slot, near field from the planes in front, times the step length; the
                    // pyramid's cells of the row, zeros included (see `clean`), go straight
                    // into the grid.
                    let pending: &[Vec<f32>] = &pending;
                    let group_ias: Vec<usize> = steps.iter().map(|st| st.ia).collect();
                    ax.out_rows(&mut out, &group_ias).into_par_iter().enumerate().with_min_len(2).for_each_init(|| vec![0f32; nb], |row, (ic, mut target)| {
                        for (k, st) in steps.iter().enumerate() {
                            let t = st.t;
                            // Each row is written and read only over its pyramid's cells.
                            let Some((lo, hi)) = pyramid_row(t, ic) else { continue };
                            if t >= near_max {
                                row[lo..hi].copy_from_slice(&pending[t % ring][ic * nb + lo..ic * nb + hi]);
                            } else {
                                row[lo..hi].fill(0.0);
                            }
                            fan_near_and_scale(row, lo, hi, ic, &st.nears, &st.step_b, dc2_of(t, ic), |j, y| plane_at(t - j - 1, y));
                            target.put(&ax, k, st.ia, lo, hi, row);
                        }
                    });
                }
            }
            let [p0, p1] = planes;
            recycle(pending.into_iter().chain([rays, p0, p1]));
        }
    }
    // The eye's own cell, when the eye is at its centre, is in no pyramid (its offset is zero
    // on every axis).
    let centre = |k: usize| {
        let i = (e[k] - 0.5).round();
        (i >= 0.0 && i < dims[k] as f64 && i + 0.5 - e[k] == 0.0).then_some(i as usize)
    };
    if let (Some(x), Some(y), Some(z)) = (centre(0), centre(1), centre(2)) {
        out[x + dims[0] * (y + dims[1] * z)] = 0.0;
    }
    TauField { dims, data: out }
}

/// Optical depth from every cell of `sigma` to the point `eye`: [`sweep_toward_point_cells`]
/// for all cells.
pub fn sweep_toward_point(sigma: &[f32], dims: [usize; 3], spacing: [f64; 3], eye: DVec3) -> TauField {
    sweep_toward_point_cells(sigma, dims, spacing, eye, Cells::All)
}

with_avx2! {
    /// `out[i] = sigma[i] * e^-tau[i]` (a vector loop; wider where the CPU has AVX2).
    fn weighted_transmittance(out: &mut [f32], sigma: &[f32], tau: &[f32]) {
        for ((o, &s), &t) in out.iter_mut().zip(sigma).zip(tau) {
            *o = s * exp_nonpositive(-t);
        }
    }
}

with_avx2! {
    /// `d[i] = -ln(t[i] / w[i])` ([`depth_of`]), 0 where `w[i]` is 0: the depths of a coarse
    /// level's sums.
    fn depths_of_sums(d: &mut [f32], t: &[f32], w: &[f32]) {
        for ((d, &t), &w) in d.iter_mut().zip(t).zip(w) {
            *d = depth_of(if w > 0.0 { t / w } else { 1.0 });
        }
    }
}

/// Coarser levels of a field for the blocks of coarser octree levels: a block of level `L`
/// takes the extinction-weighted mean *transmittance* of the cells it covers (its emitters are
/// where its material is, and the mean of `exp(-tau)`, not of `tau`, is what keeps the light
/// of a block whose front hides its back), as the energy-preserving filter does for stored
/// attenuation. Level `k` of the result has cells `2^(k + 1)` of the field's wide. Cells with
/// no material get 0: no block reads them (a block with light has material, and blocks of a
/// coarser level read their own cell's centre), so only cells with material cost an
/// exponential. Stops at a single cell, or after `max_levels` levels.
/// `spans` are `sigma`'s (the first halving reads only its rows' material); the levels'
/// buffers come from the sweeps' pool ([`recycle_field`] hands them back).
pub fn coarsen(field: &TauField, sigma: &[f32], max_levels: usize, spans: &GridSpans) -> Vec<TauField> {
    // Per cell of the level being built: the sum of weight * transmittance, then (in the
    // second half of the same buffer) the sum of weight; each level from the one below, planes
    // of the new level in parallel, children added in storage order. `add(row, lo, hi, t, w,
    // tmp)` adds columns `lo..hi` of the row starting at cell `row` to the new level's rows
    // `t` and `w` (`tmp` is the thread's scratch); `cols(y, z)` gives the columns of row (y, z)
    // that may have material (rows of empty space are skipped whole).
    type Add<'a> = dyn Fn(usize, usize, usize, &mut [f32], &mut [f32], &mut Vec<f32>) + Sync + 'a;
    fn halve(dims: [usize; 3], add: &Add<'_>, cols: impl Fn(usize, usize) -> (usize, usize) + Sync) -> ([usize; 3], Vec<f32>) {
        let nd = dims.map(|n| n.div_ceil(2));
        let cells = nd[0] * nd[1] * nd[2];
        let mut next = scratch(2 * cells);
        let (t, w) = next.split_at_mut(cells);
        let plane = nd[0] * nd[1];
        t.par_chunks_mut(plane).zip(w.par_chunks_mut(plane)).enumerate().for_each_init(Vec::new, |tmp, (z2, (pt, pw))| {
            for z in 2 * z2..(2 * z2 + 2).min(dims[2]) {
                for y in 0..dims[1] {
                    let (lo, hi) = cols(y, z);
                    if lo < hi {
                        let at = nd[0] * (y / 2);
                        add(dims[0] * (y + dims[1] * z), lo, hi, &mut pt[at..at + nd[0]], &mut pw[at..at + nd[0]], tmp);
                    }
                }
            }
        });
        (nd, next)
    }
    // A level's depths: -ln(sum w T / sum w), 0 without material; a vector loop.
    let finish = |dims: [usize; 3], acc: &[f32]| {
        let cells = dims[0] * dims[1] * dims[2];
        // (Every cell is written: no need to zero the buffer first.)
        let mut data = scratch_any(cells);
        let (t, w) = acc.split_at(cells);
        data.par_chunks_mut(1 << 14).zip(t.par_chunks(1 << 14)).zip(w.par_chunks(1 << 14)).for_each(|((d, t), w)| depths_of_sums(d, t, w));
        TauField { dims, data }
    };
    let mut levels = Vec::new();
    if field.dims.iter().all(|&n| n <= 1) || max_levels == 0 {
        return levels;
    }
    let z_spans = spans.along(&SliceAxes::new(2, field.dims), sigma);
    // The first level from the cells' extinction and transmittance (a vector loop for the
    // exponentials, then added in pairs; cells without material add zeros).
    let first = |row: usize, lo: usize, hi: usize, ot: &mut [f32], ow: &mut [f32], tmp: &mut Vec<f32>| {
        let (sg, tau) = (&sigma[row + lo..row + hi], &field.data[row + lo..row + hi]);
        tmp.clear();
        tmp.resize(hi - lo, 0.0);
        weighted_transmittance(tmp, sg, tau);
        for ((x, &t), &w) in (lo..hi).zip(tmp.iter()).zip(sg) {
            ot[x / 2] += t;
            ow[x / 2] += w;
        }
    };
    let (mut dims, mut acc) = halve(field.dims, &first, |y, z| {
        let (lo, hi) = z_spans.of(z, y);
        (lo as usize, hi.max(lo) as usize)
    });
    levels.push(finish(dims, &acc));
    while dims.iter().any(|&n| n > 1) && levels.len() < max_levels {
        let below = acc;
        let (n, d) = (dims[0], dims);
        let (bt, bw) = below.split_at(d[0] * d[1] * d[2]);
        let add = |row: usize, lo: usize, hi: usize, ot: &mut [f32], ow: &mut [f32], _: &mut Vec<f32>| {
            for ((x, &t), &w) in (lo..hi).zip(&bt[row + lo..row + hi]).zip(&bw[row + lo..row + hi]) {
                ot[x / 2] += t;
                ow[x / 2] += w;
            }
        };
        (dims, acc) = halve(dims, &add, |y, z| {
            let row = n * (y + d[1] * z);
            if bw[row..row + n].iter().all(|&w| w <= 0.0) {
                (0, 0)
            } else {
                (0, n)
            }
        });
        recycle([below]);
        levels.push(finish(dims, &acc));
    }
    recycle([acc]);
    levels
}

/// Hands a field's buffer back to the sweeps' pool (for a coarser level's, every frame).
pub fn recycle_field(field: TauField) {
    recycle([field.data]);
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
    // At a cell centre (every block of the field's own level) the value itself, without the
    // floors (library calls on the baseline target) and the seven other reads.
    let (gx, gy, gz) = (p.x - 0.5, p.y - 0.5, p.z - 0.5);
    let (ix, iy, iz) = (gx as i64, gy as i64, gz as i64);
    if ix as f64 == gx && iy as f64 == gy && iz as f64 == gz && gx >= 0.0 && gy >= 0.0 && gz >= 0.0 && (ix as usize) < dims[0] && (iy as usize) < dims[1] && (iz as usize) < dims[2] {
        return data[ix as usize + dims[0] * (iy as usize + dims[1] * iz as usize)] as f64;
    }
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

#[cfg(test)]
mod tests {
    use super::*;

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

    /// The brute-force twin of [`sweep_toward_point_cells`] (its first form: `f64`, cell by cell).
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
    pub fn twin_toward_point(sigma: &[f32], dims: [usize; 3], spacing: [f64; 3], eye: DVec3) -> TauField {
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

    /// The brute-force twin of [`sweep_true_direction_cells`] (the form it was first written in,
    /// `f64`, a plane at a time, every cell): optical depth along `toward` for every
    /// cell of `sigma` (x fastest; per world length), cells of size `spacing`.
    pub fn twin_true_direction(sigma: &[f32], dims: [usize; 3], spacing: [f64; 3], toward: DVec3) -> TauField {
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


    use crate::model::attenuation::tau_direct;
    use crate::model::directions::{vector, COUNT, DIRECTIONS};
    use crate::model::volume::VolumeInfo;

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
                let all = sweep_true_direction_cells(&sigma, dims, [1.0; 3], dir, Cells::All);
                let sparse = sweep_true_direction_cells(&sigma, dims, [1.0; 3], dir, Cells::NearMaterial);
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
            let all = sweep_true_direction_cells(&sigma, dims, spacing, dir, Cells::All);
            let sparse = sweep_true_direction_cells(&sigma, dims, spacing, dir, Cells::NearMaterial);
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
            let all = sweep_toward_point_cells(&sigma, dims, spacing, eye, Cells::All);
            let sparse = sweep_toward_point_cells(&sigma, dims, spacing, eye, Cells::NearMaterial);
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
                let one = sweep_true_direction_ring(&sigma, dims, spacing, toward, cells, Vec::new(), false, &GridSpans::default(), 1);
                let batch = sweep_true_direction_ring(&sigma, dims, spacing, toward, cells, Vec::new(), false, &GridSpans::default(), usize::MAX);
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
                let one = sweep_toward_point_ring(&sigma, dims, spacing, eye, cells, Vec::new(), false, &GridSpans::default(), 1);
                let batch = sweep_toward_point_ring(&sigma, dims, spacing, eye, cells, Vec::new(), false, &GridSpans::default(), usize::MAX);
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
                let fresh = sweep_toward_point_cells(&sigma, dims, spacing, eye, cells);
                let reused = sweep_toward_point_into(&sigma, dims, spacing, eye, cells, buf, i > 0, &spans);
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
            let f = if point { sweep_toward_point(&sigma, dims, [1.0; 3], eye) } else { sweep_true_direction(&sigma, dims, [1.0; 3], toward) };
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
            let _ = sweep_true_direction(&sigma, dims, [1.0; 3], d.normalize());
            eprintln!("ortho {name} {:.3}", t.elapsed().as_secs_f64());
            let t = std::time::Instant::now();
            let _ = sweep_true_direction_cells(&sigma, dims, [1.0; 3], d.normalize(), Cells::NearMaterial);
            eprintln!("ortho {name} near material {:.3}", t.elapsed().as_secs_f64());
        }
        let t = std::time::Instant::now();
        let _ = sweep_toward_point(&sigma, dims, [1.0; 3], DVec3::new(444.0, 342.0, 889.0));
        eprintln!("persp {:.3}", t.elapsed().as_secs_f64());
    }
}
