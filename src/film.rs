//! The fixed-point film: an RGB image whose pixels sum contributions as integers (DESIGN 2).
//! Integer addition is associative, so the image is bit-identical for any order of
//! contributions and any number of threads or ranks that each fill a film of their own.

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

/// An RGB image accumulated in fixed point.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Film {
    /// Image size in pixels.
    pub width: usize,
    /// See `width`.
    pub height: usize,
    /// 3 counts per pixel, row-major from the top-left.
    pub counts: Vec<u64>,
}

impl Film {
    /// An all-zero film.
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

