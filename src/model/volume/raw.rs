//! Headerless raw volumes: the user states dims, sample type, byte order and spacing.

use super::stream::{open_payload, Endian, SampleStream, SampleType};
use super::{VolumeError, VolumeInfo};
use std::path::Path;

/// How to read a headerless file.
#[derive(Clone, Debug)]
pub struct RawOptions {
    /// Samples along x, y and z.
    pub dims: [usize; 3],
    /// The samples' type.
    pub dtype: SampleType,
    /// Their byte order.
    pub endian: Endian,
    /// Voxel spacing along each axis.
    pub spacing: [f64; 3],
    /// Bytes to skip at the start of the file.
    pub skip: u64,
}

/// Opens a raw file (gzip-compressed when its name ends in `.gz`).
pub fn open_raw(path: &Path, opts: &RawOptions) -> Result<SampleStream, VolumeError> {
    let info = VolumeInfo { dims: opts.dims, spacing: opts.spacing, origin: [0.0; 3] };
    let n = info.validate(path)?;
    let bytes = n.checked_mul(opts.dtype.size() as u64).ok_or_else(|| VolumeError::Dims {
        file: path.to_path_buf(),
        dims: opts.dims.iter().map(|&d| d as i64).collect(),
        detail: "byte count overflows".into(),
    })?;
    let gzip = path.to_string_lossy().to_ascii_lowercase().ends_with(".gz");
    let input = open_payload(path, opts.skip, gzip, bytes)?;
    Ok(SampleStream::new(info, path, input, opts.dtype, opts.endian, 1.0, 0.0))
}
