//! NIfTI-1 single files (`.nii`, `.nii.gz`), either byte order, with scl_slope/scl_inter
//! applied. Orientation (qform/sform) is not applied: index space is the on-disk order, and the
//! origin is the qform offset, so images look as they do in tools that show voxel order.

use super::stream::SampleStream;
use super::stream::{Endian, SampleType};
use super::{VolumeError, VolumeInfo};
use std::io::Read;
use std::path::Path;

const HEADER_LEN: usize = 348;

/// Opens a NIfTI-1 file (`.nii`, or gzip-compressed `.nii.gz`), samples scaled by `scl_slope` and `scl_inter`.
pub fn open_nifti(path: &Path) -> Result<SampleStream, VolumeError> {
    let io = |e| VolumeError::Io { file: path.to_path_buf(), source: e };
    let gzip = path.to_string_lossy().to_ascii_lowercase().ends_with(".gz");
    let file = std::fs::File::open(path).map_err(io)?;
    let file_len = file.metadata().map_err(io)?.len();
    let input: Box<dyn Read + Send> = if gzip {
        Box::new(flate2::read::MultiGzDecoder::new(std::io::BufReader::with_capacity(1 << 20, file)))
    } else {
        Box::new(std::io::BufReader::with_capacity(1 << 20, file))
    };
    nifti_stream(path, input, (!gzip).then_some(file_len))
}

/// Reads NIfTI-1 from bytes in memory (gzip-compressed or not), named `name` in errors.
pub fn nifti_from_bytes(name: &Path, bytes: &'static [u8]) -> Result<SampleStream, VolumeError> {
    let input: Box<dyn Read + Send> = if bytes.starts_with(&[0x1f, 0x8b]) {
        Box::new(flate2::read::MultiGzDecoder::new(bytes))
    } else {
        Box::new(bytes)
    };
    nifti_stream(name, input, None)
}

/// Parses the header from `input` and leaves it at the first sample. `file_len`, when known
/// (uncompressed files), is checked against the header before anything is read.
fn nifti_stream(path: &Path, mut input: Box<dyn Read + Send>, file_len: Option<u64>) -> Result<SampleStream, VolumeError> {
    let bad = |detail: String| VolumeError::Header { file: path.to_path_buf(), detail };
    let io = |e| VolumeError::Io { file: path.to_path_buf(), source: e };
    let mut h = [0u8; HEADER_LEN];
    read_exact_or(&mut input, &mut h, path, HEADER_LEN as u64)?;
    let big = match (i32::from_le_bytes(h[0..4].try_into().unwrap()), i32::from_be_bytes(h[0..4].try_into().unwrap())) {
        (348, _) => false,
        (_, 348) => true,
        _ => return Err(bad("sizeof_hdr is not 348: not a NIfTI-1 file".into())),
    };
    if &h[344..347] != b"n+1" {
        return Err(VolumeError::Unsupported {
            file: path.to_path_buf(),
            what: "NIfTI without the 'n+1' magic (.hdr/.img pairs and NIfTI-2 are not supported)".into(),
        });
    }
    let i16_at = |o: usize| {
        let a = [h[o], h[o + 1]];
        if big { i16::from_be_bytes(a) } else { i16::from_le_bytes(a) }
    };
    let f32_at = |o: usize| {
        let a = [h[o], h[o + 1], h[o + 2], h[o + 3]];
        if big { f32::from_be_bytes(a) } else { f32::from_le_bytes(a) }
    };
    let ndim = i16_at(40);
    let dim: Vec<i64> = (0..7).map(|i| i16_at(42 + 2 * i) as i64).collect();
    if !(1..=7).contains(&ndim) {
        return Err(bad(format!("dim[0] = {ndim}")));
    }
    let nd = ndim as usize;
    let mut dims = [1i64; 3];
    for (i, d) in dims.iter_mut().enumerate().take(nd.min(3)) {
        *d = dim[i];
    }
    if dims.iter().any(|&d| d <= 0) {
        return Err(VolumeError::Dims { file: path.to_path_buf(), dims: dims.to_vec(), detail: "dimensions must be positive".into() });
    }
    if nd > 3 && dim[3..nd].iter().any(|&d| d > 1) {
        return Err(VolumeError::Unsupported { file: path.to_path_buf(), what: format!("NIfTI with {nd} dimensions {:?} (3-D scalar volumes only)", &dim[..nd]) });
    }
    let datatype = i16_at(70);
    let dtype = match datatype {
        2 => SampleType::U8,
        4 => SampleType::I16,
        8 => SampleType::I32,
        16 => SampleType::F32,
        64 => SampleType::F64,
        256 => SampleType::I8,
        512 => SampleType::U16,
        768 => SampleType::U32,
        _ => return Err(VolumeError::Unsupported { file: path.to_path_buf(), what: format!("NIfTI datatype {datatype}") }),
    };
    let pix = |i: usize| f32_at(76 + 4 * i) as f64;
    let mut spacing = [pix(1).abs(), pix(2).abs(), pix(3).abs()];
    for s in spacing.iter_mut() {
        if *s == 0.0 {
            *s = 1.0; // unset pixdim: NIfTI readers conventionally take 1
        }
    }
    let vox_offset = f32_at(108);
    if !(vox_offset.is_finite() && vox_offset >= HEADER_LEN as f32 && vox_offset < (1u64 << 32) as f32) {
        return Err(bad(format!("vox_offset = {vox_offset}")));
    }
    let mut slope = f32_at(112) as f64;
    let mut inter = f32_at(116) as f64;
    if slope == 0.0 || !slope.is_finite() {
        // The standard: scl_slope = 0 means "no scaling".
        slope = 1.0;
        inter = 0.0;
    }
    if !inter.is_finite() {
        return Err(bad(format!("scl_inter = {inter}")));
    }
    let origin = [f32_at(268) as f64, f32_at(272) as f64, f32_at(276) as f64];
    let origin = if origin.iter().all(|o| o.is_finite()) { origin } else { [0.0; 3] };
    let info = VolumeInfo { dims: [dims[0] as usize, dims[1] as usize, dims[2] as usize], spacing, origin };
    let n = info.validate(path)?;
    let bytes = n * dtype.size() as u64;
    let skip = vox_offset as u64 - HEADER_LEN as u64;
    if let Some(len) = file_len {
        if len < vox_offset as u64 + bytes {
            return Err(VolumeError::Truncated { file: path.to_path_buf(), got: len.saturating_sub(vox_offset as u64), expected: bytes });
        }
    }
    let copied = std::io::copy(&mut (&mut input).take(skip), &mut std::io::sink()).map_err(io)?;
    if copied < skip {
        return Err(VolumeError::Truncated { file: path.to_path_buf(), got: HEADER_LEN as u64 + copied, expected: vox_offset as u64 });
    }
    let endian = if big { Endian::Big } else { Endian::Little };
    Ok(SampleStream::new(info, path, input, dtype, endian, slope, inter))
}

fn read_exact_or(r: &mut dyn Read, buf: &mut [u8], path: &Path, expected: u64) -> Result<(), VolumeError> {
    let mut got = 0;
    while got < buf.len() {
        match r.read(&mut buf[got..]) {
            Ok(0) => return Err(VolumeError::Truncated { file: path.to_path_buf(), got: got as u64, expected }),
            Ok(n) => got += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(VolumeError::Io { file: path.to_path_buf(), source: e }),
        }
    }
    Ok(())
}
