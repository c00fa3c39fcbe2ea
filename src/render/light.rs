//! Directional lights for single-pass lighting (paper 4.3, DESIGN 2):
//! `c_v = colour * (ambient + sum_lights L_colour * A_v(d_light) * shading)`, with two-sided
//! Lambertian shading on the voxel's gradient normal (1 where the gradient vanishes).

use glam::DVec3;

/// A directional light, fixed in the world.
#[derive(Clone, Debug, PartialEq)]
pub struct Light {
    /// Unit world direction from the volume toward the light.
    pub toward: DVec3,
    /// Its colour (intensity per channel).
    pub colour: [f64; 3],
}

impl Light {
    /// A light at azimuth/elevation in the orbit camera's convention: (0, 0) shines from +z
    /// (a headlight for the default view), azimuth turns about +y.
    pub fn from_angles(azimuth_deg: f64, elevation_deg: f64, colour: [f64; 3]) -> Light {
        let (az, el) = (azimuth_deg.to_radians(), elevation_deg.to_radians());
        Light { toward: DVec3::new(az.sin() * el.cos(), el.sin(), az.cos() * el.cos()), colour }
    }

    /// Parses `AZ,EL[,R,G,B]`.
    pub fn parse(s: &str) -> Result<Light, LightError> {
        let bad = |reason: String| LightError { text: s.to_string(), reason };
        let v: Vec<f64> = s.split(',').map(|t| t.trim().parse::<f64>().map_err(|_| bad(format!("'{t}' is not a number")))).collect::<Result<_, _>>()?;
        if v.iter().any(|x| !x.is_finite()) {
            return Err(bad("values must be finite".into()));
        }
        match v.len() {
            2 => Ok(Light::from_angles(v[0], v[1], [1.0; 3])),
            5 if v[2..].iter().all(|&c| c >= 0.0) => Ok(Light::from_angles(v[0], v[1], [v[2], v[3], v[4]])),
            5 => Err(bad("colour must be non-negative".into())),
            _ => Err(bad("expected AZ,EL or AZ,EL,R,G,B".into())),
        }
    }
}

/// A light description that does not parse: the text, and what is wrong with it.
#[derive(Debug, thiserror::Error)]
#[error("light '{text}': {reason}")]
pub struct LightError {
    /// The description as given.
    pub text: String,
    /// What is wrong with it.
    pub reason: String,
}

/// Lights and the ambient term. No lights: colour is pure emission.
#[derive(Clone, Debug, PartialEq)]
pub struct Lighting {
    /// The lights.
    pub lights: Vec<Light>,
    /// The ambient term, added to every lit block's shading.
    pub ambient: f64,
}

impl Default for Lighting {
    fn default() -> Self {
        Lighting { lights: Vec::new(), ambient: 0.25 }
    }
}

impl Lighting {
    pub(crate) fn is_lit(&self) -> bool {
        !self.lights.is_empty()
    }

    /// Two-sided Lambertian factor for unit `normal` (zero vector: no gradient, factor 1).
    #[inline]
    pub fn shading(normal: DVec3, toward_light: DVec3) -> f64 {
        if normal == DVec3::ZERO {
            1.0
        } else {
            normal.dot(toward_light).abs()
        }
    }

    /// Lit colour from the TF colour, the normal, and each light's transmittance.
    #[inline]
    pub(crate) fn shade(&self, colour: [f64; 3], normal: DVec3, transmittance: impl Fn(usize) -> f64) -> [f64; 3] {
        if !self.is_lit() {
            return colour;
        }
        let mut k = [self.ambient; 3];
        for (i, l) in self.lights.iter().enumerate() {
            let t = transmittance(i) * Self::shading(normal, l.toward);
            for c in 0..3 {
                k[c] += l.colour[c] * t;
            }
        }
        [colour[0] * k[0], colour[1] * k[1], colour[2] * k[2]]
    }
}
