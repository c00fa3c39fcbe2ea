//! View-refined attenuation: optical depth along the true viewing direction for every cell of
//! an extinction grid, in one pass. The 26 stored directions are exact only for views along
//! them; off them a voxel's attenuation is taken along the wrong ray.
//!
//! For an orthographic view every ray is parallel, so the grid is crossed slice by slice
//! (along the direction's dominant axis, from the viewer's side) by a lattice of rays, one per
//! cell of an extended slice (the `parallel` sweep). Each ray sums extinction sampled bilinearly where
//! it crosses each slice (on cell centres for a lattice direction). A cell's optical depth is
//! its own ray's, sampled exactly over the first few slices toward the viewer (`near_slices`:
//! the near field, where occluders are sharp), plus beyond them the four lattice rays around
//! its own, interpolated bilinearly in transmittance (the far field:
//! `depth_of_mean_transmittance`; in depth, it darkened the cells behind occluders'
//! edges). Every depth is interpolated once, not once per slice: a sweep that interpolated the
//! accumulated depth slice after slice would blur shadows by several voxels over a few hundred
//! slices. A perspective view's rays fan out from the eye (the `fan` sweep); coarser octree levels
//! read `coarsen`ed fields.
//!
//! Pure: a grid in, a grid out. Splatting stays order-free: the field is computed before any
//! splat and only read after.

mod axes;
mod coarsen;
mod fan;
pub mod math;
mod parallel;
mod rows;

pub use axes::{GridSpans, SweepTag};
pub(crate) use axes::copy_slices;
pub use parallel::SlabSweep;
pub(crate) use coarsen::coarsen;

use glam::DVec3;
use rayon::prelude::*;

/// Optical depth toward the viewer at the centres of a grid's cells.
pub struct TauField {
    /// Cells along x, y and z.
    pub dims: [usize; 3],
    /// Optical depth per cell, x fastest.
    pub data: Vec<f32>,
}

/// Slices toward the viewer over which a cell's own ray is sampled exactly.
pub(crate) const NEAR_SLICES: usize = 3;
const _: () = assert!(NEAR_SLICES >= 1);
/// Most slices of near field: near a lattice direction a ray drifts slowly across the cells,
/// so the near field is stretched until the drift reaches a whole cell, up to this many.
pub(crate) const MAX_NEAR_SLICES: usize = 8;

/// Near-field slices for a ray drifting `drift` cells per slice (the larger lateral component).
pub(crate) fn near_slices(drift: f64) -> usize {
    if drift <= 0.0 {
        return NEAR_SLICES;
    }
    ((1.0 / drift).ceil() as usize).clamp(NEAR_SLICES, MAX_NEAR_SLICES)
}

/// Which cells a sweep gives a depth to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Cells {
    /// Every cell of the grid.
    All,
    /// Only the cells within one cell (on every axis) of material, extinction above zero; the
    /// others are left at zero (or, by a sweep toward a point into a reused buffer, as an
    /// earlier such sweep left them). That is every cell a renderer reads when it samples the
    /// field trilinearly at blocks that hold material, at the field's level or a finer one.
    NearMaterial,
}

/// Slices gathered (and written back) at a time: one cache line of `f32` along the fastest
/// axis, so that a sweep along it reads and writes each line once, not once per slice.
pub(crate) const BATCH: usize = 16;
const _: () = assert!(MAX_NEAR_SLICES <= BATCH, "the near field reaches back one batch at most");
/// Rows of rays a task of a sweep takes through a group of steps.
pub(crate) const BAND: usize = 16;
/// Most bytes of far-field slots a sweep keeps (the slots of up to a batch of steps taken
/// together, and of the near field's depth).
pub(crate) const RING_BYTES: usize = 32 << 20;

/// The grid a sweep crosses: extinction per world length, x fastest, in cells of size
/// `spacing` (index space: cell `i` spans `[i, i + 1]`).
#[derive(Clone, Copy, Debug)]
pub struct Grid<'a> {
    /// Extinction per world length, per cell, x fastest.
    pub sigma: &'a [f32],
    /// Cells along x, y and z.
    pub dims: [usize; 3],
    /// A cell's size along each axis, in world units.
    pub spacing: [f64; 3],
}

impl<'a> Grid<'a> {
    /// The grid of `sigma`.
    pub fn new(sigma: &'a [f32], dims: [usize; 3], spacing: [f64; 3]) -> Self {
        Grid { sigma, dims, spacing }
    }
}

/// Where a sweep's rays run: along one unit index-space direction toward the viewer (or a
/// light), parallel (orthographic), or toward a point (the eye of a perspective view).
#[derive(Clone, Copy, Debug)]
pub enum Toward {
    /// Parallel rays along this unit index-space direction.
    Direction(DVec3),
    /// Rays toward this index-space point.
    Point(DVec3),
}

/// One sweep of a grid: optical depth toward the viewer at the centre of every cell it asks
/// for, the cell itself excluded. Made with [`Sweep::new`], run with [`Sweep::run`].
///
/// **Toward a direction** (orthographic): the grid is crossed slice by slice along the
/// direction's dominant axis (`slice_axis`), from the viewer's side, by a lattice of parallel
/// rays; a cell takes its own ray over the near field (`near_slices`) and the four rays
/// around it beyond, in transmittance. Slices are written in place by the band that owns each
/// row; slices along x are gathered in batches (a sweep along x would otherwise touch a cache
/// line per cell and slice), their far fields kept in slots until their step. The arithmetic
/// is in `f32` (sums of a few thousand positive terms: a relative error near 1e-4 at most).
///
/// **Toward a point** (perspective, the eye anywhere, inside the volume included): the cells
/// are split into the six pyramids of directions from the eye (dominant axis and sign). Each is
/// swept slice by slice away from the eye by a fan of rays through the eye, one per cell of the
/// farthest slice (so rays are never sparser than cells); a cell takes its own ray exactly over
/// the nearest slices toward the eye and beyond them the bilinear interpolation of the fan's
/// rays around its own: rays through one point keep their relative position, so the weights
/// are exact at every depth.
///
/// With [`Cells::NearMaterial`] only rows near material are computed, and rays gather only
/// planes' rows that hold material. The brute-force twins in the tests keep the `f64`,
/// cell-by-cell form.
#[derive(Debug)]
pub struct Sweep<'a> {
    grid: Grid<'a>,
    toward: Toward,
    cells: Cells,
    out: Vec<f32>,
    clean: bool,
    spans: Option<&'a GridSpans>,
    ring_bytes: usize,
}

impl<'a> Sweep<'a> {
    /// Every cell of `grid`, into fresh memory.
    pub fn new(grid: Grid<'a>, toward: Toward) -> Self {
        Sweep { grid, toward, cells: Cells::All, out: Vec::new(), clean: false, spans: None, ring_bytes: RING_BYTES }
    }

    /// Only the cells `cells` asks for (the others are zero).
    pub fn cells(mut self, cells: Cells) -> Self {
        self.cells = cells;
        self
    }

    /// Into `out`'s memory (its contents do not matter: a frame reusing the last frame's
    /// buffer is spared a page fault every 4 KiB), with `spans`, the grid's spans kept from
    /// earlier sweeps. With `clean`, `out` is what an earlier sweep of the same grid for the
    /// same cells left (toward a direction: along the same [`slice_axis`]; toward a point: any
    /// point) and is not zeroed first: such a sweep writes every cell it asks for, zeros
    /// included (toward a point, each in the one pyramid of the eye it belongs to; the eye's own
    /// cell, in none, is set to zero), and nothing else, so the cells it does not ask for are
    /// still the zeros the first of them started from.
    pub(crate) fn reusing(mut self, out: Vec<f32>, clean: bool, spans: &'a GridSpans) -> Self {
        (self.out, self.clean, self.spans) = (out, clean, Some(spans));
        self
    }

    #[cfg(test)]
    /// Groups of steps of the size that keeps at most `ring_bytes` of far-field slots (at
    /// least the near field's depth and one more: a group of one step). The group's size
    /// changes the order in which rows are visited, never a cell's arithmetic.
    pub(crate) fn ring_bytes(mut self, ring_bytes: usize) -> Self {
        self.ring_bytes = ring_bytes;
        self
    }

    /// Sweeps.
    pub fn run(self) -> TauField {
        let local = GridSpans::default();
        let spans = self.spans.unwrap_or(&local);
        match self.toward {
            Toward::Direction(d) => parallel::sweep_parallel(self, d, spans),
            Toward::Point(eye) => fan::sweep_fan(self, eye, spans),
        }
    }
}

/// Scratch buffers of the sweeps, kept between calls (at most [`POOL_BYTES`]): each frame's
/// sweeps would otherwise map fresh zero pages, a page fault each with a TLB shootdown on every
/// core (about 3000 a warm bonsai frame at 512^2). Their contents never matter: [`scratch`]
/// zeroes what it hands out.
pub(crate) static POOL: std::sync::Mutex<Vec<Vec<f32>>> = std::sync::Mutex::new(Vec::new());
pub(crate) const POOL_BYTES: usize = 256 << 20;

/// A buffer of `n` values from the pool, its contents whatever they were (for buffers every
/// read of which follows a write), else a fresh one.
pub(crate) fn scratch_any(n: usize) -> Vec<f32> {
    let mut v = {
        let mut pool = POOL.lock().expect("pool lock");
        let best = pool.iter().enumerate().filter(|(_, v)| v.capacity() >= n).min_by_key(|(_, v)| v.capacity()).map(|(i, _)| i);
        best.map(|i| pool.swap_remove(i)).unwrap_or_default()
    };
    v.truncate(n);
    v.resize(n, 0.0);
    if cfg!(test) {
        // A read before a write shows in the unit tests' fields.
        v.fill(f32::NAN);
    }
    v
}

/// `n` zeros in the smallest pooled buffer that holds them, else a fresh one.
pub(crate) fn scratch(n: usize) -> Vec<f32> {
    let v = {
        let mut pool = POOL.lock().expect("pool lock");
        let best = pool.iter().enumerate().filter(|(_, v)| v.capacity() >= n).min_by_key(|(_, v)| v.capacity()).map(|(i, _)| i);
        best.map(|i| pool.swap_remove(i)).unwrap_or_default()
    };
    zeroed(v, n)
}

/// Hands scratch buffers back to the pool, keeping the largest that fit its budget.
pub(crate) fn recycle(bufs: impl IntoIterator<Item = Vec<f32>>) {
    let mut pool = POOL.lock().expect("pool lock");
    pool.extend(bufs);
    pool.sort_unstable_by_key(|v| std::cmp::Reverse(v.capacity()));
    let mut total = 0;
    pool.retain(|v| {
        total += 4 * v.capacity();
        total <= POOL_BYTES
    });
}

/// A buffer of `n` zeros made from `v` (any contents; reused when large enough, zeroed in
/// parallel), else freshly allocated.
pub(crate) fn zeroed(mut v: Vec<f32>, n: usize) -> Vec<f32> {
    if v.capacity() < n {
        return vec![0f32; n];
    }
    v.truncate(n);
    v.par_chunks_mut(1 << 16).for_each(|c| c.fill(0.0));
    v.resize(n, 0.0);
    v
}

/// The slice axis of an orthographic sweep toward `toward` (its largest component, ties to the
/// higher axis: `max_by` returns the last of equal maxima).
pub(crate) fn slice_axis(toward: DVec3) -> usize {
    let d = toward.to_array();
    (0..3).max_by(|&i, &j| d[i].abs().total_cmp(&d[j].abs())).unwrap()
}

/// Hands a field's buffer back to the sweeps' pool (for a coarser level's, every frame).
pub(crate) fn recycle_field(field: TauField) {
    recycle([field.data]);
}

impl TauField {
    /// Trilinear optical depth at grid index-space point `p` (cell centres at +0.5), clamped.
    pub fn sample(&self, p: DVec3) -> f64 {
        trilinear(&self.data, self.dims, p)
    }
}

/// Trilinear sample of a grid of cell-centred values (x fastest) at index-space point `p`
/// (cell centres at +0.5), clamped to the edge values. The fast path's one interpolator; the
/// reference ray caster keeps its own on purpose.
pub fn trilinear(data: &[f32], dims: [usize; 3], p: DVec3) -> f64 {
    // At a cell centre (every block of the field's own level) the value itself, without the
    // floors (library calls on the baseline target) and the seven other reads.
    let (gx, gy, gz) = (p.x - 0.5, p.y - 0.5, p.z - 0.5);
    let (ix, iy, iz) = (gx as i64, gy as i64, gz as i64);
    if ix as f64 == gx && iy as f64 == gy && iz as f64 == gz && gx >= 0.0 && gy >= 0.0 && gz >= 0.0 && (ix as usize) < dims[0] && (iy as usize) < dims[1] && (iz as usize) < dims[2] {
        return data[ix as usize + dims[0] * (iy as usize + dims[1] * iz as usize)] as f64;
    }
    let mut i0 = [0usize; 3];
    let mut i1 = [0usize; 3];
    let mut f = [0f64; 3];
    for k in 0..3 {
        let g = (p[k] - 0.5).clamp(0.0, (dims[k] - 1) as f64);
        i0[k] = g.floor() as usize;
        i1[k] = (i0[k] + 1).min(dims[k] - 1);
        f[k] = g - i0[k] as f64;
    }
    let v = |x: usize, y: usize, z: usize| data[x + dims[0] * (y + dims[1] * z)] as f64;
    let lerp = |a: f64, b: f64, t: f64| a + (b - a) * t;
    lerp(
        lerp(lerp(v(i0[0], i0[1], i0[2]), v(i1[0], i0[1], i0[2]), f[0]), lerp(v(i0[0], i1[1], i0[2]), v(i1[0], i1[1], i0[2]), f[0]), f[1]),
        lerp(lerp(v(i0[0], i0[1], i1[2]), v(i1[0], i0[1], i1[2]), f[0]), lerp(v(i0[0], i1[1], i1[2]), v(i1[0], i1[1], i1[2]), f[0]), f[1]),
        f[2],
    )
}

#[cfg(test)]
pub(crate) mod tests;
