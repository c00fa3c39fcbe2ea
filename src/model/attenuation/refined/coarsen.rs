//! Coarser levels of a refined field, for the blocks of coarser octree levels.

use crate::model::attenuation::refined::axes::SliceAxes;
use crate::model::attenuation::refined::math::{depth_of, exp_nonpositive};
use crate::model::attenuation::refined::{recycle, scratch, scratch_any, GridSpans, TauField};
use rayon::prelude::*;

with_avx2! {
    /// `out[i] = sigma[i] * e^-tau[i]` (a vector loop; wider where the CPU has AVX2).
    pub(crate) fn weighted_transmittance(out: &mut [f32], sigma: &[f32], tau: &[f32]) {
        for ((o, &s), &t) in out.iter_mut().zip(sigma).zip(tau) {
            *o = s * exp_nonpositive(-t);
        }
    }
}

with_avx2! {
    /// `d[i] = -ln(t[i] / w[i])` ([`depth_of`]), 0 where `w[i]` is 0: the depths of a coarse
    /// level's sums.
    pub(crate) fn depths_of_sums(d: &mut [f32], t: &[f32], w: &[f32]) {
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
/// buffers come from the sweeps' pool ([`super::recycle_field`] hands them back).
pub(crate) fn coarsen(field: &TauField, sigma: &[f32], max_levels: usize, spans: &GridSpans) -> Vec<TauField> {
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
