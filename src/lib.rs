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
//! # Layout
//! - [`model`]: volumes and readers, transfer functions, lattice directions, attenuation.
//! - [`render`]: cameras, the splat kernel and fixed-point film, the FreeVoxel renderer.
//! - [`judge`]: the reference ray caster, the alpha-blended and WBOIT baselines, metrics, the
//!   LOD-quality benchmark.
//! - [`store`]: the `.fv` format, pack, reader and cache; images, partial images, charts (the
//!   only module that writes).
//!
//! # Current state
//! Built: level 0 in memory with the reference ray caster and baselines; the `.fv` file and
//! streaming pack ([`store::pack`], [`store::reader`]); the streaming renderer with levels of
//! detail, culling, a brick cache and workers ([`render::stream`]); view-refined attenuation
//! for any view and light ([`model::refine`]); the LOD-quality benchmark ([`judge::bench`]);
//! the static distribution of bricks among cluster ranks ([`cluster::partition`]) and partial
//! images ([`cluster::partial`]); MPI lives in the `fvtool` binary behind the `mpi` feature.
//! Known limits: the 26 stored directions are exact only along themselves (17 to 22 dB off
//! them; refined attenuation, [`render::Attenuation::Refined`], is within 1 dB of
//! marching the true ray, at 2 to 3.5 times the cost). Opaque media overshoot at silhouettes,
//! where the kernels of two unoccluded faces overlap. See the README and BENCHMARKS.md.

#![deny(unsafe_code)]

#[macro_use]
mod simd;

pub mod cluster;
pub mod job;
pub mod judge;
pub mod model;
pub mod render;
pub mod store;

pub use job::{JobError, Method, RenderJob, RenderJobBuilder, View};
