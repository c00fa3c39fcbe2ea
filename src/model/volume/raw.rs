//! Headerless raw volumes: the user states dims, sample type, byte order and spacing.

use super::stream::{open_payload, SampleStream};
use super::{VolumeError, VolumeInfo};
use std::path::Path;

/// Sample types that inputs may hold. Conversion to f32 is exact for all but 32-bit integers
/// and f64 beyond 2^24, which volume data does not reach in practice.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SampleType {
    U8,
    I8,
    U16,
    I16,
    U32,
    I32,
    F32,
    F64,
}

impl SampleType {
    pub fn size(self) -> usize {
        match self {
            SampleType::U8 | SampleType::I8 => 1,
            SampleType::U16 | SampleType::I16 => 2,
            SampleType::U32 | SampleType::I32 | SampleType::F32 => 4,
            SampleType::F64 => 8,
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "u8" | "uint8" => SampleType::U8,
            "i8" | "int8" => SampleType::I8,
            "u16" | "uint16" => SampleType::U16,
            "i16" | "int16" => SampleType::I16,
            "u32" | "uint32" => SampleType::U32,
            "i32" | "int32" => SampleType::I32,
            "f32" | "float32" | "float" => SampleType::F32,
            "f64" | "float64" | "double" => SampleType::F64,
            _ => return None,
        })
    }

    /// Decodes one sample from exactly `size()` bytes.
    #[inline]
    pub fn decode(self, b: &[u8], big: bool) -> f64 {
        macro_rules! num {
            ($t:ty, $n:literal) => {{
                let a: [u8; $n] = b[..$n].try_into().unwrap();
                (if big { <$t>::from_be_bytes(a) } else { <$t>::from_le_bytes(a) }) as f64
            }};
        }
        match self {
            SampleType::U8 => b[0] as f64,
            SampleType::I8 => b[0] as i8 as f64,
            SampleType::U16 => num!(u16, 2),
            SampleType::I16 => num!(i16, 2),
            SampleType::U32 => num!(u32, 4),
            SampleType::I32 => num!(i32, 4),
            SampleType::F32 => num!(f32, 4),
            SampleType::F64 => num!(f64, 8),
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Endian {
    Little,
    Big,
}

/// How to read a headerless file.
#[derive(Clone, Debug)]
pub struct RawOptions {
    pub dims: [usize; 3],
    pub dtype: SampleType,
    pub endian: Endian,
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
