//! Pass 1: the input streamed once, slice by slice, with a window of three slices for the
//! normals and the box classification. Each slice's voxels with material go into the voxel
//! pyramid (whose finished slabs become voxel frames, written as they finish) and to the scratch
//! file; the first group of directions sweeps one batch of slices behind.

use crate::model::classify::{Classifier, SliceWindow};
use crate::model::octree::{VoxelFilter, VoxelRec};
use crate::model::tf::CompiledTf;
use crate::model::volume::{SlabReader, VolumeError};
use crate::store::format::{IndexEntry, VOXEL_RECORD_LEN};
use super::groups::{Stream, StreamCtx};
use super::output::{compress, gather, Frame, Output, WRITEBACK_BYTES};
use super::pyramid::Pyramid;
use super::scratch::Material;
use super::{PackError, ScalarTable};
use rayon::prelude::*;
use std::collections::VecDeque;
use std::os::unix::fs::FileExt;
use std::sync::atomic::Ordering;

/// A voxel's extinction and premultiplied emission from its extinction and colour, for a voxel
/// whose cube has edge `edge`.
fn premultiplied(sigma: f64, c: [f64; 3], edge: f64) -> (f32, [f32; 3]) {
    let sigma = sigma as f32;
    if sigma <= 0.0 {
        return (0.0, [0.0; 3]);
    }
    let alpha = -(-(sigma as f64) * edge).exp_m1();
    (sigma, [(c[0] * alpha) as f32, (c[1] * alpha) as f32, (c[2] * alpha) as f32])
}

/// Pass 1's state across slices.
struct VoxelPass<'a> {
    ctx: &'a StreamCtx<'a>,
    tf: &'a CompiledTf,
    classifier: &'a Classifier<'a>,
    /// Classification of integer scalars (most volumes), once each.
    lut: ScalarTable,
    edge: f64,
    /// Level 1's width, where level-0 records find their parents (0 with a single level).
    pnx: usize,
    /// Whether later passes read the scratch file.
    need_scratch: bool,
    output: &'a mut Output,
    entries: &'a mut [IndexEntry],
    /// The slices below and at the one being classified (the one above is `next`).
    window: [Vec<f32>; 3],
    next: Vec<f32>,
    voxels: Pyramid<VoxelFilter>,
    pending: Vec<Frame>,
    scratch_row: Vec<u8>,
    bands: Vec<Vec<([u32; 2], VoxelRec, f32)>>,
    scratch_dirty: usize,
    scratch_pos: u64,
    /// Where each slice's records went in the scratch file, and how many.
    scratch_slices: Vec<(u64, usize)>,
}

/// Runs pass 1 over `reader`, `first` (the first group of directions, if any) sweeping a batch
/// of `batch` slices behind. Returns where each slice's voxels with material are in the scratch
/// file.
#[expect(clippy::too_many_arguments, reason = "pass 1 writes the output and index that pack owns, beside the reader and the plan")]
pub(super) fn pass1(
    reader: &mut dyn SlabReader,
    ctx: &StreamCtx,
    tf: &CompiledTf,
    classifier: &Classifier,
    output: &mut Output,
    entries: &mut [IndexEntry],
    mut first: Option<&mut Stream>,
    (batch, need_scratch): (usize, bool),
) -> Result<Vec<(u64, usize)>, PackError> {
    let info = ctx.info;
    let [nx, ny, nz] = info.dims;
    let slice = nx * ny;
    let edge = (info.spacing[0] * info.spacing[1] * info.spacing[2]).cbrt();
    // The input is read (and decompressed) on its own thread, a few slices ahead.
    let (tx, rx) = crossbeam_channel::bounded::<Result<Vec<f32>, VolumeError>>(4);
    std::thread::scope(|scope| -> Result<Vec<(u64, usize)>, PackError> {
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
        let recv = || -> Result<Vec<f32>, PackError> { Ok(rx.recv().map_err(|_| PackError::Options("the input reader stopped".into()))??) };
        let classify = |v: f32| -> (f32, [f32; 3]) {
            let s = v as f64;
            premultiplied(tf.sigma(s), tf.colour(s), edge)
        };
        let mut pass = VoxelPass {
            ctx,
            tf,
            classifier,
            lut: ScalarTable::new(&classify),
            edge,
            pnx: ctx.layout.level_dims.get(1).map_or(0, |d| d[0] as usize),
            need_scratch,
            output,
            entries,
            window: [Vec::new(), Vec::new(), Vec::new()],
            next: recv()?,
            voxels: Pyramid::new(VoxelFilter, ctx.layout),
            pending: Vec::new(),
            scratch_row: Vec::new(),
            bands: Vec::new(),
            scratch_dirty: 0,
            scratch_pos: 0,
            scratch_slices: Vec::with_capacity(nz),
        };
        // The voxels with material of the slices not yet swept by the first group.
        let mut behind: Vec<(usize, Material)> = Vec::new();
        for z0 in (0..nz).step_by(batch) {
            // The batch's input slices, received here: the classification runs on the thread
            // pool, where waiting on the reader (which may use the pool itself) could deadlock.
            let end = (z0 + batch).min(nz);
            let incoming: VecDeque<Vec<f32>> = (z0..end).filter(|&z| z + 1 < nz).map(|_| recv()).collect::<Result<_, _>>()?;
            // The first group sweeps the batch of slices before while this one is classified: a
            // direction emits a slab only when it is given the slice after it, by which time the
            // voxel pass has emitted (and so marked) the same slab.
            let (classified, swept) = match &mut first {
                Some(stream) if !behind.is_empty() => rayon::join(|| pass.batch(z0..end, incoming), || stream.slices(&behind)),
                _ => (pass.batch(z0..end, incoming), Ok(())),
            };
            swept?;
            behind = if first.is_some() { classified? } else { classified.map(|_| Vec::new())? };
        }
        if let Some(stream) = &mut first {
            stream.slices(&behind)?;
        }
        Ok(pass.scratch_slices)
    })
}

impl VoxelPass<'_> {
    /// Slices `zs`, the input slices above each in `incoming`: each classified, its voxels with
    /// material pushed into the pyramid and the scratch file, the voxel frames that finish
    /// written.
    fn batch(&mut self, zs: std::ops::Range<usize>, mut incoming: VecDeque<Vec<f32>>) -> Result<Vec<(usize, Material)>, PackError> {
        let nz = self.ctx.info.dims[2];
        let mut out = Vec::new();
        for z in zs {
            self.window.rotate_left(1);
            self.window[1] = std::mem::take(&mut self.next);
            if z + 1 < nz {
                self.next = incoming.pop_front().expect("the batch's slices were received");
            }
            let m = self.slice(z)?;
            out.push((z, m));
        }
        Ok(out)
    }

    /// Slice `z` (in `window[1]`, its neighbours below and in `next`).
    fn slice(&mut self, z: usize) -> Result<Material, PackError> {
        let ctx = self.ctx;
        let info = ctx.info;
        let [nx, ny, nz] = info.dims;
        let window = &self.window;
        let (below, cur) = (if z > 0 { &window[0] } else { &window[1] }, &window[1]);
        let above = if z + 1 < nz { &self.next } else { &window[1] };
        let dz_span = (if z > 0 { 1 } else { 0 } + if z + 1 < nz { 1 } else { 0 }) as f64 * info.spacing[2];
        let centred = self.classifier.samples() == 1;
        let (classifier, lut, edge, tf) = (self.classifier, &self.lut, self.edge, self.tf);
        // Classified a band of rows at a time, keeping the voxels with material only: only they
        // store anything or weigh in their parents.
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
                            let (sigma, e) = lut.get(v).unwrap_or_else(|| premultiplied(tf.sigma(v as f64), tf.colour(v as f64), edge));
                            if sigma > 0.0 {
                                keep(x, y, sigma, e);
                            }
                        }
                    } else {
                        classifier.row(&SliceWindow { below, cur, above, nx, ny }, y, (&mut lo, &mut hi), |x, sigma, c| {
                            let (sigma, e) = premultiplied(sigma, c, edge);
                            if sigma > 0.0 {
                                keep(x, y, sigma, e);
                            }
                        });
                    }
                }
                out
            })
            .collect_into_vec(&mut self.bands);
        let mut m = Material::default();
        let mut material = Vec::new();
        for &([x, y], r, w) in self.bands.iter().flatten() {
            m.push(x, y, nx, self.pnx, r.sigma, w);
            material.push(r);
        }
        if self.need_scratch {
            self.to_scratch(&m)?;
        }
        let (layout, opts, pending) = (ctx.layout, ctx.opts, &mut self.pending);
        self.voxels.push_sparse(z, &m.idx, &m.parent, &material, &mut |l, s, buf| pending.extend(voxel_frames(layout, opts.brick as usize, opts.zstd_level, l, s, buf)));
        if z + 1 == nz {
            self.voxels.finish(&mut |l, s, buf| pending.extend(voxel_frames(layout, opts.brick as usize, opts.zstd_level, l, s, buf)));
        }
        self.write_voxel_frames()?;
        let d = ctx.done.fetch_add(1, Ordering::Relaxed) + 1;
        (ctx.progress)(d, ctx.total);
        Ok(m)
    }

    /// The slice's voxels with material, (index, extinction, weight) each, to the scratch file.
    fn to_scratch(&mut self, m: &Material) -> Result<(), PackError> {
        let ctx = self.ctx;
        let io = |e| PackError::Io { file: ctx.scratch_path.to_path_buf(), source: e };
        self.scratch_row.clear();
        for j in 0..m.idx.len() {
            self.scratch_row.extend_from_slice(&m.idx[j].to_le_bytes());
            self.scratch_row.extend_from_slice(&m.sigma[j].to_le_bytes());
            self.scratch_row.extend_from_slice(&m.w[j].to_le_bytes());
        }
        ctx.scratch.write_all_at(&self.scratch_row, self.scratch_pos).map_err(io)?;
        self.scratch_slices.push((self.scratch_pos, m.idx.len()));
        self.scratch_pos += self.scratch_row.len() as u64;
        // Write back what the page cache holds, so that dirty pages never pile up past a memory
        // limit (cgroup v1 counts them and throttles writers poorly).
        self.scratch_dirty += self.scratch_row.len();
        if self.scratch_dirty >= WRITEBACK_BYTES {
            ctx.scratch.sync_data().map_err(io)?;
            self.scratch_dirty = 0;
        }
        Ok(())
    }

    /// The finished voxel frames to the output; which of their blocks emit (for the direction
    /// frames) to the scratch file.
    fn write_voxel_frames(&mut self) -> Result<(), PackError> {
        let ctx = self.ctx;
        for f in self.pending.drain(..) {
            let r = self.output.write(&f.bytes)?;
            let e = &mut self.entries[f.brick as usize];
            e.frames[0] = r;
            e.emax = f.emax.unwrap_or(0.0);
            e.flags = 0;
            let bits: Vec<u8> = f.emits.expect("a voxel frame's blocks that emit").iter().flat_map(|w| w.to_le_bytes()).collect();
            ctx.scratch.write_all_at(&bits, self.scratch_pos).map_err(|e| PackError::Io { file: ctx.scratch_path.to_path_buf(), source: e })?;
            ctx.emits_at[f.brick as usize].store(self.scratch_pos, Ordering::Relaxed);
            self.scratch_pos += bits.len() as u64;
            ctx.empty[f.brick as usize].store(false, Ordering::Relaxed);
        }
        Ok(())
    }
}

/// The voxel frames of a finished slab `s` of level `l` (`buf`, slice-major records),
/// compressed in parallel, in brick order.
fn voxel_frames(layout: &crate::store::format::Layout, b: usize, zstd_level: i32, l: usize, s: usize, buf: &[u8]) -> Vec<Frame> {
    let dims = layout.level_dims[l].map(|d| d as usize);
    let bricks = layout.level_bricks[l];
    (0..(bricks[0] * bricks[1]) as usize)
        .into_par_iter()
        .filter_map(|k| {
            let (bx, by) = (k % bricks[0] as usize, k / bricks[0] as usize);
            // A brick without extinction stores nothing (stored halves are never negative, so a
            // half is positive exactly when its bits are not all zero).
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
            // Planar: the three emission planes, extinction, then the normals. Emission halves
            // are not negative: the largest is the one with the largest bits.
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
                    *w |= (crate::store::codec::emits(&raw, n, 64 * i + j) as u64) << j;
                }
            }
            let emax = half::f16::from_bits(emax_bits).to_f32();
            let brick = layout.brick_index(l, [bx as u64, by as u64, s as u64]);
            let bytes = compress(&crate::store::codec::palette_encode(&raw, n), zstd_level);
            Some(Frame { brick, slot: 0, bytes, amax: None, emax: Some(emax), emits: Some(emits) })
        })
        .collect()
}
