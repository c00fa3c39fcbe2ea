//! Small scenes and helpers shared by the tests.

use freevoxel::model::attenuation::FreeVoxels;
use freevoxel::model::tf::{CompiledTf, TransferFunction};
use freevoxel::model::volume::{Volume, VolumeInfo};

pub fn volume(dims: [usize; 3], spacing: [f64; 3], f: impl Fn(f64, f64, f64) -> f64) -> Volume {
    let mut data = Vec::with_capacity(dims[0] * dims[1] * dims[2]);
    for z in 0..dims[2] {
        for y in 0..dims[1] {
            for x in 0..dims[0] {
                data.push(f(x as f64 + 0.5, y as f64 + 0.5, z as f64 + 0.5) as f32);
            }
        }
    }
    Volume::new(VolumeInfo { dims, spacing, origin: [0.0; 3] }, data).unwrap()
}

/// A smooth scene: three overlapping Gaussian blobs of different density in a box of n^3.
pub fn blobs(n: usize) -> Volume {
    let c = n as f64;
    volume([n, n, n], [1.0; 3], |x, y, z| {
        let g = |cx: f64, cy: f64, cz: f64, r: f64, a: f64| {
            a * (-((x - cx * c).powi(2) + (y - cy * c).powi(2) + (z - cz * c).powi(2)) / (r * c).powi(2)).exp()
        };
        g(0.5, 0.5, 0.5, 0.3, 0.6) + g(0.3, 0.6, 0.7, 0.15, 0.8) + g(0.7, 0.35, 0.3, 0.12, 1.0)
    })
}

/// Colour that varies with the scalar, opacity per unit length rising to `max_alpha`.
pub fn smooth_tf(max_alpha: f64) -> TransferFunction {
    TransferFunction {
        colour: vec![[0.0, 0.2, 0.4, 1.0], [0.5, 1.0, 0.6, 0.2], [1.2, 1.0, 1.0, 0.8]],
        opacity: vec![[0.05, 0.0], [1.2, max_alpha]],
        unit: 1.0,
        relative: false,
    }
}

/// One colour, one opacity everywhere.
pub fn constant_tf(colour: [f64; 3], alpha: f64) -> TransferFunction {
    TransferFunction { colour: vec![[0.0, colour[0], colour[1], colour[2]]], opacity: vec![[0.0, alpha]], unit: 1.0, relative: false }
}

pub fn build(vol: &Volume, tf: &TransferFunction) -> (FreeVoxels, CompiledTf) {
    let tf = tf.compile(vol.info.min_spacing()).unwrap();
    (FreeVoxels::build(vol, &tf, &|_, _| {}).unwrap(), tf)
}

pub fn psnr(a: &[f32], b: &[f32]) -> f64 {
    freevoxel::judge::metrics::psnr(a, b)
}

pub fn max_abs(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs() as f64).fold(0.0, f64::max)
}

pub fn data_file(name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("data").join(name)
}
