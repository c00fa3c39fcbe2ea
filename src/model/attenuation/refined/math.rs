//! The transmittance arithmetic of the sweeps: depths of mean transmittance, and an `exp`
//! and `ln` in `f32` that vectorise, within their stated error.

/// The depth of the mean transmittance of taps at depths `tau` weighted by `w`, with `missing`
/// more weight at depth 0 (taps past the lattice's edge): `-ln(sum w e^-tau + missing)`, in
/// `f64`. A cell's far field is interpolated between the rays around its own in
/// transmittance, not in depth: where the rays differ (one past an occluder's edge, one
/// through it) the depth of the mean depth is darker than the mean of what they let through,
/// by Jensen's inequality, and the image came out dark along edges (measured in BENCHMARKS.md's
/// archive, "The far field in transmittance"). The sweeps' twins use this; the
/// sweeps the same in `f32` (the row kernels `far_row_shifted` and `far_row_fan`).
pub(crate) fn depth_of_mean_transmittance(w: &[f64], tau: &[f64], missing: f64) -> f64 {
    // Around the least depth that has weight, so that no term underflows all at once.
    let m = w.iter().zip(tau).filter(|(&w, _)| w > 0.0).map(|(_, &t)| t).fold(if missing > 0.0 { 0.0 } else { f64::INFINITY }, f64::min);
    if m == f64::INFINITY {
        return 0.0;
    }
    let s: f64 = w.iter().zip(tau).map(|(&w, &t)| w * (m - t).exp()).sum::<f64>() + missing * m.exp();
    m - s.ln()
}

/// `e^x` for `x <= 0` in `f32`, branch-free (so that a loop of it vectorises): within 3e-7
/// relative of the exact value down to `x = -87`, and `e^-87` (1.6e-38, still a normal `f32`)
/// below it (tested against `f64`).
#[inline(always)]
pub(crate) fn exp_nonpositive(x: f32) -> f32 {
    let x = if x > -87.0 { x } else { -87.0 };
    // x = n ln 2 + r, |r| <= ln 2 / 2, n rounded to nearest with the 1.5 * 2^23 trick.
    // The integer n is then in the low bits of the rounded sum (its unit in the last place is
    // 1): read from them, not converted (a conversion with its saturation does not vectorise).
    const MAGIC: f32 = 12_582_912.0;
    let z = x * std::f32::consts::LOG2_E + MAGIC;
    let n = z - MAGIC;
    let ni = z.to_bits() as i32 - MAGIC.to_bits() as i32;
    let r = (x - n * 0.693_145_75) - n * 1.428_606_8e-6;
    let p = 1.0 + r * (1.0 + r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    f32::from_bits(((ni + 127) << 23) as u32) * p
}

/// `ln y` for normal `y > 0` in `f32`, branch-free: within 2e-7 absolute for `y` in `(0, 1]`
/// (tested against `f64`).
#[inline(always)]
pub(crate) fn ln_positive(y: f32) -> f32 {
    let bits = y.to_bits() as i32;
    // y = 2^e * m with m in [sqrt(1/2), sqrt(2)).
    let shifted = bits - 0x3f35_04f3; // the bits of sqrt(1/2)
    let e = shifted >> 23;
    let m = f32::from_bits((bits - (e << 23)) as u32);
    // ln m = 2 atanh(s), s = (m - 1) / (m + 1), |s| <= 0.1716.
    let s = (m - 1.0) / (m + 1.0);
    let s2 = s * s;
    let l = 2.0 * s * (1.0 + s2 * (1.0 / 3.0 + s2 * (1.0 / 5.0 + s2 * (1.0 / 7.0 + s2 * (1.0 / 9.0)))));
    e as f32 * std::f32::consts::LN_2 + l
}

/// The depth `-ln t` of a mean transmittance `t`, floored at 1e-37 (a depth of 85: opaque).
#[inline(always)]
pub(crate) fn depth_of(t: f32) -> f32 {
    0.0 - ln_positive(if t > 1e-37 { t } else { 1e-37 })
}

#[inline(always)]
pub(crate) fn min_f(a: f32, b: f32) -> f32 {
    if a < b {
        a
    } else {
        b
    }
}

#[inline(always)]
pub(crate) fn max_f(a: f32, b: f32) -> f32 {
    if a > b {
        a
    } else {
        b
    }
}
