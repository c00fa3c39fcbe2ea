//! How it is drawn: cameras, the splat kernel and fixed-point film (pure: no I/O, no threads),
//! and the FreeVoxel renderer that feeds voxels to worker threads.

pub mod camera;
pub mod emission;
pub mod fast;
pub mod frame;
pub mod geometry;
pub mod in_memory;
pub mod light;
pub mod lod;
pub mod splat;
pub mod stream;

pub use emission::Emission;
pub use frame::{Attenuation, Block, FrameContext, RenderError, SplatOptions, VoxelSplat, DEFAULT_KERNEL_SIGMA};
pub(crate) use frame::{MIN_CONTRIBUTION, SHAPE_TILE};
pub use in_memory::render;
