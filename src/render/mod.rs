//! How it is drawn: cameras, the splat kernel and fixed-point film (pure: no I/O, no threads),
//! and the FreeVoxel renderer that feeds voxels to worker threads.

pub mod camera;
pub mod freevoxel;
pub mod light;
pub mod lod;
pub mod partition;
pub mod pipeline;
pub mod splat;
