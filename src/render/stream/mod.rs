//! The streaming renderer (DESIGN 5): selection from the index, loader threads that decode the
//! selected bricks through the cache and pass them over a bounded channel, splat workers that
//! take bricks in whatever order they arrive into private fixed-point films, and the sum.
//!
//! The image is the same bytes for any number of loaders and workers, any cache budget and any
//! loader order: every block's contribution is a function of the file and the camera alone,
//! and the films are summed in integers. A failure while loading stops every thread (a shared
//! flag; workers keep draining the channel so no loader blocks) and is returned naming the
//! brick.

mod grid;
mod reuse;
mod slabs;
mod source;
mod workers;

pub use reuse::{Buffers, FrameMemory};
pub use source::{BrickSource, CachedFile};

use crate::cluster::partition::{Assignment, Distribution, Part};
use crate::model::volume::VolumeInfo;
use crate::store::cache::CacheStats;
use crate::store::reader::{FvFile, ReadError};
use super::camera::Camera;
use super::lod::{select, Culled, LodOptions, Selection};
use super::splat::Film;
use super::{FrameContext, RenderError, SplatOptions};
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

/// How the streaming renderer renders a frame of a packed file.
#[derive(Clone, Debug)]
pub struct StreamOptions {
    /// The splat kernel's settings.
    pub splat: SplatOptions,
    /// Level of detail and occlusion culling.
    pub lod: LodOptions,
    /// Loader threads (at least 1).
    pub loaders: usize,
    /// Splat workers (0: all cores).
    pub workers: usize,
    /// Loader order: None walks the selection in order; Some(seed) shuffles it.
    pub shuffle: Option<u64>,
    /// Called as bricks are splatted.
    pub progress: Option<Progress>,
    /// This process's share of the bricks (the whole job by default), and how bricks are
    /// dealt to ranks.
    pub part: Part,
    /// How bricks are dealt to ranks.
    pub distribution: Distribution,
    /// The fast paths' brute-force twins, for tests.
    #[doc(hidden)]
    pub twins: crate::testing::Twins,
    /// The most cells the refined grid may have whole ([`REFINE_MAX_CELLS`] by default; 8
    /// bytes a cell while a frame is swept): a grid over it goes slab by slab where the view
    /// allows, else the grid is the finest coarser level within this.
    pub grid_max_cells: u64,
    /// How many levels finer than the finest level rendered the refined fields are swept at
    /// (down to level 0; 0 by default: a frame's work and bytes then follow the levels it
    /// renders, and each coarse cell shades itself as a homogeneous block; one finer costs 8
    /// times the grid for a more accurate coarse view).
    pub field_finer: usize,
}

impl Default for StreamOptions {
    fn default() -> Self {
        StreamOptions { splat: SplatOptions::default(), lod: LodOptions::default(), loaders: 1, workers: 0, shuffle: None, progress: None, part: Part::WHOLE, distribution: Distribution::default(), twins: Default::default(), grid_max_cells: REFINE_MAX_CELLS, field_finer: 0 }
    }
}

/// Why a frame could not be streamed.
#[derive(Debug, thiserror::Error)]
pub enum StreamError {
    /// Reading or decoding a brick failed (the error names it).
    #[error(transparent)]
    Read(#[from] ReadError),
    /// The renderer refused its options.
    #[error(transparent)]
    Render(#[from] RenderError),
}

/// What a frame did, counted over its threads.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct StreamStats {
    /// Bricks the selection looked at.
    pub bricks_considered: u64,
    /// Bricks splatted (this rank's share).
    pub bricks_rendered: u64,
    /// Bricks left out, by reason.
    pub bricks_culled: Culled,
    /// Bricks splatted per octree level.
    pub bricks_per_level: Vec<u64>,
    /// Blocks splatted.
    pub blocks_splatted: u64,
    /// Blocks of rendered bricks left out as occluded (refined attenuation: the light a block
    /// sends to the viewer is below the occlusion threshold).
    pub blocks_occluded: u64,
    /// Direction planes read for the stored lookups.
    pub planes_requested: u64,
    /// The brick cache's counters, over its life.
    pub cache: CacheStats,
    /// Refined attenuation: bricks with material read into the extinction grid, and those
    /// left out because no rendered block's ray to the eye can meet them.
    pub grid_bricks: u64,
    #[allow(missing_docs, reason = "documented with grid_bricks")]
    pub grid_bricks_left_out: u64,
    /// The octree level the grid was swept at: the finest rendered (or `field_finer` finer),
    /// else the finest coarser one within `grid_max_cells` where the grid cannot go slab by
    /// slab; None without refined attenuation.
    pub grid_level: Option<u64>,
    /// Slabs the grid was read and swept in, each splatted as it was swept (0: the grid was
    /// read whole). A grid over `grid_max_cells` goes slab by slab where it can
    /// (unlit; orthographic with the eye plane clear of the volume, or perspective with the
    /// eye outside it and every cell within one pyramid of the eye), else the grid is the
    /// finest level within the cap.
    pub grid_slabs: u64,
    /// Seconds of selection and refined attenuation, before any splat.
    pub seconds_select: f64,
    /// Of which: reading the grid and sweeping the refined fields (view and lights).
    pub seconds_refine_read: f64,
    /// 
    pub seconds_refine_sweep: f64,
    /// Seconds of loading and splatting.
    pub seconds_render: f64,
}

/// Renders a packed file.
pub fn render_stream(source: &dyn BrickSource, camera: &Camera, opts: &StreamOptions) -> Result<(Film, StreamStats), StreamError> {
    let file = source.file();
    let t0 = Instant::now();
    let info = crate::store::format::volume_info(&file.header);
    let mut ctx = frame_context(source, &info, camera, opts)?;
    let selection = select_share(file, camera, &ctx, opts);
    let mut spare = source.take_buffers();
    let order = loading_order(file, &selection.bricks, opts.shuffle);
    let counters = workers::Counters::default();
    let (films, refined, seconds_select, seconds_render) = if let Some(plan) = slabs::plan(file, camera, opts, &ctx, &selection) {
        // Read, swept and splatted a slab at a time: the render's time is the slabs' but
        // for their reading and sweeping.
        let seconds_select = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let (films, refined) = slabs::render(source, camera, opts, &mut ctx, &order, &counters, &mut spare, plan)?;
        let seconds_render = t1.elapsed().as_secs_f64() - refined.seconds_read - refined.seconds_sweep;
        (films, refined, seconds_select, seconds_render)
    } else {
        let refined = if opts.splat.attenuation == super::Attenuation::Refined { grid::refine(source, camera, opts, &mut ctx, &selection, &mut spare)? } else { grid::Refined::default() };
        let seconds_select = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let films = workers::splat_bricks(source, camera, &ctx, opts, &order, order.len() as u64, &counters, Vec::new(), &mut spare)?;
        (films, refined, seconds_select, t1.elapsed().as_secs_f64())
    };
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
        blocks_splatted: counters.blocks.into_inner() as u64,
        blocks_occluded: counters.blocks_occluded.into_inner() as u64,
        planes_requested: counters.planes.into_inner() as u64,
        cache: source.cache_stats().unwrap_or_default(),
        grid_bricks: refined.grid_bricks,
        grid_bricks_left_out: refined.grid_bricks_left_out,
        grid_level: refined.grid_level,
        grid_slabs: refined.grid_slabs,
        seconds_select,
        seconds_refine_read: refined.seconds_read,
        seconds_refine_sweep: refined.seconds_sweep,
        seconds_render,
    };
    kept.fields = ctx.into_fields();
    if refined.swept_from.is_some() {
        kept.spans = std::mem::take(&mut spare.spans);
    }
    kept.fields_grid = refined.swept_from;
    source.keep_buffers(kept);
    Ok((film, stats))
}

/// The frame's shared terms, with level-0 extinction (for the eye-inside division) read
/// through the source.
fn frame_context<'a>(source: &dyn BrickSource, info: &'a VolumeInfo, camera: &'a Camera, opts: &'a StreamOptions) -> Result<FrameContext<'a>, StreamError> {
    let file = source.file();
    let layout = &file.layout;
    let b = layout.brick as usize;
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
    let ctx = FrameContext::for_volume(info, camera, &opts.splat, file.header.directions, &sigma_at)?;
    match first_error.into_inner().unwrap() {
        Some(e) => Err(e.into()),
        None => Ok(ctx),
    }
}

/// The bricks the view needs, of this process's share (culling counts stay those of the whole
/// job).
fn select_share(file: &FvFile, camera: &Camera, ctx: &FrameContext, opts: &StreamOptions) -> Selection {
    let mut selection = select(file, camera, ctx, &opts.lod);
    if opts.part != Part::WHOLE {
        let layout = &file.layout;
        let deal = Assignment::new(layout, &file.entries, opts.part.ranks, opts.distribution);
        selection.bricks.retain(|&b| opts.part.owns(&deal, b));
        selection.per_level.iter_mut().for_each(|n| *n = 0);
        for &b in &selection.bricks {
            selection.per_level[layout.brick_at(b).0] += 1;
        }
    }
    selection
}

/// Heaviest first (by the voxel frame's size, ties in index order), so that the frame ends on
/// small bricks: the workers then finish within a small brick of each other, instead of one
/// splatting a dense brick alone at the end. A seed shuffles the order instead (for tests: the
/// image does not depend on it).
fn loading_order(file: &FvFile, bricks: &[u64], shuffle: Option<u64>) -> Vec<u64> {
    let mut order = bricks.to_vec();
    order.sort_by_key(|&b| (std::cmp::Reverse(file.entries[b as usize].frames[0].len), b));
    if let Some(seed) = shuffle {
        let mut s = seed | 1;
        for i in (1..order.len()).rev() {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            order.swap(i, (s % (i as u64 + 1)) as usize);
        }
    }
    order
}
