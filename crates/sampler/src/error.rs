//! The crate's one error type. Every error that comes from user input names the file it
//! came from (when it came from a file) and the field inside it, as a JSON-pointer-like
//! path such as `components[3].covariance` or `entries[12].weights.mouthSmile_L`, so a
//! person can find the offending value without reading code.

use std::fmt;
use std::path::{Path, PathBuf};

/// Errors of the sampler crate.
#[derive(Debug, thiserror::Error)]
pub enum SamplerError {
    /// A value in an input (prior, expression library, asset manifest, configuration, scene
    /// spec) breaks the contract documented in `data_schema/`.
    #[error("{}{field}: {message}", FilePrefix(.file.as_deref()))]
    Invalid {
        /// File the value came from; `None` for in-memory values.
        file: Option<PathBuf>,
        /// Path of the offending field inside the document, e.g. `components[3].covariance`.
        field: String,
        /// What was expected and what was found.
        message: String,
    },
    /// Reading or writing a file failed.
    #[error("{}: {error}", .file.display())]
    Io {
        /// The file.
        file: PathBuf,
        /// The underlying error (in the message, and kept out of `source()` so that an
        /// error chain prints it once).
        error: std::io::Error,
    },
    /// A document is not valid JSON or does not have the documented shape.
    #[error("{}{}{error}", FilePrefix(.file.as_deref()), FieldPrefix(.field, .error))]
    Json {
        /// File the document came from; `None` for in-memory strings.
        file: Option<PathBuf>,
        /// Path of the field where reading stopped (`camera.focal_length_mm`), `""` for the
        /// document itself.
        field: String,
        /// The parser's error (it carries line and column; in the message, not in
        /// `source()`, as for [`SamplerError::Io`]).
        error: serde_json::Error,
    },
    /// EM could not proceed, e.g. a component's covariance became singular.
    #[error("Gaussian-mixture fit failed: {0}")]
    Fit(String),
    /// EM ended with a component too thin to serve as a prior component: fewer effective
    /// samples than its covariance needs, or a spread collapsed onto the covariance floor.
    #[error("Gaussian-mixture fit failed: {0}")]
    Degenerate(crate::gmm::DegenerateComponent),
}

impl SamplerError {
    /// An [`SamplerError::Invalid`] for an in-memory value.
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self::Invalid {
            file: None,
            field: field.into(),
            message: message.into(),
        }
    }

    /// Attaches `file` to an error that does not name one yet.
    #[must_use]
    pub fn in_file(self, path: &Path) -> Self {
        match self {
            Self::Invalid {
                file: None,
                field,
                message,
            } => Self::Invalid {
                file: Some(path.to_path_buf()),
                field,
                message,
            },
            Self::Json {
                file: None,
                field,
                error,
            } => Self::Json {
                file: Some(path.to_path_buf()),
                field,
                error,
            },
            other => other,
        }
    }

    /// The field path for [`SamplerError::Invalid`], `None` otherwise.
    pub fn field(&self) -> Option<&str> {
        match self {
            Self::Invalid { field, .. } => Some(field),
            _ => None,
        }
    }
}

/// Result alias of the crate.
pub type Result<T, E = SamplerError> = std::result::Result<T, E>;

/// `"<file>: "` before a message, or nothing for a value that came from no file: the caller
/// that knows the file attaches it with [`SamplerError::in_file`].
struct FilePrefix<'a>(Option<&'a Path>);

impl fmt::Display for FilePrefix<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.0 {
            Some(path) => write!(f, "{}: ", path.display()),
            None => Ok(()),
        }
    }
}

/// `"<field>: "` before a JSON error, or nothing for the document itself or where the
/// message already begins with the field (a field's own check names it).
struct FieldPrefix<'a>(&'a str, &'a serde_json::Error);

impl fmt::Display for FieldPrefix<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let named = self
            .1
            .to_string()
            .strip_prefix(self.0)
            .is_some_and(|rest| rest.starts_with([':', '.', '[']));
        if self.0.is_empty() || named {
            Ok(())
        } else {
            write!(f, "{}: ", self.0)
        }
    }
}

/// `T` from JSON text, with the path of the field where reading stopped.
fn from_str_with_field<T: serde::de::DeserializeOwned>(
    text: &str,
) -> std::result::Result<T, (String, serde_json::Error)> {
    let mut de = serde_json::Deserializer::from_str(text);
    let value = serde_path_to_error::deserialize(&mut de).map_err(|e| {
        // `.` is the document itself; a `?` segment (a key not yet read) says nothing.
        let field = e.path().to_string();
        let field = field.trim_end_matches('?').trim_end_matches('.');
        (field.to_string(), e.into_inner())
    })?;
    de.end().map_err(|e| (String::new(), e))?;
    Ok(value)
}

/// Reads a JSON document from `path` into `T`, naming the file in every error, and the
/// field where the document does not have `T`'s shape.
pub(crate) fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|error| SamplerError::Io {
        file: path.to_path_buf(),
        error,
    })?;
    let json_error = |error| SamplerError::Json {
        file: Some(path.to_path_buf()),
        field: String::new(),
        error,
    };
    let field_error = |(field, error)| SamplerError::Json {
        file: Some(path.to_path_buf()),
        field,
        error,
    };
    // Every file the sampler reads is one JSON object. Another kind of document would be
    // read as a struct's fields in order (an array) and named by its Rust type.
    if !text.trim_start().starts_with('{') {
        let value: serde_json::Value = serde_json::from_str(&text).map_err(json_error)?;
        let kind = match value {
            serde_json::Value::Array(_) => "an array",
            serde_json::Value::String(_) => "a string",
            serde_json::Value::Number(_) => "a number",
            serde_json::Value::Bool(_) => "a boolean",
            serde_json::Value::Null => "null",
            serde_json::Value::Object(_) => return from_str_with_field(&text).map_err(field_error),
        };
        return Err(SamplerError::Invalid {
            file: Some(path.to_path_buf()),
            field: "(the document)".into(),
            message: format!(
                "{kind}; expected a JSON object with the fields data_schema/ describes"
            ),
        });
    }
    from_str_with_field(&text).map_err(field_error)
}

/// Writes `value` as pretty JSON to `path`, atomically: into a temporary file beside it,
/// synced, then renamed over it, so that a failure never leaves a half-written file or
/// destroys an earlier one.
pub(crate) fn write_json<T: serde::Serialize>(path: &Path, value: &T) -> Result<()> {
    use std::io::Write;
    static COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let text = serde_json::to_string_pretty(value).map_err(|error| SamplerError::Json {
        file: Some(path.to_path_buf()),
        field: String::new(),
        error,
    })?;
    let io = |error| SamplerError::Io {
        file: path.to_path_buf(),
        error,
    };
    let name = path.file_name().ok_or_else(|| {
        io(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "no file name",
        ))
    })?;
    let dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let n = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let tmp = dir.join(format!(
        ".{}.{}.{n}.tmp",
        name.to_string_lossy(),
        std::process::id()
    ));
    let written = (|| {
        let mut f = std::fs::File::create_new(&tmp)?;
        f.write_all(text.as_bytes())?;
        f.write_all(b"\n")?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written.map_err(io)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An error of an in-memory value says the field and the message and no placeholder
    /// for the file; once a file is attached it leads the message, once.
    #[test]
    fn in_memory_errors_name_no_file_until_one_is_attached() {
        let e = SamplerError::invalid("dim", "must be at least 1");
        assert_eq!(e.to_string(), "dim: must be at least 1");
        let e = e.in_file(Path::new("dir/prior5.json"));
        assert_eq!(e.to_string(), "dir/prior5.json: dim: must be at least 1");
        let e = e.in_file(Path::new("other.json"));
        assert_eq!(e.to_string(), "dir/prior5.json: dim: must be at least 1");
        let json = serde_json::from_str::<u32>("x").unwrap_err();
        let e = SamplerError::Json {
            file: None,
            field: String::new(),
            error: json,
        };
        assert!(e.to_string().starts_with("expected value"), "{e}");
        let e = e.in_file(Path::new("p.json"));
        assert!(e.to_string().starts_with("p.json: expected value"), "{e}");
    }

    /// A document that is valid JSON but not an object is refused as such, naming the
    /// file; before, an array was read as the struct's fields in order and named by its
    /// Rust type ("expected struct ModelRef"). An object, and broken JSON, go on to serde.
    #[test]
    fn a_document_that_is_not_an_object_is_named_as_such() {
        #[derive(serde::Deserialize, Debug)]
        #[allow(dead_code)]
        struct Two {
            a: u32,
            b: u32,
        }
        let dir = tempfile::tempdir().unwrap();
        let read = |name: &str, text: &str| {
            let path = dir.path().join(name);
            std::fs::write(&path, text).unwrap();
            read_json::<Two>(&path).map_err(|e| e.to_string())
        };
        for (text, kind) in [
            ("[1, 2]", "an array"),
            ("  \"x\"", "a string"),
            ("3", "a number"),
            ("true", "a boolean"),
            ("null", "null"),
        ] {
            let e = read("doc.json", text).unwrap_err();
            assert!(
                e.ends_with(&format!(
                    "doc.json: (the document): {kind}; expected a JSON object with the fields \
                     data_schema/ describes"
                )),
                "{text}: {e}"
            );
        }
        assert!(read("ok.json", " {\"a\": 1, \"b\": 2}").is_ok());
        let e = read("broken.json", "[1,").unwrap_err();
        assert!(e.contains("broken.json: EOF while parsing"), "{e}");
    }
}
