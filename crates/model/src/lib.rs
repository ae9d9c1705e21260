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

/// Number of landmarks: the 68 Multi-PIE points, in their order.
pub const N_LANDMARKS: usize = 68;

/// What [`FaceModel::validate`] found wrong: the array or metadata field at fault (as
/// `data_schema/model.md` names it, with an index where one applies) and the problem.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct Inconsistency {
    /// The array or field, e.g. `joint_limits[1][0]` or `regions[0] (face)`.
    pub field: String,
    /// What is wrong and what was expected.
    pub message: String,
}

impl Inconsistency {
    fn new(field: &str, message: String) -> Self {
        Inconsistency {
            field: field.into(),
            message,
        }
    }
}

/// `serde_json::from_str` after skipping a UTF-8 byte-order mark, which some editors write
/// at the start of a file and which serde_json refuses as "expected value", with the path
/// of the field where reading stopped ([`JsonError`]); the JSON files this crate and the
/// command-line tools read go through it.
///
/// # Errors
/// [`JsonError`]: the text is not JSON, or not a `T`.
pub fn json_from_str<T: serde::de::DeserializeOwned>(text: &str) -> Result<T, JsonError> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut de = serde_json::Deserializer::from_str(text);
    let value = serde_path_to_error::deserialize(&mut de).map_err(|e| JsonError {
        field: known_path(e.path()),
        error: e.into_inner(),
    })?;
    // As `from_str`: nothing but white space may follow the document.
    de.end().map_err(|error| JsonError {
        field: String::new(),
        error,
    })?;
    Ok(value)
}

/// `path` as text without what says nothing: `.` (the document itself) and a trailing `?`
/// (a key not yet read when the text stopped being JSON).
fn known_path(path: &serde_path_to_error::Path) -> String {
    let p = path.to_string();
    p.trim_end_matches('?').trim_end_matches('.').to_string()
}

/// A JSON document that did not read: serde_json's error (with its line and column) and
/// the field where it happened, such as `camera.focal_length_mm` or `identity[3]`.
///
/// Shown as `field: message at line L column C`; without the field where it is the
/// document itself or the message already begins with it (a field's own check), and with
/// serde_json's "number out of range" saying which range.
#[derive(Debug)]
pub struct JsonError {
    /// Path of the field, `""` for the document itself.
    pub field: String,
    /// The parser's error.
    pub error: serde_json::Error,
}

impl JsonError {
    /// The message without the position: the field, then what is wrong.
    pub fn message(&self) -> String {
        let mut message = self.error.to_string();
        let at = format!(
            " at line {} column {}",
            self.error.line(),
            self.error.column()
        );
        if let Some(m) = message.strip_suffix(&at) {
            message = m.to_string();
        }
        if message.starts_with("number out of range") {
            message = message.replacen(
                "number out of range",
                "number out of range (beyond ±1.8e308), expected a finite number",
                1,
            );
        }
        let named = message
            .strip_prefix(self.field.as_str())
            .is_some_and(|rest| rest.starts_with([':', '.', '[']));
        if self.field.is_empty() || named {
            message
        } else {
            format!("{}: {message}", self.field)
        }
    }

    /// `line L column C`, or `None` where serde_json has no position.
    pub fn position(&self) -> Option<String> {
        (self.error.line() > 0)
            .then(|| format!("line {} column {}", self.error.line(), self.error.column()))
    }
}

impl std::fmt::Display for JsonError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.position() {
            Some(at) => write!(f, "{} at {at}", self.message()),
            None => f.write_str(&self.message()),
        }
    }
}

impl std::error::Error for JsonError {}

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
    /// `[68]` vertex indices of the 68 Multi-PIE landmarks ([`N_LANDMARKS`]).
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

    /// Checks internal consistency (shapes, finite values, weights summing to 1, limits
    /// ordered, indices and ranges in bounds, names unique); every loader calls it so later
    /// code can rely on it. The error names the array or metadata field at fault.
    pub fn validate(&self) -> Result<(), Inconsistency> {
        let bad = |field: &str, message: String| Err(Inconsistency::new(field, message));
        let v = self.n_vertices();
        for (name, m) in [
            ("identity_basis", &self.identity_basis),
            ("expression_basis", &self.expression_basis),
        ] {
            if m.nrows() != 3 * v {
                return bad(
                    name,
                    format!("{} rows, expected 3·V = {}", m.nrows(), 3 * v),
                );
            }
            for c in 0..m.ncols() {
                if m.col(c).iter().any(|x| !x.is_finite()) {
                    return bad(name, format!("column {c} holds a non-finite value"));
                }
            }
        }
        if self.expression_names.len() != self.n_expressions() {
            return bad(
                "expression_names",
                format!(
                    "{} names for {} expression columns",
                    self.expression_names.len(),
                    self.n_expressions()
                ),
            );
        }
        let mut seen = std::collections::HashSet::new();
        if let Some(n) = self.expression_names.iter().find(|n| !seen.insert(*n)) {
            return bad(
                "expression_names",
                format!("{n:?} appears twice (names must be unique: parameters name expressions)"),
            );
        }
        if self.skin_weights.len() != v {
            return bad(
                "skin_weights",
                format!("{} rows, expected V = {v}", self.skin_weights.len()),
            );
        }
        for (i, w) in self.skin_weights.iter().enumerate() {
            let s: f64 = w.iter().sum();
            if !s.is_finite()
                || (s - 1.0).abs() > 1e-6
                || w.iter().any(|x| !x.is_finite() || *x < -1e-9)
            {
                return bad(
                    &format!("skin_weights[{i}]"),
                    format!("{w:?}: expected non-negative weights summing to 1"),
                );
            }
        }
        if let Some(x) = self.template.iter().flatten().find(|x| !x.is_finite()) {
            return bad("template", format!("holds a non-finite coordinate ({x})"));
        }
        for (j, row) in self.skeleton.regressor.iter().enumerate() {
            let field = format!("joint_regressor[{j}] ({})", skeleton::JOINT_NAMES[j]);
            if let Some(&(i, _)) = row.iter().find(|&&(i, _)| i as usize >= v) {
                return bad(&field, format!("names vertex {i} ≥ V = {v}"));
            }
            if let Some(&(i, w)) = row.iter().find(|p| !p.1.is_finite()) {
                return bad(&field, format!("weight of vertex {i} is {w}"));
            }
            let s: f64 = row.iter().map(|p| p.1).sum();
            if !s.is_finite() || (s - 1.0).abs() > 1e-6 {
                return bad(&field, format!("sums to {s}, expected 1"));
            }
        }
        for (j, axes) in self.skeleton.limits.iter().enumerate() {
            for (a, &[lo, hi]) in axes.iter().enumerate() {
                if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                    return bad(
                        &format!("joint_limits[{j}][{a}]"),
                        format!(
                            "joint {}, axis {a} ({}): limits lo = {lo}, hi = {hi} rad, \
                             expected finite limits with lo ≤ hi",
                            skeleton::JOINT_NAMES[j],
                            ["angle a, about X", "angle b, about Y", "angle c, about Z"][a]
                        ),
                    );
                }
            }
        }
        if self.landmarks.len() != N_LANDMARKS {
            return bad(
                "landmarks",
                format!(
                    "{} landmarks, expected the {N_LANDMARKS} Multi-PIE landmarks",
                    self.landmarks.len()
                ),
            );
        }
        if let Some((k, &i)) = self
            .landmarks
            .iter()
            .enumerate()
            .find(|&(_, &i)| i as usize >= v)
        {
            return bad(&format!("landmarks[{k}]"), format!("vertex {i} ≥ V = {v}"));
        }
        if let Some(f) = self
            .topology
            .face_vertices
            .iter()
            .find(|&&i| i as usize >= v)
        {
            return bad("face_vertices", format!("names vertex {f} ≥ V = {v}"));
        }
        if let Some(x) = self.topology.uvs.iter().flatten().find(|x| !x.is_finite()) {
            return bad("uvs", format!("holds a non-finite coordinate ({x})"));
        }
        let mut names = std::collections::HashSet::new();
        for (k, r) in self.regions.iter().enumerate() {
            let field = format!("regions[{k}] ({})", r.name);
            if r.first > r.last || r.last as usize >= v {
                return bad(
                    &field,
                    format!(
                        "vertex range {}..={} is not within the vertices 0..={} (V = {v})",
                        r.first,
                        r.last,
                        v as i64 - 1
                    ),
                );
            }
            if !names.insert(&r.name) {
                return bad(
                    &field,
                    "a second region of this name (names must be unique)".into(),
                );
            }
        }
        let n_faces = self.topology.n_faces();
        let mut end = 0;
        for (k, g) in self.topology.groups.iter().enumerate() {
            let field = format!("material_groups[{k}] ({})", g.name);
            let last = g.first_face.checked_add(g.n_faces);
            if g.first_face < end || last.is_none_or(|l| l > n_faces) {
                return bad(
                    &field,
                    format!(
                        "faces {} + {} overlap the previous group or run past the {n_faces} \
                         faces",
                        g.first_face, g.n_faces
                    ),
                );
            }
            if g.name.contains(['\n', '\r']) {
                return bad(&field, "a line break in the name".into());
            }
            end = g.first_face + g.n_faces;
        }
        if self
            .topology
            .mtllib
            .as_ref()
            .is_some_and(|m| m.contains(['\n', '\r']))
        {
            return bad("mtllib", "a line break in the name".into());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::json_from_str;

    #[derive(serde::Deserialize, Debug)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)]
    struct Doc {
        name: String,
        points: Vec<[f64; 3]>,
        #[serde(default)]
        inner: Option<Inner>,
    }

    #[derive(serde::Deserialize, Debug)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)]
    struct Inner {
        #[serde(deserialize_with = "checked")]
        scale: f64,
    }

    /// A field's own check that names the field itself.
    fn checked<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        let x = <f64 as serde::Deserialize>::deserialize(d)?;
        if x > 0.0 {
            Ok(x)
        } else {
            Err(serde::de::Error::custom(format!(
                "inner.scale: {x}, expected more than 0"
            )))
        }
    }

    fn shown(text: &str) -> String {
        json_from_str::<Doc>(text).unwrap_err().to_string()
    }

    /// Errors say the path of the field, once, and the position; the document itself,
    /// and text that stops being JSON before a key, have no field.
    #[test]
    fn errors_name_the_field_once_with_the_position() {
        let at = |text: &str, want: &str| {
            let e = shown(text);
            let rest = e
                .strip_prefix(want)
                .unwrap_or_else(|| panic!("{want:?} in {e}"));
            assert!(rest.starts_with(" at line 1 column "), "{e}");
        };
        at(
            r#"{"name": "a", "points": [[0, 0, 0], [1, "x", 2]]}"#,
            "points[1][1]: invalid type: string \"x\", expected f64",
        );
        at(
            r#"{"name": "a", "points": [], "inner": {"scale": -2}}"#,
            "inner.scale: -2, expected more than 0",
        );
        assert!(
            shown(r#"{"name": "a", "pionts": []}"#).starts_with("pionts: unknown field `pionts`")
        );
        assert!(shown(r#"{"points": []}"#).starts_with("missing field `name` at line 1"));
        assert!(shown("{ nope").starts_with("key must be a string at line 1 column "));
        assert!(
            shown(r#"{"name": "a", "points": [[1e999, 0, 0]]}"#).starts_with(
                "points[0][0]: number out of range (beyond ±1.8e308), expected a finite number"
            )
        );
        // Text after the document, as serde_json::from_str refuses it.
        assert!(shown(r#"{"name": "a", "points": []} x"#).starts_with("trailing characters"));
        // A byte-order mark is skipped.
        assert!(json_from_str::<Doc>("\u{feff}{\"name\": \"a\", \"points\": []}").is_ok());
    }
}
