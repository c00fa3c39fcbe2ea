//! How much light a block emits for the attenuation it is given: the paper's opacity over one
//! edge, or corrections for the true ray's step (chord, facing, faces). Pure functions of a
//! block's extinction and the ray's geometry.

use crate::model::volume::VolumeInfo;
use glam::DVec3;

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
/// 30% along a diagonal, as a uniform cube rendered against the reference shows
/// (BENCHMARKS.md's archive, "Emission off the axes").
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Emission {
    /// The paper's: `c (1 - exp(-sigma s))` a voxel, the same for every view.
    Voxel,
    /// Scaled by `chord_gain` to `c (s / l) (1 - exp(-sigma l))`: a uniform medium seen
    /// through the faces across the dominant axis equals the ray-cast image from every
    /// direction. It is darker than the paper's where the light leaves through other faces,
    /// whose layers the ray crosses over longer steps than `l`: a uniform cube at 30,20 is
    /// right on its face across the dominant axis and darker than before on the other two,
    /// which were already too dark (BENCHMARKS.md's archive). A coarser block takes the
    /// gain of a voxel of its mean extinction: its depths already hold its voxels' shading of
    /// each other (a finer field's, coarsened; or, on a field of its own level, its cell's own,
    /// `own_cell_tau`).
    Chord,
    /// The light of a block leaves through its three faces toward the viewer: each face's
    /// share (its projected area) with the transmittance from its centre (three depths a
    /// block, marched by the oracle), and the block's
    /// opacity over its mean chord `V / P` (`P` its projected area), scaled by `P / s^2`.
    /// With exact depths, an opaque uniform medium comes out exact through any face and a
    /// translucent one within 2% through the faces across the dominant axis (the layer model
    /// of [`Emission`]); the oracle's depths, marched through trilinear extinction, blur sharp
    /// faces by half a voxel. A diagnostic of the oracle (`--method oracle`) alone: depths
    /// sampled between the refined field's cells blur shadow edges, and cost several times
    /// what the oracle's marched ones do (BENCHMARKS.md's archive).
    Faces,
    /// The layer model's exact emission for the faces the block's surface faces, held at the
    /// paper's: the light of a surface with unit normal `n` leaves by the faces of its voxels'
    /// staircase, those across axis `f` a share `w_f = |n_f| |d_f|` of its projected area.
    /// Through faces across `f`, whose layers are `l_f = s_f / |d_f|` apart along the ray, a
    /// uniform medium is exact for `E_f = (s / l_f) (1 - exp(-sigma l_f)) exp(sigma (l_f - l)
    /// / 2)` (`l` the dominant axis's step, so `E_a` is chord's). `E_f` grows with `l_f`, past
    /// the paper's `1 - exp(-sigma s)` off the dominant axis, and there it overshoots on thin
    /// structures, so each face but the dominant axis's takes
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
        let axis = crate::model::attenuation::refined::slice_axis(DVec3::from_array(r));
        let len = w.length();
        RayGeometry { toward: w / len, axis, step: len / r[axis], layers: r.map(|r| len / r) }
    }
}

/// The factor `emission` ([`Emission::Chord`] or [`Emission::Facing`]; 1 for the others)
/// applies to the stored emission of a block of (mean) extinction `sigma` and unit normal
/// `normal` (world; zero if flat), voxels of edge `edge`, seen along `ray`.
#[inline]
pub(crate) fn emission_gain(emission: Emission, sigma: f64, edge: f64, ray: &RayGeometry, normal: impl FnOnce() -> DVec3) -> f64 {
    match emission {
        Emission::Voxel | Emission::Faces => 1.0,
        Emission::Chord => chord_gain(sigma, edge, ray.step),
        Emission::Facing => facing_gain(&face_gains(sigma, edge, ray), ray, normal()),
    }
}

/// [`Emission::Facing`]'s gain per face axis for extinction `sigma`: the dominant axis's
/// [`chord_gain`], the others' [`layer_gain`] held at 1 (the paper's).
#[inline]
pub(crate) fn face_gains(sigma: f64, edge: f64, ray: &RayGeometry) -> [f64; 3] {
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
pub(crate) fn facing_gain(gains: &[f64; 3], ray: &RayGeometry, normal: DVec3) -> f64 {
    let t = ray.toward;
    let w = [normal.x.abs() * t.x.abs(), normal.y.abs() * t.y.abs(), normal.z.abs() * t.z.abs()];
    let sum = w[0] + w[1] + w[2];
    if sum.is_nan() || sum <= 0.0 {
        return gains[ray.axis];
    }
    (w[0] * gains[0] + w[1] * gains[1] + w[2] * gains[2]) / sum
}

/// `face_gains` of the blocks of one frame's fixed ray (orthographic), kept by their
/// extinction's stored bits (a half, non-negative: 2^15 values) as first asked for: a gain
/// costs up to seven exponentials, and blocks share extinctions. The same values as computed
/// afresh.
#[derive(Default)]
pub struct GainMemo {
    pub(crate) gains: Vec<[f64; 3]>,
}

impl GainMemo {
    #[inline]
    pub(crate) fn get(&mut self, bits: u16, sigma: f64, edge: f64, ray: &RayGeometry) -> &[f64; 3] {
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
pub(crate) fn front_faces(info: &VolumeInfo, centre: DVec3, scale: f64, view: DVec3, step: DVec3, toward: DVec3, depth_ahead: impl Fn(DVec3) -> f64) -> Option<(f64, f64)> {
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
pub(crate) fn faces_gain(sigma: f64, edge: f64, projected: f64) -> f64 {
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
pub(crate) fn chord_gain(sigma: f64, edge: f64, step: f64) -> f64 {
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
pub(crate) fn layer_gain(sigma: f64, edge: f64, layer: f64, step: f64) -> f64 {
    let x = sigma * edge;
    if x.is_nan() || x <= 0.0 {
        return 1.0;
    }
    if layer.is_infinite() {
        return f64::INFINITY;
    }
    edge / layer * (-sigma * layer).exp_m1() / (-x).exp_m1() * (0.5 * sigma * (layer - step)).exp()
}
