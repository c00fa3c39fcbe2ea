//! The perspective sweep: a fan of rays through the eye (outside the volume or inside it),
//! crossed slice by slice in each of the pyramids the eye's position cuts the grid into.

use crate::model::attenuation::refined::axes::{SliceAxes, Spans};
use crate::model::attenuation::refined::rows::far_row_fan;
use crate::model::attenuation::refined::{near_slices, recycle, scratch, scratch_any, zeroed, Cells, GridSpans, TauField, BAND, BATCH};
use super::{Grid, Sweep};
use glam::DVec3;
use rayon::prelude::*;

/// The pyramid of a cell seen from the eye: the axis along which its offset `d` from the eye is
/// largest (ties to the lower axis) and the sign of that component. The eye's own point has
/// none.
#[inline]
pub(crate) fn pyramid_of(d: [f64; 3]) -> Option<(usize, bool)> {
    let a = (0..3).fold(0, |m, k| if d[k].abs() > d[m].abs() { k } else { m });
    (d[a] != 0.0).then_some((a, d[a] > 0.0))
}

/// One bilinear tap along an axis, branch-free: `w0 * row[i0] + w1 * row[i1]`, indices clamped
/// into the row and weights zero where the cell-centred sample falls outside (zero padding).
#[derive(Clone, Copy)]
pub(crate) struct PadTap {
    pub(crate) i0: u32,
    pub(crate) i1: u32,
    pub(crate) w0: f32,
    pub(crate) w1: f32,
}

impl PadTap {
    /// At index-space coordinate `x` of an axis of `n` cells (cell `i` spans `[i, i + 1]`).
    #[inline]
    pub(crate) fn at(x: f64, n: usize) -> PadTap {
        let g = x - 0.5;
        let t = g as i64;
        let i0 = if (t as f64) > g { t - 1 } else { t };
        let f = g - i0 as f64;
        let inside = |i: i64| i >= 0 && i < n as i64;
        let clamp = |i: i64| i.clamp(0, n as i64 - 1) as u32;
        PadTap {
            i0: clamp(i0),
            i1: clamp(i0 + 1),
            w0: if inside(i0) { (1.0 - f) as f32 } else { 0.0 },
            w1: if inside(i0 + 1) { f as f32 } else { 0.0 },
        }
    }

    /// The first of the two samples' rows or columns that lies inside, if either does.
    #[inline]
    pub(crate) fn rows(&self) -> [(u32, f32); 2] {
        [(self.i0, self.w0), (self.i1, self.w1)]
    }
}

/// Column taps with their weights apart and their runs: stretches of columns whose two
/// samples are the next two columns at one offset (`i0 = ib + off`, `i1 = i0 + 1`), which a
/// tap loop reads as two slices, not gathered per column. Taps that are clamped at an end are
/// runs of their own without an offset.
///
/// The taps sample a slice of `n` columns; which of them reach a row's material `[l, h)` is
/// looked up (`first_reaching[l]`, `first_past[h]`: what [`tap_range`]'s searches give), as is
/// the run each tap is in: every row of a step asks, twice per near slice.
pub(crate) struct ColumnTaps {
    pub(crate) taps: Vec<PadTap>,
    pub(crate) w0: Vec<f32>,
    pub(crate) w1: Vec<f32>,
    pub(crate) runs: Vec<(usize, usize, Option<isize>)>,
    pub(crate) first_reaching: Vec<u32>,
    pub(crate) first_past: Vec<u32>,
    pub(crate) run_of: Vec<u32>,
}

impl ColumnTaps {
    pub(crate) fn new(taps: Vec<PadTap>, n: usize) -> ColumnTaps {
        let mut runs: Vec<(usize, usize, Option<isize>)> = Vec::new();
        for (ib, t) in taps.iter().enumerate() {
            let off = (t.i1 == t.i0 + 1).then_some(t.i0 as isize - ib as isize);
            match runs.last_mut() {
                Some((_, end, Some(o))) if off == Some(*o) => *end = ib + 1,
                _ => runs.push((ib, ib + 1, off)),
            }
        }
        let w0 = taps.iter().map(|t| t.w0).collect();
        let w1 = taps.iter().map(|t| t.w1).collect();
        // Tap indices rise along the slice: one walk each.
        let walk = |key: fn(&PadTap) -> u32| {
            let mut k = 0;
            (0..=n as u32)
                .map(|c| {
                    while k < taps.len() && key(&taps[k]) < c {
                        k += 1;
                    }
                    k as u32
                })
                .collect()
        };
        let (first_reaching, first_past) = (walk(|t| t.i1), walk(|t| t.i0));
        let run_of = runs.iter().enumerate().flat_map(|(r, &(s, e, _))| std::iter::repeat_n(r as u32, e - s)).collect();
        ColumnTaps { taps, w0, w1, runs, first_reaching, first_past, run_of }
    }

    /// [`tap_range`] of `taps[..hi]` from `from` for columns `[l, h)`, looked up.
    #[inline]
    pub(crate) fn range(&self, from: usize, hi: usize, l: u32, h: u32) -> (usize, usize) {
        let at = |t: &[u32], c: u32| t.get(c as usize).map_or(self.taps.len(), |&k| k as usize);
        let a = at(&self.first_reaching, l).min(hi).max(from);
        (a, at(&self.first_past, h).min(hi).max(a))
    }
}

/// Adds to `row[lo..hi]` the bilinear samples of a plane given by its rows (`None`: a row
/// without material; else the row and the columns `[l, h)` outside which it is zero) at row tap
/// `tc` and column taps `cols`, read by runs.
#[inline]
pub(crate) fn add_column_taps<'s>(row: &mut [f32], lo: usize, hi: usize, row_at: impl Fn(usize) -> Option<(&'s [f32], u32, u32)>, tc: PadTap, cols: &ColumnTaps) {
    for (y, wy) in tc.rows() {
        if wy == 0.0 {
            continue;
        }
        let Some((r, l, h)) = row_at(y as usize) else { continue };
        let (lo, hi) = cols.range(lo, hi, l, h);
        if lo >= hi {
            continue;
        }
        let first = cols.run_of[lo] as usize;
        for &(s, e, off) in &cols.runs[first..] {
            if s >= hi {
                break;
            }
            let (a, z) = (s.max(lo), e.min(hi));
            match off {
                Some(o) => {
                    let i0 = (a as isize + o) as usize;
                    let n = z - a;
                    let (r0, r1) = (&r[i0..i0 + n], &r[i0 + 1..i0 + 1 + n]);
                    for ((((o, &w0), &w1), &x0), &x1) in row[a..z].iter_mut().zip(&cols.w0[a..z]).zip(&cols.w1[a..z]).zip(r0).zip(r1) {
                        *o += wy * (w0 * x0 + w1 * x1);
                    }
                }
                None => {
                    for (o, t) in row[a..z].iter_mut().zip(&cols.taps[a..z]) {
                        *o += wy * (t.w0 * r[t.i0 as usize] + t.w1 * r[t.i1 as usize]);
                    }
                }
            }
        }
    }
}

/// Where each band of [`BAND`] rays' rows ends in the cell rows of a far field read through
/// the row taps `tc` (rising): a cell row belongs to the band of its first tap's row.
pub(crate) fn band_ends(tc: &[PadTap], bands: usize) -> impl Iterator<Item = usize> + '_ {
    (0..bands).map(move |m| if m + 1 == bands { tc.len() } else { tc.partition_point(|tp| (tp.i0 as usize) < (m + 1) * BAND) })
}

/// Where each band of [`BAND`] rays' rows ends in the cell rows of a far field read at row
/// shift `oy` (cell row `ic` reads ray rows `ic + oy` and the next): a cell row belongs to the
/// band of its first ray row, the rows before the first ray row to the first band.
pub(crate) fn shifted_band_ends(oy: i64, bands: usize, nc: usize) -> impl Iterator<Item = usize> {
    let mut from = 0;
    (0..bands).map(move |m| {
        let to = if m + 1 == bands { nc } else { (((m + 1) * BAND) as i64 - oy).clamp(from as i64, nc as i64) as usize };
        from = to;
        to
    })
}

/// Copies of the row of rays after each band (none after the last): what a band's far-field
/// taps read beyond it, updated by the band alongside its own rows.
pub(crate) fn band_ghosts(rays: &[f32], rb: usize, rc: usize) -> Vec<Option<Vec<f32>>> {
    (0..rc.div_ceil(BAND)).map(|m| ((m + 1) * BAND < rc).then(|| rays[(m + 1) * BAND * rb..][..rb].to_vec())).collect()
}

/// Ray row `y` as the band whose first row is `r0` holds it: one of its own rows, or its copy
/// of the row after it.
#[inline]
pub(crate) fn band_row<'b>(band: &'b [f32], ghost: &'b Option<Vec<f32>>, r0: usize, rb: usize, y: usize) -> &'b [f32] {
    match ghost {
        Some(g) if y == r0 + BAND => g,
        _ => &band[(y - r0) * rb..][..rb],
    }
}

/// A fan ray's row of rays `row` (the columns that cross the slice) gathers the slice at row
/// tap `ty` and column taps `ray_taps`, over the material of the rows `plane(y)` gives (`None`
/// without).
#[inline]
pub(crate) fn fan_gather<'s>(row: &mut [f32], ty: PadTap, ray_taps: &[PadTap], plane: impl Fn(usize) -> Option<(&'s [f32], u32, u32)>) {
    for (y, wy) in ty.rows() {
        if wy == 0.0 {
            continue;
        }
        let Some((r, l, h)) = plane(y as usize) else { continue };
        let (a, b) = tap_range(ray_taps, 0, l, h);
        for (o, tx) in row[a..b].iter_mut().zip(&ray_taps[a..b]) {
            *o += wy * (tx.w0 * r[tx.i0 as usize] + tx.w1 * r[tx.i1 as usize]);
        }
    }
}

/// The rest of a fan sweep's cells `lo..hi` of row `ic` once `row` holds their far field: the
/// near field from the slices in front (`nears[j]`: the column and row taps into the slice
/// `j + 1` steps nearer the eye, whose rows `plane(j, y)` gives with their material, `None`
/// without), then each cell's step length (`step_b` along b, `dc2` the rest, squared).
#[expect(clippy::too_many_arguments, reason = "an inner kernel of the fan sweep, inlined into its loop: the taps, planes and step lengths are the loop's own locals")]
#[inline]
pub(crate) fn fan_near_and_scale<'s>(row: &mut [f32], lo: usize, hi: usize, ic: usize, nears: &[(ColumnTaps, Vec<PadTap>)], step_b: &[f32], dc2: f32, plane: impl Fn(usize, usize) -> Option<(&'s [f32], u32, u32)>) {
    for (j, (taps_b, taps_c)) in nears.iter().enumerate() {
        add_column_taps(row, lo, hi, |y| plane(j, y), taps_c[ic], taps_b);
    }
    for (o, &sb2) in row[lo..hi].iter_mut().zip(&step_b[lo..hi]) {
        *o *= (sb2 + dc2).sqrt();
    }
}

/// Of the taps `taps[from..]` (their indices rise along the slice), the range whose two
/// samples can touch columns `[l, h)`: the others sample only columns outside it.
#[inline]
pub(crate) fn tap_range(taps: &[PadTap], from: usize, l: u32, h: u32) -> (usize, usize) {
    // Searched only where the material ends within the taps (a full row of rays never does).
    let a = match taps.get(from) {
        Some(t) if t.i1 < l => from + taps[from..].partition_point(|t| t.i1 < l),
        _ => from,
    };
    let b = match taps.last() {
        Some(t) if t.i0 >= h => a + taps[a.min(taps.len())..].partition_point(|t| t.i0 < h),
        _ => taps.len().max(a),
    };
    (a, b)
}

/// What a step needs besides the planes: its near field's taps per slice in front
/// (column taps, row taps), the fan's taps for the far field of slice t + near_max,
/// the cells' squared step lengths along b, and the rays that cross the slice with
/// their column taps.
struct FanStep {
    t: usize,
    ia: usize,
    // The slice whose cells the step finishes (t, or t + near_max when its cells
    // are finished as soon as their far field is known), with its near field's
    // taps and step lengths (none past the last slice).
    u: usize,
    nears: Vec<(ColumnTaps, Vec<PadTap>)>,
    far: Option<(Vec<PadTap>, Vec<PadTap>)>,
    step_b: Vec<f32>,
    // The squared step lengths along b of the slice whose far field the step gives
    // (t + near_max), when that is not u.
    far_step_b: Option<Vec<f32>>,
    jb: std::ops::Range<usize>,
    jc: std::ops::Range<usize>,
    ray_taps: Vec<PadTap>,
    inv: f64,
}

/// One of the six pyramids of directions from the eye (slice axis `a`, the side `positive`):
/// the slices it meets from the eye outward, the fan of rays through the eye (`rb` by `rc`, from
/// `ub, uc`, one per cell of the farthest slice), the near field's depth and the group of steps.
struct Pyramid<'a> {
    sigma: &'a [f32],
    dims: [usize; 3],
    spacing: [f64; 3],
    cells: Cells,
    e: [f64; 3],
    a: usize,
    b: usize,
    c: usize,
    nb: usize,
    nc: usize,
    positive: bool,
    ax: SliceAxes,
    /// Slices away from the eye with their distance from it along a, nearest first.
    slices: Vec<(usize, f64)>,
    /// The farthest slice's distance.
    far: f64,
    spans: &'a Spans,
    ub: f64,
    rb: usize,
    uc: f64,
    rc: usize,
    /// Each ray's squared step length per slice, along b (per column of the lattice) and the
    /// rest (per row).
    ray_sb2: Vec<f32>,
    ray_sc2: Vec<f32>,
    near_max: usize,
    group: usize,
    ring: usize,
    eye_in_span: bool,
    /// The given slice of each step (an index into `sigma`; `usize::MAX` for steps not given).
    ia_of: Vec<usize>,
    /// The steps written, and the first step given (the whole pyramid's, or a slab's window:
    /// see [`FanWindow`]).
    steps: std::ops::Range<usize>,
    first: usize,
}

/// A window of a pyramid's steps, swept on its own with the rays carried from the window
/// before: the given slices' extinction (`sigma`, of `dims` cells, its slices from
/// `first_slice` on the slice axis, and its spans), the steps written, and the first step
/// given (the near field's slices in front of the steps, and the slice behind them last).
pub(crate) struct FanWindow<'a> {
    pub(crate) sigma: &'a [f32],
    pub(crate) dims: [usize; 3],
    pub(crate) spans: &'a Spans,
    pub(crate) steps: std::ops::Range<usize>,
    pub(crate) first: usize,
    pub(crate) first_slice: usize,
}

impl<'a> Pyramid<'a> {
    /// The pyramid along `a` on side `positive`, if it meets any slice; `spans`, the grid's
    /// spans along `a`, are taken from `grid_spans` the first time a pyramid needs them.
    /// With `window`, the geometry is that of `grid`'s dims (the whole grid's; its `sigma`
    /// is not read) and the slices are the window's.
    #[expect(clippy::too_many_arguments, reason = "the pyramid's parts, as its sweep holds them")]
    fn new(grid: Grid<'a>, cells: Cells, e: [f64; 3], (a, positive): (usize, bool), spans: &mut Option<&'a Spans>, grid_spans: &'a GridSpans, ring_bytes: usize, window: Option<&FanWindow<'a>>) -> Option<Pyramid<'a>> {
        let Grid { sigma, dims, spacing } = grid;
        let ax = SliceAxes::new(a, dims);
        let (b, c) = (ax.b, ax.c);
        let (na, nb, nc) = (dims[a], dims[b], dims[c]);
        // Slices away from the eye, with their distance from it along a, that the pyramid
        // meets: its cross-section at distance delta, |offset| <= delta on b and c, must
        // touch the slice (cells reach half a cell beyond their centres).
        let meets = |delta: f64, n: usize, ec: f64| ec - delta <= n as f64 + 0.5 && ec + delta >= -0.5;
        let mut slices: Vec<(usize, f64)> = (0..na)
            .map(|ia| (ia, if positive { ia as f64 + 0.5 - e[a] } else { e[a] - ia as f64 - 0.5 }))
            .filter(|&(_, delta)| delta > 0.0 && meets(delta, nb, e[b]) && meets(delta, nc, e[c]))
            .collect();
        slices.sort_by(|x, y| x.1.total_cmp(&y.1));
        let &(_, far) = slices.last()?;
        let spans = match window {
            Some(w) => w.spans,
            None => *spans.get_or_insert_with(|| grid_spans.along(&ax, sigma)),
        };
        // The fan: a ray per lattice point (u, w) of the farthest slice's plane; at distance
        // delta it crosses the plane at e + (u - e) * delta / far. Its extent covers every
        // cell of the pyramid (|offset| <= delta on both axes, so |u - e| <= far).
        let extent = |n: usize, ec: f64| {
            let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
            for &(_, delta) in &slices {
                let k = far / delta;
                lo = lo.min(ec + ((ec - delta).max(-0.5) - ec) * k);
                hi = hi.max(ec + ((ec + delta).min(n as f64 + 0.5) - ec) * k);
            }
            let lo = lo.max(ec - far).floor() - 1.0;
            let hi = hi.min(ec + far).ceil() + 1.0;
            (lo, ((hi - lo).max(0.0) as usize) + 1)
        };
        let ((ub, rb), (uc, rc)) = (extent(nb, e[b]), extent(nc, e[c]));
        // Each ray's squared step length per slice, along b (per column of the lattice)
        // and the rest (per row).
        let ray_sb2: Vec<f32> = (0..rb).map(|j| ((ub + j as f64 + 0.5 - e[b]) / far * spacing[b]).powi(2) as f32).collect();
        let ray_sc2: Vec<f32> = (0..rc).map(|k| (((uc + k as f64 + 0.5 - e[c]) / far * spacing[c]).powi(2) + spacing[a].powi(2)) as f32).collect();
        let near_max = pyramid_near(dims, e, a);
        // Steps are taken `group` at a time (fewer when a slot is large), and the far fields
        // wait in a ring of slots, each written at step t - near_max and read at step t.
        let group = (ring_bytes / (4 * nb * nc)).saturating_sub(near_max).clamp(1, BATCH);
        let ring = group + near_max;
        // Each slice stands for the slab of one cell around it; the first one also for the
        // stretch between the eye and its slab when the eye is inside the volume's span
        // along a (the extinction there taken as this slice's, weighted in a gathered
        // copy). Otherwise, when the slices' rows are contiguous in `sigma` (a is not x),
        // they are read where they are: a tap reads only columns within one of a row's
        // material, where a gathered copy holds the same values.
        let eye_in_span = e[a] > 0.0 && e[a] < na as f64;
        let Some(w) = window else {
            let ia_of: Vec<usize> = slices.iter().map(|s| s.0).collect();
            let steps = 0..slices.len();
            return Some(Pyramid { sigma, dims, spacing, cells, e, a, b, c, nb, nc, positive, ax, slices, far, spans, ub, rb, uc, rc, ray_sb2, ray_sc2, near_max, group, ring, eye_in_span, ia_of, steps, first: 0 });
        };
        let given = w.first..w.first + w.dims[a];
        let ia_of: Vec<usize> = slices.iter().enumerate().map(|(t, s)| if given.contains(&t) { s.0 - w.first_slice } else { usize::MAX }).collect();
        let ax = SliceAxes::new(a, w.dims);
        Some(Pyramid { sigma: w.sigma, dims: w.dims, spacing, cells, e, a, b, c, nb, nc, positive, ax, slices, far, spans, ub, rb, uc, rc, ray_sb2, ray_sc2, near_max, group, ring, eye_in_span, ia_of, steps: w.steps.clone(), first: w.first })
    }

    /// Whether the slices are read where they are (see `new`).
    fn in_place(&self) -> bool {
        self.a != 0 && !self.eye_in_span
    }

    /// The cells of row `ic` of step `t`'s slice in this pyramid and asked for: |db| <=
    /// delta (an interval), the pyramid's own among ties, none if |dc| > delta.
    fn pyramid_row(&self, t: usize, ic: usize) -> Option<(usize, usize)> {
        let &Pyramid { cells, e, a, b, c, positive, ref slices, spans, ref ia_of, .. } = self;
        let delta = slices[t].1;
        let dc = ic as f64 + 0.5 - e[c];
        if dc.abs() > delta {
            return None;
        }
        let (lo, hi) = spans.wanted(cells, ia_of[t], ic);
        let mine = |ib: usize| {
            let mut d = [0.0; 3];
            d[a] = if positive { delta } else { -delta };
            d[b] = ib as f64 + 0.5 - e[b];
            d[c] = dc;
            d[b].abs() <= delta && pyramid_of(d) == Some((a, positive))
        };
        // The cells with |db| <= delta, from their closed form (within a cell of it
        // when rounded), then walked to the exact ends of the pyramid's own.
        let (lo0, hi0) = (lo, hi);
        let walked = || -> Option<(usize, usize)> {
            if lo0 >= hi0 {
                return None;
            }
            let at = |x: f64| (x.max(lo0 as f64) as usize).min(hi0);
            let mut lo = at((e[b] - delta - 0.5).ceil() - 2.0);
            while lo > lo0 && mine(lo - 1) {
                lo -= 1;
            }
            while lo < hi0 && !mine(lo) {
                lo += 1;
            }
            if lo == hi0 {
                return None;
            }
            let mut hi = at((e[b] + delta - 0.5).floor() + 3.0).max(lo + 1);
            while hi > lo + 1 && !mine(hi - 1) {
                hi -= 1;
            }
            while hi < hi0 && mine(hi) {
                hi += 1;
            }
            Some((lo, hi))
        };
        let row = walked();
        if cfg!(test) {
            // The twin: a walk over the whole row.
            let twin = (lo0..hi0).find(|&ib| mine(ib)).map(|l| (l, (l..hi0).rev().find(|&ib| mine(ib)).unwrap() + 1));
            assert_eq!(row, twin, "pyramid row {ic} of step {t}");
        }
        row
    }

    /// The squared step lengths along b of slice u's cells.
    fn step_b_of(&self, u: usize) -> Vec<f32> {
        let &Pyramid { spacing, e, b, nb, ref slices, .. } = self;
        let delta = slices[u].1;
        (0..nb).map(|ib| ((ib as f64 + 0.5 - e[b]) / delta * spacing[b]).powi(2) as f32).collect()
    }

    /// The near field's taps of slice u's cells and their squared step lengths along b.
    fn cells_of(&self, u: usize) -> (Vec<(ColumnTaps, Vec<PadTap>)>, Vec<f32>) {
        let &Pyramid { e, b, c, nb, nc, ref slices, near_max, .. } = self;
        if u >= slices.len() {
            return (Vec::new(), Vec::new());
        }
        let delta = slices[u].1;
        // A cell's crossing of another plane moves along b with ib only and along c
        // with ic only, so the taps are per column and per row.
        let ratio = |j: usize| slices[u - j].1 / delta;
        let nears = (1..=u.min(near_max))
            .map(|j| {
                let r = ratio(j);
                let tb = ColumnTaps::new((0..nb).map(|ib| PadTap::at(e[b] + (ib as f64 + 0.5 - e[b]) * r, nb)).collect(), nb);
                let tc = (0..nc).map(|ic| PadTap::at(e[c] + (ic as f64 + 0.5 - e[c]) * r, nc)).collect();
                (tb, tc)
            })
            .collect();
        (nears, self.step_b_of(u))
    }

    /// The rest of a cell's step length, squared: along c and a.
    fn dc2_of(&self, u: usize, ic: usize) -> f32 {
        let &Pyramid { spacing, e, a, c, ref slices, .. } = self;
        let dc = ic as f64 + 0.5 - e[c];
        ((dc / slices[u].1 * spacing[c]).powi(2) + spacing[a].powi(2)) as f32
    }

    fn step_of(&self, t: usize, u: usize) -> FanStep {
        let &Pyramid { e, b, c, nb, nc, ref slices, far, ub, rb, uc, rc, near_max, ref ia_of, ref steps, .. } = self;
        let (ia, delta) = (ia_of[t], slices[t].1);
        let k = far / delta;
        let (nears, step_b) = self.cells_of(u);
        // Only the written steps' far fields (a later window gives the rest).
        let tn = t + near_max;
        let far = (tn < slices.len() && tn < steps.end).then(|| {
            let kn = far / slices[tn].1;
            let tb: Vec<PadTap> = (0..nb).map(|ib| PadTap::at(e[b] - ub + (ib as f64 + 0.5 - e[b]) * kn, rb)).collect();
            let tc: Vec<PadTap> = (0..nc).map(|ic| PadTap::at(e[c] - uc + (ic as f64 + 0.5 - e[c]) * kn, rc)).collect();
            (tb, tc)
        });
        let inv = 1.0 / k;
        let ray_range = |n: usize, ec: f64, u0: f64, count: usize| {
            // Ray j sits at u = u0 + j + 0.5; its crossing x = ec + (u - ec) / k must
            // lie in [-0.5, n + 0.5].
            let lo = ((ec + (-0.5 - ec) * k - u0 - 0.5).floor().max(0.0)) as usize;
            let hi = ((ec + (n as f64 + 0.5 - ec) * k - u0 - 0.5).ceil().max(0.0) as usize + 1).min(count);
            lo.min(hi)..hi
        };
        let (jb, jc) = (ray_range(nb, e[b], ub, rb), ray_range(nc, e[c], uc, rc));
        let ray_taps = jb.clone().map(|j| PadTap::at(e[b] + (ub + j as f64 + 0.5 - e[b]) * inv, nb)).collect();
        let far_step_b = (tn < slices.len() && tn < steps.end && tn != u).then(|| self.step_b_of(tn));
        FanStep { t, ia, u, nears, far, step_b, far_step_b, jb, jc, ray_taps, inv }
    }

    /// Slices whose rows are contiguous in `sigma` (a is not x), read where they are, a cell
    /// finished in the step that gives its far field (see the comments within).
    fn in_place_sweep(&self, out: &mut [f32], rays: &mut [f32]) {
        let &Pyramid { ref ray_sc2, ref ray_sb2, sigma, dims, e, a, c, nb, nc, ref ax, ref slices, spans, rb, uc, rc, near_max, group, ref ia_of, ref steps, .. } = self;
        let ray_steps = (&ray_sb2[..], &ray_sc2[..]);
        // Slices whose rows are contiguous in `sigma` (a is not x), read where they are
        // (a tap reads only columns within one of a row's material, where a gathered
        // copy would hold the same values), and a cell is finished in the step that
        // gives its far field: its near field needs only the planes in front. So the
        // steps run a group at a time, each band of rays through the group's steps, at
        // each finishing the cells of slice t + near_max whose first far tap row is the
        // band's (straight into the grid), then gathering slice t; the first near_max
        // slices have no far field.
        let plane_at = |u: usize, y: usize| -> Option<(&[f32], u32, u32)> {
            let ia = ia_of[u];
            let (l, h) = spans.of(ia, y);
            let at = if a == 1 { dims[0] * (ia + dims[1] * y) } else { dims[0] * (y + dims[1] * ia) };
            (l < h).then(|| (&sigma[at..][..nb], l, h))
        };
        for u in steps.start..steps.end.min(near_max) {
            let (nears, step_b) = self.cells_of(u);
            ax.slice_rows(out, &[ia_of[u]]).pop().expect("one slice").into_par_iter().enumerate().with_min_len(8).for_each(|(ic, row)| {
                if let Some((lo, hi)) = self.pyramid_row(u, ic) {
                    row[lo..hi].fill(0.0);
                    fan_near_and_scale(row, lo, hi, ic, &nears, &step_b, self.dc2_of(u, ic), |j, y| plane_at(u - j - 1, y));
                }
            });
        }
        // Step t finishes the slice of step t + near_max (and gathers step t's): the written
        // steps' from the near field's depth in front of them.
        let (s0, s1) = (steps.start.max(near_max) - near_max, steps.end.saturating_sub(near_max));
        // A group's steps (their taps: a tenth of the work, in small tasks) are built
        // while the group before runs, filling the gaps its uneven bands leave.
        let build = |g0: usize| -> Vec<FanStep> { (g0..s1.min(g0 + group)).into_par_iter().map(|t| self.step_of(t, t + near_max)).collect() };
        let mut next = build(s0);
        for g0 in (s0..s1).step_by(group) {
            let steps = std::mem::take(&mut next);
            let (built, ()) = rayon::join(|| build(g0 + group), || {
                let us: Vec<usize> = steps.iter().map(|st| ia_of[st.u]).collect();
                let bands = rc.div_ceil(BAND);
                let mut per_band: Vec<Vec<(usize, Vec<&mut [f32]>)>> = (0..bands).map(|_| Vec::with_capacity(steps.len())).collect();
                for (st, rows) in steps.iter().zip(ax.slice_rows(out, &us)) {
                    let (_, tc) = st.far.as_ref().expect("a finishing step has a far field");
                    let mut rows = rows.into_iter();
                    let mut from = 0;
                    for (p, to) in per_band.iter_mut().zip(band_ends(tc, bands)) {
                        p.push((from, rows.by_ref().take(to - from).collect()));
                        from = to;
                    }
                }
                let ghosts = band_ghosts(&rays, rb, rc);
                rays.par_chunks_mut(BAND * rb).zip(per_band).zip(ghosts).enumerate().for_each_init(Vec::new, |scratch, (m, ((band, mut pieces), mut ghost))| {
                    let r0 = m * BAND;
                    for (st, (ic0, rows)) in steps.iter().zip(pieces.iter_mut()) {
                        let (tb, tc) = st.far.as_ref().expect("a finishing step has a far field");
                        let row_at = |y: usize| band_row(band, &ghost, r0, rb, y);
                        for (i, row) in rows.iter_mut().enumerate() {
                            let ic = *ic0 + i;
                            if let Some((lo, hi)) = self.pyramid_row(st.u, ic) {
                                let (t, dc2) = (tc[ic], self.dc2_of(st.u, ic));
                                far_row_fan(row, lo, hi, [row_at(t.i0 as usize), row_at(t.i1 as usize)], [t.i0 as usize, t.i1 as usize], [t.w0, t.w1], tb, &st.step_b, dc2, ray_steps, scratch);
                                fan_near_and_scale(row, lo, hi, ic, &st.nears, &st.step_b, dc2, |j, y| plane_at(st.u - j - 1, y));
                            }
                        }
                        // The rays need slice t only for the far fields of later slices.
                        if st.u + 1 < slices.len() {
                            let gather = |row: &mut [f32], j: usize| {
                                if st.jc.contains(&j) {
                                    let ty = PadTap::at(e[c] + (uc + j as f64 + 0.5 - e[c]) * st.inv, nc);
                                    fan_gather(&mut row[st.jb.clone()], ty, &st.ray_taps, |y| plane_at(st.t, y));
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
            });
            next = built;
        }
    }

    /// Slices gathered in batches (along x, or with the eye within the slice axis's span), their
    /// far fields kept in the ring of `pending` slots until their step.
    fn gathered(&self, out: &mut [f32], rays: &mut [f32], pending: &mut [Vec<f32>], planes: &mut [Vec<f32>; 2]) {
        let &Pyramid { ref ray_sc2, ref ray_sb2, sigma, e, c, nb, nc, ref ax, ref slices, spans, rb, uc, rc, near_max, group, ring, eye_in_span, ref ia_of, steps: ref written, first, .. } = self;
        let ray_steps = (&ray_sb2[..], &ray_sc2[..]);
        // The slices given, but for the one behind the written steps (read only for the
        // cells it asks for).
        for (bi, ias) in ia_of[first..written.end].chunks(BATCH).enumerate() {
            let (prev, cur) = if bi % 2 == 0 { let (x, y) = planes.split_at_mut(1); (&y[0], &mut x[0]) } else { let (x, y) = planes.split_at_mut(1); (&x[0], &mut y[0]) };
            let t0 = first + bi * BATCH;
            // Only the columns of each row that taps can read: its material and one column
            // either side (a tap's two samples straddle the span's ends; rows without
            // material are never read).
            ax.gather_cols(sigma, ias, 1.0, cur, &|ia, ic| {
                let (l, h) = spans.of(ia, ic);
                if l < h {
                    ((l as usize).saturating_sub(1), (h as usize + 1).min(nb))
                } else {
                    (0, 0)
                }
            });
            if eye_in_span && t0 == 0 {
                let weight = (slices[0].1 + 0.5) as f32;
                for ic in 0..nc {
                    cur[ic * BATCH * nb..][..nb].iter_mut().for_each(|v| *v *= weight);
                }
            }
            let cur: &[f32] = cur;
            // Row `y` of slice t's plane with its material, if it has some.
            let plane_at = |t: usize, y: usize| -> Option<(&[f32], u32, u32)> {
                let (l, h) = spans.of(ia_of[t], y);
                let (buf, k): (&[f32], usize) = if t >= t0 { (cur, t - t0) } else { (prev.as_slice(), t + BATCH - t0) };
                (l < h).then(|| (&buf[(y * BATCH + k) * nb..][..nb], l, h))
            };
            let gather_ray = |row: &mut [f32], j: usize, st: &FanStep| {
                if st.jc.contains(&j) {
                    let ty = PadTap::at(e[c] + (uc + j as f64 + 0.5 - e[c]) * st.inv, nc);
                    fan_gather(&mut row[st.jb.clone()], ty, &st.ray_taps, |y| plane_at(st.t, y));
                }
            };
            for g0 in (0..ias.len()).step_by(group) {
                let steps: Vec<FanStep> = (t0 + g0..t0 + ias.len().min(g0 + group)).into_par_iter().map(|t| self.step_of(t, t)).collect();
                // The rays, a band of rows at a time through all the group's steps: at
                // each, first the far field of slice t + near_max from the rays as they
                // are (the rows whose first tap row is the band's; the second may be the
                // row after the band, which the band carries along as its own copy), then
                // every ray gathers slice t where it crosses it.
                let bands = rc.div_ceil(BAND);
                let mut slots: Vec<Option<&mut Vec<f32>>> = pending.iter_mut().map(Some).collect();
                let mut per_band: Vec<Vec<Option<(usize, &mut [f32])>>> = (0..bands).map(|_| Vec::with_capacity(steps.len())).collect();
                for st in &steps {
                    let Some((_, tc)) = &st.far else {
                        per_band.iter_mut().for_each(|p| p.push(None));
                        continue;
                    };
                    let slot = slots[(st.t + near_max) % ring].take().expect("a group's far fields go to distinct slots");
                    let mut rest: &mut [f32] = &mut slot[..nb * nc];
                    let mut from = 0;
                    for (p, to) in per_band.iter_mut().zip(band_ends(tc, bands)) {
                        let (piece, r) = std::mem::take(&mut rest).split_at_mut((to - from) * nb);
                        rest = r;
                        p.push(Some((from, piece)));
                        from = to;
                    }
                }
                let ghosts = band_ghosts(&rays, rb, rc);
                rays.par_chunks_mut(BAND * rb).zip(per_band).zip(ghosts).enumerate().for_each_init(Vec::new, |scratch, (m, ((band, mut pieces), mut ghost))| {
                    let r0 = m * BAND;
                    for (st, piece) in steps.iter().zip(pieces.iter_mut()) {
                        if let (Some((tb, tc)), Some((ic0, piece))) = (&st.far, piece) {
                            let row_at = |y: usize| band_row(band, &ghost, r0, rb, y);
                            let tn = st.t + near_max;
                            let step_b = st.far_step_b.as_deref().expect("a step with a far field has its slice's step lengths");
                            for (i, far_row) in piece.chunks_mut(nb).enumerate() {
                                let ic = *ic0 + i;
                                if let Some((lo, hi)) = self.pyramid_row(tn, ic) {
                                    let t = tc[ic];
                                    far_row_fan(far_row, lo, hi, [row_at(t.i0 as usize), row_at(t.i1 as usize)], [t.i0 as usize, t.i1 as usize], [t.w0, t.w1], tb, step_b, self.dc2_of(tn, ic), ray_steps, scratch);
                                }
                            }
                        }
                        // The rays need step t only for the written steps' far fields.
                        if st.t + near_max < written.end {
                            for (j, row) in band.chunks_mut(rb).enumerate() {
                                gather_ray(row, r0 + j, st);
                            }
                            if let Some(g) = &mut ghost {
                                gather_ray(g, r0 + BAND, st);
                            }
                        }
                    }
                });
                // The cells of each row through the group's slices: far field from its
                // slot, near field from the planes in front, times the step length; the
                // pyramid's cells of the row, zeros included (see `clean`), go straight
                // into the grid.
                let pending: &[Vec<f32>] = &pending;
                let group_ias: Vec<usize> = steps.iter().map(|st| st.ia).collect();
                ax.out_rows(out, &group_ias).into_par_iter().enumerate().with_min_len(2).for_each_init(|| vec![0f32; nb], |row, (ic, mut target)| {
                    for (k, st) in steps.iter().enumerate().filter(|(_, st)| written.contains(&st.t)) {
                        let t = st.t;
                        // Each row is written and read only over its pyramid's cells.
                        let Some((lo, hi)) = self.pyramid_row(t, ic) else { continue };
                        if t >= near_max {
                            row[lo..hi].copy_from_slice(&pending[t % ring][ic * nb + lo..ic * nb + hi]);
                        } else {
                            row[lo..hi].fill(0.0);
                        }
                        fan_near_and_scale(row, lo, hi, ic, &st.nears, &st.step_b, self.dc2_of(t, ic), |j, y| plane_at(t - j - 1, y));
                        target.put(&ax, k, st.ia, lo, hi, row);
                    }
                });
            }
        }
    }
}

/// The near field's depth of the pyramid along `a` of an eye at `e` over a grid of `dims`
/// cells: from the drift of the ray toward the volume's centre (the pyramid's rays drift more
/// toward its edges, and need fewer slices there).
fn pyramid_near(dims: [usize; 3], e: [f64; 3], a: usize) -> usize {
    let ax = SliceAxes::new(a, dims);
    let (b, c) = (ax.b, ax.c);
    let centre = dims.map(|n| n as f64 / 2.0);
    let drift = ((centre[b] - e[b]).abs().max((centre[c] - e[c]).abs()) / (centre[a] - e[a]).abs().max(1e-9)).min(1.0);
    near_slices(drift)
}

/// The one pyramid of the eye at `e` that holds every cell of a grid of `dims`, with its near
/// field's depth, if there is one and the eye lies outside the grid's span along its axis:
/// then its steps are the grid's slices in order from the eye, and a window of them can be
/// swept on its own ([`sweep_window`]). The pyramids' regions are convex, so the corner
/// cells decide.
pub(crate) fn single_pyramid(dims: [usize; 3], e: [f64; 3]) -> Option<(usize, bool, usize)> {
    if dims.contains(&0) {
        return None;
    }
    let corner = |k: usize| -> [f64; 3] { [0, 1, 2].map(|i| if k >> i & 1 == 0 { 0.5 } else { dims[i] as f64 - 0.5 } - e[i]) };
    let (a, positive) = pyramid_of(corner(0))?;
    let all = (1..8).all(|k| pyramid_of(corner(k)) == Some((a, positive)));
    let outside = e[a] <= 0.0 || e[a] >= dims[a] as f64;
    (all && outside).then(|| (a, positive, pyramid_near(dims, e, a)))
}

/// Sweeps the window `w` of the [`single_pyramid`] `(a, positive)` of the eye at `e` over the
/// grid of `dims` cells of `spacing` into `out` (the window's cells, zeroed), its fan's rays
/// `rays` carried from the window before (allocated by the first window).
#[expect(clippy::too_many_arguments, reason = "the window and the grid it is of")]
pub(crate) fn sweep_window(dims: [usize; 3], spacing: [f64; 3], e: [f64; 3], (a, positive): (usize, bool), cells: Cells, w: &FanWindow<'_>, rays: &mut Vec<f32>, out: &mut [f32]) {
    let none = GridSpans::default();
    let p = Pyramid::new(Grid { sigma: &[], dims, spacing }, cells, e, (a, positive), &mut None, &none, super::RING_BYTES, Some(w)).expect("a single pyramid meets every slice");
    if rays.len() != p.rb * p.rc {
        *rays = scratch(p.rb * p.rc);
    }
    if p.in_place() {
        p.in_place_sweep(out, rays);
    } else {
        let plane_len = p.nc * BATCH * p.nb;
        let mut planes = [scratch_any(plane_len), scratch_any(plane_len)];
        let mut pending: Vec<Vec<f32>> = (0..p.ring).map(|_| scratch_any(p.nb * p.nc)).collect();
        p.gathered(out, rays, &mut pending, &mut planes);
        let [p0, p1] = planes;
        recycle(pending.into_iter().chain([p0, p1]));
    }
}

/// [`Sweep::run`] toward a point. Slices are read and written as toward a direction (in place,
/// cells finished with their far field along y and z, unless the eye lies within the volume's
/// span along the slice axis; gathered in batches otherwise, far-field slots kept only there),
/// with branch-free taps; rows and rays that meet no material are skipped.
pub(super) fn sweep_fan(sweep: Sweep<'_>, eye: DVec3, grid_spans: &GridSpans) -> TauField {
    let Sweep { grid: Grid { sigma, dims, spacing }, cells, out, clean, ring_bytes, .. } = sweep;
    let e = eye.to_array();
    let mut out = if clean && out.len() == sigma.len() { out } else { zeroed(out, sigma.len()) };
    if sigma.is_empty() {
        return TauField { dims, data: out };
    }
    for a in 0..3 {
        let mut spans: Option<&Spans> = None;
        for positive in [true, false] {
            let Some(p) = Pyramid::new(Grid { sigma, dims, spacing }, cells, e, (a, positive), &mut spans, grid_spans, ring_bytes, None) else { continue };
            // The fan's depths, updated in place; for the slices near_max steps ahead, their
            // far field (taken from the rays as they are then), and the batches as in the
            // orthographic sweep.
            let mut rays = scratch(p.rb * p.rc);
            if p.in_place() {
                p.in_place_sweep(&mut out, &mut rays);
                recycle([rays]);
            } else {
                let plane_len = p.nc * BATCH * p.nb;
                let mut planes = [scratch_any(plane_len), scratch_any(plane_len)];
                let mut pending: Vec<Vec<f32>> = (0..p.ring).map(|_| scratch_any(p.nb * p.nc)).collect();
                p.gathered(&mut out, &mut rays, &mut pending, &mut planes);
                let [p0, p1] = planes;
                recycle(pending.into_iter().chain([rays, p0, p1]));
            }
        }
    }
    // The eye's own cell, when the eye is at its centre, is in no pyramid (its offset is zero
    // on every axis).
    let centre = |k: usize| {
        let i = (e[k] - 0.5).round();
        (i >= 0.0 && i < dims[k] as f64 && i + 0.5 - e[k] == 0.0).then_some(i as usize)
    };
    if let (Some(x), Some(y), Some(z)) = (centre(0), centre(1), centre(2)) {
        out[x + dims[0] * (y + dims[1] * z)] = 0.0;
    }
    TauField { dims, data: out }
}
