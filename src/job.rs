//! The render job: one plain object that says how to render (camera, image size, method,
//! attenuation, level of detail, cache, threads), built with [`RenderJob::builder`] and checked
//! once in [`RenderJobBuilder::build`], so that nothing downstream sees an unchecked value. The
//! `fvtool render` command is a thin layer over it: it parses flags into a builder and writes
//! what the job renders.
//!
//! ```
//! use freevoxel::{Method, RenderJob};
//! let job = RenderJob::builder().size(64, 48).orbit(30.0, 20.0).perspective(30.0).lod_pixels(2.0).build().unwrap();
//! assert_eq!((job.width, job.height, job.method), (64, 48, Method::Freevoxel));
//! assert!(RenderJob::builder().zoom(f64::NAN).build().is_err());
//! ```

use crate::cluster::partition::{Distribution, Part};
use crate::judge::{baseline, reference};
use crate::model::attenuation::FreeVoxels;
use crate::model::classify;
use crate::model::directions::Lookup;
use crate::model::tf::CompiledTf;
use crate::model::volume::{Volume, VolumeInfo};
use crate::render::camera::{bounds, Camera, Projection};
use crate::render::light::Lighting;
use crate::render::lod::LodOptions;
use crate::render::splat::Film;
use crate::render::stream::{render_stream, BrickSource, Progress, REFINE_MAX_CELLS, StreamError, StreamOptions, StreamStats};
use crate::render::{Attenuation, DEFAULT_KERNEL_SIGMA, Emission, RenderError, SplatOptions};
use glam::DVec3;

/// How a frame is rendered.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Method {
    /// FreeVoxel splatting (the attenuation as [`RenderJob::refined`] and
    /// [`RenderJob::lookup`] say).
    Freevoxel,
    /// The reference ray caster (f64, trilinear, TF after interpolation).
    Reference,
    /// Sorted back-to-front alpha-blended splatting (the classic baseline).
    Blend,
    /// Weighted-blended order-independent transparency.
    Wboit,
    /// FreeVoxel splatting with attenuation marched along the true direction (diagnostic).
    Oracle,
}

/// Where the camera is: on an orbit about the volume's centre, or placed explicitly.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum View {
    /// Degrees about +y (0 looks along -z from the +z side) and above the horizontal.
    /// Zoom 1 fits the bounding sphere to the image height; `perspective` is the vertical field
    /// of view in degrees (None: orthographic).
    #[allow(missing_docs, reason = "the variant's doc says what its fields are")]
    Orbit { azimuth: f64, elevation: f64, zoom: f64, perspective: Option<f64> },
    /// Eye, point looked at (the volume's centre if None) and up vector, in index space.
    /// Zoom and projection as for the orbit camera (zoom applies to orthographic views).
    #[allow(missing_docs, reason = "the variant's doc says what its fields are")]
    Explicit { eye: DVec3, look_at: Option<DVec3>, up: DVec3, zoom: f64, perspective: Option<f64> },
}

/// What a job refused or failed on.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum JobError {
    /// A setting out of its range; `setting` is spelled as `fvtool render`'s flag.
    #[error("--{setting} {value}: {reason}")]
    Invalid {
        /// The setting, as `fvtool render` spells its flag.
        setting: &'static str,
        /// Its value.
        value: String,
        /// What it must be.
        reason: &'static str,
    },
    /// The camera cannot be placed (the eye on the point looked at, a zero up vector...).
    #[error("camera: {0}")]
    Camera(String),
    /// A turntable needs the orbit camera.
    #[error("--orbit needs the orbit camera")]
    TurntableNeedsOrbit,
    /// A packed file renders with FreeVoxel splatting only.
    #[error("--method {0}: a .fv file renders with freevoxel only (render the source volume for the others)")]
    MethodNeedsVolume(&'static str),
    /// Level 0 could not be built in memory.
    #[error("building the attenuation: {0}")]
    Attenuation(#[from] crate::model::attenuation::BuildError),
    /// The renderer refused its options.
    #[error(transparent)]
    Render(#[from] RenderError),
    /// Streaming a packed file failed (reading a brick, or the renderer).
    #[error(transparent)]
    Stream(#[from] StreamError),
}

impl Method {
    /// The method's name as `fvtool render --method` spells it.
    pub fn name(self) -> &'static str {
        match self {
            Method::Freevoxel => "freevoxel",
            Method::Reference => "reference",
            Method::Blend => "blend",
            Method::Wboit => "wboit",
            Method::Oracle => "oracle",
        }
    }
}

/// A checked render job (see the module's doc). Fields are public to read; make one with
/// [`RenderJob::builder`].
#[derive(Clone, Debug)]
pub struct RenderJob {
    /// Where the camera is.
    pub view: View,
    /// Image size in pixels.
    pub width: usize,
    #[allow(missing_docs, reason = "documented with width")]
    pub height: usize,
    /// How frames are rendered.
    pub method: Method,
    /// How stored directions are looked up (where attenuation is not refined).
    pub lookup: Lookup,
    /// View-refined attenuation (the default): swept along every true ray each frame.
    pub refined: bool,
    /// Directional lights and the ambient term (no lights: pure emission).
    pub lighting: Lighting,
    /// Worker threads (0: all cores).
    pub threads: usize,
    /// Level of detail and occlusion culling (packed files).
    pub lod: LodOptions,
    /// Packed files: the brick cache's budget, in decoded bytes.
    pub cache_bytes: u64,
    /// Packed files, refined attenuation: the most cells of the extinction grid.
    pub grid_cells: u64,
    /// Packed files, refined attenuation: how many levels finer than the finest rendered the
    /// fields are swept at.
    pub field_finer: usize,
    /// Packed files: loader threads.
    pub loaders: usize,
    /// Splat kernel standard deviation, in voxel spacings.
    pub kernel_sigma: f64,
    /// Perspective: every block's footprint from its own centre's Jacobian.
    pub exact_footprints: bool,
    /// A block's emission for attenuation along true rays.
    pub emission: Emission,
    /// Volumes rendered in memory: classification samples per voxel.
    pub classify_samples: usize,
    /// The reference ray caster's step, in voxels.
    pub step: f64,
    /// This process's share of a packed file's bricks, and how bricks are dealt to ranks.
    pub part: Part,
    /// How bricks are dealt to ranks.
    pub distribution: Distribution,
}

/// Builds a [`RenderJob`]; every setting has the default `fvtool render` has.
#[derive(Clone, Debug)]
pub struct RenderJobBuilder(RenderJob);

impl Default for RenderJobBuilder {
    fn default() -> Self {
        RenderJobBuilder(RenderJob {
            view: View::Orbit { azimuth: 0.0, elevation: 0.0, zoom: 1.0, perspective: None },
            width: 512,
            height: 512,
            method: Method::Freevoxel,
            lookup: Lookup::Interpolate,
            refined: true,
            lighting: Lighting::default(),
            threads: 0,
            lod: LodOptions::default(),
            cache_bytes: 1 << 30,
            grid_cells: REFINE_MAX_CELLS,
            field_finer: 0,
            loaders: 1,
            kernel_sigma: DEFAULT_KERNEL_SIGMA,
            exact_footprints: false,
            emission: Emission::Voxel,
            classify_samples: classify::DEFAULT_SAMPLES,
            step: 0.25,
            part: Part::WHOLE,
            distribution: Distribution::default(),
        })
    }
}

impl RenderJobBuilder {
    /// Image size in pixels (1 to 65536 a side).
    pub fn size(mut self, width: usize, height: usize) -> Self {
        (self.0.width, self.0.height) = (width, height);
        self
    }
    /// The orbit camera at `azimuth` and `elevation` degrees (zoom and projection kept).
    pub fn orbit(mut self, azimuth: f64, elevation: f64) -> Self {
        let (zoom, perspective) = self.zoom_and_projection();
        self.0.view = View::Orbit { azimuth, elevation, zoom, perspective };
        self
    }
    /// An explicit camera in index space (zoom and projection kept).
    pub fn look_from(mut self, eye: DVec3, look_at: Option<DVec3>, up: DVec3) -> Self {
        let (zoom, perspective) = self.zoom_and_projection();
        self.0.view = View::Explicit { eye, look_at, up, zoom, perspective };
        self
    }
    /// 1 fits the bounding sphere to the image height.
    pub fn zoom(mut self, z: f64) -> Self {
        match &mut self.0.view {
            View::Orbit { zoom, .. } | View::Explicit { zoom, .. } => *zoom = z,
        }
        self
    }
    /// Perspective with a vertical field of view of `fov` degrees.
    pub fn perspective(mut self, fov: f64) -> Self {
        match &mut self.0.view {
            View::Orbit { perspective, .. } | View::Explicit { perspective, .. } => *perspective = Some(fov),
        }
        self
    }
    /// How frames are rendered (FreeVoxel splatting by default).
    pub fn method(mut self, m: Method) -> Self {
        self.0.method = m;
        self
    }
    /// The stored directions, looked up by `lookup`, instead of refined attenuation.
    pub fn stored_directions(mut self, lookup: Lookup) -> Self {
        (self.0.refined, self.0.lookup) = (false, lookup);
        self
    }
    /// Lights and the ambient term.
    pub fn lighting(mut self, l: Lighting) -> Self {
        self.0.lighting = l;
        self
    }
    /// Worker threads (0: all cores).
    pub fn threads(mut self, n: usize) -> Self {
        self.0.threads = n;
        self
    }
    /// Largest projected block size in pixels before finer levels are used (0: level 0).
    pub fn lod_pixels(mut self, p: f64) -> Self {
        self.0.lod.lod_pixels = p;
        self
    }
    /// Attenuation toward the viewer below which a brick or block is skipped (0: none).
    pub fn occlusion(mut self, t: f64) -> Self {
        self.0.lod.occlusion = t;
        self
    }
    /// Packed files: the brick cache's budget in decoded bytes.
    pub fn cache_bytes(mut self, b: u64) -> Self {
        self.0.cache_bytes = b;
        self
    }
    /// Packed files, refined attenuation: the most cells the extinction grid may have.
    pub fn grid_cells(mut self, n: u64) -> Self {
        self.0.grid_cells = n;
        self
    }
    /// Packed files, refined attenuation: sweep the fields `n` levels finer than the finest
    /// level rendered (down to level 0; by default 0, at the finest level rendered).
    pub fn field_finer(mut self, n: usize) -> Self {
        self.0.field_finer = n;
        self
    }
    /// Packed files: loader threads (1 to 64).
    pub fn loaders(mut self, n: usize) -> Self {
        self.0.loaders = n;
        self
    }
    /// The splat kernel's standard deviation, in voxel spacings.
    pub fn kernel_sigma(mut self, s: f64) -> Self {
        self.0.kernel_sigma = s;
        self
    }
    /// Perspective: every block's footprint from its own centre's Jacobian (slower).
    pub fn exact_footprints(mut self, on: bool) -> Self {
        self.0.exact_footprints = on;
        self
    }
    /// A block's emission for attenuation along true rays.
    pub fn emission(mut self, e: Emission) -> Self {
        self.0.emission = e;
        self
    }
    /// Volumes in memory: transfer-function samples per axis over each voxel's box.
    pub fn classify_samples(mut self, n: usize) -> Self {
        self.0.classify_samples = n;
        self
    }
    /// The reference ray caster's step, in voxels.
    pub fn step(mut self, s: f64) -> Self {
        self.0.step = s;
        self
    }
    /// This process's share of a packed file's bricks, and how bricks are dealt to ranks.
    pub fn part(mut self, p: Part, d: Distribution) -> Self {
        (self.0.part, self.0.distribution) = (p, d);
        self
    }

    fn zoom_and_projection(&self) -> (f64, Option<f64>) {
        match self.0.view {
            View::Orbit { zoom, perspective, .. } | View::Explicit { zoom, perspective, .. } => (zoom, perspective),
        }
    }

    /// Checks every setting against its range.
    pub fn build(self) -> Result<RenderJob, JobError> {
        let j = self.0;
        let bad = |setting, value: &dyn std::fmt::Display, reason| Err(JobError::Invalid { setting, value: value.to_string(), reason });
        let (zoom, perspective) = match j.view {
            View::Orbit { azimuth, elevation, zoom, perspective } => {
                for (setting, v) in [("azimuth", azimuth), ("elevation", elevation)] {
                    if !v.is_finite() {
                        return bad(setting, &v, "must be a finite angle in degrees");
                    }
                }
                (zoom, perspective)
            }
            View::Explicit { zoom, perspective, .. } => (zoom, perspective),
        };
        for (setting, v) in [("zoom", zoom), ("kernel-sigma", j.kernel_sigma), ("step", j.step)] {
            if !(v.is_finite() && v > 0.0) {
                return bad(setting, &v, "must be a positive number");
            }
        }
        if let Some(fov) = perspective {
            if !(fov > 0.0 && fov < 180.0) {
                return bad("fov", &fov, "must lie strictly between 0 and 180 degrees");
            }
        }
        if j.width == 0 || j.height == 0 || j.width > 65536 || j.height > 65536 {
            return bad("size", &format_args!("{}x{}", j.width, j.height), "each side must be 1 to 65536 pixels");
        }
        if j.grid_cells == 0 {
            return bad("grid-cells", &0, "must be at least 1");
        }
        if !(j.lod.lod_pixels.is_finite() && j.lod.lod_pixels >= 0.0) {
            return bad("lod-pixels", &j.lod.lod_pixels, "must be a non-negative number");
        }
        if !(j.lod.occlusion.is_finite() && (0.0..1.0).contains(&j.lod.occlusion)) {
            return bad("occlusion", &j.lod.occlusion, "must lie in [0, 1)");
        }
        if j.loaders == 0 || j.loaders > 64 {
            return bad("loaders", &j.loaders, "must be between 1 and 64");
        }
        if !(j.lighting.ambient.is_finite() && j.lighting.ambient >= 0.0) {
            return bad("ambient", &j.lighting.ambient, "must be a non-negative number");
        }
        if !(1..=classify::MAX_SAMPLES).contains(&j.classify_samples) {
            return bad("classify-samples", &j.classify_samples, "out of range");
        }
        Ok(j)
    }
}

impl RenderJob {
    /// A builder with `fvtool render`'s defaults.
    pub fn builder() -> RenderJobBuilder {
        RenderJobBuilder::default()
    }

    /// The camera for a volume of geometry `info`.
    pub fn camera(&self, info: &VolumeInfo) -> Result<Camera, JobError> {
        let (w, h) = (self.width, self.height);
        Ok(match &self.view {
            View::Orbit { azimuth, elevation, zoom, perspective } => Camera::orbit(info, *azimuth, *elevation, *zoom, *perspective, w, h),
            View::Explicit { eye, look_at, up, zoom, perspective } => {
                let to_world = |p: DVec3| DVec3::from_array(info.origin) + p * DVec3::from_array(info.spacing);
                let (centre, radius) = bounds(info);
                let target = look_at.map(to_world).unwrap_or(centre);
                let projection = match perspective {
                    Some(fov) => Projection::Perspective { fov_y: fov.to_radians() },
                    None => Projection::Orthographic { half_height: radius / zoom },
                };
                Camera::look_at(to_world(*eye), target, *up, projection, w, h).map_err(|e| JobError::Camera(e.to_string()))?
            }
        })
    }

    /// The camera of turntable frame `i` of `n` (the azimuth stepping by 360/n).
    pub fn turntable_camera(&self, info: &VolumeInfo, i: usize, n: usize) -> Result<Camera, JobError> {
        match &self.view {
            View::Orbit { azimuth, elevation, zoom, perspective } => {
                Ok(Camera::orbit(info, azimuth + 360.0 * i as f64 / n as f64, *elevation, *zoom, *perspective, self.width, self.height))
            }
            View::Explicit { .. } => Err(JobError::TurntableNeedsOrbit),
        }
    }

    /// The splat kernel's settings.
    pub fn splat_options(&self) -> SplatOptions {
        SplatOptions {
            attenuation: match (self.method, self.refined) {
                (Method::Oracle, _) => Attenuation::Oracle,
                (Method::Freevoxel, true) => Attenuation::Refined,
                _ => Attenuation::Lattice(self.lookup),
            },
            kernel_sigma: self.kernel_sigma,
            lighting: self.lighting.clone(),
            threads: self.threads,
            exact_shapes: self.exact_footprints,
            emission: self.emission,
        }
    }

    /// The streaming renderer's settings, reporting progress to `progress`.
    pub fn stream_options(&self, progress: Option<Progress>) -> StreamOptions {
        StreamOptions {
            splat: self.splat_options(),
            lod: self.lod.clone(),
            loaders: self.loaders,
            workers: self.threads,
            progress,
            part: self.part,
            distribution: self.distribution,
            grid_max_cells: self.grid_cells,
            field_finer: self.field_finer,
            ..StreamOptions::default()
        }
    }

    /// Renders a volume in memory under a compiled transfer function, with any method: linear
    /// RGB, row-major, `width * height * 3`. `progress(done, total)` follows the attenuation's
    /// 26 directions.
    pub fn render_volume(&self, vol: &Volume, tf: &CompiledTf, progress: &(dyn Fn(u64, u64) + Sync)) -> Result<Vec<f32>, JobError> {
        let camera = self.camera(&vol.info)?;
        if self.method == Method::Reference {
            let opts = reference::ReferenceOptions { step: self.step, lighting: self.lighting.clone() };
            return Ok(reference::render(vol, tf, &camera, &opts));
        }
        let fv = FreeVoxels::build_classified(vol, tf, self.classify_samples, progress)?;
        let opts = self.splat_options();
        Ok(match self.method {
            Method::Blend => baseline::render_blend(&fv, &camera, &opts)?,
            Method::Wboit => baseline::render_wboit(&fv, &camera, &opts)?,
            _ => crate::render::render(&fv, &camera, &opts, None)?.to_rgb(),
        })
    }

    /// Streams one frame of a packed file (see [`crate::render::stream::CachedFile`]: a source
    /// kept between frames makes the next frames warm) from `camera`.
    pub fn render_file(&self, source: &dyn BrickSource, camera: &Camera, progress: Option<Progress>) -> Result<(Film, StreamStats), JobError> {
        if self.method != Method::Freevoxel {
            return Err(JobError::MethodNeedsVolume(self.method.name()));
        }
        Ok(render_stream(source, camera, &self.stream_options(progress))?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_builder_refuses_each_setting_out_of_range_by_its_flag_name() {
        let b = RenderJob::builder;
        for (job, flag) in [
            (b().zoom(0.0), "--zoom 0"),
            (b().orbit(f64::INFINITY, 0.0), "--azimuth inf"),
            (b().orbit(0.0, f64::NAN), "--elevation NaN"),
            (b().perspective(180.0), "--fov 180"),
            (b().size(0, 10), "--size 0x10"),
            (b().grid_cells(0), "--grid-cells 0"),
            (b().lod_pixels(-1.0), "--lod-pixels -1"),
            (b().occlusion(1.0), "--occlusion 1"),
            (b().loaders(0), "--loaders 0"),
            (b().kernel_sigma(f64::NAN), "--kernel-sigma NaN"),
            (b().step(-0.5), "--step -0.5"),
            (b().classify_samples(5), "--classify-samples 5"),
        ] {
            let e = job.build().unwrap_err().to_string();
            assert!(e.starts_with(flag), "{e:?} does not start with {flag:?}");
        }
        let ok = b().size(64, 32).look_from(DVec3::new(0.0, 0.0, 40.0), None, DVec3::Y).zoom(2.0).perspective(40.0).build().unwrap();
        assert_eq!(ok.view, View::Explicit { eye: DVec3::new(0.0, 0.0, 40.0), look_at: None, up: DVec3::Y, zoom: 2.0, perspective: Some(40.0) });
    }
}
