//! Level-of-detail selection and culling, from the index alone (DESIGN 5).
//!
//! The octree of bricks is walked from its single top brick. A brick is dropped with its whole
//! subtree if it holds nothing that emits, lies outside the view (its box grown by the
//! kernel's reach), lies behind the eye, or is occluded: every attenuation toward the viewer
//! it can look up is below the threshold. Otherwise it is selected if its blocks project to at
//! most `lod_pixels` pixels (at the brick's nearest point) or it is at level 0; else its
//! children are visited. So every region of space is rendered at exactly one level.
//!
//! Occlusion bound: a culled brick's blocks would each have contributed at most
//! `threshold * e_lit`, so a pixel loses at most `threshold` times the lit emission its ray
//! meets in the brick (at most `threshold * brick * max emission * (ambient + lights)`). The
//! bound is exact for orthographic views (one lookup for the whole brick); under perspective
//! the directions are those looked up at the brick's corners and centre. With the eye inside
//! the volume, occlusion culling is off (attenuation there is a ratio, not a bound).
//!
//! With view-refined attenuation bricks are not culled so (the stored attenuation bounds the
//! stored lookup's image, not the true depth off the lattice: a thin wall the lattice
//! directions cross can miss the true ray); instead the threshold culls single blocks of the
//! rendered bricks, in the splat workers (`StreamStats::blocks_occluded`): a block whose refined
//! transmittance toward the viewer is below it. Along a pixel's ray transmittance only falls,
//! and the light of everything behind the point where it falls below the threshold sums to at
//! most the threshold times the largest lit colour met there (the light of block `k` is
//! `c_k a_k T_k`, and the `a_k T_k` telescope to at most `T`), so a pixel loses at most about
//! `threshold * max lit colour` (kernels spread over neighbouring rays aside; measured 0.00089
//! at the default 1/1024 on a test scene of colours up to 1). Not when the eye plane cuts the
//! volume, where the depth is a difference, not a bound.

use crate::store::format::Layout;
use crate::store::reader::FvFile;
use super::camera::Camera;
use super::geometry::eye_inside;
use super::{Attenuation, FrameContext};
use glam::DVec3;

/// Level-of-detail selection and occlusion culling.
#[derive(Clone, Debug)]
pub struct LodOptions {
    /// Largest projected block size, in pixels, before finer levels are used; 0: level 0.
    pub lod_pixels: f64,
    /// Attenuation below which a brick is occluded; 0 disables occlusion culling.
    pub occlusion: f64,
}

impl Default for LodOptions {
    fn default() -> Self {
        LodOptions { lod_pixels: 1.0, occlusion: 1.0 / 1024.0 }
    }
}

/// Bricks left out of a frame, by reason.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct Culled {
    /// Without material.
    pub empty: u64,
    /// Off the image.
    pub frustum: u64,
    /// Behind the eye.
    pub behind_eye: u64,
    /// Hidden behind what is in front (below the occlusion threshold).
    pub occluded: u64,
}

/// The bricks a frame renders, with what was looked at and left out.
#[derive(Clone, Debug, Default)]
pub struct Selection {
    /// Index positions of the bricks to render, in walk order.
    pub bricks: Vec<u64>,
    /// Bricks looked at.
    pub considered: u64,
    /// Bricks left out, by reason.
    pub culled: Culled,
    /// Selected bricks per level.
    pub per_level: Vec<u64>,
}

/// Voxel-index box `[lo, hi)` of brick `c` of level `l`.
pub fn brick_box(layout: &Layout, l: usize, c: [u64; 3]) -> ([f64; 3], [f64; 3]) {
    let span = layout.brick << l;
    let mut lo = [0.0; 3];
    let mut hi = [0.0; 3];
    for a in 0..3 {
        lo[a] = (c[a] * span) as f64;
        hi[a] = ((c[a] + 1) * span).min(layout.dims[a]) as f64;
    }
    (lo, hi)
}

/// World corners of brick `c` of level `l`, its box grown by `reach` blocks of that level.
pub(crate) fn grown_corners(file: &FvFile, l: usize, c: [u64; 3], reach: f64) -> [DVec3; 8] {
    let h = &file.header;
    let (lo, hi) = brick_box(&file.layout, l, c);
    let reach = reach * (1u64 << l) as f64;
    let mut corners = [DVec3::ZERO; 8];
    for (k, corner) in corners.iter_mut().enumerate() {
        let mut p = DVec3::ZERO;
        for a in 0..3 {
            let v = if k >> a & 1 == 0 { lo[a] - reach } else { hi[a] + reach };
            p[a] = h.origin[a] + v * h.spacing[a];
        }
        *corner = p;
    }
    corners
}

/// Why a box with these corners, projected by `cam`, cannot reach the image: all behind the
/// eye, or (in front) all off one side of it. None when it may.
pub(crate) fn off_view(cam: &Camera, corners: &[DVec3; 8]) -> Option<OffView> {
    let projected = corners.map(|p| cam.project(p));
    if projected.iter().all(|p| p.2 <= 0.0) {
        return Some(OffView::BehindEye);
    }
    if projected.iter().any(|p| p.2 <= 0.0) {
        return None;
    }
    let (x0, x1) = projected.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.0), b.max(p.0)));
    let (y0, y1) = projected.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.1), b.max(p.1)));
    (x1 < 0.0 || y1 < 0.0 || x0 > cam.width as f64 || y0 > cam.height as f64).then_some(OffView::Outside)
}

/// Why a box is not in view.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OffView {
    /// Wholly behind the eye.
    BehindEye,
    /// Off the image.
    Outside,
}

struct Walk<'a> {
    file: &'a FvFile,
    cam: &'a Camera,
    ctx: &'a FrameContext<'a>,
    opts: &'a LodOptions,
    inside: bool,
    edge: f64,
    out: Selection,
}

impl Walk<'_> {
    fn visit(&mut self, l: usize, c: [u64; 3]) {
        let layout = &self.file.layout;
        let i = layout.brick_index(l, c);
        self.out.considered += 1;
        let e = &self.file.entries[i as usize];
        if e.is_empty() || e.emax <= 0.0 {
            self.out.culled.empty += 1;
            return;
        }
        // World box grown by the kernel's reach at this level.
        let corners = grown_corners(self.file, l, c, 3.0 * self.ctx.opts.kernel_sigma);
        match off_view(self.cam, &corners) {
            Some(OffView::BehindEye) => {
                self.out.culled.behind_eye += 1;
                return;
            }
            Some(OffView::Outside) => {
                self.out.culled.frustum += 1;
                return;
            }
            None => {}
        }
        let projected = corners.map(|p| self.cam.project(p));
        let straddles = projected.iter().any(|p| p.2 <= 0.0);
        // From the stored attenuation: a bound on what the stored lookup renders, not on the
        // true depth off the lattice, so not with refined attenuation (which culls its own
        // blocks exactly, in the splat workers).
        if self.opts.occlusion > 0.0 && !self.inside && self.ctx.opts.attenuation != Attenuation::Refined {
            let mut view_dirs = Vec::new();
            let centre = corners.iter().fold(DVec3::ZERO, |a, &p| a + p) / 8.0;
            self.ctx.view_directions_at(centre, &mut view_dirs);
            if self.cam.is_perspective() {
                for &p in &corners {
                    self.ctx.view_directions_at(p, &mut view_dirs);
                }
            }
            // Interpolated attenuation is a weighted geometric mean: at most the largest.
            let bound = view_dirs.iter().map(|&d| e.amax[d] as f64 / 65535.0).fold(0.0, f64::max);
            if !view_dirs.is_empty() && bound < self.opts.occlusion {
                self.out.culled.occluded += 1;
                return;
            }
        }
        let block_px = if straddles {
            f64::INFINITY
        } else {
            let z = projected.iter().map(|p| p.2).fold(f64::INFINITY, f64::min);
            self.edge * (1u64 << l) as f64 * self.cam.scale_at(z)
        };
        if l == 0 || block_px <= self.opts.lod_pixels {
            self.out.bricks.push(i);
            self.out.per_level[l] += 1;
            return;
        }
        let below = layout.level_bricks[l - 1];
        for k in 0..8u64 {
            let cc = [2 * c[0] + (k & 1), 2 * c[1] + (k >> 1 & 1), 2 * c[2] + (k >> 2 & 1)];
            if cc[0] < below[0] && cc[1] < below[1] && cc[2] < below[2] {
                self.visit(l - 1, cc);
            }
        }
    }
}

/// Selects the bricks to render for `cam`.
pub fn select(file: &FvFile, cam: &Camera, ctx: &FrameContext, opts: &LodOptions) -> Selection {
    let info = crate::store::format::volume_info(&file.header);
    let levels = file.layout.levels();
    let mut w = Walk {
        file,
        cam,
        ctx,
        opts,
        inside: eye_inside(&info, cam),
        edge: file.header.kernel_edge,
        out: Selection { per_level: vec![0; levels], ..Selection::default() },
    };
    w.visit(levels - 1, [0, 0, 0]);
    w.out
}
