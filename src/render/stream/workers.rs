//! Loader threads that decode the selected bricks (and the direction planes the view and lights
//! look up) through the source and pass them over a bounded channel, and splat workers that take
//! bricks in whatever order they arrive into private fixed-point films.
//!
//! A failure while loading stops every thread (a shared flag; workers keep draining the channel
//! so no loader blocks) and is kept, the first one, for the caller.

use crate::model::volume::VolumeInfo;
use crate::render::camera::Camera;
use crate::render::emission::GainMemo;
use crate::render::fast::{BlockField, FastLevel, FastSplat};
use crate::render::geometry::tile_of;
use crate::render::lod::brick_box;
use crate::render::splat::{splat, splat_footprint, splat_footprint_cached, Film, PhaseWeights, Scratch, Shape};
use crate::render::{Block, Emission, FrameContext, MIN_CONTRIBUTION, SHAPE_TILE};
use crate::store::reader::{BrickVoxels, FvFile, ReadError};
use super::reuse::Buffers;
use super::{BrickSource, StreamOptions};
use glam::DVec3;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

/// A brick ready to splat.
struct Loaded {
    brick: u64,
    voxels: Arc<BrickVoxels>,
    tau: Vec<Option<Arc<Vec<f32>>>>,
}

/// Counters summed over a frame's threads.
#[derive(Default)]
pub(super) struct Counters {
    pub(super) planes: AtomicUsize,
    pub(super) blocks: AtomicUsize,
    pub(super) blocks_occluded: AtomicUsize,
    bricks_done: AtomicUsize,
}

/// What every loader and worker of one frame shares.
struct Frame<'a> {
    source: &'a dyn BrickSource,
    file: &'a FvFile,
    info: &'a VolumeInfo,
    ctx: &'a FrameContext<'a>,
    opts: &'a StreamOptions,
    counters: &'a Counters,
    cancel: AtomicBool,
    first_error: &'a Mutex<Option<ReadError>>,
    /// Blocks whose optical depth toward the viewer is past this are occluded.
    occluded_tau: f64,
    perspective: bool,
    /// Lit, or facing emission: blocks' normals are read.
    normals: bool,
    total: u64,
}

impl Frame<'_> {
    fn fail(&self, e: ReadError) {
        self.first_error.lock().unwrap().get_or_insert(e);
        self.cancel.store(true, Ordering::SeqCst);
    }

    fn cancelled(&self) -> bool {
        self.cancel.load(Ordering::SeqCst)
    }

    fn world(&self, p: [f64; 3]) -> DVec3 {
        let info = self.info;
        DVec3::new(info.origin[0] + p[0] * info.spacing[0], info.origin[1] + p[1] * info.spacing[1], info.origin[2] + p[2] * info.spacing[2])
    }
}

/// Splats the bricks of `order` on `opts.workers` threads, fed by `opts.loaders` loaders, each
/// worker into its own film (one of `films` first, to add to what it holds; else one of
/// `spare`'s, cleared); the films, or the first read error. The frame's counters go to
/// `counters`; `total` is the frame's bricks, for its progress (a frame may splat its bricks in
/// several calls).
#[expect(clippy::too_many_arguments, reason = "a frame's parts, shared by every call of it")]
pub(super) fn splat_bricks(source: &dyn BrickSource, camera: &Camera, ctx: &FrameContext, opts: &StreamOptions, order: &[u64], total: u64, counters: &Counters, films: Vec<Film>, spare: &mut Buffers) -> Result<Vec<Film>, ReadError> {
    let first_error = Mutex::new(None);
    let file = source.file();
    let info = crate::store::format::volume_info(&file.header);
    let workers = if opts.workers == 0 { std::thread::available_parallelism().map_or(1, |n| n.get()) } else { opts.workers };
    let frame = Frame {
        source,
        file,
        info: &info,
        ctx,
        opts,
        counters,
        cancel: AtomicBool::new(false),
        first_error: &first_error,
        occluded_tau: if opts.lod.occlusion > 0.0 { -opts.lod.occlusion.ln() } else { f64::INFINITY },
        perspective: camera.is_perspective(),
        normals: opts.splat.lighting.is_lit() || ctx.gain_mode() == Emission::Facing,
        total,
    };
    let next = AtomicUsize::new(0);
    let (tx, rx) = crossbeam_channel::bounded::<Loaded>(2 * workers);
    let spare_films = Mutex::new(std::mem::take(&mut spare.films));
    let carried = Mutex::new(films);
    let films = std::thread::scope(|s| {
        for _ in 0..opts.loaders.max(1) {
            let (tx, frame, next) = (tx.clone(), &frame, &next);
            s.spawn(move || load(frame, order, next, tx));
        }
        drop(tx);
        let handles: Vec<_> = (0..workers)
            .map(|_| {
                let (rx, frame, spare_films, carried) = (rx.clone(), &frame, &spare_films, &carried);
                s.spawn(move || {
                    let film = match carried.lock().expect("film lock").pop() {
                        Some(film) => film,
                        None => match spare_films.lock().expect("film lock").pop() {
                            Some((counts, zeroed)) => Film::reusing(camera.width, camera.height, counts, zeroed),
                            None => Film::new(camera.width, camera.height),
                        },
                    };
                    work(frame, rx, film)
                })
            })
            .collect();
        let mut films: Vec<Film> = handles.into_iter().map(|h| h.join().expect("a splat worker panicked")).collect();
        // Films no worker took (fewer workers than films carried) are still part of the image.
        films.extend(carried.lock().expect("film lock").drain(..));
        films
    });
    spare.films = spare_films.into_inner().expect("film lock");
    match first_error.into_inner().unwrap() {
        Some(e) => Err(e),
        None => Ok(films),
    }
}

/// A loader: takes the next brick of `order`, decodes it and the planes the view and lights
/// look up there, and sends it on, until the order is done or the frame cancelled.
fn load(frame: &Frame, order: &[u64], next: &AtomicUsize, tx: crossbeam_channel::Sender<Loaded>) {
    let (file, ctx) = (frame.file, frame.ctx);
    let mut dirs = Vec::new();
    loop {
        if frame.cancelled() {
            return;
        }
        let k = next.fetch_add(1, Ordering::SeqCst);
        let Some(&brick) = order.get(k) else { return };
        let voxels = match frame.source.voxels(brick) {
            Ok(v) => v,
            Err(e) => return frame.fail(e),
        };
        // The planes the view and lights look up here (all of a brick's blocks share them
        // under orthographic projection; under perspective the corners and centre are sampled,
        // and workers fetch any other on demand).
        let (l, c) = file.layout.brick_at(brick);
        let (lo, hi) = brick_box(&file.layout, l, c);
        dirs.clear();
        ctx.directions_at(frame.world([(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0, (lo[2] + hi[2]) / 2.0]), &mut dirs);
        if frame.perspective {
            for k in 0..8 {
                let p = [0, 1, 2].map(|a| if k >> a & 1 == 0 { lo[a] } else { hi[a] });
                ctx.directions_at(frame.world(p), &mut dirs);
            }
        }
        let mut tau = vec![None; file.header.directions.count()];
        for &d in &dirs {
            match frame.source.tau(brick, d) {
                Ok(t) => tau[d] = Some(t),
                Err(e) => return frame.fail(e),
            }
            frame.counters.planes.fetch_add(1, Ordering::Relaxed);
        }
        if tx.send(Loaded { brick, voxels, tau }).is_err() {
            return;
        }
    }
}

/// One worker's state, kept from brick to brick.
struct Worker {
    film: Film,
    scratch: Scratch,
    /// Levels whose blocks share a shape (orthographic): their weights per phase.
    phase_weights: Vec<PhaseWeights>,
    gain_memo: GainMemo,
    needed: Vec<usize>,
    /// Optical depth of the current block per direction: only the needed directions' entries
    /// are written, and only they are read.
    taus: Vec<f32>,
    active_taus: Vec<f32>,
    /// Perspective: the footprint shapes of the brick's shape tiles, taken when first needed
    /// (None inside: the tile's blocks take their own).
    tile_shapes: Vec<Option<Option<Shape>>>,
}

/// A splat worker: every brick that arrives into its own film, until the loaders are done.
fn work(frame: &Frame, rx: crossbeam_channel::Receiver<Loaded>, film: Film) -> Film {
    let mut w = Worker {
        film,
        scratch: Scratch::default(),
        phase_weights: Vec::new(),
        gain_memo: GainMemo::default(),
        needed: Vec::with_capacity(8),
        taus: vec![0f32; frame.file.header.directions.count()],
        active_taus: Vec::new(),
        tile_shapes: Vec::new(),
    };
    for mut item in rx.iter() {
        if frame.cancelled() {
            continue; // drain, so that no loader waits on a full channel
        }
        let (l, c) = frame.file.layout.brick_at(item.brick);
        let brick = BrickBlocks::new(frame, l, c);
        // The refined depths of this level's blocks, read from the field's cells.
        let block_field = frame.ctx.refined_block_field(brick.scale);
        let fast = if frame.opts.twins.general_path { None } else { frame.ctx.fast_level(brick.scale).zip(block_field.as_ref()) };
        let (n, occluded) = match fast {
            Some((level, field)) => splat_fast(frame, &mut w, &item, &brick, l, &level, field),
            None => splat_general(frame, &mut w, &mut item, &brick, block_field.as_ref()),
        };
        frame.counters.blocks.fetch_add(n, Ordering::Relaxed);
        frame.counters.blocks_occluded.fetch_add(occluded, Ordering::Relaxed);
        let done = frame.counters.bricks_done.fetch_add(1, Ordering::Relaxed) as u64 + 1;
        if let Some(p) = &frame.opts.progress {
            (p.0)(done, frame.total);
        }
    }
    w.film
}

/// Where the blocks of one brick are. Bricks are a power of two blocks wide: shifts, not
/// divisions.
struct BrickBlocks {
    c: [u64; 3],
    b: usize,
    shift: u32,
    mask: usize,
    scale: f64,
    origin: DVec3,
    spacing: DVec3,
}

impl BrickBlocks {
    fn new(frame: &Frame, l: usize, c: [u64; 3]) -> Self {
        let b = frame.file.layout.brick as usize;
        debug_assert!(b.is_power_of_two());
        BrickBlocks { c, b, shift: b.trailing_zeros(), mask: b - 1, scale: (1u64 << l) as f64, origin: DVec3::from_array(frame.info.origin), spacing: DVec3::from_array(frame.info.spacing) }
    }

    /// Block `i` of the brick: its block coordinates in the level, its index-space centre and
    /// its world point.
    #[inline]
    fn place(&self, i: usize) -> ([usize; 3], DVec3, DVec3) {
        let (c, b, shift, mask, scale) = (self.c, self.b, self.shift, self.mask, self.scale);
        let g = [c[0] as usize * b + (i & mask), c[1] as usize * b + ((i >> shift) & mask), c[2] as usize * b + (i >> (2 * shift))];
        let centre = DVec3::new((g[0] as f64 + 0.5) * scale, (g[1] as f64 + 0.5) * scale, (g[2] as f64 + 0.5) * scale);
        let world = DVec3::new(self.origin.x + centre.x * self.spacing.x, self.origin.y + centre.y * self.spacing.y, self.origin.z + centre.z * self.spacing.z);
        (g, centre, world)
    }

    /// Block `i`'s shape tile within the brick.
    #[inline]
    fn tile(&self, i: usize) -> [usize; 3] {
        [i & self.mask, (i >> self.shift) & self.mask, i >> (2 * self.shift)].map(|x| x / SHAPE_TILE)
    }
}

/// The fast path (refined attenuation, unlit): what `prepare_block` does there, in the same
/// arithmetic (the general path is its twin in the tests). Returns the blocks splatted and
/// those occluded.
fn splat_fast(frame: &Frame, w: &mut Worker, item: &Loaded, brick: &BrickBlocks, l: usize, level: &FastLevel, field: &BlockField) -> (usize, usize) {
    let (ctx, voxels) = (frame.ctx, &item.voxels);
    let scale = brick.scale;
    let (mut n, mut occluded) = (0, 0);
    // The blocks' field cells are read first, in a loop of loads alone (`BlockField::gather`):
    // read between splats, each row's would stall on its own.
    let active = voxels.active();
    field.gather(active.iter().map(|&i| brick.place(i as usize).0), &mut w.active_taus);
    let tiles_per_side = (brick.b / SHAPE_TILE).max(1);
    w.tile_shapes.clear();
    w.tile_shapes.resize(if frame.perspective { tiles_per_side.pow(3) } else { 0 }, None);
    for (&i, &tau) in active.iter().zip(&w.active_taus) {
        let i = i as usize;
        let (g, centre, world) = brick.place(i);
        let tau = tau as f64 + ctx.own_view_tau(voxels.sigma(i) as f64, scale, world);
        if tau > frame.occluded_tau {
            occluded += 1;
            continue;
        }
        let tile_shape = if frame.perspective {
            let t = brick.tile(i);
            *w.tile_shapes[t[0] + tiles_per_side * (t[1] + tiles_per_side * t[2])].get_or_insert_with(|| ctx.tile_shape(tile_of(g), scale))
        } else {
            None
        };
        let (kernel, area) = match ctx.fast_splat(level, world, tile_shape) {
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
        let k = (-tau).exp() * level.gain(ctx, stored, world, normal, &mut w.gain_memo);
        let c = [colour[0] * k, colour[1] * k, colour[2] * k];
        if c[0].max(c[1]).max(c[2]) < MIN_CONTRIBUTION {
            continue;
        }
        match kernel {
            // One shape for the whole level: its weights per phase.
            Some(footprint) if level.shares_shape() => {
                if w.phase_weights.len() <= l {
                    w.phase_weights.resize(l + 1, PhaseWeights::default());
                }
                splat_footprint_cached(&mut w.film, &footprint, area, c, &mut w.phase_weights[l], &mut w.scratch)
            }
            Some(footprint) => splat_footprint(&mut w.film, &footprint, area, c, &mut w.scratch),
            None => {
                // Refined and unlit: no stored direction is looked up.
                let block = Block { centre, scale, colour, alpha: 1.0, sigma: voxels.sigma(i) as f64, normal: DVec3::ZERO, view_tau: Some(tau) };
                let Some(v) = ctx.prepare_block(&block, &|_| 0.0, None) else { continue };
                splat(&mut w.film, &v.kernel, c, &mut w.scratch);
            }
        }
        n += 1;
    }
    (n, occluded)
}

/// The general path: every other case, block by block. Returns the blocks splatted and those
/// occluded.
fn splat_general(frame: &Frame, w: &mut Worker, item: &mut Loaded, brick: &BrickBlocks, block_field: Option<&BlockField>) -> (usize, usize) {
    let (ctx, voxels) = (frame.ctx, item.voxels.clone());
    let scale = brick.scale;
    let (mut n, mut occluded) = (0, 0);
    w.needed.clear();
    for &i in voxels.active() {
        let i = i as usize;
        let e = voxels.emission(i);
        // Planes not predicted by the loader are fetched here.
        let tau_of = |d: usize, item: &mut Loaded| -> Option<f32> {
            if item.tau[d].is_none() {
                match frame.source.tau(item.brick, d) {
                    Ok(t) => {
                        frame.counters.planes.fetch_add(1, Ordering::Relaxed);
                        item.tau[d] = Some(t);
                    }
                    Err(e) => {
                        frame.fail(e);
                        return None;
                    }
                }
            }
            Some(item.tau[d].as_ref().unwrap()[i])
        };
        let (g, centre, world) = brick.place(i);
        // Orthographic: every block looks up the same directions.
        if frame.perspective || w.needed.is_empty() {
            w.needed.clear();
            ctx.directions_at(world, &mut w.needed);
        }
        for &d in &w.needed {
            match tau_of(d, item) {
                Some(t) => w.taus[d] = t,
                None => break,
            }
        }
        if frame.cancel.load(Ordering::Relaxed) {
            break;
        }
        // Occluded blocks: light reaching the viewer below the occlusion threshold (see the
        // bound in lod.rs).
        let view_tau = match block_field {
            Some(f) => Some(f.at(g) as f64),
            None => ctx.refined_view_tau(centre, scale),
        }
        .map(|t| t + ctx.own_view_tau(voxels.sigma(i) as f64, scale, world));
        if view_tau.is_some_and(|t| t > frame.occluded_tau) {
            occluded += 1;
            continue;
        }
        let nn = if frame.normals { voxels.normal(i) } else { [0.0; 3] };
        let block = Block {
            centre,
            scale,
            colour: [e[0] as f64, e[1] as f64, e[2] as f64],
            alpha: 1.0,
            sigma: voxels.sigma(i) as f64,
            normal: DVec3::new(nn[0] as f64, nn[1] as f64, nn[2] as f64),
            view_tau,
        };
        let taus = &w.taus;
        if let Some(v) = ctx.prepare_block(&block, &|d| taus[d] as f64, None) {
            let k = v.gain * (-v.tau_view).exp();
            let c = [v.colour[0] * k, v.colour[1] * k, v.colour[2] * k];
            if c[0].max(c[1]).max(c[2]) >= MIN_CONTRIBUTION {
                splat(&mut w.film, &v.kernel, c, &mut w.scratch);
                n += 1;
            }
        }
    }
    (n, occluded)
}
