//! Criterion benchmarks of the two hot stages, in voxels per second: the 26-direction
//! attenuation sweep and the splat loop. The scene is procedural (smooth blobs, about a third of
//! the voxels non-empty) so the numbers do not depend on files.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use freevoxel::model::attenuation::{sweep_direction, FreeVoxels};
use freevoxel::model::tf::TransferFunction;
use freevoxel::model::volume::{Volume, VolumeInfo};
use freevoxel::render::camera::Camera;
use freevoxel::render::freevoxel::{render, SplatOptions};

fn blobs(n: usize) -> Volume {
    let c = n as f64;
    let mut data = Vec::with_capacity(n * n * n);
    for z in 0..n {
        for y in 0..n {
            for x in 0..n {
                let (x, y, z) = (x as f64 + 0.5, y as f64 + 0.5, z as f64 + 0.5);
                let g = |cx: f64, cy: f64, cz: f64, r: f64| {
                    (-((x - cx * c).powi(2) + (y - cy * c).powi(2) + (z - cz * c).powi(2)) / (r * c).powi(2)).exp()
                };
                data.push((g(0.5, 0.5, 0.5, 0.3) + 0.8 * g(0.3, 0.6, 0.7, 0.15)) as f32);
            }
        }
    }
    Volume::new(VolumeInfo { dims: [n; 3], spacing: [1.0; 3], origin: [0.0; 3] }, data).unwrap()
}

fn tf() -> TransferFunction {
    TransferFunction {
        colour: vec![[0.0, 0.2, 0.4, 1.0], [1.0, 1.0, 0.8, 0.4]],
        opacity: vec![[0.3, 0.0], [1.2, 0.2]],
        unit: 1.0,
        relative: false,
    }
}

fn attenuation(c: &mut Criterion) {
    let n = 128;
    let vol = blobs(n);
    let ctf = tf().compile(1.0).unwrap();
    let sigma: Vec<f32> = vol.data.iter().map(|&v| ctf.sigma(v as f64) as f32).collect();
    let mut g = c.benchmark_group("attenuation");
    g.sample_size(10);
    g.throughput(Throughput::Elements((n * n * n) as u64));
    g.bench_function(BenchmarkId::new("sweep_one_direction", n), |b| {
        b.iter(|| {
            let mut acc = 0.0;
            sweep_direction(&sigma, &vol.info, [1, -1, 1], |_, t| acc += t[0]);
            acc
        })
    });
    g.bench_function(BenchmarkId::new("build_26_directions", n), |b| b.iter(|| FreeVoxels::build(&vol, &ctf, &|_, _| {}).unwrap().len()));
    g.finish();
}

fn splatting(c: &mut Criterion) {
    let n = 128;
    let vol = blobs(n);
    let ctf = tf().compile(1.0).unwrap();
    let fv = FreeVoxels::build(&vol, &ctf, &|_, _| {}).unwrap();
    let mut g = c.benchmark_group("splat");
    g.sample_size(10);
    g.throughput(Throughput::Elements(fv.len() as u64));
    for (name, persp) in [("orthographic", None), ("perspective", Some(30.0))] {
        let cam = Camera::orbit(&vol.info, 30.0, 20.0, 1.0, persp, 512, 512);
        g.bench_function(BenchmarkId::new(name, "512"), |b| b.iter(|| render(&fv, &cam, &SplatOptions::default(), None).unwrap().counts[0]));
    }
    g.finish();
}

criterion_group!(benches, attenuation, splatting);
criterion_main!(benches);
