//! Pose parameters as users write them (`facefit pose --params P.json`): identity
//! coefficients, expression weights by name, per-joint Euler angles (radians) and a global
//! translation (cm). Absent fields are zero. Schema: `data_schema/pose_params.schema.json`.
//! Reading checks the length of every `[x, y, z]` with the field's name, which a fixed-size
//! array would report as "trailing characters" or "invalid length".

use crate::skeleton::{JOINT_NAMES, N_JOINTS};
use crate::{FaceModel, ModelError};
use std::collections::BTreeMap;
use std::path::Path;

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
    #[serde(default, deserialize_with = "pose")]
    pub pose: BTreeMap<String, [f64; 3]>,
    /// `τ`: global translation (cm).
    #[serde(default, deserialize_with = "translation")]
    pub translation: [f64; 3],
}

/// `v` as `[x, y, z]`; the error names `field` and what its numbers are.
fn vec3(v: &[f64], field: &str, what: &str) -> Result<[f64; 3], String> {
    <[f64; 3]>::try_from(v).map_err(|_| format!("{field}: expected 3 {what}, found {}", v.len()))
}

/// Reads `translation`, checking its length (in the struct's visitor, so that the JSON
/// error has a line and column).
fn translation<'de, D: serde::Deserializer<'de>>(d: D) -> Result<[f64; 3], D::Error> {
    let v = <Vec<f64> as serde::Deserialize>::deserialize(d)?;
    vec3(&v, "translation", "numbers [x, y, z] (cm)").map_err(serde::de::Error::custom)
}

/// Reads `pose`, checking the length of each joint's angles.
fn pose<'de, D: serde::Deserializer<'de>>(d: D) -> Result<BTreeMap<String, [f64; 3]>, D::Error> {
    let raw = <BTreeMap<String, Vec<f64>> as serde::Deserialize>::deserialize(d)?;
    raw.into_iter()
        .map(|(name, v)| {
            let angles = vec3(&v, &format!("pose.{name}"), "angles [x, y, z] (radians)")
                .map_err(serde::de::Error::custom)?;
            Ok((name, angles))
        })
        .collect()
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
    /// Reads a parameter file (a leading UTF-8 byte-order mark is skipped); errors name the
    /// file, the line and column, and the field where it is known.
    ///
    /// # Errors
    /// [`ModelError::Io`] when the file cannot be read, [`ModelError::Invalid`] for a
    /// document that is not an object, [`ModelError::Json`] for JSON that is not pose
    /// parameters.
    pub fn read(path: &Path) -> Result<Self, ModelError> {
        let text = std::fs::read_to_string(path).map_err(|e| ModelError::io(path, e))?;
        // serde reads a struct from an array too, by position: `[]` would pose the template.
        if let Ok(v) = crate::json_from_str::<serde_json::Value>(&text)
            && !v.is_object()
        {
            return Err(ModelError::invalid(
                path,
                "pose parameters",
                format!(
                    "{}, expected an object {{\"identity\": …, \"expression\": …, \"pose\": …, \"translation\": …}}",
                    json_kind(&v)
                ),
            ));
        }
        crate::json_from_str(&text).map_err(|e| ModelError::json(path, e))
    }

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
            let i = model.expression_index(name).ok_or_else(|| {
                let near = near_names(name, &model.expression_names);
                let hint = if near.is_empty() {
                    format!(
                        "the model's {} expressions are listed by facefit info",
                        model.n_expressions()
                    )
                } else {
                    format!("did you mean {}?", near.join(", "))
                };
                format!("expression.{name}: no such expression in the model ({hint})")
            })?;
            expression[i] = w;
        }
        let mut pose = [[0.0; 3]; N_JOINTS];
        for (name, &angles) in &self.pose {
            let j = JOINT_NAMES.iter().position(|n| n == name).ok_or_else(|| {
                format!("pose.{name}: unknown joint (expected one of {JOINT_NAMES:?})")
            })?;
            pose[j] = angles;
        }
        // Not from JSON, which holds no NaN or infinity, but from parameters built in code.
        let not_finite =
            |field: String, x: f64| Err(format!("{field}: {x}, expected a finite number"));
        if let Some(c) = self.identity.iter().position(|x| !x.is_finite()) {
            return not_finite(format!("identity[{c}]"), self.identity[c]);
        }
        if let Some((name, w)) = self.expression.iter().find(|(_, w)| !w.is_finite()) {
            return not_finite(format!("expression.{name}"), *w);
        }
        for (name, angles) in &self.pose {
            if let Some(a) = angles.iter().position(|x| !x.is_finite()) {
                return not_finite(format!("pose.{name}[{a}]"), angles[a]);
            }
        }
        if let Some(c) = self.translation.iter().position(|x| !x.is_finite()) {
            return not_finite(format!("translation[{c}]"), self.translation[c]);
        }
        Ok(ResolvedParams {
            identity,
            expression,
            pose,
            translation: self.translation,
        })
    }
}

/// What a JSON value is, for a message: "an array", "a number", "null", ….
pub fn json_kind(v: &serde_json::Value) -> &'static str {
    match v {
        serde_json::Value::Null => "null",
        serde_json::Value::Bool(_) => "a boolean",
        serde_json::Value::Number(_) => "a number",
        serde_json::Value::String(_) => "a string",
        serde_json::Value::Array(_) => "an array",
        serde_json::Value::Object(_) => "an object",
    }
}

/// The names of `names` that `name` may have meant, nearest first (at most four): equal
/// but for case, within two edits ignoring case, or holding it (three letters or more).
fn near_names<'a>(name: &str, names: &'a [String]) -> Vec<&'a str> {
    let wanted: Vec<char> = name.to_lowercase().chars().collect();
    let mut near: Vec<(usize, &str)> = names
        .iter()
        .filter_map(|n| {
            let lower = n.to_lowercase();
            let d = edit_distance(&wanted, &lower.chars().collect::<Vec<_>>());
            let holds = wanted.len() >= 3 && lower.contains(&name.to_lowercase());
            (d <= 2 || holds).then_some((d, n.as_str()))
        })
        .collect();
    near.sort();
    near.into_iter().take(4).map(|(_, n)| n).collect()
}

/// Levenshtein distance between `a` and `b`.
fn edit_distance(a: &[char], b: &[char]) -> usize {
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.iter().enumerate() {
        let mut diagonal = row[0];
        row[0] = i + 1;
        for (j, cb) in b.iter().enumerate() {
            let substituted = diagonal + usize::from(ca != cb);
            diagonal = row[j + 1];
            row[j + 1] = substituted.min(row[j] + 1).min(row[j + 1] + 1);
        }
    }
    row[b.len()]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<PoseParams, String> {
        crate::json_from_str(text).map_err(|e| e.to_string())
    }

    #[test]
    fn vectors_of_the_wrong_length_name_the_field_and_the_count() {
        let e = parse(r#"{"translation": [1, 2, 3, 4]}"#).unwrap_err();
        assert!(
            e.starts_with("translation: expected 3 numbers [x, y, z] (cm), found 4"),
            "{e}"
        );
        let e = parse(r#"{"pose": {"jaw": [0.1, 0.2]}}"#).unwrap_err();
        assert!(
            e.starts_with("pose.jaw: expected 3 angles [x, y, z] (radians), found 2"),
            "{e}"
        );
        let e = parse(r#"{"translaton": [1, 2, 3]}"#).unwrap_err();
        assert!(e.contains("unknown field `translaton`"), "{e}");
        let p = parse(r#"{"pose": {"jaw": [0.1, 0, 0]}, "translation": [1, 2, 3]}"#).unwrap();
        assert_eq!(p.pose["jaw"], [0.1, 0.0, 0.0]);
        assert_eq!(p.translation, [1.0, 2.0, 3.0]);
        // Absent fields are zero, and what is written reads back the same.
        assert_eq!(parse("{}").unwrap(), PoseParams::default());
        assert_eq!(parse(&serde_json::to_string(&p).unwrap()).unwrap(), p);
    }

    #[test]
    fn unknown_names_are_answered_with_the_near_ones() {
        let names: Vec<String> = ["jawOpen", "mouthSmile_L", "mouthSmile_R", "eyeBlink_L"]
            .map(String::from)
            .to_vec();
        assert_eq!(near_names("jawopen", &names), ["jawOpen"]);
        assert_eq!(
            near_names("mouthSmileL", &names),
            ["mouthSmile_L", "mouthSmile_R"]
        );
        assert_eq!(
            near_names("smile", &names),
            ["mouthSmile_L", "mouthSmile_R"]
        );
        assert!(near_names("frown", &names).is_empty());
        assert_eq!(edit_distance(&['a', 'b'], &[]), 2);
    }

    #[test]
    fn files_are_read_with_a_byte_order_mark_and_errors_name_file_line_and_field() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.json");
        std::fs::write(&path, "\u{feff}{\"expression\": {\"jawOpen\": 0.5}}").unwrap();
        assert_eq!(PoseParams::read(&path).unwrap().expression["jawOpen"], 0.5);
        std::fs::write(&path, r#"{"translation": [1, 2, 3, 4]}"#).unwrap();
        let shown = PoseParams::read(&path).unwrap_err().to_string();
        assert_eq!(
            shown,
            format!(
                "{}: translation: expected 3 numbers [x, y, z] (cm), found 4 at line 1 column 29",
                path.display()
            )
        );
        // An array is not read as the struct's fields by position.
        std::fs::write(&path, "[]").unwrap();
        let shown = PoseParams::read(&path).unwrap_err().to_string();
        assert!(shown.contains("an array, expected an object"), "{shown}");
        std::fs::write(&path, r#"{"identity": [1e999]}"#).unwrap();
        let shown = PoseParams::read(&path).unwrap_err().to_string();
        assert!(
            shown.contains(
                "identity[0]: number out of range (beyond ±1.8e308), expected a finite number \
                 at line 1 column 19"
            ),
            "{shown}"
        );
        let missing = dir.path().join("missing.json");
        let shown = PoseParams::read(&missing).unwrap_err().to_string();
        assert!(shown.starts_with(&missing.display().to_string()), "{shown}");
    }
}
