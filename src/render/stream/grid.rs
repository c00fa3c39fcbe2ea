//! A frame's refined attenuation, before any splat: the extinction grid of the finest level that
//! fits the budget, read through the source from the bricks a rendered block's ray can meet,
//! and the view's and lights' fields swept over it.

use crate::render::FrameContext;
use crate::render::camera::Camera;
use crate::render::lod::{grown_corners, off_view, Selection};
use crate::store::reader::{BrickVoxels, ReadError};
use super::reuse::Buffers;
use super::{BrickSource, StreamOptions};
use rayon::prelude::*;
use std::sync::Arc;
use std::time::Instant;

/// What sweeping the refined fields did, for the frame's statistics and the next frame.
#[derive(Default)]
pub(super) struct Refined {
    /// Bricks with material read into the grid, and those left out because no rendered
    /// block's ray to the eye can meet them.
    pub(super) grid_bricks: u64,
    pub(super) grid_bricks_left_out: u64,
    /// The level the grid was swept at.
    pub(super) grid_level: Option<u64>,
    /// Slabs the grid was read and swept in (0: whole).
    pub(super) grid_slabs: u64,
    pub(super) seconds_read: f64,
    pub(super) seconds_sweep: f64,
    /// The grid the fields were swept from (kept with them for the next frame).
    pub(super) swept_from: Option<Arc<Vec<f32>>>,
}

/// The level whose grid the frame's fields are swept over when it fits the cap: that of the
/// finest blocks rendered, whose cells are then those blocks' (their own occlusion is
/// [`crate::render::frame::own_cell_tau`]'s), or `field_finer` levels finer (down to level 0).
pub(super) fn field_level(file: &crate::store::reader::FvFile, opts: &StreamOptions, selection: &Selection) -> usize {
    selection.bricks.iter().map(|&b| file.layout.brick_at(b).0).min().unwrap_or(0).saturating_sub(opts.field_finer)
}

/// Bricks decoded at a time into a grid: the cache's budget holds the decoded bricks, and a
/// grid would otherwise hold all of its bricks decoded on top of it.
const FILL_BATCH: usize = 64;

/// Writes into `grid` (zeros) the extinction of the cells of level `l`'s grid (`d` cells)
/// from `off` on, `gd` of them (the whole grid, or a slab's slices), from the level's bricks
/// `bricks` (the others are empty or unseen), decoded through the source (so the splat stage
/// finds them in the cache) [`FILL_BATCH`] at a time in parallel, each batch written a plane
/// at a time in parallel.
#[expect(clippy::too_many_arguments, reason = "the grid, the part of it filled and the bricks it comes from")]
pub(super) fn fill(source: &dyn BrickSource, l: usize, bricks: &[[u64; 3]], d: [usize; 3], off: [usize; 3], gd: [usize; 3], grid: &mut [f32]) -> Result<(), ReadError> {
    let layout = &source.file().layout;
    let b = layout.brick as usize;
    debug_assert_eq!(grid.len(), gd.iter().product::<usize>());
    for batch in bricks.chunks(FILL_BATCH) {
        let decoded: Vec<([u64; 3], Arc<BrickVoxels>)> = batch.par_iter().map(|&c| source.voxels(layout.brick_index(l, c)).map(|v| (c, v))).collect::<Result<_, _>>()?;
        grid.par_chunks_mut(gd[0] * gd[1]).enumerate().for_each(|(lz, plane)| {
            let gz = lz + off[2];
            let z = gz % b;
            for ([bx, by, bz], v) in &decoded {
                if *bz as usize != gz / b {
                    continue;
                }
                let (x0, x1) = ((*bx as usize * b).max(off[0]), (*bx as usize * b + b).min(d[0]).min(off[0] + gd[0]));
                let (y0, y1) = ((*by as usize * b).max(off[1]), (*by as usize * b + b).min(d[1]).min(off[1] + gd[1]));
                for y in y0..y1 {
                    let row = &mut plane[gd[0] * (y - off[1])..][..gd[0]];
                    let base = b * (y % b + b * z);
                    for x in x0..x1 {
                        row[x - off[0]] = v.sigma(base + x % b);
                    }
                }
            }
        });
    }
    Ok(())
}

/// Reads the grid and sweeps `ctx`'s refined fields (view and lights), into `spare`'s buffers
/// where they fit.
pub(super) fn refine(source: &dyn BrickSource, camera: &Camera, opts: &StreamOptions, ctx: &mut FrameContext, selection: &Selection, spare: &mut Buffers) -> Result<Refined, ReadError> {
    let file = source.file();
    let layout = &file.layout;
    let b = layout.brick as usize;
    let tr = Instant::now();
    // The level the frame's finest blocks are rendered at (or `field_finer` finer), or the
    // finest coarser one whose grid fits the budget, read whole (extinction only) and swept
    // along the true direction: a frame's work and bytes follow the levels it renders.
    let l = field_level(file, opts, selection);
    let l = (l..layout.levels()).find(|&l| layout.level_dims[l].iter().product::<u64>() <= opts.grid_max_cells).unwrap_or(layout.levels() - 1);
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
    let wanted: Vec<[u64; 3]> = if opts.twins.full_grid || lit {
        material
    } else {
        material.into_iter().filter(|&c| off_view(camera, &grown_corners(file, l, c, margin)).is_none()).collect()
    };
    let ids: Vec<u64> = wanted.iter().map(|&c| layout.brick_index(l, c)).collect();
    let key = (wanted.len() < with_material).then_some(&ids[..]);
    let build = || -> Result<Vec<f32>, ReadError> {
        let mut grid = vec![0f32; d[0] * d[1] * d[2]];
        fill(source, l, &wanted, d, [0; 3], d, &mut grid)?;
        Ok(grid)
    };
    // The grid depends on the file alone: a source may keep it between frames.
    let grid = source.refine_grid(l, key, &build)?;
    let seconds_read = tr.elapsed().as_secs_f64();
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
    Ok(Refined {
        grid_bricks: wanted.len() as u64,
        grid_bricks_left_out: (with_material - wanted.len()) as u64,
        grid_level: Some(l as u64),
        grid_slabs: 0,
        seconds_read,
        seconds_sweep: ts.elapsed().as_secs_f64(),
        swept_from: Some(grid),
    })
}
