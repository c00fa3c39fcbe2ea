use crate::model::attenuation::lattice::ShearedSweep;
use crate::model::attenuation::lattice::rational_step_length;
use crate::model::attenuation::lattice::step_length;
use crate::model::attenuation::lattice::sweep_rational;
use crate::testing::tau_direct;
use crate::testing::tau_direct_rational;
use super::*;

fn grid(dims: [usize; 3], f: impl Fn(usize, usize, usize) -> f32) -> (Vec<f32>, VolumeInfo) {
    let info = VolumeInfo { dims, spacing: [1.0, 0.8, 1.5], origin: [0.0; 3] };
    let mut v = Vec::new();
    for z in 0..dims[2] {
        for y in 0..dims[1] {
            for x in 0..dims[0] {
                v.push(f(x, y, z));
            }
        }
    }
    (v, info)
}

#[test]
fn sweep_equals_direct_march_for_every_direction() {
    let (sigma, info) = grid([7, 5, 6], |x, y, z| ((x * 31 + y * 17 + z * 7) % 11) as f32 * 0.03);
    for (di, d) in directions::DIRECTIONS.iter().enumerate() {
        let [nx, ny, _] = info.dims;
        sweep_direction(&sigma, &info, *d, |z, t| {
            for y in 0..ny {
                for x in 0..nx {
                    let want = tau_direct(&sigma, &info, [x, y, z], *d);
                    assert!((t[x + nx * y] - want).abs() < 1e-12, "dir {di} at ({x},{y},{z})");
                }
            }
        });
    }
}

/// The sheared sweep gives the dense sweep's optical depths bit for bit, at every voxel
/// with material, for every unit direction of every set and grids thin in any axis.
#[test]
fn the_sheared_sweep_gives_the_dense_sweep_s_bits() {
    use crate::model::directions::Set;
    let mut checked = 0;
    for dims in [[7, 5, 6], [1, 4, 3], [5, 1, 4], [6, 3, 1], [2, 9, 5]] {
        // Sparse material: about a third of the voxels, some whole rows and slices empty.
        let (sigma, info) = grid(dims, |x, y, z| {
            let h = (x * 31 + y * 17 + z * 7 + x * y * 3) % 13;
            if h < 5 && y != 1 && z != 2 { 0.05 + h as f32 * 0.11 } else { 0.0 }
        });
        let [nx, ny, nz] = dims;
        let slice = nx * ny;
        for m in 1..=crate::model::directions::MAX_ORDER {
            for &d in Set::of_order(m).unwrap().vectors() {
                let Some(mut sheared) = ShearedSweep::rational(d, m, &info) else { continue };
                let mut dense = vec![0.0; slice * nz];
                sweep_rational(&sigma, &info, d, m, |z, t| dense[z * slice..(z + 1) * slice].copy_from_slice(t));
                let mut tau = Vec::new();
                for z in sheared.z_order() {
                    let idx: Vec<usize> = (0..slice).filter(|&i| sigma[z * slice + i] > 0.0).collect();
                    let xs: Vec<u32> = idx.iter().map(|&i| (i % nx) as u32).collect();
                    let ys: Vec<u32> = idx.iter().map(|&i| (i / nx) as u32).collect();
                    let s: Vec<f32> = idx.iter().map(|&i| sigma[z * slice + i]).collect();
                    sheared.step(z, &xs, &ys, &s, &mut tau);
                    for (j, &i) in idx.iter().enumerate() {
                        assert_eq!(tau[j].to_bits(), dense[z * slice + i].to_bits(), "d {d:?} m {m} dims {dims:?} voxel {i} slice {z}");
                        checked += 1;
                    }
                }
            }
        }
    }
    assert!(checked > 1000);
    // Only unit steps are sheared: the paper's 26 all are.
    let info = grid([2, 2, 2], |_, _, _| 0.0).1;
    assert!(directions::DIRECTIONS.iter().all(|&d| ShearedSweep::rational(d, 1, &info).is_some()));
    assert!(ShearedSweep::rational([2, 1, 0], 2, &info).is_none());
}

#[test]
fn denser_sets_sweep_like_the_direct_march() {
    use crate::model::directions::Set;
    let (sigma, info) = grid([7, 5, 6], |x, y, z| ((x * 31 + y * 17 + z * 7) % 11) as f32 * 0.03);
    let [nx, ny, _] = info.dims;
    for m in 1..=crate::model::directions::MAX_ORDER {
        let set = Set::of_order(m).unwrap();
        for (di, &d) in set.vectors().iter().enumerate() {
            let mut seen = 0;
            sweep_rational(&sigma, &info, d, m, |z, t| {
                seen += 1;
                for y in 0..ny {
                    for x in 0..nx {
                        let want = tau_direct_rational(&sigma, &info, [x, y, z], d, m);
                        assert!((t[x + nx * y] - want).abs() < 1e-9, "order {m} dir {di} {d:?} at ({x},{y},{z}): {} vs {want}", t[x + nx * y]);
                    }
                }
            });
            assert_eq!(seen, 6);
        }
    }
    // Order 1 through the twin is the paper's march.
    for d in directions::DIRECTIONS {
        assert!((tau_direct_rational(&sigma, &info, [3, 2, 4], d, 1) - tau_direct(&sigma, &info, [3, 2, 4], d)).abs() < 1e-12);
    }
}

#[test]
fn a_fractional_ray_through_a_uniform_medium_counts_its_samples() {
    // A ray of (2, 1, 0) / 2 through a uniform medium takes one sample per voxel of x;
    // while it stays inside, each sample is the medium's.
    let n = 12;
    let s = 0.1f32;
    let (sigma, mut info) = grid([n, n, n], |_, _, _| s);
    info.spacing = [1.0, 2.0, 0.5];
    for (d, m) in [([2i32, 1, 0], 2usize), ([-3, 1, 2], 3), ([1, -2, 4], 4), ([3, 3, -1], 3), ([4, 2, 2], 4)] {
        let a = (0..3).max_by_key(|&k| (d[k].abs(), k)).unwrap();
        let l = rational_step_length(d, m, info.spacing);
        let mut checked = 0;
        sweep_rational(&sigma, &info, d, m, |z, tau| {
            for y in 0..n {
                for x in 0..n {
                    let v = [x, y, z];
                    let steps = if d[a] > 0 { n - 1 - v[a] } else { v[a] };
                    let end = |k: usize| v[k] as f64 + d[k] as f64 / m as f64 * steps as f64;
                    if (0..3).all(|k| end(k) >= 0.0 && end(k) <= (n - 1) as f64) {
                        let want = s as f64 * l * steps as f64;
                        assert!((tau[x + n * y] - want).abs() < 1e-9, "{d:?}/{m} at {v:?}: {} vs {want}", tau[x + n * y]);
                        checked += 1;
                    }
                }
            }
        });
        assert!(checked > 100, "{d:?}: only {checked} voxels checked");
    }
}

#[test]
fn uniform_cube_has_closed_form_attenuation() {
    let n = 9;
    let s = 0.2f32;
    let (sigma, mut info) = grid([n, n, n], |_, _, _| s);
    info.spacing = [1.0; 3];
    for d in [[0, 0, 1], [1, 0, 0], [1, 1, 0], [-1, 1, 1], [0, -1, -1]] {
        sweep_direction(&sigma, &info, d, |z, t| {
            for y in 0..n {
                for x in 0..n {
                    // Voxels strictly further along d before leaving the cube.
                    let c = [x, y, z];
                    let steps = (0..3)
                        .map(|a| match d[a] {
                            1 => n - 1 - c[a],
                            -1 => c[a],
                            _ => usize::MAX,
                        })
                        .min()
                        .unwrap();
                    let l = step_length(d, info.spacing);
                    let want = (-(s as f64) * l * steps as f64).exp();
                    let got = (-t[x + n * y]).exp();
                    assert!((got - want).abs() < 1e-6, "{d:?} at {c:?}: {got} vs {want}");
                }
            }
        });
    }
}
