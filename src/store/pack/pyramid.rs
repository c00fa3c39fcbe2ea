//! Slice pyramids: level-0 slices in, every level's slabs of stored records out, through the
//! hierarchy filter ([`crate::model::octree`]); the attenuation pyramids share one topology
//! (which parent each block feeds) across the directions of a group.

use crate::model::octree::{AttAcc, AttFilter, AttRec, Hierarchy, VoxelFilter, VoxelRec};
use crate::store::format::*;

/// One level of a slice pyramid: the slab of the current brick row being filled (records
/// already encoded for storage), and the parent slice being accumulated from this level's
/// slices at full precision.
pub(crate) struct Level<A: Copy + Default> {
    pub(crate) dims: [usize; 3],
    /// Slab index (z / brick) being filled, and its slices (dims.x * dims.y * brick records).
    pub(crate) slab: Option<usize>,
    pub(crate) slab_buf: Vec<u8>,
    /// Parent slice index being accumulated, and its accumulators.
    pub(crate) parent: Option<usize>,
    pub(crate) acc: Vec<A>,
    /// The rows of `acc` added to since the last flush (sparse feeding only).
    pub(crate) rows: Option<(usize, usize)>,
}

/// Encodes records for storage, for one kind of record of the hierarchy filter.
pub(crate) trait Filtering: Hierarchy {
    /// Bytes of one stored record.
    fn stored_len(&self) -> usize;
    fn store(&self, r: &Self::Rec, out: &mut [u8]);
    /// Whether a record stores anything but zeros (the slab starts zeroed).
    fn stores(&self, r: &Self::Rec) -> bool;
}

/// A pyramid of levels fed with level-0 slices in either z order; completed slabs come out
/// through `emit(level, slab_index, stored_records)`.
pub(crate) struct Pyramid<F: Filtering> {
    pub(crate) filter: F,
    pub(crate) brick: usize,
    pub(crate) levels: Vec<Level<F::Acc>>,
    pub(crate) parent_scratch: Vec<F::Rec>,
    pub(crate) idx_scratch: Vec<u32>,
    pub(crate) grand_scratch: Vec<u32>,
}

pub(crate) type Emit<'a> = dyn FnMut(usize, usize, &[u8]) + 'a;

impl<F: Filtering> Pyramid<F> {
    pub(crate) fn new(filter: F, layout: &Layout) -> Self {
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
    pub(crate) fn push(&mut self, l: usize, z: usize, slice: &[F::Rec], emit: &mut Emit) {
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
    pub(crate) fn push_sparse(&mut self, z: usize, idx: &[u32], parent: &[u32], recs: &[F::Rec], emit: &mut Emit) {
        self.push_sparse_at(0, z, idx, parent, recs, emit);
    }

    pub(crate) fn push_sparse_at(&mut self, l: usize, z: usize, idx: &[u32], parent: &[u32], recs: &[F::Rec], emit: &mut Emit) {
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

    pub(crate) fn flush_parent(&mut self, l: usize, emit: &mut Emit) {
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

    pub(crate) fn flush_slab(&mut self, l: usize, emit: &mut Emit) {
        if let Some(s) = self.levels[l].slab.take() {
            let buf = std::mem::take(&mut self.levels[l].slab_buf);
            emit(l, s, &buf);
            self.levels[l].slab_buf = buf;
        }
    }

    /// Completes every pending parent and slab, level by level.
    pub(crate) fn finish(&mut self, emit: &mut Emit) {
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
pub(crate) struct AttStore(pub(crate) AttFilter, pub(crate) Quant);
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
pub(crate) struct Flush {
    pub(crate) idx: Vec<u32>,
    pub(crate) grand: Vec<u32>,
    pub(crate) wsum: Vec<f64>,
    pub(crate) w: Vec<f64>,
}

/// Which attenuation records exist at every level and their weights, under the energy-
/// preserving filter. Only blocks that emit count there, so this is the same for every
/// direction: computed once for a group of directions, following the control flow of the
/// generic `Pyramid` fed sparse, recording what each of its parent flushes makes, in order.
/// Each direction's `AttPyramid` replays the flushes.
pub(crate) struct Topology {
    pub(crate) levels: Vec<TopoLevel>,
}

pub(crate) struct TopoLevel {
    /// Widths of the levels one and two above (0 past the top).
    pub(crate) pnx: usize,
    pub(crate) gnx: usize,
    /// Parent slice being accumulated, its weight sums, and the rows of it added to.
    pub(crate) parent: Option<usize>,
    pub(crate) wsum: Vec<f64>,
    pub(crate) rows: Option<(usize, usize)>,
}

impl Topology {
    pub(crate) fn new(layout: &Layout) -> Self {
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
    pub(crate) fn push(&mut self, l: usize, z: usize, parent: &[u32], w: &[f64], out: &mut Vec<Flush>) {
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

    pub(crate) fn flush(&mut self, l: usize, out: &mut Vec<Flush>) {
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
    pub(crate) fn finish(&mut self, out: &mut Vec<Flush>) {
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
pub(crate) struct AttPyramid {
    pub(crate) quant: Quant,
    pub(crate) brick: usize,
    pub(crate) levels: Vec<AttLevel>,
    /// Per level, the attenuation of the parents a flush makes.
    pub(crate) scratch: Vec<Vec<f64>>,
}

pub(crate) struct AttLevel {
    pub(crate) dims: [usize; 3],
    pub(crate) slab: Option<usize>,
    /// The slab's stored records. Not cleared between slabs: a direction frame reads only the
    /// blocks that emit, and every one of those has a record here (its weight is positive),
    /// written for this slab.
    pub(crate) slab_buf: Vec<u8>,
    pub(crate) parent: Option<usize>,
    /// Weighted attenuation sums of the parent slice being accumulated.
    pub(crate) wa: Vec<f64>,
}

/// A batch's flushes and how far a direction has replayed them.
pub(crate) struct Replay<'a> {
    pub(crate) flushes: &'a [Flush],
    pub(crate) next: usize,
}

impl AttPyramid {
    pub(crate) fn new(quant: Quant, layout: &Layout) -> Self {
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
    #[expect(clippy::too_many_arguments, reason = "one slice's records in the form the direction groups hold them (indices, parents, weights, values)")]
    pub(crate) fn push(&mut self, l: usize, z: usize, idx: &[u32], parent: &[u32], w: &[f64], a: &[f64], replay: &mut Replay, emit: &mut Emit) {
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

    pub(crate) fn flush_parent(&mut self, l: usize, replay: &mut Replay, emit: &mut Emit) {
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

    pub(crate) fn flush_slab(&mut self, l: usize, emit: &mut Emit) {
        if let Some(s) = self.levels[l].slab.take() {
            emit(l, s, &self.levels[l].slab_buf);
        }
    }

    /// Completes every pending parent and slab, level by level.
    pub(crate) fn finish(&mut self, replay: &mut Replay, emit: &mut Emit) {
        for l in 0..self.levels.len() {
            self.flush_parent(l, replay, emit);
            self.flush_slab(l, emit);
        }
    }
}

pub(crate) fn quantise(v: f64, q: Quant) -> u16 {
    // Round half up without the library call of f64::round (the value is not negative).
    (v.clamp(0.0, 1.0) * q.max() + 0.5) as u16
}
