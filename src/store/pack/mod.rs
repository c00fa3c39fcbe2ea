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
//! ([`crate::model::attenuation::lattice::ShearedSweep`]): a slice costs its voxels with material only. Each direction builds its
//! attenuation frames of every level with the hierarchy filter as the slices go by. Memory is
//! a few slices per direction plus one slab of bricks per level, whatever the depth of the
//! volume.
//!
//! Frames are written in a fixed order: voxel frames (level, slab, brick) as pass 1 finishes
//! them, then each group's direction frames (batch of slices, direction, level, slab, brick),
//! group after group from files of their own. The same job gives the same bytes at any thread
//! count. The output is written under a temporary name and renamed when complete.

mod groups;
mod output;
mod pyramid;
mod scratch;

use crate::model::attenuation::lattice::z_order;
use crate::model::classify::Classifier;
use crate::model::classify::SliceWindow;
use crate::model::directions::Set;
use crate::model::octree::{VoxelFilter, VoxelRec};
use crate::model::tf::CompiledTf;
use crate::model::volume::{SlabReader, VolumeError};
use crate::store::format::*;
use self::groups::BATCH_BYTES_PER_CELL;
use self::groups::SWEEP_BATCH;
use self::groups::Stream;
use self::groups::StreamCtx;
use self::groups::Swept;
use self::output::Frame;
use self::output::Output;
use self::output::TempPath;
use self::output::WRITEBACK_BYTES;
use self::output::compress;
use self::output::gather;
use self::pyramid::Pyramid;
use self::scratch::Material;
use self::scratch::read_material;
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
    /// The stored direction set: the paper's 26, or a denser cube-face lattice.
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
    // that a wave has two streams with no barrier between them (two measured quicker than one
    // or three); a fixed number, not the thread count: the byte layout depends on the job
    // alone.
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
                        *w |= (crate::store::codec::emits(&raw, n, 64 * i + j) as u64) << j;
                    }
                }
                let emax = half::f16::from_bits(emax_bits).to_f32();
                let brick = layout.brick_index(l, [bx as u64, by as u64, s as u64]);
                let bytes = compress(&crate::store::codec::palette_encode(&raw, n), opts.zstd_level);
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
                            classifier.row(&SliceWindow { below, cur, above, nx, ny }, y, (&mut lo, &mut hi), |x, sigma, c| {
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

#[cfg(test)]
mod tests;
