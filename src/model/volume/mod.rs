//! Scalar volumes: the grid, its geometry, and readers that deliver it slab by slab.
//!
//! Owns: [`VolumeInfo`] (dims, spacing, origin), [`Volume`] (a whole grid in memory, f32), the
//! [`SlabReader`] trait that every input format implements, and the readers: raw, NRRD,
//! NIfTI-1, DICOM series, TIFF stacks and (OME-)Zarr, each detected from its path by
//! [`open_volume_with`]. Readers convert samples to f32 as they stream (applying NIfTI's scl_slope/scl_inter)
//! and reject non-finite samples with the position of the first one: NaN has no place in an
//! emission-absorption integral, and silently mapping it would hide a broken input.
//!
//! Must not: render, or write files. Nothing here trusts a header: every size is checked
//! against overflow and against the bytes actually present before anything is allocated.

#[cfg(feature = "dicom")]
mod dicom;
mod nifti;
mod nrrd;
mod ome;
mod raw;
mod series;
mod stream;
mod tiff;
#[cfg(feature = "zarr")]
mod zarr;

#[cfg(feature = "dicom")]
pub use dicom::{is_dicom_file, open_dicom, DicomOptions, DicomSeries};
pub use nifti::{nifti_from_bytes, open_nifti};
pub use nrrd::open_nrrd;
pub use raw::{open_raw, RawOptions};
pub use stream::{Endian, SampleType};
pub use self::tiff::{open_tiff, TiffStack};
#[cfg(feature = "zarr")]
pub use zarr::{open_zarr, ZarrOptions, ZarrVolume};
pub use ome::{read_multiscales, Multiscale, Refusal};
pub use series::{plan_series, SeriesPlan, Slice};

use std::path::{Path, PathBuf};

/// Largest volume, in samples, that a header may claim (2^40, a 10240^3 grid): a hostile
/// header cannot make us plan for more.
pub(crate) const MAX_SAMPLES: u64 = 1 << 40;

/// Errors of reading a volume. Each names the file.
#[derive(Debug, thiserror::Error)]
#[allow(missing_docs, reason = "a variant's fields are what its message names")]
pub enum VolumeError {
    /// The file could not be opened or read.
    #[error("{file}: {source}")]
    Io { file: PathBuf, source: std::io::Error },
    /// The header is not of its format.
    #[error("{file}: malformed header: {detail}")]
    Header { file: PathBuf, detail: String },
    /// A valid header this reader does not read.
    #[error("{file}: unsupported {what}")]
    Unsupported { file: PathBuf, what: String },
    /// Dimensions that no volume can have (or too many voxels).
    #[error("{file}: impossible dimensions {dims:?}: {detail}")]
    Dims { file: PathBuf, dims: Vec<i64>, detail: String },
    /// Fewer samples than the header says.
    #[error("{file}: data ends after {got} bytes, but the header implies {expected}")]
    Truncated { file: PathBuf, got: u64, expected: u64 },
    /// More bytes than the header says.
    #[error("{file}: holds {got} bytes of samples, but the header implies {expected}")]
    SizeMismatch { file: PathBuf, got: u64, expected: u64 },
    /// A NaN or infinite sample (named by its voxel).
    #[error("{file}: sample at voxel ({x}, {y}, {z}) is {value}; volumes must be finite")]
    NonFinite { file: PathBuf, x: usize, y: usize, z: usize, value: f32 },
    /// A path whose format is not recognised.
    #[error("{file}: unknown volume format (use .nrrd, .nhdr, .nii, .nii.gz, .tif, .tiff, .zarr, a folder of DICOM or TIFF slices, or raw with --dims and --dtype)")]
    UnknownFormat { file: PathBuf },
    /// Samples that do not make a volume (the message says why).
    #[error("{0}")]
    Invalid(String),
}

/// Geometry of a grid. Sample `(i,j,k)` sits at index-space position `(i+0.5, j+0.5, k+0.5)`;
/// world position = origin + index position * spacing (DESIGN 2).
#[derive(Clone, Debug, PartialEq)]
pub struct VolumeInfo {
    /// Samples along x, y and z (x fastest in memory).
    pub dims: [usize; 3],
    /// Distance between samples along each axis, in world units.
    pub spacing: [f64; 3],
    /// World position of the first sample.
    pub origin: [f64; 3],
}

impl VolumeInfo {
    /// Checks dims and spacing; returns the number of samples.
    pub fn validate(&self, file: &Path) -> Result<u64, VolumeError> {
        let d = self.dims;
        let dims_err = |detail: &str| VolumeError::Dims {
            file: file.to_path_buf(),
            dims: d.iter().map(|&v| v as i64).collect(),
            detail: detail.to_string(),
        };
        if d.iter().any(|&n| n == 0) {
            return Err(dims_err("every dimension must be at least 1"));
        }
        let n = (d[0] as u64)
            .checked_mul(d[1] as u64)
            .and_then(|v| v.checked_mul(d[2] as u64))
            .ok_or_else(|| dims_err("the sample count overflows"))?;
        if n > MAX_SAMPLES {
            return Err(dims_err("more than 2^40 samples"));
        }
        for (axis, &s) in self.spacing.iter().enumerate() {
            if !(s.is_finite() && s > 0.0) {
                return Err(VolumeError::Header {
                    file: file.to_path_buf(),
                    detail: format!("spacing along axis {axis} is {s}; it must be finite and positive"),
                });
            }
        }
        if self.origin.iter().any(|o| !o.is_finite()) {
            return Err(VolumeError::Header { file: file.to_path_buf(), detail: "origin is not finite".into() });
        }
        Ok(n)
    }

    /// Samples in all.
    pub fn voxel_count(&self) -> usize {
        self.dims[0] * self.dims[1] * self.dims[2]
    }

    /// Samples in one z-slice.
    pub fn slice_len(&self) -> usize {
        self.dims[0] * self.dims[1]
    }

    /// The smallest voxel spacing: the default unit length of transfer-function opacity.
    pub fn min_spacing(&self) -> f64 {
        self.spacing.iter().cloned().fold(f64::INFINITY, f64::min)
    }
}

/// Delivers a volume slab by slab, in increasing z, so that large inputs need not fit in memory.
pub trait SlabReader: Send {
    /// The volume's geometry.
    fn info(&self) -> &VolumeInfo;
    /// The file being read, for error messages.
    fn path(&self) -> &Path;
    /// Number of z-slices not yet delivered.
    fn remaining_slices(&self) -> usize;
    /// Fills `out` (a whole number of slices, x fastest) with the next slices.
    fn read_slices(&mut self, out: &mut [f32]) -> Result<(), VolumeError>;
    /// What a user should know of how the file was read (a spacing the file lacks, a
    /// resampling), once each.
    fn notes(&self) -> Vec<String> {
        Vec::new()
    }
}

/// A whole grid in memory, x fastest, then y, then z.
#[derive(Clone, Debug)]
pub struct Volume {
    /// The geometry.
    pub info: VolumeInfo,
    /// The samples, x fastest, then y, then z.
    pub data: Vec<f32>,
}

impl Volume {
    /// A volume of `data` laid out as `info` says (checked: the count, finite samples).
    pub fn new(info: VolumeInfo, data: Vec<f32>) -> Result<Self, VolumeError> {
        info.validate(Path::new("<memory>"))?;
        if data.len() != info.voxel_count() {
            return Err(VolumeError::Invalid(format!(
                "volume data has {} samples, dims {:?} need {}",
                data.len(),
                info.dims,
                info.voxel_count()
            )));
        }
        if let Some(i) = data.iter().position(|v| !v.is_finite()) {
            let [nx, ny, _] = info.dims;
            return Err(VolumeError::NonFinite {
                file: "<memory>".into(),
                x: i % nx,
                y: (i / nx) % ny,
                z: i / (nx * ny),
                value: data[i],
            });
        }
        Ok(Volume { info, data })
    }

    /// Reads every remaining slab of `reader`.
    pub fn read_all(reader: &mut dyn SlabReader) -> Result<Self, VolumeError> {
        let info = reader.info().clone();
        let mut data = vec![0f32; info.voxel_count()];
        let slab = info.slice_len() * 8;
        for chunk in data.chunks_mut(slab.max(1)) {
            reader.read_slices(chunk)?;
        }
        Ok(Volume { info, data })
    }

    /// The index of sample `(x, y, z)` in `data`.
    #[inline]
    pub fn index(&self, x: usize, y: usize, z: usize) -> usize {
        x + self.info.dims[0] * (y + self.info.dims[1] * z)
    }

    /// Sample `(x, y, z)`.
    #[inline]
    pub fn at(&self, x: usize, y: usize, z: usize) -> f32 {
        self.data[self.index(x, y, z)]
    }

    /// Smallest and largest sample.
    pub fn range(&self) -> (f32, f32) {
        self.data.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| (lo.min(v), hi.max(v)))
    }

    /// Delivers this volume slab by slab (to pack a volume already in memory).
    pub fn slabs(&self) -> VolumeSlabs<'_> {
        VolumeSlabs { volume: self, next: 0 }
    }
}

/// The slices a reader's `read_slices` is asked for by a buffer of `len` samples: refused unless
/// a whole number of slices of `slice` samples, at most the `remaining` ones.
pub(crate) fn whole_slices(len: usize, slice: usize, remaining: usize) -> Result<usize, VolumeError> {
    let slice = slice.max(1);
    if !len.is_multiple_of(slice) || len / slice > remaining {
        return Err(VolumeError::Invalid(format!("asked for {len} samples: not a whole number of the {remaining} slices left")));
    }
    Ok(len / slice)
}

/// The 2x2 mean of a plane of `nx` by `ny` samples (a partial block at an odd edge averages
/// what it has): one step of every 2x2x2 mean pyramid here, with [`mean_of_pair`].
pub fn halve_plane(p: &[f32], nx: usize, ny: usize) -> Vec<f32> {
    let (hx, hy) = (nx.div_ceil(2), ny.div_ceil(2));
    let mut out = vec![0f32; hx * hy];
    for y in 0..hy {
        for x in 0..hx {
            let (mut sum, mut n) = (0f32, 0f32);
            for yy in 2 * y..(2 * y + 2).min(ny) {
                for xx in 2 * x..(2 * x + 2).min(nx) {
                    sum += p[xx + nx * yy];
                    n += 1.0;
                }
            }
            out[x + hx * y] = sum / n;
        }
    }
    out
}

/// The mean of two halved planes: the next coarser slice.
pub fn mean_of_pair(a: &[f32], b: &[f32]) -> Vec<f32> {
    a.iter().zip(b).map(|(a, b)| (a + b) * 0.5).collect()
}

impl Volume {
    /// The 2x2x2 mean of this volume (a lone slice at an odd end is its own mean), at twice the
    /// spacing: the same samples as the next scale of `fvtool convert`'s OME-Zarr output.
    pub fn halved(&self) -> Volume {
        let [nx, ny, nz] = self.info.dims;
        let planes: Vec<Vec<f32>> = self.data.chunks(nx * ny).map(|p| halve_plane(p, nx, ny)).collect();
        let data: Vec<f32> = planes.chunks(2).flat_map(|pair| if pair.len() == 2 { mean_of_pair(&pair[0], &pair[1]) } else { pair[0].clone() }).collect();
        let info = VolumeInfo { dims: [nx.div_ceil(2), ny.div_ceil(2), nz.div_ceil(2)], spacing: self.info.spacing.map(|s| 2.0 * s), origin: self.info.origin };
        Volume { info, data }
    }
}

/// A [`SlabReader`] over a volume in memory.
pub struct VolumeSlabs<'a> {
    volume: &'a Volume,
    next: usize,
}

impl SlabReader for VolumeSlabs<'_> {
    fn info(&self) -> &VolumeInfo {
        &self.volume.info
    }
    fn path(&self) -> &Path {
        Path::new("<memory>")
    }
    fn remaining_slices(&self) -> usize {
        self.volume.info.dims[2] - self.next
    }
    fn read_slices(&mut self, out: &mut [f32]) -> Result<(), VolumeError> {
        let s = self.volume.info.slice_len();
        let n = whole_slices(out.len(), s, self.remaining_slices())?;
        out.copy_from_slice(&self.volume.data[self.next * s..(self.next + n) * s]);
        self.next += n;
        Ok(())
    }
}

/// What opening a volume may need besides its path: raw geometry, or the choices of formats
/// that hold more than one volume.
#[derive(Clone, Debug, Default)]
pub struct OpenOptions {
    /// Read the file as raw samples of this geometry.
    pub raw: Option<RawOptions>,
    /// DICOM: the series (SeriesInstanceUID) of a folder holding several.
    pub series: Option<String>,
    /// DICOM: resample uneven slice gaps instead of refusing them.
    pub allow_uneven: bool,
    /// OME-Zarr: the stored scale (0: full resolution).
    pub scale: usize,
    /// OME-Zarr: the channel of an image with a channel axis.
    pub channel: usize,
    /// OME-Zarr: the time point of an image with a time axis.
    pub time: usize,
    /// Zarr without OME metadata: the array's axes, slowest first (`zyx`, the default for three).
    pub axes: Option<String>,
}

/// The formats a path can hold.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    /// NRRD, attached or detached.
    Nrrd,
    /// NIfTI-1.
    Nifti,
    /// A DICOM series.
    Dicom,
    /// A TIFF stack.
    Tiff,
    /// A Zarr array or an OME-Zarr image.
    Zarr,
}

/// The format of `path`, from its name, and for folders from what they hold.
pub fn detect_format(path: &Path) -> Option<Format> {
    let name = path.file_name().map(|n| n.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
    let trimmed = name.trim_end_matches('/');
    if trimmed.ends_with(".zarr") || ["zarr.json", ".zgroup", ".zarray"].iter().any(|f| path.join(f).is_file()) {
        return Some(Format::Zarr);
    }
    if path.is_dir() {
        let entries: Vec<PathBuf> = std::fs::read_dir(path).ok()?.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_file()).collect();
        if entries.iter().any(|p| self::tiff::is_tiff_name(p)) {
            return Some(Format::Tiff);
        }
        if entries.iter().any(|p| p.extension().is_some_and(|e| e.eq_ignore_ascii_case("dcm")) || dicom_marker(p)) {
            return Some(Format::Dicom);
        }
        return None;
    }
    if name.ends_with(".nrrd") || name.ends_with(".nhdr") {
        Some(Format::Nrrd)
    } else if name.ends_with(".nii") || name.ends_with(".nii.gz") {
        Some(Format::Nifti)
    } else if self::tiff::is_tiff_name(path) {
        Some(Format::Tiff)
    } else if name.ends_with(".dcm") || dicom_marker(path) {
        Some(Format::Dicom)
    } else {
        None
    }
}

#[cfg(feature = "dicom")]
fn dicom_marker(path: &Path) -> bool {
    is_dicom_file(path)
}

#[cfg(not(feature = "dicom"))]
fn dicom_marker(_: &Path) -> bool {
    false
}

/// Opens a volume file by its name: `.nrrd`/`.nhdr` (NRRD), `.nii`/`.nii.gz` (NIfTI-1), or raw
/// when `raw` options are given.
pub fn open_volume(path: &Path, raw: Option<&RawOptions>) -> Result<Box<dyn SlabReader>, VolumeError> {
    open_volume_with(path, &OpenOptions { raw: raw.cloned(), ..Default::default() })
}

/// Opens a volume of any format [`detect_format`] knows (raw when `opts.raw` is given).
pub fn open_volume_with(path: &Path, opts: &OpenOptions) -> Result<Box<dyn SlabReader>, VolumeError> {
    if let Some(raw) = &opts.raw {
        return Ok(Box::new(open_raw(path, raw)?));
    }
    if let Err(e) = std::fs::metadata(path) {
        return Err(VolumeError::Io { file: path.to_path_buf(), source: e });
    }
    match detect_format(path) {
        Some(Format::Nrrd) => Ok(Box::new(open_nrrd(path)?)),
        Some(Format::Nifti) => Ok(Box::new(open_nifti(path)?)),
        Some(Format::Tiff) => Ok(Box::new(open_tiff(path)?)),
        #[cfg(feature = "dicom")]
        Some(Format::Dicom) => Ok(Box::new(open_dicom(path, &DicomOptions { series: opts.series.clone(), allow_uneven: opts.allow_uneven })?)),
        #[cfg(not(feature = "dicom"))]
        Some(Format::Dicom) => Err(without_feature(path, "DICOM")),
        #[cfg(feature = "zarr")]
        Some(Format::Zarr) => Ok(Box::new(open_zarr(path, &ZarrOptions { scale: opts.scale, channel: opts.channel, time: opts.time, axes: opts.axes.clone() })?)),
        #[cfg(not(feature = "zarr"))]
        Some(Format::Zarr) => Err(without_feature(path, "Zarr")),
        None => Err(VolumeError::UnknownFormat { file: path.to_path_buf() }),
    }
}

#[cfg_attr(all(feature = "dicom", feature = "zarr"), allow(dead_code, reason = "only builds without a format use it"))]
fn without_feature(path: &Path, what: &str) -> VolumeError {
    VolumeError::Unsupported { file: path.to_path_buf(), what: format!("{what} (this build was made without the '{}' feature)", what.to_ascii_lowercase()) }
}

/// Opens and reads a whole volume.
pub fn load_volume(path: &Path, raw: Option<&RawOptions>) -> Result<Volume, VolumeError> {
    let mut reader = open_volume(path, raw)?;
    Volume::read_all(reader.as_mut())
}

/// A reader with another spacing than its file's (the user's `--spacing`): the same samples.
pub struct Respaced {
    inner: Box<dyn SlabReader>,
    info: VolumeInfo,
}

impl Respaced {
    /// `inner` with its spacing replaced by `spacing`.
    pub fn new(inner: Box<dyn SlabReader>, spacing: [f64; 3]) -> Self {
        let mut info = inner.info().clone();
        info.spacing = spacing;
        Respaced { inner, info }
    }
}

impl SlabReader for Respaced {
    fn info(&self) -> &VolumeInfo {
        &self.info
    }
    fn path(&self) -> &Path {
        self.inner.path()
    }
    fn remaining_slices(&self) -> usize {
        self.inner.remaining_slices()
    }
    fn read_slices(&mut self, out: &mut [f32]) -> Result<(), VolumeError> {
        self.inner.read_slices(out)
    }
    fn notes(&self) -> Vec<String> {
        // The user gave the spacing: notes on how the file lacked it no longer apply.
        self.inner.notes().into_iter().filter(|n| !n.contains("spacing")).collect()
    }
}
