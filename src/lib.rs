//! FreeVoxel: order-independent, attenuation-leakage-free volume splatting.
//!
//! Every voxel stores its optical depth toward the outside of the volume along 26 lattice
//! directions (Subr et al., "Order Independent, Attenuation-Leakage Free Splatting using
//! FreeVoxels"), so its contribution to the image, `c * alpha * A(d_view)`, is known on its own.
//! The image is a plain sum, accumulated in fixed point: any voxel order, any number of threads,
//! the same bytes.
//!
//! ```
//! use freevoxel::model::{attenuation::FreeVoxels, tf::TransferFunction, volume::{Volume, VolumeInfo}};
//! use freevoxel::render::{camera::Camera, render, SplatOptions};
//!
//! // A 16^3 ball of translucent material.
//! let info = VolumeInfo { dims: [16; 3], spacing: [1.0; 3], origin: [0.0; 3] };
//! let data = (0..16 * 16 * 16).map(|i| {
//!     let (x, y, z) = ((i % 16) as f32 - 7.5, ((i / 16) % 16) as f32 - 7.5, (i / 256) as f32 - 7.5);
//!     if x * x + y * y + z * z < 36.0 { 1.0 } else { 0.0 }
//! }).collect();
//! let vol = Volume::new(info, data).unwrap();
//! let tf = TransferFunction::preset("ramp").unwrap().resolve(0.0, 1.0).compile(1.0).unwrap();
//! let fv = FreeVoxels::build(&vol, &tf, &|_, _| {}).unwrap();
//! let camera = Camera::orbit(&vol.info, 30.0, 20.0, 1.0, None, 32, 32);
//! let film = render(&fv, &camera, &SplatOptions::default(), None).unwrap();
//! let rgb = film.to_rgb();
//! assert!(rgb[3 * (16 * 32 + 16)] > 0.1); // the centre pixel sees the ball
//! ```
//!
//! A render job says how to render; it renders a volume in memory or streams a packed file:
//!
//! ```
//! # use freevoxel::model::{tf::TransferFunction, volume::{Volume, VolumeInfo}};
//! # let info = VolumeInfo { dims: [16; 3], spacing: [1.0; 3], origin: [0.0; 3] };
//! # let data = (0..16 * 16 * 16).map(|i| ((i % 16) as f32 - 7.5).abs().min(1.0)).collect();
//! # let vol = Volume::new(info, data).unwrap();
//! # let tf = TransferFunction::preset("ramp").unwrap().resolve(0.0, 1.0).compile(1.0).unwrap();
//! let job = freevoxel::RenderJob::builder().size(32, 32).orbit(30.0, 20.0).build().unwrap();
//! let rgb = job.render_volume(&vol, &tf, &|_, _| {}).unwrap();
//! assert_eq!(rgb.len(), 32 * 32 * 3);
//! ```
//!
//! # Layout
//! Dependencies run one way, each module using only those before it in this list
//! (`docs/architecture.md` has the data path and a glossary):
//! - [`film`]: the fixed-point film, summed in integers (and, private, `simd`: every SIMD
//!   intrinsic and `unsafe` block but the file mapping).
//! - [`model`]: volumes and readers, transfer functions, lattice directions, attenuation (stored,
//!   refined, marched), the octree's hierarchy filter.
//! - [`store`]: the `.fv` format, pack, the reader and the brick cache; images.
//! - [`cluster`]: the static distribution of bricks among ranks, and partial images.
//! - [`render`]: cameras, lights, LOD, the splat kernel, a frame's shared terms, and the two
//!   renderers: in memory and streaming.
//! - [`judge`]: the reference ray caster, the alpha-blended and WBOIT baselines, metrics, the
//!   LOD-quality benchmark, charts.
//! - [`job`]: [`RenderJob`], the plain object a program or `fvtool render` builds.
//!
//! # Current state
//! Built: level 0 in memory with the reference ray caster and baselines; the `.fv` file and
//! streaming pack ([`store::pack`], [`store::reader`]); the streaming renderer with levels of
//! detail, culling, a brick cache and workers ([`render::stream`]); view-refined attenuation for
//! any view and light ([`model::attenuation::refined`]); the LOD-quality benchmark
//! ([`judge::bench`]); cluster rendering ([`cluster`]; MPI lives in the `fvtool` binary behind
//! the `mpi` feature). Refined fields are swept over the finest level a frame renders, a layer
//! of bricks at a time when that grid is over the cap. Known limits (the README lists them):
//! level 0 of a large volume costs several times a ray caster's frame; coarse levels lose 3 to
//! 9 dB to level 0; lit views over the cap sweep a coarser field; opaque media overshoot at
//! silhouettes, where the kernels of two unoccluded faces overlap.

#![deny(unsafe_code)]
#![warn(missing_docs)]

#[macro_use]
mod simd;

pub mod film;

pub mod cluster;
pub mod job;
pub mod judge;
pub mod model;
pub mod render;
pub mod store;
#[doc(hidden)]
pub mod testing;

pub use job::{JobError, Method, RenderJob, RenderJobBuilder, View};

/// The README's code, compiled and run as a test.
#[doc = include_str!("../README.md")]
#[cfg(doctest)]
pub struct ReadmeDoctests;
