//! The typed error of the fit crate: each variant names the file or key at fault.

use std::path::PathBuf;

/// An error preparing or running a fit.
#[derive(Debug, thiserror::Error)]
pub enum FitError {
    /// A configuration file could not be read or parsed (unknown key, wrong type).
    #[error("{path}: {message}")]
    Config {
        /// The config file.
        path: PathBuf,
        /// What was wrong.
        message: String,
    },
    /// A scan does not fit the model (vertex count, faces, non-finite coordinates).
    #[error(transparent)]
    Scan(#[from] facefit_mesh::MeshError),
    /// Inputs are inconsistent (shapes, counts, empty folders).
    #[error("{0}")]
    Input(String),
    /// The loss became NaN or infinite.
    #[error("the loss became non-finite at iteration {iteration} (term {term})")]
    NonFinite {
        /// Iteration at which it happened.
        iteration: usize,
        /// First non-finite term.
        term: String,
    },
    /// A checkpoint could not be read or does not match the problem.
    #[error("{path}: {message}")]
    Checkpoint {
        /// The checkpoint file.
        path: PathBuf,
        /// What was wrong.
        message: String,
    },
    /// A linear-algebra step failed (singular system, eigen solver).
    #[error("linear algebra: {0}")]
    LinAlg(String),
}
