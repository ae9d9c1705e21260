//! Head pose, gaze and jaw sampling, and the seed's eyelid correction.
//!
//! Angles are Euler [x, y, z] in radians about the model's axes (x to the subject's left
//! as seen by the camera, y up, z forward out of the face; right-handed), in the model's
//! Euler convention (stated once, in the model crate). Rotating about +x by a positive
//! angle turns the forward axis (0, 0, 1) towards −y: **positive x pitch looks down**.
//!
//! - neck: each angle from N(μ, σ²) truncated to the joint limits (exact inversion, see
//!   [`crate::truncated`]);
//! - gaze: one (pitch, yaw, roll) from truncated normals, shared by both eyes (no
//!   vergence);
//! - jaw: the expression's jaw rotation when it has one, otherwise a small truncated
//!   normal;
//! - eyelid correction (the seed's): with probability `eyelid.probability`, the lids
//!   follow vertical gaze. For gaze pitch p (radians, + down):
//!   p > 0 adds w = min(down_gain·p, max_weight) to each `down_blendshapes` weight (lids
//!   lowered, eyeBlink_L/R by default); p < 0 adds w = min(up_gain·|p|, max_weight) to each
//!   `up_blendshapes` weight (lids raised, eyeWide_L/R by default). Weights are then
//!   clamped to [0, 1]. Defaults: gains 1.5 /rad, max 0.6: looking down 0.3 rad (17°)
//!   lowers the lids by 0.45.

use std::collections::BTreeMap;

use rand::{Rng, RngExt};
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::error::{Result, SamplerError};
use crate::truncated::TruncatedNormal;

/// The model's joints, in the design's order.
pub const JOINT_NAMES: [&str; 4] = ["neck", "jaw", "eye_l", "eye_r"];

/// Per-axis truncated-normal distributions of one joint's Euler angles, radians.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AngleDistribution {
    /// Means [x, y, z], radians; inside the limits.
    pub mean: [f64; 3],
    /// Standard deviations [x, y, z], radians (0: fixed at the mean).
    pub std: [f64; 3],
    /// Lower joint limits [x, y, z], radians.
    pub lower: [f64; 3],
    /// Upper joint limits [x, y, z], radians.
    pub upper: [f64; 3],
}

impl AngleDistribution {
    /// Zero-mean, symmetric limits ±`limit`.
    pub fn symmetric(std: [f64; 3], limit: [f64; 3]) -> Self {
        Self {
            mean: [0.0; 3],
            std,
            lower: limit.map(|l| -l),
            upper: limit,
        }
    }

    fn axis(&self, k: usize) -> TruncatedNormal {
        TruncatedNormal {
            mean: self.mean[k],
            std: self.std[k],
            lower: self.lower[k],
            upper: self.upper[k],
        }
    }

    /// Checks every axis (see [`TruncatedNormal::validate`]); errors name `field[k]`.
    pub fn validate(&self, field: &str) -> Result<()> {
        for k in 0..3 {
            self.axis(k).validate(&format!("{field}[{k}]"))?;
        }
        Ok(())
    }

    /// One draw [x, y, z], radians; three uniforms.
    pub fn sample<R: Rng + ?Sized>(&self, rng: &mut R) -> [f64; 3] {
        [0, 1, 2].map(|k| self.axis(k).sample(rng))
    }
}

/// The eyelid correction (see the module docs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EyelidConfig {
    /// Probability that a scene gets the correction (default 0.5, the seed's).
    pub probability: f64,
    /// Blendshapes that lower the lids when looking down (default eyeBlink_L, eyeBlink_R).
    pub down_blendshapes: Vec<String>,
    /// Blendshapes that raise the lids when looking up (default eyeWide_L, eyeWide_R).
    pub up_blendshapes: Vec<String>,
    /// Weight per radian of downward pitch (default 1.5).
    pub down_gain: f64,
    /// Weight per radian of upward pitch (default 1.5).
    pub up_gain: f64,
    /// Largest weight the correction adds (default 0.6).
    pub max_weight: f64,
}

impl Default for EyelidConfig {
    fn default() -> Self {
        Self {
            probability: 0.5,
            down_blendshapes: vec!["eyeBlink_L".into(), "eyeBlink_R".into()],
            up_blendshapes: vec!["eyeWide_L".into(), "eyeWide_R".into()],
            down_gain: 1.5,
            up_gain: 1.5,
            max_weight: 0.6,
        }
    }
}

impl EyelidConfig {
    /// Weights the correction adds for gaze pitch `pitch` (radians, + down).
    pub fn weights(&self, pitch: f64) -> BTreeMap<String, f64> {
        let (names, w) = if pitch >= 0.0 {
            (
                &self.down_blendshapes,
                (self.down_gain * pitch).min(self.max_weight),
            )
        } else {
            (
                &self.up_blendshapes,
                (self.up_gain * -pitch).min(self.max_weight),
            )
        };
        names.iter().map(|n| (n.clone(), w)).collect()
    }
}

/// Pose distributions.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PoseConfig {
    /// Head (neck joint) rotation. Default σ = [0.15, 0.25, 0.08] rad (pitch, yaw, roll),
    /// limits ±[0.6, 1.0, 0.4] rad.
    pub neck: AngleDistribution,
    /// Gaze (both eye joints). Default σ = [0.15, 0.25, 0] rad, limits ±[0.45, 0.6, 0].
    pub gaze: AngleDistribution,
    /// Jaw when the expression gives none. Default mean [0.02, 0, 0], σ [0.03, 0.01, 0],
    /// limits x ∈ [0, 0.45], y ∈ ±0.1, z = 0.
    pub jaw: AngleDistribution,
    /// Standard deviation of the global translation, centimetres [x, y, z] (default 0).
    pub translation_std_cm: [f64; 3],
    /// The eyelid correction.
    pub eyelid: EyelidConfig,
}

impl Default for PoseConfig {
    fn default() -> Self {
        Self {
            neck: AngleDistribution::symmetric([0.15, 0.25, 0.08], [0.6, 1.0, 0.4]),
            gaze: AngleDistribution::symmetric([0.15, 0.25, 0.0], [0.45, 0.6, 0.0]),
            jaw: AngleDistribution {
                mean: [0.02, 0.0, 0.0],
                std: [0.03, 0.01, 0.0],
                lower: [0.0, -0.1, 0.0],
                upper: [0.45, 0.1, 0.0],
            },
            translation_std_cm: [0.0; 3],
            eyelid: EyelidConfig::default(),
        }
    }
}

impl PoseConfig {
    /// Checks the distributions and that the eyelid blendshapes exist in the model.
    /// Fields are named under `prefix` (e.g. `pose`).
    pub fn validate(&self, prefix: &str, expression_names: &[String]) -> Result<()> {
        self.neck.validate(&format!("{prefix}.neck"))?;
        self.gaze.validate(&format!("{prefix}.gaze"))?;
        self.jaw.validate(&format!("{prefix}.jaw"))?;
        if let Some(k) = self
            .translation_std_cm
            .iter()
            .position(|s| !(s.is_finite() && *s >= 0.0))
        {
            return Err(SamplerError::invalid(
                format!("{prefix}.translation_std_cm[{k}]"),
                "must be finite and non-negative",
            ));
        }
        let e = &self.eyelid;
        if !(0.0..=1.0).contains(&e.probability) {
            return Err(SamplerError::invalid(
                format!("{prefix}.eyelid.probability"),
                format!("{} is not in [0, 1]", e.probability),
            ));
        }
        for (list, field) in [
            (&e.down_blendshapes, "down_blendshapes"),
            (&e.up_blendshapes, "up_blendshapes"),
        ] {
            for (i, name) in list.iter().enumerate() {
                if e.probability > 0.0 && !expression_names.contains(name) {
                    return Err(SamplerError::invalid(
                        format!("{prefix}.eyelid.{field}[{i}]"),
                        format!("'{name}' is not an expression of the model"),
                    ));
                }
            }
        }
        for (v, field) in [
            (e.down_gain, "down_gain"),
            (e.up_gain, "up_gain"),
            (e.max_weight, "max_weight"),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(SamplerError::invalid(
                    format!("{prefix}.eyelid.{field}"),
                    "must be finite and non-negative",
                ));
            }
        }
        Ok(())
    }
}

/// A sampled pose.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pose {
    /// Euler [x, y, z] radians per joint name (all of [`JOINT_NAMES`]).
    pub joints: BTreeMap<String, [f64; 3]>,
    /// Global translation, centimetres [x, y, z].
    pub translation_cm: [f64; 3],
}

/// What the eyelid correction did in a scene.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EyelidCorrection {
    /// Whether the scene drew the correction.
    pub applied: bool,
    /// Gaze pitch it was computed from, radians (+ down).
    pub gaze_pitch: f64,
    /// Blendshape weights it added (before clamping the sum to [0, 1]); empty when not
    /// applied.
    pub added_weights: BTreeMap<String, f64>,
}

/// Samples the pose; `expression_pose` (from the chosen expression entry) replaces the
/// sampled rotation of the joints it names. Consumes a fixed number of random values.
pub fn sample_pose<R: Rng + ?Sized>(
    config: &PoseConfig,
    expression_pose: Option<&BTreeMap<String, [f64; 3]>>,
    rng: &mut R,
) -> (Pose, EyelidCorrection) {
    let neck = config.neck.sample(rng);
    let gaze = config.gaze.sample(rng);
    let jaw = config.jaw.sample(rng);
    let translation_cm = config
        .translation_std_cm
        .map(|s| s * rng.sample::<f64, _>(StandardNormal));
    let apply = rng.random::<f64>() < config.eyelid.probability;
    let mut joints: BTreeMap<String, [f64; 3]> = [
        ("neck", neck),
        ("jaw", jaw),
        ("eye_l", gaze),
        ("eye_r", gaze),
    ]
    .into_iter()
    .map(|(n, a)| (n.to_string(), a))
    .collect();
    for (joint, angles) in expression_pose.into_iter().flatten() {
        joints.insert(joint.clone(), *angles);
    }
    let gaze_pitch = joints["eye_l"][0];
    let added_weights = if apply {
        config.eyelid.weights(gaze_pitch)
    } else {
        BTreeMap::new()
    };
    (
        Pose {
            joints,
            translation_cm,
        },
        EyelidCorrection {
            applied: apply,
            gaze_pitch,
            added_weights,
        },
    )
}
