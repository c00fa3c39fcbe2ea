//! The output file: frames appended as they finish (with forced writeback so that dirty pages
//! stay bounded), the index written last, under a temporary name until complete.

use crate::store::format::*;
use super::PackError;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;

/// Writes frames at the end of the output and remembers where they went.
pub(crate) struct Output {
    pub(crate) path: PathBuf,
    pub(crate) file: BufWriter<File>,
    pub(crate) pos: u64,
    pub(crate) dirty: usize,
}

/// Bytes written to a file between forced writebacks.
pub(crate) const WRITEBACK_BYTES: usize = 64 << 20;

impl Output {
    /// Writes one frame and says where it went.
    pub(crate) fn write(&mut self, bytes: &[u8]) -> Result<FrameRef, PackError> {
        let r = FrameRef { offset: self.pos, len: bytes.len() as u32, hash: xxhash_rust::xxh3::xxh3_64(bytes) };
        self.append(bytes)?;
        Ok(r)
    }

    /// Writes bytes at the end.
    pub(crate) fn append(&mut self, bytes: &[u8]) -> Result<(), PackError> {
        let err = |e| PackError::Io { file: self.path.clone(), source: e };
        self.file.write_all(bytes).map_err(err)?;
        self.dirty += bytes.len();
        if self.dirty >= WRITEBACK_BYTES {
            self.file.flush().map_err(err)?;
            self.file.get_ref().sync_data().map_err(err)?;
            self.dirty = 0;
        }
        self.pos += bytes.len() as u64;
        Ok(())
    }
}

/// Deletes a file when dropped unless kept: the temporary output and the scratch file.
pub(crate) struct TempPath(pub(crate) PathBuf, pub(crate) bool);
impl Drop for TempPath {
    fn drop(&mut self) {
        if !self.1 {
            let _ = std::fs::remove_file(&self.0);
        }
    }
}

/// A finished brick frame: its brick's index position and the compressed bytes.
pub(crate) struct Frame {
    pub(crate) brick: u64,
    pub(crate) slot: usize,
    pub(crate) bytes: Vec<u8>,
    pub(crate) amax: Option<u16>,
    pub(crate) emax: Option<f32>,
    /// A voxel frame's blocks that emit, one bit each (block i: bit i % 64 of word i / 64):
    /// the blocks its direction frames hold values for.
    pub(crate) emits: Option<Vec<u64>>,
}

/// Gathers brick `bx, by` of a slab (slice-major records of `k` bytes) into block order,
/// x fastest; blocks outside the level are zero.
pub(crate) fn gather(buf: &[u8], dims: [usize; 3], b: usize, k: usize, bx: usize, by: usize, out: &mut Vec<u8>) {
    out.clear();
    out.resize(b * b * b * k, 0);
    let [nx, ny, _] = dims;
    let x0 = bx * b;
    let w = b.min(nx.saturating_sub(x0));
    for z in 0..b {
        for y in 0..b {
            let gy = by * b + y;
            if gy >= ny || w == 0 {
                continue;
            }
            let src = (x0 + nx * (gy + ny * z)) * k;
            let dst = b * (y + b * z) * k;
            out[dst..dst + w * k].copy_from_slice(&buf[src..src + w * k]);
        }
    }
}

thread_local! {
    /// One zstd context per thread and level: creating one per frame costs more than small
    /// frames take to compress.
    static COMPRESSOR: std::cell::RefCell<Option<(i32, zstd::bulk::Compressor<'static>)>> = const { std::cell::RefCell::new(None) };
}

pub(crate) fn compress(raw: &[u8], level: i32) -> Vec<u8> {
    COMPRESSOR.with(|c| {
        let mut c = c.borrow_mut();
        if c.as_ref().is_none_or(|(l, _)| *l != level) {
            *c = Some((level, zstd::bulk::Compressor::new(level).expect("a valid zstd level")));
        }
        c.as_mut().unwrap().1.compress(raw).expect("zstd compresses into memory")
    })
}
