//! From scalars to a voxel's extinction and colour.
//!
//! The ideal image applies the transfer function after trilinear interpolation (DESIGN 2), so
//! the material a voxel stands for is what the TF makes of the scalar field over the voxel's
//! box, not at its centre alone. Classified at its centre only (the paper's way, one sample),
//! a voxel just short of a sharp TF's threshold is empty though half its box is solid, and one
//! just past it is solid throughout: surfaces come out in voxel steps. With `k` samples per
//! axis the voxel takes the mean extinction of `k^3` trilinear samples spread evenly over its
//! box, and their extinction-weighted mean colour: what a ray through the box meets, on
//! average. Measured on the shipped volumes at 512^2 against the reference ray caster
//! (BENCHMARKS.md): vhf_pelvis under ct-bone 33.15 -> 35.36 dB with 2 samples per axis (35.47
//! with 4), bonsai under ct8 37.14 -> 38.18 dB. Two per axis is the default.
//!
//! The samples interpolate between the voxel's centre and its neighbours (clamped at the
//! volume's faces, as the reference clamps), so the classification of a voxel needs only the
//! slices on either side of its own: streaming packs keep exactly those.

use super::tf::CompiledTf;

/// Samples per axis by default.
pub const DEFAULT_SAMPLES: usize = 2;
/// Most samples per axis (64 a voxel).
pub const MAX_SAMPLES: usize = 4;

/// A transfer function applied over each voxel's box.
pub struct Classifier<'a> {
    tf: &'a CompiledTf,
    k: usize,
    /// Per sample along an axis: the neighbour it leans toward (0 below, 2 above; 1, the
    /// centre, for a centred sample) and how far (0 to 1/2 of the way).
    taps: Vec<(usize, f64)>,
    /// Closed scalar intervals over which the opacity is zero.
    zero: Vec<(f64, f64)>,
}

impl<'a> Classifier<'a> {
    /// `samples` per axis, 1 to [`MAX_SAMPLES`].
    pub fn new(tf: &'a CompiledTf, samples: usize) -> Result<Self, String> {
        if !(1..=MAX_SAMPLES).contains(&samples) {
            return Err(format!("classification samples per axis must be 1 to {MAX_SAMPLES}, not {samples}"));
        }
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
        Ok(Classifier { tf, k: samples, taps, zero })
    }

    pub fn samples(&self) -> usize {
        self.k
    }

    /// Whether every scalar in `[lo, hi]` has zero opacity (false when in doubt).
    #[inline]
    fn zero_over(&self, lo: f64, hi: f64) -> bool {
        self.zero.iter().any(|&(a, b)| a <= lo && hi <= b)
    }

    /// Extinction (per world length) and colour of voxel `(x, y)` of slice `cur` (rows of
    /// `nx`, `ny` of them), between the slices `below` and `above` (`cur` itself at the volume's
    /// ends). Extinction 0 is an empty voxel, its colour then zero.
    #[inline]
    #[allow(clippy::too_many_arguments)]
    pub fn voxel(&self, below: &[f32], cur: &[f32], above: &[f32], nx: usize, ny: usize, x: usize, y: usize) -> (f64, [f64; 3]) {
        if self.k == 1 {
            let s = cur[x + nx * y] as f64;
            let sigma = self.tf.sigma(s);
            return if sigma > 0.0 { (sigma, self.tf.colour(s)) } else { (0.0, [0.0; 3]) };
        }
        let xs = [x.saturating_sub(1), x, (x + 1).min(nx - 1)];
        let ys = [y.saturating_sub(1), y, (y + 1).min(ny - 1)];
        let planes = [below, cur, above];
        let mut n = [[[0f64; 3]; 3]; 3];
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for (nz, plane) in n.iter_mut().zip(planes) {
            for (ny_, &yy) in nz.iter_mut().zip(&ys) {
                for (v, &xx) in ny_.iter_mut().zip(&xs) {
                    *v = plane[xx + nx * yy] as f64;
                    lo = lo.min(*v);
                    hi = hi.max(*v);
                }
            }
        }
        // Every sample lies between the neighbourhood's extremes.
        if self.zero_over(lo, hi) {
            return (0.0, [0.0; 3]);
        }
        let lerp = |a: f64, b: f64, f: f64| (1.0 - f) * a + f * b;
        let (mut sum, mut weighted) = (0.0, [0.0; 3]);
        for &(cz, fz) in &self.taps {
            for &(cy, fy) in &self.taps {
                for &(cx, fx) in &self.taps {
                    let at = |z: usize| lerp(lerp(n[z][1][1], n[z][1][cx], fx), lerp(n[z][cy][1], n[z][cy][cx], fx), fy);
                    let s = lerp(at(1), at(cz), fz);
                    let sigma = self.tf.sigma(s);
                    if sigma > 0.0 {
                        let c = self.tf.colour(s);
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
                        let (s, col) = c.voxel(below, &slices[z], above, nx, ny, x, y);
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
    fn one_sample_is_the_centre_s_classification() {
        let tf = tf(&[[0.0, 0.0], [50.0, 0.3], [100.0, 0.9]]);
        let c = Classifier::new(&tf, 1).unwrap();
        let slice: Vec<f32> = (0..12).map(|i| i as f32 * 9.0).collect();
        for i in 0..12 {
            let (s, col) = c.voxel(&slice, &slice, &slice, 4, 3, i % 4, i / 4);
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
    fn impossible_sample_counts_are_refused() {
        let tf = tf(&[[0.0, 0.5]]);
        for k in [0, MAX_SAMPLES + 1, 100] {
            let e = Classifier::new(&tf, k).err().expect("refused");
            assert!(e.contains("samples per axis"), "{e}");
        }
    }
}
