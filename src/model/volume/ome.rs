//! OME-Zarr's multiscales metadata (0.4 at the top of a group's attributes, 0.5 under `ome`):
//! which array holds a scale, its axes, voxel size and origin. Pure JSON, apart from the Zarr
//! reader that uses it, so that it is fuzzed on its own.

/// The multiscales metadata of an OME-Zarr group's attributes (0.4 at the top, 0.5 under
/// `ome`).
fn multiscales(attrs: &serde_json::Map<String, serde_json::Value>) -> Option<&serde_json::Value> {
    attrs.get("multiscales").or_else(|| attrs.get("ome").and_then(|o| o.get("multiscales")))?.get(0)
}

/// The scale and translation of a list of coordinate transformations, applied in order (a
/// scale after a translation scales it too).
fn transform_of(transforms: Option<&serde_json::Value>, n: usize) -> Result<(Vec<f64>, Vec<f64>), String> {
    let (mut s, mut t) = (vec![1.0; n], vec![0.0; n]);
    for tr in transforms.and_then(|t| t.as_array()).into_iter().flatten() {
        let kind = tr.get("type").and_then(|v| v.as_str()).unwrap_or("");
        if kind != "scale" && kind != "translation" {
            continue;
        }
        let v = tr.get(kind).and_then(|v| v.as_array()).ok_or_else(|| format!("a {kind} transformation without a '{kind}' list (a 'path' to one is not read)"))?;
        if v.len() != n {
            return Err(format!("a {kind} transformation of {} values for {n} axes", v.len()));
        }
        for (i, x) in v.iter().enumerate() {
            let x = x.as_f64().filter(|x| x.is_finite()).ok_or_else(|| format!("a {kind} value that is not a finite number: {x}"))?;
            if kind == "scale" {
                s[i] *= x;
                t[i] *= x;
            } else {
                t[i] += x;
            }
        }
    }
    Ok((s, t))
}

/// What an image's multiscales metadata says of one scale.
#[doc(hidden)]
#[derive(Debug)]
pub struct Multiscale {
    /// The scale's array within the store.
    pub array: String,
    /// Axis names (lower case), slowest first, and their kinds (`space`, `time`, `channel`).
    pub axes: Vec<String>,
    #[allow(missing_docs, reason = "documented with axes")]
    pub kinds: Vec<String>,
    /// Voxel size and origin per axis.
    pub spacing: Vec<f64>,
    #[allow(missing_docs, reason = "documented with spacing")]
    pub origin: Vec<f64>,
}

/// Why metadata cannot be read: it is malformed, or the user's choice is not in it.
#[doc(hidden)]
#[derive(Debug)]
pub enum Refusal {
    /// The metadata is malformed.
    Header(String),
    /// The choice (a scale) is not there.
    Choice(String),
}

/// Reads scale `scale` from a group's attributes (OME-Zarr 0.4 at the top, 0.5 under `ome`).
/// Pure, for the fuzz target.
#[doc(hidden)]
pub fn read_multiscales(attrs: &serde_json::Map<String, serde_json::Value>, scale: usize) -> Result<Multiscale, Refusal> {
    let bad = |s: String| Refusal::Header(s);
    let ms = multiscales(attrs).ok_or_else(|| bad("a Zarr group without OME-Zarr 'multiscales' metadata: give the path of one of its arrays".into()))?;
    let datasets = ms.get("datasets").and_then(|d| d.as_array()).ok_or_else(|| bad("multiscales without 'datasets'".into()))?;
    if datasets.is_empty() {
        return Err(bad("multiscales with no datasets".into()));
    }
    let ds = datasets.get(scale).ok_or_else(|| Refusal::Choice(format!("--scale {scale}: the image stores {} scale(s), 0 to {}", datasets.len(), datasets.len() - 1)))?;
    let dpath = ds.get("path").and_then(|p| p.as_str()).ok_or_else(|| bad(format!("dataset {scale} without a 'path'")))?;
    if dpath.split('/').any(|c| c == "..") {
        return Err(bad(format!("dataset path {dpath:?} leaves the image")));
    }
    let axes_meta = ms.get("axes").and_then(|a| a.as_array()).ok_or_else(|| bad("multiscales without 'axes'".into()))?;
    let mut axes = Vec::new();
    let mut kinds = Vec::new();
    for a in axes_meta {
        // 0.4: objects with a name and a type; 0.3: plain names.
        let name = a.get("name").and_then(|n| n.as_str()).or_else(|| a.as_str()).ok_or_else(|| bad(format!("an axis without a name: {a}")))?;
        axes.push(name.to_ascii_lowercase());
        kinds.push(a.get("type").and_then(|t| t.as_str()).unwrap_or("").to_ascii_lowercase());
    }
    let n = axes.len();
    let (own, own_t) = transform_of(ds.get("coordinateTransformations"), n).map_err(|e| bad(format!("dataset {dpath}: {e}")))?;
    let (top, top_t) = transform_of(ms.get("coordinateTransformations"), n).map_err(|e| bad(format!("multiscales: {e}")))?;
    // The dataset's transformations, then the multiscale's.
    let spacing: Vec<f64> = own.iter().zip(&top).map(|(a, b)| a * b).collect();
    let origin: Vec<f64> = (0..n).map(|i| own_t[i] * top[i] + top_t[i]).collect();
    Ok(Multiscale { array: format!("/{}", dpath.trim_matches('/')), axes, kinds, spacing, origin })
}

