//! The streaming renderer (DESIGN 5): selection from the index, loader threads that decode the
//! selected bricks through the cache and pass them over a bounded channel, splat workers that
//! take bricks in whatever order they arrive into private fixed-point films, and the sum.
//!
//! The image is the same bytes for any number of loaders and workers, any cache budget and any
//! loader order: every block's contribution is a function of the file and the camera alone,
//! and the films are summed in integers. A failure while loading stops every thread (a shared
//! flag; workers keep draining the channel so no loader blocks) and is returned naming the
//! brick.


mod reuse;
mod source;

pub use reuse::{Buffers, FrameMemory};
pub use source::{BrickSource, CachedFile};

use super::camera::Camera;
use super::fast::FastSplat;
use super::geometry::tile_of;
use super::{Block, Emission, FrameContext, RenderError, SplatOptions, MIN_CONTRIBUTION, SHAPE_TILE};
use super::emission::GainMemo;
use super::lod::{select, Culled, LodOptions};
use crate::cluster::partition::{Assignment, Distribution, Part};
use super::splat::{splat, splat_footprint, splat_footprint_cached, Film, PhaseWeights, Shape};
use crate::store::cache::CacheStats;
use crate::store::reader::{BrickVoxels, ReadError};
use glam::DVec3;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

/// Largest grid (cells) that view-refined attenuation sweeps each frame: the finest level that
/// fits is used (level 0 up to a 400^3 volume; 8 bytes a cell, 512 MiB at most).
pub const REFINE_MAX_CELLS: u64 = 1 << 26;

/// Called with (bricks splatted, bricks selected) as a frame goes.
#[derive(Clone)]
pub struct Progress(pub Arc<dyn Fn(u64, u64) + Send + Sync>);

impl std::fmt::Debug for Progress {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Progress")
    }
}

#[derive(Clone, Debug)]
pub struct StreamOptions {
    pub splat: SplatOptions,
    pub lod: LodOptions,
    /// Loader threads (at least 1).
    pub loaders: usize,
    /// Splat workers (0: all cores).
    pub workers: usize,
    /// Loader order: None walks the selection in order; Some(seed) shuffles it.
    pub shuffle: Option<u64>,
    pub progress: Option<Progress>,
    /// This process's share of the bricks (the whole job by default), and how bricks are
    /// dealt to ranks.
    pub part: Part,
    pub distribution: Distribution,
    /// Every block through the general per-block path, also where the fast path applies
    /// (refined attenuation, unlit: `FrameContext::fast_level`); the fast path's brute-force
    /// twin, for tests: the two give the same bytes.
    pub general_path: bool,
    /// The refined grid from every brick with material, also those whose material no
    /// rendered block's ray to the eye can meet (the partial grid's twin, for tests).
    pub full_grid: bool,
    /// The most cells the refined grid may have: it is the finest level within this
    /// ([`REFINE_MAX_CELLS`] by default; 8 bytes a cell while a frame is swept).
    pub grid_max_cells: u64,
}

impl Default for StreamOptions {
    fn default() -> Self {
        StreamOptions { splat: SplatOptions::default(), lod: LodOptions::default(), loaders: 1, workers: 0, shuffle: None, progress: None, part: Part::WHOLE, distribution: Distribution::default(), general_path: false, full_grid: false, grid_max_cells: REFINE_MAX_CELLS }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum StreamError {
    #[error(transparent)]
    Read(#[from] ReadError),
    #[error(transparent)]
    Render(#[from] RenderError),
}

#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct StreamStats {
    pub bricks_considered: u64,
    pub bricks_rendered: u64,
    pub bricks_culled: Culled,
    pub bricks_per_level: Vec<u64>,
    pub blocks_splatted: u64,
    /// Blocks of rendered bricks left out as occluded (refined attenuation: the light a block
    /// sends to the viewer is below the occlusion threshold).
    pub blocks_occluded: u64,
    pub planes_requested: u64,
    pub cache: CacheStats,
    /// Refined attenuation: bricks with material read into the extinction grid, and those
    /// left out because no rendered block's ray to the eye can meet them.
    pub grid_bricks: u64,
    pub grid_bricks_left_out: u64,
    /// The octree level the grid was swept at (the finest within `grid_max_cells`; None
    /// without refined attenuation).
    pub grid_level: Option<u64>,
    pub seconds_select: f64,
    /// Of which: reading the grid and sweeping the refined fields (view and lights).
    pub seconds_refine_read: f64,
    pub seconds_refine_sweep: f64,
    pub seconds_render: f64,
}

/// A brick ready to splat.
struct Loaded {
    brick: u64,
    voxels: Arc<BrickVoxels>,
    tau: Vec<Option<Arc<Vec<f32>>>>,
}

/// Renders a packed file.
pub fn render_stream(source: &dyn BrickSource, camera: &Camera, opts: &StreamOptions) -> Result<(Film, StreamStats), StreamError> {
    let file = source.file();
    let info = crate::store::format::volume_info(&file.header);
    let layout = &file.layout;
    let b = layout.brick as usize;
    let t0 = Instant::now();
    // Level-0 extinction for the eye-inside division, read through the source.
    let first_error: Mutex<Option<ReadError>> = Mutex::new(None);
    let sigma_at = |c: [usize; 3]| -> f32 {
        let bc = [c[0] / b, c[1] / b, c[2] / b].map(|v| v as u64);
        let i = layout.brick_index(0, bc);
        if file.entries[i as usize].is_empty() {
            return 0.0;
        }
        match source.voxels(i) {
            Ok(v) => v.sigma(c[0] % b + b * (c[1] % b + b * (c[2] % b))),
            Err(e) => {
                first_error.lock().unwrap().get_or_insert(e);
                0.0
            }
        }
    };
    let mut ctx = FrameContext::for_volume(&info, camera, &opts.splat, file.header.directions, &sigma_at)?;
    if let Some(e) = first_error.lock().unwrap().take() {
        return Err(e.into());
    }
    let mut selection = select(file, camera, &ctx, &opts.lod);
    if opts.part != Part::WHOLE {
        // Culling counts stay those of the whole job; what is rendered is this rank's share.
        let deal = Assignment::new(layout, &file.entries, opts.part.ranks, opts.distribution);
        selection.bricks.retain(|&b| opts.part.owns(&deal, b));
        selection.per_level.iter_mut().for_each(|n| *n = 0);
        for &b in &selection.bricks {
            selection.per_level[layout.brick_at(b).0] += 1;
        }
    }
    let (mut seconds_refine_read, mut seconds_refine_sweep) = (0.0, 0.0);
    let (mut grid_bricks, mut grid_bricks_left_out, mut grid_level) = (0, 0, None);
    let mut spare = source.take_buffers();
    let mut swept_from = None;
    if opts.splat.attenuation == super::Attenuation::Refined {
        let tr = Instant::now();
        // The finest level whose grid fits the budget, read whole (extinction only) and swept
        // along the true direction. Even when coarser levels are splatted: a coarse field
        // smears thin occluders (BENCHMARKS.md, "Where coarse levels serve").
        let l = (0..layout.levels()).find(|&l| layout.level_dims[l].iter().product::<u64>() <= opts.grid_max_cells).unwrap_or(layout.levels() - 1);
        grid_level = Some(l as u64);
        let d = layout.level_dims[l].map(|v| v as usize);
        let lb = layout.level_bricks[l];
        let material: Vec<[u64; 3]> = (0..lb[2])
            .flat_map(|z| (0..lb[1]).flat_map(move |y| (0..lb[0]).map(move |x| [x, y, z])))
            .filter(|&c| !file.entries[layout.brick_index(l, c) as usize].is_empty())
            .collect();
        // Every point of a rendered block's ray to the eye projects where the block does: a
        // brick whose box lies off the image or behind the eye holds nothing such a ray meets.
        // Its box is grown by a brick besides the kernel's reach, because the sweep's
        // interpolation spreads a shadow sideways (by about sqrt(steps) / 2 cells). Lights
        // see everything. The set depends on the view alone: every rank of a job reads the
        // same grid.
        let lit = !opts.splat.lighting.lights.is_empty();
        let margin = b as f64 + 3.0 * opts.splat.kernel_sigma;
        let with_material = material.len();
        let wanted: Vec<[u64; 3]> = if opts.full_grid || lit {
            material
        } else {
            material.into_iter().filter(|&c| crate::render::lod::off_view(camera, &crate::render::lod::grown_corners(file, l, c, margin)).is_none()).collect()
        };
        (grid_bricks, grid_bricks_left_out) = (wanted.len() as u64, (with_material - wanted.len()) as u64);
        let ids: Vec<u64> = wanted.iter().map(|&c| layout.brick_index(l, c)).collect();
        let key = (wanted.len() < with_material).then_some(&ids[..]);
        let build = || -> Result<Vec<f32>, ReadError> {
            let mut grid = vec![0f32; d[0] * d[1] * d[2]];
            // Decoded in parallel (through the cache, so the splat stage finds them there).
            use rayon::prelude::*;
            let decoded: Vec<([u64; 3], Arc<BrickVoxels>)> = wanted.par_iter().map(|&c| source.voxels(layout.brick_index(l, c)).map(|v| (c, v))).collect::<Result<_, _>>()?;
            // Into the grid a plane at a time, in parallel: each plane from the bricks of its
            // layer.
            let mut layers: Vec<Vec<([u64; 3], &BrickVoxels)>> = vec![Vec::new(); lb[2] as usize];
            for (c, v) in &decoded {
                layers[c[2] as usize].push((*c, v));
            }
            grid.par_chunks_mut(d[0] * d[1]).enumerate().for_each(|(gz, plane)| {
                let z = gz % b;
                for &([bx, by, _], v) in &layers[gz / b] {
                    let (x0, y0) = (bx as usize * b, by as usize * b);
                    let w = b.min(d[0] - x0);
                    for y in 0..b.min(d[1] - y0) {
                        let row = &mut plane[x0 + d[0] * (y0 + y)..][..w];
                        let base = b * (y + b * z);
                        for (x, g) in row.iter_mut().enumerate() {
                            *g = v.sigma(base + x);
                        }
                    }
                }
            });
            Ok(grid)
        };
        // The grid depends on the file alone: a source may keep it between frames.
        let grid = source.refine_grid(l, key, &build)?;
        seconds_refine_read = tr.elapsed().as_secs_f64();
        let ts = Instant::now();
        // Kept fields say how they were swept only from the grid they were swept from.
        if !spare.fields_grid.as_ref().is_some_and(|g| Arc::ptr_eq(g, &grid)) {
            spare.fields.iter_mut().for_each(|f| f.1 = None);
            spare.spans = Default::default();
        }
        // Blocks of level L take field level L - l: build as many as the coarsest needs.
        let top = selection.bricks.iter().map(|&b| layout.brick_at(b).0).max().unwrap_or(0);
        // On a thread of the pool: the sweeps' hundreds of parallel steps then fork and join
        // among its threads, instead of each being injected from outside and the caller woken
        // when it ends (two futex round trips a step).
        let (fields, spans) = (&mut spare.fields, &spare.spans);
        rayon::scope(|_| ctx.refine_reusing(&grid, d, (1u64 << l) as f64, top.saturating_sub(l), fields, spans));
        swept_from = Some(grid);
        seconds_refine_sweep = ts.elapsed().as_secs_f64();
    }
    let seconds_select = t0.elapsed().as_secs_f64();
    // Heaviest first (by the voxel frame's size, ties in index order), so that the frame
    // ends on small bricks: the workers then finish within a small brick of each other,
    // instead of one splatting a dense brick alone at the end.
    let mut order = selection.bricks.clone();
    order.sort_by_key(|&b| (std::cmp::Reverse(file.entries[b as usize].frames[0].len), b));
    if let Some(seed) = opts.shuffle {
        let mut s = seed | 1;
        for i in (1..order.len()).rev() {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            order.swap(i, (s % (i as u64 + 1)) as usize);
        }
    }
    let t1 = Instant::now();
    let workers = if opts.workers == 0 { std::thread::available_parallelism().map_or(1, |n| n.get()) } else { opts.workers };
    let loaders = opts.loaders.max(1);
    let next = AtomicUsize::new(0);
    let cancel = AtomicBool::new(false);
    let planes = AtomicUsize::new(0);
    let blocks = AtomicUsize::new(0);
    let blocks_occluded = AtomicUsize::new(0);
    // Blocks whose transmittance toward the viewer is below the occlusion threshold.
    let occluded_tau = if opts.lod.occlusion > 0.0 { -opts.lod.occlusion.ln() } else { f64::INFINITY };
    let bricks_done = AtomicUsize::new(0);
    let total = order.len() as u64;
    let fail = |e: ReadError| {
        first_error.lock().unwrap().get_or_insert(e);
        cancel.store(true, Ordering::SeqCst);
    };
    let (tx, rx) = crossbeam_channel::bounded::<Loaded>(2 * workers);
    let perspective = camera.is_perspective();
    let lit = opts.splat.lighting.is_lit();
    // Facing emission reads the blocks' normals, lit or not.
    let facing = ctx.gain_mode() == Emission::Facing;
    let spare_films = Mutex::new(std::mem::take(&mut spare.films));
    let films: Vec<Film> = std::thread::scope(|s| {
        for _ in 0..loaders {
            let tx = tx.clone();
            let (order, next, cancel, ctx, fail, planes) = (&order, &next, &cancel, &ctx, &fail, &planes);
            s.spawn(move || {
                let mut dirs = Vec::new();
                loop {
                    if cancel.load(Ordering::SeqCst) {
                        return;
                    }
                    let k = next.fetch_add(1, Ordering::SeqCst);
                    let Some(&brick) = order.get(k) else { return };
                    let voxels = match source.voxels(brick) {
                        Ok(v) => v,
                        Err(e) => return fail(e),
                    };
                    // The planes the view and lights look up here (all of a brick's blocks
                    // share them under orthographic projection; under perspective the corners
                    // and centre are sampled, and workers fetch any other on demand).
                    let (l, c) = file.layout.brick_at(brick);
                    let (lo, hi) = super::lod::brick_box(&file.layout, l, c);
                    dirs.clear();
                    let world = |p: [f64; 3]| DVec3::new(info.origin[0] + p[0] * info.spacing[0], info.origin[1] + p[1] * info.spacing[1], info.origin[2] + p[2] * info.spacing[2]);
                    ctx.directions_at(world([(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0, (lo[2] + hi[2]) / 2.0]), &mut dirs);
                    if perspective {
                        for k in 0..8 {
                            let p = [0, 1, 2].map(|a| if k >> a & 1 == 0 { lo[a] } else { hi[a] });
                            ctx.directions_at(world(p), &mut dirs);
                        }
                    }
                    let mut tau = vec![None; file.header.directions.count()];
                    for &d in &dirs {
                        match source.tau(brick, d) {
                            Ok(t) => tau[d] = Some(t),
                            Err(e) => return fail(e),
                        }
                        planes.fetch_add(1, Ordering::Relaxed);
                    }
                    if tx.send(Loaded { brick, voxels, tau }).is_err() {
                        return;
                    }
                }
            });
        }
        drop(tx);
        let handles: Vec<_> = (0..workers)
            .map(|_| {
                let rx = rx.clone();
                let (cancel, ctx, fail, planes, blocks, blocks_occluded, bricks_done, spare_films) = (&cancel, &ctx, &fail, &planes, &blocks, &blocks_occluded, &bricks_done, &spare_films);
                s.spawn(move || {
                    let reused = spare_films.lock().expect("film lock").pop();
                    let mut film = match reused {
                        Some((counts, zeroed)) => Film::reusing(camera.width, camera.height, counts, zeroed),
                        None => Film::new(camera.width, camera.height),
                    };
                    let mut scratch = crate::render::splat::Scratch::default();
                    // Levels whose blocks share a shape (orthographic): their weights per phase.
                    let mut phase_weights: Vec<PhaseWeights> = Vec::new();
                    let mut gain_memo = GainMemo::default();
                    let mut needed = Vec::with_capacity(8);
                    // Optical depth of the current block per direction: only the needed
                    // directions' entries are written, and only they are read.
                    let mut taus = vec![0f32; file.header.directions.count()];
                    let mut active_taus: Vec<f32> = Vec::new();
                    // Perspective: the footprint shapes of the brick's shape tiles, taken when
                    // first needed (None inside: the tile's blocks take their own).
                    let tiles_per_side = (b / SHAPE_TILE).max(1);
                    let mut tile_shapes: Vec<Option<Option<Shape>>> = Vec::new();
                    for mut item in rx.iter() {
                        if cancel.load(Ordering::SeqCst) {
                            continue; // drain, so that no loader waits on a full channel
                        }
                        let (l, c) = file.layout.brick_at(item.brick);
                        let scale = (1u64 << l) as f64;
                        needed.clear();
                        let mut n = 0;
                        let mut occluded_blocks = 0;
                        let voxels = item.voxels.clone();
                        // The refined depths of this level's blocks, read from the field's cells.
                        let block_field = ctx.refined_block_field(scale);
                        // Block `i` of the brick: its block coordinates in the level, its
                        // index-space centre and its world point. Bricks are a power of two
                        // blocks wide: shifts, not divisions.
                        let (shift, mask) = (b.trailing_zeros(), b - 1);
                        debug_assert!(b.is_power_of_two());
                        let place = |i: usize| {
                            let g = [c[0] as usize * b + (i & mask), c[1] as usize * b + ((i >> shift) & mask), c[2] as usize * b + (i >> (2 * shift))];
                            let centre = DVec3::new((g[0] as f64 + 0.5) * scale, (g[1] as f64 + 0.5) * scale, (g[2] as f64 + 0.5) * scale);
                            let world = DVec3::new(
                                info.origin[0] + centre.x * info.spacing[0],
                                info.origin[1] + centre.y * info.spacing[1],
                                info.origin[2] + centre.z * info.spacing[2],
                            );
                            (g, centre, world)
                        };
                        let fast = if opts.general_path { None } else { ctx.fast_level(scale).zip(block_field.as_ref()) };
                        if let Some((level, field)) = fast {
                            // The fast path: what prepare_block does there, in the same
                            // arithmetic (the general loop below is its twin in the tests).
                            // The blocks' field cells are read first, in a loop of loads alone
                            // (`BlockField::gather`): read between splats, each row's would
                            // stall on its own.
                            let active = voxels.active();
                            field.gather(active.iter().map(|&i| place(i as usize).0), &mut active_taus);
                            tile_shapes.clear();
                            tile_shapes.resize(if perspective { tiles_per_side.pow(3) } else { 0 }, None);
                            for (&i, &tau) in active.iter().zip(&active_taus) {
                                let i = i as usize;
                                let (g, centre, world) = place(i);
                                let tau = tau as f64;
                                if tau > occluded_tau {
                                    occluded_blocks += 1;
                                    continue;
                                }
                                let tile_shape = if perspective {
                                    let t = [i & mask, (i >> shift) & mask, i >> (2 * shift)].map(|x| x / SHAPE_TILE);
                                    *tile_shapes[t[0] + tiles_per_side * (t[1] + tiles_per_side * t[2])].get_or_insert_with(|| ctx.tile_shape(tile_of(g), scale))
                                } else {
                                    None
                                };
                                let (kernel, area) = match ctx.fast_splat(&level, world, tile_shape) {
                                    FastSplat::Off => continue,
                                    FastSplat::Screen(footprint, area) => (Some(footprint), area),
                                    FastSplat::General => (None, 0.0),
                                };
                                let e = voxels.emission(i);
                                let colour = [e[0] as f64, e[1] as f64, e[2] as f64];
                                let stored = || (voxels.sigma_bits(i), voxels.sigma(i) as f64);
                                let normal = || {
                                    let n = voxels.normal(i);
                                    DVec3::new(n[0] as f64, n[1] as f64, n[2] as f64)
                                };
                                let k = (-tau).exp() * level.gain(ctx, stored, world, normal, &mut gain_memo);
                                let c = [colour[0] * k, colour[1] * k, colour[2] * k];
                                if c[0].max(c[1]).max(c[2]) < MIN_CONTRIBUTION {
                                    continue;
                                }
                                match kernel {
                                    // One shape for the whole level: its weights per phase.
                                    Some(footprint) if level.shares_shape() => {
                                        if phase_weights.len() <= l {
                                            phase_weights.resize(l + 1, PhaseWeights::default());
                                        }
                                        splat_footprint_cached(&mut film, &footprint, area, c, &mut phase_weights[l], &mut scratch)
                                    }
                                    Some(footprint) => splat_footprint(&mut film, &footprint, area, c, &mut scratch),
                                    None => {
                                        // Refined and unlit: no stored direction is looked up.
                                        let block = Block { centre, scale, colour, alpha: 1.0, sigma: voxels.sigma(i) as f64, normal: DVec3::ZERO, view_tau: Some(tau) };
                                        let Some(v) = ctx.prepare_block(&block, &|_| 0.0, None) else { continue };
                                        splat(&mut film, &v.kernel, c, &mut scratch);
                                    }
                                }
                                n += 1;
                            }
                        }
                        // The general path: every other case, block by block.
                        let general: &[u32] = if fast.is_some() { &[] } else { voxels.active() };
                        for &i in general {
                            let i = i as usize;
                            let e = voxels.emission(i);
                            // Planes not predicted by the loader are fetched here.
                            let tau_of = |d: usize, item: &mut Loaded| -> Option<f32> {
                                if item.tau[d].is_none() {
                                    match source.tau(item.brick, d) {
                                        Ok(t) => {
                                            planes.fetch_add(1, Ordering::Relaxed);
                                            item.tau[d] = Some(t);
                                        }
                                        Err(e) => {
                                            fail(e);
                                            return None;
                                        }
                                    }
                                }
                                Some(item.tau[d].as_ref().unwrap()[i])
                            };
                            let (g, centre, world) = place(i);
                            // Orthographic: every block looks up the same directions.
                            if perspective || needed.is_empty() {
                                needed.clear();
                                ctx.directions_at(world, &mut needed);
                            }
                            for &d in &needed {
                                match tau_of(d, &mut item) {
                                    Some(t) => taus[d] = t,
                                    None => break,
                                }
                            }
                            if cancel.load(Ordering::Relaxed) {
                                break;
                            }
                            // Occluded blocks: light reaching the viewer below the occlusion
                            // threshold (see the bound in lod.rs).
                            let view_tau = match &block_field {
                                Some(f) => Some(f.at(g) as f64),
                                None => ctx.refined_view_tau(centre, scale),
                            };
                            if view_tau.is_some_and(|t| t > occluded_tau) {
                                occluded_blocks += 1;
                                continue;
                            }
                            let nn = if lit || facing { voxels.normal(i) } else { [0.0; 3] };
                            let block = Block {
                                centre,
                                scale,
                                colour: [e[0] as f64, e[1] as f64, e[2] as f64],
                                alpha: 1.0,
                                sigma: voxels.sigma(i) as f64,
                                normal: DVec3::new(nn[0] as f64, nn[1] as f64, nn[2] as f64),
                                view_tau,
                            };
                            if let Some(v) = ctx.prepare_block(&block, &|d| taus[d] as f64, None) {
                                let k = v.gain * (-v.tau_view).exp();
                                let c = [v.colour[0] * k, v.colour[1] * k, v.colour[2] * k];
                                if c[0].max(c[1]).max(c[2]) >= MIN_CONTRIBUTION {
                                    splat(&mut film, &v.kernel, c, &mut scratch);
                                    n += 1;
                                }
                            }
                        }
                        blocks.fetch_add(n, Ordering::Relaxed);
                        blocks_occluded.fetch_add(occluded_blocks, Ordering::Relaxed);
                        let done = bricks_done.fetch_add(1, Ordering::Relaxed) as u64 + 1;
                        if let Some(p) = &opts.progress {
                            (p.0)(done, total);
                        }
                    }
                    film
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().expect("a splat worker panicked")).collect()
    });
    if let Some(e) = first_error.into_inner().unwrap() {
        return Err(e.into());
    }
    // Sum the workers' films into the first (no extra image-sized buffer: at 16384^2 a film is
    // 6.4 GB).
    let mut films = films.into_iter();
    let mut film = films.next().unwrap_or_else(|| Film::new(camera.width, camera.height));
    let mut kept = Buffers::default();
    for mut f in films {
        film.merge_clearing(&mut f);
        kept.films.push((f.counts, true));
    }
    let stats = StreamStats {
        bricks_considered: selection.considered,
        bricks_rendered: selection.bricks.len() as u64,
        bricks_culled: selection.culled,
        bricks_per_level: selection.per_level,
        blocks_splatted: blocks.into_inner() as u64,
        blocks_occluded: blocks_occluded.into_inner() as u64,
        planes_requested: planes.into_inner() as u64,
        cache: source.cache_stats().unwrap_or_default(),
        grid_bricks,
        grid_bricks_left_out,
        grid_level,
        seconds_select,
        seconds_refine_read,
        seconds_refine_sweep,
        seconds_render: t1.elapsed().as_secs_f64(),
    };
    kept.fields = ctx.into_fields();
    if swept_from.is_some() {
        kept.spans = std::mem::take(&mut spare.spans);
    }
    kept.fields_grid = swept_from;
    source.keep_buffers(kept);
    Ok((film, stats))
}
