//! The scratch file beside the output: pass 1 writes each slice's voxels with material, the
//! later passes read them back for the directions they sweep.

use super::PackError;
use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::Path;

/// Bytes of one scratch record: a voxel with material's index in its slice (u32), extinction
/// and emission weight (f32).
pub(crate) const SCRATCH_RECORD: usize = 12;

/// The voxels with material of one slice, read back from the scratch file.
#[derive(Default)]
pub(crate) struct Material {
    pub(crate) idx: Vec<u32>,
    pub(crate) xs: Vec<u32>,
    pub(crate) ys: Vec<u32>,
    /// The index of each one's parent block in level 1's slice.
    pub(crate) parent: Vec<u32>,
    pub(crate) sigma: Vec<f32>,
    pub(crate) w: Vec<f32>,
}

impl Material {
    /// Voxel `(x, y)` of a slice `nx` wide, whose level 1 is `pnx` blocks wide.
    pub(crate) fn push(&mut self, x: u32, y: u32, nx: usize, pnx: usize, sigma: f32, w: f32) {
        self.idx.push(x + nx as u32 * y);
        self.xs.push(x);
        self.ys.push(y);
        self.parent.push(x / 2 + pnx as u32 * (y / 2));
        self.sigma.push(sigma);
        self.w.push(w);
    }
}

/// Reads slice `z`'s voxels with material back from the scratch file.
pub(crate) fn read_material(scratch: &File, path: &Path, at: u64, n: usize, nx: usize, pnx: usize) -> Result<Material, PackError> {
    let mut raw = vec![0u8; n * SCRATCH_RECORD];
    scratch.read_exact_at(&mut raw, at).map_err(|e| PackError::Io { file: path.to_path_buf(), source: e })?;
    let mut m = Material::default();
    for c in raw.chunks_exact(SCRATCH_RECORD) {
        let i = u32::from_le_bytes(c[0..4].try_into().unwrap());
        m.push(i % nx as u32, i / nx as u32, nx, pnx, f32::from_le_bytes(c[4..8].try_into().unwrap()), f32::from_le_bytes(c[8..12].try_into().unwrap()));
    }
    Ok(m)
}
