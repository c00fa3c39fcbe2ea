//! The one sample decoder behind every format: a byte stream of fixed-size samples, in a
//! given type and byte order, turned into f32 slices as they are asked for.

use super::{SlabReader, VolumeError, VolumeInfo};
use std::io::Read;
use std::path::{Path, PathBuf};

/// Sample types that inputs may hold. Conversion to f32 is exact for all but 32-bit integers
/// and f64 beyond 2^24, which volume data does not reach in practice.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SampleType {
    /// Unsigned 8-bit integers.
    U8,
    /// Signed 8-bit integers.
    I8,
    /// Unsigned 16-bit integers.
    U16,
    /// Signed 16-bit integers.
    I16,
    /// Unsigned 32-bit integers.
    U32,
    /// Signed 32-bit integers.
    I32,
    /// 32-bit floats.
    F32,
    /// 64-bit floats.
    F64,
}

impl SampleType {
    /// Bytes of one sample.
    pub fn size(self) -> usize {
        match self {
            SampleType::U8 | SampleType::I8 => 1,
            SampleType::U16 | SampleType::I16 => 2,
            SampleType::U32 | SampleType::I32 | SampleType::F32 => 4,
            SampleType::F64 => 8,
        }
    }

    /// Parses a name as raw input gives it (`u8`, `uint8`, `f32`, `float`...).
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

/// Byte order of multi-byte samples.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Endian {
    /// Least significant byte first.
    Little,
    /// Most significant byte first.
    Big,
}

/// A volume being read sample by sample: what every reader returns.
pub struct SampleStream {
    pub(crate) info: VolumeInfo,
    pub(crate) path: PathBuf,
    pub(crate) input: Box<dyn Read + Send>,
    pub(crate) dtype: SampleType,
    pub(crate) endian: Endian,
    /// value = raw * slope + inter (NIfTI scaling; 1 and 0 elsewhere).
    pub(crate) slope: f64,
    pub(crate) inter: f64,
    /// Samples delivered so far.
    pub(crate) done: u64,
    buf: Vec<u8>,
}

impl SampleStream {
    pub(crate) fn new(
        info: VolumeInfo,
        path: &Path,
        input: Box<dyn Read + Send>,
        dtype: SampleType,
        endian: Endian,
        slope: f64,
        inter: f64,
    ) -> Self {
        SampleStream { info, path: path.to_path_buf(), input, dtype, endian, slope, inter, done: 0, buf: Vec::new() }
    }

    fn total(&self) -> u64 {
        self.info.voxel_count() as u64
    }
}

impl SlabReader for SampleStream {
    fn info(&self) -> &VolumeInfo {
        &self.info
    }

    fn path(&self) -> &Path {
        &self.path
    }

    fn remaining_slices(&self) -> usize {
        let slice = self.info.slice_len() as u64;
        ((self.total() - self.done) / slice) as usize
    }

    fn read_slices(&mut self, out: &mut [f32]) -> Result<(), VolumeError> {
        let slice = self.info.slice_len();
        if out.len() % slice != 0 || (out.len() as u64) > self.total() - self.done {
            return Err(VolumeError::Invalid(format!(
                "asked for {} samples; {} remain in slices of {}",
                out.len(),
                self.total() - self.done,
                slice
            )));
        }
        let size = self.dtype.size();
        self.buf.resize(out.len() * size, 0);
        let mut got = 0usize;
        while got < self.buf.len() {
            match self.input.read(&mut self.buf[got..]) {
                Ok(0) => {
                    return Err(VolumeError::Truncated {
                        file: self.path.clone(),
                        got: self.done * size as u64 + got as u64,
                        expected: self.total() * size as u64,
                    })
                }
                Ok(n) => got += n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(VolumeError::Io { file: self.path.clone(), source: e }),
            }
        }
        let big = self.endian == Endian::Big;
        let (slope, inter) = (self.slope, self.inter);
        let scaled = slope != 1.0 || inter != 0.0;
        for (i, (o, b)) in out.iter_mut().zip(self.buf.chunks_exact(size)).enumerate() {
            let raw = self.dtype.decode(b, big);
            let v = if scaled { (raw * slope + inter) as f32 } else { raw as f32 };
            if !v.is_finite() {
                let n = self.done as usize + i;
                let [nx, ny, _] = self.info.dims;
                return Err(VolumeError::NonFinite {
                    file: self.path.clone(),
                    x: n % nx,
                    y: (n / nx) % ny,
                    z: n / (nx * ny),
                    value: v,
                });
            }
            *o = v;
        }
        self.done += out.len() as u64;
        Ok(())
    }
}

/// Opens `path` for reading, skipping `skip` bytes, decompressing gzip when asked. For an
/// uncompressed payload, the file's size is checked against what the header implies first.
pub(crate) fn open_payload(
    path: &Path,
    skip: u64,
    gzip: bool,
    expected_bytes: u64,
) -> Result<Box<dyn Read + Send>, VolumeError> {
    use std::io::{BufReader, Seek, SeekFrom};
    let io = |e| VolumeError::Io { file: path.to_path_buf(), source: e };
    let mut f = std::fs::File::open(path).map_err(io)?;
    let len = f.metadata().map_err(io)?.len();
    if skip > len {
        return Err(VolumeError::Truncated { file: path.to_path_buf(), got: len, expected: skip });
    }
    f.seek(SeekFrom::Start(skip)).map_err(io)?;
    if gzip {
        Ok(Box::new(flate2::read::MultiGzDecoder::new(BufReader::with_capacity(1 << 20, f))))
    } else {
        let have = len - skip;
        if have < expected_bytes {
            return Err(VolumeError::Truncated { file: path.to_path_buf(), got: have, expected: expected_bytes });
        }
        if have > expected_bytes {
            return Err(VolumeError::SizeMismatch { file: path.to_path_buf(), got: have, expected: expected_bytes });
        }
        Ok(Box::new(BufReader::with_capacity(1 << 20, f)))
    }
}
