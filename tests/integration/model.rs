//! Attenuation and transfer functions on whole volumes.

use crate::util::*;
use freevoxel::model::attenuation::lattice::step_length;
use freevoxel::model::directions;
use freevoxel::testing::tau_direct;

#[test]
fn uniform_translucent_cube_attenuation_matches_the_closed_form() {
    let n = 12;
    let vol = volume([n, n, n], [1.0, 1.0, 1.0], |_, _, _| 1.0);
    let (fv, ctf) = build(&vol, &constant_tf([1.0; 3], 0.2));
    let sigma = ctf.sigma(1.0);
    for d in [[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, 1, 1], [1, -1, 0], [1, 1, 1], [-1, -1, 1]] {
        let di = directions::index_of(d).unwrap();
        for r in 0..fv.len() {
            let c = fv.coord(r);
            let steps = (0..3)
                .filter(|&a| d[a] != 0)
                .map(|a| if d[a] > 0 { n - 1 - c[a] } else { c[a] })
                .min()
                .unwrap();
            // (1 - alpha)^(|delta| * steps): opacity-corrected diagonal steps.
            let want = (1.0f64 - 0.2).powf(step_length(d, [1.0; 3]) * steps as f64);
            let got = (-(fv.tau[di][r] as f64)).exp();
            assert!((got - want).abs() < 1e-6, "{d:?} at {c:?}: {got} vs {want}");
            let _ = sigma;
        }
    }
}

#[test]
fn anisotropic_spacing_scales_step_lengths() {
    let vol = volume([6, 5, 4], [0.5, 1.0, 2.0], |x, y, z| (x + 2.0 * y + 3.0 * z) / 20.0);
    let (fv, _) = build(&vol, &smooth_tf(0.4));
    for d in 0..directions::COUNT {
        for r in 0..fv.len() {
            let want = tau_direct(&fv.sigma_grid, &fv.info, fv.coord(r), directions::DIRECTIONS[d]);
            assert!((fv.tau[d][r] as f64 - want).abs() <= 1e-6 * (1.0 + want));
        }
    }
}

#[test]
fn attenuation_is_monotone_along_a_ray() {
    let vol = blobs(16);
    let (fv, _) = build(&vol, &smooth_tf(0.3));
    let nx = fv.info.dims[0];
    // Along +x, optical depth toward +x falls as x grows.
    let d = directions::index_of([1, 0, 0]).unwrap();
    let mut prev: Option<(usize, [usize; 3], f32)> = None;
    for r in 0..fv.len() {
        let c = fv.coord(r);
        if let Some((_, pc, pt)) = prev {
            if pc[1] == c[1] && pc[2] == c[2] && pc[0] + 1 == c[0] {
                assert!(fv.tau[d][r] <= pt + 1e-6);
            }
        }
        prev = Some((r, c, fv.tau[d][r]));
    }
    let _ = nx;
}
