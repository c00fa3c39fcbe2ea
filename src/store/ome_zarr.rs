//! Writing any volume as a multiscale OME-Zarr 0.4 image (Zarr v2: the version napari,
//! Neuroglancer and Fiji all read), streamed through `zarrs`.
//!
//! Scale 0 holds the samples as float32 (what every reader delivers), in chunks of
//! [`CHUNK`]^3, zstd-compressed; each further scale is the 2x2x2 mean of the one before
//! (a partial block at an odd edge averages what it has), until the largest side fits one
//! chunk. The volume is read once, a layer of chunks at a time: each scale keeps one layer of
//! its own slices until it is full, writes it and passes its mean down, so memory holds about
//! 1.2 layers of the full resolution. The image is built in a sibling folder and renamed into
//! place when complete: an interrupted conversion leaves nothing under the output's name.

use crate::model::volume::{halve_plane, mean_of_pair, SlabReader, VolumeInfo};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use zarrs::array::{Array, ArrayMetadataV2, ArraySubset};
use zarrs::filesystem::FilesystemStore;

/// Chunk side of every scale.
pub const CHUNK: usize = 64;
/// Most scales written.
const MAX_SCALES: usize = 10;

/// Why an OME-Zarr image could not be written.
#[derive(Debug, thiserror::Error)]
#[allow(missing_docs, reason = "a variant's fields are what its message names")]
pub enum ZarrWriteError {
    /// Reading the input failed.
    #[error(transparent)]
    Read(#[from] crate::model::volume::VolumeError),
    /// The file system refused.
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    /// The output exists and is not an OME-Zarr image this would replace.
    #[error("{0}: exists and is not a Zarr folder; remove it or choose another name")]
    Exists(PathBuf),
    /// zarrs refused.
    #[error("{path}: {detail}")]
    Zarr { path: PathBuf, detail: String },
}

/// One scale's array and the slices it has gathered but not yet written.
struct Scale {
    array: Array<FilesystemStore>,
    dims: [usize; 3],
    pending: Vec<f32>,
    /// First slice of `pending`.
    z0: usize,
    /// The next scale's input: one averaged slice waiting for its pair.
    carry: Option<Vec<f32>>,
}

/// The dimensions of each scale: halved (rounding up) until the largest side fits one chunk.
pub fn scale_dims(dims: [usize; 3]) -> Vec<[usize; 3]> {
    let mut v = vec![dims];
    while v.len() < MAX_SCALES && v.last().unwrap().iter().any(|&d| d > CHUNK) {
        let d = *v.last().unwrap();
        v.push(d.map(|n| n.div_ceil(2)));
    }
    v
}

/// Writes `reader`'s volume to `out` as an OME-Zarr 0.4 image named `name`; `progress` gets
/// (slices read, slices in all).
pub fn write_ome_zarr(out: &Path, reader: &mut dyn SlabReader, name: &str, progress: &dyn Fn(u64, u64)) -> Result<(), ZarrWriteError> {
    let io = |path: &Path, source| ZarrWriteError::Io { path: path.to_path_buf(), source };
    if out.exists() && !(out.is_dir() && (out.join(".zgroup").is_file() || out.join("zarr.json").is_file())) {
        return Err(ZarrWriteError::Exists(out.to_path_buf()));
    }
    let parent = out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let tmp = parent.join(format!(".{}.partial{}", out.file_name().unwrap_or_default().to_string_lossy(), std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(|e| io(&tmp, e))?;
    let result = write_into(&tmp, reader, name, progress).and_then(|()| {
        // Replace an earlier image only now that the new one is whole.
        if out.exists() {
            std::fs::remove_dir_all(out).map_err(|e| io(out, e))?;
        }
        std::fs::rename(&tmp, out).map_err(|e| io(out, e))
    });
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    result
}

fn write_into(dir: &Path, reader: &mut dyn SlabReader, name: &str, progress: &dyn Fn(u64, u64)) -> Result<(), ZarrWriteError> {
    let info: VolumeInfo = reader.info().clone();
    let zerr = |detail: String| ZarrWriteError::Zarr { path: dir.to_path_buf(), detail };
    let store = Arc::new(FilesystemStore::new(dir).map_err(|e| zerr(e.to_string()))?);
    let dims = scale_dims(info.dims);
    let write_json = |key: &str, v: serde_json::Value| std::fs::write(dir.join(key), serde_json::to_vec_pretty(&v).expect("json")).map_err(|e| ZarrWriteError::Io { path: dir.join(key), source: e });
    let datasets: Vec<serde_json::Value> = (0..dims.len())
        .map(|k| {
            let f = (1u64 << k) as f64;
            let [sx, sy, sz] = info.spacing.map(|s| s * f);
            // A coarse sample's centre sits half a fine sample past the fine one's.
            let shift = info.spacing.map(|s| s * (f - 1.0) / 2.0);
            serde_json::json!({
                "path": k.to_string(),
                "coordinateTransformations": [
                    {"type": "scale", "scale": [sz, sy, sx]},
                    {"type": "translation", "translation": [info.origin[2] + shift[2], info.origin[1] + shift[1], info.origin[0] + shift[0]]}
                ]
            })
        })
        .collect();
    write_json(".zgroup", serde_json::json!({"zarr_format": 2}))?;
    write_json(
        ".zattrs",
        serde_json::json!({"multiscales": [{
            "version": "0.4",
            "name": name,
            "axes": [{"name": "z", "type": "space"}, {"name": "y", "type": "space"}, {"name": "x", "type": "space"}],
            "datasets": datasets,
            "type": "mean",
            "metadata": {"method": "2x2x2 mean", "written_by": "fvtool convert"}
        }]}),
    )?;
    let mut scales: Vec<Scale> = Vec::with_capacity(dims.len());
    for (k, d) in dims.iter().enumerate() {
        let meta: ArrayMetadataV2 = serde_json::from_value(serde_json::json!({
            "zarr_format": 2,
            "shape": [d[2], d[1], d[0]],
            "chunks": [CHUNK.min(d[2]), CHUNK.min(d[1]), CHUNK.min(d[0])],
            "dtype": "<f4",
            "compressor": {"id": "zstd", "level": 3},
            "fill_value": 0.0,
            "order": "C",
            "filters": null,
            "dimension_separator": "/"
        }))
        .map_err(|e| zerr(format!("array metadata: {e}")))?;
        let array = Array::new_with_metadata(store.clone(), &format!("/{k}"), meta.into()).map_err(|e| zerr(format!("scale {k}: {e}")))?;
        array.store_metadata().map_err(|e| zerr(format!("scale {k}: {e}")))?;
        scales.push(Scale { array, dims: *d, pending: Vec::new(), z0: 0, carry: None });
    }
    let plane = info.slice_len();
    let mut slab = vec![0f32; plane * CHUNK.min(info.dims[2])];
    let mut read = 0;
    while read < info.dims[2] {
        let n = CHUNK.min(info.dims[2] - read);
        let slab = &mut slab[..n * plane];
        reader.read_slices(slab)?;
        for s in slab.chunks(plane) {
            push_slice(&mut scales, 0, s, &zerr)?;
        }
        read += n;
        progress(read as u64, info.dims[2] as u64);
    }
    for k in 0..scales.len() {
        // A lone slice at an odd end is its own mean.
        if let Some(c) = scales[k].carry.take() {
            push_slice(&mut scales, k + 1, &c, &zerr)?;
        }
        flush(&mut scales[k], &zerr)?;
    }
    Ok(())
}

/// Adds one slice to scale `k`, writing its layer when full and passing the mean of each pair
/// of slices down to scale `k + 1`.
fn push_slice(scales: &mut [Scale], k: usize, slice: &[f32], zerr: &dyn Fn(String) -> ZarrWriteError) -> Result<(), ZarrWriteError> {
    if k >= scales.len() {
        return Ok(());
    }
    let [nx, ny, _] = scales[k].dims;
    debug_assert_eq!(slice.len(), nx * ny);
    scales[k].pending.extend_from_slice(slice);
    if scales[k].pending.len() == CHUNK * nx * ny {
        flush(&mut scales[k], zerr)?;
    }
    if k + 1 < scales.len() {
        let half = halve_plane(slice, nx, ny);
        match scales[k].carry.take() {
            None => scales[k].carry = Some(half),
            Some(prev) => {
                push_slice(scales, k + 1, &mean_of_pair(&prev, &half), zerr)?;
            }
        }
    }
    Ok(())
}

/// Writes a scale's gathered slices.
fn flush(s: &mut Scale, zerr: &dyn Fn(String) -> ZarrWriteError) -> Result<(), ZarrWriteError> {
    let [nx, ny, _] = s.dims;
    let n = s.pending.len() / (nx * ny);
    if n == 0 {
        return Ok(());
    }
    let subset = ArraySubset::new_with_ranges(&[s.z0 as u64..(s.z0 + n) as u64, 0..ny as u64, 0..nx as u64]);
    s.array.store_array_subset(&subset, &s.pending[..]).map_err(|e| zerr(format!("slices {}..{}: {e}", s.z0, s.z0 + n)))?;
    s.z0 += n;
    s.pending.clear();
    Ok(())
}
