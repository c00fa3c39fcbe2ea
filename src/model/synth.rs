//! Procedural volumes of any size, generated slice by slice so that they never exist whole:
//! large-volume behaviour can be tested and benchmarked without large files. Values lie in
//! [0, 1].
//!
//! - `shells`: concentric spherical shells (sharp, nested occluders);
//! - `blobs`: 24 Gaussian blobs at pseudo-random (fixed-seed) places and sizes;
//! - `marschner-lobb`: the Marschner-Lobb test signal (f_M = 6, alpha = 0.25) over [-1, 1]^3.

use super::volume::{SlabReader, VolumeError, VolumeInfo};
use std::path::{Path, PathBuf};

/// The procedural volumes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SynthKind {
    /// Concentric shells of rising density.
    Shells,
    /// Overlapping Gaussian blobs at fixed pseudo-random places.
    Blobs,
    /// The Marschner-Lobb test signal.
    MarschnerLobb,
}

impl SynthKind {
    /// Parses a kind's name as `--synthetic` gives it.
    pub fn parse(s: &str) -> Option<SynthKind> {
        Some(match s {
            "shells" => SynthKind::Shells,
            "blobs" => SynthKind::Blobs,
            "marschner-lobb" | "ml" => SynthKind::MarschnerLobb,
            _ => return None,
        })
    }

    /// The kinds' names, for messages.
    pub const NAMES: &'static str = "shells, blobs, marschner-lobb";
}

/// A procedural volume of any size, produced slice by slice (never whole in memory).
pub struct Synth {
    kind: SynthKind,
    info: VolumeInfo,
    z: usize,
    name: PathBuf,
    blobs: Vec<[f64; 5]>,
}

impl Synth {
    /// An `n^3` volume of `kind`.
    pub fn new(kind: SynthKind, n: usize) -> Result<Synth, VolumeError> {
        let info = VolumeInfo { dims: [n, n, n], spacing: [1.0; 3], origin: [0.0; 3] };
        let name = PathBuf::from(format!("<synthetic {kind:?} {n}^3>"));
        info.validate(&name)?;
        // xorshift with a fixed seed: the same volume every time.
        let mut s = 0x2545F4914F6CDD1Du64;
        let mut rnd = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        let blobs = (0..24).map(|_| [0.15 + 0.7 * rnd(), 0.15 + 0.7 * rnd(), 0.15 + 0.7 * rnd(), 0.03 + 0.09 * rnd(), 0.4 + 0.6 * rnd()]).collect();
        Ok(Synth { kind, info, z: 0, name, blobs })
    }

    /// The value at normalised position `p` in [0, 1]^3.
    pub fn value(&self, p: [f64; 3]) -> f64 {
        match self.kind {
            SynthKind::Shells => {
                let r = ((p[0] - 0.5).powi(2) + (p[1] - 0.5).powi(2) + (p[2] - 0.5).powi(2)).sqrt();
                if r > 0.45 {
                    0.0
                } else {
                    (std::f64::consts::TAU * 5.0 * r).cos().max(0.0).powi(4) * (0.4 + r)
                }
            }
            SynthKind::Blobs => {
                // Each Gaussian as the product of its three axes' (as `read_slices` tabulates).
                let v: f64 = self.blobs.iter().map(|b| blob_axis(b, 0, p[0]) * (blob_axis(b, 1, p[1]) * blob_axis(b, 2, p[2]))).sum();
                v.min(1.0)
            }
            SynthKind::MarschnerLobb => {
                let (x, y, z) = (2.0 * p[0] - 1.0, 2.0 * p[1] - 1.0, 2.0 * p[2] - 1.0);
                let (fm, a) = (6.0, 0.25);
                let pi = std::f64::consts::PI;
                let rho_r = (2.0 * pi * fm * (pi * (x * x + y * y).sqrt() / 2.0).cos()).cos();
                (1.0 - (pi * z / 2.0).sin() + a * (1.0 + rho_r)) / (2.0 * (1.0 + a))
            }
        }
    }
}

/// Blob `b`'s Gaussian along axis `a` at normalised coordinate `c` (the x factor carries its
/// amplitude).
fn blob_axis(b: &[f64; 5], a: usize, c: f64) -> f64 {
    let g = (-(c - b[a]).powi(2) / (b[3] * b[3])).exp();
    if a == 0 {
        b[4] * g
    } else {
        g
    }
}

impl SlabReader for Synth {
    fn info(&self) -> &VolumeInfo {
        &self.info
    }

    fn path(&self) -> &Path {
        &self.name
    }

    fn remaining_slices(&self) -> usize {
        self.info.dims[2] - self.z
    }

    fn read_slices(&mut self, out: &mut [f32]) -> Result<(), VolumeError> {
        let n = self.info.dims[0];
        let slice = n * n;
        if out.len() % slice != 0 || out.len() / slice > self.remaining_slices() {
            return Err(VolumeError::Invalid(format!("asked for {} samples of a {n}^3 synthetic volume at slice {}", out.len(), self.z)));
        }
        use rayon::prelude::*;
        let z0 = self.z;
        let this = &*self;
        let at = |i: usize| (i as f64 + 0.5) / n as f64;
        if self.kind == SynthKind::Blobs {
            // Separable: the x factors tabulated once (x-major), the y and z ones per row, the
            // same products as `value`.
            let k = self.blobs.len();
            let fx: Vec<f64> = (0..n).flat_map(|x| this.blobs.iter().map(move |b| blob_axis(b, 0, at(x)))).collect();
            out.par_chunks_mut(n).enumerate().for_each(|(row, s)| {
                let (py, pz) = (at(row % n), at(z0 + row / n));
                let fyz: Vec<f64> = this.blobs.iter().map(|b| blob_axis(b, 1, py) * blob_axis(b, 2, pz)).collect();
                for (x, v) in s.iter_mut().enumerate() {
                    let sum: f64 = fx[k * x..k * x + k].iter().zip(&fyz).map(|(a, b)| a * b).sum();
                    *v = sum.min(1.0) as f32;
                }
            });
            self.z += out.len() / slice;
            return Ok(());
        }
        out.par_chunks_mut(n).enumerate().for_each(|(row, s)| {
            let (y, z) = (row % n, z0 + row / n);
            let (py, pz) = ((y as f64 + 0.5) / n as f64, (z as f64 + 0.5) / n as f64);
            for (x, v) in s.iter_mut().enumerate() {
                *v = this.value([(x as f64 + 0.5) / n as f64, py, pz]) as f32;
            }
        });
        self.z += out.len() / slice;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The tabulated slices are `value` at every voxel centre, bit for bit.
    #[test]
    fn slices_are_the_value_at_every_voxel() {
        for kind in [SynthKind::Blobs, SynthKind::Shells, SynthKind::MarschnerLobb] {
            let n = 19;
            let mut synth = Synth::new(kind, n).unwrap();
            let mut out = vec![0f32; n * n * n];
            synth.read_slices(&mut out[..2 * n * n]).unwrap();
            synth.read_slices(&mut out[2 * n * n..]).unwrap();
            let at = |i: usize| (i as f64 + 0.5) / n as f64;
            for (i, &v) in out.iter().enumerate() {
                let (x, y, z) = (i % n, i / n % n, i / (n * n));
                assert_eq!(v.to_bits(), (synth.value([at(x), at(y), at(z)]) as f32).to_bits(), "{kind:?} at {x},{y},{z}");
            }
            assert!(out.iter().any(|&v| v > 0.1), "{kind:?}: not all empty");
        }
    }
}
