//! View-refined attenuation: optical depth along the true viewing direction for every cell of
//! an extinction grid, in one pass. The 26 stored directions are exact only for views along
//! them; off them a voxel's attenuation is taken along the wrong ray.
//!
//! For an orthographic view every ray is parallel, so the grid is crossed slice by slice
//! (along the direction's dominant axis, from the viewer's side) by a lattice of rays, one per
//! cell of an extended slice (the `parallel` sweep). Each ray sums extinction sampled bilinearly where
//! it crosses each slice (on cell centres for a lattice direction). A cell's optical depth is
//! its own ray's, sampled exactly over the first few slices toward the viewer ([`near_slices`]:
//! the near field, where occluders are sharp), plus beyond them the four lattice rays around
//! its own, interpolated bilinearly in transmittance (the far field:
//! [`math::depth_of_mean_transmittance`]; in depth, it darkened the cells behind occluders'
//! edges). Every depth is interpolated once, not once per slice: a sweep that interpolated the
//! accumulated depth slice after slice would blur shadows by several voxels over a few hundred
//! slices. A perspective view's rays fan out from the eye (the `fan` sweep); coarser octree levels
//! read [`coarsen`]ed fields.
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
pub use coarsen::coarsen;

use glam::DVec3;
use rayon::prelude::*;
use crate::model::attenuation::refined::fan::sweep_toward_point_ring;
use crate::model::attenuation::refined::parallel::sweep_true_direction_ring;

/// Optical depth toward the viewer at the centres of a grid's cells.
pub struct TauField {
    pub dims: [usize; 3],
    pub data: Vec<f32>,
}

/// Slices toward the viewer over which a cell's own ray is sampled exactly.
pub const NEAR_SLICES: usize = 3;
const _: () = assert!(NEAR_SLICES >= 1);
/// Most slices of near field: near a lattice direction a ray drifts slowly across the cells,
/// so the near field is stretched until the drift reaches a whole cell, up to this many.
pub const MAX_NEAR_SLICES: usize = 8;

/// Near-field slices for a ray drifting `drift` cells per slice (the larger lateral component).
pub fn near_slices(drift: f64) -> usize {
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


/// Optical depth along the unit index-space direction `toward` (toward the viewer) for the
/// `cells` asked of `sigma` (x fastest; per world length), cells of size `spacing`.
///
/// Rays are updated a band of rows at a time through a group of steps (a band stays in
/// cache). Slices along y or z are read where they are, and a cell is finished in the step
/// that gives its far field (its near field needs only the slices in front), by the band that
/// owns its row, straight into the grid; slices along x are gathered in batches of `BATCH`
/// (a sweep along x would otherwise touch a cache line per cell and slice), their far fields
/// kept in slots until their step. The arithmetic is in `f32` (sums of a few thousand
/// positive terms: a relative error near 1e-4 at most), and with [`Cells::NearMaterial`] only
/// rows near material are computed, and rays gather only planes' rows that hold material. The
/// brute-force twin in the tests keeps the `f64`, cell-by-cell form.
pub fn sweep_true_direction_cells(sigma: &[f32], dims: [usize; 3], spacing: [f64; 3], toward: DVec3, cells: Cells) -> TauField {
    sweep_true_direction_reusing(sigma, dims, spacing, toward, cells, Vec::new(), false, &GridSpans::default())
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
pub fn slice_axis(toward: DVec3) -> usize {
    let d = toward.to_array();
    (0..3).max_by(|&i, &j| d[i].abs().total_cmp(&d[j].abs())).unwrap()
}

/// [`sweep_true_direction_cells`] into `out`'s memory (its contents do not matter: a frame
/// reusing the last frame's buffer is spared a page fault every 4 KiB). With `clean`, `out` is
/// what an earlier orthographic sweep of the same `sigma` along the same [`slice_axis`] for the
/// same `cells` left, and is not zeroed first: such a sweep writes every cell it asks for (zeros included) and nothing else, so the
/// cells it does not ask for are still the zeros the first of them started from.
#[allow(clippy::too_many_arguments)]
pub fn sweep_true_direction_reusing(sigma: &[f32], dims: [usize; 3], spacing: [f64; 3], toward: DVec3, cells: Cells, out: Vec<f32>, clean: bool, spans: &GridSpans) -> TauField {
    sweep_true_direction_ring(sigma, dims, spacing, toward, cells, out, clean, spans, RING_BYTES)
}


/// Optical depth along the unit index-space direction `toward` (toward the viewer) for every
/// cell of `sigma` (x fastest; per world length), cells of size `spacing`.
pub fn sweep_true_direction(sigma: &[f32], dims: [usize; 3], spacing: [f64; 3], toward: DVec3) -> TauField {
    sweep_true_direction_cells(sigma, dims, spacing, toward, Cells::All)
}


/// Optical depth from the `cells` asked of `sigma` (x fastest; per world length; cells of size
/// `spacing`) to the point `eye` (index space: cell `i` spans `[i, i + 1]`): the perspective
/// twin of [`sweep_true_direction_cells`], for the eye anywhere, inside the volume included.
///
/// The cells are split into the six pyramids of directions from the eye (dominant axis and
/// sign). Each is swept slice by slice away from the eye by a fan of rays through the eye,
/// one per cell of the farthest slice (so rays are never sparser than cells); a ray's depth
/// is the sum of extinction sampled bilinearly where it crosses each slice. A cell takes its
/// own ray exactly over the nearest slices toward the eye ([`near_slices`]) and beyond them the
/// bilinear interpolation of the fan's rays around its own: rays through one point keep their
/// relative position, so the weights are exact at every depth. The cell itself is excluded.
///
/// Slices are read and written as in [`sweep_true_direction_cells`] (in place and cells
/// finished with their far field along y and z, unless the eye lies within the volume's span
/// along the slice axis; gathered in batches otherwise), in `f32`, with branch-free taps; rows
/// and rays that meet no material are skipped. The brute-force twin in the tests is the
/// cell-by-cell `f64` form.
pub fn sweep_toward_point_cells(sigma: &[f32], dims: [usize; 3], spacing: [f64; 3], eye: DVec3, cells: Cells) -> TauField {
    sweep_toward_point_into(sigma, dims, spacing, eye, cells, Vec::new(), false, &GridSpans::default())
}

/// [`sweep_toward_point_cells`] into `out`'s memory. Its contents do not matter unless
/// `clean`: then `out` is what an earlier sweep toward a point (any point) of the same `sigma`
/// for the same `cells` left, and is not zeroed. Such a sweep writes every cell it asks for,
/// zeros included (each in the one pyramid of the eye it belongs to; the eye's own cell, in
/// none, is set to zero), and nothing else, so the cells it does not ask for are still the zeros
/// the first of them started from. `spans` are `sigma`'s.
#[allow(clippy::too_many_arguments)]
pub fn sweep_toward_point_into(sigma: &[f32], dims: [usize; 3], spacing: [f64; 3], eye: DVec3, cells: Cells, out: Vec<f32>, clean: bool, grid_spans: &GridSpans) -> TauField {
    sweep_toward_point_ring(sigma, dims, spacing, eye, cells, out, clean, grid_spans, RING_BYTES)
}


/// Optical depth from every cell of `sigma` to the point `eye`: [`sweep_toward_point_cells`]
/// for all cells.
pub fn sweep_toward_point(sigma: &[f32], dims: [usize; 3], spacing: [f64; 3], eye: DVec3) -> TauField {
    sweep_toward_point_cells(sigma, dims, spacing, eye, Cells::All)
}

/// Hands a field's buffer back to the sweeps' pool (for a coarser level's, every frame).
pub fn recycle_field(field: TauField) {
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
