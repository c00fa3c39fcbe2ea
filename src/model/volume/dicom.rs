//! DICOM series (a folder of single-frame slices, as every CT and MRI scanner writes them),
//! through dicom-rs: `dicom-object` parses, `dicom-pixeldata` decodes (native, RLE, JPEG
//! baseline and lossless, deflate) and applies the modality LUT (RescaleSlope and
//! RescaleIntercept: Hounsfield units for CT).
//!
//! Slices are grouped by SeriesInstanceUID and ordered by ImagePositionPatient projected on the
//! slice normal (the cross product of ImageOrientationPatient's row and column directions), never
//! by file name or InstanceNumber, which scanners do not keep in step with position. Spacing is
//! PixelSpacing in the slice and the gap between positions across; a gap that differs from the
//! others (a missing slice, a change of slice thickness) is refused naming the slices, or
//! resampled linearly onto the series' most common gap when asked. Headers are read without
//! their pixels first; a slice's pixels are decoded only when its slab is asked for, so memory
//! holds two slices at most. Index space is the series' own (columns, rows, slices in position
//! order) from the origin: patient orientation is not applied, as for NIfTI.

use super::series::{plan_series, SeriesPlan, Slice};
use super::{whole_slices, SlabReader, VolumeError, VolumeInfo};
use dicom_dictionary_std::tags;
use dicom_encoding::transfer_syntax::TransferSyntaxIndex;
use dicom_object::{DefaultDicomObject, OpenFileOptions};
use dicom_pixeldata::PixelDecoder;
use dicom_transfer_syntax_registry::TransferSyntaxRegistry;
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Choices a DICOM folder may need.
#[derive(Clone, Debug, Default)]
pub struct DicomOptions {
    /// The series to read, by SeriesInstanceUID, when the folder holds several.
    pub series: Option<String>,
    /// Resample uneven slice gaps onto the most common gap instead of refusing them.
    pub allow_uneven: bool,
}

/// Whether `path` starts as a DICOM Part 10 file does (128 bytes of preamble, then "DICM").
pub fn is_dicom_file(path: &Path) -> bool {
    use std::io::Read;
    let mut head = [0u8; 132];
    std::fs::File::open(path).and_then(|mut f| f.read_exact(&mut head)).is_ok() && &head[128..] == b"DICM"
}

/// A DICOM series delivered slab by slab.
pub struct DicomSeries {
    dir: PathBuf,
    info: VolumeInfo,
    slices: Vec<Slice>,
    /// Position of each slice along the normal (increasing).
    depth: Vec<f64>,
    /// Resampling: the output slice positions; None reads the slices as they are.
    resample: Option<Vec<f64>>,
    next: usize,
    /// The last decoded slices (index, samples), kept for resampling.
    decoded: Vec<(usize, Vec<f32>)>,
    notes: Vec<String>,
}

/// Opens the DICOM series in folder `path`, or the series of file `path` among the files beside
/// it.
pub fn open_dicom(path: &Path, opts: &DicomOptions) -> Result<DicomSeries, VolumeError> {
    let io = |file: &Path, e| VolumeError::Io { file: file.to_path_buf(), source: e };
    let dir = if path.is_dir() { path.to_path_buf() } else { path.parent().map(Path::to_path_buf).unwrap_or_else(|| PathBuf::from(".")) };
    if path.is_file() && !is_dicom_file(path) {
        return Err(VolumeError::Header { file: path.to_path_buf(), detail: "not a DICOM file (no DICM marker after the 128-byte preamble)".into() });
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .map_err(|e| io(&dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && is_dicom_file(p))
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(VolumeError::Invalid(format!("{}: no DICOM files (with the DICM marker) in this folder", dir.display())));
    }
    // Read in parallel; the first failure in file order is the one reported.
    let mut slices: Vec<Slice> = files.par_iter().map(|f| read_header(f)).collect::<Vec<_>>().into_iter().collect::<Result<_, _>>()?;
    let mut by_series: BTreeMap<String, Vec<Slice>> = BTreeMap::new();
    for s in slices.drain(..) {
        by_series.entry(s.series.clone()).or_default().push(s);
    }
    let listing = |m: &BTreeMap<String, Vec<Slice>>| m.iter().map(|(uid, v)| format!("{uid} ({} slices{})", v.len(), if v[0].description.is_empty() { String::new() } else { format!(", {}", v[0].description) })).collect::<Vec<_>>().join("; ");
    // One file named: its own series, unless --series says otherwise.
    let own = if path.is_file() && opts.series.is_none() { Some(read_header(path)?.series) } else { None };
    let slices = match opts.series.as_ref().or(own.as_ref()) {
        Some(uid) => match by_series.remove(uid.as_str()) {
            Some(v) => v,
            None => return Err(VolumeError::Invalid(format!("{}: no series {uid}; the folder holds {}", dir.display(), listing(&by_series)))),
        },
        None if by_series.len() > 1 => return Err(VolumeError::Invalid(format!("{}: {} series in one folder; pick one with --series UID: {}", dir.display(), by_series.len(), listing(&by_series)))),
        None => by_series.into_values().next().expect("one series"),
    };
    DicomSeries::new(dir, slices, opts)
}

/// Reads a file's header (everything before the pixel data), checking what a volume needs.
fn read_header(file: &Path) -> Result<Slice, VolumeError> {
    let obj = OpenFileOptions::new().read_until(tags::PIXEL_DATA).open_file(file).map_err(|e| VolumeError::Header { file: file.to_path_buf(), detail: format!("not a readable DICOM file: {e}") })?;
    header_of(file, &obj)
}

/// The slice a parsed header describes.
fn header_of(file: &Path, obj: &DefaultDicomObject) -> Result<Slice, VolumeError> {
    let bad = |detail: String| VolumeError::Header { file: file.to_path_buf(), detail };
    check_syntax(file, obj)?;
    let text = |tag, name: &str| -> Result<String, VolumeError> {
        let e = obj.element_opt(tag).ok().flatten().ok_or_else(|| bad(format!("no {name}")))?;
        Ok(e.to_str().map_err(|e| bad(format!("{name}: {e}")))?.trim_end_matches(['\0', ' ']).to_string())
    };
    let floats = |tag, name: &str, n: usize| -> Result<Vec<f64>, VolumeError> {
        let e = obj.element_opt(tag).ok().flatten().ok_or_else(|| bad(format!("no {name}")))?;
        let v = e.to_multi_float64().map_err(|e| bad(format!("{name}: {e}")))?;
        if v.len() != n || v.iter().any(|x| !x.is_finite()) {
            return Err(bad(format!("{name} has {} values {v:?}; expected {n} finite numbers", v.len())));
        }
        Ok(v)
    };
    let int = |tag, name: &str| -> Result<i64, VolumeError> {
        let e = obj.element_opt(tag).ok().flatten().ok_or_else(|| bad(format!("no {name}")))?;
        e.to_int::<i64>().map_err(|e| bad(format!("{name}: {e}")))
    };
    let frames = obj.element_opt(tags::NUMBER_OF_FRAMES).ok().flatten().and_then(|e| e.to_int::<i64>().ok()).unwrap_or(1);
    if frames != 1 {
        return Err(VolumeError::Unsupported { file: file.to_path_buf(), what: format!("multi-frame DICOM ({frames} frames in one file); series of single-frame slices only") });
    }
    let samples = obj.element_opt(tags::SAMPLES_PER_PIXEL).ok().flatten().and_then(|e| e.to_int::<i64>().ok()).unwrap_or(1);
    if samples != 1 {
        return Err(VolumeError::Unsupported { file: file.to_path_buf(), what: format!("{samples} samples per pixel (colour images); scalar volumes only") });
    }
    let (rows, cols) = (int(tags::ROWS, "Rows")?, int(tags::COLUMNS, "Columns")?);
    if rows <= 0 || cols <= 0 {
        return Err(VolumeError::Dims { file: file.to_path_buf(), dims: vec![cols, rows], detail: "Rows and Columns must be positive".into() });
    }
    let ps = floats(tags::PIXEL_SPACING, "PixelSpacing", 2)?;
    if ps.iter().any(|&v| v <= 0.0) {
        return Err(bad(format!("PixelSpacing {ps:?} must be positive")));
    }
    let p = floats(tags::IMAGE_POSITION_PATIENT, "ImagePositionPatient", 3)?;
    let o = floats(tags::IMAGE_ORIENTATION_PATIENT, "ImageOrientationPatient", 6)?;
    Ok(Slice {
        file: file.to_path_buf(),
        series: text(tags::SERIES_INSTANCE_UID, "SeriesInstanceUID")?,
        description: text(tags::SERIES_DESCRIPTION, "SeriesDescription").unwrap_or_default(),
        rows: rows as usize,
        cols: cols as usize,
        pixel_spacing: [ps[0], ps[1]],
        position: [p[0], p[1], p[2]],
        orientation: [o[0], o[1], o[2], o[3], o[4], o[5]],
    })
}

/// Refuses a transfer syntax whose pixel data this build cannot decode, naming it.
fn check_syntax(file: &Path, obj: &DefaultDicomObject) -> Result<(), VolumeError> {
    let uid = obj.meta().transfer_syntax().trim_end_matches(['\0', ' ']);
    match TransferSyntaxRegistry.get(uid) {
        Some(ts) if ts.can_decode_all() => Ok(()),
        Some(ts) => Err(VolumeError::Unsupported { file: file.to_path_buf(), what: format!("transfer syntax {} ({uid}): its pixel data cannot be decoded by this build", ts.name()) }),
        None => Err(VolumeError::Unsupported { file: file.to_path_buf(), what: format!("unknown transfer syntax {uid}") }),
    }
}

impl DicomSeries {
    fn new(dir: PathBuf, slices: Vec<Slice>, opts: &DicomOptions) -> Result<Self, VolumeError> {
        let plan = plan_series(&dir, slices, opts.allow_uneven)?;
        let SeriesPlan { info, slices, depth, resample, notes } = plan;
        Ok(DicomSeries { dir, info, slices, depth, resample, next: 0, decoded: Vec::new(), notes })
    }

    /// Decoded samples of slice `i` (modality LUT applied), kept for the next call.
    fn slice(&mut self, i: usize) -> Result<&[f32], VolumeError> {
        if let Some(k) = self.decoded.iter().position(|(j, _)| *j == i) {
            return Ok(&self.decoded[k].1);
        }
        let s = &self.slices[i];
        let bad = |detail: String| VolumeError::Header { file: s.file.clone(), detail };
        let obj = dicom_object::open_file(&s.file).map_err(|e| bad(format!("not a readable DICOM file: {e}")))?;
        let pixels = obj.decode_pixel_data().map_err(|e| bad(format!("pixel data: {e}")))?;
        let v: Vec<f32> = pixels.to_vec_frame::<f32>(0).map_err(|e| bad(format!("pixel data: {e}")))?;
        let n = s.rows * s.cols;
        if v.len() != n {
            return Err(bad(format!("pixel data holds {} samples; Rows x Columns is {n}", v.len())));
        }
        if let Some(k) = v.iter().position(|x| !x.is_finite()) {
            return Err(VolumeError::NonFinite { file: s.file.clone(), x: k % s.cols, y: k / s.cols, z: i, value: v[k] });
        }
        if self.decoded.len() >= 2 {
            self.decoded.remove(0);
        }
        self.decoded.push((i, v));
        Ok(&self.decoded.last().expect("just pushed").1)
    }
}

impl SlabReader for DicomSeries {
    fn info(&self) -> &VolumeInfo {
        &self.info
    }
    fn path(&self) -> &Path {
        &self.dir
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
            let k = self.next;
            match self.resample.as_ref().map(|r| r[k]) {
                None => chunk.copy_from_slice(self.slice(k)?),
                Some(z) => {
                    // The slices either side of z, and the weight of the far one.
                    let hi = self.depth.partition_point(|&d| d < z).clamp(1, self.depth.len() - 1);
                    let t = ((z - self.depth[hi - 1]) / (self.depth[hi] - self.depth[hi - 1])).clamp(0.0, 1.0) as f32;
                    chunk.copy_from_slice(self.slice(hi - 1)?);
                    if t > 0.0 {
                        let b = self.slice(hi)?;
                        for (o, &v) in chunk.iter_mut().zip(b) {
                            *o += (v - *o) * t;
                        }
                    }
                }
            }
            self.next += 1;
        }
        Ok(())
    }
}

impl std::fmt::Debug for DicomSeries {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DicomSeries").field("dir", &self.dir).field("info", &self.info).field("slices", &self.slices.len()).finish()
    }
}
