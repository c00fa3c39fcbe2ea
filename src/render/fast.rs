//! The fast path of refined attenuation: what every block of one level shares (footprint
//! shape, emission mode), and the per-brick gather of refined depths, so that a block's splat
//! costs a table lookup and a few multiplications.

use crate::render::Emission;
use crate::render::FrameContext;
use crate::render::emission::GainMemo;
use crate::render::emission::RayGeometry;
use crate::render::emission::emission_gain;
use crate::render::emission::facing_gain;
use super::splat::{Footprint, Shape};
use glam::DVec3;

/// See `fast_level`.
#[derive(Clone, Copy, Debug)]
pub struct FastLevel {
    pub(crate) v: [f64; 3],
    pub(crate) reach: f64,
    pub(crate) cross: f64,
    /// The footprint shape when it is the same for every block (orthographic).
    pub(crate) shape: Option<Shape>,
    /// The emission gain's mode ([`FrameContext::gain_mode`]) and, when the same for every
    /// block (orthographic), the ray it looks along.
    pub(crate) gain: (Emission, Option<RayGeometry>),
}

impl FastLevel {
    /// Whether every block of the level has the same footprint shape (orthographic), so that
    /// their weights can be kept per phase ([`crate::render::splat::PhaseWeights`]).
    #[inline]
    pub(crate) fn shares_shape(&self) -> bool {
        self.shape.is_some()
    }

    /// The emission gain of a block with extinction `stored()` (the half's bits, and its
    /// value) and normal `normal()` at world point `centre`, as
    /// `emission_gain` gives it (through `memo` where the ray is the frame's);
    /// with the paper's emission neither is read.
    #[inline]
    pub fn gain(&self, ctx: &FrameContext, stored: impl FnOnce() -> (u16, f64), centre: DVec3, normal: impl FnOnce() -> DVec3, memo: &mut GainMemo) -> f64 {
        if self.gain.0 == Emission::Voxel {
            return 1.0;
        }
        let (bits, sigma) = stored();
        match self.gain {
            (mode, Some(ray)) => {
                let gains = memo.get(bits, sigma, ctx.edge, &ray);
                match mode {
                    Emission::Facing => facing_gain(gains, &ray, normal()),
                    _ => gains[ray.axis],
                }
            }
            (mode, None) => emission_gain(mode, sigma, ctx.edge, &ctx.ray_at(centre), normal),
        }
    }
}

/// What the fast path does with a block.
#[derive(Clone, Copy, Debug)]
pub enum FastSplat {
    /// Nothing reaches the image (behind the eye, off the image).
    Off,
    /// This footprint, its weights summing to this area (pixels^2).
    Screen(Footprint, f64),
    /// Near the eye: the ray-space kernel of the general path.
    General,
}

/// A level of the view's refined field whose cells are the blocks of one level: a block's
/// depth is its cell's (what `refined_view_tau` samples there), read without
/// interpolation or copy.
pub struct BlockField<'a> {
    pub(crate) data: &'a [f32],
    pub(crate) dims: [usize; 3],
    /// The level's cell at the field's first (a slab's field starts at its first slice).
    pub(crate) origin: [usize; 3],
}

impl BlockField<'_> {
    /// The depth of the block at `g` (block coordinates of its level); 0 past the field's end
    /// (padding blocks of a brick over the volume's edge).
    #[inline]
    pub fn at(&self, g: [usize; 3]) -> f32 {
        let d = self.dims;
        // Cells before the origin wrap past the end.
        let g = [0, 1, 2].map(|k| g[k].wrapping_sub(self.origin[k]));
        if g[0] < d[0] && g[1] < d[1] && g[2] < d[2] {
            self.data[g[0] + d[0] * (g[1] + d[1] * g[2])]
        } else {
            0.0
        }
    }

    /// The depths of the blocks at `cells` (as [`BlockField::at`]) into `out`, for blocks taken
    /// row by row through a brick. Their rows lie a field row or plane apart, each a cache miss,
    /// so the cell a few rows further on is prefetched: the misses then overlap instead of each
    /// waiting on the last.
    #[inline]
    pub(crate) fn gather(&self, cells: impl Iterator<Item = [usize; 3]>, out: &mut Vec<f32>) {
        const AHEAD_ROWS: usize = 4;
        let d = self.dims;
        out.clear();
        out.extend(cells.map(|g| {
            let g = [0, 1, 2].map(|k| g[k].wrapping_sub(self.origin[k]));
            if g[0] < d[0] && g[1] < d[1] && g[2] < d[2] {
                let i = g[0] + d[0] * (g[1] + d[1] * g[2]);
                crate::simd::prefetch(self.data.as_ptr().wrapping_add(i + AHEAD_ROWS * d[0]));
                self.data[i]
            } else {
                0.0
            }
        }));
    }
}

