//! TIFF stacks, through the `tiff` crate: one multi-page file (a page per z slice) or a folder
//! of single-page slices in the natural order of their names (2 before 10). Grey images of 8,
//! 16 or 32-bit integers, signed or not, or 32/64-bit floats; strips or tiles; uncompressed,
//! deflate, LZW or PackBits. A palette image is read as its index when its palette is grey (the
//! crate refuses palettes, so such a file is read with its photometric tag seen as grey).
//!
//! Pixel size comes from the resolution tags (inch, centimetre, and tifffile's millimetre and
//! micrometre units; in millimetres); the spacing between slices from ImageJ's `spacing=`,
//! tifffile's JSON `"spacing"` or OME-XML's `PhysicalSizeZ` in the description, else 1 with a
//! note. Slices are decoded one at a time as their slab is asked for.

use super::{whole_slices, SlabReader, VolumeError, VolumeInfo};
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use tiff::decoder::{Decoder, DecodingResult};
use tiff::tags::Tag;

/// A TIFF stack delivered slab by slab.
pub struct TiffStack {
    path: PathBuf,
    info: VolumeInfo,
    /// One file per slice (a folder), or one file of pages.
    files: Vec<PathBuf>,
    /// The open multi-page file, at the page of the next slice.
    pages: Option<Decoder<Patched>>,
    palette: bool,
    next: usize,
    notes: Vec<String>,
}

/// A file reader that shows chosen bytes replaced: a grey palette's photometric tag as
/// BlackIsZero.
struct Patched {
    inner: BufReader<std::fs::File>,
    pos: u64,
    patches: Vec<(u64, u8)>,
}

impl Read for Patched {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        for &(at, b) in &self.patches {
            if at >= self.pos && at < self.pos + n as u64 {
                buf[(at - self.pos) as usize] = b;
            }
        }
        self.pos += n as u64;
        Ok(n)
    }
}

impl Seek for Patched {
    fn seek(&mut self, to: SeekFrom) -> std::io::Result<u64> {
        self.pos = self.inner.seek(to)?;
        Ok(self.pos)
    }
}

/// The natural order of names: digit runs compare as numbers.
fn natural_key(name: &str) -> Vec<(u8, u128, String)> {
    let mut key = Vec::new();
    let mut chars = name.chars().peekable();
    while let Some(&c) = chars.peek() {
        let digit = c.is_ascii_digit();
        let mut run = String::new();
        while let Some(&c) = chars.peek() {
            if c.is_ascii_digit() != digit {
                break;
            }
            run.push(c);
            chars.next();
        }
        key.push(if digit { (0, run.parse().unwrap_or(u128::MAX), run) } else { (1, 0, run.to_lowercase()) });
    }
    key
}

/// Whether a name is a TIFF's.
pub fn is_tiff_name(p: &Path) -> bool {
    p.extension().is_some_and(|e| e.eq_ignore_ascii_case("tif") || e.eq_ignore_ascii_case("tiff"))
}

/// Offsets of every PhotometricInterpretation value of a classic or BigTIFF file's pages.
fn photometric_offsets(file: &Path) -> Result<Vec<u64>, VolumeError> {
    let io = |e| VolumeError::Io { file: file.to_path_buf(), source: e };
    let mut f = BufReader::new(std::fs::File::open(file).map_err(io)?);
    let mut head = [0u8; 16];
    f.read_exact(&mut head[..8]).map_err(io)?;
    let big = head[0] == b'M';
    let u16_at = |b: &[u8]| if big { u16::from_be_bytes([b[0], b[1]]) } else { u16::from_le_bytes([b[0], b[1]]) };
    let u32_at = |b: &[u8]| if big { u32::from_be_bytes(b[..4].try_into().unwrap()) } else { u32::from_le_bytes(b[..4].try_into().unwrap()) };
    let u64_at = |b: &[u8]| if big { u64::from_be_bytes(b[..8].try_into().unwrap()) } else { u64::from_le_bytes(b[..8].try_into().unwrap()) };
    let bigtiff = u16_at(&head[2..4]) == 43;
    let mut ifd = if bigtiff {
        f.read_exact(&mut head[8..16]).map_err(io)?;
        u64_at(&head[8..16])
    } else {
        u32_at(&head[4..8]) as u64
    };
    let mut offsets = Vec::new();
    let mut seen = std::collections::HashSet::new();
    while ifd != 0 && seen.insert(ifd) {
        f.seek(SeekFrom::Start(ifd)).map_err(io)?;
        let (count, entry, value_at) = if bigtiff {
            let mut b = [0u8; 8];
            f.read_exact(&mut b).map_err(io)?;
            (u64_at(&b), 20u64, 12u64)
        } else {
            let mut b = [0u8; 2];
            f.read_exact(&mut b).map_err(io)?;
            (u16_at(&b) as u64, 12u64, 8u64)
        };
        let start = ifd + if bigtiff { 8 } else { 2 };
        let mut e = vec![0u8; entry as usize];
        for i in 0..count.min(4096) {
            f.read_exact(&mut e).map_err(io)?;
            if u16_at(&e[0..2]) == 262 {
                // A SHORT held in the entry: its low byte comes first in little-endian files.
                offsets.push(start + i * entry + value_at + if big { 1 } else { 0 });
            }
        }
        let mut next = [0u8; 8];
        let n = if bigtiff { 8 } else { 4 };
        f.read_exact(&mut next[..n]).map_err(io)?;
        ifd = if bigtiff { u64_at(&next) } else { u32_at(&next) as u64 };
    }
    Ok(offsets)
}

/// A decoder of `file`, palettes seen as grey when `palette`.
fn decoder(file: &Path, palette: bool) -> Result<Decoder<Patched>, VolumeError> {
    let io = |e| VolumeError::Io { file: file.to_path_buf(), source: e };
    let patches = if palette { photometric_offsets(file)?.into_iter().map(|at| (at, 1u8)).collect() } else { Vec::new() };
    let inner = BufReader::with_capacity(1 << 20, std::fs::File::open(file).map_err(io)?);
    Decoder::new(Patched { inner, pos: 0, patches }).map_err(|e| tiff_error(file, None, e)).map(|d| d.with_limits(tiff::decoder::Limits::unlimited()))
}

fn tiff_error(file: &Path, page: Option<usize>, e: tiff::TiffError) -> VolumeError {
    let at = page.map(|p| format!(" (page {p})")).unwrap_or_default();
    match e {
        tiff::TiffError::UnsupportedError(u) => VolumeError::Unsupported { file: file.to_path_buf(), what: format!("TIFF{at}: {u}") },
        e => VolumeError::Header { file: file.to_path_buf(), detail: format!("TIFF{at}: {e}") },
    }
}

/// What the first page says of the stack.
struct FirstPage {
    dims: (u32, u32),
    palette: bool,
    pixel: Option<[f64; 2]>,
    z: Option<f64>,
    pages: usize,
}

/// Reads the first page's geometry and type, checking it is a grey scalar image.
fn first_page(file: &Path, count_pages: bool) -> Result<FirstPage, VolumeError> {
    let mut d = decoder(file, false)?;
    let photometric = d.find_tag_unsigned::<u16>(Tag::PhotometricInterpretation).map_err(|e| tiff_error(file, Some(0), e))?;
    let palette = photometric == Some(3);
    if palette {
        let map = d.get_tag_u16_vec(Tag::ColorMap).map_err(|e| tiff_error(file, Some(0), e))?;
        let n = map.len() / 3;
        if map.len() % 3 != 0 || (0..n).any(|i| map[i] != map[n + i] || map[i] != map[2 * n + i]) {
            return Err(VolumeError::Unsupported { file: file.to_path_buf(), what: "a colour palette image (only grey palettes are read, as their index)".into() });
        }
        d = decoder(file, true)?;
    }
    let dims = d.dimensions().map_err(|e| tiff_error(file, Some(0), e))?;
    match d.colortype().map_err(|e| tiff_error(file, Some(0), e))? {
        tiff::ColorType::Gray(_) => {}
        c => return Err(VolumeError::Unsupported { file: file.to_path_buf(), what: format!("TIFF colour type {c:?} (grey scalar images only)") }),
    }
    // Pixels per unit as (numerator, denominator): the size is unit * m / n, exact for the
    // decimal sizes writers store as n/m.
    let rational = |t: Tag, d: &mut Decoder<Patched>| -> Option<(f64, f64)> {
        match d.find_tag(t).ok().flatten()? {
            tiff::decoder::ifd::Value::Rational(n, m) if n > 0 && m > 0 => Some((n as f64, m as f64)),
            v => v.into_f64().ok().filter(|v| v.is_finite() && *v > 0.0).map(|v| (v, 1.0)),
        }
    };
    let unit_mm = match d.find_tag_unsigned::<u16>(Tag::ResolutionUnit).ok().flatten().unwrap_or(2) {
        2 => Some(25.4),
        3 => Some(10.0),
        4 => Some(1.0),
        5 => Some(1e-3),
        _ => None,
    };
    let description = d.get_tag_ascii_string(Tag::ImageDescription).unwrap_or_default();
    let pixel = match (rational(Tag::XResolution, &mut d), rational(Tag::YResolution, &mut d), unit_mm) {
        (Some(x), Some(y), Some(u)) => Some([u * x.1 / x.0, u * y.1 / y.0]),
        _ => None,
    };
    let z = slice_spacing(&description);
    let mut pages = 1;
    if count_pages {
        while d.more_images() {
            d.next_image().map_err(|e| tiff_error(file, Some(pages), e))?;
            pages += 1;
        }
    }
    Ok(FirstPage { dims, palette, pixel, z, pages })
}

/// The spacing between slices in an image description: ImageJ's `spacing=`, tifffile's JSON
/// `"spacing"`, or OME-XML's `PhysicalSizeZ`.
fn slice_spacing(description: &str) -> Option<f64> {
    let positive = |v: f64| (v.is_finite() && v > 0.0).then_some(v);
    if let Ok(serde_json::Value::Object(m)) = serde_json::from_str::<serde_json::Value>(description) {
        return m.get("spacing").and_then(serde_json::Value::as_f64).and_then(positive);
    }
    for line in description.lines() {
        if let Some(v) = line.trim().strip_prefix("spacing=") {
            return v.trim().parse().ok().and_then(positive);
        }
    }
    let at = description.find("PhysicalSizeZ=\"")? + "PhysicalSizeZ=\"".len();
    description[at..].split('"').next()?.parse().ok().and_then(positive)
}

/// Opens a TIFF stack: a multi-page file, or a folder of single-page slices.
pub fn open_tiff(path: &Path) -> Result<TiffStack, VolumeError> {
    let io = |e| VolumeError::Io { file: path.to_path_buf(), source: e };
    let files: Vec<PathBuf> = if path.is_dir() {
        let mut v: Vec<PathBuf> = std::fs::read_dir(path).map_err(io)?.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_file() && is_tiff_name(p)).collect();
        v.sort_by_cached_key(|p| natural_key(&p.file_name().unwrap_or_default().to_string_lossy()));
        if v.is_empty() {
            return Err(VolumeError::Invalid(format!("{}: no .tif or .tiff files in this folder", path.display())));
        }
        v
    } else {
        vec![path.to_path_buf()]
    };
    let folder = path.is_dir();
    let first = first_page(&files[0], !folder)?;
    if folder && first.pages > 1 {
        return Err(VolumeError::Unsupported { file: files[0].clone(), what: "a multi-page TIFF in a folder of slices".into() });
    }
    let nz = if folder { files.len() } else { first.pages };
    let mut notes = Vec::new();
    let pixel = first.pixel.unwrap_or([1.0; 2]);
    let z = match first.z {
        Some(z) => z,
        None if nz > 1 => {
            notes.push(format!("{}: the files give no spacing between slices; using the pixel width, {} (set it with --spacing X,Y,Z)", path.display(), pixel[0]));
            pixel[0]
        }
        None => pixel[0],
    };
    let info = VolumeInfo { dims: [first.dims.0 as usize, first.dims.1 as usize, nz], spacing: [pixel[0], pixel[1], z], origin: [0.0; 3] };
    info.validate(path)?;
    let pages = if folder { None } else { Some(decoder(&files[0], first.palette)?) };
    Ok(TiffStack { path: path.to_path_buf(), info, files, pages, palette: first.palette, next: 0, notes })
}

/// A page's samples as f32, checked against the stack's size.
fn samples(file: &Path, page: Option<usize>, d: &mut Decoder<Patched>, dims: [usize; 3], out: &mut [f32]) -> Result<(), VolumeError> {
    let (w, h) = d.dimensions().map_err(|e| tiff_error(file, page, e))?;
    if (w as usize, h as usize) != (dims[0], dims[1]) {
        let at = page.map(|p| format!(" page {p}")).unwrap_or_default();
        return Err(VolumeError::Invalid(format!("{}{at}: {w}x{h} pixels, but the stack's slices are {}x{}", file.display(), dims[0], dims[1])));
    }
    if !matches!(d.colortype().map_err(|e| tiff_error(file, page, e))?, tiff::ColorType::Gray(_)) {
        return Err(VolumeError::Unsupported { file: file.to_path_buf(), what: "a page that is not a grey scalar image".into() });
    }
    macro_rules! copy {
        ($v:expr) => {{
            if $v.len() != out.len() {
                return Err(VolumeError::Invalid(format!("{}: a page decodes to {} samples, expected {}", file.display(), $v.len(), out.len())));
            }
            for (o, &x) in out.iter_mut().zip(&$v) {
                *o = x as f32;
            }
        }};
    }
    match d.read_image().map_err(|e| tiff_error(file, page, e))? {
        DecodingResult::U8(v) => copy!(v),
        DecodingResult::U16(v) => copy!(v),
        DecodingResult::U32(v) => copy!(v),
        DecodingResult::I8(v) => copy!(v),
        DecodingResult::I16(v) => copy!(v),
        DecodingResult::I32(v) => copy!(v),
        DecodingResult::F32(v) => copy!(v),
        DecodingResult::F64(v) => copy!(v),
        _ => return Err(VolumeError::Unsupported { file: file.to_path_buf(), what: "TIFF samples of 64-bit integers or 16-bit floats".into() }),
    }
    if let Some(k) = out.iter().position(|x| !x.is_finite()) {
        return Err(VolumeError::NonFinite { file: file.to_path_buf(), x: k % dims[0], y: k / dims[0], z: page.unwrap_or(0), value: out[k] });
    }
    Ok(())
}

impl SlabReader for TiffStack {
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
        let dims = self.info.dims;
        for chunk in out.chunks_mut(s) {
            let k = self.next;
            match &mut self.pages {
                Some(d) => {
                    if k > 0 {
                        d.next_image().map_err(|e| tiff_error(&self.files[0], Some(k), e))?;
                    }
                    samples(&self.files[0], Some(k), d, dims, chunk)?;
                }
                None => {
                    let file = &self.files[k];
                    let mut d = decoder(file, self.palette)?;
                    if self.palette && d.find_tag_unsigned::<u16>(Tag::PhotometricInterpretation).ok().flatten() != Some(1) {
                        return Err(VolumeError::Invalid(format!("{}: not a palette image like the stack's first", file.display())));
                    }
                    samples(file, None, &mut d, dims, chunk).map_err(|e| match e {
                        VolumeError::NonFinite { file, x, y, value, .. } => VolumeError::NonFinite { file, x, y, z: k, value },
                        e => e,
                    })?;
                }
            }
            self.next += 1;
        }
        Ok(())
    }
}

impl std::fmt::Debug for TiffStack {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TiffStack").field("path", &self.path).field("info", &self.info).finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_sort_naturally() {
        let mut v = ["s10.tif", "s2.tif", "s1.tif", "S3.tif"];
        v.sort_by_cached_key(|n| natural_key(n));
        assert_eq!(v, ["s1.tif", "s2.tif", "S3.tif", "s10.tif"]);
    }

    #[test]
    fn slice_spacing_from_each_kind_of_description() {
        assert_eq!(slice_spacing("ImageJ=1.53\nimages=10\nspacing=1.5\nunit=mm\n"), Some(1.5));
        assert_eq!(slice_spacing(r#"{"shape": [3, 4, 4], "spacing": 2.0}"#), Some(2.0));
        assert_eq!(slice_spacing(r#"<OME><Image><Pixels PhysicalSizeX="0.5" PhysicalSizeZ="0.25"/></Image></OME>"#), Some(0.25));
        assert_eq!(slice_spacing(r#"{"shape": [512, 512]}"#), None);
        assert_eq!(slice_spacing("spacing=-1"), None);
    }
}
