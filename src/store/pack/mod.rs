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
mod plan;
mod pyramid;
mod scratch;
mod voxels;

use crate::model::attenuation::lattice::z_order;
use crate::model::classify::Classifier;
use crate::model::directions::Set;
use crate::model::tf::CompiledTf;
use crate::model::volume::{SlabReader, VolumeError, VolumeInfo};
use crate::store::format::*;
use self::groups::{Stream, StreamCtx, Swept};
use self::output::{Output, TempPath};
use self::plan::Plan;
use self::scratch::{read_material, Material};
use rayon::prelude::*;
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64};

/// How a volume is packed; the defaults are `fvtool pack`'s.
#[derive(Clone, Debug)]
pub struct PackOptions {
    /// Blocks per brick side (a power of two).
    pub brick: u32,
    /// How stored attenuation is quantised.
    pub quant: Quant,
    /// The hierarchy filter for attenuation.
    pub filter: Filter,
    /// zstd compression level (1 to 22).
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

impl PackOptions {
    /// A builder from the defaults, whose [`PackOptionsBuilder::build`] checks every setting.
    pub fn builder() -> PackOptionsBuilder {
        PackOptionsBuilder(PackOptions::default())
    }

    /// Checks the settings that the volume does not decide (brick size, zstd level,
    /// classification samples): what a pack would refuse at its start.
    pub fn check(&self) -> Result<(), PackError> {
        if !(self.brick.is_power_of_two() && (2..=256).contains(&self.brick)) {
            return Err(PackError::Options(format!("brick size {} (a power of two from 2 to 256)", self.brick)));
        }
        if !(1..=22).contains(&self.zstd_level) {
            return Err(PackError::Options(format!("zstd level {} (1 to 22)", self.zstd_level)));
        }
        crate::model::classify::check_samples(self.classify_samples).map_err(|e| PackError::Options(e.to_string()))
    }
}

/// Builds [`PackOptions`].
#[derive(Clone, Debug)]
pub struct PackOptionsBuilder(PackOptions);

impl PackOptionsBuilder {
    /// Blocks per brick side (a power of two).
    pub fn brick(mut self, b: u32) -> Self {
        self.0.brick = b;
        self
    }
    /// How stored attenuation is quantised.
    pub fn quant(mut self, q: Quant) -> Self {
        self.0.quant = q;
        self
    }
    /// The hierarchy filter for attenuation.
    pub fn filter(mut self, f: Filter) -> Self {
        self.0.filter = f;
        self
    }
    /// zstd compression level (1 to 22).
    pub fn zstd_level(mut self, l: i32) -> Self {
        self.0.zstd_level = l;
        self
    }
    /// Memory the attenuation sweeps may plan for.
    pub fn memory_budget(mut self, bytes: u64) -> Self {
        self.0.memory_budget = bytes;
        self
    }
    /// The stored direction set.
    pub fn directions(mut self, set: Set) -> Self {
        self.0.directions = set;
        self
    }
    /// Transfer-function samples per axis over each voxel's box.
    pub fn classify_samples(mut self, n: usize) -> Self {
        self.0.classify_samples = n;
        self
    }
    /// The options, checked ([`PackOptions::check`]).
    pub fn build(self) -> Result<PackOptions, PackError> {
        self.0.check()?;
        Ok(self.0)
    }
}

/// Why a pack did not complete (no output is left behind).
#[derive(Debug, thiserror::Error)]
pub enum PackError {
    /// Reading the input failed.
    #[error(transparent)]
    Volume(#[from] VolumeError),
    /// A file could not be read or written.
    #[error("{file}: {source}")]
    Io {
        /// The file being read or written.
        file: PathBuf,
        /// What failed.
        source: std::io::Error,
    },
    /// The volume does not fit the format (dimensions, bricks).
    #[error("{0}")]
    Format(#[from] FormatError),
    /// The options or the input are not usable (the message says which).
    #[error("invalid pack options: {0}")]
    Options(String),
}

/// What pack did.
#[derive(Clone, Debug, serde::Serialize)]
pub struct PackReport {
    /// Voxels packed.
    pub voxels: u64,
    /// Bricks in the file, and those without material.
    pub bricks: u64,
    #[allow(missing_docs, reason = "documented with bricks")]
    pub empty_bricks: u64,
    /// The file's size.
    pub file_bytes: u64,
    /// Seconds in all.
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
pub fn pack(reader: &mut dyn SlabReader, tf: &CompiledTf, out: &Path, opts: &PackOptions, progress: &(dyn Fn(u64, u64) + Sync)) -> Result<PackReport, PackError> {
    let t0 = std::time::Instant::now();
    let info = reader.info().clone();
    if reader.remaining_slices() != info.dims[2] {
        return Err(PackError::Options("the reader has already been read from".into()));
    }
    opts.check()?;
    let classifier = Classifier::new(tf, opts.classify_samples).map_err(|e| PackError::Options(e.to_string()))?;
    let layout = Layout::new(info.dims.map(|d| d as u64), opts.brick as u64)?;
    // Voxels are indexed within their slice by u32.
    if info.dims[0] * info.dims[1] > u32::MAX as usize {
        return Err(PackError::Options(format!("slices of {}x{} voxels: at most 2^32 a slice", info.dims[0], info.dims[1])));
    }
    let files = Files::new(out)?;
    let mut output = Output { path: files.tmp.0.clone(), file: BufWriter::with_capacity(1 << 20, files.create(&files.tmp.0)?), pos: 0, dirty: 0 };
    output.write(&[0u8; HEADER_LEN])?;
    let scratch = files.create(&files.scratch.0)?;
    let [nx, ny, nz] = info.dims;
    let mut entries: Vec<IndexEntry> = (0..layout.brick_count())
        .map(|i| {
            let (l, c) = layout.brick_at(i);
            IndexEntry::empty(l as u8, [c[0] as u32, c[1] as u32, c[2] as u32], opts.directions)
        })
        .collect();
    let plan = Plan::new(nx * ny, opts);
    let done = AtomicU64::new(0);
    let total = (1 + usize::from(!plan.first_group.is_empty()) + plan.groups.len()) as u64 * nz as u64;
    let empty: Vec<AtomicBool> = (0..entries.len()).map(|_| AtomicBool::new(true)).collect();
    // Where each brick's emitting blocks are in the scratch file.
    let emits_at: Vec<AtomicU64> = (0..entries.len()).map(|_| AtomicU64::new(u64::MAX)).collect();
    let ctx = StreamCtx { layout: &layout, info: &info, set: opts.directions, opts, empty: &empty, emits_at: &emits_at, scratch: &scratch, scratch_path: &files.scratch.0, done: &done, total, progress };
    let mut pass_seconds = Vec::new();

    // Pass 1: voxels, and the first group of directions one batch of slices behind.
    let t_pass = std::time::Instant::now();
    let mut first = if plan.first_group.is_empty() { None } else { Some(Stream::new(&ctx, &plan.first_group, files.part(0))?) };
    let scratch_slices = voxels::pass1(reader, &ctx, tf, &classifier, &mut output, &mut entries, first.as_mut(), (plan.batch, !plan.groups.is_empty()))?;
    pass_seconds.push(t_pass.elapsed().as_secs_f64());
    let mut swept: Vec<Swept> = first.map(Stream::done).into_iter().collect();

    // Then the other groups over the scratch file, a wave of them at a time.
    for wave in &plan.waves {
        let t_wave = std::time::Instant::now();
        swept.extend(sweep_wave(&ctx, &plan, wave, &scratch_slices, &files)?);
        pass_seconds.push(t_wave.elapsed().as_secs_f64());
    }
    drop(scratch);
    // Direction frames, group after group.
    for stream in swept {
        stream.append_to(&mut output, &mut entries)?;
    }
    let file_bytes = finish(output, &entries, &info, &layout, opts, tf, &classifier)?;
    files.keep(out)?;
    let empty_bricks = entries.iter().filter(|e| e.is_empty()).count() as u64;
    Ok(PackReport { voxels: info.voxel_count() as u64, bricks: entries.len() as u64, empty_bricks, file_bytes, seconds: t0.elapsed().as_secs_f64(), pass_seconds })
}

/// The files pack writes beside the output: the output under a temporary name, the scratch
/// file and the groups' part files, each deleted when dropped unless kept.
struct Files {
    dir: PathBuf,
    name: String,
    tmp: TempPath,
    scratch: TempPath,
}

impl Files {
    fn new(out: &Path) -> Result<Files, PackError> {
        let dir = out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new(".")).to_path_buf();
        let name = out.file_name().ok_or_else(|| PackError::Options("output has no file name".into()))?.to_string_lossy().to_string();
        let tmp = TempPath(dir.join(format!(".{name}.partial-{}", std::process::id())), false);
        let scratch = TempPath(dir.join(format!(".{name}.scratch-{}", std::process::id())), false);
        Ok(Files { dir, name, tmp, scratch })
    }

    /// Group `g`'s file of direction frames.
    fn part(&self, g: usize) -> PathBuf {
        self.dir.join(format!(".{}.part{g}-{}", self.name, std::process::id()))
    }

    /// Creates `path` for reading and writing.
    fn create(&self, path: &Path) -> Result<File, PackError> {
        std::fs::OpenOptions::new().read(true).write(true).create(true).truncate(true).open(path).map_err(|e| PackError::Io { file: path.to_path_buf(), source: e })
    }

    /// The complete output into its place.
    fn keep(mut self, out: &Path) -> Result<(), PackError> {
        std::fs::rename(&self.tmp.0, out).map_err(|e| PackError::Io { file: out.to_path_buf(), source: e })?;
        self.tmp.1 = true;
        Ok(())
    }
}

/// One wave of the later groups, side by side, each over the scratch file in its own z order.
fn sweep_wave<'a>(ctx: &'a StreamCtx<'a>, plan: &Plan, wave: &[usize], scratch_slices: &[(u64, usize)], files: &Files) -> Result<Vec<Swept>, PackError> {
    let nz = ctx.info.dims[2];
    let nx = ctx.info.dims[0];
    let pnx = ctx.layout.level_dims.get(1).map_or(0, |d| d[0] as usize);
    let mut streams: Vec<(Stream, bool)> = Vec::new();
    for &g in wave {
        let (dirs, descending) = &plan.groups[g];
        streams.push((Stream::new(ctx, dirs, files.part(1 + g))?, *descending));
    }
    streams
        .into_par_iter()
        .map(|(mut stream, descending)| {
            let zs: Vec<usize> = z_order(if descending { 1 } else { -1 }, nz).collect();
            for chunk in zs.chunks(plan.batch) {
                let batch: Vec<(usize, Material)> = chunk
                    .iter()
                    .map(|&z| {
                        let (at, n) = scratch_slices[z];
                        Ok((z, read_material(ctx.scratch, ctx.scratch_path, at, n, nx, pnx)?))
                    })
                    .collect::<Result<_, PackError>>()?;
                stream.slices(&batch)?;
            }
            Ok(stream.done())
        })
        .collect()
}

/// The transfer function (with how it was applied: readers of the TF ignore the extra key),
/// the index and the header; the file synced. Returns the file's size.
fn finish(output: Output, entries: &[IndexEntry], info: &VolumeInfo, layout: &Layout, opts: &PackOptions, tf: &CompiledTf, classifier: &Classifier) -> Result<u64, PackError> {
    let mut output = output;
    let mut tf_value = serde_json::to_value(tf.source()).expect("a transfer function serialises");
    tf_value["classify_samples"] = classifier.samples().into();
    let tf_json = serde_json::to_vec(&tf_value).expect("a transfer function serialises");
    let tf_ref = output.write(&tf_json)?;
    let mut index = Vec::with_capacity(entries.len() * INDEX_ENTRY_LEN);
    for e in entries {
        e.encode(&mut index);
    }
    let index_offset = output.pos;
    let index_hash = xxhash_rust::xxh3::xxh3_64(&index);
    output.write(&index)?;
    let header = Header {
        dims: info.dims.map(|d| d as u32),
        levels: layout.levels() as u32,
        brick: opts.brick,
        directions: opts.directions,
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
        kernel_edge: (info.spacing[0] * info.spacing[1] * info.spacing[2]).cbrt(),
    };
    let file_bytes = output.pos;
    let path = output.path.clone();
    let io = |e| PackError::Io { file: path.clone(), source: e };
    let mut file = output.file.into_inner().map_err(|e| PackError::Io { file: path.clone(), source: e.into_error() })?;
    file.seek(SeekFrom::Start(0)).map_err(io)?;
    file.write_all(&header.encode()).map_err(io)?;
    file.sync_all().map_err(io)?;
    Ok(file_bytes)
}

#[cfg(test)]
mod tests;
