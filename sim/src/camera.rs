//! The front camera: CARLA's benchmark mounting and the per-pixel rays it casts.
//!
//! The mounting is fixed relative to the car (field of view 100 degrees horizontally, 2.0 m ahead
//! of the centre, 1.4 m up, pitched 15 degrees down), so every pixel's ray in the car's frame is
//! computed once per camera and only rotated by the car's heading each frame.

use crate::error::SimError;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraConfig {
    pub width: usize,
    pub height: usize,
    /// Horizontal field of view, degrees.
    pub fov_deg: f32,
    /// Mounting point ahead of the car's centre and above the ground, metres.
    pub forward_m: f32,
    pub height_m: f32,
    /// Pitch, degrees, negative looks down.
    pub pitch_deg: f32,
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self::sized(128, 128)
    }
}

impl CameraConfig {
    /// CARLA's benchmark camera at the given resolution.
    pub fn sized(width: usize, height: usize) -> Self {
        CameraConfig {
            width,
            height,
            fov_deg: 100.0,
            forward_m: 2.0,
            height_m: 1.4,
            pitch_deg: -15.0,
        }
    }

    /// Pixel coordinates (column, row; fractional) of a point given relative to the camera in
    /// the car's frame (x forward, y left, z up), if it is in front of the camera.
    pub fn project(&self, p: [f32; 3]) -> Option<(f32, f32)> {
        let tan_half_h = (self.fov_deg.to_radians() / 2.0).tan();
        let tan_half_v = tan_half_h * self.height as f32 / self.width as f32;
        let (sp, cp) = self.pitch_deg.to_radians().sin_cos();
        let fwd = p[0] * cp + p[2] * sp;
        if fwd <= 0.05 {
            return None;
        }
        let right = -p[1];
        let up = -p[0] * sp + p[2] * cp;
        let (w, h) = (self.width as f32, self.height as f32);
        Some((
            w / 2.0 * (1.0 + right / fwd / tan_half_h),
            h / 2.0 * (1.0 - up / fwd / tan_half_v),
        ))
    }

    pub fn validate(&self) -> Result<(), SimError> {
        let ok = |v: usize| (8..=4096).contains(&v);
        if ok(self.width) && ok(self.height) {
            Ok(())
        } else {
            Err(SimError::BadCameraSize {
                width: self.width,
                height: self.height,
            })
        }
    }
}

/// An RGB image, rows top to bottom, 3 bytes a pixel.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Frame {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
}

impl Frame {
    pub fn new(width: usize, height: usize) -> Frame {
        Frame {
            width,
            height,
            rgb: vec![0; width * height * 3],
        }
    }
}

/// Classes of the semantic-segmentation camera.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[repr(u8)]
pub enum SegClass {
    Road = 0,
    LaneMarking = 1,
    Sidewalk = 2,
    Building = 3,
    Vehicle = 4,
    Pedestrian = 5,
    Sky = 6,
    Other = 7,
}

impl SegClass {
    pub const ALL: [SegClass; 8] = [
        SegClass::Road,
        SegClass::LaneMarking,
        SegClass::Sidewalk,
        SegClass::Building,
        SegClass::Vehicle,
        SegClass::Pedestrian,
        SegClass::Sky,
        SegClass::Other,
    ];
    /// A colour per class for looking at segmentation images (CARLA-like palette).
    pub fn palette(self) -> [u8; 3] {
        match self {
            SegClass::Road => [128, 64, 128],
            SegClass::LaneMarking => [157, 234, 50],
            SegClass::Sidewalk => [244, 35, 232],
            SegClass::Building => [70, 70, 70],
            SegClass::Vehicle => [0, 0, 142],
            SegClass::Pedestrian => [220, 20, 60],
            SegClass::Sky => [70, 130, 180],
            SegClass::Other => [107, 142, 35],
        }
    }
}

/// A segmentation image: one `SegClass` id per pixel.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SegFrame {
    pub width: usize,
    pub height: usize,
    pub classes: Vec<u8>,
}

impl SegFrame {
    pub fn new(width: usize, height: usize) -> SegFrame {
        SegFrame {
            width,
            height,
            classes: vec![0; width * height],
        }
    }
    pub fn to_rgb(&self) -> Frame {
        let rgb = self
            .classes
            .iter()
            .flat_map(|&c| SegClass::ALL[c as usize & 7].palette())
            .collect();
        Frame {
            width: self.width,
            height: self.height,
            rgb,
        }
    }
}

/// The part of a pixel's ray that is the same along its image row: the camera has no roll, so
/// a row's rays share their forward and vertical components (car frame: x forward, y left,
/// z up), and so the ray parameter where they meet the ground.
#[derive(Clone, Copy, Debug)]
pub(crate) struct RowRay {
    pub dx: f32,
    pub dz: f32,
    /// Ray parameter where the row's rays meet the ground (infinite if they never do).
    pub t_ground: f32,
}

/// What the renderer reads of a pixel's ray for every pixel (the ray's y component is its
/// column's, [`Rays::cols`]). Kept small: the frame loop streams one per pixel.
#[derive(Clone, Copy, Debug)]
pub(crate) struct PixelRay {
    /// Length of the ray's horizontal part, for turning ray parameters into ground distances.
    pub rho: f32,
    /// Horizontal distance where the ray meets the ground (infinite if never).
    pub ground_dist: f32,
    /// Index of the wall-depth bin holding the ray's horizontal direction.
    pub bin: u16,
}

/// What only the sky's and the wet ground's pixels read: the sine of the ray's elevation, its
/// square root (for the sky gradient), the Fresnel reflectance of a wet ground seen along it
/// and the ray's inverse length. All fixed per pixel, so computed once.
#[derive(Clone, Copy, Debug)]
pub(crate) struct SkyRay {
    pub elevation: f32,
    pub sky_mix: f32,
    pub fresnel: f32,
    pub inv_len: f32,
}

/// The camera's rays, computed once per configuration. Pixel `i` is row `i / width`, column
/// `i % width`; its ray is `(rows[row].dx, cols[col], rows[row].dz)`.
pub(crate) struct Rays {
    pub cfg: CameraConfig,
    pub rows: Vec<RowRay>,
    /// Each column's ray y component.
    pub cols: Vec<f32>,
    pub pixels: Vec<PixelRay>,
    pub sky: Vec<SkyRay>,
    /// Horizontal angle (relative to the car's heading) of each wall-depth bin.
    pub bin_angles: Vec<f32>,
    /// Cosine and sine of each bin's angle.
    pub bin_dirs: Vec<(f32, f32)>,
}

/// Wall-depth bins per image column: the bins are a third of a pixel wide.
const BINS_PER_COLUMN: usize = 3;

impl Rays {
    pub fn new(cfg: &CameraConfig) -> Rays {
        let (w, h) = (cfg.width, cfg.height);
        let tan_half_h = (cfg.fov_deg.to_radians() / 2.0).tan();
        let tan_half_v = tan_half_h * h as f32 / w as f32;
        let pitch = cfg.pitch_deg.to_radians();
        let (sp, cp) = pitch.sin_cos();
        // forward = (cos p, 0, sin p), up = (-sin p, 0, cos p), right = (0, -1, 0)
        let rows: Vec<RowRay> = (0..h)
            .map(|i| {
                let cy = (1.0 - (i as f32 + 0.5) / h as f32 * 2.0) * tan_half_v;
                let (dx, dz) = (cp - sp * cy, sp + cp * cy);
                let t_ground = if dz < -1e-6 {
                    cfg.height_m / -dz
                } else {
                    f32::INFINITY
                };
                RowRay { dx, dz, t_ground }
            })
            .collect();
        let cols: Vec<f32> = (0..w)
            .map(|j| -(((j as f32 + 0.5) / w as f32 * 2.0 - 1.0) * tan_half_h))
            .collect();
        let phis: Vec<f32> = rows
            .iter()
            .flat_map(|r| cols.iter().map(move |&dy| dy.atan2(r.dx)))
            .collect();
        let lo = phis.iter().copied().fold(f32::MAX, f32::min);
        let hi = phis.iter().copied().fold(f32::MIN, f32::max);
        let bins = BINS_PER_COLUMN * w;
        let scale = (bins - 1) as f32 / (hi - lo);
        let (mut pixels, mut sky) = (Vec::with_capacity(w * h), Vec::with_capacity(w * h));
        for (i, r) in rows.iter().enumerate() {
            for (j, &dy) in cols.iter().enumerate() {
                let (dx, dz) = (r.dx, r.dz);
                let rho = (dx * dx + dy * dy).sqrt();
                let inv_len = 1.0 / (rho * rho + dz * dz).sqrt();
                let elevation = dz * inv_len;
                pixels.push(PixelRay {
                    rho,
                    ground_dist: r.t_ground * rho,
                    bin: ((phis[i * w + j] - lo) * scale).round() as u16,
                });
                sky.push(SkyRay {
                    elevation,
                    sky_mix: elevation.max(0.0).sqrt(),
                    fresnel: 0.02 + 0.98 * (1.0 + elevation.min(0.0)).powi(5),
                    inv_len,
                });
            }
        }
        let bin_angles: Vec<f32> = (0..bins).map(|b| lo + b as f32 / scale).collect();
        let bin_dirs = bin_angles.iter().map(|a| (a.cos(), a.sin())).collect();
        Rays {
            cfg: cfg.clone(),
            rows,
            cols,
            pixels,
            sky,
            bin_angles,
            bin_dirs,
        }
    }

    /// The ray of pixel (column `x`, row `y`) in the car's frame.
    pub fn ray(&self, x: usize, y: usize) -> [f32; 3] {
        let r = self.rows[y];
        [r.dx, self.cols[x], r.dz]
    }

    /// Pixel coordinates of a point given relative to the camera in the car's frame, if it is in
    /// front of the camera ([`CameraConfig::project`]).
    pub fn project(&self, p: [f32; 3]) -> Option<(f32, f32)> {
        self.cfg.project(p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn centre_ray_looks_fifteen_degrees_down_and_projects_back() {
        let rays = Rays::new(&CameraConfig::sized(129, 129));
        let [dx, dy, dz] = rays.ray(64, 64);
        let rho = rays.pixels[64 * 129 + 64].rho;
        assert!((dz / rho + 15f32.to_radians().tan()).abs() < 1e-4);
        assert!(dy.abs() < 1e-6);
        let (u, v) = rays.project([dx * 10.0, dy * 10.0, dz * 10.0]).unwrap();
        assert!((u - 64.5).abs() < 1e-3 && (v - 64.5).abs() < 1e-3);
        // The top row looks above the horizon, the bottom row at the ground close ahead.
        assert!(rays.rows[0].dz > 0.0 && rays.rows[128].dz < 0.0);
    }

    #[test]
    fn bad_size_is_rejected() {
        assert!(CameraConfig::sized(4, 128).validate().is_err());
        assert!(CameraConfig::sized(64, 64).validate().is_ok());
    }
}
