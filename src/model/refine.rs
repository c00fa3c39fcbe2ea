//! View-refined attenuation: optical depth along the true viewing direction for every cell of
//! an extinction grid, in one sweep (issue 7). The 26 stored directions are exact only for views
//! along them; off them a voxel's attenuation is taken along the wrong ray. For an
//! orthographic view the direction is the same for every voxel, so one pass over the grid
//! slice by slice along the direction's dominant axis gives it everywhere: each cell's optical
//! depth is the next slice's (extinction times step plus optical depth) at the point the ray
//! reaches, interpolated bilinearly there. Along a lattice direction the points fall on cell
//! centres and the result equals the stored attenuation; between them the interpolation
//! spreads a ray's depth over a cell, which costs far less than the wrong ray.
//!
//! Pure: a grid in, a grid out. Splatting stays order-free: the field is computed before any
//! splat and only read after.

use glam::DVec3;

/// Optical depth toward the viewer at the centres of a grid's cells.
pub struct TauField {
    pub dims: [usize; 3],
    pub data: Vec<f32>,
}

/// Sweeps `sigma` (x fastest; per world length) of a grid with cell size `spacing` along the
/// unit index-space direction `toward` (toward the viewer).
pub fn sweep_true_direction(sigma: &[f32], dims: [usize; 3], spacing: [f64; 3], toward: DVec3) -> TauField {
    let d = toward.to_array();
    let a = (0..3).max_by(|&i, &j| d[i].abs().total_cmp(&d[j].abs())).unwrap();
    let (b, c) = ((a + 1) % 3, (a + 2) % 3);
    // One slice along a, fractional along b and c.
    let s = [d[0] / d[a].abs(), d[1] / d[a].abs(), d[2] / d[a].abs()];
    let l = ((s[0] * spacing[0]).powi(2) + (s[1] * spacing[1]).powi(2) + (s[2] * spacing[2]).powi(2)).sqrt();
    let (na, nb, nc) = (dims[a], dims[b], dims[c]);
    let idx = |ia: usize, ib: usize, ic: usize| {
        let mut p = [0usize; 3];
        p[a] = ia;
        p[b] = ib;
        p[c] = ic;
        p[0] + dims[0] * (p[1] + dims[1] * p[2])
    };
    let mut out = vec![0f32; sigma.len()];
    // `ahead` holds, for the slice the ray enters next, sigma * l + tau per cell (b fastest).
    let mut ahead = vec![0f64; nb * nc];
    let mut cur = vec![0f64; nb * nc];
    let up = s[a] > 0.0;
    let order: Vec<usize> = if up { (0..na).rev().collect() } else { (0..na).collect() };
    let (sb, sc) = (s[b], s[c]);
    let (fb, fc) = (sb - sb.floor(), sc - sc.floor());
    let (ob, oc) = (sb.floor() as i64, sc.floor() as i64);
    for (k, &ia) in order.iter().enumerate() {
        let has_next = k > 0;
        for ic in 0..nc {
            for ib in 0..nb {
                let t = if has_next {
                    // Bilinear in the next slice at (ib + sb, ic + sc); outside counts as 0.
                    let at = |jb: i64, jc: i64| -> f64 {
                        if jb < 0 || jc < 0 || jb >= nb as i64 || jc >= nc as i64 {
                            0.0
                        } else {
                            ahead[jb as usize + nb * jc as usize]
                        }
                    };
                    let (jb, jc) = (ib as i64 + ob, ic as i64 + oc);
                    (1.0 - fc) * ((1.0 - fb) * at(jb, jc) + fb * at(jb + 1, jc)) + fc * ((1.0 - fb) * at(jb, jc + 1) + fb * at(jb + 1, jc + 1))
                } else {
                    0.0
                };
                out[idx(ia, ib, ic)] = t as f32;
                cur[ib + nb * ic] = sigma[idx(ia, ib, ic)] as f64 * l + t;
            }
        }
        std::mem::swap(&mut ahead, &mut cur);
    }
    TauField { dims, data: out }
}

impl TauField {
    /// Trilinear optical depth at grid index-space point `p` (cell centres at +0.5), clamped.
    pub fn sample(&self, p: DVec3) -> f64 {
        let d = self.dims;
        let mut i0 = [0usize; 3];
        let mut i1 = [0usize; 3];
        let mut f = [0f64; 3];
        for k in 0..3 {
            let g = (p[k] - 0.5).clamp(0.0, (d[k] - 1) as f64);
            i0[k] = g.floor() as usize;
            i1[k] = (i0[k] + 1).min(d[k] - 1);
            f[k] = g - i0[k] as f64;
        }
        let v = |x: usize, y: usize, z: usize| self.data[x + d[0] * (y + d[1] * z)] as f64;
        let lerp = |a: f64, b: f64, t: f64| a + (b - a) * t;
        lerp(
            lerp(lerp(v(i0[0], i0[1], i0[2]), v(i1[0], i0[1], i0[2]), f[0]), lerp(v(i0[0], i1[1], i0[2]), v(i1[0], i1[1], i0[2]), f[0]), f[1]),
            lerp(lerp(v(i0[0], i0[1], i1[2]), v(i1[0], i0[1], i1[2]), f[0]), lerp(v(i0[0], i1[1], i1[2]), v(i1[0], i1[1], i1[2]), f[0]), f[1]),
            f[2],
        )
    }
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
