//! Criterion benchmarks of the two hot stages, in voxels per second: the 26-direction
//! attenuation sweep and the splat loop. The scene is procedural (smooth blobs, about a third of
//! the voxels non-empty) so the numbers do not depend on files.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use freevoxel::model::attenuation::{lattice::sweep_direction, FreeVoxels};
use freevoxel::model::tf::TransferFunction;
use freevoxel::model::volume::{Volume, VolumeInfo};
use freevoxel::render::camera::Camera;
use freevoxel::render::splat::{splat_footprint, splat_footprint_cached, Film, Footprint, PhaseWeights, Scratch, Shape};
use freevoxel::render::{render, SplatOptions};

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

/// One footprint splat alone, as a brick's blocks give them: 32^3 centres on a rotated lattice
/// (neighbours `spacing` pixels apart), one shape for all (an orthographic level), at the
/// kernel widths of a 256^3 volume's blocks in a 512^2, a 1024^2 and a 2048^2 image; weights computed
/// for each splat, and taken from the table of the shape's phases.
fn footprints(c: &mut Criterion) {
    let mut g = c.benchmark_group("footprint");
    g.sample_size(20);
    let n = 32usize;
    g.throughput(Throughput::Elements((n * n * n) as u64));
    // 2048: a level-1 block's kernel at 1024^2 (boxes past 144 weights: 32 phases a pixel).
    for (name, spacing) in [("512", 1.15), ("1024", 2.3), ("2048", 4.6)] {
        let sigma = 0.6 * spacing;
        let (ca, sa, cb, sb) = (0.866f64, 0.5f64, 0.94f64, 0.342f64);
        let (ax, ay) = (spacing * ca, spacing * sa * sb);
        let (bx, by) = (0.0, spacing * cb);
        let (cx, cy) = (-spacing * sa, spacing * ca * sb);
        let shape = Shape::of([sigma * sigma * 1.1, 0.05 * sigma * sigma, sigma * sigma * 0.9]);
        let size = (spacing * n as f64 * 2.2) as usize + 16;
        let mut film = Film::new(size, size);
        let mut scratch = Scratch::default();
        let centres: Vec<(f64, f64)> = (0..n * n * n)
            .map(|i| {
                let (x, y, z) = ((i % n) as f64, ((i / n) % n) as f64, (i / (n * n)) as f64);
                (size as f64 * 0.5 + (x - 16.0) * ax + (y - 16.0) * bx + (z - 16.0) * cx + 0.123, size as f64 * 0.5 + (x - 16.0) * ay + (y - 16.0) * by + (z - 16.0) * cy + 0.377)
            })
            .collect();
        g.bench_function(BenchmarkId::new("splat_footprint", name), |b| {
            b.iter(|| {
                for &(x, y) in &centres {
                    splat_footprint(&mut film, &Footprint::at(x, y, shape), 1.3, [0.3, 0.2, 0.1], &mut scratch);
                }
                film.counts[size * size + size / 2]
            })
        });
        // The orthographic fast path's: weights per phase from the table (filled in the
        // first pass).
        let mut table = PhaseWeights::default();
        g.bench_function(BenchmarkId::new("splat_footprint_cached", name), |b| {
            b.iter(|| {
                for &(x, y) in &centres {
                    splat_footprint_cached(&mut film, &Footprint::at(x, y, shape), 1.3, [0.3, 0.2, 0.1], &mut table, &mut scratch);
                }
                film.counts[size * size + size / 2]
            })
        });
    }
    g.finish();
}

criterion_group!(benches, attenuation, splatting, footprints);
criterion_main!(benches);
