//! Expression libraries: a list of named expressions, each a sparse set of blendshape
//! weights β_j ∈ [0, 1] (names from the model's expression basis Ψ) and optionally joint
//! rotations (e.g. a jaw opening). A scene picks one entry uniformly at random, as the seed
//! samples expressions from a library of captured performances.
//!
//! JSON format: `data_schema/expression_library.schema.json`. [`ExpressionLibrary::validate`]
//! checks the library against the model's expression and joint names; errors name the
//! entry and field, e.g. `entries[12].weights.mouthSmile_X`.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Result, SamplerError, read_json, write_json};

/// Intensities of the single-blendshape entries of [`ExpressionLibrary::default_for`].
pub const DEFAULT_INTENSITIES: [f64; 4] = [0.25, 0.5, 0.75, 1.0];

/// A library of expressions (file format version 1).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExpressionLibrary {
    /// File format version; 1.
    pub version: u32,
    /// The blendshape names the entries may use (a subset of the model's names).
    pub expression_names: Vec<String>,
    /// The expressions; a scene picks one uniformly.
    pub entries: Vec<ExpressionEntry>,
}

/// One expression.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExpressionEntry {
    /// Unique name, e.g. `smile` or `jawOpen@0.50`.
    pub name: String,
    /// Blendshape weights β_j ∈ [0, 1] by name; absent names are 0.
    pub weights: BTreeMap<String, f64>,
    /// Joint rotations this expression implies, Euler [x, y, z] radians by joint name
    /// (e.g. `jaw`); they replace the sampled rotation of that joint.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pose: Option<BTreeMap<String, [f64; 3]>>,
}

/// Named combinations added by [`ExpressionLibrary::default_for`] when the model has all
/// their blendshapes (ARKit/ICT-FaceKit names).
const COMBINATIONS: &[(&str, &[(&str, f64)])] = &[
    ("smile", &[("mouthSmile_L", 0.8), ("mouthSmile_R", 0.8)]),
    (
        "broad_smile",
        &[
            ("mouthSmile_L", 1.0),
            ("mouthSmile_R", 1.0),
            ("cheekSquint_L", 0.5),
            ("cheekSquint_R", 0.5),
            ("jawOpen", 0.2),
        ],
    ),
    ("blink", &[("eyeBlink_L", 1.0), ("eyeBlink_R", 1.0)]),
    (
        "surprise",
        &[
            ("browInnerUp_L", 0.8),
            ("browInnerUp_R", 0.8),
            ("browOuterUp_L", 0.8),
            ("browOuterUp_R", 0.8),
            ("eyeWide_L", 0.7),
            ("eyeWide_R", 0.7),
            ("jawOpen", 0.4),
        ],
    ),
    (
        "frown",
        &[
            ("browDown_L", 0.7),
            ("browDown_R", 0.7),
            ("mouthFrown_L", 0.7),
            ("mouthFrown_R", 0.7),
        ],
    ),
    (
        "squint",
        &[
            ("eyeSquint_L", 0.7),
            ("eyeSquint_R", 0.7),
            ("cheekSquint_L", 0.4),
            ("cheekSquint_R", 0.4),
        ],
    ),
    (
        "disgust",
        &[
            ("noseSneer_L", 0.8),
            ("noseSneer_R", 0.8),
            ("mouthUpperUp_L", 0.5),
            ("mouthUpperUp_R", 0.5),
        ],
    ),
    ("kiss", &[("mouthPucker", 0.9), ("mouthFunnel", 0.3)]),
];

impl ExpressionLibrary {
    /// A default library for a model with `expression_names`: `neutral`, every blendshape
    /// alone at [`DEFAULT_INTENSITIES`] (named `NAME@0.25` …), except the `eyeLook*`
    /// shapes (gaze comes from the eye joints), the named combinations (smile, broad_smile, blink, surprise, frown, squint, disgust, kiss) whose shapes all
    /// exist, and `jaw_drop` (no blendshape, jaw rotated 0.15 rad about x).
    pub fn default_for(expression_names: &[String]) -> Self {
        let mut entries = vec![ExpressionEntry {
            name: "neutral".into(),
            weights: BTreeMap::new(),
            pose: None,
        }];
        for name in expression_names
            .iter()
            .filter(|n| !n.starts_with("eyeLook"))
        {
            for w in DEFAULT_INTENSITIES {
                entries.push(ExpressionEntry {
                    name: format!("{name}@{w:.2}"),
                    weights: BTreeMap::from([(name.clone(), w)]),
                    pose: None,
                });
            }
        }
        let known: BTreeSet<&str> = expression_names.iter().map(String::as_str).collect();
        for (name, weights) in COMBINATIONS {
            if weights.iter().all(|(n, _)| known.contains(n)) {
                entries.push(ExpressionEntry {
                    name: (*name).into(),
                    weights: weights
                        .iter()
                        .map(|(n, w)| ((*n).to_string(), *w))
                        .collect(),
                    pose: None,
                });
            }
        }
        entries.push(ExpressionEntry {
            name: "jaw_drop".into(),
            weights: BTreeMap::new(),
            pose: Some(BTreeMap::from([("jaw".to_string(), [0.15, 0.0, 0.0])])),
        });
        Self {
            version: 1,
            expression_names: expression_names.to_vec(),
            entries,
        }
    }

    /// Reads a library (validate it with [`ExpressionLibrary::validate`] against the model).
    pub fn from_json_file(path: &Path) -> Result<Self> {
        read_json(path)
    }

    /// Writes the library as pretty JSON, atomically (a temporary file beside it, renamed over
    /// it): a failed write leaves any earlier file whole.
    pub fn to_json_file(&self, path: &Path) -> Result<()> {
        write_json(path, self)
    }

    /// Checks the library against the model: version 1, at least one entry, unique entry
    /// names, every `expression_names` entry known to the model, every weight's name in
    /// `expression_names` with a value in [0, 1], every pose joint in `joint_names` with
    /// finite angles.
    pub fn validate(
        &self,
        model_expression_names: &[String],
        joint_names: &[String],
    ) -> Result<()> {
        if self.version != 1 {
            return Err(SamplerError::invalid(
                "version",
                format!("unsupported version {}, expected 1", self.version),
            ));
        }
        let model: BTreeSet<&str> = model_expression_names.iter().map(String::as_str).collect();
        for (i, name) in self.expression_names.iter().enumerate() {
            if !model.contains(name.as_str()) {
                return Err(SamplerError::invalid(
                    format!("expression_names[{i}]"),
                    format!("'{name}' is not an expression of the model"),
                ));
            }
        }
        if self.entries.is_empty() {
            return Err(SamplerError::invalid("entries", "the library is empty"));
        }
        let library: BTreeSet<&str> = self.expression_names.iter().map(String::as_str).collect();
        let mut seen = BTreeSet::new();
        for (i, entry) in self.entries.iter().enumerate() {
            if !seen.insert(entry.name.as_str()) {
                return Err(SamplerError::invalid(
                    format!("entries[{i}].name"),
                    format!("duplicate entry name '{}'", entry.name),
                ));
            }
            for (name, &w) in &entry.weights {
                let field = format!("entries[{i}].weights.{name}");
                if !library.contains(name.as_str()) {
                    return Err(SamplerError::invalid(
                        field,
                        format!(
                            "entry '{}' uses '{name}', which is not in expression_names{}",
                            entry.name,
                            if model.contains(name.as_str()) {
                                ""
                            } else {
                                " nor an expression of the model"
                            }
                        ),
                    ));
                }
                if !(0.0..=1.0).contains(&w) {
                    return Err(SamplerError::invalid(
                        field,
                        format!("entry '{}': weight {w} is not in [0, 1]", entry.name),
                    ));
                }
            }
            for (joint, angles) in entry.pose.iter().flatten() {
                let field = format!("entries[{i}].pose.{joint}");
                if !joint_names.iter().any(|j| j == joint) {
                    return Err(SamplerError::invalid(
                        field,
                        format!(
                            "entry '{}': unknown joint '{joint}' (joints: {})",
                            entry.name,
                            joint_names.join(", ")
                        ),
                    ));
                }
                if angles.iter().any(|a| !a.is_finite()) {
                    return Err(SamplerError::invalid(field, "angles must be finite"));
                }
            }
        }
        Ok(())
    }
}
