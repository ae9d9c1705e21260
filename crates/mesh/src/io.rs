//! Reading and writing meshes by file name, atomic file replacement, and the checks that a
//! mesh is usable: finite coordinates and the template's topology.
//!
//! The format follows the extension, case-insensitively: `.obj` ([`crate::obj`]) or `.ply`
//! ([`crate::ply`], written as binary little-endian with `double` coordinates so that a
//! round trip is exact). Every write goes through [`write_atomic`]: the bytes go to a
//! temporary file in the destination's folder, which is flushed to disk and then renamed
//! over the destination. A failed or interrupted write therefore leaves either the old file
//! or the complete new one, never a half-written file. [`stage`] does the same in two steps
//! (write now, [`Staged::commit`] later), for commands whose outputs must all succeed
//! before any is replaced, and [`check_destination`] checks a path before any work.

use std::fs::{File, OpenOptions};
use std::io::{self, BufWriter};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use crate::ply::PlyEncoding;
use crate::{Mesh, MeshError, Topology};

/// A mesh file format, chosen from a file extension.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MeshFormat {
    /// Wavefront OBJ text.
    Obj,
    /// Stanford PLY (ASCII or binary).
    Ply,
}

impl MeshFormat {
    /// The format named by `path`'s extension (`obj` or `ply`, any letter case).
    ///
    /// # Errors
    /// [`MeshError::UnknownFormat`] for any other or a missing extension.
    pub fn from_path(path: &Path) -> Result<Self, MeshError> {
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        match ext.as_deref() {
            Some("obj") => Ok(MeshFormat::Obj),
            Some("ply") => Ok(MeshFormat::Ply),
            _ => Err(MeshError::UnknownFormat {
                path: path.to_path_buf(),
            }),
        }
    }
}

/// Reads a mesh, choosing the format from the extension (see [`MeshFormat::from_path`]).
///
/// # Errors
/// [`MeshError::UnknownFormat`], or the reader's [`MeshError::Io`] / [`MeshError::Parse`].
pub fn read_mesh(path: impl AsRef<Path>) -> Result<Mesh, MeshError> {
    let path = path.as_ref();
    match MeshFormat::from_path(path)? {
        MeshFormat::Obj => crate::obj::read_obj(path),
        MeshFormat::Ply => crate::ply::read_ply(path),
    }
}

/// Writes a mesh atomically, choosing the format from the extension; PLY is written as
/// binary little-endian with `double` coordinates.
///
/// # Errors
/// [`MeshError::UnknownFormat`]; [`MeshError::NonFinite`] when a coordinate is NaN or
/// infinite (nothing is written then); [`MeshError::Io`] for I/O errors and for
/// inconsistent meshes (face index out of range, bad groups), with the destination path.
pub fn write_mesh(path: impl AsRef<Path>, mesh: &Mesh) -> Result<(), MeshError> {
    let path = path.as_ref();
    let format = MeshFormat::from_path(path)?;
    mesh.check_finite()?;
    write_atomic(path, |w| match format {
        MeshFormat::Obj => crate::obj::write_obj(w, mesh),
        MeshFormat::Ply => crate::ply::write_ply(w, mesh, PlyEncoding::BinaryLittleEndian),
    })
}

/// Distinguishes temporary files of concurrent writes within one process.
static TEMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// Removes the temporary file unless the write completed.
#[derive(Debug)]
struct TempGuard {
    path: PathBuf,
    armed: bool,
}

impl Drop for TempGuard {
    fn drop(&mut self) {
        if self.armed {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

/// Creates `path` (or replaces it) with what `write` produces, atomically.
///
/// `write` receives a buffered writer on a new temporary file in `path`'s folder
/// (`.<name>.<pid>.<n>.tmp`). When it returns `Ok`, the data are flushed and synced and the
/// temporary file is renamed onto `path`; when it returns an error or panics, the temporary
/// file is removed and an existing `path` is left untouched.
///
/// # Errors
/// [`MeshError::Io`] naming `path`, with the closure's or the file system's error.
pub fn write_atomic<F>(path: impl AsRef<Path>, write: F) -> Result<(), MeshError>
where
    F: FnOnce(&mut BufWriter<File>) -> io::Result<()>,
{
    write_atomic_with(path, Durability::Synced, write)
}

/// How far [`write_atomic_with`] makes a write durable before the rename.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Durability {
    /// Flush and `fsync` the data before the rename: the file survives a power loss
    /// (models, meshes, checkpoints).
    Synced,
    /// Rename without `fsync`: still never half-written for readers or after a crash of
    /// the process, but a power loss may lose it. For many small files (100,000 scene
    /// specs), where a sync per file costs more than the work.
    RenameOnly,
}

/// [`write_atomic`] with an explicit [`Durability`].
pub fn write_atomic_with<F>(
    path: impl AsRef<Path>,
    durability: Durability,
    write: F,
) -> Result<(), MeshError>
where
    F: FnOnce(&mut BufWriter<File>) -> io::Result<()>,
{
    stage_with(path, durability, write)?.commit()
}

/// A complete new version of a file, written to a temporary file in the destination's
/// folder but not yet renamed over the destination: [`Staged::commit`] replaces the
/// destination, dropping it removes the temporary file and leaves the destination as it
/// was.
///
/// A command with several outputs stages every output that depends on the others, then
/// writes its main output and commits the rest, so that a failure on the way replaces
/// nothing.
#[derive(Debug)]
#[must_use = "a staged file is removed unless it is committed"]
pub struct Staged {
    guard: TempGuard,
    dest: PathBuf,
}

impl Staged {
    /// The file this will replace.
    pub fn path(&self) -> &Path {
        &self.dest
    }

    /// Renames the temporary file onto the destination.
    ///
    /// # Errors
    /// [`MeshError::Io`] naming the destination; the temporary file is removed then.
    pub fn commit(mut self) -> Result<(), MeshError> {
        std::fs::rename(&self.guard.path, &self.dest).map_err(|error| MeshError::Io {
            path: self.dest.clone(),
            error,
        })?;
        self.guard.armed = false;
        Ok(())
    }
}

/// Writes what `write` produces to a temporary file beside `path`, synced, for a later
/// [`Staged::commit`]; see [`write_atomic`].
///
/// # Errors
/// [`MeshError::Io`] naming `path`, with the closure's or the file system's error.
pub fn stage<F>(path: impl AsRef<Path>, write: F) -> Result<Staged, MeshError>
where
    F: FnOnce(&mut BufWriter<File>) -> io::Result<()>,
{
    stage_with(path, Durability::Synced, write)
}

/// [`stage`] with an explicit [`Durability`].
pub fn stage_with<F>(
    path: impl AsRef<Path>,
    durability: Durability,
    write: F,
) -> Result<Staged, MeshError>
where
    F: FnOnce(&mut BufWriter<File>) -> io::Result<()>,
{
    let path = path.as_ref();
    let io_err = |source: io::Error| MeshError::Io {
        path: path.to_path_buf(),
        error: source,
    };
    let file_name = path.file_name().ok_or_else(|| {
        io_err(io::Error::new(
            io::ErrorKind::InvalidInput,
            "destination has no file name",
        ))
    })?;
    let dir = parent_or_dot(path);
    let (file, guard) = loop {
        let n = TEMP_COUNTER.fetch_add(1, Ordering::Relaxed);
        let mut tmp_name = std::ffi::OsString::from(".");
        tmp_name.push(file_name);
        tmp_name.push(format!(".{}.{n}.tmp", std::process::id()));
        let tmp = dir.join(tmp_name);
        match OpenOptions::new().write(true).create_new(true).open(&tmp) {
            Ok(f) => {
                break (
                    f,
                    TempGuard {
                        path: tmp,
                        armed: true,
                    },
                );
            }
            // Left over by a crashed process with the same id: try the next name.
            Err(e) if e.kind() == io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(io_err(e)),
        }
    };
    let mut writer = BufWriter::new(file);
    write(&mut writer).map_err(io_err)?;
    let file = writer.into_inner().map_err(|e| io_err(e.into_error()))?;
    if durability == Durability::Synced {
        file.sync_all().map_err(io_err)?;
    }
    drop(file);
    Ok(Staged {
        guard,
        dest: path.to_path_buf(),
    })
}

/// The folder `path` lies in (`.` for a bare file name).
fn parent_or_dot(path: &Path) -> &Path {
    match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    }
}

/// Checks, before any work, that [`write_atomic`] can create or replace `path`: it has a
/// file name, its folder exists and is a folder, and `path` itself is not a folder.
/// (Permissions and free space are only known when writing.)
///
/// # Errors
/// [`MeshError::Destination`] saying which of these fails.
pub fn check_destination(path: impl AsRef<Path>) -> Result<(), MeshError> {
    let path = path.as_ref();
    let bad = |message: String| MeshError::Destination {
        path: path.to_path_buf(),
        message,
    };
    if path.file_name().is_none() {
        return Err(bad("names no file (it ends in '..' or '/')".into()));
    }
    let dir = parent_or_dot(path);
    match std::fs::metadata(dir) {
        Ok(m) if m.is_dir() => {}
        Ok(_) => {
            return Err(bad(format!("{} is a file, not a folder", dir.display())));
        }
        Err(e) if e.kind() == io::ErrorKind::NotFound => {
            return Err(bad(format!("the folder {} does not exist", dir.display())));
        }
        Err(e) => return Err(bad(format!("cannot use the folder {}: {e}", dir.display()))),
    }
    if path.is_dir() {
        return Err(bad("is a folder; name a file to write".into()));
    }
    Ok(())
}

/// [`MeshFormat::from_path`] and [`check_destination`] for a mesh about to be written.
///
/// # Errors
/// [`MeshError::UnknownFormat`] or [`MeshError::Destination`].
pub fn check_mesh_destination(path: impl AsRef<Path>) -> Result<MeshFormat, MeshError> {
    let path = path.as_ref();
    let format = MeshFormat::from_path(path)?;
    check_destination(path)?;
    Ok(format)
}

impl Mesh {
    /// Checks that every coordinate is finite.
    ///
    /// # Errors
    /// [`MeshError::NonFinite`] naming the first vertex with a NaN or infinite coordinate.
    pub fn check_finite(&self) -> Result<(), MeshError> {
        match self
            .positions
            .iter()
            .position(|p| !p.iter().all(|x| x.is_finite()))
        {
            Some(vertex_idx) => Err(MeshError::NonFinite {
                vertex_idx,
                position: self.positions[vertex_idx],
            }),
            None => Ok(()),
        }
    }
}

/// Checks that `mesh` is in `template`'s topology: the vertex count the template's faces
/// need (largest referenced index + 1, see [`Topology::n_referenced_vertices`]) and the same
/// faces with the same corners in the same order. UVs and material groups are not compared.
///
/// `path` names the mesh's source in the error.
///
/// # Errors
/// [`MeshError::Mismatch`] naming the vertex counts, the face counts or the first face
/// that differs (with both corner lists).
pub fn check_topology(mesh: &Mesh, template: &Topology, path: &Path) -> Result<(), MeshError> {
    let mismatch = |message: String| MeshError::Mismatch {
        path: path.to_path_buf(),
        message,
    };
    let expected_v = template.n_referenced_vertices();
    if mesh.n_vertices() != expected_v {
        return Err(mismatch(format!(
            "mesh has {} vertices, the template has {expected_v}",
            mesh.n_vertices()
        )));
    }
    let topo = &mesh.topology;
    if topo.n_faces() != template.n_faces() {
        return Err(mismatch(format!(
            "mesh has {} faces, the template has {}",
            topo.n_faces(),
            template.n_faces()
        )));
    }
    if !topo.same_faces(template) {
        let f = topo
            .faces()
            .zip(template.faces())
            .position(|(a, b)| a != b)
            .unwrap_or(0);
        return Err(mismatch(format!(
            "face {f} is {:?}, the template's face {f} is {:?}",
            topo.face(f),
            template.face(f)
        )));
    }
    Ok(())
}
