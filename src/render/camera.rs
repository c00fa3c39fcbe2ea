//! Cameras in world space: orthographic and perspective, the orbit camera of DESIGN 8 and an
//! explicit eye/look-at. Pixel `(i, j)` has its centre at `(i + 0.5, j + 0.5)`, `j` growing
//! downwards.

use crate::model::volume::VolumeInfo;
use glam::DVec3;

/// How the camera projects.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Projection {
    /// Parallel rays over `half_height` world units from the image centre to its top edge.
    #[allow(missing_docs, reason = "the variant's doc says what its field is")]
    Orthographic { half_height: f64 },
    /// Rays through the eye, over a vertical field of view of `fov_y` radians.
    #[allow(missing_docs, reason = "the variant's doc says what its field is")]
    Perspective { fov_y: f64 },
}

/// A pinhole or orthographic camera in world space, and the image it makes.
#[derive(Clone, Debug, PartialEq)]
pub struct Camera {
    /// The eye (orthographic: the centre of the eye plane).
    pub eye: DVec3,
    /// Unit vectors: viewing direction, image right, image up.
    pub forward: DVec3,
    /// See `forward`.
    pub right: DVec3,
    /// See `forward`.
    pub up: DVec3,
    /// Orthographic or perspective.
    pub projection: Projection,
    /// Image size in pixels.
    pub width: usize,
    /// See `width`.
    pub height: usize,
    /// [`Camera::focal`], computed once (a tangent a projection otherwise): the constructors
    /// set it, so change a camera by making a new one.
    focal: f64,
}

fn focal_of(projection: Projection, height: usize) -> f64 {
    match projection {
        Projection::Perspective { fov_y } => height as f64 * 0.5 / (fov_y * 0.5).tan(),
        Projection::Orthographic { .. } => f64::INFINITY,
    }
}

/// Default perspective field of view (degrees), as VTK's.
pub const DEFAULT_FOV_DEG: f64 = 30.0;

/// World-space centre and bounding-sphere radius of a volume's box.
pub fn bounds(info: &VolumeInfo) -> (DVec3, f64) {
    let o = DVec3::from_array(info.origin);
    let ext = DVec3::new(
        info.dims[0] as f64 * info.spacing[0],
        info.dims[1] as f64 * info.spacing[1],
        info.dims[2] as f64 * info.spacing[2],
    );
    (o + ext * 0.5, ext.length() * 0.5)
}

impl Camera {
    /// The orbit camera: looks at the volume centre; azimuth 0, elevation 0 looks along -z
    /// from the +z side with +y up; azimuth turns about +y. At zoom 1 the bounding sphere just
    /// fits the image height (orthographic) or the field of view (perspective, where zoom
    /// dollies the eye in); the orthographic eye sits where the perspective one would.
    pub fn orbit(
        info: &VolumeInfo,
        azimuth_deg: f64,
        elevation_deg: f64,
        zoom: f64,
        perspective: Option<f64>,
        width: usize,
        height: usize,
    ) -> Camera {
        let (centre, radius) = bounds(info);
        let (az, el) = (azimuth_deg.to_radians(), elevation_deg.to_radians());
        let toward_eye = DVec3::new(az.sin() * el.cos(), el.sin(), az.cos() * el.cos());
        let up = DVec3::new(-az.sin() * el.sin(), el.cos(), -az.cos() * el.sin());
        let fov = perspective.unwrap_or(DEFAULT_FOV_DEG).to_radians();
        let fit = radius / (fov * 0.5).sin();
        let (distance, projection) = match perspective {
            Some(_) => (fit / zoom, Projection::Perspective { fov_y: fov }),
            None => (fit, Projection::Orthographic { half_height: radius / zoom }),
        };
        let forward = -toward_eye;
        Camera { eye: centre + toward_eye * distance, forward, right: forward.cross(up).normalize(), up, projection, width, height, focal: focal_of(projection, height) }
    }

    /// An explicit camera. For orthographic projection, `half_height` is taken from the
    /// volume's bounding sphere and the zoom, as for the orbit camera.
    pub fn look_at(
        eye: DVec3,
        target: DVec3,
        up_hint: DVec3,
        projection: Projection,
        width: usize,
        height: usize,
    ) -> Result<Camera, String> {
        let forward = (target - eye).normalize();
        if !forward.is_finite() {
            return Err("eye and look-at point coincide".into());
        }
        let right = forward.cross(up_hint);
        if right.length() < 1e-9 {
            return Err("the up vector is parallel to the viewing direction".into());
        }
        let right = right.normalize();
        let up = right.cross(forward);
        Ok(Camera { eye, forward, right, up, projection, width, height, focal: focal_of(projection, height) })
    }

    /// Pixels per world unit at depth `z` (distance along `forward`).
    #[inline]
    pub fn scale_at(&self, z: f64) -> f64 {
        match self.projection {
            Projection::Orthographic { half_height } => self.height as f64 * 0.5 / half_height,
            Projection::Perspective { .. } => self.focal() / z,
        }
    }

    /// Focal length in pixels (perspective).
    #[inline]
    pub(crate) fn focal(&self) -> f64 {
        self.focal
    }

    pub(crate) fn is_perspective(&self) -> bool {
        matches!(self.projection, Projection::Perspective { .. })
    }

    /// Projects a world point: continuous pixel coordinates and depth along `forward`.
    #[inline]
    pub fn project(&self, p: DVec3) -> (f64, f64, f64) {
        let rel = p - self.eye;
        let z = rel.dot(self.forward);
        let k = self.scale_at(z);
        (self.width as f64 * 0.5 + rel.dot(self.right) * k, self.height as f64 * 0.5 - rel.dot(self.up) * k, z)
    }

    /// The 2x3 Jacobian of [`Self::project`] (pixel coordinates per world offset) at `p`.
    #[inline]
    pub fn jacobian(&self, p: DVec3) -> [DVec3; 2] {
        self.project_with_jacobian(p).1
    }

    /// [`Self::project`] and [`Self::jacobian`] at `p` together, from one offset, depth and
    /// scale (the same values as each alone).
    #[inline]
    pub(crate) fn project_with_jacobian(&self, p: DVec3) -> ((f64, f64, f64), [DVec3; 2]) {
        let rel = p - self.eye;
        let z = rel.dot(self.forward);
        let k = self.scale_at(z);
        let (x, y) = (rel.dot(self.right), rel.dot(self.up));
        let at = (self.width as f64 * 0.5 + x * k, self.height as f64 * 0.5 - y * k, z);
        let j = match self.projection {
            Projection::Orthographic { .. } => [self.right * k, -self.up * k],
            Projection::Perspective { .. } => [(self.right - self.forward * (x / z)) * k, -(self.up - self.forward * (y / z)) * k],
        };
        (at, j)
    }

    /// The ray through continuous pixel position `(px, py)`: origin and unit direction.
    pub fn ray(&self, px: f64, py: f64) -> (DVec3, DVec3) {
        let dx = px - self.width as f64 * 0.5;
        let dy = self.height as f64 * 0.5 - py;
        match self.projection {
            Projection::Orthographic { half_height } => {
                let p = half_height * 2.0 / self.height as f64;
                (self.eye + self.right * (dx * p) + self.up * (dy * p), self.forward)
            }
            Projection::Perspective { .. } => {
                let f = self.focal();
                (self.eye, (self.forward * f + self.right * dx + self.up * dy).normalize())
            }
        }
    }

    /// Unit direction from world point `p` toward the viewer.
    #[inline]
    pub(crate) fn toward_viewer(&self, p: DVec3) -> DVec3 {
        match self.projection {
            Projection::Orthographic { .. } => -self.forward,
            Projection::Perspective { .. } => (self.eye - p).normalize(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn orbit_zero_looks_down_minus_z_with_y_up() {
        let info = VolumeInfo { dims: [10, 10, 10], spacing: [1.0; 3], origin: [0.0; 3] };
        let c = Camera::orbit(&info, 0.0, 0.0, 1.0, None, 64, 64);
        assert!((c.forward - DVec3::new(0.0, 0.0, -1.0)).length() < 1e-12);
        assert!((c.up - DVec3::Y).length() < 1e-12);
        assert!((c.right - DVec3::X).length() < 1e-12);
        // The bounding sphere just fits the image height.
        let (centre, r) = bounds(&info);
        let (_, py, _) = c.project(centre + DVec3::Y * r);
        assert!(py.abs() < 1e-9);
    }

    #[test]
    fn projection_and_ray_agree() {
        let info = VolumeInfo { dims: [20, 10, 30], spacing: [1.0, 2.0, 0.5], origin: [1.0, 2.0, 3.0] };
        for persp in [None, Some(30.0)] {
            let c = Camera::orbit(&info, 33.0, -21.0, 1.3, persp, 80, 60);
            let (o, d) = c.ray(17.25, 40.5);
            let (px, py, _) = c.project(o + d * 7.0);
            assert!((px - 17.25).abs() < 1e-9 && (py - 40.5).abs() < 1e-9);
        }
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let info = VolumeInfo { dims: [20, 10, 30], spacing: [1.0; 3], origin: [0.0; 3] };
        let c = Camera::orbit(&info, 10.0, 20.0, 1.0, Some(40.0), 100, 100);
        let p = DVec3::new(3.0, 4.0, 5.0);
        let j = c.jacobian(p);
        for (a, e) in [DVec3::X, DVec3::Y, DVec3::Z].into_iter().enumerate() {
            let h = 1e-5;
            let (x1, y1, _) = c.project(p + e * h);
            let (x0, y0, _) = c.project(p - e * h);
            assert!(((x1 - x0) / (2.0 * h) - j[0][a]).abs() < 1e-5);
            assert!(((y1 - y0) / (2.0 * h) - j[1][a]).abs() < 1e-5);
        }
    }
}
