//! `pack`: a volume of any size and a transfer function into one `.fv` file, in bounded memory
//! (DESIGN 4).
//!
//! Pass 1 streams the input once, slice by slice, with a window of three slices for the
//! normals: it builds the voxel frames (emission, normal) of every level and, beside them, one
//! batch of slices behind, sweeps as many of the directions with d_z <= 0 (ascending z) as the
//! memory budget leaves room for. The voxels with material (extinction and emission weight) go
//! to a scratch file beside the output, with each voxel frame's blocks that emit (the blocks a
//! direction frame holds values for, format version 3). Later passes sweep the scratch file
//! for the other directions: those
//! with d_z = +1 descending, any ascending ones left over ascending, as many groups side by
//! side as the budget holds. The paper's 26 directions are swept per ray
//! ([`ShearedSweep`]): a slice costs its voxels with material only. Each direction builds its
//! attenuation frames of every level with the hierarchy filter as the slices go by. Memory is
//! a few slices per direction plus one slab of bricks per level, whatever the depth of the
//! volume.
//!
//! Frames are written in a fixed order: voxel frames (level, slab, brick) as pass 1 finishes
//! them, then each group's direction frames (batch of slices, direction, level, slab, brick),
//! group after group from files of their own. The same job gives the same bytes at any thread
//! count. The output is written under a temporary name and renamed when complete.

use super::format::*;
use crate::model::attenuation::lattice::{z_order, DirectionSweep, ShearedSweep};
use crate::model::classify::Classifier;
use crate::model::octree::{AttAcc, AttFilter, AttRec, Hierarchy, VoxelFilter, VoxelRec};
use crate::model::directions::Set;
use crate::model::tf::CompiledTf;
use crate::model::volume::{SlabReader, VolumeError, VolumeInfo};
use rayon::prelude::*;
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

#[derive(Clone, Debug)]
pub struct PackOptions {
    pub brick: u32,
    pub quant: Quant,
    pub filter: Filter,
    pub zstd_level: i32,
    /// Memory the attenuation sweeps may plan for: how many directions share one pass over the
    /// scratch file. Fewer bytes, more passes.
    pub memory_budget: u64,
    /// The stored direction set (issue 7): the paper's 26, or a denser cube-face lattice.
    pub directions: Set,
    /// Transfer-function samples per axis over each voxel's box ([`crate::model::classify`]):
    /// 1 classifies the voxel at its centre (the paper).
    pub classify_samples: usize,
}

impl Default for PackOptions {
    fn default() -> Self {
        PackOptions {
            brick: 32,
            quant: Quant::U8,
            filter: Filter::EnergyPreserving,
            zstd_level: 3,
            memory_budget: 512 << 20,
            directions: Set::PAPER,
            classify_samples: crate::model::classify::DEFAULT_SAMPLES,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum PackError {
    #[error(transparent)]
    Volume(#[from] VolumeError),
    #[error("{file}: {source}")]
    Io { file: PathBuf, source: std::io::Error },
    #[error("{0}")]
    Format(#[from] FormatError),
    #[error("invalid pack options: {0}")]
    Options(String),
}

/// What pack did.
#[derive(Clone, Debug, serde::Serialize)]
pub struct PackReport {
    pub voxels: u64,
    pub bricks: u64,
    pub empty_bricks: u64,
    pub file_bytes: u64,
    pub seconds: f64,
    /// Seconds of pass 1 (voxels) and of each attenuation pass.
    pub pass_seconds: Vec<f64>,
}

/// Writes frames at the end of the output and remembers where they went.
struct Output {
    path: PathBuf,
    file: BufWriter<File>,
    pos: u64,
    dirty: usize,
}

/// Bytes of one scratch record: a voxel with material's index in its slice (u32), extinction
/// and emission weight (f32).
const SCRATCH_RECORD: usize = 12;

/// The voxels with material of one slice, read back from the scratch file.
#[derive(Default)]
struct Material {
    idx: Vec<u32>,
    xs: Vec<u32>,
    ys: Vec<u32>,
    /// The index of each one's parent block in level 1's slice.
    parent: Vec<u32>,
    sigma: Vec<f32>,
    w: Vec<f32>,
}

impl Material {
    /// Voxel `(x, y)` of a slice `nx` wide, whose level 1 is `pnx` blocks wide.
    fn push(&mut self, x: u32, y: u32, nx: usize, pnx: usize, sigma: f32, w: f32) {
        self.idx.push(x + nx as u32 * y);
        self.xs.push(x);
        self.ys.push(y);
        self.parent.push(x / 2 + pnx as u32 * (y / 2));
        self.sigma.push(sigma);
        self.w.push(w);
    }
}

/// Slices a direction sweeps in a row before the next direction takes them (its state stays
/// in cache), at most; fewer when the voxels with material of that many slices would take more
/// than an eighth of the memory budget. Frames are written batch by batch, so the batch is part
/// of the byte layout (it depends on the job alone).
const SWEEP_BATCH: usize = 8;

/// Bytes a batch of slices may hold per slice cell: its voxels with material (index,
/// coordinates, parent, extinction, weight), their emitting subset's lists, and the input
/// slices received for it.
const BATCH_BYTES_PER_CELL: u64 = 40;

/// Bytes written to a file between forced writebacks.
const WRITEBACK_BYTES: usize = 64 << 20;

impl Output {
    /// Writes one frame and says where it went.
    fn write(&mut self, bytes: &[u8]) -> Result<FrameRef, PackError> {
        let r = FrameRef { offset: self.pos, len: bytes.len() as u32, hash: xxhash_rust::xxh3::xxh3_64(bytes) };
        self.append(bytes)?;
        Ok(r)
    }

    /// Writes bytes at the end.
    fn append(&mut self, bytes: &[u8]) -> Result<(), PackError> {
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
struct TempPath(PathBuf, bool);
impl Drop for TempPath {
    fn drop(&mut self) {
        if !self.1 {
            let _ = std::fs::remove_file(&self.0);
        }
    }
}

/// A finished brick frame: its brick's index position and the compressed bytes.
struct Frame {
    brick: u64,
    slot: usize,
    bytes: Vec<u8>,
    amax: Option<u16>,
    emax: Option<f32>,
    /// A voxel frame's blocks that emit, one bit each (block i: bit i % 64 of word i / 64):
    /// the blocks its direction frames hold values for.
    emits: Option<Vec<u64>>,
}

/// One level of a slice pyramid: the slab of the current brick row being filled (records
/// already encoded for storage), and the parent slice being accumulated from this level's
/// slices at full precision.
struct Level<A: Copy + Default> {
    dims: [usize; 3],
    /// Slab index (z / brick) being filled, and its slices (dims.x * dims.y * brick records).
    slab: Option<usize>,
    slab_buf: Vec<u8>,
    /// Parent slice index being accumulated, and its accumulators.
    parent: Option<usize>,
    acc: Vec<A>,
    /// The rows of `acc` added to since the last flush (sparse feeding only).
    rows: Option<(usize, usize)>,
}

/// Encodes records for storage, for one kind of record of the hierarchy filter.
trait Filtering: Hierarchy {
    /// Bytes of one stored record.
    fn stored_len(&self) -> usize;
    fn store(&self, r: &Self::Rec, out: &mut [u8]);
    /// Whether a record stores anything but zeros (the slab starts zeroed).
    fn stores(&self, r: &Self::Rec) -> bool;
}

/// A pyramid of levels fed with level-0 slices in either z order; completed slabs come out
/// through `emit(level, slab_index, stored_records)`.
struct Pyramid<F: Filtering> {
    filter: F,
    brick: usize,
    levels: Vec<Level<F::Acc>>,
    parent_scratch: Vec<F::Rec>,
    idx_scratch: Vec<u32>,
    grand_scratch: Vec<u32>,
}

type Emit<'a> = dyn FnMut(usize, usize, &[u8]) + 'a;

impl<F: Filtering> Pyramid<F> {
    fn new(filter: F, layout: &Layout) -> Self {
        let levels = layout
            .level_dims
            .iter()
            .enumerate()
            .map(|(l, d)| {
                let dims = [d[0] as usize, d[1] as usize, d[2] as usize];
                let parent_len = layout.level_dims.get(l + 1).map_or(0, |p| (p[0] * p[1]) as usize);
                Level { dims, slab: None, slab_buf: Vec::new(), parent: None, acc: vec![F::Acc::default(); parent_len], rows: None }
            })
            .collect();
        Pyramid { filter, brick: layout.brick as usize, levels, parent_scratch: Vec::new(), idx_scratch: Vec::new(), grand_scratch: Vec::new() }
    }

    /// Feeds slice `z` of level `l`.
    fn push(&mut self, l: usize, z: usize, slice: &[F::Rec], emit: &mut Emit) {
        let b = self.brick;
        let k = self.filter.stored_len();
        let [nx, ny, _] = self.levels[l].dims;
        // Into this level's slab.
        let s = z / b;
        if self.levels[l].slab != Some(s) {
            self.flush_slab(l, emit);
            let lv = &mut self.levels[l];
            lv.slab = Some(s);
            lv.slab_buf.clear();
            lv.slab_buf.resize(nx * ny * b * k, 0);
        }
        let o = (z % b) * nx * ny * k;
        let filter = &self.filter;
        let lv = &mut self.levels[l];
        for (r, out) in slice.iter().zip(lv.slab_buf[o..o + nx * ny * k].chunks_exact_mut(k)) {
            if filter.stores(r) {
                filter.store(r, out);
            }
        }
        // Into the parent slice.
        if l + 1 < self.levels.len() {
            let pz = z / 2;
            if self.levels[l].parent != Some(pz) {
                self.flush_parent(l, emit);
                self.levels[l].parent = Some(pz);
            }
            let pnx = self.levels[l + 1].dims[0];
            let lv = &mut self.levels[l];
            for y in 0..ny {
                let row = &mut lv.acc[pnx * (y / 2)..];
                for x in 0..nx {
                    self.filter.add(&mut row[x / 2], &slice[x + nx * y]);
                }
            }
        }
    }

    /// Feeds slice `z` of level 0 given only its records at `idx` (the rest are default and
    /// neither stored nor counted by the filter: only for filters where that holds), in
    /// increasing index order; `parent[j]` is the index of record j's parent in level 1's
    /// slice (`x / 2 + nx_1 * (y / 2)`).
    fn push_sparse(&mut self, z: usize, idx: &[u32], parent: &[u32], recs: &[F::Rec], emit: &mut Emit) {
        self.push_sparse_at(0, z, idx, parent, recs, emit);
    }

    fn push_sparse_at(&mut self, l: usize, z: usize, idx: &[u32], parent: &[u32], recs: &[F::Rec], emit: &mut Emit) {
        let b = self.brick;
        let k = self.filter.stored_len();
        let [nx, ny, _] = self.levels[l].dims;
        let s = z / b;
        if self.levels[l].slab != Some(s) {
            self.flush_slab(l, emit);
            let lv = &mut self.levels[l];
            lv.slab = Some(s);
            lv.slab_buf.clear();
            lv.slab_buf.resize(nx * ny * b * k, 0);
        }
        let o = (z % b) * nx * ny * k;
        let filter = &self.filter;
        let lv = &mut self.levels[l];
        for (&i, r) in idx.iter().zip(recs) {
            if filter.stores(r) {
                let at = o + i as usize * k;
                filter.store(r, &mut lv.slab_buf[at..at + k]);
            }
        }
        if l + 1 < self.levels.len() {
            let pz = z / 2;
            if self.levels[l].parent != Some(pz) {
                self.flush_parent(l, emit);
                self.levels[l].parent = Some(pz);
            }
            let lv = &mut self.levels[l];
            for (&p, r) in parent.iter().zip(recs) {
                self.filter.add(&mut lv.acc[p as usize], r);
            }
            // Records come in increasing index order: the first and the last bound the rows
            // of parents touched.
            if let (Some(&first), Some(&last)) = (parent.first(), parent.last()) {
                let pnx = self.levels[l + 1].dims[0] as u32;
                let (r0, r1) = ((first / pnx) as usize, (last / pnx) as usize);
                let lv = &mut self.levels[l];
                lv.rows = Some(lv.rows.map_or((r0, r1), |(a, b)| (a.min(r0), b.max(r1))));
            }
        }
    }

    fn flush_parent(&mut self, l: usize, emit: &mut Emit) {
        let Some(pz) = self.levels[l].parent.take() else { return };
        let rows = self.levels[l].rows.take();
        let mut parent = std::mem::take(&mut self.parent_scratch);
        parent.clear();
        if self.filter.sparse() {
            // Only the parents with something in them: the rest store and count nothing.
            let mut idx = std::mem::take(&mut self.idx_scratch);
            let mut grand = std::mem::take(&mut self.grand_scratch);
            idx.clear();
            grand.clear();
            let pnx = self.levels[l + 1].dims[0];
            let gnx = self.levels.get(l + 2).map_or(0, |g| g.dims[0]);
            if let Some((r0, r1)) = rows {
                for y in r0..=r1 {
                    for x in 0..pnx {
                        let i = x + pnx * y;
                        let a = &mut self.levels[l].acc[i];
                        if !self.filter.blank(a) {
                            idx.push(i as u32);
                            grand.push((x / 2 + gnx * (y / 2)) as u32);
                            parent.push(self.filter.finish(a));
                            *a = F::Acc::default();
                        }
                    }
                }
            }
            self.push_sparse_at(l + 1, pz, &idx, &grand, &parent, emit);
            self.idx_scratch = idx;
            self.grand_scratch = grand;
        } else {
            for a in self.levels[l].acc.iter_mut() {
                parent.push(self.filter.finish(a));
                *a = F::Acc::default();
            }
            self.push(l + 1, pz, &parent, emit);
        }
        self.parent_scratch = parent;
    }

    fn flush_slab(&mut self, l: usize, emit: &mut Emit) {
        if let Some(s) = self.levels[l].slab.take() {
            let buf = std::mem::take(&mut self.levels[l].slab_buf);
            emit(l, s, &buf);
            self.levels[l].slab_buf = buf;
        }
    }

    /// Completes every pending parent and slab, level by level.
    fn finish(&mut self, emit: &mut Emit) {
        for l in 0..self.levels.len() {
            self.flush_parent(l, emit);
            self.flush_slab(l, emit);
        }
    }
}

/// Stores a level's records (the slab starts zeroed).
impl Filtering for VoxelFilter {
    fn stored_len(&self) -> usize {
        VOXEL_RECORD_LEN
    }
    fn store(&self, r: &VoxelRec, out: &mut [u8]) {
        for c in 0..3 {
            out[2 * c..2 * c + 2].copy_from_slice(&half::f16::from_f32(r.e[c]).to_bits().to_le_bytes());
        }
        out[6..8].copy_from_slice(&half::f16::from_f32(r.sigma).to_bits().to_le_bytes());
        out[8..10].copy_from_slice(&encode_normal(r.n));
    }
    fn stores(&self, r: &VoxelRec) -> bool {
        r.sigma > 0.0
    }
}

/// One direction's attenuation filter and how its values are quantised.
struct AttStore(AttFilter, Quant);
impl Hierarchy for AttStore {
    type Rec = AttRec;
    type Acc = AttAcc;
    fn add(&self, acc: &mut AttAcc, child: &AttRec) {
        self.0.add(acc, child)
    }
    fn finish(&self, acc: &AttAcc) -> AttRec {
        self.0.finish(acc)
    }
    fn sparse(&self) -> bool {
        self.0.sparse()
    }
    fn blank(&self, acc: &AttAcc) -> bool {
        self.0.blank(acc)
    }
}
impl Filtering for AttStore {
    fn stored_len(&self) -> usize {
        self.1.bytes()
    }
    fn store(&self, r: &AttRec, out: &mut [u8]) {
        // Empty blocks store 0: their attenuation is never used.
        let q = if r.w > 0.0 { quantise(r.a, self.1) } else { 0 };
        match self.1 {
            Quant::U8 => out[0] = q as u8,
            Quant::U16 => out.copy_from_slice(&q.to_le_bytes()),
        }
    }
    fn stores(&self, r: &AttRec) -> bool {
        r.w > 0.0
    }
}

/// What one flush of a level's parent slice makes in the level above, under the energy-
/// preserving filter, in index order: each parent's index in that level's slice, its own
/// parent's index in the level above that, the sum of its children's emission weights, and its
/// weight (a quarter of that sum).
#[derive(Default)]
struct Flush {
    idx: Vec<u32>,
    grand: Vec<u32>,
    wsum: Vec<f64>,
    w: Vec<f64>,
}

/// Which attenuation records exist at every level and their weights, under the energy-
/// preserving filter. Only blocks that emit count there, so this is the same for every
/// direction: computed once for a group of directions, following the control flow of the
/// generic `Pyramid` fed sparse, recording what each of its parent flushes makes, in order.
/// Each direction's `AttPyramid` replays the flushes.
struct Topology {
    levels: Vec<TopoLevel>,
}

struct TopoLevel {
    /// Widths of the levels one and two above (0 past the top).
    pnx: usize,
    gnx: usize,
    /// Parent slice being accumulated, its weight sums, and the rows of it added to.
    parent: Option<usize>,
    wsum: Vec<f64>,
    rows: Option<(usize, usize)>,
}

impl Topology {
    fn new(layout: &Layout) -> Self {
        let d = &layout.level_dims;
        let levels = (0..d.len())
            .map(|l| {
                let width = |m: usize| d.get(m).map_or(0, |p| p[0] as usize);
                let parent_len = d.get(l + 1).map_or(0, |p| (p[0] * p[1]) as usize);
                TopoLevel { pnx: width(l + 1), gnx: width(l + 2), parent: None, wsum: vec![0.0; parent_len], rows: None }
            })
            .collect();
        Topology { levels }
    }

    /// Level `l`'s slice `z` has records whose parents are `parent` and whose weights are `w`
    /// (all positive), in increasing index order.
    fn push(&mut self, l: usize, z: usize, parent: &[u32], w: &[f64], out: &mut Vec<Flush>) {
        if l + 1 >= self.levels.len() {
            return;
        }
        let pz = z / 2;
        if self.levels[l].parent != Some(pz) {
            self.flush(l, out);
            self.levels[l].parent = Some(pz);
        }
        let lv = &mut self.levels[l];
        for (&p, &wv) in parent.iter().zip(w) {
            lv.wsum[p as usize] += wv;
        }
        if let (Some(&first), Some(&last)) = (parent.first(), parent.last()) {
            let pnx = lv.pnx as u32;
            let (r0, r1) = ((first / pnx) as usize, (last / pnx) as usize);
            lv.rows = Some(lv.rows.map_or((r0, r1), |(a, b)| (a.min(r0), b.max(r1))));
        }
    }

    fn flush(&mut self, l: usize, out: &mut Vec<Flush>) {
        let Some(pz) = self.levels[l].parent.take() else { return };
        let lv = &mut self.levels[l];
        let mut f = Flush::default();
        if let Some((r0, r1)) = lv.rows.take() {
            for y in r0..=r1 {
                for x in 0..lv.pnx {
                    let i = x + lv.pnx * y;
                    let ws = std::mem::take(&mut lv.wsum[i]);
                    if ws > 0.0 {
                        f.idx.push(i as u32);
                        f.grand.push((x / 2 + lv.gnx * (y / 2)) as u32);
                        f.wsum.push(ws);
                        f.w.push(ws / 4.0);
                    }
                }
            }
        }
        // Recorded before the flushes its parents' push makes, which a replay meets after it.
        let at = out.len();
        let (grand, w) = (std::mem::take(&mut f.grand), std::mem::take(&mut f.w));
        out.push(f);
        self.push(l + 1, pz, &grand, &w, out);
        (out[at].grand, out[at].w) = (grand, w);
    }

    /// Completes every pending parent, level by level.
    fn finish(&mut self, out: &mut Vec<Flush>) {
        for l in 0..self.levels.len() {
            self.flush(l, out);
        }
    }
}

/// One direction's pyramid of attenuation under the energy-preserving filter, fed the
/// attenuation of level 0's blocks that emit and replaying the group's `Topology` for which
/// parents exist and their weights: per record it stores the quantised value and adds its
/// weighted attenuation to its parent. The same records, sums and bits as the generic
/// `Pyramid<AttStore>` fed sparse (test `the_shared_topology_gives_the_generic_pyramid_s_slabs`),
/// which scans for the parents and sums the weights in every direction.
struct AttPyramid {
    quant: Quant,
    brick: usize,
    levels: Vec<AttLevel>,
    /// Per level, the attenuation of the parents a flush makes.
    scratch: Vec<Vec<f64>>,
}

struct AttLevel {
    dims: [usize; 3],
    slab: Option<usize>,
    /// The slab's stored records. Not cleared between slabs: a direction frame reads only the
    /// blocks that emit, and every one of those has a record here (its weight is positive),
    /// written for this slab.
    slab_buf: Vec<u8>,
    parent: Option<usize>,
    /// Weighted attenuation sums of the parent slice being accumulated.
    wa: Vec<f64>,
}

/// A batch's flushes and how far a direction has replayed them.
struct Replay<'a> {
    flushes: &'a [Flush],
    next: usize,
}

impl AttPyramid {
    fn new(quant: Quant, layout: &Layout) -> Self {
        let d = &layout.level_dims;
        let levels = (0..d.len())
            .map(|l| {
                let parent_len = d.get(l + 1).map_or(0, |p| (p[0] * p[1]) as usize);
                AttLevel { dims: d[l].map(|x| x as usize), slab: None, slab_buf: Vec::new(), parent: None, wa: vec![0.0; parent_len] }
            })
            .collect();
        AttPyramid { quant, brick: layout.brick as usize, levels, scratch: vec![Vec::new(); d.len()] }
    }

    /// Feeds level `l`'s slice `z`: records at `idx` with parents `parent`, weights `w` and
    /// attenuation `a`, in increasing index order.
    #[allow(clippy::too_many_arguments)]
    fn push(&mut self, l: usize, z: usize, idx: &[u32], parent: &[u32], w: &[f64], a: &[f64], replay: &mut Replay, emit: &mut Emit) {
        let b = self.brick;
        let (q, k) = (self.quant, self.quant.bytes());
        let [nx, ny, _] = self.levels[l].dims;
        let s = z / b;
        if self.levels[l].slab != Some(s) {
            self.flush_slab(l, emit);
            let lv = &mut self.levels[l];
            lv.slab = Some(s);
            lv.slab_buf.resize(nx * ny * b * k, 0);
        }
        let o = (z % b) * nx * ny;
        let lv = &mut self.levels[l];
        match q {
            Quant::U8 => {
                let slab = &mut lv.slab_buf[o..];
                for (&i, &av) in idx.iter().zip(a) {
                    slab[i as usize] = quantise(av, q) as u8;
                }
            }
            Quant::U16 => {
                let slab = &mut lv.slab_buf[2 * o..];
                for (&i, &av) in idx.iter().zip(a) {
                    slab[2 * i as usize..2 * i as usize + 2].copy_from_slice(&quantise(av, q).to_le_bytes());
                }
            }
        }
        if l + 1 < self.levels.len() {
            let pz = z / 2;
            if self.levels[l].parent != Some(pz) {
                self.flush_parent(l, replay, emit);
                self.levels[l].parent = Some(pz);
            }
            let wa = &mut self.levels[l].wa;
            for (&p, (&wv, &av)) in parent.iter().zip(w.iter().zip(a)) {
                wa[p as usize] += wv * av;
            }
        }
    }

    fn flush_parent(&mut self, l: usize, replay: &mut Replay, emit: &mut Emit) {
        let Some(pz) = self.levels[l].parent.take() else { return };
        let flushes = replay.flushes;
        let f = flushes.get(replay.next).expect("the group's topology has this flush");
        replay.next += 1;
        let mut a = std::mem::take(&mut self.scratch[l]);
        a.clear();
        let wa = &mut self.levels[l].wa;
        a.extend(f.idx.iter().zip(&f.wsum).map(|(&i, &ws)| std::mem::take(&mut wa[i as usize]) / ws));
        self.push(l + 1, pz, &f.idx, &f.grand, &f.w, &a, replay, emit);
        self.scratch[l] = a;
    }

    fn flush_slab(&mut self, l: usize, emit: &mut Emit) {
        if let Some(s) = self.levels[l].slab.take() {
            emit(l, s, &self.levels[l].slab_buf);
        }
    }

    /// Completes every pending parent and slab, level by level.
    fn finish(&mut self, replay: &mut Replay, emit: &mut Emit) {
        for l in 0..self.levels.len() {
            self.flush_parent(l, replay, emit);
            self.flush_slab(l, emit);
        }
    }
}

/// Gathers brick `bx, by` of a slab (slice-major records of `k` bytes) into block order,
/// x fastest; blocks outside the level are zero.
fn gather(buf: &[u8], dims: [usize; 3], b: usize, k: usize, bx: usize, by: usize, out: &mut Vec<u8>) {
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

fn compress(raw: &[u8], level: i32) -> Vec<u8> {
    COMPRESSOR.with(|c| {
        let mut c = c.borrow_mut();
        if c.as_ref().is_none_or(|(l, _)| *l != level) {
            *c = Some((level, zstd::bulk::Compressor::new(level).expect("a valid zstd level")));
        }
        c.as_mut().unwrap().1.compress(raw).expect("zstd compresses into memory")
    })
}

fn quantise(v: f64, q: Quant) -> u16 {
    // Round half up without the library call of f64::round (the value is not negative).
    (v.clamp(0.0, 1.0) * q.max() + 0.5) as u16
}

/// How one direction is swept.
enum Sweep {
    /// Every voxel of every slice: denser sets' interpolating steps, and the geometric filter
    /// (which counts every child, with material or not).
    Dense(DirectionSweep),
    /// The voxels with material only.
    Sheared(ShearedSweep, Vec<f64>),
}

/// One direction in flight: its sweep, its pyramid of attenuation records, the frames it has
/// finished and not yet written.
struct Dir {
    d: usize,
    sweep: Sweep,
    pyramid: AttPyramids,
    frames: Vec<Frame>,
    /// Level 0's records (the geometric filter) or attenuation at its blocks that emit (the
    /// energy-preserving one).
    recs: Vec<AttRec>,
    a: Vec<f64>,
    /// The first error this direction met (reading the scratch file).
    failed: Option<PackError>,
}

/// A direction's pyramid: the geometric filter counts every block, the energy-preserving one
/// only the blocks that emit, replaying the group's topology.
enum AttPyramids {
    Geometric(Pyramid<AttStore>),
    EnergyPreserving(AttPyramid),
}

/// What every stream of directions shares.
struct StreamCtx<'a> {
    layout: &'a Layout,
    info: &'a VolumeInfo,
    set: Set,
    opts: &'a PackOptions,
    /// Whether each brick is empty, final for a slab once pass 1 has pushed the slice after
    /// it (or finished): a direction emits a slab at that same slice, never earlier.
    empty: &'a [AtomicBool],
    /// Where each brick's blocks that emit are in the scratch file (set with `empty`).
    emits_at: &'a [AtomicU64],
    scratch: &'a File,
    scratch_path: &'a Path,
    done: &'a AtomicU64,
    total: u64,
    progress: &'a (dyn Fn(u64, u64) + Sync),
}

impl StreamCtx<'_> {
    /// The values of brick `[bx, by]` of a slab (`buf`, slice-major records of the
    /// quantisation's bytes, of a level `dims` blocks) at its blocks that emit, in block order,
    /// into `out`.
    fn emitting_values(&self, brick: u64, buf: &[u8], dims: [usize; 3], [bx, by]: [usize; 2], out: &mut Vec<u8>) -> Result<(), PackError> {
        let b = self.opts.brick as usize;
        let n = b * b * b;
        let k = self.opts.quant.bytes();
        let at = self.emits_at[brick as usize].load(Ordering::Relaxed);
        let mut bits = vec![0u8; n.div_ceil(64) * 8];
        self.scratch.read_exact_at(&mut bits, at).map_err(|e| PackError::Io { file: self.scratch_path.to_path_buf(), source: e })?;
        let words: Vec<u64> = bits.chunks_exact(8).map(|w| u64::from_le_bytes(w.try_into().unwrap())).collect();
        let [nx, ny, _] = dims;
        let (x0, y0) = (bx * b, by * b);
        out.clear();
        out.reserve(words.iter().map(|w| w.count_ones() as usize).sum::<usize>() * k);
        // Row by row of the brick (blocks that emit lie inside the level), a run of blocks
        // that emit at a time.
        for row in 0..b * b {
            let (y, z) = (row % b, row / b);
            let o = (x0 + nx * (y0 + y + ny * z)) * k;
            let (first, end) = (row * b, row * b + b);
            for w in first / 64..=(end - 1) / 64 {
                let lo = (64 * w).max(first) - 64 * w;
                let hi = (64 * w + 64).min(end) - 64 * w;
                let mask = if hi - lo == 64 { u64::MAX } else { ((1u64 << (hi - lo)) - 1) << lo };
                let mut word = words[w] & mask;
                // Bit `at` of the word is block `64 w + at - first` of the row.
                let mut at = 0usize;
                while word != 0 {
                    let skip = word.trailing_zeros();
                    word >>= skip;
                    at += skip as usize;
                    let run = word.trailing_ones();
                    word = word.checked_shr(run).unwrap_or(0);
                    let x = 64 * w + at - first;
                    let bytes = &buf[o + x * k..o + (x + run as usize) * k];
                    if bytes.len() <= 8 {
                        // Short runs byte by byte: a call to copy them costs more.
                        for &v in bytes {
                            out.push(v);
                        }
                    } else {
                        out.extend_from_slice(bytes);
                    }
                    at += run as usize;
                }
            }
        }
        Ok(())
    }
}

/// A group of directions swept together, in one z order, writing its frames to a file of its
/// own (appended to the output at the end, group after group: the bytes do not depend on
/// which group ran when).
struct Stream<'a> {
    ctx: &'a StreamCtx<'a>,
    work: Vec<Dir>,
    /// Which records exist at each level (the energy-preserving filter).
    topology: Option<Topology>,
    dense: bool,
    /// How many dense slices back the dense directions reach, and those slices.
    reach: usize,
    recent: std::collections::VecDeque<Vec<f32>>,
    slices: usize,
    part: Output,
    _part_guard: TempPath,
    /// Where each frame went in `part`: brick, slot, frame, attenuation bound.
    placed: Vec<(u64, usize, FrameRef, u16)>,
}

impl<'a> Stream<'a> {
    fn new(ctx: &'a StreamCtx<'a>, dirs: &[usize], part_path: PathBuf) -> Result<Self, PackError> {
        let sparse_filter = ctx.opts.filter == Filter::EnergyPreserving;
        let work: Vec<Dir> = dirs
            .iter()
            .map(|&d| {
                let v = ctx.set.vector(d);
                let sweep = match ShearedSweep::rational(v, ctx.set.order(), ctx.info).filter(|_| sparse_filter) {
                    Some(s) => Sweep::Sheared(s, Vec::new()),
                    None => Sweep::Dense(DirectionSweep::rational(v, ctx.set.order(), ctx.info)),
                };
                let pyramid = if sparse_filter {
                    AttPyramids::EnergyPreserving(AttPyramid::new(ctx.opts.quant, ctx.layout))
                } else {
                    AttPyramids::Geometric(Pyramid::new(AttStore(AttFilter(ctx.opts.filter), ctx.opts.quant), ctx.layout))
                };
                Dir { d, sweep, pyramid, frames: Vec::new(), recs: Vec::new(), a: Vec::new(), failed: None }
            })
            .collect();
        let dense = work.iter().any(|dw| matches!(dw.sweep, Sweep::Dense(_)));
        let reach = work.iter().filter_map(|dw| if let Sweep::Dense(s) = &dw.sweep { Some(s.reach()) } else { None }).max().unwrap_or(0);
        let guard = TempPath(part_path.clone(), false);
        let file = File::create(&part_path).map_err(|e| PackError::Io { file: part_path.clone(), source: e })?;
        let part = Output { path: part_path, file: BufWriter::with_capacity(1 << 20, file), pos: 0, dirty: 0 };
        let topology = sparse_filter.then(|| Topology::new(ctx.layout));
        Ok(Stream { ctx, work, topology, dense, reach, recent: Default::default(), slices: 0, part, _part_guard: guard, placed: Vec::new() })
    }

    /// Sweeps the next slices of this stream's z order, given each one's voxels with
    /// material: each direction takes the whole batch in turn (its state stays in cache).
    fn slices(&mut self, batch: &[(usize, Material)]) -> Result<(), PackError> {
        let ctx = self.ctx;
        let layout = ctx.layout;
        let [nx, ny, nz] = ctx.info.dims;
        let slice = nx * ny;
        let (q, zstd_level) = (ctx.opts.quant, ctx.opts.zstd_level);
        let sparse_filter = ctx.opts.filter == Filter::EnergyPreserving;
        let first = self.slices;
        self.slices += batch.len();
        // Dense slices (for dense directions): the ones kept from before, then the batch's.
        let mut dense: Vec<(Vec<f32>, Vec<f32>)> = Vec::new();
        if self.dense {
            for (_, m) in batch {
                let (mut sigma, mut w) = (vec![0f32; slice], vec![0f32; slice]);
                for (j, &i) in m.idx.iter().enumerate() {
                    sigma[i as usize] = m.sigma[j];
                    w[i as usize] = m.w[j];
                }
                dense.push((sigma, w));
            }
        }
        // Per slice: the emitting voxels (with the energy-preserving filter the only ones a
        // direction must store or filter: their positions in the slice's material, indices
        // and parents).
        struct Prepared {
            emitting: Vec<u32>,
            sparse: Option<(Vec<u32>, Vec<u32>)>,
            w: Vec<f64>,
        }
        let prepared: Vec<Prepared> = batch
            .iter()
            .map(|(_, m)| {
                let emitting: Vec<u32> = (0..m.idx.len() as u32).filter(|&j| m.w[j as usize] > 0.0).collect();
                let sparse = sparse_filter.then(|| emitting.iter().map(|&j| (m.idx[j as usize], m.parent[j as usize])).unzip());
                let w = emitting.iter().map(|&j| m.w[j as usize] as f64).collect();
                Prepared { emitting, sparse, w }
            })
            .collect();
        // Which parents the batch's slices make at every level, once for all directions.
        let mut flushes = Vec::new();
        if let Some(topology) = &mut self.topology {
            for (t, (z, _)) in batch.iter().enumerate() {
                let (_, parent) = prepared[t].sparse.as_ref().expect("the energy-preserving filter feeds sparse");
                topology.push(0, *z, parent, &prepared[t].w, &mut flushes);
                if first + t + 1 == nz {
                    topology.finish(&mut flushes);
                }
            }
        }
        let recent = &self.recent;
        let (dense_ref, prepared, flushes) = (&dense, &prepared, &flushes[..]);
        self.work.par_iter_mut().for_each(|dw| {
            let dense = dense_ref;
            let mut replay = Replay { flushes, next: 0 };
            for (t, (z, m)) in batch.iter().enumerate() {
                let (z, Prepared { emitting, sparse, w: w0 }) = (*z, &prepared[t]);
                let last = first + t + 1 == nz;
                dw.recs.clear();
                dw.a.clear();
                match &mut dw.sweep {
                    Sweep::Sheared(sweep, tau) => {
                        sweep.step(z, &m.xs, &m.ys, &m.sigma, tau);
                        dw.a.extend(emitting.iter().map(|&j| (-tau[j as usize]).exp()));
                    }
                    Sweep::Dense(sweep) => {
                        // This slice, then the ones before it in sweep order.
                        let window: Vec<&[f32]> = (0..=t).rev().map(|u| &dense[u].0[..]).chain(recent.iter().rev().map(|v| &v[..])).take(sweep.reach() + 1).collect();
                        let w = &dense[t].1;
                        let tau = sweep.step(&window);
                        match sparse {
                            Some((idx, _)) => dw.a.extend(idx.iter().map(|&i| (-tau[i as usize]).exp())),
                            None => dw.recs.extend(tau.iter().zip(w).map(|(&t, &wv)| AttRec { tau: t, a: if wv > 0.0 { (-t).exp() } else { 0.0 }, w: wv as f64 })),
                        }
                    }
                }
                let d = dw.d;
                let frames = &mut dw.frames;
                let failed = &mut dw.failed;
                let mut emit = |l: usize, s: usize, buf: &[u8]| {
                    let dims = layout.level_dims[l].map(|x| x as usize);
                    let bricks = layout.level_bricks[l];
                    let mut raw = Vec::new();
                    for k in 0..(bricks[0] * bricks[1]) as usize {
                        let (bx, by) = (k % bricks[0] as usize, k / bricks[0] as usize);
                        let brick = layout.brick_index(l, [bx as u64, by as u64, s as u64]);
                        if ctx.empty[brick as usize].load(Ordering::Relaxed) {
                            continue;
                        }
                        if let Err(e) = ctx.emitting_values(brick, buf, dims, [bx, by], &mut raw) {
                            *failed = Some(e);
                            return;
                        }
                        let amax_q = match q {
                            Quant::U8 => raw.iter().map(|&a| a as u16).max().unwrap_or(0),
                            Quant::U16 => raw.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).max().unwrap_or(0),
                        };
                        // An upper bound of the true attenuation: half a quantisation step up.
                        let amax = ((amax_q as f64 + 0.5) / q.max() * 65535.0).ceil().min(65535.0) as u16;
                        super::codec::sequence_encode(&mut raw, q);
                        let bytes = compress(&raw, zstd_level);
                        frames.push(Frame { brick, slot: 1 + d, bytes, amax: Some(amax), emax: None, emits: None });
                    }
                };
                match (&mut dw.pyramid, sparse) {
                    (AttPyramids::EnergyPreserving(p), Some((idx, parent))) => {
                        p.push(0, z, idx, parent, w0, &dw.a, &mut replay, &mut emit);
                        if last {
                            p.finish(&mut replay, &mut emit);
                        }
                    }
                    (AttPyramids::Geometric(p), None) => {
                        p.push(0, z, &dw.recs, &mut emit);
                        if last {
                            p.finish(&mut emit);
                        }
                    }
                    _ => unreachable!("the pyramid is the filter's"),
                }
            }
            debug_assert_eq!(replay.next, flushes.len(), "every flush of the batch replayed");
        });
        for (sigma, _) in dense {
            if self.reach > 0 {
                self.recent.push_back(sigma);
                if self.recent.len() > self.reach {
                    self.recent.pop_front();
                }
            }
        }
        if let Some(e) = self.work.iter_mut().find_map(|dw| dw.failed.take()) {
            return Err(e);
        }
        // Whatever finished, in direction order, then brick order.
        for dw in self.work.iter_mut() {
            for f in dw.frames.drain(..) {
                let r = self.part.write(&f.bytes)?;
                self.placed.push((f.brick, f.slot, r, f.amax.unwrap_or(0)));
            }
        }
        let done = ctx.done.fetch_add(batch.len() as u64, Ordering::Relaxed) + batch.len() as u64;
        (ctx.progress)(done, ctx.total);
        Ok(())
    }

    /// The stream's frames once every slice is swept; the directions' state is freed.
    fn done(self) -> Swept {
        Swept { part: self.part, _part_guard: self._part_guard, placed: self.placed }
    }
}

/// The frames of a stream that has swept every slice, waiting in its part file.
struct Swept {
    part: Output,
    _part_guard: TempPath,
    placed: Vec<(u64, usize, FrameRef, u16)>,
}

impl Swept {
    /// Appends the frames to `output` and records them in the index.
    fn append_to(mut self, output: &mut Output, entries: &mut [IndexEntry]) -> Result<(), PackError> {
        let part_err = |p: &Path| {
            let p = p.to_path_buf();
            move |e| PackError::Io { file: p.clone(), source: e }
        };
        self.part.file.flush().map_err(part_err(&self.part.path))?;
        let mut f = File::open(&self.part.path).map_err(part_err(&self.part.path))?;
        let base = output.pos;
        let mut buf = vec![0u8; 1 << 20];
        loop {
            let n = std::io::Read::read(&mut f, &mut buf).map_err(part_err(&self.part.path))?;
            if n == 0 {
                break;
            }
            output.append(&buf[..n])?;
        }
        for (brick, slot, mut r, amax) in self.placed.drain(..) {
            r.offset += base;
            let e = &mut entries[brick as usize];
            e.frames[slot] = r;
            e.amax[slot - 1] = amax;
        }
        Ok(())
    }
}

/// Reads slice `z`'s voxels with material back from the scratch file.
fn read_material(scratch: &File, path: &Path, at: u64, n: usize, nx: usize, pnx: usize) -> Result<Material, PackError> {
    let mut raw = vec![0u8; n * SCRATCH_RECORD];
    scratch.read_exact_at(&mut raw, at).map_err(|e| PackError::Io { file: path.to_path_buf(), source: e })?;
    let mut m = Material::default();
    for c in raw.chunks_exact(SCRATCH_RECORD) {
        let i = u32::from_le_bytes(c[0..4].try_into().unwrap());
        m.push(i % nx as u32, i / nx as u32, nx, pnx, f32::from_le_bytes(c[4..8].try_into().unwrap()), f32::from_le_bytes(c[8..12].try_into().unwrap()));
    }
    Ok(m)
}

/// The classification of every integer scalar from `LO` to `LO + LEN - 1` (the range of 8-
/// and 16-bit inputs, signed or not), computed once: the same function, so the same bits.
struct ScalarTable(Vec<(f32, [f32; 3])>);

impl ScalarTable {
    const LO: i32 = -32768;
    const LEN: usize = 98304;

    fn new(classify: &(dyn Fn(f32) -> (f32, [f32; 3]) + Sync)) -> Self {
        ScalarTable((0..Self::LEN).into_par_iter().map(|k| classify((k as i32 + Self::LO) as f32)).collect())
    }

    fn get(&self, v: f32) -> Option<(f32, [f32; 3])> {
        let k = v as i32;
        if k as f32 != v {
            return None;
        }
        self.0.get(k.wrapping_sub(Self::LO) as u32 as usize).copied()
    }
}

/// Packs `reader` with `tf` (resolved) into `out`. `progress(done, total)` is called as slices
/// complete.
pub fn pack(
    reader: &mut dyn SlabReader,
    tf: &CompiledTf,
    out: &Path,
    opts: &PackOptions,
    progress: &(dyn Fn(u64, u64) + Sync),
) -> Result<PackReport, PackError> {
    let t0 = std::time::Instant::now();
    let info = reader.info().clone();
    if reader.remaining_slices() != info.dims[2] {
        return Err(PackError::Options("the reader has already been read from".into()));
    }
    if !(1..=22).contains(&opts.zstd_level) {
        return Err(PackError::Options(format!("zstd level {} (1 to 22)", opts.zstd_level)));
    }
    let classifier = Classifier::new(tf, opts.classify_samples).map_err(PackError::Options)?;
    let layout = Layout::new(info.dims.map(|d| d as u64), opts.brick as u64)?;
    // Voxels are indexed within their slice by u32.
    if info.dims[0] * info.dims[1] > u32::MAX as usize {
        return Err(PackError::Options(format!("slices of {}x{} voxels: at most 2^32 a slice", info.dims[0], info.dims[1])));
    }
    // Level 1's width, where level-0 records find their parents (0 with a single level).
    let pnx = layout.level_dims.get(1).map_or(0, |d| d[0] as usize);
    let io = |p: &Path| {
        let p = p.to_path_buf();
        move |e| PackError::Io { file: p.clone(), source: e }
    };
    let dir = out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = out.file_name().ok_or_else(|| PackError::Options("output has no file name".into()))?.to_string_lossy().to_string();
    let tmp_path = dir.join(format!(".{name}.partial-{}", std::process::id()));
    let scratch_path = dir.join(format!(".{name}.scratch-{}", std::process::id()));
    let mut tmp_guard = TempPath(tmp_path.clone(), false);
    let _scratch_guard = TempPath(scratch_path.clone(), false);
    let file = File::create(&tmp_path).map_err(io(&tmp_path))?;
    let mut output = Output { path: tmp_path.clone(), file: BufWriter::with_capacity(1 << 20, file), pos: 0, dirty: 0 };
    output.write(&[0u8; HEADER_LEN])?;
    let scratch = std::fs::OpenOptions::new().read(true).write(true).create(true).truncate(true).open(&scratch_path).map_err(io(&scratch_path))?;

    let [nx, ny, nz] = info.dims;
    let slice = nx * ny;
    let mut entries: Vec<IndexEntry> = (0..layout.brick_count())
        .map(|i| {
            let (l, c) = layout.brick_at(i);
            IndexEntry::empty(l as u8, [c[0] as u32, c[1] as u32, c[2] as u32], opts.directions)
        })
        .collect();
    let b = opts.brick as usize;
    let edge = (info.spacing[0] * info.spacing[1] * info.spacing[2]).cbrt();

    // Directions with d_z <= 0 sweep in ascending z, d_z = +1 in descending z. A direction
    // in flight holds at most two f64 state slices, a slice of records and accumulators, and one slab
    // of stored attenuation per level (a third more for the levels above 0): as many share a
    // group as the budget allows. Denser sets keep up to `order` state slices and the shared
    // extinction window.
    let set = opts.directions;
    let per_direction = slice as u64 * (8 * (1 + set.order() as u64) + 24 + 8) + (slice * b * opts.quant.bytes()) as u64 * 4 / 3;
    let group = ((opts.memory_budget / per_direction.max(1)) as usize).clamp(1, set.count());
    // A group in flight holds a batch of slices besides.
    let batch = ((opts.memory_budget / 8) / (slice as u64 * BATCH_BYTES_PER_CELL).max(1)).clamp(1, SWEEP_BATCH as u64) as usize;
    let batch_bytes = batch as u64 * slice as u64 * BATCH_BYTES_PER_CELL;
    // Pass 1 holds a slab of voxel records per level and two batches (one classified, one
    // being swept): the ascending directions that still fit beside them are swept in pass 1,
    // from the slices as they are read.
    let voxel_bytes = (slice * b * VOXEL_RECORD_LEN) as u64 * 4 / 3 + 2 * batch_bytes;
    let in_pass1 = (opts.memory_budget.saturating_sub(voxel_bytes) / per_direction.max(1)) as usize;
    let ascending: Vec<usize> = (0..set.count()).filter(|&d| set.vector(d)[2] <= 0).collect();
    let descending: Vec<usize> = (0..set.count()).filter(|&d| set.vector(d)[2] > 0).collect();
    let first_group: Vec<usize> = ascending[..in_pass1.min(group).min(ascending.len())].to_vec();
    // The directions after pass 1 split into at least two groups where there are enough, so
    // that a wave has two streams with no barrier between them (bonsai's wave: 0.18 s in one
    // group, 0.16 in two, 0.20 in three; a fixed number, not the thread count: the byte
    // layout depends on the job alone).
    let per_group = |n: usize| group.min(n.div_ceil(2)).max(1);
    let mut groups: Vec<(Vec<usize>, bool)> = Vec::new();
    let rest = &ascending[first_group.len()..];
    for chunk in rest.chunks(per_group(rest.len())) {
        groups.push((chunk.to_vec(), false));
    }
    for chunk in descending.chunks(per_group(descending.len())) {
        groups.push((chunk.to_vec(), true));
    }
    // Groups after pass 1 run side by side, in waves of as many as the budget holds (at least
    // one).
    let mut waves: Vec<Vec<usize>> = Vec::new();
    let mut held = u64::MAX;
    for (g, (dirs, _)) in groups.iter().enumerate() {
        let bytes = dirs.len() as u64 * per_direction + batch_bytes;
        if held.saturating_add(bytes) > opts.memory_budget {
            waves.push(Vec::new());
            held = 0;
        }
        waves.last_mut().expect("a wave").push(g);
        held += bytes;
    }
    let done = AtomicU64::new(0);
    let total_work = (1 + usize::from(!first_group.is_empty()) + groups.len()) as u64 * nz as u64;
    let empty: Vec<AtomicBool> = (0..entries.len()).map(|_| AtomicBool::new(true)).collect();
    // Where each brick's emitting blocks are in the scratch file.
    let emits_at: Vec<AtomicU64> = (0..entries.len()).map(|_| AtomicU64::new(u64::MAX)).collect();
    let ctx = StreamCtx { layout: &layout, info: &info, set, opts, empty: &empty, emits_at: &emits_at, scratch: &scratch, scratch_path: &scratch_path, done: &done, total: total_work, progress };
    let part_path = |g: usize| dir.join(format!(".{name}.part{g}-{}", std::process::id()));
    let mut swept: Vec<Swept> = Vec::new();

    // ---- Pass 1: voxels, and the first group of directions one batch of slices behind.
    let mut window: [Vec<f32>; 3] = [Vec::new(), Vec::new(), Vec::new()];
    // Where each slice's records went in the scratch file, and how many.
    let mut scratch_slices: Vec<(u64, usize)> = Vec::with_capacity(nz);
    let need_scratch = !groups.is_empty();
    let mut pass_seconds = Vec::new();
    let t_pass = std::time::Instant::now();
    let mut first = if first_group.is_empty() { None } else { Some(Stream::new(&ctx, &first_group, part_path(0))?) };
    // The input is read (and decompressed) on its own thread, a few slices ahead.
    let (tx, rx) = crossbeam_channel::bounded::<Result<Vec<f32>, VolumeError>>(4);
    std::thread::scope(|scope| -> Result<(), PackError> {
    scope.spawn(move || {
        for _ in 0..nz {
            let mut s = vec![0f32; slice];
            let r = reader.read_slices(&mut s).map(|_| s);
            let failed = r.is_err();
            if tx.send(r).is_err() || failed {
                return;
            }
        }
    });
    let recv = || -> Result<Vec<f32>, PackError> {
        Ok(rx.recv().map_err(|_| PackError::Options("the input reader stopped".into()))??)
    };
    let mut next = recv()?;
    let mut voxels = Pyramid::new(VoxelFilter, &layout);
    // A voxel's extinction and premultiplied emission: over its box with several samples an
    // axis ([`Classifier::row`]), else from its own scalar, where integer scalars (most
    // volumes) are looked up, classified once each.
    let premultiplied = |sigma: f64, c: [f64; 3]| -> (f32, [f32; 3]) {
        let sigma = sigma as f32;
        if sigma <= 0.0 {
            return (0.0, [0.0; 3]);
        }
        let alpha = -(-(sigma as f64) * edge).exp_m1();
        (sigma, [(c[0] * alpha) as f32, (c[1] * alpha) as f32, (c[2] * alpha) as f32])
    };
    let classify = |v: f32| -> (f32, [f32; 3]) {
        let s = v as f64;
        premultiplied(tf.sigma(s), tf.colour(s))
    };
    let lut = ScalarTable::new(&classify);
    let centred = classifier.samples() == 1;
    let mut pending: Vec<Frame> = Vec::new();
    let mut scratch_row: Vec<u8> = Vec::new();
    let mut bands: Vec<Vec<([u32; 2], VoxelRec, f32)>> = Vec::new();
    // Voxel frames of a finished slab, compressed in parallel, in brick order.
    let voxel_frames = |l: usize, s: usize, buf: &[u8]| -> Vec<Frame> {
        let dims = layout.level_dims[l].map(|d| d as usize);
        let bricks = layout.level_bricks[l];
        (0..(bricks[0] * bricks[1]) as usize)
            .into_par_iter()
            .filter_map(|k| {
                let (bx, by) = (k % bricks[0] as usize, k / bricks[0] as usize);
                // A brick without extinction stores nothing (stored halves are never negative,
                // so a half is positive exactly when its bits are not all zero).
                let [nx, ny, _] = dims;
                let (x0, y0) = (bx * b, by * b);
                let (w, h) = (b.min(nx - x0), b.min(ny - y0));
                let material = (0..b).any(|z| {
                    (y0..y0 + h).any(|y| {
                        let row = &buf[(x0 + nx * (y + ny * z)) * VOXEL_RECORD_LEN..][..w * VOXEL_RECORD_LEN];
                        row.chunks_exact(VOXEL_RECORD_LEN).any(|r| r[6] | r[7] != 0)
                    })
                });
                if !material {
                    return None;
                }
                let mut recs = Vec::new();
                gather(buf, dims, b, VOXEL_RECORD_LEN, bx, by, &mut recs);
                let n = recs.len() / VOXEL_RECORD_LEN;
                // Planar: the three emission planes, extinction, then the normals. Emission
                // halves are not negative: the largest is the one with the largest bits.
                let mut raw = vec![0u8; recs.len()];
                let mut emax_bits = 0u16;
                let mut emits = vec![0u64; n.div_ceil(64)];
                for (i, r) in recs.chunks_exact(VOXEL_RECORD_LEN).enumerate() {
                    for c in 0..4 {
                        raw[2 * (c * n + i)..2 * (c * n + i) + 2].copy_from_slice(&r[2 * c..2 * c + 2]);
                    }
                    for c in 0..3 {
                        emax_bits = emax_bits.max(u16::from_le_bytes([r[2 * c], r[2 * c + 1]]));
                    }
                    raw[8 * n + 2 * i..8 * n + 2 * i + 2].copy_from_slice(&r[8..10]);
                }
                for (i, w) in emits.iter_mut().enumerate() {
                    for j in 0..64.min(n - 64 * i) {
                        *w |= (super::codec::emits(&raw, n, 64 * i + j) as u64) << j;
                    }
                }
                let emax = half::f16::from_bits(emax_bits).to_f32();
                let brick = layout.brick_index(l, [bx as u64, by as u64, s as u64]);
                let bytes = compress(&super::codec::palette_encode(&raw, n), opts.zstd_level);
                Some(Frame { brick, slot: 0, bytes, amax: None, emax: Some(emax), emits: Some(emits) })
            })
            .collect()
    };
    let write_voxel_frames = |pending: &mut Vec<Frame>, output: &mut Output, entries: &mut [IndexEntry], scratch_pos: &mut u64| -> Result<(), PackError> {
        for f in pending.drain(..) {
            let r = output.write(&f.bytes)?;
            let e = &mut entries[f.brick as usize];
            e.frames[0] = r;
            e.emax = f.emax.unwrap_or(0.0);
            e.flags = 0;
            // Which blocks emit, for the direction frames: to the scratch file.
            let bits: Vec<u8> = f.emits.expect("a voxel frame's blocks that emit").iter().flat_map(|w| w.to_le_bytes()).collect();
            scratch.write_all_at(&bits, *scratch_pos).map_err(io(&scratch_path))?;
            emits_at[f.brick as usize].store(*scratch_pos, Ordering::Relaxed);
            *scratch_pos += bits.len() as u64;
            empty[f.brick as usize].store(false, Ordering::Relaxed);
        }
        Ok(())
    };
    let mut scratch_dirty = 0usize;
    let mut scratch_pos = 0u64;
    // The voxels with material of the slices not yet swept by the first group.
    let mut behind: Vec<(usize, Material)> = Vec::new();
    for z0 in (0..nz).step_by(batch) {
      // The batch's input slices, received here: the classification below runs on the thread
      // pool, where waiting on the reader (which may use the pool itself) could deadlock.
      let end = (z0 + batch).min(nz);
      let mut incoming: std::collections::VecDeque<Vec<f32>> = (z0..end).filter(|&z| z + 1 < nz).map(|_| recv()).collect::<Result<_, _>>()?;
      let mut voxel_side = || -> Result<Vec<(usize, Material)>, PackError> {
        let mut out = Vec::new();
        for z in z0..end {
            window.rotate_left(1);
            window[1] = std::mem::take(&mut next);
            if z + 1 < nz {
                next = incoming.pop_front().expect("the batch's slices were received");
            }
            let (below, cur) = (if z > 0 { &window[0] } else { &window[1] }, &window[1]);
            let above = if z + 1 < nz { &next } else { &window[1] };
            let dz_span = (if z > 0 { 1 } else { 0 } + if z + 1 < nz { 1 } else { 0 }) as f64 * info.spacing[2];
            // Classified a band of rows at a time, keeping the voxels with material only:
            // only they store anything or weigh in their parents.
            const BAND: usize = 8;
            (0..ny.div_ceil(BAND))
                .into_par_iter()
                .map(|band| {
                    let mut out = Vec::new();
                    let (mut lo, mut hi) = (Vec::new(), Vec::new());
                    // A voxel with material: its normal from the central differences, its record.
                    let mut keep = |x: usize, y: usize, sigma: f32, e: [f32; 3]| {
                        let i = x + nx * y;
                        let g = |lo: f32, hi: f32, span: f64| if span > 0.0 { (hi - lo) as f64 / span } else { 0.0 };
                        let (x0, x1) = (x.saturating_sub(1), (x + 1).min(nx - 1));
                        let (y0, y1) = (y.saturating_sub(1), (y + 1).min(ny - 1));
                        let gx = g(cur[x0 + nx * y], cur[x1 + nx * y], (x1 - x0) as f64 * info.spacing[0]);
                        let gy = g(cur[x + nx * y0], cur[x + nx * y1], (y1 - y0) as f64 * info.spacing[1]);
                        let gz = g(below[i], above[i], dz_span);
                        let len = (gx * gx + gy * gy + gz * gz).sqrt();
                        let n = if len > 1e-12 && len.is_finite() { [(-gx / len) as f32, (-gy / len) as f32, (-gz / len) as f32] } else { [0.0; 3] };
                        out.push(([x as u32, y as u32], VoxelRec { e, sigma, n }, e[0] + e[1] + e[2]));
                    };
                    for y in band * BAND..(band * BAND + BAND).min(ny) {
                        if centred {
                            for x in 0..nx {
                                let v = cur[x + nx * y];
                                let (sigma, e) = lut.get(v).unwrap_or_else(|| classify(v));
                                if sigma > 0.0 {
                                    keep(x, y, sigma, e);
                                }
                            }
                        } else {
                            classifier.row(below, cur, above, nx, ny, y, (&mut lo, &mut hi), |x, sigma, c| {
                                let (sigma, e) = premultiplied(sigma, c);
                                if sigma > 0.0 {
                                    keep(x, y, sigma, e);
                                }
                            });
                        }
                    }
                    out
                })
                .collect_into_vec(&mut bands);
            let mut m = Material::default();
            let mut material = Vec::new();
            for &([x, y], r, w) in bands.iter().flatten() {
                m.push(x, y, nx, pnx, r.sigma, w);
                material.push(r);
            }
            if need_scratch {
                // The scratch file keeps the voxels with material only: (index, extinction,
                // weight).
                scratch_row.clear();
                for j in 0..m.idx.len() {
                    scratch_row.extend_from_slice(&m.idx[j].to_le_bytes());
                    scratch_row.extend_from_slice(&m.sigma[j].to_le_bytes());
                    scratch_row.extend_from_slice(&m.w[j].to_le_bytes());
                }
                scratch.write_all_at(&scratch_row, scratch_pos).map_err(io(&scratch_path))?;
                scratch_slices.push((scratch_pos, m.idx.len()));
                scratch_pos += scratch_row.len() as u64;
                // Write back what the page cache holds, so that dirty pages never pile up past
                // a memory limit (cgroup v1 counts them and throttles writers poorly).
                scratch_dirty += scratch_row.len();
                if scratch_dirty >= WRITEBACK_BYTES {
                    scratch.sync_data().map_err(io(&scratch_path))?;
                    scratch_dirty = 0;
                }
            }
            voxels.push_sparse(z, &m.idx, &m.parent, &material, &mut |l, s, buf| pending.extend(voxel_frames(l, s, buf)));
            if z + 1 == nz {
                voxels.finish(&mut |l, s, buf| pending.extend(voxel_frames(l, s, buf)));
            }
            write_voxel_frames(&mut pending, &mut output, &mut entries, &mut scratch_pos)?;
            let d = done.fetch_add(1, Ordering::Relaxed) + 1;
            progress(d, total_work);
            out.push((z, m));
        }
        Ok(out)
      };
        // The first group sweeps the batch of slices before while this one is classified: a
        // direction emits a slab only when it is given the slice after it, by which time the
        // voxel pass has emitted (and so marked) the same slab.
        let (classified, swept) = match &mut first {
            Some(stream) if !behind.is_empty() => rayon::join(voxel_side, || stream.slices(&behind)),
            _ => (voxel_side(), Ok(())),
        };
        swept?;
        behind = if first.is_some() { classified? } else { classified.map(|_| Vec::new())? };
    }
    if let Some(stream) = &mut first {
        stream.slices(&behind)?;
    }
    drop(window);
    Ok(())
    })?;
    pass_seconds.push(t_pass.elapsed().as_secs_f64());
    swept.extend(first.map(Stream::done));

    // ---- Then the other groups over the scratch file, a wave of them at a time.
    for wave in &waves {
        let t_wave = std::time::Instant::now();
        let mut wave_streams: Vec<(Stream, bool)> = Vec::new();
        for &g in wave {
            let (dirs, descending) = &groups[g];
            wave_streams.push((Stream::new(&ctx, dirs, part_path(1 + g))?, *descending));
        }
        let results: Vec<Result<Swept, PackError>> = wave_streams
            .into_par_iter()
            .map(|(mut stream, descending)| {
                let zs: Vec<usize> = z_order(if descending { 1 } else { -1 }, nz).collect();
                for chunk in zs.chunks(batch) {
                    let batch: Vec<(usize, Material)> = chunk
                        .iter()
                        .map(|&z| {
                            let (at, n) = scratch_slices[z];
                            Ok((z, read_material(&scratch, &scratch_path, at, n, nx, pnx)?))
                        })
                        .collect::<Result<_, PackError>>()?;
                    stream.slices(&batch)?;
                }
                Ok(stream.done())
            })
            .collect();
        for r in results {
            swept.push(r?);
        }
        pass_seconds.push(t_wave.elapsed().as_secs_f64());
    }
    drop(scratch);
    // Direction frames, group after group.
    for stream in swept {
        stream.append_to(&mut output, &mut entries)?;
    }

    // ---- Transfer function, index, header.
    // The transfer function, with how it was applied (readers of the TF ignore the extra key).
    let mut tf_value = serde_json::to_value(tf.source()).expect("a transfer function serialises");
    tf_value["classify_samples"] = classifier.samples().into();
    let tf_json = serde_json::to_vec(&tf_value).expect("a transfer function serialises");
    let tf_ref = output.write(&tf_json)?;
    let mut index = Vec::with_capacity(entries.len() * INDEX_ENTRY_LEN);
    for e in &entries {
        e.encode(&mut index);
    }
    let index_offset = output.pos;
    let index_hash = xxhash_rust::xxh3::xxh3_64(&index);
    output.write(&index)?;
    let header = Header {
        dims: info.dims.map(|d| d as u32),
        levels: layout.levels() as u32,
        brick: opts.brick,
        directions: set,
        quant: opts.quant,
        codec: Codec::Zstd,
        filter: opts.filter,
        spacing: info.spacing,
        origin: info.origin,
        tf_offset: tf_ref.offset,
        tf_len: tf_ref.len as u64,
        index_offset,
        index_len: index.len() as u64,
        brick_count: entries.len() as u64,
        index_hash,
        tf_hash: tf_ref.hash,
        kernel_edge: edge,
    };
    let file_bytes = output.pos;
    let mut file = output.file.into_inner().map_err(|e| PackError::Io { file: tmp_path.clone(), source: e.into_error() })?;
    file.seek(SeekFrom::Start(0)).map_err(io(&tmp_path))?;
    file.write_all(&header.encode()).map_err(io(&tmp_path))?;
    file.sync_all().map_err(io(&tmp_path))?;
    drop(file);
    std::fs::rename(&tmp_path, out).map_err(io(out))?;
    tmp_guard.1 = true;
    let empty_bricks = entries.iter().filter(|e| e.is_empty()).count() as u64;
    Ok(PackReport { voxels: info.voxel_count() as u64, bricks: entries.len() as u64, empty_bricks, file_bytes, seconds: t0.elapsed().as_secs_f64(), pass_seconds })
}

/// The volume geometry of a packed file.
pub fn volume_info(h: &Header) -> VolumeInfo {
    VolumeInfo { dims: h.dims.map(|d| d as usize), spacing: h.spacing, origin: h.origin }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Level-0 slices of random blocks that emit (weights and attenuation random, some
    /// slices and rows empty), fed to the generic pyramid sparse and to the shared topology
    /// with a direction's `AttPyramid`: the same slabs, in the same order, the same stored
    /// bytes at every record (attenuation is at least 0.05, so every record stores a non-zero
    /// value and the generic pyramid's zeros mark where there are none).
    #[test]
    fn the_shared_topology_gives_the_generic_pyramid_s_slabs() {
        let mut seed = 0x9e37_79b9_7f4a_7c15u64;
        let mut rand = move || {
            seed = seed.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = seed;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
        };
        for (dims, brick, quant, density) in [([37u64, 21, 45], 4u64, Quant::U8, 0.3), ([16, 16, 16], 2, Quant::U16, 0.05), ([9, 33, 70], 8, Quant::U8, 0.9), ([64, 8, 5], 4, Quant::U16, 0.5)] {
            let layout = Layout::new(dims, brick).unwrap();
            let [nx, ny, nz] = dims.map(|d| d as usize);
            let pnx = layout.level_dims.get(1).map_or(0, |d| d[0] as usize);
            let mut generic = Pyramid::new(AttStore(AttFilter(Filter::EnergyPreserving), quant), &layout);
            let mut topology = Topology::new(&layout);
            let mut direction = AttPyramid::new(quant, &layout);
            type Slabs = Vec<(usize, usize, Vec<u8>)>;
            let (mut want, mut got): (Slabs, Slabs) = (Vec::new(), Vec::new());
            for z in 0..nz {
                // Some slices and some rows are empty.
                let slice_empty = rand() < 0.1;
                let (mut idx, mut parent, mut w, mut a) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
                for y in 0..ny {
                    let row_empty = rand() < 0.2;
                    for x in 0..nx {
                        if !slice_empty && !row_empty && rand() < density {
                            idx.push((x + nx * y) as u32);
                            parent.push((x / 2 + pnx * (y / 2)) as u32);
                            w.push(((rand() * 3.0) as f32 + 1e-3) as f64);
                            a.push(0.05 + 0.95 * rand());
                        }
                    }
                }
                let recs: Vec<AttRec> = a.iter().zip(&w).map(|(&a, &w)| AttRec { tau: 0.0, a, w }).collect();
                let last = z + 1 == nz;
                generic.push_sparse(z, &idx, &parent, &recs, &mut |l, s, buf| want.push((l, s, buf.to_vec())));
                if last {
                    generic.finish(&mut |l, s, buf| want.push((l, s, buf.to_vec())));
                }
                let mut flushes = Vec::new();
                topology.push(0, z, &parent, &w, &mut flushes);
                if last {
                    topology.finish(&mut flushes);
                }
                let mut replay = Replay { flushes: &flushes, next: 0 };
                direction.push(0, z, &idx, &parent, &w, &a, &mut replay, &mut |l, s, buf| got.push((l, s, buf.to_vec())));
                if last {
                    direction.finish(&mut replay, &mut |l, s, buf| got.push((l, s, buf.to_vec())));
                }
                assert_eq!(replay.next, flushes.len(), "slice {z}: every flush replayed");
            }
            assert_eq!(want.len(), got.len(), "{dims:?}: slabs");
            let k = quant.bytes();
            let mut records = 0;
            for ((wl, ws, wb), (gl, gs, gb)) in want.iter().zip(&got) {
                assert_eq!((wl, ws, wb.len()), (gl, gs, gb.len()), "{dims:?}: slab order");
                for (i, (wr, gr)) in wb.chunks_exact(k).zip(gb.chunks_exact(k)).enumerate() {
                    if wr.iter().any(|&v| v != 0) {
                        records += 1;
                        assert_eq!(wr, gr, "{dims:?}: level {wl} slab {ws} record {i}");
                    }
                }
            }
            assert!(records > 100, "{dims:?}: {records} records compared");
            assert!(want.iter().any(|(l, _, _)| *l + 1 == layout.levels()), "{dims:?}: the top level was reached");
        }
    }
}
