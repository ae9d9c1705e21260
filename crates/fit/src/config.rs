//! The training recipe (`fit/default.toml`): every loss weight, the Adam settings per
//! parameter group, the learning-rate schedule and the stopping rule. Unknown keys are
//! rejected (`deny_unknown_fields`) and negative weights are rejected naming the key.

use crate::FitError;
use crate::adam::AdamConfig;
use std::path::Path;

/// Weights of the loss terms (see [`crate::problem`] for each term's formula).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Weights {
    /// Vertex data term, mean squared distance in mm².
    pub vertex: f64,
    /// Normal data term, mean squared difference of unit vertex normals.
    pub normal: f64,
    /// Quartic barrier keeping expression weights `β` in `[0, 1]`.
    pub expression_barrier: f64,
    /// Quartic barrier keeping joint angles inside their limits (radians⁴).
    pub pose_barrier: f64,
    /// Least squares on the identity coefficients `α` (mean of `α²`).
    pub identity_l2: f64,
    /// Least squares on the basis `Φ` (mean of `φ²`, mm²).
    pub basis_l2: f64,
    /// Laplacian smoothness `‖L φ_k‖²` (mean, mm²).
    pub smoothness: f64,
    /// Edge lengths of the identity meshes against the template's (squared lengths, mm⁴).
    pub edge_length: f64,
    /// Curvature: Laplacian of the identity meshes against the template's (mm²).
    pub curvature: f64,
    /// Degenerate faces: squared shortfall of a fan triangle's doubled area below a
    /// fraction of the template's.
    pub degenerate: f64,
}

/// Learning rate per parameter group (model units per step: cm, radians, unit weights).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LearningRates {
    /// Identity basis `Φ` (cm).
    pub basis: f64,
    /// Identity coefficients `α`.
    pub identity: f64,
    /// Expression weights `β`.
    pub expression: f64,
    /// Joint angles `γ` (radians).
    pub pose: f64,
    /// Translation `τ` (cm).
    pub translation: f64,
}

/// Learning-rate schedule over the iterations.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Schedule {
    /// `lr · (f + (1 − f)·½(1 + cos(π t / T)))`, `f = final_fraction`.
    Cosine,
    /// The base rate throughout.
    Constant,
}

/// Initialisation strategy (see [`crate::init`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Init {
    /// Register with the base model's identity basis, then PCA.
    Base,
    /// Rigid alignment and PCA only.
    Pca,
}

/// Arithmetic of the dense products `Φα`, `Ψβ` and their gradients.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Products {
    /// Everything in `f64`.
    #[default]
    F64,
    /// The dense products (forward and backward) in `f32`, everything else in `f64`:
    /// about 1e-7 relative error per product, a faster step.
    F32,
}

/// The whole training recipe.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Loss weights.
    pub weights: Weights,
    /// Adam moments and epsilon.
    pub adam: AdamConfig,
    /// Base learning rates per group.
    pub learning_rates: LearningRates,
    /// Schedule shape.
    pub schedule: Schedule,
    /// Learning rate at the last iteration as a fraction of the base rate.
    pub final_fraction: f64,
    /// Maximum number of Adam iterations.
    pub max_iters: usize,
    /// Stop when the relative decrease of the loss over `patience` iterations is below this.
    pub tolerance: f64,
    /// Iterations over which the relative decrease is measured.
    pub patience: usize,
    /// Alternating rounds of the initialisation (pose by Kabsch, then PCA and expression
    /// least squares), in [`INIT_ROUNDS`].
    pub init_rounds: usize,
    /// How Φ and θ start: `base` (register with the base model's identity basis, then PCA
    /// of the un-posed residuals) or `pca` (rigid alignment and PCA alone).
    pub init: Init,
    /// Umbrella-smoothing steps applied to the un-posed residuals before PCA (denoising),
    /// in [`INIT_SMOOTHING`].
    pub init_smoothing: usize,
    /// Name of the region whose faces carry the normal and mesh-quality terms.
    pub surface_region: String,
    /// Checkpoint the state at every multiple of this many iterations past a call's first,
    /// once its step has succeeded (0 = only at the end or on a signal).
    pub checkpoint_every: usize,
    /// Arithmetic of the dense products: `f64`, or `f32` for a faster step.
    pub products: Products,
    /// cm, `≥ 0`: in the loss's `f64` expression product, the expressions whose
    /// entries of `Ψ` in a block of 256 rows are all at most this are left out there
    /// ([`crate::Problem::set_expression_floor`]); 0 is exact.
    pub expression_floor: f64,
}

/// The allowed `init_rounds` (each a pose alignment and a least-squares solve over every
/// scan; 0 would silently run one).
pub const INIT_ROUNDS: std::ops::RangeInclusive<usize> = 1..=100;

/// The allowed `init_smoothing` (umbrella steps on the un-posed residuals).
pub const INIT_SMOOTHING: std::ops::RangeInclusive<usize> = 0..=1000;

/// For an unknown key that the built-in recipe holds in another place (a top-level key
/// written below a `[table]` header belongs to that table in TOML), where it belongs.
fn misplaced_key_hint(message: &str) -> Option<String> {
    let key = message.strip_prefix("unknown field `")?.split('`').next()?;
    let recipe: toml::Table = toml::from_str(include_str!("../../../fit/default.toml")).ok()?;
    if recipe.get(key).is_some_and(|v| !v.is_table()) {
        return Some(format!(
            "`{key}` is a top-level key: a key below a [table] header belongs to that \
             table, so put it above the first header"
        ));
    }
    let table = recipe
        .iter()
        .find(|(_, v)| v.as_table().is_some_and(|t| t.contains_key(key)))?
        .0;
    Some(format!("`{key}` belongs in the [{table}] table"))
}

impl TrainConfig {
    /// The recipe in `fit/default.toml`, compiled in.
    pub fn default_recipe() -> Self {
        Self::parse(
            include_str!("../../../fit/default.toml"),
            Path::new("fit/default.toml"),
        )
        .expect("fit/default.toml is valid")
    }

    /// Reads and validates a TOML recipe; errors name the file and key.
    pub fn load(path: &Path) -> Result<Self, FitError> {
        let text = std::fs::read_to_string(path).map_err(|e| FitError::Config {
            path: path.into(),
            message: e.to_string(),
        })?;
        Self::parse(&text, path)
    }

    /// Parses and validates TOML text; `path` names it in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self, FitError> {
        let cfg: TrainConfig = toml::from_str(text).map_err(|e| {
            let mut message = e.to_string().trim().replace('\n', " ");
            if let Some(hint) = misplaced_key_hint(e.message()) {
                message.push_str("; ");
                message.push_str(&hint);
            }
            FitError::Config {
                path: path.into(),
                message,
            }
        })?;
        cfg.validate().map_err(|message| FitError::Config {
            path: path.into(),
            message,
        })?;
        Ok(cfg)
    }

    /// Rejects negative or non-finite weights and rates, naming the key.
    pub fn validate(&self) -> Result<(), String> {
        let w = &self.weights;
        let lr = &self.learning_rates;
        let keys = [
            ("weights.vertex", w.vertex),
            ("weights.normal", w.normal),
            ("weights.expression_barrier", w.expression_barrier),
            ("weights.pose_barrier", w.pose_barrier),
            ("weights.identity_l2", w.identity_l2),
            ("weights.basis_l2", w.basis_l2),
            ("weights.smoothness", w.smoothness),
            ("weights.edge_length", w.edge_length),
            ("weights.curvature", w.curvature),
            ("weights.degenerate", w.degenerate),
            ("learning_rates.basis", lr.basis),
            ("learning_rates.identity", lr.identity),
            ("learning_rates.expression", lr.expression),
            ("learning_rates.pose", lr.pose),
            ("learning_rates.translation", lr.translation),
            ("tolerance", self.tolerance),
            ("adam.eps", self.adam.eps),
            ("expression_floor", self.expression_floor),
        ];
        for (k, v) in keys {
            if !v.is_finite() || v < 0.0 {
                return Err(format!("{k} = {v}: must be a finite number ≥ 0"));
            }
        }
        for (k, v) in [
            ("adam.beta1", self.adam.beta1),
            ("adam.beta2", self.adam.beta2),
        ] {
            if !(0.0..1.0).contains(&v) {
                return Err(format!("{k} = {v}: must lie in [0, 1)"));
            }
        }
        // The rate at the end as a fraction of the base rate: above 1 the schedule would
        // raise the rate, not lower it.
        if !(0.0..=1.0).contains(&self.final_fraction) {
            return Err(format!(
                "final_fraction = {}: must lie in [0, 1] (the last iteration's rate as a \
                 fraction of the base rate)",
                self.final_fraction
            ));
        }
        // The initialisation shows no progress and each round or step passes over every
        // scan: a mistyped count would run for hours with nothing said. Its rounds settle
        // within a few (4 in the recipe), and more smoothing only blurs the residuals.
        for (k, v, range) in [
            ("init_rounds", self.init_rounds, INIT_ROUNDS),
            ("init_smoothing", self.init_smoothing, INIT_SMOOTHING),
        ] {
            if !range.contains(&v) {
                return Err(format!(
                    "{k} = {v}: must lie in [{}, {}]",
                    range.start(),
                    range.end()
                ));
            }
        }
        Ok(())
    }

    /// The keys whose values differ between `self` and `other`, dotted
    /// (`weights.normal`, `max_iters`), sorted.
    pub fn differences(&self, other: &TrainConfig) -> Vec<String> {
        fn walk(a: &serde_json::Value, b: &serde_json::Value, at: &str, out: &mut Vec<String>) {
            match (a, b) {
                (serde_json::Value::Object(x), serde_json::Value::Object(y)) => {
                    for (k, v) in x {
                        let key = if at.is_empty() {
                            k.clone()
                        } else {
                            format!("{at}.{k}")
                        };
                        match y.get(k) {
                            Some(w) => walk(v, w, &key, out),
                            None => out.push(key),
                        }
                    }
                }
                _ if a != b => out.push(at.to_string()),
                _ => {}
            }
        }
        let json = |c: &TrainConfig| serde_json::to_value(c).expect("a recipe serialises");
        let mut out = Vec::new();
        walk(&json(self), &json(other), "", &mut out);
        out
    }

    /// The schedule's factor at iteration `t` of `max_iters`.
    pub fn lr_factor(&self, t: usize) -> f64 {
        match self.schedule {
            Schedule::Constant => 1.0,
            Schedule::Cosine => {
                let f = self.final_fraction;
                let x = t as f64 / self.max_iters.max(1) as f64;
                f + (1.0 - f) * 0.5 * (1.0 + (std::f64::consts::PI * x.min(1.0)).cos())
            }
        }
    }
}
