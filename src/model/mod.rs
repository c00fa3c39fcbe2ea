//! What is computed: volumes and their readers, transfer functions, the 26 lattice directions,
//! and FreeVoxel attenuation. No file output and no rendering here.

pub mod attenuation;
pub mod classify;
pub mod directions;
pub mod octree;
pub mod synth;
pub mod tf;
pub mod volume;
