//! The streaming renderer: the same bytes for any workers, loaders, cache budget and loader
//! order; level 0 from the file against the in-memory renderer; level of detail keeps the
//! image's energy; culling; a failing brick stops the render with its name.

use crate::util::*;
use freevoxel::cluster::partition::{Assignment, Distribution, Part};
use freevoxel::model::directions::{Lookup, Set};
use freevoxel::model::synth::{Synth, SynthKind};
use freevoxel::render::camera::Camera;
use freevoxel::render::light::{Light, Lighting};
use freevoxel::render::lod::LodOptions;
use freevoxel::render::stream::CachedFile;
use freevoxel::render::stream::{render_stream, BrickSource, StreamOptions};
use freevoxel::render::{render, Attenuation, Emission, SplatOptions};
use freevoxel::store::format::Quant;
use freevoxel::store::pack::{pack, PackOptions};
use freevoxel::store::reader::{BrickVoxels, FvFile, ReadError};
use freevoxel::testing::Twins;
use std::sync::Arc;

fn packed(n: usize, quant: Quant, brick: u32) -> (tempfile::TempDir, Arc<FvFile>, freevoxel::model::volume::Volume) {
    packed_with(n, PackOptions { brick, quant, ..PackOptions::default() })
}

fn packed_with(n: usize, opts: PackOptions) -> (tempfile::TempDir, Arc<FvFile>, freevoxel::model::volume::Volume) {
    let vol = blobs(n);
    let ctf = smooth_tf(0.3).compile(1.0).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("b.fv");
    let mut s = vol.slabs();
    pack(&mut s, &ctf, &path, &opts, &|_, _| {}).unwrap();
    let f = Arc::new(FvFile::open(&path).unwrap());
    (dir, f, vol)
}

fn lit() -> SplatOptions {
    SplatOptions {
        attenuation: Attenuation::Lattice(Lookup::Interpolate),
        lighting: Lighting { lights: vec![Light::from_angles(30.0, 40.0, [1.0, 0.9, 0.8])], ambient: 0.2 },
        ..SplatOptions::default()
    }
}

#[test]
fn same_bytes_for_any_workers_loaders_cache_budget_and_order() {
    let (_d, f, vol) = packed(40, Quant::U8, 8);
    // A denser stored direction set (218 directions, fetched by workers as blocks need them).
    let (_d3, f3, _) = packed_with(40, PackOptions { brick: 8, directions: Set::of_order(3).unwrap(), ..PackOptions::default() });
    // Stored directions, and refined attenuation (its fields are swept before any splat, cell
    // by cell in a fixed order, and it reads no direction plane).
    let refined = SplatOptions { attenuation: Attenuation::Refined, ..lit() };
    // Chord emission: a gain per block from its own extinction and ray.
    let chord = SplatOptions { emission: Emission::Chord, lighting: Lighting::default(), ..refined.clone() };
    // Facing, lit: the normals read for the gain and the shading.
    let facing = SplatOptions { emission: Emission::Facing, ..refined.clone() };
    for (f, cam, splat) in [
        (&f, Camera::orbit(&vol.info, 20.0, 30.0, 1.0, None, 64, 64), lit()),
        (&f, Camera::orbit(&vol.info, -50.0, 10.0, 1.6, Some(40.0), 64, 48), lit()),
        (&f, Camera::orbit(&vol.info, -35.0, 12.0, 1.4, Some(40.0), 64, 48), refined),
        (&f, Camera::orbit(&vol.info, 35.0, -22.0, 1.2, Some(40.0), 64, 48), chord),
        (&f, Camera::orbit(&vol.info, 62.0, 38.0, 1.0, None, 64, 64), facing),
        (&f3, Camera::orbit(&vol.info, -50.0, 10.0, 1.6, Some(40.0), 64, 48), lit()),
    ] {
        let mut reference = None;
        for (workers, loaders, budget, shuffle) in [(1, 1, 1u64 << 30, None), (3, 2, 1 << 30, None), (2, 1, 0, Some(7)), (2, 3, 200_000, Some(99)), (1, 2, 50_000, Some(3))] {
            let cache = CachedFile::new(f.clone(), budget);
            let opts = StreamOptions { splat: splat.clone(), lod: LodOptions { lod_pixels: 0.0, occlusion: 0.0 }, loaders, workers, shuffle, progress: None, ..StreamOptions::default() };
            let (film, st) = render_stream(&cache, &cam, &opts).unwrap();
            assert!(st.bricks_rendered > 10);
            if splat.attenuation == Attenuation::Refined {
                assert_eq!(st.planes_requested, 0, "refined attenuation needs no stored direction plane");
            }
            if budget == 0 {
                assert_eq!(st.cache.hits, 0);
            }
            match &reference {
                None => reference = Some(film),
                Some(r) => assert!(*r == film, "workers {workers} loaders {loaders} budget {budget} order {shuffle:?} changed the image"),
            }
        }
    }
}

#[test]
fn the_fast_path_gives_the_general_path_s_bytes() {
    // Refined, unlit: each block is splatted by the fast path; its twin is the general
    // per-block path. Orthographic (one footprint shape a level), zoomed with blocks off the
    // image, perspective from outside (near, and far enough off for shape tiles to be shared)
    // and with the eye inside the volume (blocks near it take
    // the ray-space kernel, some lie behind it); level 0 and coarser, with and without
    // occlusion culling, several workers: the same films and counts.
    use freevoxel::render::camera::Projection;
    let (_d, f, vol) = packed(40, Quant::U8, 8);
    let inside = Camera::look_at(glam::DVec3::new(20.0, 21.0, 18.0), glam::DVec3::new(5.0, 10.0, 2.0), glam::DVec3::Y, Projection::Perspective { fov_y: 70f64.to_radians() }, 64, 56).unwrap();
    let views = [
        Camera::orbit(&vol.info, 20.0, 30.0, 1.0, None, 72, 64),
        Camera::orbit(&vol.info, -130.0, -35.0, 2.5, None, 64, 64),
        Camera::orbit(&vol.info, 90.0, 0.0, 1.0, None, 48, 48),
        Camera::orbit(&vol.info, 40.0, 15.0, 1.3, Some(45.0), 64, 64),
        // Far enough off for blocks to share their tile's footprint shape.
        Camera::orbit(&vol.info, -25.0, 35.0, 1.0, Some(8.0), 64, 64),
        inside,
    ];
    let mut fast_blocks = 0;
    // Every emission with a gain (chord and facing: a gain per block, from the block's own ray
    // under perspective, from the frame's table orthographic).
    for (cam, emission) in views.iter().flat_map(|c| [(c, Emission::Voxel), (c, Emission::Chord), (c, Emission::Facing)]) {
        for (lod_pixels, occlusion) in [(0.0, 0.0), (0.0, 1.0 / 1024.0), (3.0, 0.01)] {
            let opts = StreamOptions { splat: SplatOptions { attenuation: Attenuation::Refined, emission, ..SplatOptions::default() }, lod: LodOptions { lod_pixels, occlusion }, progress: None, workers: 2, ..StreamOptions::default() };
            let cache = CachedFile::new(f.clone(), 1 << 30);
            let (fast, fs) = render_stream(&cache, cam, &opts).unwrap();
            let (general, gs) = render_stream(&cache, cam, &StreamOptions { twins: Twins { general_path: true, ..Twins::default() }, ..opts.clone() }).unwrap();
            assert!(fast == general, "{emission:?} lod {lod_pixels} occlusion {occlusion}: the fast path changed the image");
            assert_eq!((fs.blocks_splatted, fs.blocks_occluded), (gs.blocks_splatted, gs.blocks_occluded));
            fast_blocks += fs.blocks_splatted;
        }
    }
    assert!(fast_blocks > 1000, "{fast_blocks}");
}

#[test]
fn the_refined_grid_leaves_out_bricks_no_visible_ray_meets_and_the_image_is_the_same() {
    // Zoomed views: bricks whose box (grown by a brick) projects off the image are not read
    // for the refined grid; the twin reads every brick with material. Same films; fewer bytes
    // read unless lit (a light sees everything).
    let (_d, f, vol) = packed(48, Quant::U8, 4);
    let unlit = StreamOptions { splat: SplatOptions { attenuation: Attenuation::Refined, ..SplatOptions::default() }, lod: LodOptions { lod_pixels: 0.0, occlusion: 0.0 }, progress: None, workers: 2, ..StreamOptions::default() };
    let lit_opts = StreamOptions { splat: SplatOptions { attenuation: Attenuation::Refined, ..lit() }, ..unlit.clone() };
    let views = [Camera::orbit(&vol.info, 20.0, 30.0, 8.0, None, 64, 64), Camera::orbit(&vol.info, -60.0, 10.0, 8.0, Some(40.0), 64, 48), Camera::orbit(&vol.info, 0.0, 0.0, 6.0, None, 48, 48)];
    for (k, cam) in views.iter().enumerate() {
        for (opts, lights) in [(&unlit, false), (&lit_opts, true)] {
            let render = |full_grid: bool| render_stream(&CachedFile::new(f.clone(), 1 << 30), cam, &StreamOptions { twins: Twins { full_grid, ..Twins::default() }, ..opts.clone() }).unwrap();
            let ((part, ps), (full, fs)) = (render(false), render(true));
            assert!(part == full, "view {k}, lights {lights}: the partial grid changed the image");
            assert!(ps.blocks_splatted > 100, "view {k}: {}", ps.blocks_splatted);
            assert_eq!(ps.grid_bricks + ps.grid_bricks_left_out, fs.grid_bricks);
            assert_eq!(fs.grid_bricks_left_out, 0);
            if lights {
                assert_eq!((ps.grid_bricks_left_out, ps.cache.bytes_read), (0, fs.cache.bytes_read), "view {k}: lit frames read every brick");
            } else {
                // Orthographic at 8x leaves out over a third; perspective, whose frustum widens
                // behind the focus, fewer.
                let share = if k == 0 { 3 } else { 20 };
                assert!(ps.grid_bricks_left_out * share > fs.grid_bricks, "view {k}: {} of {} left out", ps.grid_bricks_left_out, fs.grid_bricks);
                assert!(ps.cache.bytes_read < fs.cache.bytes_read, "view {k}: {} of {} bytes read", ps.cache.bytes_read, fs.cache.bytes_read);
            }
        }
    }
}

#[test]
fn frames_through_one_cache_equal_frames_through_fresh_ones() {
    // The cache keeps the refined attenuation's extinction grid between frames (it depends on
    // the file alone), and the last frame's depth fields and films for the next to reuse: a
    // turntable's later frames, other views, image sizes, LOD and lighting between them, are
    // the same bytes as when rendered cold.
    let (_d, f, vol) = packed(40, Quant::U8, 8);
    let lit_opts = StreamOptions { splat: SplatOptions { attenuation: Attenuation::Refined, ..lit() }, lod: LodOptions { lod_pixels: 0.0, occlusion: 0.0 }, progress: None, ..StreamOptions::default() };
    let unlit = StreamOptions { splat: SplatOptions { attenuation: Attenuation::Refined, ..SplatOptions::default() }, lod: LodOptions { lod_pixels: 3.0, occlusion: 0.0 }, progress: None, ..StreamOptions::default() };
    let views = [
        (Camera::orbit(&vol.info, 20.0, 30.0, 1.0, None, 64, 64), &lit_opts),
        (Camera::orbit(&vol.info, -50.0, 10.0, 1.6, Some(40.0), 96, 80), &unlit),
        (Camera::orbit(&vol.info, -50.0, 10.0, 1.6, Some(40.0), 48, 40), &lit_opts),
        (Camera::orbit(&vol.info, 20.0, 30.0, 1.0, None, 64, 64), &lit_opts),
        // Orthographic sweeps along the same slice axis reuse their fields unzeroed; another
        // axis in between, and back.
        (Camera::orbit(&vol.info, 25.0, 28.0, 1.0, None, 64, 64), &unlit),
        (Camera::orbit(&vol.info, 80.0, 5.0, 1.2, None, 64, 64), &unlit),
        (Camera::orbit(&vol.info, 22.0, 31.0, 1.0, None, 64, 64), &lit_opts),
        (Camera::orbit(&vol.info, 18.0, 33.0, 1.0, None, 64, 64), &lit_opts),
    ];
    let kept = CachedFile::new(f.clone(), 1 << 30);
    for (k, (cam, opts)) in views.iter().enumerate() {
        let (mut warm, _) = render_stream(&kept, cam, opts).unwrap();
        let (cold, _) = render_stream(&CachedFile::new(f.clone(), 1 << 30), cam, opts).unwrap();
        assert!(warm == cold, "a frame through a used cache differs from a cold one");
        // The finished film back for the next frame: counts and all (cleared there), or
        // cleared as it is read, as fvtool does.
        if k % 2 == 0 {
            kept.keep_film(warm.counts, false);
        } else {
            assert_eq!(warm.to_rgb_clearing(), cold.to_rgb());
            kept.keep_film(warm.counts, true);
        }
    }
}

#[test]
fn refined_occlusion_culls_blocks_within_its_bound() {
    // Blocks whose light reaches the viewer attenuated below the threshold are left out: along
    // a pixel's ray the light of everything behind the point where transmittance falls below
    // the threshold is at most the threshold times the largest colour met (colours here are at
    // most 1), kernels overlapping rays aside.
    // Dense blobs (opacity up to 0.95 a voxel), so that light from within is well hidden.
    let vol = blobs(40);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("dense.fv");
    pack(&mut vol.slabs(), &smooth_tf(0.95).compile(1.0).unwrap(), &path, &PackOptions { brick: 8, ..PackOptions::default() }, &|_, _| {}).unwrap();
    let f = Arc::new(FvFile::open(&path).unwrap());
    let cam = Camera::orbit(&vol.info, 27.0, 19.0, 1.0, None, 64, 64);
    let splat = SplatOptions { attenuation: Attenuation::Refined, ..SplatOptions::default() };
    let render_with = |occlusion: f64| {
        let opts = StreamOptions { splat: splat.clone(), lod: LodOptions { lod_pixels: 0.0, occlusion }, progress: None, ..StreamOptions::default() };
        render_stream(&CachedFile::new(f.clone(), 1 << 30), &cam, &opts).unwrap()
    };
    let (all, st0) = render_with(0.0);
    assert_eq!(st0.blocks_occluded, 0);
    for threshold in [1.0 / 1024.0, 0.01] {
        let (culled, st) = render_with(threshold);
        assert!(st.blocks_occluded > 0, "nothing culled at {threshold}: {} splatted, {} before", st.blocks_splatted, st0.blocks_splatted);
        assert_eq!(st.bricks_culled.occluded, 0, "bricks are not culled from the stored attenuation under refined attenuation");
        // Culled blocks are no longer splatted (some would have fallen off the image anyway).
        assert!(st.blocks_splatted < st0.blocks_splatted && st.blocks_splatted + st.blocks_occluded >= st0.blocks_splatted, "{} + {} against {}", st.blocks_splatted, st.blocks_occluded, st0.blocks_splatted);
        let worst = all.to_rgb().iter().zip(culled.to_rgb()).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        assert!(worst > 0.0 && (worst as f64) <= 2.0 * threshold, "threshold {threshold}: a pixel moved by {worst}");
    }
    // With culling on, still the same bytes for any workers, loaders, cache budget and order.
    let mut reference = None;
    for (workers, loaders, budget, shuffle) in [(1, 1, 1u64 << 30, None), (3, 2, 0, Some(5)), (2, 3, 100_000, Some(11))] {
        let opts = StreamOptions { splat: splat.clone(), lod: LodOptions { lod_pixels: 0.0, occlusion: 1.0 / 1024.0 }, loaders, workers, shuffle, progress: None, ..StreamOptions::default() };
        let (film, st) = render_stream(&CachedFile::new(f.clone(), budget), &cam, &opts).unwrap();
        assert!(st.blocks_occluded > 0);
        match &reference {
            None => reference = Some(film),
            Some(r) => assert!(*r == film, "workers {workers} loaders {loaders} budget {budget} order {shuffle:?} changed the culled image"),
        }
    }
    // The stored lookup does cull whole bricks here, from the stored attenuation (a bound on
    // what it renders); refined attenuation does not use that bound.
    let lattice = SplatOptions { attenuation: Attenuation::Lattice(Lookup::Interpolate), ..SplatOptions::default() };
    let on_axis = Camera::orbit(&vol.info, 0.0, 0.0, 1.0, None, 64, 64);
    let bricks_occluded = |splat: &SplatOptions| {
        let opts = StreamOptions { splat: splat.clone(), lod: LodOptions { lod_pixels: 0.0, occlusion: 0.01 }, progress: None, ..StreamOptions::default() };
        render_stream(&CachedFile::new(f.clone(), 1 << 30), &on_axis, &opts).unwrap().1.bricks_culled.occluded
    };
    assert!(bricks_occluded(&lattice) > 0);
    assert_eq!(bricks_occluded(&splat), 0);
}

#[test]
fn the_cache_builds_a_level_s_grid_once_and_keeps_no_failed_one() {
    let (_d, f, _) = packed(24, Quant::U8, 8);
    let cache = CachedFile::new(f, 1 << 30);
    let builds = std::sync::atomic::AtomicUsize::new(0);
    let build = |v: f32| {
        let builds = &builds;
        move || -> Result<Vec<f32>, String> {
            builds.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            Ok(vec![v; 8])
        }
    };
    assert_eq!(*cache.memory().grid((0, None), &build(1.0)).unwrap(), vec![1.0; 8]);
    assert_eq!(*cache.memory().grid((0, None), &build(2.0)).unwrap(), vec![1.0; 8], "kept, not rebuilt");
    assert_eq!(builds.load(std::sync::atomic::Ordering::SeqCst), 1);
    assert_eq!(*cache.memory().grid((1, None), &build(3.0)).unwrap(), vec![3.0; 8], "another level replaces it");
    assert!(cache.memory().grid((2, None), &|| -> Result<Vec<f32>, String> { Err("no".into()) }).is_err());
    assert_eq!(*cache.memory().grid((1, None), &build(4.0)).unwrap(), vec![3.0; 8], "a failed build changes nothing");
    assert_eq!(builds.load(std::sync::atomic::Ordering::SeqCst), 2);
    assert_eq!(*cache.memory().grid((1, Some(vec![7])), &build(5.0)).unwrap(), vec![5.0; 8], "another set of bricks replaces it");
    assert_eq!(builds.load(std::sync::atomic::Ordering::SeqCst), 3);
}

#[test]
fn the_partial_images_of_any_rank_count_sum_to_the_whole_image() {
    // Static distribution (both deals): every brick is rendered by exactly one rank, so the fixed-point partials add up to the single-process film, bit for bit, with
    // levels of detail and occlusion culling on.
    let (_d, f, vol) = packed(40, Quant::U8, 8);
    for cam in [Camera::orbit(&vol.info, 20.0, 30.0, 1.0, None, 64, 64), Camera::orbit(&vol.info, -50.0, 10.0, 1.6, Some(40.0), 64, 48)] {
        let lod = LodOptions { lod_pixels: 2.5, occlusion: 1.0 / 1024.0 };
        let whole_opts = StreamOptions { splat: lit(), lod: lod.clone(), ..StreamOptions::default() };
        let (whole, whole_stats) = render_stream(&CachedFile::new(f.clone(), 1 << 30), &cam, &whole_opts).unwrap();
        assert!(whole_stats.bricks_per_level[1..].iter().sum::<u64>() > 0, "no level of detail: {whole_stats:?}");
        for (ranks, distribution) in [(2u32, Distribution::Weighted), (3, Distribution::RoundRobin), (5, Distribution::Weighted), (5, Distribution::RoundRobin)] {
            let deal = Assignment::new(&f.layout, &f.entries, ranks, distribution);
            let mut sum = freevoxel::render::splat::Film::new(cam.width, cam.height);
            let mut rendered = 0;
            for rank in (0..ranks).rev() {
                let opts = StreamOptions { part: Part::new(rank, ranks).unwrap(), distribution, workers: 1 + rank as usize % 2, shuffle: Some(rank as u64), ..whole_opts.clone() };
                let source = Recording { inner: CachedFile::new(f.clone(), 1 << 30), read: Default::default() };
                let (film, st) = render_stream(&source, &cam, &opts).unwrap();
                assert!(film != whole, "rank {rank}/{ranks} rendered everything");
                // A rank reads its own bricks only (here no eye inside, no refined field).
                let read = source.read.lock().unwrap();
                assert!(!read.is_empty() && read.iter().all(|&b| opts.part.owns(&deal, b)), "rank {rank}/{ranks} read another's brick");
                rendered += st.bricks_rendered;
                sum.merge(&film);
            }
            assert_eq!(rendered, whole_stats.bricks_rendered, "{ranks} ranks, {distribution:?}");
            assert!(sum == whole, "{ranks} ranks, {distribution:?}: the partials do not sum to the whole image");
        }
    }
}

#[test]
fn level_zero_from_the_file_matches_the_in_memory_renderer() {
    let (_d, f, vol) = packed(40, Quant::U16, 8);
    let (fv, _) = build(&vol, &smooth_tf(0.3));
    for cam in [Camera::orbit(&vol.info, 20.0, 30.0, 1.0, None, 80, 80), Camera::orbit(&vol.info, -50.0, 10.0, 1.3, Some(40.0), 80, 64)] {
        let mem = render(&fv, &cam, &lit(), None).unwrap().to_rgb();
        let cache = CachedFile::new(f.clone(), 1 << 30);
        let opts = StreamOptions { splat: lit(), lod: LodOptions { lod_pixels: 0.0, occlusion: 0.0 }, ..StreamOptions::default() };
        let (film, _) = render_stream(&cache, &cam, &opts).unwrap();
        let p = psnr(&mem, &film.to_rgb());
        // Half-float emission, 16-bit attenuation, octahedral normals: measured 60+ dB.
        assert!(p > 55.0, "{p:.1} dB");
    }
}

#[test]
fn coarser_levels_keep_the_energy_of_a_translucent_medium() {
    // A thin, barely absorbing medium: the image is nearly the sum of emission, which the
    // energy-preserving hierarchy keeps at every level.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.fv");
    let tf = constant_tf([0.8, 0.6, 0.4], 0.002).compile(1.0).unwrap();
    let mut s = Synth::new(SynthKind::MarschnerLobb, 48).unwrap();
    pack(&mut s, &tf, &path, &PackOptions { brick: 8, quant: Quant::U16, ..PackOptions::default() }, &|_, _| {}).unwrap();
    let f = Arc::new(FvFile::open(&path).unwrap());
    let info = freevoxel::store::format::volume_info(&f.header);
    let cam = Camera::orbit(&info, 15.0, 25.0, 0.8, None, 96, 96);
    let energy = |lod_pixels: f64| -> (f64, Vec<u64>) {
        let cache = CachedFile::new(f.clone(), 1 << 30);
        let opts = StreamOptions { lod: LodOptions { lod_pixels, occlusion: 0.0 }, ..StreamOptions::default() };
        let (film, st) = render_stream(&cache, &cam, &opts).unwrap();
        (film.to_rgb().iter().map(|&v| v as f64).sum(), st.bricks_per_level)
    };
    let (e0, l0) = energy(0.0);
    assert_eq!(l0[1..].iter().sum::<u64>(), 0);
    for lp in [3.0, 6.0, 100.0] {
        let (e, levels) = energy(lp);
        assert_eq!(levels[0], 0, "lod {lp}: {levels:?}");
        assert!((e / e0 - 1.0).abs() < 0.01, "lod {lp} ({levels:?}): energy {e} vs {e0}");
    }
}

#[test]
fn culling_skips_what_the_view_does_not_need() {
    let (_d, f, vol) = packed(40, Quant::U8, 8);
    let cache = CachedFile::new(f.clone(), 1 << 30);
    let opts = StreamOptions { lod: LodOptions { lod_pixels: 0.0, occlusion: 0.0 }, ..StreamOptions::default() };
    // Zoomed in on one corner: bricks outside the view are not read.
    let cam = Camera::orbit(&vol.info, 0.0, 0.0, 4.0, None, 48, 48);
    let (_, st) = render_stream(&cache, &cam, &opts).unwrap();
    assert!(st.bricks_culled.frustum > 0, "{st:?}");
    assert!(st.bricks_culled.empty > 0, "{st:?}");
    let read: u64 = st.cache.misses;
    let total: u64 = f.entries.iter().filter(|e| !e.is_empty()).count() as u64 * 27;
    assert!(read * 4 < total, "read {read} of {total} frames");
    // Only the planes the view looks up: an axis view needs one direction per brick.
    assert_eq!(st.planes_requested, st.bricks_rendered);
}

#[test]
fn occlusion_culling_stays_within_its_bound() {
    // An opaque slab in front of the blobs (seen from +z).
    let n = 32;
    let vol = volume([n, n, n], [1.0; 3], |x, y, z| {
        let blob = 0.8 * (-((x - 16.0).powi(2) + (y - 16.0).powi(2) + (z - 10.0).powi(2)) / 40.0).exp();
        if z > 24.0 { 1.2 } else { blob }
    });
    let tf = smooth_tf(0.95).compile(1.0).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("o.fv");
    let mut s = vol.slabs();
    pack(&mut s, &tf, &path, &PackOptions { brick: 8, quant: Quant::U16, ..PackOptions::default() }, &|_, _| {}).unwrap();
    let f = Arc::new(FvFile::open(&path).unwrap());
    let cam = Camera::orbit(&vol.info, 0.0, 0.0, 1.0, None, 64, 64);
    let run = |occlusion: f64| {
        let cache = CachedFile::new(f.clone(), 1 << 30);
        render_stream(&cache, &cam, &StreamOptions { lod: LodOptions { lod_pixels: 0.0, occlusion }, ..StreamOptions::default() }).unwrap()
    };
    let (all, _) = run(0.0);
    let threshold = 1e-3;
    let (culled, st) = run(threshold);
    assert!(st.bricks_culled.occluded > 0, "{st:?}");
    // Bound: threshold * brick * max emission per pixel (no lights).
    let bound = threshold * 8.0 * f.entries.iter().map(|e| e.emax as f64).fold(0.0, f64::max);
    let err = max_abs(&all.to_rgb(), &culled.to_rgb());
    assert!(err <= bound, "error {err} above the bound {bound}");
}

/// A source that fails on one brick.
/// Records the bricks read through it.
struct Recording {
    inner: CachedFile,
    read: std::sync::Mutex<Vec<u64>>,
}

impl BrickSource for Recording {
    fn file(&self) -> &FvFile {
        self.inner.file()
    }
    fn voxels(&self, brick: u64) -> Result<Arc<BrickVoxels>, ReadError> {
        self.read.lock().unwrap().push(brick);
        self.inner.voxels(brick)
    }
    fn tau(&self, brick: u64, d: usize) -> Result<Arc<Vec<f32>>, ReadError> {
        self.read.lock().unwrap().push(brick);
        self.inner.tau(brick, d)
    }
}

struct Faulty {
    inner: CachedFile,
    bad: u64,
}

impl BrickSource for Faulty {
    fn file(&self) -> &FvFile {
        self.inner.file()
    }
    fn voxels(&self, brick: u64) -> Result<Arc<BrickVoxels>, ReadError> {
        if brick == self.bad {
            return Err(ReadError::Frame { file: "faulty.fv".into(), brick, level: 0, coord: [0; 3], frame: 0, detail: "injected I/O error".into() });
        }
        self.inner.voxels(brick)
    }
    fn tau(&self, brick: u64, d: usize) -> Result<Arc<Vec<f32>>, ReadError> {
        self.inner.tau(brick, d)
    }
}

#[test]
fn a_failing_brick_stops_the_render_and_is_named() {
    let (_d, f, vol) = packed(40, Quant::U8, 8);
    let cam = Camera::orbit(&vol.info, 20.0, 30.0, 1.0, None, 64, 64);
    let opts = StreamOptions { lod: LodOptions { lod_pixels: 0.0, occlusion: 0.0 }, loaders: 2, workers: 2, ..StreamOptions::default() };
    let cache = CachedFile::new(f.clone(), 1 << 30);
    let (_, st) = render_stream(&cache, &cam, &opts).unwrap();
    assert!(st.bricks_rendered > 5);
    let bad = f.entries.iter().enumerate().filter(|(_, e)| !e.is_empty() && e.level == 0).nth(3).unwrap().0 as u64;
    let faulty = Faulty { inner: CachedFile::new(f.clone(), 1 << 30), bad };
    let e = render_stream(&faulty, &cam, &opts).unwrap_err();
    assert!(e.to_string().contains(&format!("brick {bad}")) && e.to_string().contains("injected"), "{e}");
}

#[test]
fn refined_attenuation_from_the_file_matches_the_in_memory_one() {
    let (_d, f, vol) = packed(40, Quant::U16, 8);
    let (fv, _) = build(&vol, &smooth_tf(0.3));
    let cam = Camera::orbit(&vol.info, 28.0, 17.0, 1.0, None, 80, 80);
    for emission in [Emission::Voxel, Emission::Chord, Emission::Facing] {
        let splat = SplatOptions { attenuation: Attenuation::Refined, emission, ..SplatOptions::default() };
        let mem = render(&fv, &cam, &splat, None).unwrap().to_rgb();
        let cache = CachedFile::new(f.clone(), 1 << 30);
        let opts = StreamOptions { splat, lod: LodOptions { lod_pixels: 0.0, occlusion: 0.0 }, ..StreamOptions::default() };
        let (film, _) = render_stream(&cache, &cam, &opts).unwrap();
        let p = psnr(&mem, &film.to_rgb());
        assert!(p > 50.0, "{emission:?}: {p:.1} dB");
    }
}

#[test]
fn a_denser_direction_set_is_exact_along_its_own_directions() {
    // Seen along (1, 0, 2), a direction of order 2 but between the paper's 26: the 98 stored
    // directions give the oracle's image (attenuation marched along the true direction) up to
    // quantisation; the 26 are far from it.
    let vol = blobs(40);
    let tf = smooth_tf(0.3);
    let (fv, _) = build(&vol, &tf);
    let [sx, _, sz] = vol.info.spacing;
    let cam = Camera::orbit(&vol.info, (sx).atan2(2.0 * sz).to_degrees(), 0.0, 1.0, None, 64, 64);
    let stored = SplatOptions { attenuation: Attenuation::Lattice(Lookup::Interpolate), ..SplatOptions::default() };
    let oracle = render(&fv, &cam, &SplatOptions { attenuation: Attenuation::Oracle, ..SplatOptions::default() }, None).unwrap().to_rgb();
    let mut got = Vec::new();
    for order in [1, 2] {
        let (_d, f, _) = packed_with(40, PackOptions { brick: 8, quant: Quant::U16, directions: Set::of_order(order).unwrap(), ..PackOptions::default() });
        assert_eq!(f.header.directions.count(), [26, 98][order - 1]);
        let cache = CachedFile::new(f.clone(), 1 << 30);
        let opts = StreamOptions { splat: stored.clone(), lod: LodOptions { lod_pixels: 0.0, occlusion: 0.0 }, ..StreamOptions::default() };
        let (film, st) = render_stream(&cache, &cam, &opts).unwrap();
        // Orthographic: one plane per brick along a stored direction, else the two it lies
        // between (on the edge of a face cell).
        assert_eq!(st.planes_requested as usize, st.bricks_rendered as usize * if order == 2 { 1 } else { 2 }, "order {order}");
        got.push(psnr(&oracle, &film.to_rgb()));
    }
    assert!(got[1] > 45.0 && got[1] > got[0] + 6.0, "PSNR against the oracle: 26 directions {:.2} dB, 98 directions {:.2} dB", got[0], got[1]);
}

#[test]
fn a_grid_over_its_cap_is_swept_on_a_coarser_level_and_still_shadows() {
    // Where a grid over `grid_max_cells` cannot go slab by slab (perspective, lit), the grid
    // is the finest level within the cap: level 0 of a 48^3 file by default, level 1 (24^3
    // cells) under a cap between the two. Refined, level-0 blocks read the coarser grid
    // between its cells; the image stays near the level-0 grid's.
    let (_d, f, vol) = packed(48, Quant::U8, 8);
    let opts = StreamOptions { splat: SplatOptions { attenuation: Attenuation::Refined, ..SplatOptions::default() }, lod: LodOptions { lod_pixels: 0.0, occlusion: 0.0 }, progress: None, workers: 2, ..StreamOptions::default() };
    let lit_opts = StreamOptions { splat: SplatOptions { attenuation: Attenuation::Refined, ..lit() }, ..opts.clone() };
    for (cam, opts) in [(Camera::orbit(&vol.info, -50.0, 30.0, 1.2, Some(40.0), 64, 64), &opts), (Camera::orbit(&vol.info, 25.0, 20.0, 1.0, None, 64, 64), &lit_opts)] {
        let render = |cells: u64| render_stream(&CachedFile::new(f.clone(), 1 << 30), &cam, &StreamOptions { grid_max_cells: cells, ..opts.clone() }).unwrap();
        let ((fine, fs), (coarse, cs)) = (render(48 * 48 * 48), render(48 * 48 * 48 - 1));
        assert_eq!((fs.grid_level, cs.grid_level, cs.grid_slabs), (Some(0), Some(1), 0));
        let (fine, coarse) = (fine.to_rgb(), coarse.to_rgb());
        assert!(fine != coarse, "the cap changed nothing");
        let p = freevoxel::judge::metrics::psnr(&fine, &coarse);
        // Smooth blobs: about 50 dB here (thin sheets lose more: BENCHMARKS.md).
        assert!(p > 40.0, "coarse grid {p} dB from the level-0 grid's image");
    }
}

#[test]
fn a_grid_over_its_cap_is_read_and_swept_in_slabs_and_the_image_is_the_same() {
    // Unlit, a grid over the cap goes a layer of bricks at a time: the films are the whole
    // grid's, bit for bit, orthographic along each axis both ways and off them,
    // and in perspective from eyes that see the volume within one pyramid; at level 0, with
    // occlusion culling, and with coarser levels whose layers span several slabs; for any
    // workers, loaders, cache budget and order, on the general path and with every brick
    // read; on a volume whose last layer of bricks is partial too.
    for n in [48, 44] {
        let (_d, f, vol) = packed(n, Quant::U8, 8);
        let ortho = [(0.0, 0.0), (90.0, 0.0), (180.0, 0.0), (270.0, 0.0), (10.0, 80.0), (-20.0, -80.0), (30.0, 20.0), (-130.0, -35.0)].map(|(az, el)| (az, el, None));
        let persp = [(0.0, 0.0), (200.0, 10.0), (80.0, -15.0), (20.0, 10.0), (5.0, 85.0)].map(|(az, el)| (az, el, Some(40.0)));
        let (mut coarse, mut slabbed) = (0, 0);
        for (az, el, fov) in ortho.into_iter().chain(persp) {
            let cam = Camera::orbit(&vol.info, az, el, 1.0, fov, 64, 64);
            // Fields at the rendered level (its grid in slabs where the finest rendered level is
            // coarser than 0) and at level 0 under coarser blocks.
            for (lod_pixels, occlusion, field_finer) in [(0.0, 0.0, 0), (0.0, 1.0 / 1024.0, 0), (3.0, 0.01, 0), (3.0, 0.01, 9), (8.0, 0.0, 0), (8.0, 0.0, 9)] {
                let base = StreamOptions { splat: SplatOptions { attenuation: Attenuation::Refined, ..SplatOptions::default() }, lod: LodOptions { lod_pixels, occlusion }, progress: None, workers: 2, field_finer, ..StreamOptions::default() };
                let level = render_stream(&CachedFile::new(f.clone(), 1 << 30), &cam, &base).unwrap().1.grid_level.unwrap() as usize;
                let cells = f.layout.level_dims[level].iter().product::<u64>();
                let opts = StreamOptions { grid_max_cells: cells, ..base };
                let (whole, ws) = render_stream(&CachedFile::new(f.clone(), 1 << 30), &cam, &opts).unwrap();
                assert_eq!((ws.grid_level, ws.grid_slabs), (Some(level as u64), 0));
                coarse += ws.bricks_per_level[1..].iter().sum::<u64>();
                let over = StreamOptions { grid_max_cells: cells - 1, ..opts.clone() };
                for (workers, loaders, budget, shuffle, twins) in [
                    (2, 1, 1u64 << 30, None, Twins::default()),
                    (1, 3, 60_000, Some(7), Twins::default()),
                    (3, 2, 0, Some(11), Twins::default()),
                    (2, 1, 1 << 30, Some(3), Twins { general_path: true, ..Twins::default() }),
                    (2, 2, 1 << 30, None, Twins { full_grid: true, ..Twins::default() }),
                ] {
                    let o = StreamOptions { workers, loaders, shuffle, twins, ..over.clone() };
                    let (film, st) = render_stream(&CachedFile::new(f.clone(), budget), &cam, &o).unwrap();
                    let case = format!("{n}^3, view {az},{el} {fov:?}, lod {lod_pixels}, occlusion {occlusion}, field level {level}, workers {workers}, budget {budget}, {twins:?}");
                    // The coarsest fields are too thin across the slabs to go slab by slab.
                    if st.grid_slabs == 0 {
                        assert!(level > 0 && st.grid_level > Some(level as u64), "{case}: neither in slabs nor coarser");
                        continue;
                    }
                    slabbed += 1;
                    assert_eq!(st.grid_level, Some(level as u64), "{case}: slabs at another level");
                    assert!(film == whole, "{case}: the slabs changed the image");
                    assert_eq!((st.blocks_splatted, st.blocks_occluded, st.bricks_rendered), (ws.blocks_splatted, ws.blocks_occluded, ws.bricks_rendered), "{case}");
                }
            }
        }
        assert!(coarse > 20, "{n}^3: coarser levels were rendered ({coarse} bricks)");
        assert!(slabbed > 300, "{n}^3: {slabbed} frames in slabs");
    }
}

#[test]
fn in_slabs_a_failing_brick_stops_the_render_and_is_named() {
    // A brick of a middle slab fails as the slab's grid is read: the render stops there and
    // names it.
    let (_d, f, vol) = packed(40, Quant::U8, 8);
    let cam = Camera::orbit(&vol.info, 0.0, 0.0, 1.0, None, 64, 64);
    let opts = StreamOptions { splat: SplatOptions { attenuation: Attenuation::Refined, ..SplatOptions::default() }, lod: LodOptions { lod_pixels: 0.0, occlusion: 0.0 }, workers: 2, grid_max_cells: 1000, ..StreamOptions::default() };
    let (_, st) = render_stream(&CachedFile::new(f.clone(), 1 << 30), &cam, &opts).unwrap();
    assert!(st.grid_slabs == 5, "{} slabs", st.grid_slabs);
    let bad = f.entries.iter().enumerate().filter(|(_, e)| !e.is_empty() && e.level == 0).map(|(i, _)| i as u64).find(|&i| f.layout.brick_at(i).1 == [2, 2, 2]).unwrap();
    let faulty = Faulty { inner: CachedFile::new(f.clone(), 1 << 30), bad };
    let e = render_stream(&faulty, &cam, &opts).unwrap_err();
    assert!(e.to_string().contains(&format!("brick {bad}")) && e.to_string().contains("injected"), "{e}");
}

#[test]
fn in_slabs_the_partial_images_of_any_rank_count_sum_to_the_whole_image() {
    // Each rank sweeps the slabs in front of its own last brick: the depths its blocks read
    // are the whole grid's, so the partials add up to the one-process film.
    let (_d, f, vol) = packed(40, Quant::U8, 8);
    let cam = Camera::orbit(&vol.info, 30.0, 20.0, 1.0, None, 64, 64);
    let opts = StreamOptions { splat: SplatOptions { attenuation: Attenuation::Refined, ..SplatOptions::default() }, lod: LodOptions { lod_pixels: 2.5, occlusion: 1.0 / 1024.0 }, grid_max_cells: 1000, ..StreamOptions::default() };
    let (whole, ws) = render_stream(&CachedFile::new(f.clone(), 1 << 30), &cam, &opts).unwrap();
    assert!(ws.grid_slabs > 1);
    for (ranks, distribution) in [(2u32, Distribution::Weighted), (3, Distribution::RoundRobin), (5, Distribution::Weighted)] {
        let mut sum = freevoxel::render::splat::Film::new(cam.width, cam.height);
        for rank in 0..ranks {
            let o = StreamOptions { part: Part::new(rank, ranks).unwrap(), distribution, shuffle: Some(rank as u64), ..opts.clone() };
            sum.merge(&render_stream(&CachedFile::new(f.clone(), 1 << 30), &cam, &o).unwrap().0);
        }
        assert!(sum == whole, "{ranks} ranks, {distribution:?}: the partials do not sum to the whole image");
    }
}

#[test]
fn a_coarse_view_sweeps_its_field_at_the_level_it_renders_and_reads_less() {
    // Refined attenuation, rendered at level 1 and coarser only: the field is swept over the
    // finest level rendered (no level-0 brick is read), each coarse cell shading itself; it
    // stays near the image of the field swept at level 0 (`field_finer`), and each step
    // coarser reads fewer bytes. Orthographic and perspective, lit and unlit.
    let (_d, f, vol) = packed(64, Quant::U8, 8);
    let refined = SplatOptions { attenuation: Attenuation::Refined, ..SplatOptions::default() };
    let lit_refined = SplatOptions { attenuation: Attenuation::Refined, ..lit() };
    for (k, (cam, splat)) in [
        (Camera::orbit(&vol.info, 30.0, 20.0, 0.5, None, 64, 64), &refined),
        (Camera::orbit(&vol.info, -40.0, 15.0, 0.5, Some(40.0), 64, 64), &refined),
        (Camera::orbit(&vol.info, 30.0, 20.0, 0.5, None, 64, 64), &lit_refined),
    ]
    .into_iter()
    .enumerate()
    {
        let (mut last_read, mut last_levels, mut steps) = (u64::MAX, Vec::new(), 0);
        for lod_pixels in [1.5, 3.0, 6.0] {
            let opts = StreamOptions { splat: splat.clone(), lod: LodOptions { lod_pixels, occlusion: 0.0 }, ..StreamOptions::default() };
            let source = Recording { inner: CachedFile::new(f.clone(), 1 << 30), read: Default::default() };
            let (film, st) = render_stream(&source, &cam, &opts).unwrap();
            let finest = st.bricks_per_level.iter().position(|&n| n > 0).unwrap();
            assert!(finest > 0, "lod {lod_pixels}: {:?}", st.bricks_per_level);
            assert_eq!(st.grid_level, Some(finest as u64), "lod {lod_pixels}");
            let mut read = source.read.lock().unwrap().clone();
            read.sort_unstable();
            read.dedup();
            assert!(read.iter().all(|&b| f.layout.brick_at(b).0 >= finest), "lod {lod_pixels}: a finer brick was read");
            let bytes: u64 = read.iter().map(|&b| f.entries[b as usize].frames.iter().map(|fr| fr.len as u64).sum::<u64>()).sum();
            if st.bricks_per_level != last_levels {
                assert!(bytes < last_read, "lod {lod_pixels}: {bytes} bytes read, {last_read} a step finer");
                steps += 1;
            }
            (last_read, last_levels) = (bytes, st.bricks_per_level.clone());
            let (fine, fs) = render_stream(&CachedFile::new(f.clone(), 1 << 30), &cam, &StreamOptions { field_finer: 9, ..opts.clone() }).unwrap();
            assert_eq!(fs.grid_level, Some(0));
            let p = psnr(&fine.to_rgb(), &film.to_rgb());
            assert!(p > 30.0, "lod {lod_pixels}, view {k}: {p:.1} dB from the level-0 field's image");
        }
        assert!(steps >= 2, "view {k}: {steps} steps changed the levels rendered");
    }
}
