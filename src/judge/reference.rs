//! The reference ray caster: the arbiter of accuracy (DESIGN 2).
//!
//! One ray per pixel centre, marched in f64 with a fixed step (default 1/4 of the smallest
//! spacing), the scalar reconstructed trilinearly and the transfer function applied after
//! interpolation, emission-absorption with exact per-segment opacity `1 - exp(-sigma h)`.
//! It shares nothing with the splatting path but the camera and the transfer function, so that
//! it can catch the fast path's bugs.
//!
//! Lighting: shadows come from optical depth toward each light, marched from every voxel centre
//! near visible material at the same step and interpolated trilinearly; shading uses the
//! central-difference gradient of the trilinear field.

use crate::model::tf::CompiledTf;
use crate::model::volume::Volume;
use crate::render::camera::Camera;
use crate::render::light::Lighting;
use glam::DVec3;
use rayon::prelude::*;

/// The reference ray caster's settings.
#[derive(Clone, Debug)]
pub struct ReferenceOptions {
    /// Step in units of the smallest voxel spacing.
    pub step: f64,
    /// Lights and the ambient term.
    pub lighting: Lighting,
}

impl Default for ReferenceOptions {
    fn default() -> Self {
        ReferenceOptions { step: 0.25, lighting: Lighting::default() }
    }
}

/// Stops a ray once its transmittance is below this: what remains changes no pixel by more
/// than 1e-10 of full scale.
const MIN_TRANSMITTANCE: f64 = 1e-10;

struct Field<'a> {
    vol: &'a Volume,
    dims: [usize; 3],
}

impl Field<'_> {
    /// Trilinear scalar at index-space point `p` (voxel centres at +0.5), clamped to the edge.
    #[inline]
    fn sample(&self, p: DVec3) -> f64 {
        let d = self.dims;
        let mut i0 = [0usize; 3];
        let mut i1 = [0usize; 3];
        let mut f = [0f64; 3];
        for a in 0..3 {
            let g = (p[a] - 0.5).clamp(0.0, (d[a] - 1) as f64);
            let lo = g.floor() as usize;
            i0[a] = lo;
            i1[a] = (lo + 1).min(d[a] - 1);
            f[a] = g - lo as f64;
        }
        let v = |x: usize, y: usize, z: usize| self.vol.data[x + d[0] * (y + d[1] * z)] as f64;
        let c00 = v(i0[0], i0[1], i0[2]) * (1.0 - f[0]) + v(i1[0], i0[1], i0[2]) * f[0];
        let c10 = v(i0[0], i1[1], i0[2]) * (1.0 - f[0]) + v(i1[0], i1[1], i0[2]) * f[0];
        let c01 = v(i0[0], i0[1], i1[2]) * (1.0 - f[0]) + v(i1[0], i0[1], i1[2]) * f[0];
        let c11 = v(i0[0], i1[1], i1[2]) * (1.0 - f[0]) + v(i1[0], i1[1], i1[2]) * f[0];
        let c0 = c00 * (1.0 - f[1]) + c10 * f[1];
        let c1 = c01 * (1.0 - f[1]) + c11 * f[1];
        c0 * (1.0 - f[2]) + c1 * f[2]
    }

    /// Unit normal (minus the gradient) at `p`, zero where flat.
    fn normal(&self, p: DVec3) -> DVec3 {
        let s = self.vol.info.spacing;
        let mut g = DVec3::ZERO;
        for a in 0..3 {
            if self.dims[a] < 2 {
                continue;
            }
            let mut e = DVec3::ZERO;
            e[a] = 1.0;
            g[a] = (self.sample(p + e) - self.sample(p - e)) / (2.0 * s[a]);
        }
        let len = g.length();
        if len > 1e-12 {
            -g / len
        } else {
            DVec3::ZERO
        }
    }
}

/// Box `[0,n]^3` in index space: entry and exit parameters of `o + t d`.
fn clip(o: DVec3, d: DVec3, n: DVec3) -> Option<(f64, f64)> {
    let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
    for a in 0..3 {
        if d[a].abs() < 1e-300 {
            if o[a] < 0.0 || o[a] > n[a] {
                return None;
            }
            continue;
        }
        let (ta, tb) = ((0.0 - o[a]) / d[a], (n[a] - o[a]) / d[a]);
        t0 = t0.max(ta.min(tb));
        t1 = t1.min(ta.max(tb));
    }
    (t1 > t0).then_some((t0, t1))
}

/// Optical depth toward each light, at every voxel centre whose neighbourhood holds material.
struct Shadows {
    /// `tau[light][voxel]`; NaN where not computed (no material nearby, never sampled lit).
    tau: Vec<Vec<f32>>,
}

impl Shadows {
    fn build(field: &Field, tf: &CompiledTf, lighting: &Lighting, h_world: f64) -> Shadows {
        let vol = field.vol;
        let d = field.dims;
        let n = vol.info.voxel_count();
        let sigma: Vec<f32> = vol.data.par_iter().map(|&v| tf.sigma(v as f64) as f32).collect();
        // Voxel centres within one voxel of material: the corners any lit sample interpolates.
        let near: Vec<bool> = (0..n)
            .into_par_iter()
            .map(|i| {
                let c = [i % d[0], (i / d[0]) % d[1], i / (d[0] * d[1])];
                for dz in -1i64..=1 {
                    for dy in -1i64..=1 {
                        for dx in -1i64..=1 {
                            let q = [c[0] as i64 + dx, c[1] as i64 + dy, c[2] as i64 + dz];
                            if (0..3).all(|a| q[a] >= 0 && q[a] < d[a] as i64)
                                && sigma[q[0] as usize + d[0] * (q[1] as usize + d[1] * q[2] as usize)] > 0.0
                            {
                                return true;
                            }
                        }
                    }
                }
                false
            })
            .collect();
        let nbox = DVec3::new(d[0] as f64, d[1] as f64, d[2] as f64);
        let s = DVec3::from_array(vol.info.spacing);
        let tau = lighting
            .lights
            .iter()
            .map(|light| {
                let dir_index = light.toward / s; // index units per world unit
                (0..n)
                    .into_par_iter()
                    .map(|i| {
                        if !near[i] {
                            return f32::NAN;
                        }
                        let p = DVec3::new((i % d[0]) as f64 + 0.5, ((i / d[0]) % d[1]) as f64 + 0.5, (i / (d[0] * d[1])) as f64 + 0.5);
                        let Some((_, t1)) = clip(p, dir_index, nbox) else { return 0.0 };
                        march_tau(field, tf, p, dir_index, 0.0, t1, h_world) as f32
                    })
                    .collect()
            })
            .collect();
        Shadows { tau }
    }

    /// Trilinear transmittance toward light `l` at `p`, over the corners that were computed.
    fn transmittance(&self, l: usize, field: &Field, p: DVec3) -> f64 {
        let d = field.dims;
        let mut acc = 0.0;
        let mut wsum = 0.0;
        let mut base = [0usize; 3];
        let mut f = [0f64; 3];
        for a in 0..3 {
            let g = (p[a] - 0.5).clamp(0.0, (d[a] - 1) as f64);
            base[a] = g.floor() as usize;
            f[a] = g - base[a] as f64;
        }
        for corner in 0..8 {
            let mut c = base;
            let mut w = 1.0;
            for a in 0..3 {
                let hi = corner >> a & 1 == 1;
                if hi {
                    c[a] = (c[a] + 1).min(d[a] - 1);
                }
                w *= if hi { f[a] } else { 1.0 - f[a] };
            }
            let t = self.tau[l][c[0] + d[0] * (c[1] + d[1] * c[2])];
            if w > 0.0 && !t.is_nan() {
                acc += w * t as f64;
                wsum += w;
            }
        }
        if wsum > 0.0 {
            (-(acc / wsum)).exp()
        } else {
            1.0
        }
    }
}

/// Optical depth along `o + t d` (d in index units per world unit) for t in [t0, t1].
fn march_tau(field: &Field, tf: &CompiledTf, o: DVec3, d: DVec3, t0: f64, t1: f64, h: f64) -> f64 {
    let mut tau = 0.0;
    let mut t = t0;
    while t < t1 {
        let len = h.min(t1 - t);
        tau += tf.sigma(field.sample(o + d * (t + 0.5 * len))) * len;
        if tau > 40.0 {
            break;
        }
        t += len;
    }
    tau
}

/// Renders `vol` as linear RGB (3 floats per pixel, row-major from the top-left).
pub fn render(vol: &Volume, tf: &CompiledTf, camera: &Camera, opts: &ReferenceOptions) -> Vec<f32> {
    let field = Field { vol, dims: vol.info.dims };
    let s = DVec3::from_array(vol.info.spacing);
    let origin = DVec3::from_array(vol.info.origin);
    let h = opts.step * vol.info.min_spacing();
    let nbox = DVec3::new(vol.info.dims[0] as f64, vol.info.dims[1] as f64, vol.info.dims[2] as f64);
    let lit = opts.lighting.is_lit();
    let shadows = lit.then(|| Shadows::build(&field, tf, &opts.lighting, h));
    let (w, hgt) = (camera.width, camera.height);
    let mut out = vec![0f32; w * hgt * 3];
    out.par_chunks_mut(w * 3).enumerate().for_each(|(py, row)| {
        for px in 0..w {
            let (o, d) = camera.ray(px as f64 + 0.5, py as f64 + 0.5);
            let oi = (o - origin) / s;
            let di = d / s;
            let Some((t0, t1)) = clip(oi, di, nbox) else { continue };
            // The ray starts at the eye (perspective) or its image-plane point (orthographic).
            let t0 = t0.max(0.0);
            let mut colour = DVec3::ZERO;
            let mut trans = 1.0f64;
            let mut t = t0;
            while t < t1 && trans > MIN_TRANSMITTANCE {
                let len = h.min(t1 - t);
                let p = oi + di * (t + 0.5 * len);
                let v = field.sample(p);
                let sigma = tf.sigma(v);
                if sigma > 0.0 {
                    let c = tf.colour(v);
                    let c = if let Some(sh) = &shadows {
                        let n = field.normal(p);
                        opts.lighting.shade(c, n, |l| sh.transmittance(l, &field, p))
                    } else {
                        c
                    };
                    let a = -(-sigma * len).exp_m1();
                    colour += DVec3::from_array(c) * (trans * a);
                    trans *= 1.0 - a;
                }
                t += len;
            }
            row[3 * px] = colour.x as f32;
            row[3 * px + 1] = colour.y as f32;
            row[3 * px + 2] = colour.z as f32;
        }
    });
    out
}
