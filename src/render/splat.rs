//! The splat kernel and the fixed-point film. Pure: no I/O, no threads.
//!
//! A splat is a 2-D Gaussian footprint, the projection of a voxel's 3-D Gaussian, evaluated at
//! pixel centres and normalised so that its weights sum exactly to one: the energy a splat
//! deposits is then exactly what it was given, wherever its centre falls within a pixel and
//! however small it is. The film sums contributions as integers (DESIGN 2): integer addition is
//! associative, so the image is bit-identical for any voxel order and thread count.

pub use crate::film::{Film, FIXED_SCALE};
use crate::film::round_counts;
use crate::simd::FootprintRows;
use glam::{DMat3, DVec3};

/// Mahalanobis radius beyond which a footprint is cut off (3 standard deviations).
pub const CUTOFF: f64 = 3.0;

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
    /// The shape of a Gaussian of screen covariance `cov` (xx, xy, yy, in pixels^2).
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
    /// Centre, in continuous pixel coordinates.
    pub cx: f64,
    /// See `cx`.
    pub cy: f64,
    /// Its shape.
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
    #[allow(missing_docs, reason = "the variant's doc says what its fields are")]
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
    /// The camera's focal length in pixels.
    pub focal: f64,
    /// The image's size.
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
mod tests;
