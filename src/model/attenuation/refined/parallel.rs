//! The orthographic sweep: parallel rays, crossed slice by slice in batches of slices, in
//! parallel over bands of rows; whole, or a slab of slices at a time ([`SlabSweep`]) with the
//! rays carried from slab to slab.

use crate::model::attenuation::refined::axes::{SliceAxes, Spans};
use crate::model::attenuation::refined::fan::{band_ghosts, band_row, shifted_band_ends};
use crate::model::attenuation::refined::rows::{add_row, add_row_scaled, far_row_shifted, reach_of, shift_weights, Shift};
use crate::model::attenuation::refined::{near_slices, recycle, scratch, scratch_any, slice_axis, zeroed, Cells, GridSpans, TauField, BAND, BATCH, RING_BYTES};
use super::{Grid, Sweep};
use glam::DVec3;
use rayon::prelude::*;
use std::ops::Range;

/// The order in which a sweep crosses a grid's slices: the slice axis and its slices over the
/// whole grid, from the viewer's side (from the high index down when `falling`), and the near
/// field's depth. An orthographic sweep's and a single pyramid's alike.
#[derive(Clone, Copy, Debug)]
struct SliceOrder {
    a: usize,
    na: usize,
    falling: bool,
    near: usize,
}

impl SliceOrder {
    /// The grid slice crossed at step `t` (steps start on the viewer's side).
    fn slice_of(&self, t: usize) -> usize {
        if self.falling { self.na - 1 - t } else { t }
    }

    /// The steps of the slices `own` (a range of slice indices).
    fn steps_of(&self, own: &Range<usize>) -> Range<usize> {
        if self.falling { self.na - own.end..self.na - own.start } else { own.clone() }
    }

    /// The slice indices of the steps `steps`.
    fn slices_of(&self, steps: &Range<usize>) -> Range<usize> {
        if self.falling { self.na - steps.end..self.na - steps.start } else { steps.clone() }
    }

    /// The steps whose slices a window writing the steps `own` reads: the near field's slices
    /// in front of them, and the slice behind the last (cells near material look one cell
    /// ahead).
    fn read_steps(&self, own: &Range<usize>) -> Range<usize> {
        own.start - own.start.min(self.near)..(own.end + 1).min(self.na)
    }
}

/// What an orthographic sweep toward one direction keeps over the whole grid, whichever
/// slices it is given at a time: the order of its slices, the step, and the lattice of rays
/// (`rb` by `rc`, from `ub0, uc0`).
#[derive(Clone, Copy, Debug)]
struct Lattice {
    slices: SliceOrder,
    /// World length of one step along the slice axis.
    l: f64,
    sb: f64,
    sc: f64,
    ub0: i64,
    uc0: i64,
    rb: usize,
    rc: usize,
}

impl Lattice {
    fn new(dims: [usize; 3], spacing: [f64; 3], toward: DVec3) -> Lattice {
        let d = toward.to_array();
        let a = slice_axis(toward);
        let ax = SliceAxes::new(a, dims);
        let (b, c) = (ax.b, ax.c);
        let s = [d[0] / d[a].abs(), d[1] / d[a].abs(), d[2] / d[a].abs()];
        let l = ((s[0] * spacing[0]).powi(2) + (s[1] * spacing[1]).powi(2) + (s[2] * spacing[2]).powi(2)).sqrt();
        let (na, nb, nc) = (dims[a], dims[b], dims[c]);
        let (sb, sc) = (s[b], s[c]);
        let span = (na as f64 - 1.0).max(0.0);
        let (ub0, ub1) = ((span * sb).min(0.0).floor() as i64 - 1, (nb as f64 - 1.0 + (span * sb).max(0.0)).ceil() as i64 + 1);
        let (uc0, uc1) = ((span * sc).min(0.0).floor() as i64 - 1, (nc as f64 - 1.0 + (span * sc).max(0.0)).ceil() as i64 + 1);
        let (rb, rc) = ((ub1 - ub0 + 1) as usize, (uc1 - uc0 + 1) as usize);
        let slices = SliceOrder { a, na, falling: s[a] > 0.0, near: near_slices(sb.abs().max(sc.abs())) };
        Lattice { slices, l, sb, sc, ub0, uc0, rb, rc }
    }
}

/// A sweep taken a slab of slices at a time along its slice axis, from the viewer's side:
/// orthographic, or toward an eye outside the grid that sees all of it within one pyramid of
/// its fan (`fan::single_pyramid`). Each slab is given with the slices in front of it that its
/// near field reaches and the one behind it ([`SlabSweep::input`]), and the rays are carried
/// to the next. Every cell gets the bits the whole grid's sweep gives it; only one slab's
/// extinction and depth need be held at a time.
#[derive(Debug)]
pub struct SlabSweep {
    kind: SlabKind,
    dims: [usize; 3],
    spacing: [f64; 3],
    cells: Cells,
    rays: Vec<f32>,
    /// The next step a slab must start at.
    next: usize,
}

#[derive(Debug)]
enum SlabKind {
    Direction(Lattice),
    /// The eye, and its one pyramid's side and slices (in order from the eye).
    Point { e: [f64; 3], positive: bool, slices: SliceOrder },
}

impl SlabSweep {
    /// A sweep of a grid of `dims` cells of `spacing` toward `toward` (index space), for the
    /// cells `cells` asks for; None toward a point that does not see the grid within one
    /// pyramid from outside its span.
    pub fn new(dims: [usize; 3], spacing: [f64; 3], toward: super::Toward, cells: Cells) -> Option<SlabSweep> {
        let kind = match toward {
            super::Toward::Direction(d) => SlabKind::Direction(Lattice::new(dims, spacing, d)),
            super::Toward::Point(eye) => {
                let e = eye.to_array();
                let (a, positive, near) = super::fan::single_pyramid(dims, e)?;
                SlabKind::Point { e, positive, slices: SliceOrder { a, na: dims[a], falling: !positive, near } }
            }
        };
        let rays = match &kind {
            SlabKind::Direction(lat) => scratch(lat.rb * lat.rc),
            SlabKind::Point { .. } => Vec::new(),
        };
        Some(SlabSweep { kind, dims, spacing, cells, rays, next: 0 })
    }

    /// The order of the slices it crosses.
    fn order(&self) -> SliceOrder {
        match self.kind {
            SlabKind::Direction(ref lat) => lat.slices,
            SlabKind::Point { slices, .. } => slices,
        }
    }

    /// The slice axis (slabs are ranges of slices along it).
    pub fn axis(&self) -> usize {
        self.order().a
    }

    /// Whether slabs go from the high slice index down (else up).
    pub fn falling(&self) -> bool {
        self.order().falling
    }

    /// The slices (indices along the slice axis) whose extinction sweeping the slab `own`
    /// reads.
    pub fn input(&self, own: &Range<usize>) -> Range<usize> {
        let order = self.order();
        order.slices_of(&order.read_steps(&order.steps_of(own)))
    }

    /// Sweeps the slab of slices `own`, the next from the viewer's side, given the extinction
    /// of its [`SlabSweep::input`] slices (`sigma`, the grid's layout with only those slices
    /// along the slice axis) into `out` (any contents). The field has the input's cells; only
    /// those of `own` are written, the others are zero.
    pub fn run(&mut self, own: &Range<usize>, sigma: &[f32], out: Vec<f32>) -> TauField {
        let order = self.order();
        let steps = order.steps_of(own);
        assert_eq!(steps.start, self.next, "slabs are swept in order from the viewer's side");
        assert!(steps.end <= order.na && steps.start < steps.end, "a slab of the grid's slices");
        self.next = steps.end;
        let read = order.read_steps(&steps);
        let slices = order.slices_of(&read);
        let mut dims = self.dims;
        dims[order.a] = slices.len();
        assert_eq!(sigma.len(), dims.iter().product::<usize>(), "the slab's input slices");
        let mut out = zeroed(out, sigma.len());
        match self.kind {
            SlabKind::Direction(ref lat) => {
                let window = Window { steps, first: read.start, first_slice: slices.start };
                run_window(Grid { sigma, dims, spacing: self.spacing }, lat, &window, self.cells, out, &GridSpans::default(), RING_BYTES, &mut self.rays)
            }
            SlabKind::Point { e, positive, slices: SliceOrder { a, .. } } => {
                let spans = SliceAxes::new(a, dims).spans(sigma);
                let window = super::fan::FanWindow { sigma, dims, spans: &spans, steps, first: read.start, first_slice: slices.start };
                super::fan::sweep_window(self.dims, self.spacing, e, (a, positive), self.cells, &window, &mut self.rays, &mut out);
                TauField { dims, data: out }
            }
        }
    }
}

impl Drop for SlabSweep {
    fn drop(&mut self) {
        recycle([std::mem::take(&mut self.rays)]);
    }
}

/// The steps a sweep's call writes (`steps`), and the first step and grid slice of the slices
/// it is given (the near field's slices in front of `steps` and, last, the slice behind).
struct Window {
    steps: Range<usize>,
    first: usize,
    first_slice: usize,
}

/// [`Sweep::run`] toward a direction: the whole grid as one window.
pub(super) fn sweep_parallel(sweep: Sweep<'_>, toward: DVec3, spans: &GridSpans) -> TauField {
    let Sweep { grid, cells, out, clean, ring_bytes, .. } = sweep;
    let lat = Lattice::new(grid.dims, grid.spacing, toward);
    let out = if clean && out.len() == grid.sigma.len() { out } else { zeroed(out, grid.sigma.len()) };
    if grid.sigma.is_empty() {
        return TauField { dims: grid.dims, data: out };
    }
    let mut rays = scratch(lat.rb * lat.rc);
    let window = Window { steps: 0..lat.slices.na, first: 0, first_slice: 0 };
    let field = run_window(grid, &lat, &window, cells, out, spans, ring_bytes, &mut rays);
    recycle([rays]);
    field
}

/// What both paths of an orthographic sweep share: the grid given (the window's slices), the
/// lattice, the steps written, and the group of steps.
struct Walk<'a> {
    sigma: &'a [f32],
    dims: [usize; 3],
    cells: Cells,
    ax: SliceAxes,
    lat: &'a Lattice,
    nb: usize,
    nc: usize,
    /// The given slice of each step from `first` (indices into the given grid).
    order: Vec<usize>,
    /// The first step given, and the steps written.
    first: usize,
    steps: Range<usize>,
    spans: &'a Spans,
    nears: Vec<Shift>,
    group: usize,
    ring: usize,
}

/// Sweeps the steps `window.steps` of the grid `grid` holds (its slices those of the steps
/// from `window.first`), the rays `rays` having gathered every step before
/// `window.steps.start - near` and gathering on up to `window.steps.end - near`.
///
/// Rays are updated a band of rows at a time through a group of steps (a band stays in
/// cache). Slices along y or z are read where they are, and a cell is finished in the step
/// that gives its far field (its near field needs only the slices in front), by the band that
/// owns its row, straight into the grid; slices along x are gathered in batches of `BATCH`,
/// their far fields kept in slots (only for x-slices) until their step. For the slices `near`
/// steps ahead, the far field their cells take from the rays as they are before step t - near
/// is computed at that step, so no copy of the rays is kept; two batches of extinction planes
/// are held (the near field reaches back into the previous one).
#[expect(clippy::too_many_arguments, reason = "the sweep's parts, taken apart by its two callers")]
fn run_window(grid: Grid<'_>, lat: &Lattice, window: &Window, cells: Cells, mut out: Vec<f32>, spans: &GridSpans, ring_bytes: usize, rays: &mut [f32]) -> TauField {
    let Grid { sigma, dims, .. } = grid;
    let SliceOrder { a, near, .. } = lat.slices;
    let ax = SliceAxes::new(a, dims);
    let (nb, nc) = (dims[ax.b], dims[ax.c]);
    let given = dims[a];
    let order: Vec<usize> = (window.first..window.first + given).map(|t| lat.slices.slice_of(t) - window.first_slice).collect();
    let spans = spans.along(&ax, sigma);
    // Steps are taken `group` at a time (fewer when a slot is large); the far fields wait in a
    // ring of slots, each written at step t - near and read at step t.
    let group = (ring_bytes / (4 * nb * nc)).saturating_sub(near).clamp(1, BATCH);
    let ring = group + near;
    let nears: Vec<Shift> = (1..=near).map(|j| shift_weights(j as f64 * lat.sb, j as f64 * lat.sc)).collect();
    let walk = Walk { sigma, dims, cells, ax, lat, nb, nc, order, first: window.first, steps: window.steps.clone(), spans, nears, group, ring };
    if a != 0 {
        in_place(&walk, &mut out, rays);
    } else {
        let mut pending: Vec<Vec<f32>> = (0..ring).map(|_| scratch_any(nb * nc)).collect();
        let plane_len = nc * BATCH * nb;
        let mut planes = [scratch_any(plane_len), scratch_any(plane_len)];
        gathered(&walk, &mut out, rays, &mut pending, &mut planes);
        let [p0, p1] = planes;
        recycle(pending.into_iter().chain([p0, p1]));
    }
    TauField { dims, data: out }
}

/// Slices whose rows are contiguous in `sigma` (a is not x) are read where they are (a step
/// reads only columns within one of a row's material, as from a gathered copy), each sample
/// scaled by the step length as it is read, and a cell is finished in the step that gives its
/// far field, by the band of rays that owns its row, straight into the grid (as in the sweep
/// toward a point); the first `near` slices have no far field.
fn in_place(w: &Walk, out: &mut [f32], rays: &mut [f32]) {
    let Walk { sigma, dims, cells, ref ax, lat, nb, nc, ref order, first, ref steps, spans, ref nears, group, .. } = *w;
    let Lattice { slices: SliceOrder { a, na, near, .. }, l, sb, sc, ub0, uc0, rb, rc } = *lat;
    let at_step = |t: usize| order[t - first];
    let span_of = |ia: usize, ic: usize| spans.of(ia, ic);
    let wanted = |ia: usize, ic: usize| spans.wanted(cells, ia, ic);
    let plane_row = |u: usize, y: usize| -> &[f32] {
        let ia = at_step(u);
        let at = if a == 1 { dims[0] * (ia + dims[1] * y) } else { dims[0] * (y + dims[1] * ia) };
        &sigma[at..][..nb]
    };
    // `dst += (wl, wr)` taps of row `y` of slice `u` at column shift `ox`, over the part of
    // `lo..hi` that reaches its material.
    let add_plane_row = |dst: &mut [f32], lo: usize, hi: usize, u: usize, y: i64, (ox, wl, wr): (i64, f32, f32)| {
        if y >= 0 && y < nc as i64 {
            let (l2, h2) = reach_of(span_of(at_step(u), y as usize), ox, lo, hi);
            if l2 < h2 {
                add_row_scaled::<true>(dst, l2, h2, plane_row(u, y as usize), ox, wl, wr, l as f32);
            }
        }
    };
    let near_field = |row: &mut [f32], lo: usize, hi: usize, u: usize, ic: usize| {
        for (j, &(ox, oy, w)) in nears.iter().enumerate().take(u.min(near)) {
            for (dy, wl, wr) in [(0, w[0], w[1]), (1, w[2], w[3])] {
                add_plane_row(row, lo, hi, u - j - 1, ic as i64 + oy + dy, (ox, wl, wr));
            }
        }
    };
    for u in steps.start..steps.end.min(near) {
        ax.slice_rows(out, &[at_step(u)]).pop().expect("one slice").into_par_iter().enumerate().with_min_len(8).for_each(|(ic, row)| {
            let (lo, hi) = wanted(at_step(u), ic);
            if lo < hi {
                row[lo..hi].fill(0.0);
                near_field(row, lo, hi, u, ic);
            }
        });
    }
    // Step t writes the slice of step t + near (and gathers step t's): the window's steps'
    // from the near field's depth in front of them.
    let (s0, s1) = (steps.start.max(near) - near, steps.end.saturating_sub(near));
    for g0 in (s0..s1).step_by(group) {
        let ts = g0..s1.min(g0 + group);
        let fars: Vec<Shift> = ts.clone().map(|t| shift_weights((t + near) as f64 * sb - ub0 as f64, (t + near) as f64 * sc - uc0 as f64)).collect();
        let gathers: Vec<Shift> = ts.clone().map(|t| shift_weights(ub0 as f64 - t as f64 * sb, uc0 as f64 - t as f64 * sc)).collect();
        let bands = rc.div_ceil(BAND);
        let us: Vec<usize> = ts.clone().map(|t| at_step(t + near)).collect();
        let mut per_band: Vec<Vec<(usize, Vec<&mut [f32]>)>> = (0..bands).map(|_| Vec::with_capacity(ts.len())).collect();
        for (&(_, oy, _), rows) in fars.iter().zip(ax.slice_rows(out, &us)) {
            let mut rows = rows.into_iter();
            let mut from = 0;
            for (p, to) in per_band.iter_mut().zip(shifted_band_ends(oy, bands, nc)) {
                p.push((from, rows.by_ref().take(to - from).collect()));
                from = to;
            }
        }
        let ghosts = band_ghosts(&rays, rb, rc);
        rays.par_chunks_mut(BAND * rb).zip(per_band).zip(ghosts).enumerate().for_each_init(Vec::new, |scratch, (m, ((band, mut pieces), mut ghost))| {
            let r0 = m * BAND;
            for (s, (ic0, rows)) in pieces.iter_mut().enumerate() {
                let (t, (ox, oy, w)) = (ts.start + s, fars[s]);
                let u = t + near;
                let row_at = |y: usize| band_row(band, &ghost, r0, rb, y);
                for (i, row) in rows.iter_mut().enumerate() {
                    let ic = *ic0 + i;
                    let (lo, hi) = wanted(at_step(u), ic);
                    if lo >= hi {
                        continue;
                    }
                    let ray_row = |dy: i64| Some(ic as i64 + oy + dy).filter(|&y| y >= 0 && y < rc as i64).map(|y| row_at(y as usize));
                    far_row_shifted(row, lo, hi, ray_row(0), ray_row(1), ox, w, scratch);
                    near_field(row, lo, hi, u, ic);
                }
                // The rays need slice t only for the far fields of later slices.
                if u + 1 < na {
                    let (gx, gy, gw) = gathers[s];
                    let gather = |row: &mut [f32], j: usize| {
                        for (dy, wl, wr) in [(0, gw[0], gw[1]), (1, gw[2], gw[3])] {
                            add_plane_row(row, 0, rb, t, j as i64 + gy + dy, (gx, wl, wr));
                        }
                    };
                    for (j, row) in band.chunks_mut(rb).enumerate() {
                        gather(row, r0 + j);
                    }
                    if let Some(g) = &mut ghost {
                        gather(g, r0 + BAND);
                    }
                }
            }
        });
    }
}

/// Slices along x, gathered in batches of `BATCH` (a sweep along x would otherwise touch a
/// cache line per cell and slice), their far fields kept in the ring of `pending` slots until
/// their step.
fn gathered(w: &Walk, out: &mut [f32], rays: &mut [f32], pending: &mut [Vec<f32>], planes: &mut [Vec<f32>; 2]) {
    let Walk { sigma, cells, ref ax, lat, nb, nc, ref order, first, ref steps, spans, ref nears, group, ring, .. } = *w;
    let Lattice { slices: SliceOrder { na, near, .. }, l, sb, sc, ub0, uc0, rb, rc } = *lat;
    let at_step = |t: usize| order[t - first];
    let span_of = |ia: usize, ic: usize| spans.of(ia, ic);
    let wanted = |ia: usize, ic: usize| spans.wanted(cells, ia, ic);
    // The slices given, but for the one behind the window (read only for the cells it asks
    // for).
    let batches: Vec<&[usize]> = order[..steps.end - first].chunks(BATCH).collect();
    for (bi, ias) in batches.iter().enumerate() {
        let (prev, cur) = if bi % 2 == 0 { let (x, y) = planes.split_at_mut(1); (&y[0], &mut x[0]) } else { let (x, y) = planes.split_at_mut(1); (&x[0], &mut y[0]) };
        // Only the columns a sweep step reads: a row's material and one cell either side
        // (`reach_of`); the rest of the buffer is stale and never read.
        ax.gather_cols(sigma, ias, l as f32, cur, &|ia, ic| {
            let (lo, hi) = span_of(ia, ic);
            if lo >= hi {
                (0, 0)
            } else {
                ((lo as usize).saturating_sub(1), (hi as usize + 1).min(nb))
            }
        });
        let cur: &[f32] = cur;
        // `dst += wl * plane[i + ox] + wr * plane[i + ox + 1]` over `lo..hi` for row `ic` of
        // the plane of step `t` (within this batch or the one before), scaled by the step
        // length when gathered.
        let t0 = first + bi * BATCH;
        let add_plane_row = |dst: &mut [f32], lo: usize, hi: usize, t: usize, ic: usize, ox: i64, wl: f32, wr: f32| {
            let (buf, k): (&[f32], usize) = if t >= t0 { (cur, t - t0) } else { (prev.as_slice(), t + BATCH - t0) };
            add_row(dst, lo, hi, &buf[(ic * BATCH + k) * nb..][..nb], ox, wl, wr);
        };
        // Ray `j` gathers step `t`'s slice (`ia`) at its shift.
        let gather_ray = |row: &mut [f32], j: usize, t: usize, ia: usize, (ox, oy, w): Shift| {
            for (dy, wl, wr) in [(0, w[0], w[1]), (1, w[2], w[3])] {
                let y = j as i64 + oy + dy;
                if y >= 0 && y < nc as i64 {
                    let (l2, h2) = reach_of(span_of(ia, y as usize), ox, 0, rb);
                    if l2 < h2 {
                        add_plane_row(row, l2, h2, t, y as usize, ox, wl, wr);
                    }
                }
            }
        };
        for g0 in (0..ias.len()).step_by(group) {
            let ts = t0 + g0..t0 + ias.len().min(g0 + group);
            // Per step: the far field of slice t + near (its slice and shift), from the rays
            // before step t; the shift at which the rays gather slice t.
            // Only the far fields of the window's own slices.
            let fars: Vec<Option<(usize, Shift)>> = ts.clone().map(|t| (t + near < na && steps.contains(&(t + near))).then(|| (at_step(t + near), shift_weights((t + near) as f64 * sb - ub0 as f64, (t + near) as f64 * sc - uc0 as f64)))).collect();
            let gathers: Vec<Shift> = ts.clone().map(|t| shift_weights(ub0 as f64 - t as f64 * sb, uc0 as f64 - t as f64 * sc)).collect();
            // The rays a band of rows at a time through the group's steps, as in the sweep
            // toward a point: a cell row belongs to the band of its first ray row, and the
            // row after the band is carried along as a copy.
            let bands = rc.div_ceil(BAND);
            let mut slots: Vec<Option<&mut Vec<f32>>> = pending.iter_mut().map(Some).collect();
            let mut per_band: Vec<Vec<Option<(usize, &mut [f32])>>> = (0..bands).map(|_| Vec::with_capacity(ts.len())).collect();
            for (t, far) in ts.clone().zip(&fars) {
                let Some((_, (_, oy, _))) = far else {
                    per_band.iter_mut().for_each(|p| p.push(None));
                    continue;
                };
                let slot = slots[(t + near) % ring].take().expect("a group's far fields go to distinct slots");
                let mut rest: &mut [f32] = &mut slot[..nb * nc];
                let mut from = 0;
                for (p, to) in per_band.iter_mut().zip(shifted_band_ends(*oy, bands, nc)) {
                    let (piece, r) = std::mem::take(&mut rest).split_at_mut((to - from) * nb);
                    rest = r;
                    p.push(Some((from, piece)));
                    from = to;
                }
            }
            let ghosts = band_ghosts(&rays, rb, rc);
            rays.par_chunks_mut(BAND * rb).zip(per_band).zip(ghosts).enumerate().for_each_init(Vec::new, |scratch, (m, ((band, mut pieces), mut ghost))| {
                let r0 = m * BAND;
                for (s, piece) in pieces.iter_mut().enumerate() {
                    let t = ts.start + s;
                    if let (Some((ia_n, (ox, oy, w))), Some((ic0, piece))) = (fars[s], piece) {
                        let row_at = |y: usize| band_row(band, &ghost, r0, rb, y);
                        for (i, far_row) in piece.chunks_mut(nb).enumerate() {
                            let ic = *ic0 + i;
                            // Only the cells asked for are read back from the slot (at step
                            // t + near, the same slice's cells): clear those, not the row.
                            let (lo, hi) = wanted(ia_n, ic);
                            if lo >= hi {
                                continue;
                            }
                            let ray_row = |dy: i64| Some(ic as i64 + oy + dy).filter(|&y| y >= 0 && y < rc as i64).map(|y| row_at(y as usize));
                            far_row_shifted(far_row, lo, hi, ray_row(0), ray_row(1), ox, w, scratch);
                        }
                    }
                    // Step t's slice serves only far fields of the steps near on: past the
                    // window's, the next window gathers it.
                    if t + near < steps.end {
                        for (j, row) in band.chunks_mut(rb).enumerate() {
                            gather_ray(row, r0 + j, t, at_step(t), gathers[s]);
                        }
                        if let Some(g) = &mut ghost {
                            gather_ray(g, r0 + BAND, t, at_step(t), gathers[s]);
                        }
                    }
                }
            });
            // The output of each slice: its far field (computed at step t - near) and the near
            // field from the planes of the steps in between, the cells asked for of each row
            // (zeros included: see `clean`) straight into the grid.
            let pending: &[Vec<f32>] = &pending;
            ax.out_rows(out, &order[ts.start - first..ts.end - first]).into_par_iter().enumerate().with_min_len(2).for_each_init(|| vec![0f32; nb], |row, (ic, mut target)| {
                for (k, t) in ts.clone().enumerate().filter(|(_, t)| steps.contains(t)) {
                    let ia = at_step(t);
                    let (lo, hi) = wanted(ia, ic);
                    if lo >= hi {
                        continue;
                    }
                    if t >= near {
                        row[lo..hi].copy_from_slice(&pending[t % ring][ic * nb + lo..ic * nb + hi]);
                    } else {
                        row[lo..hi].fill(0.0);
                    }
                    for (j, &(ox, oy, w)) in nears.iter().enumerate().take(t.min(near)) {
                        let tj = t - j - 1;
                        for (dy, wl, wr) in [(0, w[0], w[1]), (1, w[2], w[3])] {
                            let y = ic as i64 + oy + dy;
                            if y >= 0 && y < nc as i64 {
                                let (l2, h2) = reach_of(span_of(at_step(tj), y as usize), ox, lo, hi);
                                if l2 < h2 {
                                    add_plane_row(row, l2, h2, tj, y as usize, ox, wl, wr);
                                }
                            }
                        }
                    }
                    target.put(&ax, k, ia, lo, hi, row);
                }
            });
        }
    }
}
