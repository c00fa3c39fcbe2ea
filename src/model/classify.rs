//! From scalars to a voxel's extinction and colour.
//!
//! The ideal image applies the transfer function after trilinear interpolation (DESIGN 2), so
//! the material a voxel stands for is what the TF makes of the scalar field over the voxel's
//! box, not at its centre alone. Classified at its centre only (the paper's way, one sample),
//! a voxel just short of a sharp TF's threshold is empty though half its box is solid, and one
//! just past it is solid throughout: surfaces come out in voxel steps. With `k` samples per
//! axis the voxel takes the mean extinction of `k^3` trilinear samples spread evenly over its
//! box, and their extinction-weighted mean colour: what a ray through the box meets, on
//! average. Two per axis is the default: it gains 1 to 2 dB against the reference on the CT
//! volumes, and 4 adds little more (BENCHMARKS.md's archive, "Classification over each voxel's
//! box").
//!
//! The samples interpolate between the voxel's centre and its neighbours (clamped at the
//! volume's faces, as the reference clamps), so the classification of a voxel needs only the
//! slices on either side of its own: streaming packs keep exactly those. A voxel whose 27
//! neighbours all lie where the TF is empty is skipped on their extremes alone (taken a row at
//! a time, [`Classifier::row`]); the TF at a sample comes from a table where the samples of
//! integer scalars fall on its grid (`k` a power of two), else from the TF itself, the same
//! values either way.

use super::tf::CompiledTf;

/// Samples per axis by default.
pub const DEFAULT_SAMPLES: usize = 2;
/// Most samples per axis (64 a voxel).
pub(crate) const MAX_SAMPLES: usize = 4;

/// A classification asked for with a number of samples per axis outside 1 to `MAX_SAMPLES`.
#[derive(Debug, thiserror::Error)]
#[error("classification samples per axis must be 1 to {MAX_SAMPLES}, not {0}")]
pub struct SamplesOutOfRange(pub usize);

/// Whether `samples` per axis is a classification this build makes (1 to `MAX_SAMPLES`).
pub fn check_samples(samples: usize) -> Result<(), SamplesOutOfRange> {
    if (1..=MAX_SAMPLES).contains(&samples) {
        Ok(())
    } else {
        Err(SamplesOutOfRange(samples))
    }
}

/// Three consecutive slices of `nx` by `ny` samples (rows of `nx`): the slice being classified
/// and its neighbours (`cur` itself at the volume's ends).
#[derive(Clone, Copy, Debug)]
pub struct SliceWindow<'a> {
    /// The slice below (`cur` at the volume's first slice).
    pub below: &'a [f32],
    /// The slice being classified.
    pub cur: &'a [f32],
    /// The slice above (`cur` at the last).
    pub above: &'a [f32],
    /// Samples along x and y.
    pub nx: usize,
    /// See `nx`.
    pub ny: usize,
}

/// A transfer function applied over each voxel's box.
pub struct Classifier<'a> {
    tf: &'a CompiledTf,
    k: usize,
    /// Per sample along an axis: the neighbour it leans toward (0 below, 2 above; 1, the
    /// centre, for a centred sample) and how far (0 to 1/2 of the way).
    taps: Vec<(usize, f64)>,
    /// Closed scalar intervals over which the opacity is zero.
    zero: Vec<(f64, f64)>,
    /// The TF is zero or constant outside `[lo.0, hi.0]`: what it is below and above.
    lo: (f64, Sample),
    hi: (f64, Sample),
    /// The TF at the samples integer scalars give: with `k` a power of two, a sample of
    /// integers is a multiple of `1 / (2k)^3`; those within `[lo.0, hi.0]` are tabulated
    /// (`(first multiple, scale, table)`), computed once each: the same values.
    table: Option<(i64, f64, Vec<Sample>)>,
}

/// Extinction and colour.
type Sample = (f64, [f64; 3]);

/// Most tabulated samples (32 bytes each).
const MAX_TABLE: usize = 1 << 21;

impl<'a> Classifier<'a> {
    /// `samples` per axis, 1 to `MAX_SAMPLES`.
    pub fn new(tf: &'a CompiledTf, samples: usize) -> Result<Self, SamplesOutOfRange> {
        check_samples(samples)?;
        let taps = (0..samples)
            .map(|j| {
                let o = (j as f64 + 0.5) / samples as f64 - 0.5;
                (if o < 0.0 { 0 } else if o > 0.0 { 2 } else { 1 }, o.abs())
            })
            .collect();
        // Opacity is piecewise linear between its rows and constant past the ends: zero over a
        // segment whose two ends are zero, and beyond an end that is.
        let rows = &tf.source().opacity;
        let mut zero: Vec<(f64, f64)> = Vec::new();
        let mut add = |lo: f64, hi: f64| match zero.last_mut() {
            Some(last) if last.1 >= lo => last.1 = last.1.max(hi),
            _ => zero.push((lo, hi)),
        };
        if let (Some(first), Some(last)) = (rows.first(), rows.last()) {
            if first[1] == 0.0 {
                add(f64::NEG_INFINITY, first[0]);
            }
            for w in rows.windows(2) {
                if w[0][1] == 0.0 && w[1][1] == 0.0 {
                    add(w[0][0], w[1][0]);
                }
            }
            if last[1] == 0.0 {
                add(last[0], f64::INFINITY);
            }
        }
        // Past its first and last rows the TF is constant; within a zero stretch reaching to
        // either infinity it is empty (its colour then never read).
        let src = tf.source();
        let first = src.opacity[0][0].min(src.colour[0][0]);
        let last = src.opacity[src.opacity.len() - 1][0].max(src.colour[src.colour.len() - 1][0]);
        let lo = match zero.first() {
            Some(&(f64::NEG_INFINITY, z)) if z >= first => (z, (0.0, [0.0; 3])),
            _ => (first, tf.sigma_colour(first)),
        };
        let hi = match zero.last() {
            Some(&(z, f64::INFINITY)) if z <= last => (z, (0.0, [0.0; 3])),
            _ => (last, tf.sigma_colour(last)),
        };
        let table = (samples.is_power_of_two() && samples > 1 && lo.0 < hi.0)
            .then(|| {
                let scale = (2 * samples).pow(3) as f64;
                let (q0, q1) = ((lo.0 * scale).ceil(), (hi.0 * scale).floor());
                (q1 >= q0 && q1 - q0 < MAX_TABLE as f64).then(|| (q0 as i64, scale, (q0 as i64..=q1 as i64).map(|q| tf.sigma_colour(q as f64 / scale)).collect()))
            })
            .flatten();
        Ok(Classifier { tf, k: samples, taps, zero, lo, hi, table })
    }

    /// Samples per axis.
    pub fn samples(&self) -> usize {
        self.k
    }

    /// Whether every scalar in `[lo, hi]` has zero opacity (false when in doubt).
    #[inline]
    fn zero_over(&self, lo: f64, hi: f64) -> bool {
        self.zero.iter().any(|&(a, b)| a <= lo && hi <= b)
    }

    /// Extinction (per world length) and colour of voxel `(x, y)` of the window's middle slice.
    /// Extinction 0 is an empty voxel, its colour then zero.
    #[inline]
    pub fn voxel(&self, w: &SliceWindow, x: usize, y: usize) -> (f64, [f64; 3]) {
        let SliceWindow { below, cur, above, nx, ny } = *w;
        if self.k == 1 {
            return self.centre(cur[x + nx * y]);
        }
        let rows = neighbour_rows([below, cur, above], nx, ny, y);
        let xs = [x.saturating_sub(1), x, (x + 1).min(nx - 1)];
        let v: [f32; 27] = std::array::from_fn(|k| rows[k / 3][xs[k % 3]]);
        let (lo, hi) = v[1..].iter().fold((v[0], v[0]), |(lo, hi), &s| (if s < lo { s } else { lo }, if s > hi { s } else { hi }));
        if self.zero_over(lo as f64, hi as f64) {
            return (0.0, [0.0; 3]);
        }
        self.over_box(&v)
    }

    /// [`Classifier::voxel`] of every voxel of row `y`: `f(x, sigma, colour)` for those with
    /// extinction, in order. The neighbourhoods' extremes come from the row's columns (the
    /// extremes of nine rows at each x, then three columns), so an empty stretch costs a few
    /// comparisons a voxel. `scratch` (two rows of extremes) is reused between calls.
    pub fn row(&self, w: &SliceWindow, y: usize, scratch: (&mut Vec<f32>, &mut Vec<f32>), mut f: impl FnMut(usize, f64, [f64; 3])) {
        let SliceWindow { below, cur, above, nx, ny } = *w;
        if self.k == 1 {
            for (x, &s) in cur[nx * y..nx * (y + 1)].iter().enumerate() {
                let (sigma, c) = self.centre(s);
                if sigma > 0.0 {
                    f(x, sigma, c);
                }
            }
            return;
        }
        let rows = neighbour_rows([below, cur, above], nx, ny, y);
        // The columns' extremes over the nine rows, a row at a time (vectorised).
        let (lo, hi) = scratch;
        lo.clear();
        lo.extend_from_slice(rows[0]);
        hi.clear();
        hi.extend_from_slice(rows[0]);
        for r in &rows[1..] {
            for ((l, h), &v) in lo.iter_mut().zip(hi.iter_mut()).zip(*r) {
                *l = if v < *l { v } else { *l };
                *h = if v > *h { v } else { *h };
            }
        }
        for x in 0..nx {
            let xs = [x.saturating_sub(1), x, (x + 1).min(nx - 1)];
            let lo = xs.iter().fold(f32::INFINITY, |a, &i| if lo[i] < a { lo[i] } else { a });
            let hi = xs.iter().fold(f32::NEG_INFINITY, |a, &i| if hi[i] > a { hi[i] } else { a });
            if self.zero_over(lo as f64, hi as f64) {
                continue;
            }
            let v: [f32; 27] = std::array::from_fn(|k| rows[k / 3][xs[k % 3]]);
            let (sigma, c) = self.over_box(&v);
            if sigma > 0.0 {
                f(x, sigma, c);
            }
        }
    }

    /// The TF at a voxel's centre scalar (one sample).
    #[inline]
    fn centre(&self, s: f32) -> (f64, [f64; 3]) {
        let s = s as f64;
        let sigma = self.tf.sigma(s);
        if sigma > 0.0 {
            (sigma, self.tf.colour(s))
        } else {
            (0.0, [0.0; 3])
        }
    }

    /// The TF at sample `s`: tabulated where it can be.
    #[inline]
    fn sample(&self, s: f64) -> (f64, [f64; 3]) {
        if s < self.lo.0 {
            return self.lo.1;
        }
        if s > self.hi.0 {
            return self.hi.1;
        }
        if let Some((q0, scale, t)) = &self.table {
            let q = s * scale;
            let i = q as i64;
            if i as f64 == q {
                if let Some(&v) = usize::try_from(i - q0).ok().and_then(|j| t.get(j)) {
                    return v;
                }
            }
        }
        self.tf.sigma_colour(s)
    }

    /// The mean extinction and extinction-weighted colour of the samples over a voxel's box,
    /// from its 3x3x3 neighbourhood `v` (x fastest, then y, then z; the voxel at the centre).
    #[inline]
    fn over_box(&self, v: &[f32; 27]) -> (f64, [f64; 3]) {
        let n = |z: usize, y: usize, x: usize| v[x + 3 * (y + 3 * z)] as f64;
        let lerp = |a: f64, b: f64, f: f64| (1.0 - f) * a + f * b;
        let (mut sum, mut weighted) = (0.0, [0.0; 3]);
        for &(cz, fz) in &self.taps {
            for &(cy, fy) in &self.taps {
                for &(cx, fx) in &self.taps {
                    let at = |z: usize| lerp(lerp(n(z, 1, 1), n(z, 1, cx), fx), lerp(n(z, cy, 1), n(z, cy, cx), fx), fy);
                    let s = lerp(at(1), at(cz), fz);
                    let (sigma, c) = self.sample(s);
                    if sigma > 0.0 {
                        sum += sigma;
                        for (w, c) in weighted.iter_mut().zip(c) {
                            *w += sigma * c;
                        }
                    }
                }
            }
        }
        if sum > 0.0 {
            (sum / (self.k * self.k * self.k) as f64, weighted.map(|w| w / sum))
        } else {
            (0.0, [0.0; 3])
        }
    }
}

/// The nine rows around row `y` of the slices `planes` (below, the voxel's own, above): rows
/// y - 1, y, y + 1 of each, clamped at the faces; row `3 z + j` is plane z's row y - 1 + j.
#[inline]
fn neighbour_rows(planes: [&[f32]; 3], nx: usize, ny: usize, y: usize) -> [&[f32]; 9] {
    let ys = [y.saturating_sub(1), y, (y + 1).min(ny - 1)];
    std::array::from_fn(|k| &planes[k / 3][nx * ys[k % 3]..nx * (ys[k % 3] + 1)])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::tf::TransferFunction;

    fn tf(opacity: &[[f64; 2]]) -> CompiledTf {
        TransferFunction { colour: vec![[0.0, 0.0, 0.5, 1.0], [100.0, 1.0, 0.5, 0.0]], opacity: opacity.to_vec(), unit: 1.0, relative: false }.compile(1.0).unwrap()
    }

    /// The brute-force twin: each sample's scalar by trilinear interpolation of the whole
    /// slice stack at its index-space point (clamped), its extinction and colour by the TF.
    fn brute(tf: &CompiledTf, k: usize, slices: &[Vec<f32>], nx: usize, ny: usize, p: [usize; 3]) -> (f64, [f64; 3]) {
        let nz = slices.len();
        let value = |q: [f64; 3]| {
            let n = [nx, ny, nz];
            let t = [0, 1, 2].map(|a| {
                let g = (q[a] - 0.5).clamp(0.0, (n[a] - 1) as f64);
                let i = (g.floor() as usize).min(n[a].saturating_sub(2));
                (i, g - i as f64)
            });
            let mut v = 0.0;
            for c in 0..8 {
                let idx = [0, 1, 2].map(|a| (t[a].0 + (c >> a & 1)).min(n[a] - 1));
                let w: f64 = (0..3).map(|a| if c >> a & 1 == 1 { t[a].1 } else { 1.0 - t[a].1 }).product();
                v += w * slices[idx[2]][idx[0] + nx * idx[1]] as f64;
            }
            v
        };
        let (mut sum, mut weighted) = (0.0, [0.0; 3]);
        for j in 0..k * k * k {
            let o = [j % k, (j / k) % k, j / (k * k)].map(|i| (i as f64 + 0.5) / k as f64);
            let s = value([p[0] as f64 + o[0], p[1] as f64 + o[1], p[2] as f64 + o[2]]);
            let sigma = tf.sigma(s);
            if sigma > 0.0 {
                sum += sigma;
                let c = tf.colour(s);
                for i in 0..3 {
                    weighted[i] += sigma * c[i];
                }
            }
        }
        if sum > 0.0 {
            (sum / (k * k * k) as f64, weighted.map(|w| w / sum))
        } else {
            (0.0, [0.0; 3])
        }
    }

    #[test]
    fn a_voxel_is_classified_as_the_mean_of_its_box_s_trilinear_samples() {
        // A field with a sharp threshold crossing it obliquely, at every voxel of a small grid
        // (faces and corners included), for every sample count.
        let (nx, ny, nz): (usize, usize, usize) = (6, 5, 4);
        let slices: Vec<Vec<f32>> = (0..nz).map(|z| (0..nx * ny).map(|i| ((i % nx) as f32 * 13.0 + (i / nx) as f32 * 7.0 + z as f32 * 11.0) % 97.0).collect()).collect();
        let tf = tf(&[[0.0, 0.0], [40.0, 0.0], [41.0, 0.8], [100.0, 0.8]]);
        for k in 1..=MAX_SAMPLES {
            let c = Classifier::new(&tf, k).unwrap();
            for z in 0..nz {
                let (below, above) = (&slices[z.saturating_sub(1)], &slices[(z + 1).min(nz - 1)]);
                for y in 0..ny {
                    for x in 0..nx {
                        let (s, col) = c.voxel(&SliceWindow { below, cur: &slices[z], above, nx, ny }, x, y);
                        let (ws, wcol) = brute(&tf, k, &slices, nx, ny, [x, y, z]);
                        assert!((s - ws).abs() <= 1e-12 * ws.max(1.0), "k {k} at {x},{y},{z}: {s} vs {ws}");
                        for i in 0..3 {
                            assert!((col[i] - wcol[i]).abs() <= 1e-12, "k {k} colour at {x},{y},{z}");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn a_row_at_a_time_is_each_voxel_alone() {
        // Empty stretches, material and its edges, rows at the faces, every sample count.
        let (nx, ny, nz): (usize, usize, usize) = (9, 6, 4);
        let slices: Vec<Vec<f32>> = (0..nz).map(|z| (0..nx * ny).map(|i| if (i % nx) < 3 { 0.0 } else { ((i % nx) as f32 * 13.0 + (i / nx) as f32 * 7.0 + z as f32 * 11.0) % 97.0 }).collect()).collect();
        let tf = tf(&[[0.0, 0.0], [40.0, 0.0], [41.0, 0.8], [70.0, 0.0]]);
        let (mut lo, mut hi) = (Vec::new(), Vec::new());
        for k in 1..=MAX_SAMPLES {
            let c = Classifier::new(&tf, k).unwrap();
            for z in 0..nz {
                let (below, above) = (&slices[z.saturating_sub(1)], &slices[(z + 1).min(nz - 1)]);
                for y in 0..ny {
                    let mut got = Vec::new();
                    c.row(&SliceWindow { below, cur: &slices[z], above, nx, ny }, y, (&mut lo, &mut hi), |x, s, col| got.push((x, s, col)));
                    let want: Vec<_> = (0..nx).map(|x| (x, c.voxel(&SliceWindow { below, cur: &slices[z], above, nx, ny }, x, y))).filter(|(_, v)| v.0 > 0.0).map(|(x, (s, col))| (x, s, col)).collect();
                    assert_eq!(got, want, "k {k} row {y} of slice {z}");
                }
            }
        }
    }

    #[test]
    fn one_sample_is_the_centre_s_classification() {
        let tf = tf(&[[0.0, 0.0], [50.0, 0.3], [100.0, 0.9]]);
        let c = Classifier::new(&tf, 1).unwrap();
        let slice: Vec<f32> = (0..12).map(|i| i as f32 * 9.0).collect();
        for i in 0..12 {
            let (s, col) = c.voxel(&SliceWindow { below: &slice, cur: &slice, above: &slice, nx: 4, ny: 3 }, i % 4, i / 4);
            assert_eq!(s.to_bits(), tf.sigma(slice[i] as f64).to_bits());
            if s > 0.0 {
                assert_eq!(col, tf.colour(slice[i] as f64));
            }
        }
    }

    #[test]
    fn neighbourhoods_the_tf_leaves_empty_are_skipped_and_no_others() {
        let tf = tf(&[[0.0, 0.0], [20.0, 0.0], [30.0, 0.5], [60.0, 0.0], [80.0, 0.0], [90.0, 0.4]]);
        let c = Classifier::new(&tf, 2).unwrap();
        assert_eq!(c.zero, vec![(f64::NEG_INFINITY, 20.0), (60.0, 80.0)]);
        assert!(c.zero_over(-5.0, 20.0) && c.zero_over(61.0, 79.0));
        assert!(!c.zero_over(19.0, 21.0) && !c.zero_over(59.0, 70.0) && !c.zero_over(85.0, 86.0));
    }

    #[test]
    fn a_tabulated_or_constant_sample_is_the_tf_s_own() {
        // TFs empty at neither, one or both ends; samples on and off the table's grid, within,
        // below and beyond the rows.
        for opacity in [vec![[10.0, 0.2], [30.0, 0.9]], vec![[0.0, 0.0], [10.0, 0.0], [30.0, 0.9]], vec![[0.0, 0.0], [10.0, 0.0], [20.0, 0.7], [30.0, 0.0]]] {
            let tf = tf(&opacity);
            for k in 2..=MAX_SAMPLES {
                let c = Classifier::new(&tf, k).unwrap();
                for i in -4000..12000 {
                    for s in [i as f64 / 64.0, i as f64 / 512.0, i as f64 * 0.0173] {
                        let (got, want) = (c.sample(s), tf.sigma_colour(s));
                        assert!(got.0 == want.0 && (got.0 == 0.0 || got.1 == want.1), "k {k} at {s}: {got:?} vs {want:?}");
                    }
                }
            }
        }
    }

    #[test]
    fn impossible_sample_counts_are_refused() {
        let tf = tf(&[[0.0, 0.5]]);
        for k in [0, MAX_SAMPLES + 1, 100] {
            let e = Classifier::new(&tf, k).err().expect("refused").to_string();
            assert!(e.contains("samples per axis"), "{e}");
        }
    }
}
