//! Image metrics on linear RGB floats: RMSE, PSNR (peak 1), SSIM (Wang et al. 2004, Gaussian
//! window of 11 with sigma 1.5, on luminance) and mean FLIP (NVIDIA's LDR FLIP via `nv-flip`,
//! on the images clamped to [0, 1] and quantised to 8 bits, as they would be displayed).

/// The four metrics of one image against another.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Metrics {
    /// Root-mean-square error over every channel.
    pub rmse: f64,
    /// Peak signal-to-noise ratio in dB (peak 1).
    pub psnr: f64,
    /// Structural similarity on luminance.
    pub ssim: f64,
    /// Mean FLIP error.
    pub flip: f64,
}

/// Two images of different sizes (width and height of each).
#[derive(Debug, thiserror::Error)]
#[error("images differ in size: {0}x{1} and {2}x{3}")]
pub struct SizeMismatch(pub usize, pub usize, pub usize, pub usize);

/// Root-mean-square difference of two equal-length buffers.
pub fn rmse(a: &[f32], b: &[f32]) -> f64 {
    let n = a.len().max(1) as f64;
    (a.iter().zip(b).map(|(&x, &y)| (x as f64 - y as f64).powi(2)).sum::<f64>() / n).sqrt()
}

/// PSNR in dB for a peak of 1; infinite for identical images.
pub fn psnr(a: &[f32], b: &[f32]) -> f64 {
    let e = rmse(a, b);
    if e == 0.0 {
        f64::INFINITY
    } else {
        -20.0 * e.log10()
    }
}

fn luminance(rgb: &[f32]) -> Vec<f64> {
    rgb.chunks_exact(3).map(|p| 0.2126 * p[0] as f64 + 0.7152 * p[1] as f64 + 0.0722 * p[2] as f64).collect()
}

/// Mean SSIM of the luminances.
pub fn ssim(a: &[f32], b: &[f32], width: usize, height: usize) -> f64 {
    let (x, y) = (luminance(a), luminance(b));
    let radius = 5i64;
    let g: Vec<f64> = (-radius..=radius).map(|i| (-(i * i) as f64 / (2.0 * 1.5 * 1.5)).exp()).collect();
    let gs: f64 = g.iter().sum();
    let g: Vec<f64> = g.iter().map(|v| v / gs).collect();
    // Separable Gaussian blur with clamped edges.
    let blur = |img: &[f64]| -> Vec<f64> {
        let mut tmp = vec![0.0; img.len()];
        let mut out = vec![0.0; img.len()];
        for r in 0..height {
            for c in 0..width {
                let mut s = 0.0;
                for (k, w) in g.iter().enumerate() {
                    let cc = (c as i64 + k as i64 - radius).clamp(0, width as i64 - 1) as usize;
                    s += w * img[r * width + cc];
                }
                tmp[r * width + c] = s;
            }
        }
        for r in 0..height {
            for c in 0..width {
                let mut s = 0.0;
                for (k, w) in g.iter().enumerate() {
                    let rr = (r as i64 + k as i64 - radius).clamp(0, height as i64 - 1) as usize;
                    s += w * tmp[rr * width + c];
                }
                out[r * width + c] = s;
            }
        }
        out
    };
    let mx = blur(&x);
    let my = blur(&y);
    let xx: Vec<f64> = x.iter().map(|v| v * v).collect();
    let yy: Vec<f64> = y.iter().map(|v| v * v).collect();
    let xy: Vec<f64> = x.iter().zip(&y).map(|(a, b)| a * b).collect();
    let (sxx, syy, sxy) = (blur(&xx), blur(&yy), blur(&xy));
    let (c1, c2) = (0.01f64.powi(2), 0.03f64.powi(2));
    let mut total = 0.0;
    for i in 0..x.len() {
        let (ux, uy) = (mx[i], my[i]);
        let vx = sxx[i] - ux * ux;
        let vy = syy[i] - uy * uy;
        let cov = sxy[i] - ux * uy;
        total += ((2.0 * ux * uy + c1) * (2.0 * cov + c2)) / ((ux * ux + uy * uy + c1) * (vx + vy + c2));
    }
    total / x.len().max(1) as f64
}

fn to_rgb8(v: &[f32]) -> Vec<u8> {
    v.iter().map(|&x| (x.clamp(0.0, 1.0) * 255.0).round() as u8).collect()
}

/// Mean LDR FLIP error of `test` against `reference`.
pub fn flip(reference: &[f32], test: &[f32], width: usize, height: usize) -> f64 {
    let r = nv_flip::FlipImageRgb8::with_data(width as u32, height as u32, &to_rgb8(reference));
    let t = nv_flip::FlipImageRgb8::with_data(width as u32, height as u32, &to_rgb8(test));
    let map = nv_flip::flip(r, t, nv_flip::DEFAULT_PIXELS_PER_DEGREE);
    let pool = nv_flip::FlipPool::from_image(&map);
    pool.mean() as f64
}

/// All four metrics of `test` against `reference` (both linear RGB, same size).
pub fn compare(reference: &[f32], test: &[f32], width: usize, height: usize) -> Metrics {
    debug_assert_eq!(reference.len(), width * height * 3);
    Metrics {
        rmse: rmse(reference, test),
        psnr: psnr(reference, test),
        ssim: ssim(reference, test, width, height),
        flip: flip(reference, test, width, height),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identical_images_score_perfectly() {
        let img: Vec<f32> = (0..16 * 16 * 3).map(|i| (i % 17) as f32 / 17.0).collect();
        let m = compare(&img, &img, 16, 16);
        assert_eq!(m.rmse, 0.0);
        assert!(m.psnr.is_infinite());
        assert!((m.ssim - 1.0).abs() < 1e-9);
        assert!(m.flip < 1e-6);
    }

    #[test]
    fn worse_images_score_worse() {
        let a: Vec<f32> = (0..32 * 32 * 3).map(|i| ((i / 3) % 32) as f32 / 32.0).collect();
        let small: Vec<f32> = a.iter().map(|v| v + 0.01).collect();
        let big: Vec<f32> = a.iter().map(|v| (v + 0.2).min(1.0)).collect();
        let (ms, mb) = (compare(&a, &small, 32, 32), compare(&a, &big, 32, 32));
        assert!((ms.psnr - 40.0).abs() < 0.01);
        assert!(ms.psnr > mb.psnr && ms.ssim > mb.ssim && ms.flip < mb.flip);
    }
}
