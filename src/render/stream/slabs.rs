//! A frame whose field's grid is over the cap, unlit, orthographic or seen from an eye outside
//! the volume within one pyramid of its fan, refined and splatted a slab at a time: the slabs
//! are the grid level's brick layers along the sweep's slice axis, taken from the viewer's
//! side. Each slab's extinction is read from the cache (with the near field's slices in front
//! of it and the slice behind), swept with the rays carried from the slab before, and its
//! bricks are splatted. A coarser level's field is coarsened from each slab (its cells lie in
//! one slab, so the sums are the whole grid's) and gathered into that level's brick layer,
//! whose bricks are splatted when the layer is complete.
//!
//! Every block reads the depth the whole grid's sweep gives it, and the films are summed in
//! integers: the image is the whole grid's, bit for bit, in about one slab's memory.

use crate::model::attenuation::refined::{coarsen, copy_slices, recycle, scratch_any, Cells, GridSpans, SlabSweep, TauField, Toward};
use crate::render::geometry::to_index_pos;
use crate::render::camera::Camera;
use crate::render::frame::Refined as Fields;
use crate::render::lod::{grown_corners, off_view, Selection};
use crate::render::splat::Film;
use crate::render::{Attenuation, FrameContext};
use crate::store::reader::{FvFile, ReadError};
use super::grid::Refined;
use super::reuse::Buffers;
use super::workers::{splat_bricks, Counters};
use super::{BrickSource, StreamOptions};
use std::time::Instant;

/// The level and the sweep of the frame's view field slab by slab, if the frame goes so:
/// refined and unlit with the grid of its field's level ([`super::grid::field_level`]) over
/// the cap; orthographic with the eye plane clear of the volume, or perspective with the eye
/// outside the volume seeing all of it within one pyramid of its fan (`SlabSweep::new`); and
/// every rendered level's cells within one slab (the coarsest rendered no more than a brick's
/// width of levels above the field's, the volume wider than one of its cells across the
/// slabs).
pub(super) fn plan(file: &FvFile, camera: &Camera, opts: &StreamOptions, ctx: &FrameContext, selection: &Selection) -> Option<Plan> {
    let layout = &file.layout;
    if opts.splat.attenuation != Attenuation::Refined || opts.splat.lighting.is_lit() || ctx.ortho_inside || selection.bricks.is_empty() {
        return None;
    }
    let l0 = super::grid::field_level(file, opts, selection);
    if layout.level_dims[l0].iter().product::<u64>() <= opts.grid_max_cells {
        return None;
    }
    let d = layout.level_dims[l0].map(|v| v as usize);
    let cell = (1u64 << l0) as f64;
    let toward = match ctx.fixed_view {
        Some((dir, _)) => Toward::Direction(dir),
        None => Toward::Point(to_index_pos(ctx.info, camera.eye) / cell),
    };
    let sweep = SlabSweep::new(d, ctx.info.spacing.map(|s| s * cell), toward, Cells::NearMaterial)?;
    let top = selection.bricks.iter().map(|&b| layout.brick_at(b).0).max().unwrap_or(0) - l0;
    let a = sweep.axis();
    (top <= layout.brick.trailing_zeros() as usize && (0..3).filter(|&k| k != a).all(|k| d[k] > 1 << top)).then_some(Plan { level: l0, top, sweep })
}

/// How a frame goes slab by slab: the field's level, how many levels above it the coarsest
/// rendered is, and the sweep.
pub(super) struct Plan {
    level: usize,
    top: usize,
    sweep: SlabSweep,
}

/// Renders the frame's bricks (`order`, the loading order) slab by slab as its [`plan`] says,
/// into the workers' films; what the refinement did, for the frame's statistics.
#[expect(clippy::too_many_arguments, reason = "the frame's parts, as the whole-grid path takes them")]
pub(super) fn render(source: &dyn BrickSource, camera: &Camera, opts: &StreamOptions, ctx: &mut FrameContext, order: &[u64], counters: &Counters, spare: &mut Buffers, plan: Plan) -> Result<(Vec<Film>, Refined), ReadError> {
    let Plan { level: l0, top, mut sweep } = plan;
    let file = source.file();
    let layout = &file.layout;
    let b = layout.brick as usize;
    let d = layout.level_dims[l0].map(|v| v as usize);
    let a = sweep.axis();
    let falling = sweep.falling();
    let nl = d[a].div_ceil(b);
    let slab = |j: usize| j * b..((j + 1) * b).min(d[a]);
    // The slab at which a brick `l` levels above the field's in layer `m` along the axis is
    // complete: the last of its slabs from the viewer's side.
    let completing = |l: usize, m: usize| if falling { m << l } else { ((m + 1) << l).min(nl) - 1 };
    let mut groups: Vec<Vec<u64>> = vec![Vec::new(); nl];
    for &brick in order {
        let (l, c) = layout.brick_at(brick);
        groups[completing(l - l0, c[a] as usize)].push(brick);
    }
    let views: Vec<usize> = if falling { (0..nl).rev().collect() } else { (0..nl).collect() };
    // Slabs behind the last one with bricks to splat are not swept.
    let last = views.iter().rposition(|&j| !groups[j].is_empty()).expect("a frame with bricks");
    // The field level's bricks with material that a rendered block's ray can meet, per layer
    // along the axis (as the whole grid reads them: see `grid::refine`).
    let lb = layout.level_bricks[l0];
    let margin = b as f64 + 3.0 * opts.splat.kernel_sigma;
    let mut layers: Vec<Vec<[u64; 3]>> = vec![Vec::new(); nl];
    let (mut with_material, mut wanted) = (0u64, 0u64);
    for z in 0..lb[2] {
        for y in 0..lb[1] {
            for x in 0..lb[0] {
                let c = [x, y, z];
                if file.entries[layout.brick_index(l0, c) as usize].is_empty() {
                    continue;
                }
                with_material += 1;
                if opts.twins.full_grid || off_view(camera, &grown_corners(file, l0, c, margin)).is_none() {
                    wanted += 1;
                    layers[c[a] as usize].push(c);
                }
            }
        }
    }
    // Each coarser level's cells, and the layer of its bricks being gathered.
    let level_dims: Vec<[usize; 3]> = (0..=top).scan(d, |dk, k| {
        if k > 0 {
            *dk = dk.map(|n| n.div_ceil(2));
        }
        Some(*dk)
    }).collect();
    let mut gathering: Vec<Option<(usize, TauField)>> = (0..=top).map(|_| None).collect();
    let (mut seconds_read, mut seconds_sweep) = (0.0, 0.0);
    let mut films = Vec::new();
    let mut grid = Vec::new();
    let mut out = Vec::new();
    for &j in &views[..=last] {
        let own = slab(j);
        let input = sweep.input(&own);
        let tr = Instant::now();
        let mut ld = d;
        ld[a] = input.len();
        let bricks: Vec<[u64; 3]> = (input.start / b..=(input.end - 1) / b).flat_map(|m| layers[m].iter().copied()).collect();
        grid = crate::model::attenuation::refined::zeroed(grid, ld.iter().product());
        super::grid::fill(source, l0, &bricks, d, axis_point(a, input.start), ld, &mut grid)?;
        seconds_read += tr.elapsed().as_secs_f64();
        let ts = Instant::now();
        let field = sweep.run(&own, &grid, std::mem::take(&mut out));
        // The coarser levels' cells of this slab, into their layers.
        if top > 0 {
            let mut od = d;
            od[a] = own.len();
            let from = own.start - input.start;
            let own_sigma = slices(&grid, ld, a, from, own.len(), od);
            let own_field = TauField { dims: od, data: slices(&field.data, ld, a, from, own.len(), od) };
            let coarse = coarsen(&own_field, &own_sigma, top, &GridSpans::default());
            recycle([own_sigma, own_field.data]);
            for (k, piece) in (1..=top).zip(coarse) {
                let (s0, m) = (own.start >> k, (own.start >> k) / b);
                let layer = m * b..(m * b + b).min(level_dims[k][a]);
                if gathering[k].as_ref().is_none_or(|(at, _)| *at != m) {
                    let mut dims = level_dims[k];
                    dims[a] = layer.len();
                    gathering[k] = Some((m, TauField { dims, data: crate::model::attenuation::refined::scratch(dims.iter().product()) }));
                }
                let (_, target) = gathering[k].as_mut().expect("a layer being gathered");
                copy_slices(&piece.data, piece.dims, 0, &mut target.data, target.dims, s0 - layer.start, piece.dims[a], a);
                recycle([piece.data]);
            }
        }
        seconds_sweep += ts.elapsed().as_secs_f64();
        // The field's own level from the input's first slice, and the layers complete here.
        let mut levels = vec![field];
        let mut origins = vec![axis_point(a, input.start)];
        for (k, g) in gathering.iter_mut().enumerate().skip(1) {
            let done = g.as_ref().is_some_and(|(m, _)| completing(k, *m) == j);
            let (m, field) = if done { g.take().expect("a complete layer") } else { (0, TauField { dims: [0; 3], data: Vec::new() }) };
            levels.push(field);
            origins.push(axis_point(a, m * b));
        }
        ctx.refined = Some((Fields { levels, origins }, (1u64 << l0) as f64));
        let splatted = splat_bricks(source, camera, ctx, opts, &groups[j], order.len() as u64, counters, films, spare);
        let (fields, _) = ctx.refined.take().expect("the slab's fields");
        let mut levels = fields.levels.into_iter();
        out = levels.next().expect("the slab's field").data;
        recycle(levels.map(|f| f.data));
        films = splatted?;
    }
    recycle([grid, out]);
    let refined = Refined { grid_bricks: wanted, grid_bricks_left_out: with_material - wanted, grid_level: Some(l0 as u64), grid_slabs: (last + 1) as u64, seconds_read, seconds_sweep, swept_from: None };
    Ok((films, refined))
}

/// The point `at` along axis `a`, zero on the others.
fn axis_point(a: usize, at: usize) -> [usize; 3] {
    let mut p = [0; 3];
    p[a] = at;
    p
}

/// The `n` slices from `from` along axis `a` of a grid of `dims` cells, as a grid of `out`
/// cells (`dims` but for `n` along `a`), in a pooled buffer.
fn slices(data: &[f32], dims: [usize; 3], a: usize, from: usize, n: usize, out: [usize; 3]) -> Vec<f32> {
    debug_assert_eq!(out[a], n);
    let mut v = scratch_any(out.iter().product());
    copy_slices(data, dims, from, &mut v, out, 0, n, a);
    v
}
