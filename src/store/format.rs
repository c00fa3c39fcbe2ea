//! The `.fv` file, byte by byte (docs/format.md is the prose twin of this module).
//!
//! ```text
//! offset 0       header (256 bytes, fixed)
//! 256            payload frames (zstd), in the order pack produced them
//! tf_offset      the transfer function as JSON (UTF-8)
//! index_offset   brick_count index entries of index_entry_len(directions) bytes
//! ```
//! Every multi-byte field is little-endian. Enums have explicit values that are never reused.
//! Nothing here trusts the bytes: [`Header::decode`] and [`IndexEntry::decode`] check every
//! field before it is used in arithmetic, and the layout constants are derived from each other
//! and checked at compile time.

use crate::model::directions::Set;

pub(crate) const MAGIC: [u8; 8] = *b"FVOXEL\r\n";
/// 3: voxel frames palette-coded, direction frames holding the values of the blocks that emit
/// only, sequence-delta-coded ([`super::codec`]). Older files (1: the frames as the blocks; 2:
/// direction frames with every block, delta-coded along x) are refused by name and must be
/// packed again.
pub(crate) const VERSION: u32 = 3;
/// Bytes of the header at the start of a file.
pub const HEADER_LEN: usize = 256;
/// One frame reference: offset u64, length u32, xxh3-64 of the compressed bytes u64.
pub(crate) const FRAME_REF_LEN: usize = 8 + 4 + 8;
/// Index entry with the paper's 26 directions ([`index_entry_len`] for any set).
pub const INDEX_ENTRY_LEN: usize = index_entry_len(26);
const _: () = assert!(INDEX_ENTRY_LEN == 612);

/// Frames per brick of a file with `directions` directions.
pub const fn frames_per_brick(directions: usize) -> usize {
    1 + directions
}

/// Index entry: level u8, flags u8, reserved u16, coord 3 x u32, emax f32, amax one u16 per
/// direction, frames one FRAME_REF_LEN per frame (the voxel frame, then one per direction).
pub const fn index_entry_len(directions: usize) -> usize {
    1 + 1 + 2 + 12 + 4 + 2 * directions + FRAME_REF_LEN * frames_per_brick(directions)
}
/// Bytes per block in a voxel frame: emission r, g, b and extinction as f16, normal as 2 bytes.
pub(crate) const VOXEL_RECORD_LEN: usize = 10;
/// Deepest hierarchy a header may claim (a 2^30 voxel side at the smallest brick).
pub(crate) const MAX_LEVELS: u32 = 28;
/// Largest volume a header may claim, as for inputs.
pub(crate) const MAX_VOXELS: u64 = crate::model::volume::MAX_SAMPLES;
/// Longest transfer-function JSON accepted.
pub(crate) const MAX_TF_LEN: u64 = 1 << 20;

/// Header field offsets.
mod at {
    pub(crate) const MAGIC: usize = 0; // 8
    pub(crate) const VERSION: usize = 8; // u32
    pub const HEADER_LEN: usize = 12; // u32
    pub(crate) const DIMS: usize = 16; // 3 x u32
    pub(crate) const LEVELS: usize = 28; // u32
    pub(crate) const BRICK: usize = 32; // u32
    pub const DIRECTIONS: usize = 36; // u32
    pub(crate) const QUANT: usize = 40; // u32
    pub(crate) const CODEC: usize = 44; // u32
    pub(crate) const FILTER: usize = 48; // u32
    pub(crate) const FLAGS: usize = 52; // u32
    pub(crate) const SPACING: usize = 56; // 3 x f64
    pub(crate) const ORIGIN: usize = 80; // 3 x f64
    pub(crate) const TF_OFFSET: usize = 104; // u64
    pub(crate) const TF_LEN: usize = 112; // u64
    pub(crate) const INDEX_OFFSET: usize = 120; // u64
    pub(crate) const INDEX_LEN: usize = 128; // u64
    pub(crate) const BRICK_COUNT: usize = 136; // u64
    pub(crate) const INDEX_HASH: usize = 144; // u64
    pub(crate) const TF_HASH: usize = 152; // u64
    pub(crate) const KERNEL_EDGE: usize = 160; // f64: the world edge of a level-0 block's cube
    // 168..248 reserved, zero
    pub(crate) const HEADER_HASH: usize = 248; // u64: xxh3 of bytes 0..248
}
const _: () = assert!(at::HEADER_HASH + 8 == HEADER_LEN);

/// How attenuation and emission are quantised.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum Quant {
    /// One byte a value.
    U8 = 1,
    /// Two bytes a value, little-endian.
    U16 = 2,
}

impl Quant {
    /// Bytes of one stored value.
    pub fn bytes(self) -> usize {
        match self {
            Quant::U8 => 1,
            Quant::U16 => 2,
        }
    }
    /// The largest stored value (attenuation 1).
    pub fn max(self) -> f64 {
        match self {
            Quant::U8 => 255.0,
            Quant::U16 => 65535.0,
        }
    }
}

/// How frames are compressed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum Codec {
    /// zstd.
    Zstd = 1,
}

pub use crate::model::octree::Filter;

/// A file that lies, or that this version cannot read.
#[derive(Debug, thiserror::Error)]
#[allow(missing_docs, reason = "a variant\'s fields are what its message names")]
pub enum FormatError {
    /// The file contradicts itself or the format (`what` names the part).
    #[error("corrupt {what}: {detail}")]
    Corrupt { what: &'static str, detail: String },
    /// A valid file of a version or feature this build does not read.
    #[error("unsupported {what}: {detail}")]
    Unsupported { what: &'static str, detail: String },
}

fn corrupt(what: &'static str, detail: impl Into<String>) -> FormatError {
    FormatError::Corrupt { what, detail: detail.into() }
}

/// The header, field by field as `docs/format.md` lays it out.
#[derive(Clone, Debug, PartialEq)]
pub struct Header {
    /// Voxels along x, y and z.
    pub dims: [u32; 3],
    /// Octree levels (level 0 the voxels).
    pub levels: u32,
    /// Blocks per brick side.
    pub brick: u32,
    /// The stored direction set; its order is the header value (1: the paper's 26).
    pub directions: Set,
    /// How attenuation is quantised.
    pub quant: Quant,
    /// How frames are compressed.
    pub codec: Codec,
    /// The hierarchy filter the levels were made with.
    pub filter: Filter,
    /// Voxel spacing along each axis, in world units.
    pub spacing: [f64; 3],
    /// World position of voxel (0, 0, 0)'s corner.
    pub origin: [f64; 3],
    /// Where the transfer function's JSON is, and its length.
    pub tf_offset: u64,
    /// See `tf_offset`.
    pub tf_len: u64,
    /// Where the index is, and its length.
    pub index_offset: u64,
    /// See `index_offset`.
    pub index_len: u64,
    /// Bricks in the index, every level.
    pub brick_count: u64,
    /// xxh3 of the index.
    pub index_hash: u64,
    /// xxh3 of the transfer function's JSON.
    pub tf_hash: u64,
    /// The edge of the cube a voxel counts as (the cube root of its volume).
    pub kernel_edge: f64,
}

fn u32_at(b: &[u8], o: usize) -> u32 {
    u32::from_le_bytes(b[o..o + 4].try_into().unwrap())
}
fn u64_at(b: &[u8], o: usize) -> u64 {
    u64::from_le_bytes(b[o..o + 8].try_into().unwrap())
}
fn f64_at(b: &[u8], o: usize) -> f64 {
    f64::from_le_bytes(b[o..o + 8].try_into().unwrap())
}

/// Geometry of the hierarchy implied by dims and brick size: what a header must agree with.
#[derive(Clone, Debug, PartialEq)]
pub struct Layout {
    /// Voxels along x, y and z.
    pub dims: [u64; 3],
    /// Blocks per brick side.
    pub brick: u64,
    /// Per level: block grid dims and brick grid dims.
    pub level_dims: Vec<[u64; 3]>,
    /// See `level_dims`.
    pub level_bricks: Vec<[u64; 3]>,
    /// Index of the first brick of each level in the index (and one past the last).
    pub level_start: Vec<u64>,
}

impl Layout {
    /// Levels run from 0 (voxels) up to the first whose blocks fit in a single brick.
    pub fn new(dims: [u64; 3], brick: u64) -> Result<Layout, FormatError> {
        if dims.iter().any(|&d| d == 0 || d > u32::MAX as u64) {
            return Err(corrupt("header", format!("dims {dims:?}")));
        }
        let voxels = dims[0].checked_mul(dims[1]).and_then(|v| v.checked_mul(dims[2]));
        if voxels.is_none_or(|v| v > MAX_VOXELS) {
            return Err(corrupt("header", format!("dims {dims:?} exceed 2^40 voxels")));
        }
        if !(brick.is_power_of_two() && (2..=256).contains(&brick)) {
            return Err(corrupt("header", format!("brick size {brick} (a power of two from 2 to 256)")));
        }
        let mut level_dims = Vec::new();
        let mut level_bricks = Vec::new();
        let mut level_start = vec![0u64];
        let mut d = dims;
        loop {
            let b = [d[0].div_ceil(brick), d[1].div_ceil(brick), d[2].div_ceil(brick)];
            level_dims.push(d);
            level_bricks.push(b);
            let last = *level_start.last().unwrap();
            level_start.push(last + b[0] * b[1] * b[2]);
            if b == [1, 1, 1] {
                break;
            }
            if level_dims.len() as u32 >= MAX_LEVELS {
                return Err(corrupt("header", "more levels than the format allows"));
            }
            d = [d[0].div_ceil(2), d[1].div_ceil(2), d[2].div_ceil(2)];
        }
        Ok(Layout { dims, brick, level_dims, level_bricks, level_start })
    }

    /// Octree levels.
    pub fn levels(&self) -> usize {
        self.level_dims.len()
    }

    /// Bricks of every level.
    pub fn brick_count(&self) -> u64 {
        *self.level_start.last().unwrap()
    }

    /// Index position of brick `c` of level `l` (x fastest, then y, then z).
    pub fn brick_index(&self, l: usize, c: [u64; 3]) -> u64 {
        let b = self.level_bricks[l];
        self.level_start[l] + c[0] + b[0] * (c[1] + b[1] * c[2])
    }

    /// Level and brick coordinates of index position `i`.
    pub fn brick_at(&self, i: u64) -> (usize, [u64; 3]) {
        let l = self.level_start.partition_point(|&s| s <= i) - 1;
        let r = i - self.level_start[l];
        let b = self.level_bricks[l];
        (l, [r % b[0], (r / b[0]) % b[1], r / (b[0] * b[1])])
    }

}

impl Header {
    /// The layout the header implies, checked against it.
    pub fn layout(&self) -> Result<Layout, FormatError> {
        Layout::new([self.dims[0] as u64, self.dims[1] as u64, self.dims[2] as u64], self.brick as u64)
    }

    /// Bytes of one index entry of this file.
    pub fn index_entry_len(&self) -> usize {
        index_entry_len(self.directions.count())
    }

    /// Frames per brick of this file: the voxel frame and one per direction.
    pub fn frames_per_brick(&self) -> usize {
        frames_per_brick(self.directions.count())
    }

    /// Decoded length of frame `f` of a brick: the voxel frame holds 3 f16 emission
    /// planes, an f16 extinction plane and an octahedral normal (2 bytes) per block; a direction frame one quantised
    /// attenuation per block.
    pub fn frame_len(&self, f: usize) -> usize {
        let blocks = (self.brick as usize).pow(3);
        if f == 0 {
            blocks * VOXEL_RECORD_LEN
        } else {
            blocks * self.quant.bytes()
        }
    }

    /// Largest decompressed length of frame `f` as stored: a direction frame at most its
    /// decoded length (a value per block), a palette-coded voxel frame at most
    /// [`voxel_frame_capacity`].
    pub(crate) fn stored_frame_capacity(&self, f: usize) -> usize {
        if f == 0 {
            voxel_frame_capacity((self.brick as usize).pow(3))
        } else {
            self.frame_len(f)
        }
    }

    /// The header's bytes, its checksum last.
    pub fn encode(&self) -> [u8; HEADER_LEN] {
        let mut b = [0u8; HEADER_LEN];
        b[at::MAGIC..at::MAGIC + 8].copy_from_slice(&MAGIC);
        let mut put32 = |o: usize, v: u32| b[o..o + 4].copy_from_slice(&v.to_le_bytes());
        put32(at::VERSION, VERSION);
        put32(at::HEADER_LEN, HEADER_LEN as u32);
        for k in 0..3 {
            put32(at::DIMS + 4 * k, self.dims[k]);
        }
        put32(at::LEVELS, self.levels);
        put32(at::BRICK, self.brick);
        put32(at::DIRECTIONS, self.directions.order() as u32);
        put32(at::QUANT, self.quant as u32);
        put32(at::CODEC, self.codec as u32);
        put32(at::FILTER, self.filter as u32);
        put32(at::FLAGS, 0);
        let mut put64 = |o: usize, v: [u8; 8]| b[o..o + 8].copy_from_slice(&v);
        for k in 0..3 {
            put64(at::SPACING + 8 * k, self.spacing[k].to_le_bytes());
            put64(at::ORIGIN + 8 * k, self.origin[k].to_le_bytes());
        }
        put64(at::TF_OFFSET, self.tf_offset.to_le_bytes());
        put64(at::TF_LEN, self.tf_len.to_le_bytes());
        put64(at::INDEX_OFFSET, self.index_offset.to_le_bytes());
        put64(at::INDEX_LEN, self.index_len.to_le_bytes());
        put64(at::BRICK_COUNT, self.brick_count.to_le_bytes());
        put64(at::INDEX_HASH, self.index_hash.to_le_bytes());
        put64(at::TF_HASH, self.tf_hash.to_le_bytes());
        put64(at::KERNEL_EDGE, self.kernel_edge.to_le_bytes());
        let h = xxhash_rust::xxh3::xxh3_64(&b[..at::HEADER_HASH]);
        b[at::HEADER_HASH..].copy_from_slice(&h.to_le_bytes());
        b
    }

    /// Decodes and validates a header against the length of the file it came from.
    pub fn decode(b: &[u8], file_len: u64) -> Result<Header, FormatError> {
        if b.len() < 8 || b[..8] != MAGIC {
            return Err(corrupt("header", "bad magic: not a .fv file"));
        }
        if b.len() < HEADER_LEN {
            return Err(corrupt("header", format!("file is {} bytes, shorter than a header ({HEADER_LEN})", b.len())));
        }
        let version = u32_at(b, at::VERSION);
        if version != VERSION {
            return Err(FormatError::Unsupported { what: "version", detail: if (1..VERSION).contains(&version) {
                format!("{version} (this reader knows {VERSION}: pack the volume again)")
            } else {
                format!("{version} (this reader knows {VERSION})")
            } });
        }
        let stored = u64_at(b, at::HEADER_HASH);
        if xxhash_rust::xxh3::xxh3_64(&b[..at::HEADER_HASH]) != stored {
            return Err(corrupt("header", "checksum mismatch"));
        }
        if u32_at(b, at::HEADER_LEN) as usize != HEADER_LEN {
            return Err(corrupt("header", "header length field"));
        }
        let dims = [u32_at(b, at::DIMS), u32_at(b, at::DIMS + 4), u32_at(b, at::DIMS + 8)];
        let enum_err = |what: &'static str, v: u32| FormatError::Unsupported { what, detail: format!("value {v}") };
        let order = u32_at(b, at::DIRECTIONS);
        let directions = Set::of_order(order as usize).ok_or_else(|| enum_err("direction set", order))?;
        let quant = match u32_at(b, at::QUANT) {
            1 => Quant::U8,
            2 => Quant::U16,
            v => return Err(enum_err("quantisation", v)),
        };
        let codec = match u32_at(b, at::CODEC) {
            1 => Codec::Zstd,
            v => return Err(enum_err("codec", v)),
        };
        let filter = match u32_at(b, at::FILTER) {
            1 => Filter::Geometric,
            2 => Filter::EnergyPreserving,
            v => return Err(enum_err("filter", v)),
        };
        let spacing = [f64_at(b, at::SPACING), f64_at(b, at::SPACING + 8), f64_at(b, at::SPACING + 16)];
        let origin = [f64_at(b, at::ORIGIN), f64_at(b, at::ORIGIN + 8), f64_at(b, at::ORIGIN + 16)];
        if spacing.iter().any(|s| !(s.is_finite() && *s > 0.0)) || origin.iter().any(|o| !o.is_finite()) {
            return Err(corrupt("header", format!("spacing {spacing:?} origin {origin:?}")));
        }
        let h = Header {
            dims,
            levels: u32_at(b, at::LEVELS),
            brick: u32_at(b, at::BRICK),
            directions,
            quant,
            codec,
            filter,
            spacing,
            origin,
            tf_offset: u64_at(b, at::TF_OFFSET),
            tf_len: u64_at(b, at::TF_LEN),
            index_offset: u64_at(b, at::INDEX_OFFSET),
            index_len: u64_at(b, at::INDEX_LEN),
            brick_count: u64_at(b, at::BRICK_COUNT),
            index_hash: u64_at(b, at::INDEX_HASH),
            tf_hash: u64_at(b, at::TF_HASH),
            kernel_edge: f64_at(b, at::KERNEL_EDGE),
        };
        // Validate the geometry before any arithmetic that depends on it.
        let layout = h.layout()?;
        if layout.levels() as u32 != h.levels {
            return Err(corrupt("header", format!("{} levels, but dims and brick size imply {}", h.levels, layout.levels())));
        }
        if layout.brick_count() != h.brick_count {
            return Err(corrupt("header", format!("{} bricks, but the hierarchy has {}", h.brick_count, layout.brick_count())));
        }
        if !(h.kernel_edge.is_finite() && h.kernel_edge > 0.0) {
            return Err(corrupt("header", format!("kernel edge {}", h.kernel_edge)));
        }
        let want_index = h.brick_count.checked_mul(h.index_entry_len() as u64).ok_or_else(|| corrupt("header", "index size overflows"))?;
        if h.index_len != want_index {
            return Err(corrupt("header", format!("index is {} bytes, {} bricks need {want_index}", h.index_len, h.brick_count)));
        }
        let end = |off: u64, len: u64, what: &'static str| -> Result<(), FormatError> {
            let e = off.checked_add(len).ok_or_else(|| corrupt(what, "offset + length overflows"))?;
            if off < HEADER_LEN as u64 || e > file_len {
                return Err(corrupt(what, format!("bytes {off}..{e} lie outside the file's {file_len}")));
            }
            Ok(())
        };
        end(h.index_offset, h.index_len, "index")?;
        if h.tf_len > MAX_TF_LEN {
            return Err(corrupt("transfer function", format!("{} bytes", h.tf_len)));
        }
        end(h.tf_offset, h.tf_len, "transfer function")?;
        if h.tf_offset.saturating_add(h.tf_len) > h.index_offset {
            return Err(corrupt("transfer function", "overlaps the index"));
        }
        Ok(h)
    }
}

/// Where one frame lies in the file.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FrameRef {
    /// Bytes from the start of the file.
    pub offset: u64,
    /// Bytes stored (compressed).
    pub len: u32,
    /// xxh3 of the stored bytes.
    pub hash: u64,
}

/// The brick holds no material: nothing emits or absorbs, and it has no frames.
pub(crate) const FLAG_EMPTY: u8 = 1;

/// One brick of one level: where its frames are and what the renderer may decide without them.
#[derive(Clone, Debug, PartialEq)]
pub struct IndexEntry {
    /// The brick's level.
    pub level: u8,
    /// Flags (`FLAG_EMPTY`: no material, no frames).
    pub flags: u8,
    /// The brick's position in its level's brick grid.
    pub coord: [u32; 3],
    /// Largest emission channel of any block: the voxel frame's quantisation scale.
    pub emax: f32,
    /// Largest attenuation toward each lattice direction over the brick's non-empty blocks,
    /// quantised up (A * 65535, rounded toward +inf), so a bound, never an underestimate.
    pub amax: Vec<u16>,
    /// The voxel frame, then one per direction.
    pub frames: Vec<FrameRef>,
}

impl IndexEntry {
    /// The entry of a brick without material.
    pub fn empty(level: u8, coord: [u32; 3], set: Set) -> Self {
        IndexEntry { level, flags: FLAG_EMPTY, coord, emax: 0.0, amax: vec![0; set.count()], frames: vec![FrameRef::default(); frames_per_brick(set.count())] }
    }

    /// Whether the brick holds no material.
    pub fn is_empty(&self) -> bool {
        self.flags & FLAG_EMPTY != 0
    }

    /// Appends the entry's bytes to `out`.
    pub fn encode(&self, out: &mut Vec<u8>) {
        out.push(self.level);
        out.push(self.flags);
        out.extend_from_slice(&[0, 0]);
        for c in self.coord {
            out.extend_from_slice(&c.to_le_bytes());
        }
        out.extend_from_slice(&self.emax.to_le_bytes());
        for &a in &self.amax {
            out.extend_from_slice(&a.to_le_bytes());
        }
        for f in &self.frames {
            out.extend_from_slice(&f.offset.to_le_bytes());
            out.extend_from_slice(&f.len.to_le_bytes());
            out.extend_from_slice(&f.hash.to_le_bytes());
        }
    }

    /// Decodes entry `i` and checks it against the layout and the payload region.
    pub fn decode(b: &[u8], i: u64, layout: &Layout, payload_end: u64, set: Set) -> Result<IndexEntry, FormatError> {
        let directions = set.count();
        debug_assert_eq!(b.len(), index_entry_len(directions));
        let bad = |detail: String| corrupt("index", format!("brick {i}: {detail}"));
        let level = b[0];
        let flags = b[1];
        if flags & !FLAG_EMPTY != 0 || b[2] != 0 || b[3] != 0 {
            return Err(bad(format!("unknown flags {flags:#x}")));
        }
        let coord = [u32_at(b, 4), u32_at(b, 8), u32_at(b, 12)];
        let (want_level, want_coord) = layout.brick_at(i);
        if level as usize != want_level || coord.map(|c| c as u64) != want_coord {
            return Err(bad(format!("is level {level} brick {coord:?}, but position {i} holds level {want_level} brick {want_coord:?}")));
        }
        let emax = f32::from_le_bytes(b[16..20].try_into().unwrap());
        if !(emax.is_finite() && emax >= 0.0) {
            return Err(bad(format!("emax {emax}")));
        }
        let amax: Vec<u16> = (0..directions).map(|k| u16::from_le_bytes(b[20 + 2 * k..22 + 2 * k].try_into().unwrap())).collect();
        let mut frames = vec![FrameRef::default(); frames_per_brick(directions)];
        let base = 20 + 2 * directions;
        for (k, f) in frames.iter_mut().enumerate() {
            let o = base + k * FRAME_REF_LEN;
            *f = FrameRef { offset: u64_at(b, o), len: u32_at(b, o + 8), hash: u64_at(b, o + 12) };
            let empty = flags & FLAG_EMPTY != 0;
            if empty {
                if f.len != 0 {
                    return Err(bad(format!("empty brick with a {}-byte frame {k}", f.len)));
                }
                continue;
            }
            let end = f.offset.checked_add(f.len as u64).ok_or_else(|| bad("frame end overflows".into()))?;
            if f.len == 0 || f.offset < HEADER_LEN as u64 || end > payload_end {
                return Err(bad(format!("frame {k} at {}..{end} lies outside the payload (256..{payload_end})", f.offset)));
            }
        }
        Ok(IndexEntry { level, flags, coord, emax, amax, frames })
    }
}

/// Octahedral encoding of a unit normal in two bytes (zero vector: (128, 128) is not used by
/// unit vectors' rounding in practice, so zero is stored as (0, 0) and decoded as zero).
pub(crate) fn encode_normal(n: [f32; 3]) -> [u8; 2] {
    let l1 = n[0].abs() + n[1].abs() + n[2].abs();
    if l1 < 1e-6 {
        return [0, 0];
    }
    let (mut u, mut v) = (n[0] / l1, n[1] / l1);
    if n[2] < 0.0 {
        let (ou, ov) = (u, v);
        u = (1.0 - ov.abs()) * ou.signum();
        v = (1.0 - ou.abs()) * ov.signum();
    }
    let q = |t: f32| ((t * 0.5 + 0.5) * 254.0).round().clamp(0.0, 254.0) as u8 + 1;
    [q(u), q(v)]
}

pub(crate) fn decode_normal(b: [u8; 2]) -> [f32; 3] {
    if b == [0, 0] {
        return [0.0; 3];
    }
    let d = |q: u8| (q.max(1) - 1) as f32 / 254.0 * 2.0 - 1.0;
    let (u, v) = (d(b[0]), d(b[1]));
    let z = 1.0 - u.abs() - v.abs();
    let (x, y) = if z < 0.0 { ((1.0 - v.abs()) * u.signum(), (1.0 - u.abs()) * v.signum()) } else { (u, v) };
    let len = (x * x + y * y + z * z).sqrt();
    [x / len, y / len, z / len]
}

/// The volume geometry of a packed file.
pub fn volume_info(h: &Header) -> crate::model::volume::VolumeInfo {
    crate::model::volume::VolumeInfo { dims: h.dims.map(|d| d as usize), spacing: h.spacing, origin: h.origin }
}

/// Largest stored (decompressed) voxel frame of `n` blocks: the palette count, a palette of
/// `n` entries, 2-byte indices and the normals.
pub const fn voxel_frame_capacity(n: usize) -> usize {
    4 + 8 * n + 2 * n + 2 * n
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header() -> Header {
        Header {
            dims: [100, 60, 33],
            levels: Layout::new([100, 60, 33], 16).unwrap().levels() as u32,
            brick: 16,
            directions: Set::PAPER,
            quant: Quant::U16,
            codec: Codec::Zstd,
            filter: Filter::EnergyPreserving,
            spacing: [0.5, 1.0, 2.0],
            origin: [1.0, -2.0, 3.0],
            tf_offset: 1000,
            tf_len: 100,
            index_offset: 1100,
            index_len: Layout::new([100, 60, 33], 16).unwrap().brick_count() * INDEX_ENTRY_LEN as u64,
            brick_count: Layout::new([100, 60, 33], 16).unwrap().brick_count(),
            index_hash: 7,
            tf_hash: 9,
            kernel_edge: 1.0,
        }
    }

    #[test]
    fn header_round_trips() {
        let h = header();
        let file_len = h.index_offset + h.index_len;
        assert_eq!(Header::decode(&h.encode(), file_len).unwrap(), h);
    }

    #[test]
    fn older_versions_are_refused_with_what_to_do() {
        let h = header();
        for (version, again) in [(1u32, true), (2, true), (4, false)] {
            let mut b = h.encode();
            b[at::VERSION..at::VERSION + 4].copy_from_slice(&version.to_le_bytes());
            let sum = xxhash_rust::xxh3::xxh3_64(&b[..at::HEADER_HASH]);
            b[at::HEADER_HASH..].copy_from_slice(&sum.to_le_bytes());
            let e = Header::decode(&b, h.index_offset + h.index_len).unwrap_err().to_string();
            assert!(e.contains(&format!("version: {version}")) && e.contains("knows 3") && e.contains("pack the volume again") == again, "{e}");
        }
    }

    #[test]
    fn every_header_byte_is_protected() {
        let h = header();
        let file_len = h.index_offset + h.index_len;
        let good = h.encode();
        for i in 0..HEADER_LEN {
            let mut b = good;
            b[i] ^= 0x20;
            assert!(Header::decode(&b, file_len).is_err(), "flipping byte {i} went unnoticed");
        }
        assert!(Header::decode(&good[..100], file_len).is_err());
        assert!(Header::decode(&good, file_len - 1).is_err(), "index past the end of the file");
    }

    #[test]
    fn layout_levels_end_in_one_brick() {
        let l = Layout::new([100, 60, 33], 16).unwrap();
        assert_eq!(l.level_bricks[0], [7, 4, 3]);
        assert_eq!(*l.level_bricks.last().unwrap(), [1, 1, 1]);
        for i in 0..l.brick_count() {
            let (lv, c) = l.brick_at(i);
            assert_eq!(l.brick_index(lv, c), i);
        }
        assert_eq!(Layout::new([1, 1, 1], 32).unwrap().levels(), 1);
    }

    #[test]
    fn normals_round_trip_closely() {
        for n in [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.6, -0.8, 0.0], [0.5773, 0.5773, -0.5773], [-0.1, 0.3, 0.9487]] {
            let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2] as f32).sqrt();
            let n = [n[0] / len, n[1] / len, n[2] / len];
            let d = decode_normal(encode_normal(n));
            let dot = n[0] * d[0] + n[1] * d[1] + n[2] * d[2];
            assert!(dot > 0.999, "{n:?} -> {d:?}");
        }
        assert_eq!(decode_normal(encode_normal([0.0; 3])), [0.0; 3]);
    }
}

