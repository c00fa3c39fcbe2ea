//! View-refined attenuation: optical depth along the true viewing direction for every cell of
//! an extinction grid, in one pass (issue 7). The 26 stored directions are exact only for views
//! along them; off them a voxel's attenuation is taken along the wrong ray.
//!
//! For an orthographic view every ray is parallel, so the grid is crossed slice by slice
//! (along the direction's dominant axis, from the viewer's side) by a lattice of rays, one per
//! cell of an extended slice. Each ray sums extinction sampled bilinearly where it crosses each
//! slice (on cell centres for a lattice direction). A cell's optical depth is its own ray's,
//! sampled exactly over the first [`NEAR_SLICES`] slices toward the viewer (the near field,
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
            for (i, d) in row.iter_mut().enumerate().take(hi).skip(lo) {
                let x0 = (i as i64 + ox) as usize;
                *d += wl * r[x0] + wr * r[x0 + 1];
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
    // The last NEAR_SLICES planes of extinction times step (most recent last), and the ray
    // depths as they were before each of the last NEAR_SLICES + 1 steps (oldest first).
    let mut planes: std::collections::VecDeque<Vec<f64>> = std::collections::VecDeque::new();
    let mut snapshots: std::collections::VecDeque<Vec<f64>> = std::collections::VecDeque::new();
    let mut cells = vec![0f64; nb * nc];
    for (t, &ia) in order.iter().enumerate() {
        let tf = t as f64;
        snapshots.push_back(rays.clone());
        if snapshots.len() > NEAR_SLICES + 1 {
            snapshots.pop_front();
        }
        // Far field: the lattice rays' depth before step t - NEAR_SLICES, where the cell's own
        // ray crosses that slice; near field: its own ray over the slices in between.
        cells.fill(0.0);
        if t >= NEAR_SLICES {
            add_shifted(&snapshots[0], rb, rc, &mut cells, nb, tf * sb - ub0 as f64, tf * sc - uc0 as f64);
        }
        for j in 1..=t.min(NEAR_SLICES) {
            add_shifted(&planes[planes.len() - j], nb, nc, &mut cells, nb, j as f64 * sb, j as f64 * sc);
        }
        let mut plane = if planes.len() == NEAR_SLICES { planes.pop_front().unwrap() } else { vec![0f64; nb * nc] };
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
