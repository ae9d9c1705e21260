//! The parametric face model of the toolkit and its forward pass `F(θ, Φ)`.
//!
//! `V̄(α, β) = V̄0 + Φα + Ψβ` (identity and expression blend shapes), joint positions
//! `t = J(V̄0 + Φα)` (linear in identity), rigid joint frames from Euler angles, then linear
//! blend skinning with fixed weights and a global translation:
//! `V = F(θ, Φ) = Σ_i w_vi G_i(γ, t) V̄_v + τ`, with `θ = (α, β, γ, τ)`.
//! Modules: [`skeleton`] (joints, Euler convention, limits), [`forward`] (the pure functions
//! and the batched [`Evaluator`]), [`groom`] (strand hair on the surface), [`params`] (the pose-parameter JSON), [`file`](mod@file) (the `.npz`
//! model file), [`ict`] (import of the ICT-FaceKit folder) and [`rig`] (deriving a rig from
//! blend shapes).

mod error;
pub mod file;
pub mod forward;
pub mod groom;
pub mod ict;
pub mod params;
pub mod rig;
pub mod scalar;
pub mod skeleton;

pub use error::ModelError;
pub use forward::Evaluator;
pub use params::PoseParams;
pub use scalar::Real;
pub use skeleton::{N_INFLUENCES, N_JOINTS, Skeleton};

use facefit_mesh::Topology;
use faer::Mat;

/// `serde_json::from_str` after skipping a UTF-8 byte-order mark, which some editors write
/// at the start of a file and which serde_json refuses as "expected value"; the JSON files
/// this crate reads go through it.
pub fn json_from_str<T: serde::de::DeserializeOwned>(text: &str) -> serde_json::Result<T> {
    serde_json::from_str(text.strip_prefix('\u{feff}').unwrap_or(text))
}

/// A named, inclusive range of vertex indices (for example `"face"`, `0..=9408`).
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Region {
    /// Region name.
    pub name: String,
    /// First vertex index.
    pub first: u32,
    /// Last vertex index (inclusive).
    pub last: u32,
}

/// The face model. All lengths are centimetres, all angles radians.
#[derive(Clone, Debug, PartialEq)]
pub struct FaceModel {
    /// Control-mesh connectivity (faces, UVs, material groups), shared by every output.
    pub topology: Topology,
    /// `V̄0`, `[V][3]` template vertex positions (cm).
    pub template: Vec<[f64; 3]>,
    /// `Φ`, `[3V, K]` identity basis (cm per unit coefficient); column `k` is mode `k`,
    /// rows `3v..3v+3` are vertex `v`'s xyz. As a numpy array in the model file: `[K, V, 3]`.
    pub identity_basis: Mat<f64>,
    /// `Ψ`, `[3V, E]` expression basis (cm per unit weight), layout as `identity_basis`.
    pub expression_basis: Mat<f64>,
    /// `[E]` expression names, in column order of `expression_basis`.
    pub expression_names: Vec<String>,
    /// Joint limits and regressor.
    pub skeleton: Skeleton,
    /// `[V][5]` skin weights over `[base, neck, jaw, eye_l, eye_r]`; each row sums to 1.
    pub skin_weights: Vec<[f64; N_INFLUENCES]>,
    /// `[68]` vertex indices of the 68 Multi-PIE landmarks.
    pub landmarks: Vec<u32>,
    /// Named vertex regions.
    pub regions: Vec<Region>,
    /// Free-form provenance (source, licence notice, how the rig was derived).
    pub notes: Vec<String>,
}

impl FaceModel {
    /// Number of vertices `V`.
    pub fn n_vertices(&self) -> usize {
        self.template.len()
    }
    /// Number of identity components `K`.
    pub fn n_identity(&self) -> usize {
        self.identity_basis.ncols()
    }
    /// Number of expressions `E`.
    pub fn n_expressions(&self) -> usize {
        self.expression_basis.ncols()
    }

    /// Index of an expression by name.
    pub fn expression_index(&self, name: &str) -> Option<usize> {
        self.expression_names.iter().position(|n| n == name)
    }

    /// Checks internal consistency (shapes, finite values, weights summing to 1, indices in
    /// range); every loader calls it so later code can rely on it.
    pub fn validate(&self) -> Result<(), String> {
        let v = self.n_vertices();
        if self.identity_basis.nrows() != 3 * v {
            return Err(format!(
                "identity_basis has {} rows, expected 3·V = {}",
                self.identity_basis.nrows(),
                3 * v
            ));
        }
        if self.expression_basis.nrows() != 3 * v {
            return Err(format!(
                "expression_basis has {} rows, expected 3·V = {}",
                self.expression_basis.nrows(),
                3 * v
            ));
        }
        if self.expression_names.len() != self.n_expressions() {
            return Err(format!(
                "{} expression names for {} expression columns",
                self.expression_names.len(),
                self.n_expressions()
            ));
        }
        if self.skin_weights.len() != v {
            return Err(format!(
                "skin_weights has {} rows, expected V = {v}",
                self.skin_weights.len()
            ));
        }
        for (i, w) in self.skin_weights.iter().enumerate() {
            let s: f64 = w.iter().sum();
            if (s - 1.0).abs() > 1e-6 || w.iter().any(|x| !x.is_finite() || *x < -1e-9) {
                return Err(format!(
                    "skin_weights[{i}] = {w:?}: expected non-negative weights summing to 1"
                ));
            }
        }
        if let Some(x) = self.template.iter().flatten().find(|x| !x.is_finite()) {
            return Err(format!("template holds a non-finite coordinate ({x})"));
        }
        for (name, m) in [
            ("identity_basis", &self.identity_basis),
            ("expression_basis", &self.expression_basis),
        ] {
            for c in 0..m.ncols() {
                if m.col(c).iter().any(|x| !x.is_finite()) {
                    return Err(format!("{name} column {c} holds a non-finite value"));
                }
            }
        }
        for (j, row) in self.skeleton.regressor.iter().enumerate() {
            if row.iter().any(|&(i, _)| i as usize >= v) {
                return Err(format!("joint_regressor row {j} names a vertex ≥ V = {v}"));
            }
            let s: f64 = row.iter().map(|p| p.1).sum();
            if (s - 1.0).abs() > 1e-6 {
                return Err(format!("joint_regressor row {j} sums to {s}, expected 1"));
            }
        }
        if let Some(&i) = self.landmarks.iter().find(|&&i| i as usize >= v) {
            return Err(format!("landmark vertex {i} ≥ V = {v}"));
        }
        if let Some(f) = self
            .topology
            .face_vertices
            .iter()
            .find(|&&i| i as usize >= v)
        {
            return Err(format!("face list names vertex {f} ≥ V = {v}"));
        }
        Ok(())
    }
}
