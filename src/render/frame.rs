//! One frame's shared terms (DESIGN 2): the camera, the lookups of stored directions, the eye
//! and light terms and the refined depth fields, from which every block's splat follows on its
//! own (`prepare_block`). Both renderers (in memory and streaming) build one per
//! frame; nothing here reads files or starts threads.
//!
//! Voxel contribution, generalised to anisotropic spacing: a voxel of volume `V` counts as a
//! cube of edge `s = V^(1/3)`, so `alpha_v = 1 - exp(-sigma_v s)` and its footprint integrates
//! to `s^2` (for cubic voxels exactly DESIGN 2). This keeps the thin-medium limit exact
//! (`sigma V` per voxel, whatever the view), is continuous in the view direction, and is the
//! same for every view, so a packed file can store it. For dense media off the axes that
//! emission does not match the true-ray depths' steps: [`Emission`] gives the measured bias
//! and the chord and facing alternatives.

use crate::model::attenuation::FreeVoxels;
use crate::model::attenuation::oracle::tau_at_point;
use crate::model::attenuation::oracle::tau_marched;
use crate::model::directions::{DirectionWeights, Lookup, Set};
use crate::model::volume::VolumeInfo;
use crate::render::Emission;
use crate::render::emission::RayGeometry;
use crate::render::emission::emission_gain;
use crate::render::emission::faces_gain;
use crate::render::emission::front_faces;
use crate::render::fast::BlockField;
use crate::render::fast::FastLevel;
use crate::render::fast::FastSplat;
use crate::render::geometry::cov_through;
use crate::render::geometry::eye_inside;
use crate::render::geometry::kernel_variances;
use crate::render::geometry::power_of_two;
use crate::render::geometry::screen_cov;
use crate::render::geometry::tile_of;
use crate::render::geometry::to_index_dir;
use crate::render::geometry::to_index_pos;
use crate::render::geometry::voxel_edge;
use super::camera::Camera;
use super::light::Lighting;
use super::splat::{splat, Film, Footprint, Kernel, RayKernel, Shape, CUTOFF};
use glam::{DMat3, DVec3};

/// Where a voxel's attenuation toward the eye (and the lights) comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Attenuation {
    /// Stored lattice directions, looked up by nearest or interpolated direction.
    Lattice(Lookup),
    /// Ray-marched along the true direction through the extinction grid: the diagnostic that
    /// isolates the angular error of the 26 directions.
    Oracle,
    /// View-refined: one sweep per frame over an extinction grid gives every block its
    /// attenuation toward the eye along its true ray (parallel rays for orthographic views, a
    /// fan through the eye for perspective ones, the eye inside included), and one sweep per
    /// light along the light's true direction its shadow.
    Refined,
}

/// How blocks are splatted.
#[derive(Clone, Debug)]
pub struct SplatOptions {
    /// Where a block's attenuation toward the eye and the lights comes from.
    pub attenuation: Attenuation,
    /// Standard deviation of a voxel's 3-D Gaussian, in voxel spacings per axis.
    pub kernel_sigma: f64,
    /// Lights and the ambient term.
    pub lighting: Lighting,
    /// Worker threads (0: all cores).
    pub threads: usize,
    /// Perspective: every block takes the footprint shape of its own centre's Jacobian,
    /// instead of sharing its shape tile's (see `SHAPE_TILE`). The twin that bounds the
    /// shared shapes' error.
    pub exact_shapes: bool,
    /// How much light a block emits for the attenuation it is given (see [`Emission`]).
    pub emission: Emission,
}

impl Default for SplatOptions {
    fn default() -> Self {
        SplatOptions { attenuation: Attenuation::Lattice(Lookup::Interpolate), kernel_sigma: DEFAULT_KERNEL_SIGMA, lighting: Lighting::default(), threads: 0, exact_shapes: false, emission: Emission::Voxel }
    }
}

/// A lattice of Gaussians of this width (in spacings) sums to a constant within 0.2%.
pub const DEFAULT_KERNEL_SIGMA: f64 = 0.6;

/// Contributions below this (in units of full intensity) are not splatted: blocks all but
/// hidden behind others, or all but transparent. A block covers at most about one unit of a
/// pixel's ray and a ray meets at most a few thousand blocks, so a pixel loses at most about
/// 4096 * 2^-30 = 2^-18 of full intensity, a quarter of one 16-bit step. The decision depends
/// on the block alone, so it does not disturb determinism.
pub(crate) const MIN_CONTRIBUTION: f64 = 1.0 / (1u64 << 30) as f64;

/// A perspective voxel nearer the eye than this many kernel reaches is splatted in ray space.
pub(crate) const NEAR_REACHES: f64 = 20.0;

/// Under perspective the blocks of a level share a footprint shape per tile of
/// `SHAPE_TILE^3` blocks (aligned in the level's block coordinates): the shape of the
/// Jacobian at the tile's centre, applied at each block's own projected centre with its own
/// area (so each block's energy is exactly its own). A shape costs three exponentials, a
/// division and two square roots, as much as the rest of a small splat; shared, it is
/// taken once for up to 64 blocks.
pub(crate) const SHAPE_TILE: usize = 4;

/// A tile shares one shape only when its half-diagonal is at most this share of its depth:
/// then every block's Jacobian differs from the tile centre's by at most about that much
/// relatively (the scale f/z and the skew x/z, y/z each move by at most the tile's reach over
/// its depth), and the footprint's standard deviations by as much. Nearer the eye each
/// block takes its own.
pub(crate) const SHAPE_TILE_SPREAD: f64 = 1.0 / 64.0;

/// Pixels whose rays can pass within `reach` of `centre` (the projection of the kernel's
/// bounding cube), or None if none can; the whole image when the cube holds the eye's plane.
pub(crate) fn near_rect(cam: &Camera, centre: DVec3, reach: f64) -> Option<(usize, usize, usize, usize)> {
    let (w, h) = (cam.width as f64, cam.height as f64);
    let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for c in 0..8 {
        let corner = centre + DVec3::new(
            if c & 1 == 0 { -reach } else { reach },
            if c & 2 == 0 { -reach } else { reach },
            if c & 4 == 0 { -reach } else { reach },
        );
        let (px, py, z) = cam.project(corner);
        if z <= 0.0 {
            return Some((0, cam.width, 0, cam.height));
        }
        x0 = x0.min(px);
        x1 = x1.max(px);
        y0 = y0.min(py);
        y1 = y1.max(py);
    }
    let clampx = |v: f64| v.clamp(0.0, w) as usize;
    let clampy = |v: f64| v.clamp(0.0, h) as usize;
    let rect = (clampx(x0.floor()), clampx(x1.ceil()), clampy(y0.floor()), clampy(y1.ceil()));
    (rect.0 < rect.1 && rect.2 < rect.3).then_some(rect)
}

/// Why a frame cannot be rendered.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// Options out of their range (the message says which).
    #[error("invalid render options: {0}")]
    Invalid(String),
}

/// What every voxel of one frame shares: camera, lookups, eye and light terms.
pub struct FrameContext<'a> {
    /// The frame's camera.
    pub camera: &'a Camera,
    /// The volume's geometry.
    pub info: &'a VolumeInfo,
    /// The splat options.
    pub opts: &'a SplatOptions,
    /// The stored direction set the lattice lookups index.
    pub set: Set,
    /// Optical depth from the eye to the outside, per lattice direction, when the eye is inside.
    pub eye_tau: Option<Vec<f64>>,
    /// Per light: lattice weights of its direction (index space).
    pub(crate) light_weights: Vec<DirectionWeights>,
    /// Per light: unit direction toward it in index space (for the oracle).
    pub(crate) light_index_dir: Vec<DVec3>,
    /// Orthographic view: one lookup for all voxels.
    pub(crate) fixed_view: Option<(DVec3, DirectionWeights)>,
    /// The edge of a level-0 block's cube (world).
    pub(crate) edge: f64,
    /// View-refined optical depth: the field and its coarser levels, and the size of the
    /// field's cells in voxels.
    pub(crate) refined: Option<(Refined, f64)>,
    /// Per light, the refined optical depth toward it (same cells).
    pub(crate) refined_lights: Vec<Refined>,
    /// How each refined field (view, then lights) was swept, so that a later frame can reuse
    /// its buffer unzeroed.
    pub(crate) field_tags: Vec<Option<crate::model::attenuation::refined::SweepTag>>,
    /// Orthographic, eye inside: optical depth from the eye plane, over the image.
    pub(crate) near_map: Option<NearMap>,
    pub(crate) ortho_inside: bool,
    /// Orthographic: the footprint shape of the blocks of each level (2^l voxels wide).
    pub(crate) ortho_shapes: Vec<Shape>,
    /// A voxel's step along the view's ray (orthographic) and each light's, world length
    /// ([`RayGeometry::step`]): what [`own_cell_tau`] takes.
    pub(crate) view_step: Option<f64>,
    pub(crate) light_steps: Vec<f64>,
}

/// The optical depth between a block's light and the near face of the field cell it fills,
/// where the refined field's cells are `n` voxels deep (`n` > 1: a field swept on a coarser
/// level than level 0). A cell's depth counts the cells in front of it and none of its own,
/// as is right for a voxel, whose own extinction is in its classified emission; a coarser
/// cell holds `n` layers of voxels that shade one another. Taken as `n` layers of the block's
/// mean extinction `sigma`, each `step` long along the ray: the light of a layer `k` layers
/// deep is attenuated by `e^(-k x)`, `x = sigma * step`, and the cell sends out the mean of
/// the layers' light, `(1 - e^(-n x)) / (n (1 - e^(-x)))`, whose depth this is. Zero for
/// cells of one voxel.
#[inline]
pub(crate) fn own_cell_tau(sigma: f64, n: f64, step: f64) -> f64 {
    let x = sigma * step;
    if n <= 1.0 || !(x > 0.0) {
        return 0.0;
    }
    -((-n * x).exp_m1() / (n * (-x).exp_m1())).ln()
}

/// A refined field with its coarser levels (for the blocks of coarser octree levels), each
/// covering its level's cells from `origins` on (the whole grid's from zero; a slab's from its
/// first slice).
pub(crate) struct Refined {
    pub(crate) levels: Vec<crate::model::attenuation::refined::TauField>,
    pub(crate) origins: Vec<[usize; 3]>,
}

impl Refined {
    pub(crate) fn new(field: crate::model::attenuation::refined::TauField, sigma: &[f32], coarse_levels: usize, spans: &crate::model::attenuation::refined::GridSpans) -> Refined {
        let mut levels = vec![];
        let coarse = crate::model::attenuation::refined::coarsen(&field, sigma, coarse_levels, spans);
        levels.push(field);
        levels.extend(coarse);
        let origins = vec![[0; 3]; levels.len()];
        Refined { levels, origins }
    }

    /// Optical depth for a block at index-space point `p` (voxels) of `scale` voxels, the
    /// field's cells being `cell` voxels: the field itself for blocks no larger than its
    /// cells, else the level whose cells are the block.
    pub(crate) fn sample(&self, p: DVec3, scale: f64, cell: f64) -> f64 {
        // Blocks of the field's own level (the common case) without the logarithm.
        let k = if scale <= cell { 0 } else { ((scale / cell).log2().round() as usize).min(self.levels.len() - 1) };
        let o = self.origins[k].map(|v| v as f64);
        self.levels[k].sample(p / (cell * (1u64 << k) as f64) - DVec3::from_array(o))
    }
}

/// Where a block of `scale` voxels centred at index point `p` reads a depth field swept on
/// cells of `cell` voxels, toward unit index direction `toward` (the eye's or a light's).
///
/// A cell's depth counts the cells in front of it and none of its own extinction, as a block's
/// must (its own is in its opacity): at the cell's own level, its own point. A block finer than
/// the cells sits inside one, and the part of that cell in front of it shadows it: the depth a
/// cell holds is the continuous depth half a slice step toward the eye from its centre, so a
/// finer block reads the field half the difference of the two slice steps away from `toward`
/// (interpolated between cells as before). Without it a field swept on a coarser grid than the
/// blocks (a volume over the grid's cap, rendered at level 0) lost much of the shadow of
/// structures thinner than a cell.
#[inline]
pub(crate) fn fine_sample_point(p: DVec3, scale: f64, cell: f64, toward: DVec3) -> DVec3 {
    let m = toward.x.abs().max(toward.y.abs()).max(toward.z.abs());
    if scale >= cell || m.is_nan() || m == 0.0 {
        return p;
    }
    p - toward * ((cell - scale) * 0.5 / m)
}

/// A refined depth field's buffer kept from an earlier frame, with how the sweep that last
/// wrote it left it (None: unknown).
pub type SpareField = (Vec<f32>, Option<crate::model::attenuation::refined::SweepTag>);

/// Optical depth toward each looked-up lattice direction from the points of the eye plane of an
/// orthographic camera, on a coarse grid over the image (at most 33 x 33 nodes), bilinear
/// between nodes; zero where the plane lies outside the volume.
pub(crate) struct NearMap {
    pub(crate) step: f64,
    pub(crate) nodes: (usize, usize),
    pub(crate) tau: Vec<(usize, Vec<f64>)>,
}

impl NearMap {
    pub(crate) fn build(info: &VolumeInfo, cam: &Camera, set: Set, view: &DirectionWeights, sigma_at: &dyn Fn([usize; 3]) -> f32) -> NearMap {
        let step = (cam.width.max(cam.height) as f64 / 32.0).max(1.0);
        let nodes = ((cam.width as f64 / step).ceil() as usize + 1, (cam.height as f64 / step).ceil() as usize + 1);
        let n = DVec3::new(info.dims[0] as f64, info.dims[1] as f64, info.dims[2] as f64);
        let tau = view
            .iter()
            .map(|(d, _)| {
                let mut t = vec![0.0; nodes.0 * nodes.1];
                for j in 0..nodes.1 {
                    for i in 0..nodes.0 {
                        let (o, _) = cam.ray(i as f64 * step, j as f64 * step);
                        let p = to_index_pos(info, o);
                        if (0..3).all(|a| p[a] >= 0.0 && p[a] <= n[a]) {
                            t[i + nodes.0 * j] = tau_at_point(sigma_at, info, p, set, d);
                        }
                    }
                }
                (d, t)
            })
            .collect();
        NearMap { step, nodes, tau }
    }

    pub(crate) fn sample(&self, d: usize, px: f64, py: f64) -> f64 {
        let Some((_, t)) = self.tau.iter().find(|(k, _)| *k == d) else { return 0.0 };
        let (nx, ny) = self.nodes;
        let x = (px / self.step).clamp(0.0, (nx - 1) as f64);
        let y = (py / self.step).clamp(0.0, (ny - 1) as f64);
        let (x0, y0) = ((x.floor() as usize).min(nx.saturating_sub(2)), (y.floor() as usize).min(ny.saturating_sub(2)));
        let (fx, fy) = (x - x0 as f64, y - y0 as f64);
        let at = |i: usize, j: usize| t[i.min(nx - 1) + nx * j.min(ny - 1)];
        (1.0 - fy) * ((1.0 - fx) * at(x0, y0) + fx * at(x0 + 1, y0)) + fy * ((1.0 - fx) * at(x0, y0 + 1) + fx * at(x0 + 1, y0 + 1))
    }
}

impl<'a> FrameContext<'a> {
    /// The frame of level 0 in memory (refined fields swept if asked for).
    pub fn new(fv: &'a FreeVoxels, camera: &'a Camera, opts: &'a SplatOptions) -> Result<Self, RenderError> {
        let [nx, ny, _] = fv.info.dims;
        let grid = &fv.sigma_grid;
        let mut ctx = Self::for_volume(&fv.info, camera, opts, Set::PAPER, &|c: [usize; 3]| grid[c[0] + nx * (c[1] + ny * c[2])])?;
        if opts.attenuation == Attenuation::Refined {
            ctx.refine(grid, fv.info.dims, 1.0, 0);
        }
        Ok(ctx)
    }

    /// A frame of a volume whose attenuation is stored for the directions of `set` and whose
    /// level-0 extinction `sigma_at` can be read (for the eye-inside division).
    pub fn for_volume(info: &'a VolumeInfo, camera: &'a Camera, opts: &'a SplatOptions, set: Set, sigma_at: &dyn Fn([usize; 3]) -> f32) -> Result<Self, RenderError> {
        if !(opts.kernel_sigma.is_finite() && opts.kernel_sigma > 0.0) {
            return Err(RenderError::Invalid(format!("kernel sigma {}", opts.kernel_sigma)));
        }
        if opts.emission == Emission::Faces && opts.attenuation != Attenuation::Oracle {
            return Err(RenderError::Invalid("faces emission needs the oracle's marched depths (--method oracle)".into()));
        }
        let inside = eye_inside(info, camera);
        let lookup = match opts.attenuation {
            Attenuation::Lattice(l) => l,
            Attenuation::Oracle | Attenuation::Refined => Lookup::Interpolate,
        };
        let eye_tau = if inside && matches!(opts.attenuation, Attenuation::Lattice(_)) {
            let p = to_index_pos(info, camera.eye);
            Some((0..set.count()).map(|d| tau_at_point(sigma_at, info, p, set, d)).collect())
        } else {
            None
        };
        let light_index_dir: Vec<DVec3> = opts.lighting.lights.iter().map(|l| to_index_dir(info, l.toward)).collect();
        let light_weights = light_index_dir.iter().map(|&d| set.lookup(d, lookup)).collect();
        let fixed_view = if camera.is_perspective() {
            None
        } else {
            let d = to_index_dir(info, -camera.forward);
            Some((d, set.lookup(d, lookup)))
        };
        // Orthographic with the eye inside: each voxel's light leaves toward the eye plane, not
        // a point, so the depth to divide by is that of the plane point in front of it.
        // That is so whenever the eye plane cuts the volume, even with the eye point outside.
        let plane_cuts = !camera.is_perspective() && {
            let (lo, hi) = (DVec3::from_array(info.origin), DVec3::from_array(info.origin) + DVec3::from_array(info.spacing) * DVec3::new(info.dims[0] as f64, info.dims[1] as f64, info.dims[2] as f64));
            (0..8).any(|k| {
                let p = DVec3::new(if k & 1 == 0 { lo.x } else { hi.x }, if k & 2 == 0 { lo.y } else { hi.y }, if k & 4 == 0 { lo.z } else { hi.z });
                camera.project(p).2 <= 0.0
            })
        };
        let near_map = match (&fixed_view, opts.attenuation) {
            (Some((_, w)), Attenuation::Lattice(_)) if plane_cuts => Some(NearMap::build(info, camera, set, w, sigma_at)),
            _ => None,
        };
        // The orthographic Jacobian is the same everywhere (any point will do).
        let ortho_shapes = if camera.is_perspective() { Vec::new() } else { (0..32).map(|l| Shape::of(screen_cov(camera, camera.eye, kernel_variances(info, opts, (1u64 << l) as f64)))).collect() };
        let view_step = (!camera.is_perspective()).then(|| RayGeometry::along(info.spacing, -camera.forward).step);
        let light_steps = opts.lighting.lights.iter().map(|l| RayGeometry::along(info.spacing, l.toward).step).collect();
        Ok(FrameContext { camera, info, opts, set, eye_tau, light_weights, light_index_dir, fixed_view, edge: voxel_edge(info), refined: None, refined_lights: Vec::new(), field_tags: Vec::new(), near_map, ortho_inside: plane_cuts, ortho_shapes, view_step, light_steps })
    }

    /// Computes the view-refined fields (view and lights) from an extinction grid of `dims`
    /// cells, each `cell` voxels wide (a level of the octree), with `coarse_levels` coarser
    /// levels for blocks larger than the cells (as many as the coarsest block rendered needs:
    /// building them costs an exponential per cell, wasted at level 0).
    pub(crate) fn refine(&mut self, grid: &[f32], dims: [usize; 3], cell: f64, coarse_levels: usize) {
        self.refine_reusing(grid, dims, cell, coarse_levels, &mut Vec::new(), &crate::model::attenuation::refined::GridSpans::default());
    }

    /// [`FrameContext::refine`] writing the fields into buffers of `spare` where it has them:
    /// an earlier frame's, from [`FrameContext::into_fields`], swept from this same `grid`
    /// (the caller's to ensure; else strip the tags), and `spans` the grid's (the same holds). A
    /// buffer tagged as a sweep here would leave it is used without zeroing.
    pub(crate) fn refine_reusing(&mut self, grid: &[f32], dims: [usize; 3], cell: f64, coarse_levels: usize, spare: &mut Vec<SpareField>, spans: &crate::model::attenuation::refined::GridSpans) {
        use crate::model::attenuation::refined::{slice_axis, Cells, Grid, Sweep, SweepTag, Toward};
        let spacing = self.info.spacing.map(|s| s * cell);
        // A sweep takes a buffer it left clean, if there is one.
        let take = |tag: SweepTag, tags: &mut Vec<Option<SweepTag>>, spare: &mut Vec<SpareField>| {
            tags.push(Some(tag));
            match spare.iter().position(|f| f.1 == Some(tag)) {
                Some(k) => (spare.swap_remove(k).0, true),
                None => (spare.pop().map(|f| f.0).unwrap_or_default(), false),
            }
        };
        let ortho = |dir: DVec3, cells: Cells, tags: &mut Vec<Option<SweepTag>>, spare: &mut Vec<SpareField>| {
            let (buf, clean) = take(SweepTag::Along(slice_axis(dir), cells), tags, spare);
            Sweep::new(Grid::new(grid, dims, spacing), Toward::Direction(dir)).cells(cells).reusing(buf, clean, spans).run()
        };
        let mut tags = Vec::new();
        // Blocks read the field where their material is (and trilinearly around it), but with
        // the eye plane cutting the volume the plane's points are read too, anywhere.
        let view_cells = if self.ortho_inside { Cells::All } else { Cells::NearMaterial };
        let field = match self.fixed_view {
            Some((dir, _)) => ortho(dir, view_cells, &mut tags, spare),
            None => {
                let (buf, clean) = take(SweepTag::TowardPoint(view_cells), &mut tags, spare);
                Sweep::new(Grid::new(grid, dims, spacing), Toward::Point(to_index_pos(self.info, self.camera.eye) / cell)).cells(view_cells).reusing(buf, clean, spans).run()
            }
        };
        self.refined = Some((Refined::new(field, grid, coarse_levels, spans), cell));
        self.refined_lights = self.light_index_dir.iter().map(|&d| Refined::new(ortho(d, Cells::NearMaterial, &mut tags, spare), grid, coarse_levels, spans)).collect();
        self.field_tags = tags;
    }

    /// The finest level of each refined field (view, then lights) with how it was swept, for a
    /// later frame's [`FrameContext::refine_reusing`] from the same grid.
    pub(crate) fn into_fields(self) -> Vec<SpareField> {
        // The coarser levels' buffers go back to the sweeps' pool.
        let fields = self.refined.into_iter().map(|(r, _)| r).chain(self.refined_lights).filter_map(|r| {
            let mut levels = r.levels.into_iter();
            let first = levels.next();
            levels.for_each(crate::model::attenuation::refined::recycle_field);
            first
        });
        let fields = fields.map(|f| f.data);
        fields.zip(self.field_tags).collect()
    }

    /// The view's refined optical depth at a block (index-space centre, `scale` voxels), where
    /// it is a bound on what lies between the block and the viewer: with refined attenuation,
    /// and not when the eye plane cuts the volume (there the depth is reduced per block).
    #[inline]
    pub(crate) fn refined_view_tau(&self, centre: DVec3, scale: f64) -> Option<f64> {
        match &self.refined {
            Some((field, cell)) if !self.ortho_inside => {
                let toward = match &self.fixed_view {
                    Some((d, _)) => *d,
                    None => {
                        let info = self.info;
                        let world = DVec3::new(info.origin[0] + centre.x * info.spacing[0], info.origin[1] + centre.y * info.spacing[1], info.origin[2] + centre.z * info.spacing[2]);
                        to_index_dir(info, self.camera.toward_viewer(world))
                    }
                };
                Some(field.sample(fine_sample_point(centre, scale, *cell, toward), scale, *cell))
            }
            _ => None,
        }
    }

    /// [`own_cell_tau`] toward the viewer of a block of mean extinction `sigma` and `scale`
    /// voxels at world point `centre`, where the refined field's cells are coarser than a
    /// voxel and the block no finer than them (else 0: a finer block reads the field toward
    /// the eye within its cell, [`fine_sample_point`]). Added to what the field gives.
    #[inline]
    pub(crate) fn own_view_tau(&self, sigma: f64, scale: f64, centre: DVec3) -> f64 {
        match &self.refined {
            Some((_, cell)) if *cell > 1.0 && scale >= *cell => own_cell_tau(sigma, *cell, self.view_step.unwrap_or_else(|| self.ray_at(centre).step)),
            _ => 0.0,
        }
    }

    /// [`FrameContext::own_view_tau`] toward light `li`.
    #[inline]
    fn own_light_tau(&self, li: usize, sigma: f64, scale: f64) -> f64 {
        match &self.refined {
            Some((_, cell)) if *cell > 1.0 && scale >= *cell => own_cell_tau(sigma, *cell, self.light_steps[li]),
            _ => 0.0,
        }
    }

    /// [`FrameContext::refined_view_tau`] for the blocks of `scale` voxels read straight from
    /// the field's cells, when those blocks sit on the cells of one of its levels (else None;
    /// and None with the eye plane cutting the volume, where the depth is reduced per block).
    pub(crate) fn refined_block_field(&self, scale: f64) -> Option<BlockField<'_>> {
        let (field, cell) = self.refined.as_ref().filter(|_| !self.ortho_inside)?;
        let k = power_of_two(scale / cell).map(|k| k as usize).filter(|&k| k < field.levels.len() && scale == cell * (1u64 << k) as f64)?;
        let level = &field.levels[k];
        Some(BlockField { data: &level.data, dims: level.dims, origin: field.origins[k] })
    }

    /// The emission whose gain blocks take: the chosen one with attenuation along true rays,
    /// the paper's ([`Emission::Voxel`], no gain) with stored directions.
    pub(crate) fn gain_mode(&self) -> Emission {
        match (self.opts.emission, self.opts.attenuation) {
            (Emission::Chord | Emission::Facing, Attenuation::Refined | Attenuation::Oracle) => self.opts.emission,
            _ => Emission::Voxel,
        }
    }

    /// The true ray toward the viewer of a block at world point `centre`.
    #[inline]
    pub(crate) fn ray_at(&self, centre: DVec3) -> RayGeometry {
        RayGeometry::along(self.info.spacing, self.camera.toward_viewer(centre))
    }

    /// The factor on the stored emission of a block with (mean) extinction `sigma` and unit
    /// normal `normal` at world point `centre` ([`Emission`]).
    #[inline]
    pub(crate) fn emission_gain(&self, sigma: f64, centre: DVec3, normal: DVec3) -> f64 {
        match self.gain_mode() {
            Emission::Voxel | Emission::Faces => 1.0,
            mode => emission_gain(mode, sigma, self.edge, &self.ray_at(centre), || normal),
        }
    }

    /// What every block of `scale` voxels shares on the fast path: refined attenuation with
    /// the eye plane outside the volume, no lights (else None). There
    /// [`FrameContext::prepare_block`] reduces to a projection and a footprint, which
    /// [`FrameContext::fast_splat`] computes in the same arithmetic.
    pub(crate) fn fast_level(&self, scale: f64) -> Option<FastLevel> {
        if self.opts.lighting.is_lit() || self.refined.is_none() || self.ortho_inside {
            return None;
        }
        let v = kernel_variances(self.info, self.opts, scale);
        let edge = self.edge * scale;
        let shape = power_of_two(scale).and_then(|l| self.ortho_shapes.get(l as usize)).copied();
        if shape.is_none() && !self.camera.is_perspective() {
            return None;
        }
        let fixed = (!self.camera.is_perspective()).then(|| RayGeometry::along(self.info.spacing, -self.camera.forward));
        Some(FastLevel { v, reach: CUTOFF * v[0].max(v[1]).max(v[2]).sqrt(), cross: edge * edge, shape, gain: (self.gain_mode(), fixed) })
    }

    /// A block of `level`'s at world point `centre`, as [`FrameContext::prepare_block`] would
    /// splat it.
    #[inline]
    pub(crate) fn fast_splat(&self, level: &FastLevel, centre: DVec3, tile_shape: Option<Shape>) -> FastSplat {
        let cam = self.camera;
        // The level's shape, else (perspective) the block's tile's, else the Jacobian from
        // the projection's own offset and depth.
        let ((px, py, z), shape) = match level.shape.or(tile_shape) {
            Some(sh) => (cam.project(centre), Ok(sh)),
            None => {
                let (at, j) = cam.project_with_jacobian(centre);
                (at, Err(j))
            }
        };
        if z <= 1e-9 * self.info.min_spacing() {
            return FastSplat::Off;
        }
        if cam.is_perspective() && z < NEAR_REACHES * level.reach {
            return FastSplat::General;
        }
        let shape = shape.unwrap_or_else(|j| Shape::of(cov_through(j, level.v)));
        let footprint = Footprint::at(px, py, shape);
        if !footprint.touches(cam.width, cam.height) {
            return FastSplat::Off;
        }
        let k = cam.scale_at(z);
        FastSplat::Screen(footprint, level.cross * k * k)
    }

    /// The footprint shape the blocks of `scale` voxels in shape tile `tile` share under
    /// perspective (see [`SHAPE_TILE`]), or None where each takes its own: orthographic (one
    /// shape a level), [`SplatOptions::exact_shapes`], or a tile too near the eye for its
    /// Jacobian to stand for its blocks'.
    pub(crate) fn tile_shape(&self, tile: [usize; 3], scale: f64) -> Option<Shape> {
        let cam = self.camera;
        if !cam.is_perspective() || self.opts.exact_shapes {
            return None;
        }
        let info = self.info;
        let half = SHAPE_TILE as f64 * 0.5;
        let c = DVec3::new(
            info.origin[0] + (tile[0] as f64 * SHAPE_TILE as f64 + half) * scale * info.spacing[0],
            info.origin[1] + (tile[1] as f64 * SHAPE_TILE as f64 + half) * scale * info.spacing[1],
            info.origin[2] + (tile[2] as f64 * SHAPE_TILE as f64 + half) * scale * info.spacing[2],
        );
        let reach = half * scale * DVec3::from_array(info.spacing).length();
        let ((_, _, z), j) = cam.project_with_jacobian(c);
        (z * SHAPE_TILE_SPREAD >= reach).then(|| Shape::of(cov_through(j, kernel_variances(info, self.opts, scale))))
    }

    /// Everything about active voxel `r` that a splatter needs this frame, or None if it
    /// cannot reach the image (behind the eye, footprint off-screen).
    #[inline]
    pub(crate) fn prepare(&self, fv: &FreeVoxels, r: usize) -> Option<VoxelSplat> {
        let c = fv.coord(r);
        let n = fv.normal[r];
        let col = fv.colour[r];
        let block = Block {
            centre: DVec3::new(c[0] as f64 + 0.5, c[1] as f64 + 0.5, c[2] as f64 + 0.5),
            scale: 1.0,
            colour: [col[0] as f64, col[1] as f64, col[2] as f64],
            alpha: -(-(fv.sigma[r] as f64) * self.edge).exp_m1(),
            sigma: fv.sigma[r] as f64,
            normal: DVec3::new(n[0] as f64, n[1] as f64, n[2] as f64),
            view_tau: None,
        };
        let grid = &fv.sigma_grid;
        let info = self.info;
        let oracle = |p: DVec3, dir: DVec3, max_len: f64| tau_marched(grid, info, p, dir, max_len);
        let oracle: Option<&dyn Fn(DVec3, DVec3, f64) -> f64> = match self.opts.attenuation {
            Attenuation::Oracle => Some(&oracle),
            Attenuation::Lattice(_) | Attenuation::Refined => None,
        };
        self.prepare_block(&block, &|d| fv.tau[d][r] as f64, oracle)
    }

    /// The splat of one block of any level: `tau(d)` gives its stored optical depth toward
    /// lattice direction `d`; `oracle(p, dir, max_len)`, when given, marches the optical depth
    /// along the true direction instead (from index-space point `p`, unit index direction).
    #[inline]
    pub(crate) fn prepare_block(&self, b: &Block, tau: &dyn Fn(usize) -> f64, oracle: Option<&dyn Fn(DVec3, DVec3, f64) -> f64>) -> Option<VoxelSplat> {
        let info = self.info;
        let centre = DVec3::new(
            info.origin[0] + b.centre.x * info.spacing[0],
            info.origin[1] + b.centre.y * info.spacing[1],
            info.origin[2] + b.centre.z * info.spacing[2],
        );
        let cam = self.camera;
        let (px, py, z) = cam.project(centre);
        if z <= 1e-9 * info.min_spacing() {
            return None; // behind the eye
        }
        let v = kernel_variances(info, self.opts, b.scale);
        let reach = CUTOFF * v[0].max(v[1]).max(v[2]).sqrt();
        // Near the eye (the kernel spans more than about 8 degrees) the projection is not
        // linear over the kernel: integrate along each pixel's ray instead.
        let near = cam.is_perspective() && z < NEAR_REACHES * reach;
        let screen_kernel = if near {
            None
        } else {
            // Orthographic: one shape per level, computed once a frame; perspective: the
            // block's tile's, or its own.
            let shape = match power_of_two(b.scale).and_then(|l| self.ortho_shapes.get(l as usize)) {
                Some(sh) => *sh,
                None => {
                    let g = [b.centre.x, b.centre.y, b.centre.z].map(|x| (x / b.scale).floor().max(0.0) as usize);
                    self.tile_shape(tile_of(g), b.scale).unwrap_or_else(|| Shape::of(screen_cov(cam, centre, v)))
                }
            };
            let footprint = Footprint::at(px, py, shape);
            if !footprint.touches(cam.width, cam.height) {
                return None;
            }
            Some(footprint)
        };
        let rect = if near { Some(near_rect(cam, centre, reach)?) } else { None };
        let (view_dir, fixed_w) = match &self.fixed_view {
            Some((d, w)) => (*d, Some(*w)),
            None => (to_index_dir(info, cam.toward_viewer(centre)), None),
        };
        // The stored directions' weights, looked up only where they are used.
        let view_w = || {
            fixed_w.unwrap_or_else(|| {
                let lookup = match self.opts.attenuation {
                    Attenuation::Lattice(l) => l,
                    Attenuation::Oracle | Attenuation::Refined => Lookup::Nearest,
                };
                self.set.lookup(view_dir, lookup)
            })
        };
        // Faces: the light leaves through the three faces toward the viewer, each with the
        // transmittance from its centre.
        let faces = match oracle {
            Some(march) if self.opts.emission == Emission::Faces => {
                let step = view_dir / view_dir.x.abs().max(view_dir.y.abs()).max(view_dir.z.abs()) * b.scale;
                let max_len = if cam.is_perspective() { (cam.eye - centre).length() } else { z };
                front_faces(info, b.centre, b.scale, view_dir, step, cam.toward_viewer(centre).normalize(), |p| march(p, view_dir, max_len))
            }
            _ => None,
        };
        let tau_view = match (oracle, &self.refined) {
            (None, Some((field, cell))) => {
                let t = b.view_tau.unwrap_or_else(|| field.sample(fine_sample_point(b.centre, b.scale, *cell, view_dir), b.scale, *cell) + self.own_view_tau(b.sigma, b.scale, centre));
                if self.ortho_inside {
                    // Subtract what lies beyond the eye plane, if the plane point is inside.
                    let q = to_index_pos(info, centre - cam.forward * z);
                    let inside = (0..3).all(|a| q[a] >= 0.0 && q[a] <= info.dims[a] as f64);
                    if inside { (t - field.levels[0].sample(q / *cell)).max(0.0) } else { t }
                } else {
                    t
                }
            }
            (None, None) => {
                let view_w = view_w();
                let t = view_w.tau(tau);
                match (&self.eye_tau, &self.near_map) {
                    (Some(eye), _) => (t - view_w.tau(|d| eye[d])).max(0.0),
                    (None, Some(map)) => (t - view_w.tau(|d| map.sample(d, px, py))).max(0.0),
                    (None, None) => t,
                }
            }
            (Some(march), _) => match faces {
                // Faces: their mean transmittance's depth, marched already.
                Some((t, _)) => t,
                None => {
                    // To the eye (perspective) or the eye plane (orthographic).
                    let max_len = if cam.is_perspective() { (cam.eye - centre).length() } else { z };
                    march(b.centre, view_dir, max_len)
                }
            },
        };
        let edge = self.edge * b.scale;
        let cross = edge * edge;
        let kernel = match (screen_kernel, rect) {
            (Some(footprint), _) => {
                let scale = cam.scale_at(z);
                Kernel::Screen { footprint, area: cross * scale * scale }
            }
            (None, Some(rect)) => Kernel::Ray(RayKernel {
                centre: centre - cam.eye,
                inv_cov: DMat3::from_diagonal(DVec3::new(1.0 / v[0], 1.0 / v[1], 1.0 / v[2])),
                norm: cross / ((std::f64::consts::TAU).powf(1.5) * (v[0] * v[1] * v[2]).sqrt()),
                rect,
                basis: [cam.forward, cam.right, cam.up],
                focal: cam.focal(),
                size: (cam.width, cam.height),
            }),
            (None, None) => unreachable!("a kernel is either projected or ray-space"),
        };
        let colour = if self.opts.lighting.is_lit() {
            self.opts.lighting.shade(b.colour, b.normal, |li| {
                let t = match (oracle, self.refined_lights.get(li), &self.refined) {
                    (Some(march), _, _) => march(b.centre, self.light_index_dir[li], f64::INFINITY),
                    (None, Some(field), Some((_, cell))) => field.sample(fine_sample_point(b.centre, b.scale, *cell, self.light_index_dir[li]), b.scale, *cell) + self.own_light_tau(li, b.sigma, b.scale),
                    (None, _, _) => self.light_weights[li].tau(tau),
                };
                (-t).exp()
            })
        } else {
            b.colour
        };
        let gain = match faces {
            Some((_, projected)) => faces_gain(b.sigma, self.edge, projected),
            None => self.emission_gain(b.sigma, centre, b.normal),
        };
        Some(VoxelSplat { kernel, colour, alpha: b.alpha, gain, tau_view, depth: z })
    }

    /// The lattice directions the view looks up for a block at world point `p`.
    pub(crate) fn view_directions_at(&self, p: DVec3, out: &mut Vec<usize>) {
        let view = match &self.fixed_view {
            Some((_, w)) => *w,
            None => self.set.lookup(to_index_dir(self.info, self.camera.toward_viewer(p)), self.lookup_mode()),
        };
        for (d, _) in view.iter() {
            if !out.contains(&d) {
                out.push(d);
            }
        }
    }

    /// The lattice directions a block at world point `p` may look up (view and lights): none
    /// once refined fields stand in for them.
    pub fn directions_at(&self, p: DVec3, out: &mut Vec<usize>) {
        if self.refined.is_some() {
            return;
        }
        self.view_directions_at(p, out);
        for w in &self.light_weights {
            for (d, _) in w.iter() {
                if !out.contains(&d) {
                    out.push(d);
                }
            }
        }
    }

    /// Splats active voxel `r` of `fv` into `film`: `c * alpha * A * area`, footprint-spread.
    #[inline]
    pub(crate) fn splat_voxel(&self, fv: &FreeVoxels, r: usize, film: &mut Film, scratch: &mut crate::render::splat::Scratch) {
        if let Some(v) = self.prepare(fv, r) {
            let e = v.alpha * v.gain * (-v.tau_view).exp();
            let c = [v.colour[0] * e, v.colour[1] * e, v.colour[2] * e];
            if c[0].max(c[1]).max(c[2]) >= MIN_CONTRIBUTION {
                splat(film, &v.kernel, c, scratch);
            }
        }
    }

    /// How stored directions are looked up (the oracle uses interpolation where it needs any).
    pub(crate) fn lookup_mode(&self) -> Lookup {
        match self.opts.attenuation {
            Attenuation::Lattice(l) => l,
            Attenuation::Oracle | Attenuation::Refined => Lookup::Interpolate,
        }
    }
}

/// A block to splat: index-space centre, edge in voxels (2^level), unlit colour and opacity
/// (for packed blocks: premultiplied emission and opacity 1), unit normal or zero.
#[derive(Clone, Copy, Debug)]
pub struct Block {
    /// Index-space centre (voxels).
    pub centre: DVec3,
    /// Edge in voxels (2^level).
    pub scale: f64,
    /// Unlit colour (packed blocks: premultiplied emission).
    pub colour: [f64; 3],
    /// Opacity (packed blocks: 1).
    pub alpha: f64,
    /// Extinction (per world length; for a coarser block the mean of its voxels').
    pub sigma: f64,
    /// Unit normal, or zero.
    pub normal: DVec3,
    /// The refined optical depth toward the viewer, when the caller already has it (the value
    /// `refined_view_tau` gives).
    pub view_tau: Option<f64>,
}

/// One voxel's terms for one frame.
#[derive(Clone, Copy, Debug)]
pub struct VoxelSplat {
    /// Coverage of each pixel; sums to the voxel's cross-section in pixels^2.
    pub kernel: Kernel,
    /// Lit colour.
    pub colour: [f64; 3],
    /// Opacity over the voxel's length along the view.
    pub alpha: f64,
    /// The factor on the block's emission, `alpha` included ([`Emission`]).
    pub gain: f64,
    /// Optical depth toward the eye.
    pub tau_view: f64,
    /// Distance along the viewing direction.
    pub depth: f64,
}

#[cfg(test)]
mod tests;
