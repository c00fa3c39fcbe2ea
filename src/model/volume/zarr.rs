//! Zarr arrays and OME-Zarr images (0.4 on Zarr v2, 0.5 on Zarr v3, sharded arrays included),
//! through `zarrs`, with its zstd, blosc and gzip codecs.
//!
//! An OME-Zarr image's `multiscales` metadata names its axes, their order and kinds, and one
//! array per stored scale with its coordinate transformations: the voxel size is the scale
//! transformation's factors along x, y and z and the origin its translation (composed with the
//! multiscale's own, if it has them). Time
//! and channel axes are fixed at `--time` and `--channel`; any other axis must have one entry.
//! A plain array without OME metadata takes its axes from `--axes`, else from its dimension
//! names (Zarr v3), else `zyx` when it has three. Axes may come in any order: the samples are
//! rearranged into x fastest as they are read.
//!
//! Memory stays bounded: the array is read one layer of chunks along z at a time (the chunks
//! that hold the next slices, across the whole of x and y; the inner chunks of a sharded array),
//! and served slab by slab from it.

use super::{whole_slices, SlabReader, VolumeError, VolumeInfo};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use zarrs::array::{Array, ArrayShardedExt, ArraySubset};
use zarrs::filesystem::FilesystemStore;
use zarrs::group::Group;
use zarrs::plugin::{ExtensionName, ZarrVersion};
use super::ome::{read_multiscales, Refusal};

/// Choices an OME-Zarr image or a plain Zarr array may need.
#[derive(Clone, Debug, Default)]
pub struct ZarrOptions {
    /// The stored scale to read (0: full resolution).
    pub scale: usize,
    /// The channel, when the image has a channel axis.
    pub channel: usize,
    /// The time point, when the image has a time axis.
    pub time: usize,
    /// The axes of an array without OME metadata, slowest first (such as `zyx` or `czyx`).
    pub axes: Option<String>,
}

/// A Zarr array delivered slab by slab.
pub struct ZarrVolume {
    path: PathBuf,
    array: Array<FilesystemStore>,
    /// Name of the array within the store, for messages.
    array_path: String,
    info: VolumeInfo,
    /// The array axis of x, y and z.
    axis: [usize; 3],
    /// Every other axis's fixed index.
    fixed: Vec<(usize, u64)>,
    /// Slices per layer of chunks along z.
    layer: usize,
    /// The array's data type, by its Zarr v3 name.
    dtype: String,
    /// The current layer's samples (z, y, x with x fastest) and its first slice.
    buffer: Vec<f32>,
    buffer_z: usize,
    next: usize,
    notes: Vec<String>,
}

/// Opens an OME-Zarr image (the group) or a plain Zarr array at `path`.
pub fn open_zarr(path: &Path, opts: &ZarrOptions) -> Result<ZarrVolume, VolumeError> {
    let bad = |detail: String| VolumeError::Header { file: path.to_path_buf(), detail };
    let store = Arc::new(FilesystemStore::new(path).map_err(|e| bad(format!("not a Zarr store: {e}")))?);
    let mut notes = Vec::new();
    let (array_path, axes, kinds, spacing) = match Group::open(store.clone(), "/") {
        Ok(group) => {
            let image = read_multiscales(group.attributes(), opts.scale).map_err(|e| match e {
                Refusal::Header(detail) => bad(detail),
                Refusal::Choice(detail) => VolumeError::Invalid(format!("{}: {detail}", path.display())),
            })?;
            (image.array, image.axes, image.kinds, Some((image.spacing, image.origin)))
        }
        Err(_) => {
            let array = Array::open(store.clone(), "/").map_err(|e| bad(format!("neither an OME-Zarr image nor a Zarr array: {e}")))?;
            let n = array.shape().len();
            let names: Vec<String> = match (&opts.axes, array.dimension_names()) {
                (Some(a), _) => a.chars().map(|c| c.to_ascii_lowercase().to_string()).collect(),
                (None, Some(d)) if d.iter().all(|n| n.is_some()) => d.iter().map(|n| n.as_deref().unwrap_or("").to_ascii_lowercase()).collect(),
                (None, _) if n == 3 => {
                    notes.push(format!("{}: a Zarr array without axis names; read as z, y, x (x fastest; --axes to say otherwise)", path.display()));
                    vec!["z".into(), "y".into(), "x".into()]
                }
                _ => return Err(VolumeError::Invalid(format!("{}: a {n}-D Zarr array without axis names: say which is which with --axes (such as czyx)", path.display()))),
            };
            if names.len() != n {
                return Err(VolumeError::Invalid(format!("{}: --axes names {} axes; the array has {n}", path.display(), names.len())));
            }
            let kinds = names.iter().map(|a| match a.as_str() { "t" => "time", "c" => "channel", _ => "space" }.to_string()).collect();
            (String::from("/"), names, kinds, None)
        }
    };
    let array = Array::open(store, &array_path).map_err(|e| bad(format!("array {array_path}: {e}")))?;
    let shape = array.shape().to_vec();
    if shape.len() != axes.len() {
        return Err(bad(format!("array {array_path} has {} dimensions; the metadata names {} axes", shape.len(), axes.len())));
    }
    let find = |name: &str| axes.iter().position(|a| a == name);
    let (Some(ax), Some(ay), Some(az)) = (find("x"), find("y"), find("z")) else {
        return Err(VolumeError::Unsupported { file: path.to_path_buf(), what: format!("axes {axes:?}: a volume needs axes named x, y and z") });
    };
    let mut fixed = Vec::new();
    for (i, kind) in kinds.iter().enumerate() {
        if i == ax || i == ay || i == az {
            continue;
        }
        let (flag, at) = match kind.as_str() {
            "time" => ("--time", opts.time as u64),
            "channel" => ("--channel", opts.channel as u64),
            _ if shape[i] == 1 => ("", 0),
            _ => return Err(VolumeError::Unsupported { file: path.to_path_buf(), what: format!("axis '{}' of {} entries, neither time nor channel", axes[i], shape[i]) }),
        };
        if at >= shape[i] {
            return Err(VolumeError::Invalid(format!("{}: {flag} {at}: axis '{}' has {} entries (0 to {})", path.display(), axes[i], shape[i], shape[i] - 1)));
        }
        fixed.push((i, at));
    }
    let dims = [shape[ax], shape[ay], shape[az]].map(|d| d as usize);
    let (spacing, origin) = match spacing {
        Some((s, o)) => ([s[ax], s[ay], s[az]], [o[ax], o[ay], o[az]]),
        None => ([1.0; 3], [0.0; 3]),
    };
    if spacing.iter().any(|&v| v <= 0.0) {
        return Err(bad(format!("scale {spacing:?} along x, y, z: voxel sizes must be positive")));
    }
    let info = VolumeInfo { dims, spacing, origin };
    info.validate(path)?;
    // A sharded array is read by its inner chunks (zarrs decodes parts of a shard): a layer is
    // one inner chunk deep, however deep the shards are.
    let chunk = match array.effective_subchunk_shape() {
        Some(inner) => inner,
        None => array.chunk_shape(&vec![0; shape.len()]).map_err(|e| bad(format!("array {array_path}: {e}")))?,
    };
    let layer = (chunk[az].get() as usize).clamp(1, dims[2]);
    let ty = array.data_type().name(ZarrVersion::V3).map(|n| n.to_string()).unwrap_or_default();
    if !matches!(ty.as_str(), "uint8" | "int8" | "uint16" | "int16" | "uint32" | "int32" | "uint64" | "int64" | "float32" | "float64") {
        return Err(VolumeError::Unsupported { file: path.to_path_buf(), what: format!("Zarr data type '{ty}' (integers and floats only)") });
    }
    Ok(ZarrVolume { path: path.to_path_buf(), array, array_path, info, axis: [ax, ay, az], fixed, layer, dtype: ty, buffer: Vec::new(), buffer_z: usize::MAX, next: 0, notes })
}

impl ZarrVolume {
    /// Reads the layer of chunks holding slice `z` into the buffer.
    fn load_layer(&mut self, z: usize) -> Result<(), VolumeError> {
        let z0 = z / self.layer * self.layer;
        let z1 = (z0 + self.layer).min(self.info.dims[2]);
        let n = self.array.shape().len();
        let mut ranges: Vec<std::ops::Range<u64>> = vec![0..1; n];
        let [ax, ay, az] = self.axis;
        ranges[ax] = 0..self.info.dims[0] as u64;
        ranges[ay] = 0..self.info.dims[1] as u64;
        ranges[az] = z0 as u64..z1 as u64;
        for &(i, at) in &self.fixed {
            ranges[i] = at..at + 1;
        }
        let subset = ArraySubset::new_with_ranges(&ranges);
        let fail = |e: zarrs::array::ArrayError| VolumeError::Header { file: self.path.clone(), detail: format!("array {}, slices {z0}..{z1}: {e}", self.array_path) };
        macro_rules! get {
            ($t:ty) => {
                self.array.retrieve_array_subset::<Vec<$t>>(&subset).map_err(fail)?.into_iter().map(|v| v as f32).collect::<Vec<f32>>()
            };
        }
        let raw: Vec<f32> = match self.dtype.as_str() {
            "uint8" => get!(u8),
            "int8" => get!(i8),
            "uint16" => get!(u16),
            "int16" => get!(i16),
            "uint32" => get!(u32),
            "int32" => get!(i32),
            "uint64" => get!(u64),
            "int64" => get!(i64),
            "float32" => get!(f32),
            _ => get!(f64),
        };
        // The subset's samples are in the array's axis order, the last fastest: strides of x,
        // y and z in it.
        let extent: Vec<usize> = ranges.iter().map(|r| (r.end - r.start) as usize).collect();
        let mut stride = vec![1usize; n];
        for i in (0..n.saturating_sub(1)).rev() {
            stride[i] = stride[i + 1] * extent[i + 1];
        }
        let [nx, ny, _] = self.info.dims;
        let nz = z1 - z0;
        self.buffer.resize(nx * ny * nz, 0.0);
        if stride[ax] == 1 && stride[ay] == nx && stride[az] == nx * ny {
            self.buffer.copy_from_slice(&raw);
        } else {
            for k in 0..nz {
                for j in 0..ny {
                    let row = &mut self.buffer[nx * (j + ny * k)..][..nx];
                    let base = j * stride[ay] + k * stride[az];
                    for (i, o) in row.iter_mut().enumerate() {
                        *o = raw[base + i * stride[ax]];
                    }
                }
            }
        }
        if let Some(k) = self.buffer.iter().position(|v| !v.is_finite()) {
            return Err(VolumeError::NonFinite { file: self.path.clone(), x: k % nx, y: (k / nx) % ny, z: z0 + k / (nx * ny), value: self.buffer[k] });
        }
        self.buffer_z = z0;
        Ok(())
    }
}

impl SlabReader for ZarrVolume {
    fn info(&self) -> &VolumeInfo {
        &self.info
    }
    fn path(&self) -> &Path {
        &self.path
    }
    fn remaining_slices(&self) -> usize {
        self.info.dims[2] - self.next
    }
    fn notes(&self) -> Vec<String> {
        self.notes.clone()
    }
    fn read_slices(&mut self, out: &mut [f32]) -> Result<(), VolumeError> {
        let s = self.info.slice_len();
        whole_slices(out.len(), s, self.remaining_slices())?;
        for chunk in out.chunks_mut(s) {
            let z = self.next;
            if self.buffer_z == usize::MAX || z < self.buffer_z || z >= self.buffer_z + self.layer {
                self.load_layer(z)?;
            }
            chunk.copy_from_slice(&self.buffer[(z - self.buffer_z) * s..][..s]);
            self.next += 1;
        }
        Ok(())
    }
}

impl std::fmt::Debug for ZarrVolume {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ZarrVolume").field("path", &self.path).field("array", &self.array_path).field("info", &self.info).finish()
    }
}
