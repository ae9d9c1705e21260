//! Camera, lighting and render-setting sampling.
//!
//! The camera sits on a sphere around `target_cm` at distance d ~ U(distance_cm), at
//! yaw ψ and pitch ϑ from truncated normals (frontal-ish), looking at the target with
//! world up +y: position = target + d (sin ψ cos ϑ, sin ϑ, cos ψ cos ϑ) (the face looks
//! along +z, so ψ = ϑ = 0 is frontal; ϑ > 0 is above the face). Extrinsics are stated in
//! the OpenCV convention (camera x right, y down, z forward): x_cam = R x_world + t with
//! R's rows (right, down, forward) and t = −R·position, centimetres. Intrinsics are a
//! pinhole with square pixels: f_px = focal_mm / sensor_width_mm · width_px, principal
//! point at the image centre (width/2, height/2) with pixel (0, 0)'s corner at the origin.
//!
//! Lighting: one HDR environment map, rotated about the vertical axis by U(0, 2π) and
//! scaled by an intensity that is log-uniform in `intensity`.

use rand::{Rng, RngExt};
use serde::{Deserialize, Serialize};

use crate::assets::AssetManifest;
use crate::error::{Result, SamplerError};
use crate::truncated::TruncatedNormal;

/// Camera distributions.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraConfig {
    /// Uniform range of the distance to the target, centimetres (default [45, 80]).
    pub distance_cm: [f64; 2],
    /// Yaw about the vertical axis, radians (default σ 0.1, limits ±0.3).
    pub yaw: TruncatedNormal,
    /// Pitch, radians (default σ 0.06, limits ±0.2).
    pub pitch: TruncatedNormal,
    /// Uniform range of the focal length, millimetres (default [35, 85]).
    pub focal_length_mm: [f64; 2],
    /// Sensor width, millimetres (default 36, full frame).
    pub sensor_width_mm: f64,
    /// Look-at point, model coordinates in centimetres (default origin).
    pub target_cm: [f64; 3],
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self {
            distance_cm: [45.0, 80.0],
            yaw: TruncatedNormal {
                mean: 0.0,
                std: 0.1,
                lower: -0.3,
                upper: 0.3,
            },
            pitch: TruncatedNormal {
                mean: 0.0,
                std: 0.06,
                lower: -0.2,
                upper: 0.2,
            },
            focal_length_mm: [35.0, 85.0],
            sensor_width_mm: 36.0,
            target_cm: [0.0; 3],
        }
    }
}

fn check_range(r: [f64; 2], field: &str) -> Result<()> {
    if !(r[0].is_finite() && r[1].is_finite() && r[0] > 0.0 && r[0] <= r[1]) {
        return Err(SamplerError::invalid(
            field,
            format!("[{}, {}] is not a positive range [min, max]", r[0], r[1]),
        ));
    }
    Ok(())
}

impl CameraConfig {
    /// Checks ranges and distributions; errors name `prefix.field`.
    pub fn validate(&self, prefix: &str) -> Result<()> {
        check_range(self.distance_cm, &format!("{prefix}.distance_cm"))?;
        check_range(self.focal_length_mm, &format!("{prefix}.focal_length_mm"))?;
        self.yaw.validate(&format!("{prefix}.yaw"))?;
        self.pitch.validate(&format!("{prefix}.pitch"))?;
        if self.pitch.lower <= -std::f64::consts::FRAC_PI_2
            || self.pitch.upper >= std::f64::consts::FRAC_PI_2
        {
            return Err(SamplerError::invalid(
                format!("{prefix}.pitch"),
                "limits must be inside (−π/2, π/2)",
            ));
        }
        if !(self.sensor_width_mm.is_finite() && self.sensor_width_mm > 0.0) {
            return Err(SamplerError::invalid(
                format!("{prefix}.sensor_width_mm"),
                "must be positive",
            ));
        }
        if self.target_cm.iter().any(|v| !v.is_finite()) {
            return Err(SamplerError::invalid(
                format!("{prefix}.target_cm"),
                "must be finite",
            ));
        }
        Ok(())
    }

    /// One camera for an image of `resolution` [width, height] pixels.
    pub fn sample<R: Rng + ?Sized>(&self, resolution: [u32; 2], rng: &mut R) -> Camera {
        let distance_cm = uniform(self.distance_cm, rng);
        let yaw = self.yaw.sample(rng);
        let pitch = self.pitch.sample(rng);
        let focal_length_mm = uniform(self.focal_length_mm, rng);
        let t = self.target_cm;
        let dir = [
            yaw.sin() * pitch.cos(),
            pitch.sin(),
            yaw.cos() * pitch.cos(),
        ];
        let position_cm = [0, 1, 2].map(|k| t[k] + distance_cm * dir[k]);
        let forward = dir.map(|v| -v);
        let right = normalise(cross(forward, [0.0, 1.0, 0.0]));
        let down = cross(forward, right);
        let rotation = [right, down, forward];
        let translation_cm = [0, 1, 2].map(|r| -dot(rotation[r], position_cm));
        let f_px = focal_length_mm / self.sensor_width_mm * f64::from(resolution[0]);
        Camera {
            focal_length_mm,
            sensor_width_mm: self.sensor_width_mm,
            resolution,
            intrinsics_px: [
                [f_px, 0.0, f64::from(resolution[0]) / 2.0],
                [0.0, f_px, f64::from(resolution[1]) / 2.0],
                [0.0, 0.0, 1.0],
            ],
            distance_cm,
            yaw,
            pitch,
            position_cm,
            target_cm: t,
            world_to_camera_rotation: rotation,
            world_to_camera_translation_cm: translation_cm,
        }
    }
}

fn uniform<R: Rng + ?Sized>(r: [f64; 2], rng: &mut R) -> f64 {
    r[0] + (r[1] - r[0]) * rng.random::<f64>()
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn normalise(a: [f64; 3]) -> [f64; 3] {
    let n = dot(a, a).sqrt();
    a.map(|v| v / n)
}

/// A sampled camera.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Camera {
    /// Focal length, millimetres.
    pub focal_length_mm: f64,
    /// Sensor width, millimetres (the sensor height follows the aspect ratio).
    pub sensor_width_mm: f64,
    /// [width, height], pixels.
    pub resolution: [u32; 2],
    /// K = [[f, 0, cx], [0, f, cy], [0, 0, 1]], pixels.
    pub intrinsics_px: [[f64; 3]; 3],
    /// Distance to the target, centimetres.
    pub distance_cm: f64,
    /// Yaw ψ, radians.
    pub yaw: f64,
    /// Pitch ϑ, radians (+ above).
    pub pitch: f64,
    /// Camera centre, model coordinates, centimetres.
    pub position_cm: [f64; 3],
    /// Look-at point, centimetres.
    pub target_cm: [f64; 3],
    /// R, rows = camera (right, down, forward) in world coordinates (OpenCV convention).
    pub world_to_camera_rotation: [[f64; 3]; 3],
    /// t = −R·position, centimetres.
    pub world_to_camera_translation_cm: [f64; 3],
}

/// Lighting distributions.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LightingConfig {
    /// Range of the environment-map intensity (strength multiplier), sampled
    /// log-uniformly (default [0.5, 2.0]).
    pub intensity: [f64; 2],
}

impl Default for LightingConfig {
    fn default() -> Self {
        Self {
            intensity: [0.5, 2.0],
        }
    }
}

impl LightingConfig {
    /// Checks the intensity range; errors name `prefix.intensity`.
    pub fn validate(&self, prefix: &str) -> Result<()> {
        check_range(self.intensity, &format!("{prefix}.intensity"))
    }

    /// One illumination from `hdri_ids` (indices into `manifest.hdris`).
    pub fn sample<R: Rng + ?Sized>(
        &self,
        manifest: &AssetManifest,
        hdri_indices: &[usize],
        rng: &mut R,
    ) -> Illumination {
        let hdri = &manifest.hdris[hdri_indices[rng.random_range(0..hdri_indices.len())]];
        let rotation_rad = std::f64::consts::TAU * rng.random::<f64>();
        let (lo, hi) = (self.intensity[0].ln(), self.intensity[1].ln());
        let intensity = (lo + (hi - lo) * rng.random::<f64>()).exp();
        Illumination {
            hdri_id: hdri.id.clone(),
            hdri_path: hdri.path.clone(),
            rotation_rad,
            intensity,
        }
    }
}

/// A scene's lighting.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Illumination {
    /// HDRI id from the manifest.
    pub hdri_id: String,
    /// HDRI file path.
    pub hdri_path: String,
    /// Rotation about the vertical axis, radians in [0, 2π).
    pub rotation_rad: f64,
    /// Strength multiplier of the environment.
    pub intensity: f64,
}

/// Where Cycles renders.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RenderDevice {
    /// CPU.
    Cpu,
    /// GPU (CUDA/OptiX) where present.
    Gpu,
}

/// The smallest image side Blender renders, pixels.
pub const MIN_RESOLUTION: u32 = 4;

/// The largest image side Blender renders, pixels (`RenderSettings.resolution_x`'s hard
/// maximum: bpy clamps a larger value silently, so the image would not be the size the
/// annotation's intrinsics are computed for).
pub const MAX_RESOLUTION: u32 = 65_536;

/// The most path-tracing samples per pixel Cycles takes (`CyclesRenderSettings.samples`'
/// hard maximum, clamped silently by bpy above it).
pub const MAX_SAMPLES: u32 = 1 << 24;

/// Render settings copied into every scene.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RenderSettings {
    /// [width, height], pixels (default 512 × 512).
    pub resolution: [u32; 2],
    /// Path-tracing samples per pixel (default 128).
    pub samples: u32,
    /// Device (default CPU).
    pub device: RenderDevice,
    /// Denoise the image (default true).
    pub denoise: bool,
}

impl Default for RenderSettings {
    fn default() -> Self {
        Self {
            resolution: [512, 512],
            samples: 128,
            device: RenderDevice::Cpu,
            denoise: true,
        }
    }
}

impl RenderSettings {
    /// Resolution [`MIN_RESOLUTION`] to [`MAX_RESOLUTION`] pixels a side and samples 1 to
    /// [`MAX_SAMPLES`]; errors name `prefix.field`.
    pub fn validate(&self, prefix: &str) -> Result<()> {
        if self.resolution.iter().any(|&r| r < MIN_RESOLUTION) {
            return Err(SamplerError::invalid(
                format!("{prefix}.resolution"),
                format!(
                    "{:?}: Blender renders at least {MIN_RESOLUTION} × {MIN_RESOLUTION} pixels",
                    self.resolution
                ),
            ));
        }
        if self.resolution.iter().any(|&r| r > MAX_RESOLUTION) {
            return Err(SamplerError::invalid(
                format!("{prefix}.resolution"),
                format!(
                    "{:?}: Blender renders at most {MAX_RESOLUTION} pixels a side",
                    self.resolution
                ),
            ));
        }
        if self.samples > MAX_SAMPLES {
            return Err(SamplerError::invalid(
                format!("{prefix}.samples"),
                format!("{}: Cycles takes at most {MAX_SAMPLES}", self.samples),
            ));
        }
        if self.samples == 0 {
            return Err(SamplerError::invalid(
                format!("{prefix}.samples"),
                "must be at least 1",
            ));
        }
        Ok(())
    }
}
