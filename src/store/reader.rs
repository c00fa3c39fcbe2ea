//! Reading a `.fv` file: memory-mapped, and trusted in nothing.
//!
//! [`FvFile::open`] validates the header, the transfer function and the whole index before
//! anything is used (every offset and length with checked arithmetic, every entry against the
//! hierarchy the header implies, allocations bounded by the file's own size). Frames are
//! checked against their checksum and decompressed into exactly the size the header implies:
//! a frame that decompresses to more or less is corrupt.

use crate::model::tf::TransferFunction;
use super::format::*;
use std::path::{Path, PathBuf};

/// Why a `.fv` file, or a frame of it, could not be read. Each names the file (and the brick).
#[derive(Debug, thiserror::Error)]
#[allow(missing_docs, reason = "a variant\'s fields are what its message names")]
pub enum ReadError {
    /// The file could not be opened or mapped.
    #[error("{file}: {source}")]
    Io { file: PathBuf, source: std::io::Error },
    /// The header or index lies, or is of a version this build does not read.
    #[error("{file}: {source}")]
    Format { file: PathBuf, source: FormatError },
    /// A frame that does not decode to what the index says.
    #[error("{file}: brick {brick} (level {level}, {coord:?}) frame {frame}: {detail}")]
    Frame { file: PathBuf, brick: u64, level: u8, coord: [u32; 3], frame: usize, detail: String },
}

/// The bytes of a file: a memory map, or a buffer (tests, fuzzing).
type Bytes = Box<dyn std::ops::Deref<Target = [u8]> + Send + Sync>;

thread_local! {
    /// One zstd context per thread: creating one per frame costs more than small frames take.
    static DECOMPRESSOR: std::cell::RefCell<zstd::bulk::Decompressor<'static>> =
        std::cell::RefCell::new(zstd::bulk::Decompressor::new().expect("a zstd context"));
}

/// Largest optical depth a decoded plane holds: attenuation below e^-40 is zero to any image.
pub(crate) const TAU_MAX: f32 = 40.0;

/// Half float bits to f32, for every bit pattern.
fn f16_table() -> &'static [f32] {
    static T: std::sync::OnceLock<Vec<f32>> = std::sync::OnceLock::new();
    T.get_or_init(|| (0..=u16::MAX).map(|b| half::f16::from_bits(b).to_f32()).collect())
}

/// Octahedral normal bytes to a unit vector, for every pair.
fn normal_table() -> &'static [[f32; 3]] {
    static T: std::sync::OnceLock<Vec<[f32; 3]>> = std::sync::OnceLock::new();
    T.get_or_init(|| (0..=u16::MAX).map(|b| decode_normal(b.to_le_bytes())).collect())
}

/// Quantised attenuation to optical depth, for every value of a quantisation (attenuation 0
/// maps to `tau_max`).
fn tau_table(q: Quant, tau_max: f32) -> Vec<f32> {
    let n = q.max() as usize + 1;
    (0..n).map(|v| if v == 0 { tau_max } else { (-(v as f64 / q.max()).ln()).min(tau_max as f64) as f32 }).collect()
}

/// A packed `.fv` file, memory-mapped: its header, layout, transfer function and index, checked
/// when opened; frames are read and checked as they are asked for (`docs/format.md`).
pub struct FvFile {
    path: PathBuf,
    map: Bytes,
    /// The header, as stored.
    pub header: Header,
    /// The octree's levels and bricks, from the header.
    pub layout: Layout,
    /// The transfer function the file was packed with.
    pub tf: TransferFunction,
    /// Transfer-function samples per axis each voxel was classified with
    /// ([`crate::model::classify`]).
    pub classify_samples: usize,
    /// The index: one entry a brick, where its frames are.
    pub entries: Vec<IndexEntry>,
    tau_tables: std::sync::OnceLock<Vec<f32>>,
}

/// A decoded voxel frame: per block, premultiplied emission, extinction (per world length) and
/// unit normal (zero if flat). Held as the frame's own bytes (10 a block, checked when decoded)
/// and expanded per read through tables: a third of the memory of floats, and nothing to
/// allocate or convert beyond the decompression.
pub struct BrickVoxels {
    /// Planes of little-endian halves (emission r, g, b, extinction), then the octahedral
    /// normals, `n` blocks each (docs/format.md).
    raw: Vec<u8>,
    n: usize,
    /// The blocks with emission (the others add nothing to an image), in index order.
    active: Vec<u32>,
}

impl BrickVoxels {
    /// Checks a decompressed voxel frame of `n` blocks (of the length the header implies) and
    /// keeps it; the first value that is not finite and non-negative is returned as (plane: 0-2
    /// emission, 3 extinction; block; value).
    pub(crate) fn from_frame(raw: Vec<u8>, n: usize) -> Result<BrickVoxels, (usize, usize, f32)> {
        assert_eq!(raw.len(), VOXEL_RECORD_LEN * n, "a voxel frame of {n} blocks");
        // Emission and extinction finite and not negative (-0 allowed): an f16 with exponent
        // bits all set is infinite or NaN, one with the sign set and anything else negative.
        let valid = |h: u16| (h & 0x7c00) != 0x7c00 && (h & 0x8000 == 0 || h == 0x8000);
        let halves = |c: usize| raw[2 * c * n..2 * (c + 1) * n].chunks_exact(2).map(|b| u16::from_le_bytes([b[0], b[1]]));
        if !(0..4).all(|c| halves(c).fold(true, |ok, h| ok & valid(h))) {
            let (c, i, h) = (0..4).flat_map(|c| halves(c).enumerate().map(move |(i, h)| (c, i, h))).find(|&(_, _, h)| !valid(h)).expect("an invalid half");
            return Err((c, i, f16_table()[h as usize]));
        }
        let active = (0..n).filter(|&i| super::codec::emits(&raw, n, i)).map(|i| i as u32).collect();
        Ok(BrickVoxels { raw, n, active })
    }

    /// Blocks in the brick.
    pub fn len(&self) -> usize {
        self.n
    }

    /// Whether the brick holds no block with material.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    #[inline]
    fn half(&self, plane: usize, i: usize) -> u16 {
        let o = 2 * (plane * self.n + i);
        u16::from_le_bytes([self.raw[o], self.raw[o + 1]])
    }

    /// Premultiplied emission of block `i`.
    #[inline]
    pub fn emission(&self, i: usize) -> [f32; 3] {
        let t = f16_table();
        [t[self.half(0, i) as usize], t[self.half(1, i) as usize], t[self.half(2, i) as usize]]
    }

    /// Extinction of block `i`, per world length.
    #[inline]
    pub fn sigma(&self, i: usize) -> f32 {
        f16_table()[self.half(3, i) as usize]
    }

    /// The stored bits of block `i`'s extinction (a half; [`BrickVoxels::sigma`] is its value).
    #[inline]
    pub(crate) fn sigma_bits(&self, i: usize) -> u16 {
        self.half(3, i)
    }

    /// Unit normal of block `i` (zero if flat).
    #[inline]
    pub fn normal(&self, i: usize) -> [f32; 3] {
        normal_table()[self.half(4, i) as usize]
    }

    /// The blocks with emission, in index order.
    pub fn active(&self) -> &[u32] {
        &self.active
    }

    /// Bytes held.
    pub fn bytes(&self) -> u64 {
        (self.raw.len() + 4 * self.active.len()) as u64
    }
}

impl FvFile {
    /// Opens and checks `path` (magic, version, header and index checksums, every offset).
    pub fn open(path: &Path) -> Result<FvFile, ReadError> {
        let io = |e| ReadError::Io { file: path.to_path_buf(), source: e };
        let file = std::fs::File::open(path).map_err(io)?;
        // SAFETY: the map is read-only and private to this process. If another process
        // truncates the file while it is mapped, reads fault; that is the documented limit of
        // memory-mapped readers and why pack writes under a temporary name and renames.
        #[allow(unsafe_code, reason = "the file mapping: the one unsafe call outside crate::simd")]
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(io)?;
        Self::from_bytes(path, Box::new(map))
    }

    /// Validates and opens a file already in memory; `path` names it in errors.
    pub fn from_bytes(path: &Path, map: Bytes) -> Result<FvFile, ReadError> {
        let fmt = |e| ReadError::Format { file: path.to_path_buf(), source: e };
        let len = map.len() as u64;
        let header = Header::decode(&map, len).map_err(fmt)?;
        let layout = header.layout().map_err(fmt)?;
        let tf_bytes = &map[header.tf_offset as usize..(header.tf_offset + header.tf_len) as usize];
        if xxhash_rust::xxh3::xxh3_64(tf_bytes) != header.tf_hash {
            return Err(fmt(FormatError::Corrupt { what: "transfer function", detail: "checksum mismatch".into() }));
        }
        let tf_text = std::str::from_utf8(tf_bytes)
            .map_err(|_| fmt(FormatError::Corrupt { what: "transfer function", detail: "not UTF-8".into() }))?;
        let tf = TransferFunction::from_json(tf_text)
            .map_err(|d| fmt(FormatError::Corrupt { what: "transfer function", detail: d }))?;
        // Files from before the key was written were classified at the voxels' centres.
        let classify_samples = match serde_json::from_str::<serde_json::Value>(tf_text).ok().and_then(|v| v.get("classify_samples").cloned()) {
            None => 1,
            Some(v) => match v.as_u64() {
                Some(k) if (1..=crate::model::classify::MAX_SAMPLES as u64).contains(&k) => k as usize,
                _ => return Err(fmt(FormatError::Corrupt { what: "transfer function", detail: format!("classify_samples {v}: not 1 to {}", crate::model::classify::MAX_SAMPLES) })),
            },
        };
        let index = &map[header.index_offset as usize..(header.index_offset + header.index_len) as usize];
        if xxhash_rust::xxh3::xxh3_64(index) != header.index_hash {
            return Err(fmt(FormatError::Corrupt { what: "index", detail: "checksum mismatch".into() }));
        }
        // Frames lie between the header and the transfer function.
        let payload_end = header.tf_offset;
        let entries = index
            .chunks_exact(header.index_entry_len())
            .enumerate()
            .map(|(i, b)| IndexEntry::decode(b, i as u64, &layout, payload_end, header.directions))
            .collect::<Result<Vec<_>, _>>()
            .map_err(fmt)?;
        Ok(FvFile { path: path.to_path_buf(), map, header, layout, tf, classify_samples, entries, tau_tables: std::sync::OnceLock::new() })
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// A key for the file's content: the header's own checksum, which covers those of the index
    /// (and so of every frame) and of the transfer function.
    pub fn content_key(&self) -> u64 {
        let o = HEADER_LEN - 8; // the header checksum closes the header (docs/format.md)
        u64::from_le_bytes(self.map[o..o + 8].try_into().unwrap())
    }

    /// The file's size in bytes.
    pub fn file_len(&self) -> u64 {
        self.map.len() as u64
    }

    fn frame_err(&self, brick: u64, frame: usize, detail: String) -> ReadError {
        let e = &self.entries[brick as usize];
        ReadError::Frame { file: self.path.clone(), brick, level: e.level, coord: e.coord, frame, detail }
    }

    /// The compressed bytes of a frame, checksum verified.
    pub fn raw_frame(&self, brick: u64, frame: usize) -> Result<&[u8], ReadError> {
        let e = self.entries.get(brick as usize).ok_or_else(|| ReadError::Frame {
            file: self.path.clone(),
            brick,
            level: 0,
            coord: [0; 3],
            frame,
            detail: "no such brick".into(),
        })?;
        if e.is_empty() {
            return Err(self.frame_err(brick, frame, "the brick is empty and has no frames".into()));
        }
        let r = e.frames[frame];
        // In bounds: checked when the index was decoded.
        let bytes = &self.map[r.offset as usize..r.offset as usize + r.len as usize];
        if xxhash_rust::xxh3::xxh3_64(bytes) != r.hash {
            return Err(self.frame_err(brick, frame, "checksum mismatch".into()));
        }
        Ok(bytes)
    }

    /// A frame decompressed and decoded ([`super::codec`]), exactly the size the header
    /// implies. A direction frame needs its brick's voxel frame (which blocks emit): decoded
    /// here; `direction_frame` takes it from the caller.
    pub fn frame(&self, brick: u64, frame: usize) -> Result<Vec<u8>, ReadError> {
        if frame == 0 {
            let raw = self.decompressed(brick, 0)?;
            let b = self.header.brick as usize;
            return super::codec::palette_decode(&raw, b * b * b).map_err(|e| self.frame_err(brick, frame, e));
        }
        let v = self.voxels(brick)?;
        self.direction_frame(brick, frame, &v)
    }

    fn decompressed(&self, brick: u64, frame: usize) -> Result<Vec<u8>, ReadError> {
        let raw = self.raw_frame(brick, frame)?;
        let cap = self.header.stored_frame_capacity(frame);
        DECOMPRESSOR.with(|d| d.borrow_mut().decompress(raw, cap)).map_err(|e| self.frame_err(brick, frame, format!("zstd: {e}")))
    }

    /// Direction frame `frame` (1 or more) of a brick whose decoded voxels are `voxels`: a
    /// value for every block, 0 for those that do not emit.
    pub(crate) fn direction_frame(&self, brick: u64, frame: usize, voxels: &BrickVoxels) -> Result<Vec<u8>, ReadError> {
        let raw = self.decompressed(brick, frame)?;
        super::codec::sequence_decode(&raw, voxels.active(), voxels.len(), self.header.quant).map_err(|e| self.frame_err(brick, frame, e))
    }

    /// Brick `brick`'s voxel frame, decoded and checked.
    pub fn voxels(&self, brick: u64) -> Result<BrickVoxels, ReadError> {
        let raw = self.frame(brick, 0)?;
        let n = (self.header.brick as usize).pow(3);
        BrickVoxels::from_frame(raw, n).map_err(|(plane, i, v)| self.frame_err(brick, 0, format!("{} {v} at block {i}", if plane < 3 { "emission" } else { "extinction" })))
    }

    /// Attenuation toward lattice direction `d` of every block of a brick (0 for the blocks
    /// that do not emit).
    pub fn attenuation(&self, brick: u64, d: usize) -> Result<Vec<f32>, ReadError> {
        assert!(d < self.header.directions.count(), "direction index {d}");
        let raw = self.frame(brick, 1 + d)?;
        let q = self.header.quant;
        let inv = 1.0 / q.max() as f32;
        Ok(match q {
            Quant::U8 => raw.iter().map(|&a| a as f32 * inv).collect(),
            Quant::U16 => raw.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]]) as f32 * inv).collect(),
        })
    }

    /// Optical depth toward lattice direction `d` of every block of a brick whose decoded
    /// voxels are `voxels`, capped at `TAU_MAX` (where the stored attenuation is 0, and for
    /// the blocks that do not emit).
    pub fn tau_plane(&self, brick: u64, d: usize, voxels: &BrickVoxels) -> Result<Vec<f32>, ReadError> {
        assert!(d < self.header.directions.count(), "direction index {d}");
        let raw = self.direction_frame(brick, 1 + d, voxels)?;
        let q = self.header.quant;
        let table = self.tau_tables.get_or_init(|| tau_table(q, TAU_MAX));
        Ok(match q {
            Quant::U8 => raw.iter().map(|&a| table[a as usize]).collect(),
            Quant::U16 => raw.chunks_exact(2).map(|c| table[u16::from_le_bytes([c[0], c[1]]) as usize]).collect(),
        })
    }

    /// Reads and checks every frame of every brick; returns the first failure.
    pub fn verify(&self) -> Result<u64, ReadError> {
        let mut frames = 0;
        for (i, e) in self.entries.iter().enumerate() {
            if e.is_empty() {
                continue;
            }
            let v = self.voxels(i as u64)?;
            frames += 1;
            for f in 1..self.header.frames_per_brick() {
                self.direction_frame(i as u64, f, &v)?;
                frames += 1;
            }
        }
        Ok(frames)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A frame of `n` blocks with the given halves per plane (emission r, g, b, extinction),
    /// normals zero.
    fn frame(planes: [&[u16]; 4]) -> Vec<u8> {
        let n = planes[0].len();
        let mut raw: Vec<u8> = planes.iter().flat_map(|p| p.iter().flat_map(|h| h.to_le_bytes())).collect();
        raw.extend(std::iter::repeat_n(0u8, 2 * n));
        raw
    }

    #[test]
    fn a_voxel_frame_is_read_back_and_its_active_blocks_listed() {
        // Block 0 dark (+0 and -0), 1 a subnormal red, 2 one in green, 3 dark with extinction.
        let raw = frame([&[0x0000, 0x0001, 0x0000, 0x8000], &[0x8000, 0x0000, 0x3c00, 0x0000], &[0, 0, 0, 0], &[0x3800, 0x0000, 0x4000, 0x3c00]]);
        let v = BrickVoxels::from_frame(raw, 4).unwrap();
        assert_eq!(v.active(), &[1, 2]);
        assert_eq!(v.emission(2), [0.0, 1.0, 0.0]);
        assert_eq!(v.emission(1)[0], half::f16::from_bits(1).to_f32());
        assert_eq!([v.sigma(0), v.sigma(2), v.sigma(3)], [0.5, 2.0, 1.0]);
        assert_eq!(v.normal(0), normal_table()[0]);
        assert_eq!(v.bytes(), 40 + 8);
    }

    #[test]
    fn a_voxel_frame_with_a_value_not_finite_or_negative_is_refused_by_plane_and_block() {
        for (h, plane, block) in [(0x7e00u16, 3, 2), (0x7c00, 0, 1), (0xbc00, 2, 3), (0xfc00, 1, 0), (0x8001, 3, 1)] {
            let mut planes = [[0u16; 4]; 4];
            planes[plane][block] = h;
            let raw = frame([&planes[0], &planes[1], &planes[2], &planes[3]]);
            let Err((p, i, v)) = BrickVoxels::from_frame(raw, 4) else { panic!("{h:#x} accepted") };
            assert_eq!((p, i), (plane, block), "{h:#x}");
            assert!(!(v.is_finite() && v >= 0.0), "{h:#x} named as {v}");
        }
    }
}
