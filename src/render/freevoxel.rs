//! The FreeVoxel splatting renderer over level 0 in memory (DESIGN 2).
//!
//! Every voxel's contribution `c_v * alpha_v * A_v(d) * kernel` is computed from the voxel
//! alone, so workers take chunks of voxels in whatever order they get them, splat into private
//! fixed-point films, and the films are summed: the same bytes for any order and thread count.
//!
//! Voxel contribution, generalised to anisotropic spacing: a voxel of volume `V` counts as a
//! cube of edge `s = V^(1/3)`, so `alpha_v = 1 - exp(-sigma_v s)` and its footprint integrates
//! to `s^2` (for cubic voxels exactly DESIGN 2). This keeps the thin-medium limit exact
//! (`sigma V` per voxel, whatever the view), is continuous in the view direction, and is the
//! same for every view, so a packed file can store it. For dense media off the axes that
//! emission does not match the true-ray depths' steps: [`Emission`] gives the measured bias
//! and the chord and facing alternatives.

use super::camera::Camera;
use super::light::Lighting;
use super::splat::{splat, Film, Footprint, Kernel, RayKernel, Shape, CUTOFF};
use crate::model::attenuation::FreeVoxels;
use crate::model::directions::{DirectionWeights, Lookup, Set};
use crate::model::volume::VolumeInfo;
use glam::{DMat3, DVec3};
use std::sync::atomic::{AtomicUsize, Ordering};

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

#[derive(Clone, Debug)]
pub struct SplatOptions {
    pub attenuation: Attenuation,
    /// Standard deviation of a voxel's 3-D Gaussian, in voxel spacings per axis.
    pub kernel_sigma: f64,
    pub lighting: Lighting,
    pub threads: usize,
    /// Perspective: every block takes the footprint shape of its own centre's Jacobian,
    /// instead of sharing its shape tile's (see [`SHAPE_TILE`]). The twin that bounds the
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

/// A block's emission toward the viewer, for the attenuation computed along the true ray
/// (refined and oracle; stored lattice directions always take the paper's).
///
/// DESIGN 2 gives a voxel `c (1 - exp(-sigma s))`, its opacity over one edge, attenuated by the
/// optical depth of what lies in front of it. The true-ray depths count extinction one step
/// of the dominant axis at a time, of world length `l = s / max|d|` for a cubic voxel (longer
/// than `s` off the axes), and a pixel's ray meets a layer of voxels `s` thick every such
/// step. Per unit of image area a layer holds `l / s^3` voxels of footprint `s^2`: it adds
/// `(l / s) E exp(-sigma l k)` behind `k` layers, and a uniform medium sums to
/// `(l / s) E / (1 - exp(-sigma l))`, the ray-cast `1` only if `E = (s / l) (1 - exp(-sigma
/// l))`. The paper's `E` is that only along an axis (`l = s`) or for thin media; elsewhere it
/// is too bright by `(l / s) (1 - exp(-sigma s)) / (1 - exp(-sigma l))`: for `sigma s = 0.92`
/// (opacity 0.6 a voxel), 9% at azimuth 30, elevation 20, 16% at 45 degrees about an axis and
/// 30% along a diagonal (a uniform cube, measured against the reference ray caster).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Emission {
    /// The paper's: `c (1 - exp(-sigma s))` a voxel, the same for every view.
    Voxel,
    /// Scaled by [`chord_gain`] to `c (s / l) (1 - exp(-sigma l))`: a uniform medium seen
    /// through the faces across the dominant axis equals the ray-cast image from every
    /// direction. It is darker than the paper's where the light leaves through other faces,
    /// whose layers the ray crosses over longer steps than `l`: a uniform cube at 30,20 is
    /// right on its face across the dominant axis (9% too bright before) and 8 to 9% darker
    /// than before on the other two (already 7 and 18% too dark). A coarser block takes the
    /// gain of a voxel of its mean extinction: its depths, read from the coarser field, already
    /// hold its voxels' shading of each other.
    Chord,
    /// The light of a block leaves through its three faces toward the viewer: each face's
    /// share (its projected area) with the transmittance from its centre (three depths a
    /// block, marched by the oracle), and the block's
    /// opacity over its mean chord `V / P` (`P` its projected area), scaled by `P / s^2`.
    /// With exact depths, an opaque uniform medium comes out exact through any face and a
    /// translucent one within 2% through the faces across the dominant axis (the layer model
    /// of [`Emission`]); the oracle's depths, marched through trilinear extinction, blur sharp
    /// faces by half a voxel. A diagnostic of the oracle (`--method oracle`) alone: depths
    /// sampled between the refined field's cells blur shadow edges, and cost the pelvis 3.4
    /// dB against the paper's emission where the oracle's marched ones cost 0.4 (BENCHMARKS).
    Faces,
    /// The layer model's exact emission for the faces the block's surface faces, held at the
    /// paper's: the light of a surface with unit normal `n` leaves by the faces of its voxels'
    /// staircase, those across axis `f` a share `w_f = |n_f| |d_f|` of its projected area.
    /// Through faces across `f`, whose layers are `l_f = s_f / |d_f|` apart along the ray, a
    /// uniform medium is exact for `E_f = (s / l_f) (1 - exp(-sigma l_f)) exp(sigma (l_f - l)
    /// / 2)` (`l` the dominant axis's step, so `E_a` is chord's). `E_f` grows with `l_f`, past
    /// the paper's `1 - exp(-sigma s)` off the dominant axis, and there it overshoots on thin
    /// structures (bonsai at 90,20: -2.3 dB), so each face but the dominant axis's takes
    /// `min(E_f, paper's)`. The gain is the `w_f`-weighted mean of `E_a / (1 - exp(-sigma s))`
    /// and the others' `min(E_f / (1 - exp(-sigma s)), 1)`; chord's where the block is flat
    /// (zero normal). It reads the blocks' normals.
    Facing,
}

/// The true ray of a block toward the viewer, as the emission gains use it.
#[derive(Clone, Copy, Debug)]
pub struct RayGeometry {
    /// Unit world direction toward the viewer.
    pub toward: DVec3,
    /// The dominant index axis (the refined sweep's slice axis).
    pub axis: usize,
    /// World length of one step of it (one voxel along the axis).
    pub step: f64,
    /// Per axis, the world length along the ray between planes of voxels across it (infinite
    /// where the ray runs along them).
    pub layers: [f64; 3],
}

impl RayGeometry {
    /// Along world direction `w` (any length), for voxel spacing `spacing`.
    #[inline]
    pub fn along(spacing: [f64; 3], w: DVec3) -> RayGeometry {
        let r = [w.x.abs() / spacing[0], w.y.abs() / spacing[1], w.z.abs() / spacing[2]];
        // The sweep's own choice of axis, ties included.
        let axis = crate::model::refine::slice_axis(DVec3::from_array(r));
        let len = w.length();
        RayGeometry { toward: w / len, axis, step: len / r[axis], layers: r.map(|r| len / r) }
    }
}

/// The factor `emission` ([`Emission::Chord`] or [`Emission::Facing`]; 1 for the others)
/// applies to the stored emission of a block of (mean) extinction `sigma` and unit normal
/// `normal` (world; zero if flat), voxels of edge `edge`, seen along `ray`.
#[inline]
pub fn emission_gain(emission: Emission, sigma: f64, edge: f64, ray: &RayGeometry, normal: impl FnOnce() -> DVec3) -> f64 {
    match emission {
        Emission::Voxel | Emission::Faces => 1.0,
        Emission::Chord => chord_gain(sigma, edge, ray.step),
        Emission::Facing => facing_gain(&face_gains(sigma, edge, ray), ray, normal()),
    }
}

/// [`Emission::Facing`]'s gain per face axis for extinction `sigma`: the dominant axis's
/// [`chord_gain`], the others' [`layer_gain`] held at 1 (the paper's).
#[inline]
pub fn face_gains(sigma: f64, edge: f64, ray: &RayGeometry) -> [f64; 3] {
    let mut g = [0.0; 3];
    for (f, g) in g.iter_mut().enumerate() {
        let gain = layer_gain(sigma, edge, ray.layers[f], ray.step);
        *g = if f == ray.axis { gain } else { gain.min(1.0) };
    }
    g
}

/// [`Emission::Facing`]'s gain from the faces' `gains` ([`face_gains`]) for a block of unit
/// normal `normal` (zero if flat: the dominant axis's, chord's).
#[inline]
pub fn facing_gain(gains: &[f64; 3], ray: &RayGeometry, normal: DVec3) -> f64 {
    let t = ray.toward;
    let w = [normal.x.abs() * t.x.abs(), normal.y.abs() * t.y.abs(), normal.z.abs() * t.z.abs()];
    let sum = w[0] + w[1] + w[2];
    if sum.is_nan() || sum <= 0.0 {
        return gains[ray.axis];
    }
    (w[0] * gains[0] + w[1] * gains[1] + w[2] * gains[2]) / sum
}

/// [`face_gains`] of the blocks of one frame's fixed ray (orthographic), kept by their
/// extinction's stored bits (a half, non-negative: 2^15 values) as first asked for: a gain
/// costs up to seven exponentials, and blocks share extinctions. The same values as computed
/// afresh.
#[derive(Default)]
pub struct GainMemo {
    gains: Vec<[f64; 3]>,
}

impl GainMemo {
    #[inline]
    fn get(&mut self, bits: u16, sigma: f64, edge: f64, ray: &RayGeometry) -> &[f64; 3] {
        if self.gains.is_empty() {
            // NaN: not computed yet (a gain never is NaN: the extinction is finite).
            self.gains = vec![[f64::NAN; 3]; 1 << 15];
        }
        // The sign bit is set only on -0, whose gains are +0's (no extinction: 1).
        let k = (bits & 0x7fff) as usize;
        if self.gains[k][0].is_nan() {
            self.gains[k] = face_gains(sigma, edge, ray);
        }
        &self.gains[k]
    }
}

/// [`Emission::Faces`] for a block at index point `centre` of `scale` voxels, looking along
/// unit index direction `view` (`step`: one step of the block's field along it) and unit
/// world direction `toward`: the optical depth standing for the block's transmittance (that
/// of its faces' mean transmittance) and its level-0 voxel's projected area (world), from
/// `depth_ahead(p)`, a depth counted from half a step ahead of `p` (as the oracle marches).
pub fn front_faces(info: &VolumeInfo, centre: DVec3, scale: f64, view: DVec3, step: DVec3, toward: DVec3, depth_ahead: impl Fn(DVec3) -> f64) -> Option<(f64, f64)> {
    let volume = info.spacing[0] * info.spacing[1] * info.spacing[2];
    let (mut projected, mut light) = (0.0, 0.0);
    for f in 0..3 {
        let area = volume / info.spacing[f] * toward[f].abs();
        if area <= 0.0 {
            continue;
        }
        let mut y = centre;
        y[f] += 0.5 * scale * view[f].signum();
        projected += area;
        light += area * (-depth_ahead(y - step * 0.5)).exp();
    }
    (projected > 0.0).then(|| (-(light / projected).ln(), projected))
}

/// [`Emission::Faces`]' factor on the stored emission (`c (1 - exp(-sigma s))` a voxel) of a
/// block of (mean) extinction `sigma`, voxels of edge `edge` and projected area `projected`:
/// `(P / s^2) (1 - exp(-sigma V / P)) / (1 - exp(-sigma s))`.
#[inline]
pub fn faces_gain(sigma: f64, edge: f64, projected: f64) -> f64 {
    let x = sigma * edge;
    if x.is_nan() || x <= 0.0 {
        return 1.0;
    }
    let chord = edge * edge * edge / projected;
    projected / (edge * edge) * (-sigma * chord).exp_m1() / (-x).exp_m1()
}

/// The factor [`Emission::Chord`] applies to the stored emission of a block of extinction
/// `sigma` (per world length; a coarser block's mean), for voxels of edge `edge` and a
/// true-ray step of world length `step` per voxel of the dominant axis:
/// `(s / l) (1 - exp(-sigma l)) / (1 - exp(-sigma s))`, 1 along an axis and in the thin limit.
#[inline]
pub fn chord_gain(sigma: f64, edge: f64, step: f64) -> f64 {
    let x = sigma * edge;
    if x.is_nan() || x <= 0.0 {
        return 1.0;
    }
    edge / step * (-sigma * step).exp_m1() / (-x).exp_m1()
}

/// `E_f / (1 - exp(-sigma s))` of [`Emission::Facing`]: the layer model's exact emission
/// through faces whose layers lie `layer` apart along the ray (`step` the dominant axis's),
/// for voxels of edge `edge` and extinction `sigma`; [`chord_gain`] when `layer == step`.
#[inline]
pub fn layer_gain(sigma: f64, edge: f64, layer: f64, step: f64) -> f64 {
    let x = sigma * edge;
    if x.is_nan() || x <= 0.0 {
        return 1.0;
    }
    if layer.is_infinite() {
        return f64::INFINITY;
    }
    edge / layer * (-sigma * layer).exp_m1() / (-x).exp_m1() * (0.5 * sigma * (layer - step)).exp()
}

/// A lattice of Gaussians of this width (in spacings) sums to a constant within 0.2%.
pub const DEFAULT_KERNEL_SIGMA: f64 = 0.6;

/// Contributions below this (in units of full intensity) are not splatted: blocks all but
/// hidden behind others, or all but transparent. A block covers at most about one unit of a
/// pixel's ray and a ray meets at most a few thousand blocks, so a pixel loses at most about
/// 4096 * 2^-30 = 2^-18 of full intensity, a quarter of one 16-bit step. The decision depends
/// on the block alone, so it does not disturb determinism.
pub const MIN_CONTRIBUTION: f64 = 1.0 / (1u64 << 30) as f64;

/// A perspective voxel nearer the eye than this many kernel reaches is splatted in ray space.
const NEAR_REACHES: f64 = 20.0;

/// Under perspective the blocks of a level share a footprint shape per tile of
/// `SHAPE_TILE^3` blocks (aligned in the level's block coordinates): the shape of the
/// Jacobian at the tile's centre, applied at each block's own projected centre with its own
/// area (so each block's energy is exactly its own). A shape costs three exponentials, a
/// division and two square roots, as much as the rest of a small splat; shared, it is
/// taken once for up to 64 blocks.
pub const SHAPE_TILE: usize = 4;

/// A tile shares one shape only when its half-diagonal is at most this share of its depth:
/// then every block's Jacobian differs from the tile centre's by at most about that much
/// relatively (the scale f/z and the skew x/z, y/z each move by at most the tile's reach over
/// its depth), and the footprint's standard deviations by as much. Nearer the eye each
/// block takes its own.
pub const SHAPE_TILE_SPREAD: f64 = 1.0 / 64.0;

/// Pixels whose rays can pass within `reach` of `centre` (the projection of the kernel's
/// bounding cube), or None if none can; the whole image when the cube holds the eye's plane.
fn near_rect(cam: &Camera, centre: DVec3, reach: f64) -> Option<(usize, usize, usize, usize)> {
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

/// Voxels per work item handed to a worker.
const CHUNK: usize = 4096;

#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error("invalid render options: {0}")]
    Invalid(String),
}

/// What every voxel of one frame shares: camera, lookups, eye and light terms.
pub struct FrameContext<'a> {
    pub camera: &'a Camera,
    pub info: &'a VolumeInfo,
    pub opts: &'a SplatOptions,
    /// The stored direction set the lattice lookups index.
    pub set: Set,
    /// Optical depth from the eye to the outside, per lattice direction, when the eye is inside.
    pub eye_tau: Option<Vec<f64>>,
    /// Per light: lattice weights of its direction (index space).
    light_weights: Vec<DirectionWeights>,
    /// Per light: unit direction toward it in index space (for the oracle).
    light_index_dir: Vec<DVec3>,
    /// Orthographic view: one lookup for all voxels.
    fixed_view: Option<(DVec3, DirectionWeights)>,
    /// The edge of a level-0 block's cube (world).
    edge: f64,
    /// View-refined optical depth: the field and its coarser levels, and the size of the
    /// field's cells in voxels.
    refined: Option<(Refined, f64)>,
    /// Per light, the refined optical depth toward it (same cells).
    refined_lights: Vec<Refined>,
    /// How each refined field (view, then lights) was swept, so that a later frame can reuse
    /// its buffer unzeroed.
    field_tags: Vec<Option<crate::model::refine::SweepTag>>,
    /// Orthographic, eye inside: optical depth from the eye plane, over the image.
    near_map: Option<NearMap>,
    ortho_inside: bool,
    /// Orthographic: the footprint shape of the blocks of each level (2^l voxels wide).
    ortho_shapes: Vec<Shape>,
}

/// A refined field with its coarser levels (for the blocks of coarser octree levels).
struct Refined {
    levels: Vec<crate::model::refine::TauField>,
}

impl Refined {
    fn new(field: crate::model::refine::TauField, sigma: &[f32], coarse_levels: usize, spans: &crate::model::refine::GridSpans) -> Refined {
        let mut levels = vec![];
        let coarse = crate::model::refine::coarsen(&field, sigma, coarse_levels, spans);
        levels.push(field);
        levels.extend(coarse);
        Refined { levels }
    }

    /// Optical depth for a block at index-space point `p` (voxels) of `scale` voxels, the
    /// field's cells being `cell` voxels: the field itself for blocks no larger than its
    /// cells, else the level whose cells are the block.
    fn sample(&self, p: DVec3, scale: f64, cell: f64) -> f64 {
        // Blocks of the field's own level (the common case) without the logarithm.
        let k = if scale <= cell { 0 } else { ((scale / cell).log2().round() as usize).min(self.levels.len() - 1) };
        self.levels[k].sample(p / (cell * (1u64 << k) as f64))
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
/// structures thinner than a cell: bonsai at level 0 on a level-1 grid, 24.9 dB without, 28.6
/// with, 37.2 on its level-0 grid.
#[inline]
pub fn fine_sample_point(p: DVec3, scale: f64, cell: f64, toward: DVec3) -> DVec3 {
    let m = toward.x.abs().max(toward.y.abs()).max(toward.z.abs());
    if scale >= cell || m.is_nan() || m == 0.0 {
        return p;
    }
    p - toward * ((cell - scale) * 0.5 / m)
}

/// A refined depth field's buffer kept from an earlier frame, with how the sweep that last
/// wrote it left it (None: unknown).
pub type SpareField = (Vec<f32>, Option<crate::model::refine::SweepTag>);

/// See [`FrameContext::fast_level`].
#[derive(Clone, Copy, Debug)]
pub struct FastLevel {
    v: [f64; 3],
    reach: f64,
    cross: f64,
    /// The footprint shape when it is the same for every block (orthographic).
    shape: Option<Shape>,
    /// The emission gain's mode ([`FrameContext::gain_mode`]) and, when the same for every
    /// block (orthographic), the ray it looks along.
    gain: (Emission, Option<RayGeometry>),
}

impl FastLevel {
    /// Whether every block of the level has the same footprint shape (orthographic), so that
    /// their weights can be kept per phase ([`crate::render::splat::PhaseWeights`]).
    #[inline]
    pub fn shares_shape(&self) -> bool {
        self.shape.is_some()
    }

    /// The emission gain of a block with extinction `stored()` (the half's bits, and its
    /// value) and normal `normal()` at world point `centre`, as
    /// [`FrameContext::emission_gain`] gives it (through `memo` where the ray is the frame's);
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
/// depth is its cell's (what [`FrameContext::refined_view_tau`] samples there), read without
/// interpolation or copy.
pub struct BlockField<'a> {
    data: &'a [f32],
    dims: [usize; 3],
}

impl BlockField<'_> {
    /// The depth of the block at `g` (block coordinates of its level); 0 past the field's end
    /// (padding blocks of a brick over the volume's edge).
    #[inline]
    pub fn at(&self, g: [usize; 3]) -> f32 {
        let d = self.dims;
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
    pub fn gather(&self, cells: impl Iterator<Item = [usize; 3]>, out: &mut Vec<f32>) {
        const AHEAD_ROWS: usize = 4;
        let d = self.dims;
        out.clear();
        out.extend(cells.map(|g| {
            if g[0] < d[0] && g[1] < d[1] && g[2] < d[2] {
                let i = g[0] + d[0] * (g[1] + d[1] * g[2]);
                prefetch(self.data.as_ptr().wrapping_add(i + AHEAD_ROWS * d[0]));
                self.data[i]
            } else {
                0.0
            }
        }));
    }
}

/// A hint to fetch the cache line at `p` (any address: a prefetch never faults).
#[inline(always)]
fn prefetch(p: *const f32) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: PREFETCHT0 reads nothing architecturally and never faults, whatever the address;
    // SSE is part of the x86-64 baseline.
    unsafe {
        std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(p as *const i8);
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = p;
}

/// Optical depth toward each looked-up lattice direction from the points of the eye plane of an
/// orthographic camera, on a coarse grid over the image (at most 33 x 33 nodes), bilinear
/// between nodes; zero where the plane lies outside the volume.
struct NearMap {
    step: f64,
    nodes: (usize, usize),
    tau: Vec<(usize, Vec<f64>)>,
}

impl NearMap {
    fn build(info: &VolumeInfo, cam: &Camera, set: Set, view: &DirectionWeights, sigma_at: &dyn Fn([usize; 3]) -> f32) -> NearMap {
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

    fn sample(&self, d: usize, px: f64, py: f64) -> f64 {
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

/// Edge of the cube a voxel counts as: the cube root of its volume.
#[inline]
pub fn voxel_edge(info: &VolumeInfo) -> f64 {
    (info.spacing[0] * info.spacing[1] * info.spacing[2]).cbrt()
}

/// World position of the centre of voxel `c`.
#[inline]
pub fn voxel_centre(info: &VolumeInfo, c: [usize; 3]) -> DVec3 {
    DVec3::new(
        info.origin[0] + (c[0] as f64 + 0.5) * info.spacing[0],
        info.origin[1] + (c[1] as f64 + 0.5) * info.spacing[1],
        info.origin[2] + (c[2] as f64 + 0.5) * info.spacing[2],
    )
}

/// The exponent `l` of `x = 2^l` (`l >= 0`), if `x` is one.
#[inline]
fn power_of_two(x: f64) -> Option<u32> {
    let bits = x.to_bits();
    (x >= 1.0 && x.is_finite() && bits & ((1u64 << 52) - 1) == 0).then(|| ((bits >> 52) - 1023) as u32)
}

/// The screen covariance (pixels^2) of a Gaussian of per-axis world variances `v` at world
/// point `p`: the camera's Jacobian applied to it.
#[inline]
fn screen_cov(cam: &Camera, p: DVec3, v: [f64; 3]) -> [f64; 3] {
    cov_through(cam.jacobian(p), v)
}

/// The screen covariance of per-axis world variances `v` through the Jacobian `j`.
#[inline]
fn cov_through(j: [DVec3; 2], v: [f64; 3]) -> [f64; 3] {
    [
        j[0].x * j[0].x * v[0] + j[0].y * j[0].y * v[1] + j[0].z * j[0].z * v[2],
        j[0].x * j[1].x * v[0] + j[0].y * j[1].y * v[1] + j[0].z * j[1].z * v[2],
        j[1].x * j[1].x * v[0] + j[1].y * j[1].y * v[1] + j[1].z * j[1].z * v[2],
    ]
}

/// Per-axis world variances of the kernel of a block `scale` voxels wide.
#[inline]
fn kernel_variances(info: &VolumeInfo, opts: &SplatOptions, scale: f64) -> [f64; 3] {
    let s = info.spacing;
    let k = opts.kernel_sigma * scale;
    [(k * s[0]).powi(2), (k * s[1]).powi(2), (k * s[2]).powi(2)]
}

/// The shape tile (see [`SHAPE_TILE`]) of the block at `g` (block coordinates of its level).
#[inline]
pub fn tile_of(g: [usize; 3]) -> [usize; 3] {
    g.map(|x| x / SHAPE_TILE)
}

/// A world direction expressed in index space (steps of one voxel per unit), normalised.
#[inline]
pub fn to_index_dir(info: &VolumeInfo, w: DVec3) -> DVec3 {
    DVec3::new(w.x / info.spacing[0], w.y / info.spacing[1], w.z / info.spacing[2]).normalize()
}

/// Index-space position of a world point.
#[inline]
pub fn to_index_pos(info: &VolumeInfo, p: DVec3) -> DVec3 {
    DVec3::new(
        (p.x - info.origin[0]) / info.spacing[0],
        (p.y - info.origin[1]) / info.spacing[1],
        (p.z - info.origin[2]) / info.spacing[2],
    )
}

pub fn eye_inside(info: &VolumeInfo, camera: &Camera) -> bool {
    let p = to_index_pos(info, camera.eye);
    (0..3).all(|a| p[a] >= 0.0 && p[a] <= info.dims[a] as f64)
}

/// Optical depth field of direction `d` of `set` at a continuous index-space point: trilinear
/// between the voxel centres around it, each marched directly through `sigma_at` in steps of
/// `d / m` (extinction interpolated where a step lands between voxels, zero outside).
pub fn tau_at_point(sigma_at: &dyn Fn([usize; 3]) -> f32, info: &VolumeInfo, p: DVec3, set: Set, d: usize) -> f64 {
    let mut base = [0usize; 3];
    let mut frac = [0f64; 3];
    for a in 0..3 {
        let g = (p[a] - 0.5).clamp(0.0, (info.dims[a] - 1) as f64);
        let i = (g.floor() as usize).min(info.dims[a].saturating_sub(2));
        base[a] = i;
        frac[a] = if info.dims[a] > 1 { g - i as f64 } else { 0.0 };
    }
    let mut acc = 0.0;
    for corner in 0..8 {
        let mut c = base;
        let mut w = 1.0;
        for a in 0..3 {
            let hi = corner >> a & 1 == 1;
            if hi {
                c[a] = (c[a] + 1).min(info.dims[a] - 1);
            }
            w *= if hi { frac[a] } else { 1.0 - frac[a] };
        }
        if w > 0.0 {
            // March from the corner voxel along d, the voxel itself excluded.
            acc += w * crate::model::attenuation::march_rational(sigma_at, info, c, set.vector(d), set.order());
        }
    }
    acc
}

/// Trilinear extinction at a continuous index-space point (clamped to the edge samples).
#[inline]
pub fn sigma_trilinear(sigma: &[f32], info: &VolumeInfo, p: DVec3) -> f64 {
    crate::model::refine::trilinear(sigma, info.dims, p)
}

/// The oracle: optical depth from index-space point `p` along unit index direction `dir`,
/// sampling extinction every voxel step of the dominant axis (on voxel centres for lattice
/// directions, where it equals the stored value), up to `max_len` world units.
pub fn tau_marched(sigma: &[f32], info: &VolumeInfo, p: DVec3, dir: DVec3, max_len: f64) -> f64 {
    let m = dir.x.abs().max(dir.y.abs()).max(dir.z.abs());
    let step = dir / m;
    let l = DVec3::new(step.x * info.spacing[0], step.y * info.spacing[1], step.z * info.spacing[2]).length();
    let n = DVec3::new(info.dims[0] as f64, info.dims[1] as f64, info.dims[2] as f64);
    let mut tau = 0.0;
    let mut k = 1.0;
    loop {
        let q = p + step * k;
        if q.x < 0.0 || q.y < 0.0 || q.z < 0.0 || q.x > n.x || q.y > n.y || q.z > n.z || k * l > max_len {
            return tau;
        }
        tau += sigma_trilinear(sigma, info, q) * l;
        k += 1.0;
    }
}

impl<'a> FrameContext<'a> {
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
        Ok(FrameContext { camera, info, opts, set, eye_tau, light_weights, light_index_dir, fixed_view, edge: voxel_edge(info), refined: None, refined_lights: Vec::new(), field_tags: Vec::new(), near_map, ortho_inside: plane_cuts, ortho_shapes })
    }

    /// Computes the view-refined fields (view and lights) from an extinction grid of `dims`
    /// cells, each `cell` voxels wide (a level of the octree), with `coarse_levels` coarser
    /// levels for blocks larger than the cells (as many as the coarsest block rendered needs:
    /// building them costs an exponential per cell, wasted at level 0).
    pub fn refine(&mut self, grid: &[f32], dims: [usize; 3], cell: f64, coarse_levels: usize) {
        self.refine_reusing(grid, dims, cell, coarse_levels, &mut Vec::new(), &crate::model::refine::GridSpans::default());
    }

    /// [`FrameContext::refine`] writing the fields into buffers of `spare` where it has them:
    /// an earlier frame's, from [`FrameContext::into_fields`], swept from this same `grid`
    /// (the caller's to ensure; else strip the tags), and `spans` the grid's (the same holds). A
    /// buffer tagged as a sweep here would leave it is used without zeroing.
    pub fn refine_reusing(&mut self, grid: &[f32], dims: [usize; 3], cell: f64, coarse_levels: usize, spare: &mut Vec<SpareField>, spans: &crate::model::refine::GridSpans) {
        use crate::model::refine::{slice_axis, sweep_toward_point_into, sweep_true_direction_reusing, Cells, SweepTag};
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
            sweep_true_direction_reusing(grid, dims, spacing, dir, cells, buf, clean, spans)
        };
        let mut tags = Vec::new();
        // Blocks read the field where their material is (and trilinearly around it), but with
        // the eye plane cutting the volume the plane's points are read too, anywhere.
        let view_cells = if self.ortho_inside { Cells::All } else { Cells::NearMaterial };
        let field = match self.fixed_view {
            Some((dir, _)) => ortho(dir, view_cells, &mut tags, spare),
            None => {
                let (buf, clean) = take(SweepTag::TowardPoint(view_cells), &mut tags, spare);
                sweep_toward_point_into(grid, dims, spacing, to_index_pos(self.info, self.camera.eye) / cell, view_cells, buf, clean, spans)
            }
        };
        self.refined = Some((Refined::new(field, grid, coarse_levels, spans), cell));
        self.refined_lights = self.light_index_dir.iter().map(|&d| Refined::new(ortho(d, Cells::NearMaterial, &mut tags, spare), grid, coarse_levels, spans)).collect();
        self.field_tags = tags;
    }

    /// The finest level of each refined field (view, then lights) with how it was swept, for a
    /// later frame's [`FrameContext::refine_reusing`] from the same grid.
    pub fn into_fields(self) -> Vec<SpareField> {
        // The coarser levels' buffers go back to the sweeps' pool.
        let fields = self.refined.into_iter().map(|(r, _)| r).chain(self.refined_lights).filter_map(|r| {
            let mut levels = r.levels.into_iter();
            let first = levels.next();
            levels.for_each(crate::model::refine::recycle_field);
            first
        });
        let fields = fields.map(|f| f.data);
        fields.zip(self.field_tags).collect()
    }

    /// The view's refined optical depth at a block (index-space centre, `scale` voxels), where
    /// it is a bound on what lies between the block and the viewer: with refined attenuation,
    /// and not when the eye plane cuts the volume (there the depth is reduced per block).
    #[inline]
    pub fn refined_view_tau(&self, centre: DVec3, scale: f64) -> Option<f64> {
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

    /// [`FrameContext::refined_view_tau`] for the blocks of `scale` voxels read straight from
    /// the field's cells, when those blocks sit on the cells of one of its levels (else None;
    /// and None with the eye plane cutting the volume, where the depth is reduced per block).
    pub fn refined_block_field(&self, scale: f64) -> Option<BlockField<'_>> {
        let (field, cell) = self.refined.as_ref().filter(|_| !self.ortho_inside)?;
        let k = power_of_two(scale / cell).map(|k| k as usize).filter(|&k| k < field.levels.len() && scale == cell * (1u64 << k) as f64)?;
        let level = &field.levels[k];
        Some(BlockField { data: &level.data, dims: level.dims })
    }

    /// The emission whose gain blocks take: the chosen one with attenuation along true rays,
    /// the paper's ([`Emission::Voxel`], no gain) with stored directions.
    pub fn gain_mode(&self) -> Emission {
        match (self.opts.emission, self.opts.attenuation) {
            (Emission::Chord | Emission::Facing, Attenuation::Refined | Attenuation::Oracle) => self.opts.emission,
            _ => Emission::Voxel,
        }
    }

    /// The true ray toward the viewer of a block at world point `centre`.
    #[inline]
    pub fn ray_at(&self, centre: DVec3) -> RayGeometry {
        RayGeometry::along(self.info.spacing, self.camera.toward_viewer(centre))
    }

    /// The factor on the stored emission of a block with (mean) extinction `sigma` and unit
    /// normal `normal` at world point `centre` ([`Emission`]).
    #[inline]
    pub fn emission_gain(&self, sigma: f64, centre: DVec3, normal: DVec3) -> f64 {
        match self.gain_mode() {
            Emission::Voxel | Emission::Faces => 1.0,
            mode => emission_gain(mode, sigma, self.edge, &self.ray_at(centre), || normal),
        }
    }

    /// What every block of `scale` voxels shares on the fast path: refined attenuation with
    /// the eye plane outside the volume, no lights (else None). There
    /// [`FrameContext::prepare_block`] reduces to a projection and a footprint, which
    /// [`FrameContext::fast_splat`] computes in the same arithmetic.
    pub fn fast_level(&self, scale: f64) -> Option<FastLevel> {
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
    pub fn fast_splat(&self, level: &FastLevel, centre: DVec3, tile_shape: Option<Shape>) -> FastSplat {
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
    pub fn tile_shape(&self, tile: [usize; 3], scale: f64) -> Option<Shape> {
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
    pub fn prepare(&self, fv: &FreeVoxels, r: usize) -> Option<VoxelSplat> {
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
    pub fn prepare_block(&self, b: &Block, tau: &dyn Fn(usize) -> f64, oracle: Option<&dyn Fn(DVec3, DVec3, f64) -> f64>) -> Option<VoxelSplat> {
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
                let t = b.view_tau.unwrap_or_else(|| field.sample(fine_sample_point(b.centre, b.scale, *cell, view_dir), b.scale, *cell));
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
                    (None, Some(field), Some((_, cell))) => field.sample(fine_sample_point(b.centre, b.scale, *cell, self.light_index_dir[li]), b.scale, *cell),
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
    pub fn view_directions_at(&self, p: DVec3, out: &mut Vec<usize>) {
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
    pub fn splat_voxel(&self, fv: &FreeVoxels, r: usize, film: &mut Film, scratch: &mut crate::render::splat::Scratch) {
        if let Some(v) = self.prepare(fv, r) {
            let e = v.alpha * v.gain * (-v.tau_view).exp();
            let c = [v.colour[0] * e, v.colour[1] * e, v.colour[2] * e];
            if c[0].max(c[1]).max(c[2]) >= MIN_CONTRIBUTION {
                splat(film, &v.kernel, c, scratch);
            }
        }
    }

    /// How stored directions are looked up (the oracle uses interpolation where it needs any).
    fn lookup_mode(&self) -> Lookup {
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
    pub centre: DVec3,
    pub scale: f64,
    pub colour: [f64; 3],
    pub alpha: f64,
    /// Extinction (per world length; for a coarser block the mean of its voxels').
    pub sigma: f64,
    pub normal: DVec3,
    /// The refined optical depth toward the viewer, when the caller already has it (the value
    /// [`FrameContext::refined_view_tau`] gives).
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

/// Renders level 0 in memory. `order`, if given, is the sequence of active-voxel ranks to
/// splat (any permutation, for testing order independence); otherwise rank order.
pub fn render(fv: &FreeVoxels, camera: &Camera, opts: &SplatOptions, order: Option<&[u32]>) -> Result<Film, RenderError> {
    let ctx = FrameContext::new(fv, camera, opts)?;
    let n = order.map_or(fv.len(), |o| o.len());
    let threads = if opts.threads == 0 { rayon::current_num_threads() } else { opts.threads };
    let next = AtomicUsize::new(0);
    let work = |film: &mut Film| {
        let mut scratch = crate::render::splat::Scratch::default();
        loop {
            let start = next.fetch_add(CHUNK, Ordering::Relaxed);
            if start >= n {
                break;
            }
            for i in start..(start + CHUNK).min(n) {
                let r = order.map_or(i, |o| o[i] as usize);
                ctx.splat_voxel(fv, r, film, &mut scratch);
            }
        }
    };
    let mut films: Vec<Film> = (0..threads.max(1)).map(|_| Film::new(camera.width, camera.height)).collect();
    std::thread::scope(|s| {
        for film in films.iter_mut() {
            s.spawn(|| work(film));
        }
    });
    let mut out = films.pop().expect("at least one film");
    for f in &films {
        out.merge(f);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_gathered_block_field_reads_what_reading_cell_by_cell_does() {
        // Cells inside, on the edges and past the end of every axis (padding blocks), in a
        // brick's order and in a scattered one.
        let dims = [7, 5, 4];
        let data: Vec<f32> = (0..7 * 5 * 4).map(|i| (i as f32 * 0.37).sin() + 1.5).collect();
        let field = BlockField { data: &data, dims };
        let brick: Vec<[usize; 3]> = (0..8).flat_map(|z| (0..8).flat_map(move |y| (0..8).map(move |x| [x, y, z]))).collect();
        let scattered: Vec<[usize; 3]> = (0..200).map(|i| [(i * 7) % 9, (i * 3) % 6, (i * 5) % 5]).collect();
        for cells in [brick, scattered] {
            let mut got = vec![f32::NAN; 3];
            field.gather(cells.iter().copied(), &mut got);
            let want: Vec<u32> = cells.iter().map(|&g| field.at(g).to_bits()).collect();
            assert_eq!(got.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), want);
        }
    }

    #[test]
    fn finer_blocks_read_a_coarse_field_half_a_step_behind_and_see_the_shadow_of_their_own_cell() {
        // A dense sheet one voxel thick in front of fainter material, seen obliquely: the depth
        // of each material voxel swept on the voxels is the truth; swept on cells of 2 voxels
        // (the mean extinction of 8) and read at the voxel's own point, it misses part of the
        // sheet in front of it within its cell; read half a step behind, the mean error is
        // smaller (by about a sixth here: the coarse cells still smear the sheet).
        let n = 32;
        let mut sigma = vec![0f32; n * n * n];
        let at = |x: usize, y: usize, z: usize| x + n * (y + n * z);
        for z in 4..28 {
            for y in 4..28 {
                sigma[at(11, y, z)] = 3.0;
                for x in 12..16 {
                    sigma[at(x, y, z)] = 0.2;
                }
            }
        }
        let m = n / 2;
        let mut coarse = vec![0f32; m * m * m];
        for z in 0..n {
            for y in 0..n {
                for x in 0..n {
                    coarse[x / 2 + m * (y / 2 + m * (z / 2))] += sigma[at(x, y, z)] / 8.0;
                }
            }
        }
        for toward in [DVec3::new(-1.0, 0.3, 0.2), DVec3::new(-1.0, -0.6, 0.5), DVec3::new(-0.7, 0.7, 0.1)] {
            let toward = toward.normalize();
            let fine = crate::model::refine::sweep_true_direction(&sigma, [n; 3], [1.0; 3], toward);
            let field = crate::model::refine::sweep_true_direction(&coarse, [m; 3], [2.0; 3], toward);
            let (mut plain, mut shifted, mut count) = (0.0, 0.0, 0);
            for z in 8..24 {
                for y in 8..24 {
                    for x in 11..16 {
                        let p = DVec3::new(x as f64 + 0.5, y as f64 + 0.5, z as f64 + 0.5);
                        let truth = fine.data[at(x, y, z)] as f64;
                        plain += (field.sample(p / 2.0) - truth).abs();
                        shifted += (field.sample(fine_sample_point(p, 1.0, 2.0, toward) / 2.0) - truth).abs();
                        count += 1;
                    }
                }
            }
            let (plain, shifted) = (plain / count as f64, shifted / count as f64);
            assert!(shifted < 0.9 * plain, "{toward}: mean error {shifted} shifted against {plain}");
        }
        // Blocks of the cells' size or coarser read their own point.
        let p = DVec3::new(3.5, 2.5, 1.5);
        assert_eq!(fine_sample_point(p, 2.0, 2.0, DVec3::X), p);
        assert_eq!(fine_sample_point(p, 4.0, 2.0, DVec3::X), p);
        assert_eq!(fine_sample_point(p, 1.0, 2.0, DVec3::ZERO), p);
    }

    #[test]
    fn the_chord_gain_is_one_along_an_axis_and_for_thin_media_and_is_the_step_s_opacity() {
        // Steps: an axis, a face diagonal, the body diagonal; anisotropic spacing takes the
        // dominant axis in index space.
        let step = |spacing, w| RayGeometry::along(spacing, w).step;
        let iso = [1.0; 3];
        assert!((step(iso, DVec3::Z) - 1.0).abs() < 1e-12);
        assert!((step(iso, DVec3::new(1.0, 0.0, -1.0)) - 2f64.sqrt()).abs() < 1e-12);
        assert!((step(iso, DVec3::new(2.0, 2.0, 2.0)) - 3f64.sqrt()).abs() < 1e-12);
        // World (1, 1, 0) with x spacing 2: index (0.5, 1, 0), a step of one y voxel.
        assert!((step([2.0, 1.0, 1.0], DVec3::new(1.0, 1.0, 0.0)) - 2f64.sqrt()).abs() < 1e-12);
        for edge in [0.5, 1.0, 2.0] {
            assert_eq!(chord_gain(1.3 / edge, edge, edge), 1.0);
            assert_eq!(chord_gain(0.0, edge, 1.7 * edge), 1.0);
            assert!((chord_gain(1e-9, edge, 1.7 * edge) - 1.0).abs() < 1e-8);
            for sigma_s in [0.1, 0.9, 4.0] {
                let (sigma, l) = (sigma_s / edge, 1.4 * edge);
                let g = chord_gain(sigma, edge, l);
                let want = (edge / l) * (1.0 - (-sigma * l).exp()) / (1.0 - (-sigma * edge).exp());
                assert!((g - want).abs() < 1e-12 && g < 1.0, "{g} vs {want}");
            }
        }
    }

    #[test]
    fn the_facing_gain_is_chord_s_through_the_dominant_faces_and_none_through_the_others() {
        let spacing = [1.0; 3];
        // Toward the viewer mostly along z: z dominant.
        let ray = RayGeometry::along(spacing, DVec3::new(0.5, 0.3, 0.8));
        assert_eq!(ray.axis, 2);
        assert!((ray.toward.length() - 1.0).abs() < 1e-12 && (ray.step - DVec3::new(0.5, 0.3, 0.8).length() / 0.8).abs() < 1e-12);
        // Dense (sigma s = 2): across x the layer model's value passes the paper's.
        let (sigma, edge) = (2.0, 1.0);
        let chord = emission_gain(Emission::Chord, sigma, edge, &ray, || DVec3::ZERO);
        assert!(chord < 0.97 && chord == chord_gain(sigma, edge, ray.step));
        let facing = |n: DVec3| emission_gain(Emission::Facing, sigma, edge, &ray, || n);
        assert!((facing(DVec3::Z) - chord).abs() < 1e-15);
        assert!((facing(-DVec3::Z) - chord).abs() < 1e-15);
        assert_eq!(facing(DVec3::ZERO), chord);
        // Across x the layers lie 1.6 steps apart: the layer model's value is over the
        // paper's, which it keeps; thinner, it is under it, and taken.
        assert!(layer_gain(sigma, edge, ray.layers[0], ray.step) > 1.0);
        let thin = layer_gain(0.9, edge, ray.layers[0], ray.step);
        assert!(thin < 1.0 && (emission_gain(Emission::Facing, 0.9, edge, &ray, || DVec3::X) - thin).abs() < 1e-15);
        assert_eq!(facing(DVec3::X), 1.0);
        // Half the projected staircase across z: halfway.
        let n = DVec3::new(0.8 / 0.5, 0.0, 1.0).normalize();
        assert!((facing(n) - (1.0 + chord) / 2.0).abs() < 1e-12);
        // A tie (45 degrees about y): both faces are the dominant axis's.
        let tie = RayGeometry::along(spacing, DVec3::new(1.0, 0.0, 1.0));
        let chord = chord_gain(sigma, edge, tie.step);
        for n in [DVec3::X, DVec3::Z, DVec3::new(1.0, 0.0, 1.0).normalize()] {
            assert!((emission_gain(Emission::Facing, sigma, edge, &tie, || n) - chord).abs() < 1e-12);
        }
        assert_eq!(layer_gain(sigma, edge, f64::INFINITY, 1.0), f64::INFINITY);
        // Thin slices along the view (anisotropic): the dominant axis's step is shorter than
        // the voxel's edge and chord brightens; facing keeps it unheld there.
        let thin = RayGeometry::along([1.0, 1.0, 0.25], DVec3::new(0.3, 0.2, 1.0));
        let edge = 0.25f64.cbrt();
        assert!(thin.axis == 2 && thin.step < edge);
        let chord = chord_gain(sigma, edge, thin.step);
        assert!(chord > 1.0 && (emission_gain(Emission::Facing, sigma, edge, &thin, || DVec3::Z) - chord).abs() < 1e-12);
        for mode in [Emission::Voxel, Emission::Faces] {
            assert_eq!(emission_gain(mode, sigma, edge, &ray, || DVec3::Z), 1.0);
        }
    }

    #[test]
    fn powers_of_two_are_recognised_and_nothing_else() {
        assert_eq!([1.0, 2.0, 4.0, 1024.0, 2f64.powi(40)].map(power_of_two), [Some(0), Some(1), Some(2), Some(10), Some(40)]);
        assert!([0.5, 3.0, 0.0, -2.0, 1.5, f64::INFINITY, f64::NAN].iter().all(|&x| power_of_two(x).is_none()));
    }

    #[test]
    fn a_reused_field_equals_one_swept_into_fresh_memory_cell_for_cell() {
        // Each frame sweeps into the buffers the frame before left: orthographic along one
        // slice axis, the same axis from another direction (reused unzeroed), another axis, a
        // perspective fan, the first axis again. Sparse material, so that most cells are not
        // asked for: every cell must still be what a sweep into zeroed memory gives (reusing
        // the first field unzeroed for the third view leaves values in the gap).
        let info = VolumeInfo { dims: [30, 26, 22], spacing: [1.0, 0.9, 1.1], origin: [0.0; 3] };
        let grid: Vec<f32> = (0..30 * 26 * 22)
            .map(|i| {
                let v = [i % 30, (i / 30) % 26, i / 780];
                let r2 = |c: [f64; 3], r: f64| (0..3).map(|a| (v[a] as f64 - c[a]).powi(2)).sum::<f64>() < r * r;
                // Two blobs on the same x rows: a sweep whose rows run along x asks for the gap
                // between them, one whose rows run along y does not.
                if r2([7.0, 12.0, 11.0], 4.0) || r2([22.0, 12.0, 11.0], 4.0) { 0.05 + (i % 7) as f32 * 0.02 } else { 0.0 }
            })
            .collect();
        let opts = SplatOptions { attenuation: Attenuation::Refined, ..SplatOptions::default() };
        let views = [(20.0, 30.0, None), (28.0, 24.0, None), (85.0, 10.0, None), (40.0, 15.0, Some(40.0)), (70.0, 25.0, Some(30.0)), (15.0, 35.0, None)];
        let near = crate::model::refine::near_material(&grid, info.dims);
        let mut spare: Vec<SpareField> = Vec::new();
        // The grid's spans, kept across the frames as the pipeline keeps them.
        let spans = crate::model::refine::GridSpans::default();
        let mut reused_clean = Vec::new();
        for (i, (az, el, persp)) in views.into_iter().enumerate() {
            let cam = Camera::orbit(&info, az, el, 1.0, persp, 48, 48);
            let mut probe = FrameContext::for_volume(&info, &cam, &opts, Set::PAPER, &|_| 0.0).unwrap();
            probe.refine(&grid, info.dims, 1.0, 0);
            let tag = probe.field_tags[0];
            if spare.iter().any(|f| f.1 == tag) {
                reused_clean.push(i);
            }
            let mut ctx = FrameContext::for_volume(&info, &cam, &opts, Set::PAPER, &|_| 0.0).unwrap();
            ctx.refine_reusing(&grid, info.dims, 1.0, 0, &mut spare, &spans);
            let mut fresh = FrameContext::for_volume(&info, &cam, &opts, Set::PAPER, &|_| 0.0).unwrap();
            fresh.refine(&grid, info.dims, 1.0, 0);
            let (a, b) = (&ctx.refined.as_ref().unwrap().0.levels[0].data, &fresh.refined.as_ref().unwrap().0.levels[0].data);
            // The cells a frame reads: near material (a reused perspective buffer may hold an
            // earlier eye's depths elsewhere; an orthographic one holds zeros there).
            let read = |k: usize| persp.is_none() || near[k];
            assert!((0..a.len()).all(|k| !read(k) || a[k].to_bits() == b[k].to_bits()), "view {az},{el}: a reused field differs from a fresh one");
            spare = ctx.into_fields();
            assert_eq!(spare.len(), 1);
        }
        assert_eq!(reused_clean, [1, 4], "the second view (the first one's axis) and the second perspective view reuse their fields unzeroed, and no other");
    }

    #[test]
    fn blocks_read_their_refined_depths_from_the_field_s_cells_as_sampled() {
        // Levels 0 and 1 of the field, a brick inside and one over the far edge, orthographic
        // and perspective; with the eye plane cutting the volume nothing is read at once.
        let info = VolumeInfo { dims: [20, 17, 13], spacing: [1.0, 0.8, 1.2], origin: [0.0; 3] };
        let grid: Vec<f32> = (0..20 * 17 * 13).map(|i| ((i * 29) % 7) as f32 * 0.03).collect();
        let opts = SplatOptions { attenuation: Attenuation::Refined, ..SplatOptions::default() };
        for perspective in [None, Some(40.0)] {
            let cam = Camera::orbit(&info, 33.0, 21.0, 1.0, perspective, 64, 64);
            let mut ctx = FrameContext::for_volume(&info, &cam, &opts, Set::PAPER, &|_| 0.0).unwrap();
            ctx.refine(&grid, info.dims, 1.0, 2);
            let b = 8;
            for (scale, origin) in [(1.0, [8usize, 0, 8]), (1.0, [16, 16, 8]), (2.0, [0, 8, 0])] {
                let field = ctx.refined_block_field(scale).expect("blocks on the field's cells");
                for i in 0..b * b * b {
                    let g = [origin[0] + i % b, origin[1] + (i / b) % b, origin[2] + i / (b * b)];
                    let level_dims = info.dims.map(|n| (n as f64 / scale).ceil() as usize);
                    if (0..3).any(|a| g[a] >= level_dims[a]) {
                        assert_eq!(field.at(g), 0.0);
                        continue;
                    }
                    let centre = DVec3::new(g[0] as f64 + 0.5, g[1] as f64 + 0.5, g[2] as f64 + 0.5) * scale;
                    assert_eq!(Some(field.at(g) as f64), ctx.refined_view_tau(centre, scale), "scale {scale} block {g:?}");
                }
            }
            // Blocks between two levels' cells, or coarser than the field's levels: no.
            assert!(ctx.refined_block_field(1.5).is_none());
            assert!(ctx.refined_block_field(8.0).is_none());
        }
        // An orthographic eye inside the volume: its plane cuts it.
        let cam = Camera::look_at(DVec3::new(10.0, 7.0, 6.0), DVec3::new(10.0, 7.0, 20.0), DVec3::Y, crate::render::camera::Projection::Orthographic { half_height: 12.0 }, 64, 64).unwrap();
        let mut ctx = FrameContext::for_volume(&info, &cam, &opts, Set::PAPER, &|_| 0.0).unwrap();
        ctx.refine(&grid, info.dims, 1.0, 0);
        assert!(ctx.ortho_inside);
        assert!(ctx.refined_block_field(1.0).is_none(), "the eye plane cuts the volume: read per block");
    }

    #[test]
    fn the_orthographic_footprint_is_the_same_everywhere() {
        let info = VolumeInfo { dims: [40, 30, 20], spacing: [1.0, 0.7, 1.6], origin: [2.0, -3.0, 1.0] };
        let cam = Camera::orbit(&info, 33.0, 21.0, 1.0, None, 96, 80);
        let opts = SplatOptions::default();
        for l in 0..4 {
            let v = kernel_variances(&info, &opts, (1u64 << l) as f64);
            let a = screen_cov(&cam, cam.eye, v);
            for p in [DVec3::new(0.0, 0.0, 0.0), DVec3::new(50.0, -20.0, 7.0), DVec3::new(-9.0, 33.0, 60.0)] {
                assert_eq!(screen_cov(&cam, p, v), a, "level {l} at {p}");
            }
        }
    }

    #[test]
    fn a_shape_tile_stands_for_its_blocks_within_its_stated_spread_and_only_far_from_the_eye() {
        // Anisotropic spacing, cameras far off, close by and with the eye inside; levels 0 to 2.
        // Every block of a tile that shares a shape has its own footprint's standard
        // deviations within 1.5 SHAPE_TILE_SPREADs of the tile's (the scale and the skew each
        // move by at most about the spread), and its shape's orientation too; tiles near the
        // eye do not share, and nothing shares orthographic views or with exact shapes asked.
        use crate::render::camera::Projection;
        let info = VolumeInfo { dims: [96, 80, 64], spacing: [1.0, 0.8, 1.5], origin: [3.0, -2.0, 5.0] };
        let persp = Projection::Perspective { fov_y: 50f64.to_radians() };
        let cams = [
            Camera::orbit(&info, 30.0, 20.0, 1.0, Some(30.0), 128, 128),
            Camera::orbit(&info, -120.0, -40.0, 3.0, Some(60.0), 128, 96),
            Camera::look_at(DVec3::new(20.0, 30.0, 200.0), DVec3::new(60.0, 30.0, 40.0), DVec3::Y, persp, 96, 96).unwrap(),
            Camera::look_at(DVec3::new(50.0, 30.0, 40.0), DVec3::new(90.0, 60.0, 80.0), DVec3::Y, persp, 96, 96).unwrap(),
        ];
        let opts = SplatOptions::default();
        let (mut shared, mut own, mut worst) = (0, 0, 0f64);
        for cam in &cams {
            let ctx = FrameContext::for_volume(&info, cam, &opts, Set::PAPER, &|_| 0.0).unwrap();
            for l in 0..3 {
                let scale = (1u64 << l) as f64;
                let v = kernel_variances(&info, &opts, scale);
                let n = info.dims.map(|d| (d as f64 / scale / SHAPE_TILE as f64).ceil() as usize);
                for t in (0..n[0] * n[1] * n[2]).step_by(3) {
                    let tile = [t % n[0], (t / n[0]) % n[1], t / (n[0] * n[1])];
                    let Some(sh) = ctx.tile_shape(tile, scale) else {
                        own += 1;
                        continue;
                    };
                    shared += 1;
                    for k in 0..SHAPE_TILE * SHAPE_TILE * SHAPE_TILE {
                        let g = [0, 1, 2].map(|a| tile[a] * SHAPE_TILE + (k / SHAPE_TILE.pow(a as u32)) % SHAPE_TILE);
                        assert_eq!(tile_of(g), tile);
                        let c = voxel_centre(&info, [0, 1, 2].map(|a| g[a] << l)) + DVec3::from_array(info.spacing) * (scale - 1.0) * 0.5;
                        let (_, _, z) = cam.project(c);
                        assert!(z > 0.0, "a shared tile lies in front of the eye");
                        let own = screen_cov(cam, c, v);
                        let rel = |a: f64, b: f64| (a.sqrt() / b.sqrt() - 1.0).abs();
                        let geo = |c: [f64; 3]| (c[0] * c[2] - c[1] * c[1]).sqrt();
                        let off = (own[1] - sh.cov[1]).abs() / (own[0] * own[2]).sqrt();
                        let e = rel(own[0], sh.cov[0]).max(rel(own[2], sh.cov[2])).max(rel(geo(own), geo(sh.cov))).max(off);
                        worst = worst.max(e);
                        assert!(e <= 1.5 * SHAPE_TILE_SPREAD, "tile {tile:?} level {l} block {g:?}: {e}");
                    }
                }
            }
            let ortho = Camera::orbit(&info, 30.0, 20.0, 1.0, None, 64, 64);
            let c = FrameContext::for_volume(&info, &ortho, &opts, Set::PAPER, &|_| 0.0).unwrap();
            assert!(c.tile_shape([1, 1, 1], 1.0).is_none());
        }
        let exact = SplatOptions { exact_shapes: true, ..SplatOptions::default() };
        let c = FrameContext::for_volume(&info, &cams[0], &exact, Set::PAPER, &|_| 0.0).unwrap();
        assert!(c.tile_shape([1, 1, 1], 1.0).is_none());
        assert!(shared > 1000 && own > 100, "shared {shared}, own {own}");
        eprintln!("worst relative difference {worst:.4} (spread {SHAPE_TILE_SPREAD})");
    }
}
