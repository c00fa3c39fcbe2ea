//! The direction sweeps: groups of directions swept side by side over the slices (pass 1's
//! batch behind the reader, later passes from the scratch file), each building its attenuation
//! frames of every level as the slices go by.

use crate::model::attenuation::lattice::{DirectionSweep, ShearedSweep};
use crate::model::directions::Set;
use crate::model::octree::{AttFilter, AttRec};
use crate::model::volume::VolumeInfo;
use crate::store::format::*;
use super::output::{compress, Frame, Output, TempPath};
use super::pyramid::{AttPyramid, AttStore, Pyramid, Replay, Topology};
use super::scratch::Material;
use super::{PackError, PackOptions};
use rayon::prelude::*;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

/// Slices a direction sweeps in a row before the next direction takes them (its state stays
/// in cache), at most; fewer when the voxels with material of that many slices would take more
/// than an eighth of the memory budget. Frames are written batch by batch, so the batch is part
/// of the byte layout (it depends on the job alone).
pub(crate) const SWEEP_BATCH: usize = 8;

/// Bytes a batch of slices may hold per slice cell: its voxels with material (index,
/// coordinates, parent, extinction, weight), their emitting subset's lists, and the input
/// slices received for it.
pub(crate) const BATCH_BYTES_PER_CELL: u64 = 40;

/// How one direction is swept.
pub enum Sweep {
    /// Every voxel of every slice: denser sets' interpolating steps, and the geometric filter
    /// (which counts every child, with material or not).
    Dense(DirectionSweep),
    /// The voxels with material only.
    Sheared(ShearedSweep, Vec<f64>),
}

/// One direction in flight: its sweep, its pyramid of attenuation records, the frames it has
/// finished and not yet written.
pub(crate) struct Dir {
    pub(crate) d: usize,
    pub(crate) sweep: Sweep,
    pub(crate) pyramid: AttPyramids,
    pub(crate) frames: Vec<Frame>,
    /// Level 0's records (the geometric filter) or attenuation at its blocks that emit (the
    /// energy-preserving one).
    pub(crate) recs: Vec<AttRec>,
    pub(crate) a: Vec<f64>,
    /// The first error this direction met (reading the scratch file).
    pub(crate) failed: Option<PackError>,
}

/// A direction's pyramid: the geometric filter counts every block, the energy-preserving one
/// only the blocks that emit, replaying the group's topology.
pub(crate) enum AttPyramids {
    Geometric(Pyramid<AttStore>),
    EnergyPreserving(AttPyramid),
}

/// What every stream of directions shares.
pub(crate) struct StreamCtx<'a> {
    pub(crate) layout: &'a Layout,
    pub(crate) info: &'a VolumeInfo,
    pub(crate) set: Set,
    pub(crate) opts: &'a PackOptions,
    /// Whether each brick is empty, final for a slab once pass 1 has pushed the slice after
    /// it (or finished): a direction emits a slab at that same slice, never earlier.
    pub(crate) empty: &'a [AtomicBool],
    /// Where each brick's blocks that emit are in the scratch file (set with `empty`).
    pub(crate) emits_at: &'a [AtomicU64],
    pub(crate) scratch: &'a File,
    pub(crate) scratch_path: &'a Path,
    pub(crate) done: &'a AtomicU64,
    pub(crate) total: u64,
    pub(crate) progress: &'a (dyn Fn(u64, u64) + Sync),
}

impl StreamCtx<'_> {
    /// The values of brick `[bx, by]` of a slab (`buf`, slice-major records of the
    /// quantisation's bytes, of a level `dims` blocks) at its blocks that emit, in block order,
    /// into `out`.
    pub(crate) fn emitting_values(&self, brick: u64, buf: &[u8], dims: [usize; 3], [bx, by]: [usize; 2], out: &mut Vec<u8>) -> Result<(), PackError> {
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
pub(crate) struct Stream<'a> {
    pub(crate) ctx: &'a StreamCtx<'a>,
    pub(crate) work: Vec<Dir>,
    /// Which records exist at each level (the energy-preserving filter).
    pub(crate) topology: Option<Topology>,
    pub(crate) dense: bool,
    /// How many dense slices back the dense directions reach, and those slices.
    pub(crate) reach: usize,
    pub(crate) recent: std::collections::VecDeque<Vec<f32>>,
    pub(crate) slices: usize,
    pub(crate) part: Output,
    pub(crate) _part_guard: TempPath,
    /// Where each frame went in `part`: brick, slot, frame, attenuation bound.
    pub(crate) placed: Vec<(u64, usize, FrameRef, u16)>,
}

impl<'a> Stream<'a> {
    pub(crate) fn new(ctx: &'a StreamCtx<'a>, dirs: &[usize], part_path: PathBuf) -> Result<Self, PackError> {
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
    pub(crate) fn slices(&mut self, batch: &[(usize, Material)]) -> Result<(), PackError> {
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
                        crate::store::codec::sequence_encode(&mut raw, q);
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
    pub(crate) fn done(self) -> Swept {
        Swept { part: self.part, _part_guard: self._part_guard, placed: self.placed }
    }
}

/// The frames of a stream that has swept every slice, waiting in its part file.
pub(crate) struct Swept {
    pub(crate) part: Output,
    pub(crate) _part_guard: TempPath,
    pub(crate) placed: Vec<(u64, usize, FrameRef, u16)>,
}

impl Swept {
    /// Appends the frames to `output` and records them in the index.
    pub(crate) fn append_to(mut self, output: &mut Output, entries: &mut [IndexEntry]) -> Result<(), PackError> {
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
