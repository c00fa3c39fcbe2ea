//! Image files: 8- and 16-bit PNG (the linear value, clamped to [0, 1], as VTK and ParaView
//! write it) and PFM (linear 32-bit floats, for measuring error), both read and written.

use super::write_atomic;
use std::path::{Path, PathBuf};

/// Why an image could not be read or written. Each names the file.
#[derive(Debug, thiserror::Error)]
#[allow(missing_docs, reason = "a variant\'s fields are what its message names")]
pub enum ImageError {
    /// The file could not be read or written.
    #[error("{file}: {source}")]
    Io { file: PathBuf, source: std::io::Error },
    /// The file is not an image this build reads (or the image cannot be encoded).
    #[error("{file}: {detail}")]
    Format { file: PathBuf, detail: String },
}

/// A linear RGB float image.
#[derive(Clone, Debug, PartialEq)]
pub struct RgbImage {
    /// Size in pixels.
    pub width: usize,
    /// See `width`.
    pub height: usize,
    /// 3 floats per pixel, row-major from the top-left.
    pub data: Vec<f32>,
}

/// Bits per channel of a written PNG.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PngDepth {
    /// 8 bits a channel (linear values clamped to [0, 1]).
    Eight,
    /// 16 bits a channel (the same, finer).
    Sixteen,
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> ImageError + '_ {
    move |e| ImageError::Io { file: path.to_path_buf(), source: e }
}

pub(crate) fn encode_png(img: &RgbImage, depth: PngDepth) -> Result<Vec<u8>, String> {
    use image::ImageEncoder;
    let mut out = Vec::new();
    let enc = image::codecs::png::PngEncoder::new(&mut out);
    let (w, h) = (img.width as u32, img.height as u32);
    match depth {
        PngDepth::Eight => {
            let px: Vec<u8> = img.data.iter().map(|&v| (v.clamp(0.0, 1.0) * 255.0).round() as u8).collect();
            enc.write_image(&px, w, h, image::ExtendedColorType::Rgb8).map_err(|e| e.to_string())?;
        }
        PngDepth::Sixteen => {
            // PNG stores 16-bit samples big-endian.
            let px: Vec<u8> =
                img.data.iter().flat_map(|&v| ((v.clamp(0.0, 1.0) * 65535.0).round() as u16).to_be_bytes()).collect();
            enc.write_image(&px, w, h, image::ExtendedColorType::Rgb16).map_err(|e| e.to_string())?;
        }
    }
    Ok(out)
}

/// PFM: "PF\n", "W H\n", a negative scale for little-endian, then rows bottom to top.
pub(crate) fn encode_pfm(img: &RgbImage) -> Vec<u8> {
    let mut out = format!("PF\n{} {}\n-1.0\n", img.width, img.height).into_bytes();
    for row in (0..img.height).rev() {
        for v in &img.data[row * img.width * 3..(row + 1) * img.width * 3] {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

/// Writes a PNG or PFM, chosen by the extension.
pub fn write_image(path: &Path, img: &RgbImage, depth: PngDepth) -> Result<(), ImageError> {
    let ext = path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
    let bytes = match ext.as_str() {
        "png" => encode_png(img, depth).map_err(|detail| ImageError::Format { file: path.to_path_buf(), detail })?,
        "pfm" => encode_pfm(img),
        _ => {
            return Err(ImageError::Format { file: path.to_path_buf(), detail: "unknown image type (use .png or .pfm)".into() })
        }
    };
    write_atomic(path, &bytes).map_err(io_err(path))
}

/// Reads a PNG (8 or 16 bit, any colour type; values mapped to [0, 1]) or a PFM.
pub fn read_image(path: &Path) -> Result<RgbImage, ImageError> {
    let bytes = std::fs::read(path).map_err(io_err(path))?;
    let fmt = |detail: String| ImageError::Format { file: path.to_path_buf(), detail };
    if bytes.starts_with(b"PF\n") || bytes.starts_with(b"Pf\n") {
        return decode_pfm(&bytes).map_err(fmt);
    }
    let img = image::load_from_memory(&bytes).map_err(|e| fmt(e.to_string()))?;
    let rgb = img.to_rgb32f();
    Ok(RgbImage { width: rgb.width() as usize, height: rgb.height() as usize, data: rgb.into_raw() })
}

fn decode_pfm(bytes: &[u8]) -> Result<RgbImage, String> {
    // Three whitespace-separated header tokens after the magic, then one whitespace byte.
    let mut pos = 0;
    let mut tokens = Vec::new();
    while tokens.len() < 4 {
        while pos < bytes.len() && bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        let start = pos;
        while pos < bytes.len() && !bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        if start == pos {
            return Err("PFM header ends early".into());
        }
        tokens.push(String::from_utf8_lossy(&bytes[start..pos]).to_string());
    }
    pos += 1;
    let channels = if tokens[0] == "PF" { 3 } else { 1 };
    let w: usize = tokens[1].parse().map_err(|_| "bad PFM width")?;
    let h: usize = tokens[2].parse().map_err(|_| "bad PFM height")?;
    let scale: f32 = tokens[3].parse().map_err(|_| "bad PFM scale")?;
    let need = w.checked_mul(h).and_then(|n| n.checked_mul(channels * 4)).ok_or("PFM size overflows")?;
    let body = bytes.get(pos..).unwrap_or(&[]);
    if body.len() < need {
        return Err(format!("PFM holds {} bytes of pixels, {}x{} needs {}", body.len(), w, h, need));
    }
    let little = scale < 0.0;
    let mut data = vec![0f32; w * h * 3];
    for row in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let k = ((row * w + x) * channels + c.min(channels - 1)) * 4;
                let b: [u8; 4] = body[k..k + 4].try_into().unwrap();
                let v = if little { f32::from_le_bytes(b) } else { f32::from_be_bytes(b) };
                data[((h - 1 - row) * w + x) * 3 + c] = v;
            }
        }
    }
    Ok(RgbImage { width: w, height: h, data })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pfm_round_trips_exactly() {
        let img = RgbImage { width: 3, height: 2, data: (0..18).map(|i| i as f32 * 0.1 - 0.3).collect() };
        assert_eq!(decode_pfm(&encode_pfm(&img)).unwrap(), img);
    }

    #[test]
    fn truncated_pfm_is_an_error() {
        let img = RgbImage { width: 3, height: 2, data: vec![0.5; 18] };
        let b = encode_pfm(&img);
        assert!(decode_pfm(&b[..b.len() - 1]).unwrap_err().contains("needs"));
    }
}
