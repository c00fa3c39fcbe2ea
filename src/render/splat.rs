//! The splat kernel and the fixed-point film. Pure: no I/O, no threads.
//!
//! A splat is a 2-D Gaussian footprint, the projection of a voxel's 3-D Gaussian, evaluated at
//! pixel centres and normalised so that its weights sum exactly to one: the energy a splat
//! deposits is then exactly what it was given, wherever its centre falls within a pixel and
//! however small it is. The film sums contributions as integers (DESIGN 2): integer addition is
//! associative, so the image is bit-identical for any voxel order and thread count.

use glam::{DMat3, DVec3};

/// Fixed-point scale: one unit of intensity is 2^32 counts.
///
/// Overflow bound: contributions are non-negative, so a pixel's count is its true value times
/// 2^32 plus at most half a count of rounding per contribution. A u64 holds 1.8e19 counts, so a
/// pixel may reach an intensity of 2^31 (2.1e9) with 2^31 contributions before wrapping; an
/// emission-absorption pixel is at most `max colour * (1 + sum of light intensities)`, which is
/// of order 1. Wrapping addition keeps the sum associative even past that bound. A splat's
/// per-pixel contributions are rounded by `round_counts`, exact below 2^52 counts (an
/// intensity of 2^20 in one contribution).
pub const FIXED_SCALE: f64 = 4294967296.0;

/// Mahalanobis radius beyond which a footprint is cut off (3 standard deviations).
pub const CUTOFF: f64 = 3.0;

/// An RGB image accumulated in fixed point.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Film {
    pub width: usize,
    pub height: usize,
    /// 3 counts per pixel, row-major from the top-left.
    pub counts: Vec<u64>,
}

impl Film {
    pub fn new(width: usize, height: usize) -> Self {
        Film { width, height, counts: vec![0; width * height * 3] }
    }

    /// A zeroed film in the memory of `counts` (reused when large enough): `zeroed` says that
    /// they are all zero already, as [`Film::merge_clearing`] and [`Film::to_rgb_clearing`]
    /// leave them; other contents are cleared here, which costs a pass.
    pub(crate) fn reusing(width: usize, height: usize, mut counts: Vec<u64>, zeroed: bool) -> Self {
        let n = width * height * 3;
        if counts.capacity() < n {
            return Film::new(width, height);
        }
        counts.truncate(n);
        if zeroed {
            debug_assert!(counts.iter().all(|&c| c == 0), "a film said to be zeroed is not");
        } else {
            counts.fill(0);
        }
        counts.resize(n, 0);
        Film { width, height, counts }
    }

    /// Adds `value` (>= 0, per channel) to pixel `i`.
    #[inline]
    pub fn add(&mut self, i: usize, value: [f64; 3]) {
        let c = &mut self.counts[3 * i..3 * i + 3];
        for k in 0..3 {
            c[k] = c[k].wrapping_add(to_fixed(value[k]));
        }
    }

    /// Sums another film into this one.
    pub fn merge(&mut self, other: &Film) {
        debug_assert_eq!((self.width, self.height), (other.width, other.height));
        for (a, b) in self.counts.iter_mut().zip(&other.counts) {
            *a = a.wrapping_add(*b);
        }
    }

    /// [`Film::merge`], leaving `other` zeroed for reuse (in the same pass over it), on the
    /// threads of the pool: a frame's films are summed between its parallel stages, where a
    /// serial pass over a 512^2 film would leave the other cores idle.
    pub(crate) fn merge_clearing(&mut self, other: &mut Film) {
        use rayon::prelude::*;
        debug_assert_eq!((self.width, self.height), (other.width, other.height));
        self.counts.par_chunks_mut(PAR_CHUNK).zip(other.counts.par_chunks_mut(PAR_CHUNK)).for_each(|(a, b)| {
            for (a, b) in a.iter_mut().zip(b.iter_mut()) {
                *a = a.wrapping_add(std::mem::take(b));
            }
        });
    }

    /// Linear RGB floats (in parallel, as `merge_clearing`).
    pub fn to_rgb(&self) -> Vec<f32> {
        use rayon::prelude::*;
        self.counts.par_iter().with_min_len(PAR_CHUNK).map(|&c| to_float(c)).collect()
    }

    /// [`Film::to_rgb`], leaving the film zeroed (in the same pass) for the next frame to
    /// splat into without clearing it first.
    pub fn to_rgb_clearing(&mut self) -> Vec<f32> {
        let mut out = vec![0f32; self.counts.len()];
        self.convert_clearing(&mut out);
        out
    }

    /// [`Film::to_rgb_clearing`] into `out` (resized to the film's counts), whose memory an
    /// earlier frame's image may lend: a fresh image-sized buffer costs a page fault every 4 KiB.
    pub fn to_rgb_clearing_into(&mut self, out: &mut Vec<f32>) {
        // Every value is written below: only a buffer that grows is filled first.
        out.resize(self.counts.len(), 0.0);
        self.convert_clearing(out);
    }

    fn convert_clearing(&mut self, out: &mut [f32]) {
        use rayon::prelude::*;
        out.par_chunks_mut(PAR_CHUNK).zip(self.counts.par_chunks_mut(PAR_CHUNK)).for_each(|(o, c)| {
            for (o, c) in o.iter_mut().zip(c.iter_mut()) {
                *o = to_float(std::mem::take(c));
            }
        });
    }
}

/// A count as a linear intensity.
#[inline]
fn to_float(c: u64) -> f32 {
    (c as f64 / FIXED_SCALE) as f32
}

/// Counts per parallel task of the film-wide passes (the parallel split of an element-wise
/// pass changes no value).
const PAR_CHUNK: usize = 1 << 15;

#[inline]
pub(crate) fn to_fixed(v: f64) -> u64 {
    debug_assert!(v >= 0.0 || v.is_nan(), "negative contribution {v}");
    // Round half up (v >= 0), without the libm call of f64::round. Through i64: x86-64 has no
    // direct conversion to u64 (a branch and two conversions otherwise); every value below
    // the overflow bound above fits. `as` saturates and maps NaN to 0, and negative values
    // are held at 0; all are outside the model anyway.
    (v * FIXED_SCALE + 0.5).max(0.0) as i64 as u64
}

/// 2^52: adding it to a value in [0, 2^52) leaves the value rounded to an integer (half to
/// even) in the low mantissa bits.
pub(crate) const ROUNDING_BIAS: f64 = 4503599627370496.0;

/// `x` (counts, `0 <= x < 2^52`) rounded to the nearest integer, ties to even, by one addition
/// and one integer subtraction: no conversion instruction, no saturation test (three
/// compare-and-moves a value with `as`). Outside that range (an intensity above 2^20 in one
/// contribution, far past the model; or NaN) the result is meaningless but still the same
/// bits every time, so sums stay order-independent.
#[inline(always)]
pub(crate) fn round_counts(x: f64) -> u64 {
    (x + ROUNDING_BIAS).to_bits().wrapping_sub(ROUNDING_BIAS.to_bits())
}

/// `x.floor() as i64` without the library call the baseline x86-64 target makes for `floor`
/// (no rounding instruction before SSE4.1); the same value wherever `as i64` does not saturate.
#[inline]
pub(crate) fn floor_i64(x: f64) -> i64 {
    let t = x as i64;
    if (t as f64) > x {
        t - 1
    } else {
        t
    }
}

/// `x.ceil() as i64`, as [`floor_i64`].
#[inline]
pub(crate) fn ceil_i64(x: f64) -> i64 {
    let t = x as i64;
    if (t as f64) < x {
        t + 1
    } else {
        t
    }
}

/// What a footprint's weights need of its 2x2 covariance (pixels^2), computed once: under an
/// orthographic camera every block of a level has the same one.
#[derive(Clone, Copy, Debug)]
pub struct Shape {
    /// Covariance [xx, xy, yy].
    pub cov: [f64; 3],
    det: f64,
    /// The inverse covariance [xx, xy, yy].
    inv: [f64; 3],
    /// Half-extents of the cutoff box (pixels).
    ex: f64,
    ey: f64,
    /// exp(-inv xx), exp(-inv yy), exp(-inv xy): the weights' recurrences' constant factors.
    step: f64,
    col_step: f64,
    ratio_step: f64,
    /// Centres are held to `1 / 2^phase_bits` pixel ([`Shape::phases`]).
    phase_bits: u32,
}

impl Shape {
    pub fn of(cov: [f64; 3]) -> Shape {
        let [a, b, c] = cov;
        let det = a * c - b * b;
        let inv = [c / det, -b / det, a / det];
        let (ex, ey) = (CUTOFF * a.sqrt(), CUTOFF * c.sqrt());
        // The phases per pixel: PHASES while the table of a shape's phases stays within the
        // budget, then halved until it does. The box grows with the footprint's standard
        // deviations, so a centre's hold stays the same share of them: 1/128 pixel for a box
        // of 144 weights (a deviation of about 2 pixels), 1/64 for 576, and so on.
        // (Held within 2^40 columns: a degenerate shape's infinite extent must not overflow.)
        let side = |e: f64| (floor_i64(2.0 * e).clamp(0, 1 << 40) + 1) as f64;
        let most = side(ex) * side(ey);
        let mut phase_bits = PHASES.trailing_zeros();
        while phase_bits > 0 && (1u64 << (2 * phase_bits)) as f64 * most > TABLE_WEIGHTS as f64 {
            phase_bits -= 1;
        }
        Shape { cov, det, inv, ex, ey, step: (-inv[0]).exp(), col_step: (-inv[2]).exp(), ratio_step: (-inv[1]).exp(), phase_bits }
    }

    /// Positions a pixel its footprints' centres are held to: [`PHASES`] for a box of up to
    /// 144 weights (a standard deviation up to about 2 pixels), fewer for larger ones, so that
    /// [`PhaseWeights`] holds every phase of a shape within `TABLE_WEIGHTS`.
    #[inline]
    pub fn phases(&self) -> i64 {
        1 << self.phase_bits
    }
}

/// `2^k` for `|k| < 1023`, from its exponent's bits (no conversion, no division).
#[inline(always)]
fn exp2_exact(k: i64) -> f64 {
    f64::from_bits(((1023 + k) as u64) << 52)
}

/// The most weights a table of one shape's phases holds (4.7 MB in `f64`): `PHASES^2` boxes of
/// 144 weights. A shape whose box needs more at a single phase a pixel is computed each time.
pub(crate) const TABLE_WEIGHTS: usize = (PHASES * PHASES) as usize * 144;

/// Footprint centres are held to the nearest multiple of `1 / PHASES` pixel (at most 1/128
/// pixel away): the footprints of one shape then take `PHASES^2` sets of weights, which
/// [`PhaseWeights`] computes once each. The weights are still normalised to sum to one, so a
/// splat's energy is unchanged; only where it lands moves, by at most 1/128 pixel, which moves
/// PSNR by a few hundredths of a dB; 16 phases (1/32 pixel) cost visibly more, along regular
/// slices (BENCHMARKS.md's archive, "Footprint weights per phase"). Footprints larger than a
/// standard deviation of about 2 pixels take fewer
/// phases, in proportion ([`Shape::phases`]).
pub const PHASES: i64 = 64;

/// A projected footprint: centre in continuous pixel coordinates and its shape, with the pixel
/// rectangle of its cutoff box computed once (every use of a splat asks for it); built by
/// [`Footprint::at`] or [`Footprint::new`], read-only after.
#[derive(Clone, Copy, Debug)]
pub struct Footprint {
    pub cx: f64,
    pub cy: f64,
    pub shape: Shape,
    ext: (i64, i64, i64, i64),
    /// The centre's phase within its pixel, in `1 / shape.phases()` pixel (x, y).
    phase: (u8, u8),
}

impl Footprint {
    /// At `(cx, cy)` with covariance `cov` ([xx, xy, yy], pixels^2).
    pub fn new(cx: f64, cy: f64, cov: [f64; 3]) -> Footprint {
        Footprint::at(cx, cy, Shape::of(cov))
    }

    /// At `(cx, cy)`, held to the nearest multiple of `1 / shape.phases()` pixel ([`PHASES`],
    /// [`Shape::phases`]), with a shape computed before (shared by many footprints). The cutoff
    /// box is found from the centre's phase within its pixel alone, so that two footprints of
    /// one shape and phase have the same box relative to their pixels and the same weights,
    /// wherever they are ([`PhaseWeights`]).
    #[inline]
    pub fn at(cx: f64, cy: f64, shape: Shape) -> Footprint {
        // The usual phases (every box of up to 144 weights) with constants for the shifts and
        // scales; larger shapes with their own.
        if shape.phase_bits == PHASES.trailing_zeros() {
            Footprint::held(cx, cy, shape, PHASES.trailing_zeros())
        } else {
            Footprint::held(cx, cy, shape, shape.phase_bits)
        }
    }

    /// [`Footprint::at`] with `2^bits` phases a pixel.
    #[inline(always)]
    fn held(cx: f64, cy: f64, shape: Shape, bits: u32) -> Footprint {
        let (ex, ey) = (shape.ex, shape.ey);
        // p and its unit 1 / p are powers of two, built from their exponents' bits: multiplying
        // by the unit is dividing by p, exactly.
        let mask = (1i64 << bits) - 1;
        let (p, unit) = (exp2_exact(bits as i64), exp2_exact(-(bits as i64)));
        let (nx, ny) = (floor_i64(cx * p + 0.5), floor_i64(cy * p + 0.5));
        // Phases are a power of two: a shift floors, a mask is the remainder (both signs).
        let (bx, by) = (nx >> bits, ny >> bits);
        let phase = ((nx & mask) as u8, (ny & mask) as u8);
        let (fx, fy) = (phase.0 as f64 * unit, phase.1 as f64 * unit);
        // Pixel i has its centre at i + 0.5.
        let x0 = bx + ceil_i64(fx - ex - 0.5);
        let x1 = bx + floor_i64(fx + ex - 0.5) + 1;
        let y0 = by + ceil_i64(fy - ey - 0.5);
        let y1 = by + floor_i64(fy + ey - 0.5) + 1;
        Footprint { cx: nx as f64 * unit, cy: ny as f64 * unit, shape, ext: (x0, x1, y0, y1), phase }
    }

    /// Pixel rectangle `[x0, x1) x [y0, y1)` of centres within the cutoff (may lie partly
    /// outside the image).
    #[inline]
    pub(crate) fn extent(&self) -> (i64, i64, i64, i64) {
        self.ext
    }

    /// Whether any part of the footprint can touch a `width x height` image.
    #[inline]
    pub(crate) fn touches(&self, width: usize, height: usize) -> bool {
        let (x0, x1, y0, y1) = self.extent();
        (x1 > 0 && y1 > 0 && x0 < width as i64 && y0 < height as i64) || self.nearest_in(width, height).is_some()
    }

    fn nearest_in(&self, width: usize, height: usize) -> Option<usize> {
        let (x, y) = (floor_i64(self.cx), floor_i64(self.cy));
        if x >= 0 && y >= 0 && (x as usize) < width && (y as usize) < height {
            Some(x as usize + width * y as usize)
        } else {
            None
        }
    }
}

/// A footprint's weights as `weights` leaves them: over its cutoff box row by row, zero
/// outside the cutoff ellipse. Reused from splat to splat (no allocation once grown).
#[derive(Clone, Debug, Default)]
pub struct Scratch {
    weights: Vec<f64>,
}

/// Fills `s` with `fp`'s unnormalised weights over its whole cutoff box `extent()` (in and
/// out of the image), zero where the quadratic form exceeds `CUTOFF^2`, and returns their sum;
/// 0 when there is no stencil (degenerate, or no pixel centre within the cutoff).
///
/// Along a row the exponent is a quadratic in x, so each weight is the previous one times a
/// ratio that itself changes by the constant factor exp(-ia): two multiplications a pixel
/// instead of an exp; the quadratic form for the cutoff test follows by two additions. The
/// rows' first weights and ratios follow the same recurrences down the columns (three exps a
/// restart, not two a row); rows restart from an exact exp every ROW_RESTART rows, so the
/// relative error stays near 1e-13 (after k rows the row's first weight carries about k^2/2
/// roundings: 128 for k = 16). Footprints of up to 16 rows, the usual ones, take three exps.
#[inline]
fn weights(fp: &Footprint, s: &mut Scratch) -> f64 {
    let sh = &fp.shape;
    let (x0, x1, y0, y1) = fp.extent();
    if !(sh.det > 0.0 && x0 < x1 && y0 < y1) {
        return 0.0;
    }
    let cols = (x1 - x0) as usize;
    let n = cols * (y1 - y0) as usize;
    // Every weight of the box is written below: grow without clearing.
    if s.weights.len() < n {
        s.weights.resize(n, 0.0);
    }
    let [ia, ib, ic] = sh.inv;
    let cut2 = CUTOFF * CUTOFF;
    const ROW_RESTART: i64 = 16;
    let step = sh.step;
    let dx0 = x0 as f64 + 0.5 - fp.cx;
    // Per row: w0(y + 1) / w0(y) = exp(-0.5 * (2 ib dx0 + ic (2 dy + 1))), itself changing by
    // exp(-ic) a row; the row's ratio changes by exp(-ib) a row.
    let (col_step, ratio_step) = (sh.col_step, sh.ratio_step);
    let (mut w_row, mut w_row_ratio, mut ratio_row) = (0.0, 0.0, 0.0);
    let mut total = 0.0;
    for (row, y) in s.weights[..n].chunks_exact_mut(cols).zip(y0..y1) {
        let dy = y as f64 + 0.5 - fp.cy;
        let q0 = ia * dx0 * dx0 + 2.0 * ib * dx0 * dy + ic * dy * dy;
        if (y - y0) % ROW_RESTART == 0 {
            w_row = (-0.5 * q0).exp();
            w_row_ratio = (-0.5 * (2.0 * ib * dx0 + ic * (2.0 * dy + 1.0))).exp();
            // w(dx + 1) / w(dx) = exp(-0.5 * (ia * (2 dx + 1) + 2 ib dy)).
            ratio_row = (-0.5 * (ia * (2.0 * dx0 + 1.0) + 2.0 * ib * dy)).exp();
        }
        let (mut w, mut ratio) = (w_row, ratio_row);
        w_row *= w_row_ratio;
        w_row_ratio *= col_step;
        ratio_row *= ratio_step;
        // q(dx + 1) - q(dx) = ia (2 dx + 1) + 2 ib dy, itself growing by 2 ia a pixel.
        let (mut q, mut dq) = (q0, ia * (2.0 * dx0 + 1.0) + 2.0 * ib * dy);
        for out in row.iter_mut() {
            let wt = if q <= cut2 { w } else { 0.0 };
            total += wt;
            *out = wt;
            w *= ratio;
            ratio *= step;
            q += dq;
            dq += 2.0 * ia;
        }
    }
    total
}

/// Calls `f(pixel, weight)` for every in-image pixel of `fp`'s stencil, with weights
/// normalised to sum to one over the footprint's full stencil; the part falling outside the
/// image is lost, as it would be for rays. A footprint too small or degenerate for the pixel
/// grid gives all its weight to the pixel under its centre.
#[inline]
pub(crate) fn for_each_weight(fp: &Footprint, width: usize, height: usize, scratch: &mut Scratch, mut f: impl FnMut(usize, f64)) {
    let total = weights(fp, scratch);
    if total > 0.0 {
        let inv = 1.0 / total;
        let (x0, x1, y0, y1) = fp.extent();
        let cols = (x1 - x0) as usize;
        for y in y0.max(0)..y1.min(height as i64) {
            let row = &scratch.weights[(y - y0) as usize * cols..][..cols];
            for x in x0.max(0)..x1.min(width as i64) {
                let wt = row[(x - x0) as usize];
                if wt > 0.0 {
                    f(x as usize + width * y as usize, wt * inv);
                }
            }
        }
    } else if let Some(i) = fp.nearest_in(width, height) {
        f(i, 1.0);
    }
}

/// Adds `energy * area` (per channel) to `film`, spread over `fp`'s pixels by its normalised
/// weights: `for_each_weight` with the normalisation, the area and the fixed-point scale
/// folded into one factor a channel, so that a pixel costs a multiply-add and a conversion a
/// channel (a weight of zero adds zero counts).
#[inline]
pub fn splat_footprint(film: &mut Film, fp: &Footprint, area: f64, energy: [f64; 3], scratch: &mut Scratch) {
    let total = weights(fp, scratch);
    deposit(film, fp, &scratch.weights, total, area, energy);
}

/// [`splat_footprint`] with the weights of `fp`'s phase taken from `table` (computed there
/// the first time, by the same arithmetic: the same counts).
#[inline]
pub fn splat_footprint_cached(film: &mut Film, fp: &Footprint, area: f64, energy: [f64; 3], table: &mut PhaseWeights, scratch: &mut Scratch) {
    match table.get(fp, scratch) {
        Some((w, total)) => deposit(film, fp, w, total, area, energy),
        None => splat_footprint(film, fp, area, energy, scratch),
    }
}

/// [`splat_footprint`]'s deposit of `fp`'s box `weights` (row by row, summing to `total`).
#[inline]
fn deposit(film: &mut Film, fp: &Footprint, weights: &[f64], total: f64, area: f64, energy: [f64; 3]) {
    let (width, height) = (film.width, film.height);
    if total > 0.0 {
        let k = area / total * FIXED_SCALE;
        let e = [energy[0] * k, energy[1] * k, energy[2] * k];
        debug_assert!(e.iter().all(|&v| v >= 0.0 || v.is_nan()), "negative contribution {e:?}");
        let (x0, x1, y0, y1) = fp.extent();
        let cols = (x1 - x0) as usize;
        let (lo, hi) = (x0.max(0), x1.min(width as i64));
        if lo >= hi {
            return;
        }
        let (ya, yb) = (y0.max(0), y1.min(height as i64));
        if ya >= yb {
            return;
        }
        // The box's rows within the image, from the first weight of the first: `rows` rows of
        // `hi - lo` weights, `cols` apart, onto the film's rows from pixel (lo, ya).
        let rows = FootprintRows {
            weights: &weights[(ya - y0) as usize * cols + (lo - x0) as usize..],
            cols,
            len: (hi - lo) as usize,
            rows: (yb - ya) as usize,
            first: 3 * (width * ya as usize + lo as usize),
            stride: 3 * width,
        };
        accumulate(&mut film.counts, &rows, e);
    } else if let Some(i) = fp.nearest_in(width, height) {
        film.add(i, [energy[0] * area, energy[1] * area, energy[2] * area]);
    }
}

/// The weights of the footprints of one shape, per phase of their centres ([`PHASES`],
/// [`Shape::phases`]), computed when first asked for: footprints of one shape and phase have
/// the same box relative to their pixel and, computed by `weights`, the same weights (the
/// offsets of the box's pixels from the centre are exact, wherever the pixel). For the
/// orthographic fast path, where every block of a level shares a shape; a new shape clears it.
/// At most `TABLE_WEIGHTS` weights (4.7 MB) a table: the splat workers keep one a level.
#[derive(Clone, Debug, Default)]
pub struct PhaseWeights {
    /// The shape held (its covariance's bits).
    shape: Option<[u64; 3]>,
    /// Per phase (x + phases y): the box's weights and their sum.
    entries: Vec<Option<(Box<[f64]>, f64)>>,
}

impl PhaseWeights {
    /// `fp`'s weights and their sum, or None where its shape's phases would hold more than
    /// `TABLE_WEIGHTS` (a footprint too large even at one phase a pixel).
    #[inline]
    pub fn get(&mut self, fp: &Footprint, scratch: &mut Scratch) -> Option<(&[f64], f64)> {
        let (x0, x1, y0, y1) = fp.extent();
        let n = ((x1 - x0).max(0) * (y1 - y0).max(0)) as usize;
        if n > TABLE_WEIGHTS >> (2 * fp.shape.phase_bits) {
            return None;
        }
        let key = fp.shape.cov.map(f64::to_bits);
        let bits = fp.shape.phase_bits;
        if self.shape != Some(key) {
            self.shape = Some(key);
            self.entries.clear();
            self.entries.resize(1 << (2 * bits), None);
        }
        let (px, py) = fp.phase;
        let entry = self.entries[px as usize + ((py as usize) << bits)].get_or_insert_with(|| {
            let u = exp2_exact(-(bits as i64));
            let at = Footprint::at(px as f64 * u, py as f64 * u, fp.shape);
            debug_assert_eq!(at.phase, fp.phase);
            let total = weights(&at, scratch);
            (scratch.weights[..n].into(), total)
        });
        Some((&entry.0, entry.1))
    }
}

/// A footprint's weights within the image, as [`accumulate`] adds them: `rows` rows of `len`
/// weights, `cols` apart in `weights`, onto film rows `stride` counts apart from count `first`.
pub(crate) struct FootprintRows<'w> {
    pub(crate) weights: &'w [f64],
    pub(crate) cols: usize,
    pub(crate) len: usize,
    pub(crate) rows: usize,
    pub(crate) first: usize,
    pub(crate) stride: usize,
}

/// Adds `round_counts(w * e[c])` to channel `c` of each pixel of `rows`, `w` its weight: with
/// AVX2 where the processor has it, four pixels (twelve counts) an iteration, the same
/// operations in the same order (no fused multiply-add), so the same counts as
/// [`accumulate_scalar`], its twin in the tests.
#[inline]
fn accumulate(counts: &mut [u64], rows: &FootprintRows, e: [f64; 3]) {
    assert!(rows.rows > 0 && rows.weights.len() >= (rows.rows - 1) * rows.cols + rows.len);
    assert!(counts.len() >= rows.first + (rows.rows - 1) * rows.stride + 3 * rows.len);
    // Rows shorter than one vector stay in the inlined loop; from 4 pixels on the vector loop
    // is quicker (BENCHMARKS.md, criterion `footprint`).
    if rows.len >= AVX2_MIN_LEN && crate::simd::accumulate_avx2(counts, rows, e) {
        return;
    }
    accumulate_scalar(counts, rows, e)
}

/// Rows at least this long take the AVX2 loop (see [`accumulate`]).
const AVX2_MIN_LEN: usize = 4;

#[inline(always)]
fn accumulate_scalar(counts: &mut [u64], rows: &FootprintRows, e: [f64; 3]) {
    for r in 0..rows.rows {
        let row = &rows.weights[r * rows.cols..][..rows.len];
        let px = &mut counts[rows.first + r * rows.stride..][..3 * rows.len];
        for (c, &w) in px.chunks_exact_mut(3).zip(row) {
            c[0] = c[0].wrapping_add(round_counts(w * e[0]));
            c[1] = c[1].wrapping_add(round_counts(w * e[1]));
            c[2] = c[2].wrapping_add(round_counts(w * e[2]));
        }
    }
}

/// A voxel's kernel on the image: how much of each pixel's ray it covers.
#[derive(Clone, Copy, Debug)]
pub enum Kernel {
    /// The Jacobian-projected footprint (EWA), its weights normalised to sum to `area`, the
    /// voxel's cross-section in pixels^2: exact energy however small the splat.
    Screen { footprint: Footprint, area: f64 },
    /// Near the eye a projected Gaussian is a poor likeness (a voxel beside the eye would smear
    /// over the whole image); there each pixel takes the exact integral of the voxel's 3-D
    /// Gaussian along its own ray.
    Ray(RayKernel),
}

/// A 3-D Gaussian seen along the rays of a perspective camera.
#[derive(Clone, Copy, Debug)]
pub struct RayKernel {
    /// Centre relative to the eye (world).
    pub centre: DVec3,
    /// Inverse covariance (world^-2).
    pub inv_cov: DMat3,
    /// cross-section / ((2 pi)^(3/2) sqrt(det cov)): line integrals times this are coverage.
    pub norm: f64,
    /// Pixel rectangle `[x0, x1) x [y0, y1)` that can be touched, inside the image.
    pub rect: (usize, usize, usize, usize),
    /// Camera basis and focal length (pixels) to form each pixel's ray.
    pub basis: [DVec3; 3],
    pub focal: f64,
    pub size: (usize, usize),
}

/// Complementary error function (Abramowitz and Stegun 7.1.26, |error| < 1.5e-7).
#[inline]
pub(crate) fn erfc(x: f64) -> f64 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.3275911 * z);
    let poly = t * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429))));
    let r = poly * (-z * z).exp();
    if x >= 0.0 {
        r
    } else {
        2.0 - r
    }
}

impl RayKernel {
    #[inline]
    fn for_each(&self, mut f: impl FnMut(usize, f64)) {
        let (x0, x1, y0, y1) = self.rect;
        let [fwd, right, up] = self.basis;
        let (w, h) = self.size;
        let p = self.centre;
        let ip = self.inv_cov * p;
        let c0 = p.dot(ip);
        for y in y0..y1 {
            let dy = h as f64 * 0.5 - (y as f64 + 0.5);
            for x in x0..x1 {
                let dx = x as f64 + 0.5 - w as f64 * 0.5;
                let r = (fwd * self.focal + right * dx + up * dy).normalize();
                let a = r.dot(self.inv_cov * r);
                let b = r.dot(ip);
                let q = c0 - b * b / a;
                if q > CUTOFF * CUTOFF {
                    continue;
                }
                // Integral over t >= 0 of exp(-(a t^2 - 2 b t + c0) / 2): the ray starts at the eye.
                let line = (-0.5 * q).exp() * (std::f64::consts::TAU / a).sqrt() * 0.5 * erfc(-b / (2.0 * a).sqrt());
                f(x + w * y, self.norm * line);
            }
        }
    }
}

/// Calls `f(pixel, coverage)` for every pixel the kernel touches; coverage is the share of the
/// pixel's ray that passes through the voxel (a layer of voxels sums to about one).
#[inline]
pub(crate) fn for_each_coverage(kernel: &Kernel, width: usize, height: usize, scratch: &mut Scratch, mut f: impl FnMut(usize, f64)) {
    match kernel {
        Kernel::Screen { footprint, area } => for_each_weight(footprint, width, height, scratch, |i, w| f(i, area * w)),
        Kernel::Ray(k) => k.for_each(f),
    }
}

/// Adds `energy * coverage` (per channel) to `film` over `kernel`'s pixels.
#[inline]
pub fn splat(film: &mut Film, kernel: &Kernel, energy: [f64; 3], scratch: &mut Scratch) {
    match kernel {
        Kernel::Screen { footprint, area } => splat_footprint(film, footprint, *area, energy, scratch),
        Kernel::Ray(k) => k.for_each(|i, c| film.add(i, [energy[0] * c, energy[1] * c, energy[2] * c])),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn total(f: &Film) -> f64 {
        f.to_rgb().iter().step_by(3).map(|&v| v as f64).sum()
    }

    #[test]
    fn a_splat_deposits_exactly_its_energy() {
        let mut scratch = Scratch::default();
        for (cx, cy, s) in [(10.3, 11.7, 1.3), (10.5, 10.5, 0.05), (11.99, 12.01, 2.5)] {
            let mut f = Film::new(24, 24);
            let fp = Footprint::new(cx, cy, [s * s, 0.2 * s * s, s * s]);
            splat(&mut f, &Kernel::Screen { footprint: fp, area: 1.0 }, [0.75, 0.0, 0.0], &mut scratch);
            assert!((total(&f) - 0.75).abs() < 1e-8, "{cx} {cy} {s}: {}", total(&f));
        }
    }

    #[test]
    fn splats_of_a_pixel_aligned_layer_sum_to_one() {
        // Voxel centres on pixel centres: every pixel receives the whole normalised stencil.
        let mut f = Film::new(20, 20);
        let mut scratch = Scratch::default();
        for y in 0..20 {
            for x in 0..20 {
                let fp = Footprint::new(x as f64 + 0.5, y as f64 + 0.5, [0.36, 0.0, 0.36]);
                splat(&mut f, &Kernel::Screen { footprint: fp, area: 1.0 }, [1.0; 3], &mut scratch);
            }
        }
        let v = f.to_rgb()[3 * (10 + 20 * 10)];
        assert!((v - 1.0).abs() < 1e-7, "{v}");
    }

    #[test]
    fn recurrent_weights_match_a_direct_exp_per_pixel() {
        // Round, elongated and tilted footprints, small and large, at odd sub-pixel centres;
        // tall ones run through several row restarts (47 and 139 rows).
        let mut scratch = Scratch::default();
        for (k, cov) in [[0.3, 0.0, 0.3], [1.7, 0.4, 0.9], [6.0, -5.2, 5.0], [0.05, 0.0, 0.05], [12.0, 3.0, 2.0], [2.0, 1.9, 2.0], [1.0, 0.3, 60.0], [30.0, -20.0, 540.0]]
            .into_iter()
            .enumerate()
        {
            let fp = Footprint::new(20.37 + k as f64 * 0.11, 19.81 - k as f64 * 0.07, cov);
            let [a, b, c] = cov;
            let det = a * c - b * b;
            let (ia, ib, ic) = (c / det, -b / det, a / det);
            let (x0, x1, y0, y1) = fp.extent();
            let direct = |x: i64, y: i64| {
                let (dx, dy) = (x as f64 + 0.5 - fp.cx, y as f64 + 0.5 - fp.cy);
                let q = ia * dx * dx + 2.0 * ib * dx * dy + ic * dy * dy;
                if q <= CUTOFF * CUTOFF { (-0.5 * q).exp() } else { 0.0 }
            };
            let total: f64 = (y0..y1).flat_map(|y| (x0..x1).map(move |x| (x, y))).map(|(x, y)| direct(x, y)).sum();
            let mut got = std::collections::HashMap::new();
            for_each_weight(&fp, 256, 256, &mut scratch, |i, w| {
                got.insert(i, w);
            });
            for y in y0..y1 {
                for x in x0..x1 {
                    let want = direct(x, y) / total;
                    let g = if (0..256).contains(&x) && (0..256).contains(&y) { got.get(&(x as usize + 256 * y as usize)).copied().unwrap_or(0.0) } else { continue };
                    assert!((g - want).abs() <= 1e-12 * want.max(1e-300) + 1e-300, "{cov:?} at ({x}, {y}): {g} vs {want}");
                }
            }
        }
    }

    #[test]
    fn the_vector_accumulation_adds_the_scalar_counts() {
        // Rows of 1 to 11 pixels (tails of every length), weights at the edges of rounding,
        // counts near wrapping: the dispatched path (AVX2 for long rows where present) and the
        // AVX2 loop at every length against the scalar.
        let weights: Vec<f64> = (0..13 * 11).map(|i| [0.25, 1e-9, 0.0, 0.5, 0.99, 1.0, 0.123456789, 3.5e-3][i % 8] * (1.0 + i as f64 * 1e-3)).collect();
        for len in 1..=11 {
            for rows in [1, 2, 5] {
                let box_rows = FootprintRows { weights: &weights, cols: 13, len, rows, first: 3 * 2, stride: 3 * 17 };
                let e = [FIXED_SCALE * 0.7, FIXED_SCALE * 1e-6, FIXED_SCALE * 2.5];
                let start: Vec<u64> = (0..3 * 17 * 6).map(|i| if i % 5 == 0 { u64::MAX - i as u64 } else { i as u64 * 977 }).collect();
                let (mut fast, mut twin) = (start.clone(), start.clone());
                accumulate(&mut fast, &box_rows, e);
                accumulate_scalar(&mut twin, &box_rows, e);
                assert_eq!(fast, twin, "{len} pixels, {rows} rows");
                assert!(fast != start, "{len} pixels, {rows} rows: nothing added");
                // The vector loop itself at every length, short rows included.
                let mut vector = start.clone();
                if crate::simd::accumulate_avx2(&mut vector, &box_rows, e) {
                    assert_eq!(vector, twin, "AVX2, {len} pixels, {rows} rows");
                }
            }
        }
    }

    #[test]
    fn footprint_centres_are_held_to_phases_and_a_phase_fixes_the_box() {
        let shape = Shape::of([1.7, 0.4, 0.9]);
        let half = 0.5 / PHASES as f64;
        for k in 0..2000 {
            // Centres inside, beside and far outside the image, both signs, ties at half a phase.
            let (cx, cy) = ((k as f64 * 0.7371).sin() * 40.0 + 0.013 * k as f64, (k as f64 * 0.3119).cos() * 35.0 - 7.0);
            let fp = Footprint::at(cx, cy, shape);
            assert!((fp.cx - cx).abs() <= half && (fp.cy - cy).abs() <= half, "{cx} {cy} -> {} {}", fp.cx, fp.cy);
            assert_eq!((fp.cx * PHASES as f64).fract(), 0.0);
            // The same phase a whole number of pixels away: the same box, moved by as many.
            let (dx, dy) = ((k % 13) as i64 - 6, (k % 7) as i64 - 3);
            let moved = Footprint::at(fp.cx + dx as f64, fp.cy + dy as f64, shape);
            assert_eq!(moved.phase, fp.phase);
            let (a, b) = (fp.extent(), moved.extent());
            assert_eq!((b.0 - a.0, b.1 - a.1, b.2 - a.2, b.3 - a.3), (dx, dx, dy, dy));
        }
        let tie = Footprint::at(3.0 + half, 2.0 - half, shape);
        assert_eq!((tie.cx, tie.cy), (3.0 + 2.0 * half, 2.0));
        // Larger footprints take fewer phases, in proportion to their deviations, so that a
        // table of a shape's phases stays within TABLE_WEIGHTS; the phase still fixes the box.
        for (cov, want) in [([1.7, 0.4, 0.9], 64), ([3.0, 0.2, 2.5], 64), ([4.0, 0.0, 4.0], 32), ([9.0, 1.0, 8.0], 32), ([40.0, 3.0, 30.0], 16), ([400.0, 0.0, 300.0], 4)] {
            let shape = Shape::of(cov);
            assert_eq!(shape.phases(), want, "{cov:?}");
            let p = want as f64;
            for k in 0..500 {
                let (cx, cy) = ((k as f64 * 0.7371).sin() * 40.0, (k as f64 * 0.3119).cos() * 35.0 - 7.0);
                let fp = Footprint::at(cx, cy, shape);
                assert!((fp.cx - cx).abs() <= 0.5 / p && (fp.cy - cy).abs() <= 0.5 / p, "{cov:?}: {cx} {cy} -> {} {}", fp.cx, fp.cy);
                assert_eq!((fp.cx * p).fract(), 0.0);
                let (x0, x1, y0, y1) = fp.extent();
                assert!(((x1 - x0) * (y1 - y0)) as usize * want as usize * want as usize <= TABLE_WEIGHTS, "{cov:?}");
                let moved = Footprint::at(fp.cx - 3.0, fp.cy + 2.0, shape);
                let (a, b) = (fp.extent(), moved.extent());
                assert_eq!((moved.phase, b.0 - a.0, b.2 - a.2), (fp.phase, -3, 2));
            }
        }
    }

    #[test]
    fn phase_weights_add_the_counts_of_weights_computed_each_time() {
        // Shapes of the fast path's sizes (512^2 and 1024^2 kernels, tilted), coarser levels'
        // (fewer phases), one too large for the table even at one phase a pixel (computed each
        // time), shapes changing under one table, centres on and off the image: the same
        // counts, pixel for pixel.
        let shapes = [[0.6, 0.1, 0.5], [2.3, -0.7, 1.9], [0.35, 0.0, 0.35], [40.0, 3.0, 30.0], [9.0, 1.0, 8.0], [24000.0, 0.0, 21000.0], [2.3, -0.7, 1.9]];
        let (mut direct, mut cached) = (Film::new(61, 47), Film::new(61, 47));
        let (mut s1, mut s2) = (Scratch::default(), Scratch::default());
        let mut table = PhaseWeights::default();
        for (n, cov) in shapes.iter().enumerate() {
            let shape = Shape::of(*cov);
            for k in 0..if cov[0] > 1e4 { 3 } else { 3000 } {
                let (cx, cy) = ((k as f64 * 0.61803).fract() * 75.0 - 7.0, (k as f64 * 0.41421 + n as f64 * 0.1).fract() * 60.0 - 6.0);
                let fp = Footprint::at(cx, cy, shape);
                let e = [0.3 + 1e-3 * (k % 17) as f64, 0.2, 0.7];
                splat_footprint(&mut direct, &fp, 1.3, e, &mut s1);
                splat_footprint_cached(&mut cached, &fp, 1.3, e, &mut table, &mut s2);
            }
            assert_eq!(direct.counts, cached.counts, "shape {n}");
        }
        assert!(direct.counts.iter().any(|&c| c > 0));
        // The largest shape's box is over the table's limit at one phase; the others' phases fit.
        let table_of = |cov| {
            let shape = Shape::of(cov);
            let (x0, x1, y0, y1) = Footprint::at(10.0, 10.0, shape).extent();
            ((x1 - x0) * (y1 - y0)) as usize * (shape.phases() * shape.phases()) as usize
        };
        assert!(table_of(shapes[5]) > TABLE_WEIGHTS && Shape::of(shapes[5]).phases() == 1);
        assert!(shapes[..5].iter().all(|&cov| table_of(cov) <= TABLE_WEIGHTS));
    }

    #[test]
    fn rounding_counts_by_the_bias_is_rounding_half_to_even() {
        for x in [0.0, 0.49, 0.5, 1.5, 2.5, 1e-9, 3.7, 123456.5, 4294967296.3, 1.5e15, 4503599627370495.0] {
            assert_eq!(round_counts(x), x.round_ties_even() as u64, "{x}");
        }
        // Past the stated range: meaningless, but the same bits every time.
        assert_eq!(round_counts(f64::NAN), round_counts(f64::NAN));
        assert_eq!(round_counts(1e300), round_counts(1e300));
    }

    #[test]
    fn a_direct_splat_equals_its_weights_added_pixel_by_pixel() {
        // The brute-force twin: each normalised weight times the energy, through Film::add.
        // Both round each channel of each pixel once, so counts agree within one.
        let mut scratch = Scratch::default();
        let cases = [(5.3, 7.9, [0.4, 0.1, 0.5]), (0.2, 0.1, [2.0, -1.0, 3.0]), (15.9, 3.1, [9.0, 2.0, 1.0]), (8.0, 8.0, [0.01, 0.0, 0.01]), (-1.2, 4.0, [3.0, 0.0, 3.0])];
        for (cx, cy, cov) in cases {
            let fp = Footprint::new(cx, cy, cov);
            let (energy, area) = ([0.7, 0.25, 1e-6], 1.3);
            let mut direct = Film::new(16, 12);
            splat(&mut direct, &Kernel::Screen { footprint: fp, area }, energy, &mut scratch);
            let mut twin = Film::new(16, 12);
            for_each_weight(&fp, 16, 12, &mut scratch, |i, w| twin.add(i, [energy[0] * area * w, energy[1] * area * w, energy[2] * area * w]));
            for (k, (a, b)) in direct.counts.iter().zip(&twin.counts).enumerate() {
                assert!(a.abs_diff(*b) <= 1, "{cov:?} at ({cx}, {cy}), count {k}: {a} vs {b}");
            }
            assert!(direct.counts.iter().any(|&c| c > 0), "{cov:?}: nothing deposited");
        }
    }

    #[test]
    fn floor_and_ceil_without_the_library_match_it() {
        for x in [0.0, -0.0, 0.5, -0.5, 1.0, -1.0, 2.999999, -2.999999, 1e15 + 0.5, -1e15 - 0.5, 123.0, -7.25] {
            assert_eq!(floor_i64(x), x.floor() as i64, "floor {x}");
            assert_eq!(ceil_i64(x), x.ceil() as i64, "ceil {x}");
        }
    }

    #[test]
    fn erfc_is_accurate() {
        for (x, want) in [(0.0, 1.0), (0.5, 0.4795001221869535), (-1.0, 1.8427007929497148), (2.0, 0.004677734981047266)] {
            assert!((erfc(x) - want).abs() < 2e-7, "erfc({x})");
        }
    }

    #[test]
    fn a_film_read_while_clearing_reads_as_it_does_and_is_left_zeroed() {
        let mut f = Film::new(300, 200);
        let mut scratch = Scratch::default();
        for k in 0..40 {
            let fp = Footprint::new(7.3 * k as f64, 4.9 * k as f64, [2.0, 0.3, 1.5]);
            splat(&mut f, &Kernel::Screen { footprint: fp, area: 1.0 }, [0.5, 0.25, 1.0], &mut scratch);
        }
        let want = f.to_rgb();
        assert!(want.iter().any(|&v| v > 0.0));
        let again = f.clone();
        assert_eq!(f.to_rgb_clearing(), want);
        assert!(f.counts.iter().all(|&c| c == 0));
        // Into a lent buffer of another frame's values, shorter and longer: the same values.
        for len in [17, 300 * 200 * 3 + 99] {
            let (mut g, mut out) = (again.clone(), vec![9.5f32; len]);
            g.to_rgb_clearing_into(&mut out);
            assert_eq!(out, want);
            assert!(g.counts.iter().all(|&c| c == 0));
        }
        // A zeroed film is reused as it is; any other is cleared.
        let dirty = Film { counts: vec![7; 300 * 200 * 3], ..f.clone() };
        assert_eq!(Film::reusing(300, 200, dirty.counts, false), Film::new(300, 200));
        assert_eq!(Film::reusing(300, 200, f.counts, true), Film::new(300, 200));
    }

    #[test]
    fn fixed_point_sum_is_order_independent() {
        let vals: Vec<f64> = (0..1000).map(|i| ((i * 7919) % 1000) as f64 * 1e-3 + 1e-9).collect();
        let mut a = Film::new(1, 1);
        let mut b = Film::new(1, 1);
        for v in &vals {
            a.add(0, [*v; 3]);
        }
        for v in vals.iter().rev() {
            b.add(0, [*v; 3]);
        }
        assert_eq!(a, b);
    }
}
