//! How results are kept: the only place that writes files. Every writer writes a temporary
//! file beside the target and renames it into place, so an interrupted run leaves no
//! half-written output under the target name.

pub mod cache;
pub mod codec;
pub mod format;
pub mod image;
#[cfg(feature = "zarr")]
pub mod ome_zarr;
pub mod pack;
pub mod reader;

use std::io::Write;
use std::path::Path;

/// Writes `bytes` to `path` atomically (temporary file, fsync, rename).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().ok_or_else(|| std::io::Error::new(std::io::ErrorKind::InvalidInput, "output path has no file name"))?;
    let tmp = dir.join(format!(".{}.tmp{}", name.to_string_lossy(), std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Writes a volume as a detached NRRD (`X.nhdr` beside `X.raw`, float32 little-endian),
/// streamed slab by slab; both files are written under temporary names and renamed when done.
pub fn write_nrrd(header_path: &Path, reader: &mut dyn crate::model::volume::SlabReader, progress: &dyn Fn(u64, u64)) -> std::io::Result<()> {
    let info = reader.info().clone();
    let raw_path = header_path.with_extension("raw");
    let raw_name = raw_path.file_name().unwrap_or_default().to_string_lossy().to_string();
    let tmp = raw_path.with_extension(format!("raw.tmp{}", std::process::id()));
    let result = (|| {
        let mut w = std::io::BufWriter::with_capacity(1 << 20, std::fs::File::create(&tmp)?);
        let mut slab = vec![0f32; info.slice_len()];
        for z in 0..info.dims[2] {
            reader.read_slices(&mut slab).map_err(|e| std::io::Error::other(e.to_string()))?;
            let bytes: Vec<u8> = slab.iter().flat_map(|v| v.to_le_bytes()).collect();
            w.write_all(&bytes)?;
            progress(z as u64 + 1, info.dims[2] as u64);
        }
        w.into_inner().map_err(|e| e.into_error())?.sync_all()?;
        std::fs::rename(&tmp, &raw_path)?;
        let [sx, sy, sz] = info.spacing;
        let [ox, oy, oz] = info.origin;
        let header = format!(
            "NRRD0004\n# written by fvtool\ntype: float\ndimension: 3\nsizes: {} {} {}\nspacings: {sx} {sy} {sz}\nspace origin: ({ox},{oy},{oz})\nendian: little\nencoding: raw\ndata file: {raw_name}\n",
            info.dims[0], info.dims[1], info.dims[2]
        );
        write_atomic(header_path, header.as_bytes())
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}
