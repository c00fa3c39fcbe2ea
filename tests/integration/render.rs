//! The rendering model, pinned: analytic images, order independence, the discrete model along
//! every lattice direction, leakage, lighting and the eye inside the volume.

use crate::util::*;
use freevoxel::judge::{baseline, reference};
use freevoxel::model::attenuation::{lattice::step_length, FreeVoxels};
use freevoxel::model::directions::{self, Lookup};
use freevoxel::model::tf::TransferFunction;
use freevoxel::render::camera::{Camera, Projection};
use freevoxel::render::light::{Light, Lighting};
use freevoxel::render::splat::CUTOFF;
use freevoxel::render::{render, Attenuation, Emission, SplatOptions};
use freevoxel::testing::tau_direct;
use glam::DVec3;

/// Orthographic camera looking along -z at a cube of side n with pixel = voxel, voxel centres
/// on pixel centres, and `margin` pixels around it.
fn aligned_camera(n: usize, margin: usize) -> Camera {
    let size = n + 2 * margin;
    let c = n as f64 / 2.0;
    Camera::look_at(
        DVec3::new(c, c, 4.0 * n as f64),
        DVec3::new(c, c, 0.0),
        DVec3::Y,
        Projection::Orthographic { half_height: size as f64 / 2.0 },
        size,
        size,
    )
    .unwrap()
}

fn opts(lookup: Lookup) -> SplatOptions {
    SplatOptions { attenuation: Attenuation::Lattice(lookup), ..SplatOptions::default() }
}

#[test]
fn uniform_cube_axis_view_equals_the_analytic_image() {
    let n = 16;
    let colour = [1.0, 0.5, 0.25];
    let vol = volume([n, n, n], [1.0; 3], |_, _, _| 1.0);
    let tf = constant_tf(colour, 0.1);
    let (fv, ctf) = build(&vol, &tf);
    let sigma = ctf.sigma(1.0);
    let want = 1.0 - (-sigma * n as f64).exp(); // c * (1 - e^{-sigma n}), n layers of one voxel
    let margin = 4;
    let cam = aligned_camera(n, margin);
    let fv_img = render(&fv, &cam, &opts(Lookup::Nearest), None).unwrap().to_rgb();
    let ref_img = reference::render(&vol, &ctf, &cam, &reference::ReferenceOptions::default());
    let size = n + 2 * margin;
    // Pixels at least the kernel's reach inside the cube's silhouette see whole layers.
    let reach = (CUTOFF * 0.6).ceil() as usize;
    for py in margin + reach..margin + n - reach {
        for px in margin + reach..margin + n - reach {
            for c in 0..3 {
                let i = 3 * (py * size + px) + c;
                let expect = colour[c] * want;
                assert!((fv_img[i] as f64 - expect).abs() < 1e-6, "freevoxel ({px},{py}): {} vs {expect}", fv_img[i]);
                assert!((ref_img[i] as f64 - expect).abs() < 1e-6, "reference ({px},{py}): {} vs {expect}", ref_img[i]);
            }
        }
    }
}

#[test]
fn order_and_thread_count_do_not_change_a_single_bit() {
    let vol = blobs(24);
    let (fv, _) = build(&vol, &smooth_tf(0.3));
    let cam = Camera::orbit(&vol.info, 37.0, -21.0, 1.2, Some(35.0), 64, 48);
    let mut o = opts(Lookup::Interpolate);
    o.lighting = Lighting { lights: vec![Light::from_angles(20.0, 50.0, [1.0, 0.9, 0.8])], ambient: 0.2 };
    o.threads = 1;
    let one = render(&fv, &cam, &o, None).unwrap();
    o.threads = 3;
    let three = render(&fv, &cam, &o, None).unwrap();
    // A fixed pseudo-random permutation of the voxels.
    let mut order: Vec<u32> = (0..fv.len() as u32).collect();
    let mut state = 0x9E3779B97F4A7C15u64;
    for i in (1..order.len()).rev() {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        order.swap(i, (state % (i as u64 + 1)) as usize);
    }
    let shuffled = render(&fv, &cam, &o, Some(&order)).unwrap();
    assert!(one.counts.iter().any(|&c| c > 0));
    assert_eq!(one, three);
    assert_eq!(one, shuffled);
}

/// The discrete model of DESIGN 2, brute force: every voxel, attenuation as a product over the
/// voxels further along the lattice direction, a Gaussian over every pixel of the image.
fn discrete_model(vol: &freevoxel::model::volume::Volume, fv: &FreeVoxels, cam: &Camera, d: usize, kernel: f64) -> Vec<f32> {
    let info = &vol.info;
    let [nx, ny, nz] = info.dims;
    let (w, h) = (cam.width, cam.height);
    let mut img = vec![0f64; w * h * 3];
    let delta = directions::DIRECTIONS[d];
    let l = step_length(delta, info.spacing);
    for z in 0..nz {
        for y in 0..ny {
            for x in 0..nx {
                let i = x + nx * (y + ny * z);
                let sigma = fv.sigma_grid[i] as f64;
                if sigma == 0.0 {
                    continue;
                }
                let mut a_prod = 1.0f64;
                let mut p = [x as i64, y as i64, z as i64];
                loop {
                    for k in 0..3 {
                        p[k] += delta[k] as i64;
                    }
                    if (0..3).any(|k| p[k] < 0 || p[k] >= info.dims[k] as i64) {
                        break;
                    }
                    a_prod *= (-(fv.sigma_grid[p[0] as usize + nx * (p[1] as usize + ny * p[2] as usize)] as f64) * l).exp();
                }
                let centre = DVec3::new(x as f64 + 0.5, y as f64 + 0.5, z as f64 + 0.5);
                let (cx, cy, _) = cam.project(centre);
                // Footprint centres are held to the nearest 1 / PHASES of a pixel.
                let p = freevoxel::render::splat::PHASES as f64;
                let (cx, cy) = ((cx * p + 0.5).floor() / p, (cy * p + 0.5).floor() / p);
                let j = cam.jacobian(centre);
                let var = kernel * kernel;
                let (a, b, c) = (j[0].length_squared() * var, j[0].dot(j[1]) * var, j[1].length_squared() * var);
                let det = a * c - b * b;
                let mut weights = Vec::new();
                let mut total = 0.0;
                for py in -20i64..h as i64 + 20 {
                    for px in -20i64..w as i64 + 20 {
                        let (dx, dy) = (px as f64 + 0.5 - cx, py as f64 + 0.5 - cy);
                        let q = (c * dx * dx - 2.0 * b * dx * dy + a * dy * dy) / det;
                        if q <= CUTOFF * CUTOFF {
                            let wt = (-0.5 * q).exp();
                            total += wt;
                            weights.push((px, py, wt));
                        }
                    }
                }
                let s = cam.scale_at(0.0);
                let alpha = 1.0 - (-sigma).exp();
                // The voxel's colour as classified (over its box: the model starts from c_v).
                let r = fv.active.binary_search(&(i as u32)).expect("a voxel with extinction is active");
                let colour = fv.colour[r].map(|v| v as f64);
                for (px, py, wt) in weights {
                    if px >= 0 && py >= 0 && (px as usize) < w && (py as usize) < h {
                        for k in 0..3 {
                            img[3 * (py as usize * w + px as usize) + k] += colour[k] * alpha * a_prod * s * s * wt / total;
                        }
                    }
                }
            }
        }
    }
    img.into_iter().map(|v| v as f32).collect()
}

#[test]
fn along_each_lattice_direction_freevoxel_is_the_discrete_model() {
    let vol = blobs(14);
    let (fv, ctf) = build(&vol, &smooth_tf(0.3));
    let c = DVec3::splat(7.0);
    for d in 0..directions::COUNT {
        let toward_eye = directions::vector(d).normalize();
        let up = if toward_eye.cross(DVec3::Y).length() > 0.1 { DVec3::Y } else { DVec3::X };
        let cam = Camera::look_at(c + toward_eye * 60.0, c, up, Projection::Orthographic { half_height: 13.0 }, 40, 40).unwrap();
        let model = discrete_model(&vol, &fv, &cam, d, 0.6);
        for lookup in [Lookup::Nearest, Lookup::Interpolate] {
            let img = render(&fv, &cam, &opts(lookup), None).unwrap().to_rgb();
            let err = max_abs(&img, &model);
            assert!(err < 2e-6, "direction {d} {lookup:?}: max error {err}");
        }
        // The stored attenuation is the exact product along the lattice ray.
        for r in (0..fv.len()).step_by(97) {
            let want = tau_direct(&fv.sigma_grid, &fv.info, fv.coord(r), directions::DIRECTIONS[d]);
            assert!((fv.tau[d][r] as f64 - want).abs() < 1e-5 * (1.0 + want));
        }
        // And against the ray caster, the model's reconstruction error stays small.
        let reference = reference::render(&vol, &ctf, &cam, &reference::ReferenceOptions::default());
        let p = psnr(&reference, &model);
        assert!(p > 33.0, "direction {d}: discrete model is {p:.1} dB from the reference");
    }
}

#[test]
fn leakage_alpha_blending_is_worse_than_freevoxel_on_a_uniform_cube() {
    // Paper figure 6: overlapping kernels compound opacity under blending, not under FreeVoxel.
    let n = 20;
    let vol = volume([n, n, n], [1.0; 3], |_, _, _| 1.0);
    let (fv, ctf) = build(&vol, &constant_tf([0.9, 0.8, 0.7], 0.08));
    let cam = Camera::orbit(&vol.info, 0.0, 0.0, 1.0, None, 48, 48);
    let mut o = opts(Lookup::Interpolate);
    o.kernel_sigma = 0.8; // realistically overlapping: neighbours share much of their footprint
    let reference = reference::render(&vol, &ctf, &cam, &reference::ReferenceOptions::default());
    let fv_img = render(&fv, &cam, &o, None).unwrap().to_rgb();
    let blend = baseline::render_blend(&fv, &cam, &o).unwrap();
    // Inside the silhouette, away from its blurred edge (the reconstruction error of any
    // splatter), where layers of kernels overlap.
    let (x0, x1) = (14, 34);
    let inner = |img: &[f32]| -> Vec<f32> {
        (x0..x1).flat_map(|y| (x0..x1).flat_map(move |x| (0..3).map(move |c| 3 * (y * 48 + x) + c))).map(|i| img[i]).collect()
    };
    let (p_fv, p_blend) = (psnr(&inner(&reference), &inner(&fv_img)), psnr(&inner(&reference), &inner(&blend)));
    assert!(p_fv > 40.0 && p_fv > p_blend + 10.0, "freevoxel {p_fv:.1} dB, blend {p_blend:.1} dB");
    // At the centre, where the silhouette is far, the leak is plain: blending is too transparent.
    // FreeVoxel's own error there is the ripple of the kernels' sum over the lattice: 0.0013
    // with exact footprint centres, 0.0040 with centres held to 1/64 pixel (splat::PHASES; every
    // voxel of a column rounds the same way along an axis, the worst case), 0.0021 at 1/256.
    let centre = 3 * (24 * 48 + 24);
    assert!((fv_img[centre] - reference[centre]).abs() < 0.005, "freevoxel {} reference {}", fv_img[centre], reference[centre]);
    assert!(blend[centre] < reference[centre] * 0.99, "blend {} reference {}", blend[centre], reference[centre]);
}

#[test]
fn an_occluder_casts_a_shadow_and_lights_add_up() {
    // A one-voxel floor (z < 1, x < 14) and an opaque block beside it toward +x; a light from
    // +x at 45 degrees puts the floor near x = 10 in the block's shadow. Viewed from +z, floor
    // and block do not overlap.
    let n = 24;
    let scene = |occluder: bool| {
        volume([n, n, n], [1.0; 3], move |x, _y, z| {
            let floor = z < 1.0 && x < 14.0;
            let block = occluder && (18.0..22.0).contains(&x) && z < 14.0;
            if floor || block { 1.0 } else { 0.0 }
        })
    };
    let tf = freevoxel::model::tf::TransferFunction {
        colour: vec![[0.0, 1.0, 1.0, 1.0]],
        opacity: vec![[0.0, 0.0], [0.5, 0.0], [1.0, 0.95]],
        unit: 1.0,
        relative: false,
    };
    let cam = Camera::orbit(&scene(false).info, 0.0, 0.0, 1.0, None, 48, 48);
    let side = Light { toward: DVec3::new(1.0, 0.0, 1.0).normalize(), colour: [1.0; 3] }; // from +x, 45 degrees above the floor
    let top = Light { toward: DVec3::Z, colour: [0.5, 0.25, 0.0] };
    let floor_px = {
        // Pixel over the floor at x = 10 voxels, y = 12.
        let (px, py, _) = cam.project(DVec3::new(10.5, 12.5, 0.5));
        3 * (py as usize * 48 + px as usize)
    };
    let lit = |vol: &freevoxel::model::volume::Volume, lights: Vec<Light>| {
        let (fv, ctf) = build(vol, &tf);
        let lighting = Lighting { lights, ambient: 0.1 };
        let mut o = opts(Lookup::Interpolate);
        o.lighting = lighting.clone();
        let img = render(&fv, &cam, &o, None).unwrap().to_rgb();
        let r = reference::render(vol, &ctf, &cam, &reference::ReferenceOptions { step: 0.5, lighting });
        (img, r)
    };
    let (open_fv, open_ref) = lit(&scene(false), vec![side.clone()]);
    let (shadow_fv, shadow_ref) = lit(&scene(true), vec![side.clone()]);
    for (name, open, shadow) in [("freevoxel", &open_fv, &shadow_fv), ("reference", &open_ref, &shadow_ref)] {
        assert!(shadow[floor_px] < 0.5 * open[floor_px], "{name}: shadowed {} vs open {}", shadow[floor_px], open[floor_px]);
    }
    // Lighting is linear in the lights: both = one + other - ambient alone.
    let vol = scene(true);
    let (both, _) = lit(&vol, vec![side.clone(), top.clone()]);
    let (only_top, _) = lit(&vol, vec![top]);
    let (ambient, _) = lit(&vol, vec![Light { toward: DVec3::Z, colour: [0.0; 3] }]);
    for i in 0..both.len() {
        let sum = shadow_fv[i] + only_top[i] - ambient[i];
        assert!((both[i] - sum).abs() < 1e-5, "pixel {i}: {} vs {}", both[i], sum);
    }
    assert!(both[floor_px] > shadow_fv[floor_px] + 0.05, "the second light adds its share");
}

#[test]
fn eye_inside_the_volume_agrees_with_the_reference() {
    let vol = blobs(32);
    let (fv, ctf) = build(&vol, &smooth_tf(0.08));
    // Eye in the low-density rim, looking at the middle blob, along a lattice axis.
    let eye = DVec3::new(16.0, 16.0, 26.0);
    let cam = Camera::look_at(eye, DVec3::new(16.0, 16.0, 0.0), DVec3::Y, Projection::Perspective { fov_y: 70f64.to_radians() }, 64, 64).unwrap();
    let reference = reference::render(&vol, &ctf, &cam, &reference::ReferenceOptions::default());
    let img = render(&fv, &cam, &opts(Lookup::Interpolate), None).unwrap().to_rgb();
    let oracle = render(&fv, &cam, &SplatOptions { attenuation: Attenuation::Oracle, ..SplatOptions::default() }, None).unwrap().to_rgb();
    let (p, p_oracle) = (psnr(&reference, &img), psnr(&reference, &oracle));
    // Measured 42.3 and 46.0 dB.
    assert!(p > 38.0, "eye inside: freevoxel {p:.1} dB against the reference");
    assert!(p_oracle > 40.0, "eye inside: oracle {p_oracle:.1} dB against the reference");
    // Without the division by A_eye the material behind the eye would darken everything.
    let o = opts(Lookup::Interpolate);
    let ctx = freevoxel::render::FrameContext::new(&fv, &cam, &o).unwrap();
    assert!(ctx.eye_tau.unwrap().iter().any(|&t| t > 0.05));
}

#[test]
fn orthographic_eye_inside_agrees_with_the_reference() {
    let vol = blobs(32);
    let (fv, ctf) = build(&vol, &smooth_tf(0.08));
    // The eye plane cuts the volume at z = 22, looking down -z: the material above it is not seen.
    let cam = Camera::look_at(DVec3::new(16.0, 16.0, 22.0), DVec3::new(16.0, 16.0, 0.0), DVec3::Y, Projection::Orthographic { half_height: 18.0 }, 64, 64).unwrap();
    let reference = reference::render(&vol, &ctf, &cam, &reference::ReferenceOptions::default());
    for att in [Attenuation::Lattice(Lookup::Interpolate), Attenuation::Oracle, Attenuation::Refined] {
        let img = render(&fv, &cam, &SplatOptions { attenuation: att, ..SplatOptions::default() }, None).unwrap().to_rgb();
        let p = psnr(&reference, &img);
        eprintln!("orthographic eye inside, {att:?}: {p:.1} dB");
        assert!(p > 38.0, "{att:?}: {p:.1} dB");
    }
    // Without the division the material above the plane would darken the image.
    let outside = Camera::look_at(DVec3::new(16.0, 16.0, 90.0), DVec3::new(16.0, 16.0, 0.0), DVec3::Y, Projection::Orthographic { half_height: 18.0 }, 64, 64).unwrap();
    let far = render(&fv, &outside, &SplatOptions::default(), None).unwrap().to_rgb();
    let near = render(&fv, &cam, &SplatOptions::default(), None).unwrap().to_rgb();
    assert!(psnr(&far, &near) < 40.0, "cutting the volume must change the image");
}

#[test]
fn off_lattice_views_interpolation_and_oracle_are_close_to_the_reference() {
    let vol = blobs(32);
    let (fv, ctf) = build(&vol, &smooth_tf(0.15));
    let cam = Camera::orbit(&vol.info, 30.0, 0.0, 1.0, None, 64, 64);
    let reference = reference::render(&vol, &ctf, &cam, &reference::ReferenceOptions::default());
    let nearest = render(&fv, &cam, &opts(Lookup::Nearest), None).unwrap().to_rgb();
    let interp = render(&fv, &cam, &opts(Lookup::Interpolate), None).unwrap().to_rgb();
    let oracle = render(&fv, &cam, &SplatOptions { attenuation: Attenuation::Oracle, ..SplatOptions::default() }, None).unwrap().to_rgb();
    let (pn, pi, po) = (psnr(&reference, &nearest), psnr(&reference, &interp), psnr(&reference, &oracle));
    assert!(po > 35.0, "oracle {po:.1} dB");
    assert!(pi > pn, "interpolation {pi:.1} dB should beat nearest {pn:.1} dB at 30 degrees");
    assert!(pn > 20.0);
}

#[test]
fn refined_attenuation_removes_most_of_the_angular_error() {
    // A dense occluder in front of a bright blob, seen 30 degrees off the z axis.
    let n = 48;
    let vol = volume([n, n, n], [1.0; 3], |x, y, z| {
        let blob = 0.7 * (-((x - 24.0).powi(2) + (y - 24.0).powi(2) + (z - 14.0).powi(2)) / 60.0).exp();
        let wall = if (30.0..36.0).contains(&z) && (x - 20.0).abs() < 9.0 { 1.1 } else { 0.0 };
        blob + wall
    });
    let (fv, ctf) = build(&vol, &smooth_tf(0.6));
    let cam = Camera::orbit(&vol.info, 30.0, 10.0, 1.0, None, 72, 72);
    let reference = reference::render(&vol, &ctf, &cam, &reference::ReferenceOptions::default());
    let interp = render(&fv, &cam, &opts(Lookup::Interpolate), None).unwrap().to_rgb();
    let refined = render(&fv, &cam, &SplatOptions { attenuation: Attenuation::Refined, ..SplatOptions::default() }, None).unwrap().to_rgb();
    let oracle = render(&fv, &cam, &SplatOptions { attenuation: Attenuation::Oracle, ..SplatOptions::default() }, None).unwrap().to_rgb();
    let (pi, pr, po) = (psnr(&reference, &interp), psnr(&reference, &refined), psnr(&reference, &oracle));
    eprintln!("interpolated {pi:.1} dB, refined {pr:.1} dB, oracle {po:.1} dB");
    assert!(pr > pi + 3.0, "refined {pr:.1} dB against interpolated {pi:.1} dB");
    // Along a lattice direction it is the stored attenuation.
    let axis = Camera::orbit(&vol.info, 0.0, 0.0, 1.0, None, 48, 48);
    let a = render(&fv, &axis, &opts(Lookup::Interpolate), None).unwrap().to_rgb();
    let b = render(&fv, &axis, &SplatOptions { attenuation: Attenuation::Refined, ..SplatOptions::default() }, None).unwrap().to_rgb();
    assert!(max_abs(&a, &b) < 1e-5);
    // Perspective (a fan of rays through the eye), the eye inside, and lights off the
    // lattice: the refined image stays within 1 dB of the oracle's.
    let lit = Lighting { lights: vec![Light::from_angles(35.0, -25.0, [1.0, 0.9, 0.8])], ambient: 0.2 };
    let inside = Camera::look_at(DVec3::new(26.0, 22.0, 40.0), DVec3::new(22.0, 24.0, 10.0), DVec3::Y, Projection::Perspective { fov_y: 1.0 }, 64, 64).unwrap();
    for (name, cam, lighting) in [
        ("perspective", Camera::orbit(&vol.info, 30.0, 10.0, 1.0, Some(30.0), 64, 64), Lighting::default()),
        ("eye inside", inside, Lighting::default()),
        ("lit", Camera::orbit(&vol.info, 0.0, 0.0, 1.0, None, 64, 64), lit),
    ] {
        let with = |attenuation| SplatOptions { attenuation, lighting: lighting.clone(), ..SplatOptions::default() };
        let reference = reference::render(&vol, &ctf, &cam, &reference::ReferenceOptions { lighting: lighting.clone(), ..reference::ReferenceOptions::default() });
        let p = |a| psnr(&reference, &render(&fv, &cam, &with(a), None).unwrap().to_rgb());
        let (pi, pr, po) = (p(Attenuation::Lattice(Lookup::Interpolate)), p(Attenuation::Refined), p(Attenuation::Oracle));
        eprintln!("{name}: interpolated {pi:.1} dB, refined {pr:.1} dB, oracle {po:.1} dB");
        assert!(pr > po - 1.0, "{name}: interpolated {pi:.1} dB, refined {pr:.1} dB, oracle {po:.1} dB");
        // With the eye inside, and lit, this scene's error is mostly reconstruction (the
        // oracle too is at or below the stored directions there).
        if name == "perspective" {
            assert!(pr > pi + 3.0, "{name}: interpolated {pi:.1} dB, refined {pr:.1} dB");
        }
    }
}

#[test]
fn shared_perspective_footprint_shapes_keep_every_block_s_energy_and_stay_close_to_exact_ones() {
    // Far off (8 degrees), blocks share their tile's footprint shape; each keeps its own
    // centre and area, so the image's total is the exact shapes' to rounding, and the image
    // differs from theirs far below the splatting's error against the reference.
    let vol = blobs(48);
    let (fv, ctf) = build(&vol, &smooth_tf(0.3));
    for (az, el) in [(30.0, 20.0), (-140.0, -35.0)] {
        let cam = Camera::orbit(&vol.info, az, el, 0.8, Some(8.0), 96, 96);
        let refined = SplatOptions { attenuation: Attenuation::Refined, ..SplatOptions::default() };
        let shared = render(&fv, &cam, &refined, None).unwrap();
        let exact = render(&fv, &cam, &SplatOptions { exact_shapes: true, ..refined.clone() }, None).unwrap();
        assert!(shared != exact, "the tiles' shapes were not shared");
        let total = |f: &freevoxel::render::splat::Film| f.counts.iter().map(|&c| c as f64).sum::<f64>();
        let (ts, te) = (total(&shared), total(&exact));
        assert!((ts / te - 1.0).abs() < 1e-9, "energy {ts} against {te}");
        let (s, e) = (shared.to_rgb(), exact.to_rgb());
        let reference = reference::render(&vol, &ctf, &cam, &reference::ReferenceOptions::default());
        let (between, to_ref) = (psnr(&e, &s), psnr(&reference, &e));
        eprintln!("view {az},{el}: shared against exact {between:.1} dB; exact against the reference {to_ref:.1} dB");
        assert!(between > to_ref + 20.0, "shared against exact {between:.1} dB, exact against the reference {to_ref:.1} dB");
    }
}

#[test]
fn classifying_over_each_voxel_s_box_brings_a_thin_shell_closer_to_the_ray_caster() {
    // A ball whose scalar is its radius, under a TF that makes a shell of it, 0.6 voxels thick
    // at radius 9.3: classified at their centres, only the voxels whose centres fall in the
    // shell hold it, in rings and holes; classified over their boxes, each voxel takes the part
    // of the shell its box holds.
    let n = 28;
    let c = n as f64 / 2.0;
    let vol = volume([n, n, n], [1.0; 3], |x, y, z| ((x - c).powi(2) + (y - c).powi(2) + (z - c).powi(2)).sqrt());
    let tf = TransferFunction { colour: vec![[0.0, 1.0, 0.8, 0.6], [20.0, 0.6, 0.8, 1.0]], opacity: vec![[9.0, 0.0], [9.3, 0.5], [9.6, 0.0]], unit: 1.0, relative: false };
    let ctf = tf.compile(1.0).unwrap();
    let cam = Camera::orbit(&vol.info, 25.0, 35.0, 1.0, None, 96, 96);
    let reference = reference::render(&vol, &ctf, &cam, &reference::ReferenceOptions::default());
    let db = |samples: usize| {
        let fv = FreeVoxels::build_classified(&vol, &ctf, samples, &|_, _| {}).unwrap();
        psnr(&reference, &render(&fv, &cam, &SplatOptions::default(), None).unwrap().to_rgb())
    };
    let (centre, boxed, finer) = (db(1), db(2), db(4));
    // Measured 25.87, 28.53 and 28.54 dB.
    assert!(boxed > centre + 2.0, "centre {centre:.2} dB, 2 samples an axis {boxed:.2} dB");
    assert!(finer > centre + 2.0, "centre {centre:.2} dB, 4 samples an axis {finer:.2} dB");
}

/// DESIGN 2 asks that a uniform medium splat as it ray-casts from every view. With the paper's
/// emission (opacity over one voxel edge) that holds along the axes and for thin media only:
/// off the axes the true-ray depths step `l = s / max|d|` at a time, a layer of voxels every
/// step, and a dense medium comes out too bright. Chord emission (opacity over the step) is
/// exact where the light leaves through the faces across the dominant axis, as at the image
/// centre here (a cube with sharp faces, so that classification over each voxel's box and the
/// ray caster's transfer function after interpolation see the same medium), and so is facing
/// there.
#[test]
fn chord_and_facing_emission_render_a_dense_uniform_cube_as_the_ray_caster_does_off_the_axes() {
    let (n, pad) = (48usize, 4.0);
    let inside = |c: f64| c > pad && c < n as f64 - pad;
    let vol = volume([n, n, n], [1.0; 3], |x, y, z| if inside(x) && inside(y) && inside(z) { 1.0 } else { 0.0 });
    // Opacity 0.6 a voxel (sigma s = 0.92) in the cube.
    let tf = TransferFunction { colour: vec![[0.0, 1.0, 1.0, 1.0]], opacity: vec![[0.0, 0.0], [0.5, 0.0], [0.5001, 0.6], [1.0, 0.6]], unit: 1.0, relative: false };
    let (fv, ctf) = build(&vol, &tf);
    let size = 64;
    // The mean of the central 8x8 pixels (red).
    let centre = |img: &[f32]| {
        let mut t = 0.0;
        for y in size / 2 - 4..size / 2 + 4 {
            for x in size / 2 - 4..size / 2 + 4 {
                t += img[3 * (y * size + x)] as f64;
            }
        }
        t / 64.0
    };
    // The paper's emission is too bright by the layer model's (l / s) a / (1 - e^{-sigma l}),
    // a = 1 - e^{-sigma s}: 9% at 30,20, 16% at 45 degrees about y, 30% along the diagonal.
    for (az, el) in [(30.0, 20.0), (45.0, 0.0), (45.0, 35.264)] {
        let cam = Camera::orbit(&vol.info, az, el, 1.0, None, size, size);
        let want = centre(&reference::render(&vol, &ctf, &cam, &reference::ReferenceOptions::default()));
        let with = |emission| centre(&render(&fv, &cam, &SplatOptions { attenuation: Attenuation::Refined, emission, ..SplatOptions::default() }, None).unwrap().to_rgb());
        let (voxel, chord) = (with(Emission::Voxel) / want, with(Emission::Chord) / want);
        let d = cam.forward.abs();
        let l = 1.0 / d.x.max(d.y).max(d.z);
        let sigma = ctf.sigma(1.0);
        let excess = l * (1.0 - (-sigma).exp()) / (1.0 - (-sigma * l).exp());
        assert!(want > 0.99, "{az},{el}: the cube is all but opaque at the centre ({want})");
        assert!((voxel / excess - 1.0).abs() < 0.015, "{az},{el}: paper's emission {voxel:.4} of the reference, the layer model says {excess:.4}");
        assert!(excess > 1.08, "{az},{el}: {excess}");
        assert!((chord - 1.0).abs() < 0.012, "{az},{el}: chord emission {chord:.4} of the reference");
        // Facing: chord where the cube's faces (and its flat inside) face the dominant axis.
        let facing = with(Emission::Facing) / want;
        assert!((facing - 1.0).abs() < 0.012, "{az},{el}: facing emission {facing:.4} of the reference");
        // The oracle's faces diagnostic: each front face's light with its own marched depth
        // (off the lattice: along it the faces' marched rays meet voxel boundaries head on, and
        // it is over by up to 9% at 45,0 and along the diagonal).
        if (az, el) == (30.0, 20.0) {
            let faces = centre(&render(&fv, &cam, &SplatOptions { attenuation: Attenuation::Oracle, emission: Emission::Faces, ..SplatOptions::default() }, None).unwrap().to_rgb()) / want;
            assert!((faces - 1.0).abs() < 0.012, "{az},{el}: faces emission {faces:.4} of the reference");
        }
    }
    // Faces needs marched depths.
    let cam = Camera::orbit(&vol.info, 30.0, 20.0, 1.0, None, 16, 16);
    let err = render(&fv, &cam, &SplatOptions { attenuation: Attenuation::Refined, emission: Emission::Faces, ..SplatOptions::default() }, None).unwrap_err();
    assert!(err.to_string().contains("--method oracle"), "{err}");
}
