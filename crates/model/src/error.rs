//! The model crate's typed error: names the file and the array or field that was wrong.

use std::path::PathBuf;

/// An error loading, saving, importing or evaluating a face model.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A mesh file could not be read or did not match.
    #[error(transparent)]
    Mesh(#[from] facefit_mesh::MeshError),
    /// A file could not be opened, read or written.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating-system error (kept out of `source()` so that error chains print
        /// it once).
        error: std::io::Error,
    },
    /// A file's content is wrong: `field` names the array, JSON field or entry.
    #[error("{path}: {field}: {message}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// The array, JSON field or entry that is wrong.
        field: String,
        /// What was wrong and what was expected.
        message: String,
    },
    /// A JSON file that is not JSON, or not the documented shape: shown as `file: field:
    /// message at line L column C`, the one shape every JSON error of the tools has.
    #[error("{path}: {error}")]
    Json {
        /// The file.
        path: PathBuf,
        /// The parser's error and the field where reading stopped.
        error: crate::JsonError,
    },
}

impl ModelError {
    pub(crate) fn invalid(
        path: impl Into<PathBuf>,
        field: impl Into<String>,
        message: impl Into<String>,
    ) -> Self {
        ModelError::Invalid {
            path: path.into(),
            field: field.into(),
            message: message.into(),
        }
    }
    pub(crate) fn json(path: impl Into<PathBuf>, error: crate::JsonError) -> Self {
        ModelError::Json {
            path: path.into(),
            error,
        }
    }
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        ModelError::Io {
            path: path.into(),
            error: source,
        }
    }
}
