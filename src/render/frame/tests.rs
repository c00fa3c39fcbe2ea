use crate::model::attenuation::refined::{Grid, Sweep, Toward};
use crate::render::emission::{chord_gain, layer_gain};
use crate::render::geometry::voxel_centre;
use super::*;

#[test]
fn a_gathered_block_field_reads_what_reading_cell_by_cell_does() {
    // Cells inside, on the edges and past the end of every axis (padding blocks), in a
    // brick's order and in a scattered one.
    let dims = [7, 5, 4];
    let data: Vec<f32> = (0..7 * 5 * 4).map(|i| (i as f32 * 0.37).sin() + 1.5).collect();
    let field = BlockField { data: &data, dims, origin: [0; 3] };
    let brick: Vec<[usize; 3]> = (0..8).flat_map(|z| (0..8).flat_map(move |y| (0..8).map(move |x| [x, y, z]))).collect();
    let scattered: Vec<[usize; 3]> = (0..200).map(|i| [(i * 7) % 9, (i * 3) % 6, (i * 5) % 5]).collect();
    for cells in [brick, scattered] {
        let mut got = vec![f32::NAN; 3];
        field.gather(cells.iter().copied(), &mut got);
        let want: Vec<u32> = cells.iter().map(|&g| field.at(g).to_bits()).collect();
        assert_eq!(got.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), want);
    }
}

#[test]
fn finer_blocks_read_a_coarse_field_half_a_step_behind_and_see_the_shadow_of_their_own_cell() {
    // A dense sheet one voxel thick in front of fainter material, seen obliquely: the depth
    // of each material voxel swept on the voxels is the truth; swept on cells of 2 voxels
    // (the mean extinction of 8) and read at the voxel's own point, it misses part of the
    // sheet in front of it within its cell; read half a step behind, the mean error is
    // smaller (by about a sixth here: the coarse cells still smear the sheet).
    let n = 32;
    let mut sigma = vec![0f32; n * n * n];
    let at = |x: usize, y: usize, z: usize| x + n * (y + n * z);
    for z in 4..28 {
        for y in 4..28 {
            sigma[at(11, y, z)] = 3.0;
            for x in 12..16 {
                sigma[at(x, y, z)] = 0.2;
            }
        }
    }
    let m = n / 2;
    let mut coarse = vec![0f32; m * m * m];
    for z in 0..n {
        for y in 0..n {
            for x in 0..n {
                coarse[x / 2 + m * (y / 2 + m * (z / 2))] += sigma[at(x, y, z)] / 8.0;
            }
        }
    }
    for toward in [DVec3::new(-1.0, 0.3, 0.2), DVec3::new(-1.0, -0.6, 0.5), DVec3::new(-0.7, 0.7, 0.1)] {
        let toward = toward.normalize();
        let fine = Sweep::new(Grid::new(&sigma, [n; 3], [1.0; 3]), Toward::Direction(toward)).run();
        let field = Sweep::new(Grid::new(&coarse, [m; 3], [2.0; 3]), Toward::Direction(toward)).run();
        let (mut plain, mut shifted, mut count) = (0.0, 0.0, 0);
        for z in 8..24 {
            for y in 8..24 {
                for x in 11..16 {
                    let p = DVec3::new(x as f64 + 0.5, y as f64 + 0.5, z as f64 + 0.5);
                    let truth = fine.data[at(x, y, z)] as f64;
                    plain += (field.sample(p / 2.0) - truth).abs();
                    shifted += (field.sample(fine_sample_point(p, 1.0, 2.0, toward) / 2.0) - truth).abs();
                    count += 1;
                }
            }
        }
        let (plain, shifted) = (plain / count as f64, shifted / count as f64);
        assert!(shifted < 0.9 * plain, "{toward}: mean error {shifted} shifted against {plain}");
    }
    // Blocks of the cells' size or coarser read their own point.
    let p = DVec3::new(3.5, 2.5, 1.5);
    assert_eq!(fine_sample_point(p, 2.0, 2.0, DVec3::X), p);
    assert_eq!(fine_sample_point(p, 4.0, 2.0, DVec3::X), p);
    assert_eq!(fine_sample_point(p, 1.0, 2.0, DVec3::ZERO), p);
}

#[test]
fn the_chord_gain_is_one_along_an_axis_and_for_thin_media_and_is_the_step_s_opacity() {
    // Steps: an axis, a face diagonal, the body diagonal; anisotropic spacing takes the
    // dominant axis in index space.
    let step = |spacing, w| RayGeometry::along(spacing, w).step;
    let iso = [1.0; 3];
    assert!((step(iso, DVec3::Z) - 1.0).abs() < 1e-12);
    assert!((step(iso, DVec3::new(1.0, 0.0, -1.0)) - 2f64.sqrt()).abs() < 1e-12);
    assert!((step(iso, DVec3::new(2.0, 2.0, 2.0)) - 3f64.sqrt()).abs() < 1e-12);
    // World (1, 1, 0) with x spacing 2: index (0.5, 1, 0), a step of one y voxel.
    assert!((step([2.0, 1.0, 1.0], DVec3::new(1.0, 1.0, 0.0)) - 2f64.sqrt()).abs() < 1e-12);
    for edge in [0.5, 1.0, 2.0] {
        assert_eq!(chord_gain(1.3 / edge, edge, edge), 1.0);
        assert_eq!(chord_gain(0.0, edge, 1.7 * edge), 1.0);
        assert!((chord_gain(1e-9, edge, 1.7 * edge) - 1.0).abs() < 1e-8);
        for sigma_s in [0.1, 0.9, 4.0] {
            let (sigma, l) = (sigma_s / edge, 1.4 * edge);
            let g = chord_gain(sigma, edge, l);
            let want = (edge / l) * (1.0 - (-sigma * l).exp()) / (1.0 - (-sigma * edge).exp());
            assert!((g - want).abs() < 1e-12 && g < 1.0, "{g} vs {want}");
        }
    }
}

#[test]
fn the_facing_gain_is_chord_s_through_the_dominant_faces_and_none_through_the_others() {
    let spacing = [1.0; 3];
    // Toward the viewer mostly along z: z dominant.
    let ray = RayGeometry::along(spacing, DVec3::new(0.5, 0.3, 0.8));
    assert_eq!(ray.axis, 2);
    assert!((ray.toward.length() - 1.0).abs() < 1e-12 && (ray.step - DVec3::new(0.5, 0.3, 0.8).length() / 0.8).abs() < 1e-12);
    // Dense (sigma s = 2): across x the layer model's value passes the paper's.
    let (sigma, edge) = (2.0, 1.0);
    let chord = emission_gain(Emission::Chord, sigma, edge, &ray, || DVec3::ZERO);
    assert!(chord < 0.97 && chord == chord_gain(sigma, edge, ray.step));
    let facing = |n: DVec3| emission_gain(Emission::Facing, sigma, edge, &ray, || n);
    assert!((facing(DVec3::Z) - chord).abs() < 1e-15);
    assert!((facing(-DVec3::Z) - chord).abs() < 1e-15);
    assert_eq!(facing(DVec3::ZERO), chord);
    // Across x the layers lie 1.6 steps apart: the layer model's value is over the
    // paper's, which it keeps; thinner, it is under it, and taken.
    assert!(layer_gain(sigma, edge, ray.layers[0], ray.step) > 1.0);
    let thin = layer_gain(0.9, edge, ray.layers[0], ray.step);
    assert!(thin < 1.0 && (emission_gain(Emission::Facing, 0.9, edge, &ray, || DVec3::X) - thin).abs() < 1e-15);
    assert_eq!(facing(DVec3::X), 1.0);
    // Half the projected staircase across z: halfway.
    let n = DVec3::new(0.8 / 0.5, 0.0, 1.0).normalize();
    assert!((facing(n) - (1.0 + chord) / 2.0).abs() < 1e-12);
    // A tie (45 degrees about y): both faces are the dominant axis's.
    let tie = RayGeometry::along(spacing, DVec3::new(1.0, 0.0, 1.0));
    let chord = chord_gain(sigma, edge, tie.step);
    for n in [DVec3::X, DVec3::Z, DVec3::new(1.0, 0.0, 1.0).normalize()] {
        assert!((emission_gain(Emission::Facing, sigma, edge, &tie, || n) - chord).abs() < 1e-12);
    }
    assert_eq!(layer_gain(sigma, edge, f64::INFINITY, 1.0), f64::INFINITY);
    // Thin slices along the view (anisotropic): the dominant axis's step is shorter than
    // the voxel's edge and chord brightens; facing keeps it unheld there.
    let thin = RayGeometry::along([1.0, 1.0, 0.25], DVec3::new(0.3, 0.2, 1.0));
    let edge = 0.25f64.cbrt();
    assert!(thin.axis == 2 && thin.step < edge);
    let chord = chord_gain(sigma, edge, thin.step);
    assert!(chord > 1.0 && (emission_gain(Emission::Facing, sigma, edge, &thin, || DVec3::Z) - chord).abs() < 1e-12);
    for mode in [Emission::Voxel, Emission::Faces] {
        assert_eq!(emission_gain(mode, sigma, edge, &ray, || DVec3::Z), 1.0);
    }
}

#[test]
fn powers_of_two_are_recognised_and_nothing_else() {
    assert_eq!([1.0, 2.0, 4.0, 1024.0, 2f64.powi(40)].map(power_of_two), [Some(0), Some(1), Some(2), Some(10), Some(40)]);
    assert!([0.5, 3.0, 0.0, -2.0, 1.5, f64::INFINITY, f64::NAN].iter().all(|&x| power_of_two(x).is_none()));
}

#[test]
fn a_reused_field_equals_one_swept_into_fresh_memory_cell_for_cell() {
    // Each frame sweeps into the buffers the frame before left: orthographic along one
    // slice axis, the same axis from another direction (reused unzeroed), another axis, a
    // perspective fan, the first axis again. Sparse material, so that most cells are not
    // asked for: every cell must still be what a sweep into zeroed memory gives (reusing
    // the first field unzeroed for the third view leaves values in the gap).
    let info = VolumeInfo { dims: [30, 26, 22], spacing: [1.0, 0.9, 1.1], origin: [0.0; 3] };
    let grid: Vec<f32> = (0..30 * 26 * 22)
        .map(|i| {
            let v = [i % 30, (i / 30) % 26, i / 780];
            let r2 = |c: [f64; 3], r: f64| (0..3).map(|a| (v[a] as f64 - c[a]).powi(2)).sum::<f64>() < r * r;
            // Two blobs on the same x rows: a sweep whose rows run along x asks for the gap
            // between them, one whose rows run along y does not.
            if r2([7.0, 12.0, 11.0], 4.0) || r2([22.0, 12.0, 11.0], 4.0) { 0.05 + (i % 7) as f32 * 0.02 } else { 0.0 }
        })
        .collect();
    let opts = SplatOptions { attenuation: Attenuation::Refined, ..SplatOptions::default() };
    let views = [(20.0, 30.0, None), (28.0, 24.0, None), (85.0, 10.0, None), (40.0, 15.0, Some(40.0)), (70.0, 25.0, Some(30.0)), (15.0, 35.0, None)];
    let near = crate::model::attenuation::refined::tests::near_material(&grid, info.dims);
    let mut spare: Vec<SpareField> = Vec::new();
    // The grid's spans, kept across the frames as the pipeline keeps them.
    let spans = crate::model::attenuation::refined::GridSpans::default();
    let mut reused_clean = Vec::new();
    for (i, (az, el, persp)) in views.into_iter().enumerate() {
        let cam = Camera::orbit(&info, az, el, 1.0, persp, 48, 48);
        let mut probe = FrameContext::for_volume(&info, &cam, &opts, Set::PAPER, &|_| 0.0).unwrap();
        probe.refine(&grid, info.dims, 1.0, 0);
        let tag = probe.field_tags[0];
        if spare.iter().any(|f| f.1 == tag) {
            reused_clean.push(i);
        }
        let mut ctx = FrameContext::for_volume(&info, &cam, &opts, Set::PAPER, &|_| 0.0).unwrap();
        ctx.refine_reusing(&grid, info.dims, 1.0, 0, &mut spare, &spans);
        let mut fresh = FrameContext::for_volume(&info, &cam, &opts, Set::PAPER, &|_| 0.0).unwrap();
        fresh.refine(&grid, info.dims, 1.0, 0);
        let (a, b) = (&ctx.refined.as_ref().unwrap().0.levels[0].data, &fresh.refined.as_ref().unwrap().0.levels[0].data);
        // The cells a frame reads: near material (a reused perspective buffer may hold an
        // earlier eye's depths elsewhere; an orthographic one holds zeros there).
        let read = |k: usize| persp.is_none() || near[k];
        assert!((0..a.len()).all(|k| !read(k) || a[k].to_bits() == b[k].to_bits()), "view {az},{el}: a reused field differs from a fresh one");
        spare = ctx.into_fields();
        assert_eq!(spare.len(), 1);
    }
    assert_eq!(reused_clean, [1, 4], "the second view (the first one's axis) and the second perspective view reuse their fields unzeroed, and no other");
}

#[test]
fn blocks_read_their_refined_depths_from_the_field_s_cells_as_sampled() {
    // Levels 0 and 1 of the field, a brick inside and one over the far edge, orthographic
    // and perspective; with the eye plane cutting the volume nothing is read at once.
    let info = VolumeInfo { dims: [20, 17, 13], spacing: [1.0, 0.8, 1.2], origin: [0.0; 3] };
    let grid: Vec<f32> = (0..20 * 17 * 13).map(|i| ((i * 29) % 7) as f32 * 0.03).collect();
    let opts = SplatOptions { attenuation: Attenuation::Refined, ..SplatOptions::default() };
    for perspective in [None, Some(40.0)] {
        let cam = Camera::orbit(&info, 33.0, 21.0, 1.0, perspective, 64, 64);
        let mut ctx = FrameContext::for_volume(&info, &cam, &opts, Set::PAPER, &|_| 0.0).unwrap();
        ctx.refine(&grid, info.dims, 1.0, 2);
        let b = 8;
        for (scale, origin) in [(1.0, [8usize, 0, 8]), (1.0, [16, 16, 8]), (2.0, [0, 8, 0])] {
            let field = ctx.refined_block_field(scale).expect("blocks on the field's cells");
            for i in 0..b * b * b {
                let g = [origin[0] + i % b, origin[1] + (i / b) % b, origin[2] + i / (b * b)];
                let level_dims = info.dims.map(|n| (n as f64 / scale).ceil() as usize);
                if (0..3).any(|a| g[a] >= level_dims[a]) {
                    assert_eq!(field.at(g), 0.0);
                    continue;
                }
                let centre = DVec3::new(g[0] as f64 + 0.5, g[1] as f64 + 0.5, g[2] as f64 + 0.5) * scale;
                assert_eq!(Some(field.at(g) as f64), ctx.refined_view_tau(centre, scale), "scale {scale} block {g:?}");
            }
        }
        // Blocks between two levels' cells, or coarser than the field's levels: no.
        assert!(ctx.refined_block_field(1.5).is_none());
        assert!(ctx.refined_block_field(8.0).is_none());
    }
    // An orthographic eye inside the volume: its plane cuts it.
    let cam = Camera::look_at(DVec3::new(10.0, 7.0, 6.0), DVec3::new(10.0, 7.0, 20.0), DVec3::Y, crate::render::camera::Projection::Orthographic { half_height: 12.0 }, 64, 64).unwrap();
    let mut ctx = FrameContext::for_volume(&info, &cam, &opts, Set::PAPER, &|_| 0.0).unwrap();
    ctx.refine(&grid, info.dims, 1.0, 0);
    assert!(ctx.ortho_inside);
    assert!(ctx.refined_block_field(1.0).is_none(), "the eye plane cuts the volume: read per block");
}

#[test]
fn the_orthographic_footprint_is_the_same_everywhere() {
    let info = VolumeInfo { dims: [40, 30, 20], spacing: [1.0, 0.7, 1.6], origin: [2.0, -3.0, 1.0] };
    let cam = Camera::orbit(&info, 33.0, 21.0, 1.0, None, 96, 80);
    let opts = SplatOptions::default();
    for l in 0..4 {
        let v = kernel_variances(&info, &opts, (1u64 << l) as f64);
        let a = screen_cov(&cam, cam.eye, v);
        for p in [DVec3::new(0.0, 0.0, 0.0), DVec3::new(50.0, -20.0, 7.0), DVec3::new(-9.0, 33.0, 60.0)] {
            assert_eq!(screen_cov(&cam, p, v), a, "level {l} at {p}");
        }
    }
}

#[test]
fn a_shape_tile_stands_for_its_blocks_within_its_stated_spread_and_only_far_from_the_eye() {
    // Anisotropic spacing, cameras far off, close by and with the eye inside; levels 0 to 2.
    // Every block of a tile that shares a shape has its own footprint's standard
    // deviations within 1.5 SHAPE_TILE_SPREADs of the tile's (the scale and the skew each
    // move by at most about the spread), and its shape's orientation too; tiles near the
    // eye do not share, and nothing shares orthographic views or with exact shapes asked.
    use crate::render::camera::Projection;
    let info = VolumeInfo { dims: [96, 80, 64], spacing: [1.0, 0.8, 1.5], origin: [3.0, -2.0, 5.0] };
    let persp = Projection::Perspective { fov_y: 50f64.to_radians() };
    let cams = [
        Camera::orbit(&info, 30.0, 20.0, 1.0, Some(30.0), 128, 128),
        Camera::orbit(&info, -120.0, -40.0, 3.0, Some(60.0), 128, 96),
        Camera::look_at(DVec3::new(20.0, 30.0, 200.0), DVec3::new(60.0, 30.0, 40.0), DVec3::Y, persp, 96, 96).unwrap(),
        Camera::look_at(DVec3::new(50.0, 30.0, 40.0), DVec3::new(90.0, 60.0, 80.0), DVec3::Y, persp, 96, 96).unwrap(),
    ];
    let opts = SplatOptions::default();
    let (mut shared, mut own, mut worst) = (0, 0, 0f64);
    for cam in &cams {
        let ctx = FrameContext::for_volume(&info, cam, &opts, Set::PAPER, &|_| 0.0).unwrap();
        for l in 0..3 {
            let scale = (1u64 << l) as f64;
            let v = kernel_variances(&info, &opts, scale);
            let n = info.dims.map(|d| (d as f64 / scale / SHAPE_TILE as f64).ceil() as usize);
            for t in (0..n[0] * n[1] * n[2]).step_by(3) {
                let tile = [t % n[0], (t / n[0]) % n[1], t / (n[0] * n[1])];
                let Some(sh) = ctx.tile_shape(tile, scale) else {
                    own += 1;
                    continue;
                };
                shared += 1;
                for k in 0..SHAPE_TILE * SHAPE_TILE * SHAPE_TILE {
                    let g = [0, 1, 2].map(|a| tile[a] * SHAPE_TILE + (k / SHAPE_TILE.pow(a as u32)) % SHAPE_TILE);
                    assert_eq!(tile_of(g), tile);
                    let c = voxel_centre(&info, [0, 1, 2].map(|a| g[a] << l)) + DVec3::from_array(info.spacing) * (scale - 1.0) * 0.5;
                    let (_, _, z) = cam.project(c);
                    assert!(z > 0.0, "a shared tile lies in front of the eye");
                    let own = screen_cov(cam, c, v);
                    let rel = |a: f64, b: f64| (a.sqrt() / b.sqrt() - 1.0).abs();
                    let geo = |c: [f64; 3]| (c[0] * c[2] - c[1] * c[1]).sqrt();
                    let off = (own[1] - sh.cov[1]).abs() / (own[0] * own[2]).sqrt();
                    let e = rel(own[0], sh.cov[0]).max(rel(own[2], sh.cov[2])).max(rel(geo(own), geo(sh.cov))).max(off);
                    worst = worst.max(e);
                    assert!(e <= 1.5 * SHAPE_TILE_SPREAD, "tile {tile:?} level {l} block {g:?}: {e}");
                }
            }
        }
        let ortho = Camera::orbit(&info, 30.0, 20.0, 1.0, None, 64, 64);
        let c = FrameContext::for_volume(&info, &ortho, &opts, Set::PAPER, &|_| 0.0).unwrap();
        assert!(c.tile_shape([1, 1, 1], 1.0).is_none());
    }
    let exact = SplatOptions { exact_shapes: true, ..SplatOptions::default() };
    let c = FrameContext::for_volume(&info, &cams[0], &exact, Set::PAPER, &|_| 0.0).unwrap();
    assert!(c.tile_shape([1, 1, 1], 1.0).is_none());
    assert!(shared > 1000 && own > 100, "shared {shared}, own {own}");
    eprintln!("worst relative difference {worst:.4} (spread {SHAPE_TILE_SPREAD})");
}

/// A coarse cell's own depth is that of the mean light of its layers, each attenuated by the
/// layers in front of it, summed layer by layer: zero for a voxel and for no extinction,
/// `ln n` when only the front layer shows, and finite at every extinction.
#[test]
fn a_coarse_cell_s_own_depth_is_its_layers_mean_light() {
    for n in [2.0, 4.0, 8.0, 32.0] {
        for sigma in [1e-12, 1e-6, 0.01, 0.3, 2.0, 40.0] {
            for step in [0.5, 1.0, 1.7] {
                let layers: f64 = (0..n as usize).map(|k| (-(k as f64) * sigma * step).exp()).sum::<f64>() / n;
                let want = -layers.ln();
                let got = own_cell_tau(sigma, n, step);
                assert!((got - want).abs() <= 1e-9 * want.max(1.0), "n {n} sigma {sigma} step {step}: {got} vs {want}");
            }
        }
        assert!((own_cell_tau(1e6, n, 1.0) - n.ln()).abs() < 1e-12);
        assert_eq!(own_cell_tau(0.0, n, 1.0), 0.0);
        assert!((own_cell_tau(f64::INFINITY, n, 1.0) - n.ln()).abs() < 1e-12);
    }
    assert_eq!(own_cell_tau(5.0, 1.0, 1.0), 0.0);
}
