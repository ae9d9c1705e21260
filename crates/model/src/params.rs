//! Pose parameters as users write them (`facefit pose --params P.json`): identity
//! coefficients, expression weights by name, per-joint Euler angles (radians) and a global
//! translation (cm). Absent fields are zero. Schema: `data_schema/pose_params.schema.json`.

use crate::FaceModel;
use crate::skeleton::{JOINT_NAMES, N_JOINTS};
use std::collections::BTreeMap;

/// Parameters of one posed mesh, as stored in JSON.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseParams {
    /// `α`: identity coefficients, at most `K`; missing trailing ones are 0.
    #[serde(default)]
    pub identity: Vec<f64>,
    /// `β`: expression weights by name (nominally in [0, 1]).
    #[serde(default)]
    pub expression: BTreeMap<String, f64>,
    /// `γ`: Euler angles per joint name (`neck`, `jaw`, `eye_l`, `eye_r`), radians.
    #[serde(default)]
    pub pose: BTreeMap<String, [f64; 3]>,
    /// `τ`: global translation (cm).
    #[serde(default)]
    pub translation: [f64; 3],
}

/// Parameters resolved against a model: dense arrays in model order (f64).
#[derive(Clone, Debug, PartialEq)]
pub struct ResolvedParams {
    /// `[K]`.
    pub identity: Vec<f64>,
    /// `[E]`.
    pub expression: Vec<f64>,
    /// `[J][3]`, radians.
    pub pose: [[f64; 3]; N_JOINTS],
    /// cm.
    pub translation: [f64; 3],
}

impl PoseParams {
    /// Resolves names against `model`; the error names the offending field.
    pub fn to_theta(&self, model: &FaceModel) -> Result<ResolvedParams, String> {
        let k = model.n_identity();
        if self.identity.len() > k {
            return Err(format!(
                "identity: {} coefficients, the model has K = {k}",
                self.identity.len()
            ));
        }
        let mut identity = self.identity.clone();
        identity.resize(k, 0.0);
        let mut expression = vec![0.0; model.n_expressions()];
        for (name, &w) in &self.expression {
            let i = model
                .expression_index(name)
                .ok_or_else(|| format!("expression.{name}: no such expression in the model"))?;
            expression[i] = w;
        }
        let mut pose = [[0.0; 3]; N_JOINTS];
        for (name, &angles) in &self.pose {
            let j = JOINT_NAMES.iter().position(|n| n == name).ok_or_else(|| {
                format!("pose.{name}: unknown joint (expected one of {JOINT_NAMES:?})")
            })?;
            pose[j] = angles;
        }
        let all = identity
            .iter()
            .chain(&expression)
            .chain(pose.iter().flatten())
            .chain(&self.translation);
        if all.clone().any(|x| !x.is_finite()) {
            return Err("a parameter is NaN or infinite".into());
        }
        Ok(ResolvedParams {
            identity,
            expression,
            pose,
            translation: self.translation,
        })
    }
}
