//! Transfer functions: piecewise-linear colour and opacity over the scalar (DESIGN 2).
//!
//! Opacity is per *unit length* (ParaView/VTK's "scalar opacity unit distance"): `alpha_u` is
//! the opacity of a path of length `unit` (in multiples of the smallest voxel spacing) through
//! constant material, so extinction is `sigma = -ln(1 - alpha_u) / unit_world`. Opacity 1 would
//! make sigma infinite and optical depths `inf - inf`; it is capped at `SIGMA_MAX_PER_UNIT`,
//! a transmittance of e^-30 per unit, which no 8- or 16-bit image can tell from zero.
//!
//! A transfer function may be *relative*: its scalars are fractions of the data's range, and it
//! must be [`TransferFunction::resolve`]d against that range before use (presets for data
//! without physical units, such as 8-bit CT and MRI).

use serde::{Deserialize, Serialize};
use std::path::Path;

/// Largest extinction, in nepers per opacity unit length.
pub(crate) const SIGMA_MAX_PER_UNIT: f64 = 30.0;

/// Why a transfer function could not be had.
#[derive(Debug, thiserror::Error)]
#[allow(missing_docs, reason = "a variant\'s fields are what its message names")]
pub enum TfError {
    /// A preset name this build does not know.
    #[error("unknown transfer-function preset '{0}' (known: {known})", known = PRESETS.join(", "))]
    UnknownPreset(String),
    /// The file could not be read.
    #[error("{file}: {source}")]
    Io { file: String, source: std::io::Error },
    /// The file is not a transfer function.
    #[error("{file}: not a transfer function: {detail}")]
    Parse { file: String, detail: String },
    /// Rows that do not make a transfer function (the message says why).
    #[error("transfer function: {0}")]
    Invalid(String),
}

/// A transfer function as written in JSON (DESIGN 8).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TransferFunction {
    /// Rows `[scalar, r, g, b]`, scalars increasing.
    pub colour: Vec<[f64; 4]>,
    /// Rows `[scalar, alpha per unit length]`, scalars increasing.
    pub opacity: Vec<[f64; 2]>,
    /// The length, in units of the smallest voxel spacing, that opacity refers to.
    #[serde(default = "one")]
    pub unit: f64,
    /// Scalars are fractions of the data range (0 = min, 1 = max) until resolved.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub relative: bool,
}

fn one() -> f64 {
    1.0
}

pub(crate) const PRESETS: &[&str] = &["ct-bone", "ct-skin-bone", "ct8", "mri", "ramp"];

impl TransferFunction {
    /// A named preset. `ct-bone` and `ct-skin-bone` are in Hounsfield units; `ct8` (8-bit CT
    /// such as bonsai and engine), `mri` and `ramp` are relative to the data range.
    pub fn preset(name: &str) -> Result<Self, TfError> {
        let tf = |colour: &[[f64; 4]], opacity: &[[f64; 2]], relative| TransferFunction {
            colour: colour.to_vec(),
            opacity: opacity.to_vec(),
            unit: 1.0,
            relative,
        };
        Ok(match name {
            "ct-bone" => tf(
                &[[-1000.0, 0.3, 0.1, 0.05], [150.0, 0.75, 0.45, 0.3], [400.0, 0.95, 0.85, 0.7], [1200.0, 1.0, 0.98, 0.92]],
                &[[-1000.0, 0.0], [180.0, 0.0], [350.0, 0.25], [800.0, 0.7], [2000.0, 0.9]],
                false,
            ),
            "ct-skin-bone" => tf(
                &[[-1000.0, 0.0, 0.0, 0.0], [-500.0, 0.75, 0.45, 0.35], [0.0, 0.85, 0.6, 0.5], [300.0, 0.95, 0.9, 0.8], [1200.0, 1.0, 1.0, 0.95]],
                &[[-1000.0, 0.0], [-600.0, 0.0], [-450.0, 0.03], [150.0, 0.03], [300.0, 0.2], [800.0, 0.7], [2000.0, 0.9]],
                false,
            ),
            "ct8" => tf(
                &[[0.0, 0.2, 0.1, 0.05], [0.15, 0.45, 0.6, 0.2], [0.35, 0.7, 0.55, 0.3], [0.6, 0.95, 0.85, 0.7], [1.0, 1.0, 1.0, 1.0]],
                &[[0.0, 0.0], [0.12, 0.0], [0.2, 0.08], [0.4, 0.25], [1.0, 0.8]],
                true,
            ),
            "mri" => tf(
                &[[0.0, 0.0, 0.0, 0.0], [0.2, 0.55, 0.35, 0.3], [0.45, 0.85, 0.7, 0.6], [1.0, 1.0, 0.97, 0.92]],
                &[[0.0, 0.0], [0.12, 0.0], [0.25, 0.015], [0.5, 0.05], [1.0, 0.12]],
                true,
            ),
            "ramp" => tf(&[[0.0, 0.0, 0.0, 0.0], [1.0, 1.0, 1.0, 1.0]], &[[0.0, 0.0], [1.0, 0.2]], true),
            _ => return Err(TfError::UnknownPreset(name.to_string())),
        })
    }

    /// A preset name, or a JSON file (ours, or a ParaView colour-map export).
    pub fn from_arg(arg: &str) -> Result<Self, TfError> {
        if PRESETS.contains(&arg) {
            return Self::preset(arg);
        }
        if arg.ends_with(".json") || Path::new(arg).exists() {
            return Self::from_file(Path::new(arg));
        }
        Err(TfError::UnknownPreset(arg.to_string()))
    }

    pub(crate) fn from_file(path: &Path) -> Result<Self, TfError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| TfError::Io { file: file.clone(), source: e })?;
        Self::from_json(&text).map_err(|detail| TfError::Parse { file, detail })
    }

    /// Parses our format, or ParaView's colour-map JSON (a list of objects with `RGBPoints`
    /// `[x, r, g, b, ...]` and optionally `Points` `[x, alpha, midpoint, sharpness, ...]`).
    pub(crate) fn from_json(text: &str) -> Result<Self, String> {
        let value: serde_json::Value = serde_json::from_str(text).map_err(|e| e.to_string())?;
        let tf = if value.get("colour").is_some() {
            serde_json::from_value::<TransferFunction>(value).map_err(|e| e.to_string())?
        } else {
            let obj = match &value {
                serde_json::Value::Array(a) => a.first().ok_or("empty list")?,
                v => v,
            };
            let nums = |key: &str| -> Option<Vec<f64>> {
                obj.get(key)?.as_array()?.iter().map(|v| v.as_f64()).collect()
            };
            let rgb = nums("RGBPoints").ok_or("neither 'colour' (FreeVoxel) nor 'RGBPoints' (ParaView) found")?;
            if rgb.len() < 4 || rgb.len() % 4 != 0 {
                return Err("RGBPoints must hold groups of 4 numbers".into());
            }
            let colour: Vec<[f64; 4]> = rgb.chunks(4).map(|c| [c[0], c[1], c[2], c[3]]).collect();
            let opacity = match nums("Points") {
                Some(p) if p.len() >= 4 && p.len() % 4 == 0 => p.chunks(4).map(|c| [c[0], c[1]]).collect(),
                Some(_) => return Err("Points must hold groups of 4 numbers".into()),
                // A colour map alone: a linear opacity ramp over its range.
                None => vec![[colour[0][0], 0.0], [colour[colour.len() - 1][0], 0.2]],
            };
            TransferFunction { colour, opacity, unit: 1.0, relative: false }
        };
        tf.check()?;
        Ok(tf)
    }

    /// Checks the rows: at least one of each, scalars finite and non-decreasing, colours and
    /// opacities in [0, 1], a positive unit.
    pub fn validate(&self) -> Result<(), TfError> {
        self.check().map_err(TfError::Invalid)
    }

    fn check(&self) -> Result<(), String> {
        if self.colour.is_empty() || self.opacity.is_empty() {
            return Err("colour and opacity need at least one row each".into());
        }
        if !(self.unit.is_finite() && self.unit > 0.0) {
            return Err(format!("unit is {}; it must be positive", self.unit));
        }
        let increasing = |xs: &mut dyn Iterator<Item = f64>| {
            let v: Vec<f64> = xs.collect();
            v.iter().all(|x| x.is_finite()) && v.windows(2).all(|w| w[0] <= w[1])
        };
        if !increasing(&mut self.colour.iter().map(|r| r[0])) || !increasing(&mut self.opacity.iter().map(|r| r[0])) {
            return Err("scalars must be finite and non-decreasing".into());
        }
        for r in &self.colour {
            if r[1..].iter().any(|c| !(c.is_finite() && (0.0..=1.0).contains(c))) {
                return Err(format!("colour row {r:?}: r, g, b must lie in [0, 1]"));
            }
        }
        for r in &self.opacity {
            if !(r[1].is_finite() && (0.0..=1.0).contains(&r[1])) {
                return Err(format!("opacity row {r:?}: alpha must lie in [0, 1]"));
            }
        }
        Ok(())
    }

    /// Maps relative scalars onto the data range `[lo, hi]`; absolute ones are returned as is.
    pub fn resolve(&self, lo: f64, hi: f64) -> TransferFunction {
        if !self.relative {
            return self.clone();
        }
        let span = if hi > lo { hi - lo } else { 1.0 };
        let map = |s: f64| lo + s * span;
        TransferFunction {
            colour: self.colour.iter().map(|r| [map(r[0]), r[1], r[2], r[3]]).collect(),
            opacity: self.opacity.iter().map(|r| [map(r[0]), r[1]]).collect(),
            unit: self.unit,
            relative: false,
        }
    }

    /// Compiles for evaluation in a volume whose smallest spacing is `min_spacing`.
    pub fn compile(&self, min_spacing: f64) -> Result<CompiledTf, TfError> {
        if self.relative {
            return Err(TfError::Invalid("a relative transfer function must be resolved against the data range".into()));
        }
        self.validate()?;
        Ok(CompiledTf { tf: self.clone(), unit_world: self.unit * min_spacing })
    }
}

/// A resolved transfer function ready to evaluate: scalar -> colour and extinction.
#[derive(Clone, Debug)]
pub struct CompiledTf {
    tf: TransferFunction,
    unit_world: f64,
}

#[inline]
fn piecewise<const N: usize>(rows: &[[f64; N]], s: f64, k: usize) -> f64 {
    let first = &rows[0];
    if s <= first[0] {
        return first[k];
    }
    let last = &rows[rows.len() - 1];
    if s >= last[0] {
        return last[k];
    }
    // First row with scalar > s; rows.len() >= 2 here.
    let i = rows.partition_point(|r| r[0] <= s);
    let (a, b) = (&rows[i - 1], &rows[i]);
    let t = if b[0] > a[0] { (s - a[0]) / (b[0] - a[0]) } else { 1.0 };
    a[k] + t * (b[k] - a[k])
}

impl CompiledTf {
    /// The transfer function this was compiled from.
    pub fn source(&self) -> &TransferFunction {
        &self.tf
    }

    /// Colour at scalar `s` (piecewise linear between rows, constant past the ends).
    #[inline]
    pub fn colour(&self, s: f64) -> [f64; 3] {
        // One search of the rows for the three channels (each as `piecewise` computes it).
        let rows = &self.tf.colour;
        let (first, last) = (&rows[0], &rows[rows.len() - 1]);
        if s <= first[0] {
            return [first[1], first[2], first[3]];
        }
        if s >= last[0] {
            return [last[1], last[2], last[3]];
        }
        let i = rows.partition_point(|r| r[0] <= s);
        let (a, b) = (&rows[i - 1], &rows[i]);
        let t = if b[0] > a[0] { (s - a[0]) / (b[0] - a[0]) } else { 1.0 };
        [1, 2, 3].map(|k| a[k] + t * (b[k] - a[k]))
    }

    /// Opacity per unit length at `s`.
    #[inline]
    pub(crate) fn alpha_unit(&self, s: f64) -> f64 {
        piecewise(&self.tf.opacity, s, 1)
    }

    /// Extinction coefficient (per world length) at `s`.
    #[inline]
    pub fn sigma(&self, s: f64) -> f64 {
        self.sigma_of_alpha(self.alpha_unit(s))
    }

    /// `(sigma(s), colour(s))`, the same values, with no logarithm where the opacity is zero.
    #[inline]
    pub(crate) fn sigma_colour(&self, s: f64) -> (f64, [f64; 3]) {
        let a = self.alpha_unit(s);
        let sigma = if a == 0.0 { 0.0 } else { self.sigma_of_alpha(a) };
        (sigma, self.colour(s))
    }

    #[inline]
    fn sigma_of_alpha(&self, a: f64) -> f64 {
        let per_unit = if a >= 1.0 { SIGMA_MAX_PER_UNIT } else { (-(-a).ln_1p()).min(SIGMA_MAX_PER_UNIT) };
        per_unit / self.unit_world
    }

    #[cfg(test)]
    /// Whether every scalar in `[lo, hi]` has zero opacity (for skipping empty space).
    pub(crate) fn is_empty_over(&self, lo: f64, hi: f64) -> bool {
        if self.alpha_unit(lo) > 0.0 || self.alpha_unit(hi) > 0.0 {
            return false;
        }
        !self.tf.opacity.iter().any(|r| r[0] > lo && r[0] < hi && r[1] > 0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sigma_and_colour_together_are_each_alone() {
        let tf = TransferFunction { colour: vec![[0.0, 0.1, 0.2, 0.3], [10.0, 0.9, 0.5, 0.1], [10.0, 0.2, 0.2, 0.2], [30.0, 1.0, 0.0, 0.5]], opacity: vec![[5.0, 0.0], [12.0, 0.6], [20.0, 1.0], [25.0, 0.0]], unit: 1.0, relative: false }
            .compile(0.7)
            .unwrap();
        for i in -50..400 {
            let s = i as f64 * 0.1 + 0.013;
            let (sigma, colour) = tf.sigma_colour(s);
            assert!(sigma == tf.sigma(s) && colour == tf.colour(s), "at {s}");
            // The three channels from one search, as each from its own.
            assert_eq!(colour, [1, 2, 3].map(|k| piecewise(&tf.source().colour, s, k)), "at {s}");
        }
    }

    #[test]
    fn sigma_matches_alpha_per_unit() {
        let tf = TransferFunction { colour: vec![[0.0, 1.0, 1.0, 1.0]], opacity: vec![[0.0, 0.5]], unit: 2.0, relative: false };
        let c = tf.compile(0.5).unwrap(); // unit_world = 1.0
        let sigma = c.sigma(0.0);
        assert!(((1.0 - (-sigma * 1.0).exp()) - 0.5).abs() < 1e-12);
    }

    #[test]
    fn piecewise_linear_and_clamped() {
        let tf = TransferFunction::preset("ramp").unwrap().resolve(0.0, 10.0).compile(1.0).unwrap();
        assert_eq!(tf.colour(-5.0), [0.0; 3]);
        assert!((tf.colour(5.0)[1] - 0.5).abs() < 1e-12);
        assert!((tf.alpha_unit(20.0) - 0.2).abs() < 1e-12);
        assert!(tf.is_empty_over(-3.0, 0.0));
        assert!(!tf.is_empty_over(-3.0, 0.1));
    }

    #[test]
    fn opacity_one_is_finite() {
        let tf = TransferFunction { colour: vec![[0.0, 1.0, 1.0, 1.0]], opacity: vec![[0.0, 1.0]], unit: 1.0, relative: false };
        assert!(tf.compile(1.0).unwrap().sigma(0.0).is_finite());
    }

    #[test]
    fn reads_paraview_colour_maps() {
        let pv = r#"[{"Name":"x","RGBPoints":[0,0,0,0, 100,1,0.5,0.25],"Points":[0,0,0.5,0, 100,0.4,0.5,0]}]"#;
        let tf = TransferFunction::from_json(pv).unwrap();
        assert_eq!(tf.colour[1], [100.0, 1.0, 0.5, 0.25]);
        assert_eq!(tf.opacity[1], [100.0, 0.4]);
    }

    #[test]
    fn rejects_bad_rows() {
        assert!(TransferFunction::from_json(r#"{"colour":[[0,2,0,0]],"opacity":[[0,0]]}"#).is_err());
        assert!(TransferFunction::from_json(r#"{"colour":[[1,0,0,0],[0,0,0,0]],"opacity":[[0,0]]}"#).is_err());
        assert!(matches!(TransferFunction::from_arg("no-such-preset"), Err(TfError::UnknownPreset(_))));
    }
}
