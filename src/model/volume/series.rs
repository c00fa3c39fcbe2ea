//! A series of slices at positions in space, as DICOM gives them: checked (one size,
//! orientation and pixel spacing), ordered by position along the slice normal, and spaced by the
//! gaps between positions (uneven gaps refused naming the slices, or resampled). Independent of
//! the DICOM parser, so that it is fuzzed on its own.

use super::{VolumeError, VolumeInfo};
use std::path::{Path, PathBuf};

/// Relative tolerance on slice gaps: positions are written with a few decimals.
const GAP_TOLERANCE: f64 = 0.01;

/// One slice's header: what ordering and checking the series needs.
#[derive(Clone, Debug)]
#[doc(hidden)]
#[allow(missing_docs, reason = "the header's fields, named as DICOM names them")]
pub struct Slice {
    pub file: PathBuf,
    pub series: String,
    pub description: String,
    pub rows: usize,
    pub cols: usize,
    pub pixel_spacing: [f64; 2],
    pub position: [f64; 3],
    pub orientation: [f64; 6],
}

/// What [`plan_series`] makes of a series.
#[doc(hidden)]
#[derive(Debug)]
pub struct SeriesPlan {
    /// The volume's geometry.
    pub info: VolumeInfo,
    /// The slices in position order.
    pub slices: Vec<Slice>,
    /// Each slice's position along the normal (increasing).
    pub depth: Vec<f64>,
    /// The output slices' positions when resampled.
    pub resample: Option<Vec<f64>>,
    /// What a user should know of the reading.
    pub notes: Vec<String>,
}

/// Checks a series' slices (one size, orientation and pixel spacing), orders them along the slice
/// normal, and finds the spacing between them: even gaps, or with `allow_uneven` the positions
/// of the even slices to resample. Pure, for the fuzz target.
pub fn plan_series(dir: &Path, mut slices: Vec<Slice>, allow_uneven: bool) -> Result<SeriesPlan, VolumeError> {
    if slices.is_empty() {
        return Err(VolumeError::Invalid(format!("{}: a series without slices", dir.display())));
    }
    if let Some(s) = slices.iter().find(|s| s.position.iter().chain(&s.orientation).chain(&s.pixel_spacing).any(|v| !v.is_finite()) || s.pixel_spacing.iter().any(|&v| v <= 0.0)) {
        return Err(VolumeError::Header { file: s.file.clone(), detail: "a position, orientation or pixel spacing that is not a finite (positive) number".into() });
    }
    let first = slices[0].clone();
    let mismatch = |s: &Slice, what: String| VolumeError::Invalid(format!("{}: {what} differs from {}'s in the same series", s.file.display(), first.file.display()));
    for s in &slices[1..] {
        if (s.rows, s.cols) != (first.rows, first.cols) {
            return Err(mismatch(s, format!("slice size {}x{}", s.cols, s.rows)));
        }
        if s.orientation.iter().zip(&first.orientation).any(|(a, b)| (a - b).abs() > 1e-4) {
            return Err(mismatch(s, format!("ImageOrientationPatient {:?}", s.orientation)));
        }
        if s.pixel_spacing.iter().zip(&first.pixel_spacing).any(|(a, b)| (a - b).abs() > 1e-6 * b.abs().max(1.0)) {
            return Err(mismatch(s, format!("PixelSpacing {:?}", s.pixel_spacing)));
        }
    }
    let o = first.orientation;
    let normal = cross([o[0], o[1], o[2]], [o[3], o[4], o[5]]);
    let len = dot(normal, normal).sqrt();
    if len.is_nan() || len <= 0.5 {
        return Err(VolumeError::Header { file: first.file.clone(), detail: format!("ImageOrientationPatient {o:?}: the row and column directions are not orthogonal unit vectors") });
    }
    let normal = normal.map(|v| v / len);
    slices.sort_by(|a, b| dot(a.position, normal).total_cmp(&dot(b.position, normal)).then_with(|| a.file.cmp(&b.file)));
    let depth: Vec<f64> = slices.iter().map(|s| dot(s.position, normal)).collect();
    if depth.iter().any(|d| !d.is_finite()) || depth[depth.len() - 1] - depth[0] > f64::MAX / 2.0 {
        return Err(VolumeError::Header { file: first.file.clone(), detail: "slice positions too far apart to be a volume".into() });
    }
    let gaps: Vec<f64> = depth.windows(2).map(|w| w[1] - w[0]).collect();
    let mut sorted = gaps.clone();
    sorted.sort_by(f64::total_cmp);
    let typical = sorted.get(sorted.len() / 2).copied().unwrap_or(1.0);
    for (i, &g) in gaps.iter().enumerate() {
        if g.abs() <= 1e-6 * typical.abs().max(1e-3) {
            return Err(VolumeError::Invalid(format!(
                "{} and {}: two slices at the same position {:.4} along the slice normal (a duplicated slice)",
                slices[i].file.display(),
                slices[i + 1].file.display(),
                depth[i]
            )));
        }
    }
    let uneven: Vec<usize> = (0..gaps.len()).filter(|&i| (gaps[i] - typical).abs() > GAP_TOLERANCE * typical).collect();
    let mut notes = Vec::new();
    let resample = if uneven.is_empty() {
        None
    } else if allow_uneven {
        let n = ((depth[depth.len() - 1] - depth[0]) / typical).round() + 1.0;
        // Even slices at the typical gap must stay a volume the rest can hold.
        let most = (super::MAX_SAMPLES / (first.rows as u64).saturating_mul(first.cols as u64).max(1)).min(1 << 20) as f64;
        if n.is_nan() || n > most {
            return Err(VolumeError::Invalid(format!("{}: resampling onto gaps of {typical} would make {n} slices", dir.display())));
        }
        let n = n as usize;
        notes.push(format!("{}: {} uneven slice gap(s); resampled linearly onto {n} slices {typical:.4} apart", dir.display(), uneven.len()));
        Some((0..n).map(|k| depth[0] + k as f64 * typical).collect())
    } else {
        let shown: Vec<String> = uneven
            .iter()
            .take(5)
            .map(|&i| {
                let missing = (gaps[i] / typical).round() as i64 - 1;
                let what = if missing >= 1 { format!(" ({missing} slice(s) missing?)") } else { String::new() };
                format!("{} to {}: {:.4}{what}", slices[i].file.file_name().unwrap_or_default().to_string_lossy(), slices[i + 1].file.file_name().unwrap_or_default().to_string_lossy(), gaps[i])
            })
            .collect();
        return Err(VolumeError::Invalid(format!(
            "{}: uneven slice gaps (most are {typical:.4}): {}{}; pass --allow-uneven to resample onto even slices",
            dir.display(),
            shown.join(", "),
            if uneven.len() > 5 { format!(" and {} more", uneven.len() - 5) } else { String::new() }
        )));
    };
    let nz = resample.as_ref().map_or(slices.len(), Vec::len);
    let spacing = [first.pixel_spacing[1], first.pixel_spacing[0], if slices.len() > 1 { typical } else { 1.0 }];
    let info = VolumeInfo { dims: [first.cols, first.rows, nz], spacing, origin: [0.0; 3] };
    info.validate(dir)?;
    Ok(SeriesPlan { info, slices, depth, resample, notes })
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
