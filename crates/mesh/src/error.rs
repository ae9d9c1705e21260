//! The typed error of the mesh crate: every variant names the file and, where it applies,
//! the line or element that was wrong and what was expected.

use std::path::PathBuf;

/// An error reading, writing or checking a mesh.
#[derive(Debug, thiserror::Error)]
pub enum MeshError {
    /// The file could not be opened, read or written.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating-system error (kept out of `source()` so that error chains print
        /// it once).
        error: std::io::Error,
    },
    /// The file's content is malformed.
    #[error("{path}{at}: {message}", at = line_suffix(*line))]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line number for text formats; 0 when unknown (then not shown); for
        /// binary PLY the message names the element instead.
        line: usize,
        /// What was wrong and what was expected.
        message: String,
    },
    /// The mesh is well formed but not what the caller required (vertex count, face list).
    #[error("{path}: {message}")]
    Mismatch {
        /// The file (or a description of the in-memory source).
        path: PathBuf,
        /// What differs and what was expected.
        message: String,
    },
    /// A vertex of an in-memory mesh has a NaN or infinite coordinate (readers report this
    /// as [`MeshError::Parse`] with the line instead).
    #[error("vertex {vertex_idx} has a non-finite coordinate {position:?}")]
    NonFinite {
        /// 0-based index of the first offending vertex.
        vertex_idx: usize,
        /// Its position.
        position: [f64; 3],
    },
    /// A file cannot be written there: its folder is missing or not a folder, or the path
    /// is a folder ([`crate::check_destination`]).
    #[error("{path}: {message}")]
    Destination {
        /// The destination.
        path: PathBuf,
        /// What is wrong with it.
        message: String,
    },
    /// The file extension names no format we read or write.
    #[error("{path}: unknown mesh format (expected .obj or .ply)")]
    UnknownFormat {
        /// The file.
        path: PathBuf,
    },
}

/// `:line` after a file's name, or nothing when the line is unknown (0).
fn line_suffix(line: usize) -> String {
    if line == 0 {
        String::new()
    } else {
        format!(":{line}")
    }
}
