//! Learning identity blend shapes (seed §1.1, eq. 3): the lifted problem
//! `min_{Φ, θ^1…θ^N} Σ_k ℓ(V^k, F(θ^k, Φ))` over all scans at once, with gradients from the
//! array-level reverse-mode tape of `facefit-autodiff`, Adam, a closed-form initialisation
//! and the gauge fix that makes the learned subspace PCA-like.
//!
//! Modules: [`problem`] (constants, forward pass and every loss term), [`surface_terms`]
//! (the mesh terms as fused ops), [`init`] (rigid
//! alignment and PCA of the un-posed residuals), [`adam`], [`trainer`] (the loop,
//! stopping, checkpoints), [`gauge`], [`config`] (the TOML recipe), [`synth`] (synthetic
//! scans with ground truth), [`evaluate`] (least-squares fits, references, error
//! statistics) and [`linalg`].

pub mod adam;
pub mod config;
mod error;
pub mod evaluate;
pub mod gauge;
pub mod init;
pub mod linalg;
pub mod problem;
pub mod surface_terms;
pub mod synth;
pub mod trainer;

pub use adam::{AdamConfig, AdamState};
pub use config::{Init, LearningRates, Products, Schedule, TrainConfig, Weights};
pub use error::FitError;
/// The tensor type of the parameters (re-exported for callers).
pub use facefit_autodiff::Tensor;
pub use problem::{Basis, Params, Problem};
pub use trainer::{
    StepReport, Trainer, TrainingData, check_checkpoint, checkpoint_config, checkpoint_data,
    model_fingerprint, scan_fingerprint,
};

/// A scan's size against the template's, as the ratio of their RMS distances from their
/// centroids, must lie in `[1 / SCALE_LIMIT, SCALE_LIMIT]`: identities differ in size by
/// tens of percent, a scan in millimetres is 10× the model's centimetres.
pub const SCALE_LIMIT: f64 = 2.0;

/// How far past the neck's limits (per Euler angle) a scan's rigid alignment with the
/// template may turn it (degrees): the rest of a pose (jaw, expression, identity) moves the
/// whole-mesh alignment by a few degrees, a scan in other axes (z up, or facing −z) by 90°
/// or more.
pub const ROTATION_MARGIN_DEG: f64 = 15.0;

/// Reads scans (OBJ or PLY) and checks each against the model's topology, for finite
/// coordinates, for the model's units (a size within [`SCALE_LIMIT`] of the template's)
/// and for the model's axes (its rigid alignment with the template is a rotation, not a
/// mirror image, and turns it by no more than the neck's limits, plus
/// [`ROTATION_MARGIN_DEG`]); the error names the file.
pub fn read_scans(
    model: &facefit_model::FaceModel,
    paths: &[std::path::PathBuf],
) -> Result<Vec<Vec<[f64; 3]>>, FitError> {
    use rayon::prelude::*;
    let (_, template_radius) = facefit_mesh::centroid_and_rms_radius(&model.template);
    let neck = &model.skeleton.limits[facefit_model::skeleton::NECK];
    paths
        .par_iter()
        .map(|p| {
            let mesh = facefit_mesh::read_mesh(p)?;
            facefit_mesh::check_topology(&mesh, &model.topology, p)?;
            if let Some(v) = mesh
                .positions
                .iter()
                .position(|x| !x.iter().all(|c| c.is_finite()))
            {
                return Err(FitError::Input(format!(
                    "{}: vertex {v} has a non-finite coordinate",
                    p.display()
                )));
            }
            if mesh.n_vertices() != model.n_vertices() {
                return Err(FitError::Input(format!(
                    "{}: {} vertices, the model has {}",
                    p.display(),
                    mesh.n_vertices(),
                    model.n_vertices()
                )));
            }
            let (c, radius) = facefit_mesh::centroid_and_rms_radius(&mesh.positions);
            let ratio = radius / template_radius;
            // Fitted as it is, a scan in other units trains a basis that absorbs the scale.
            if !(1.0 / SCALE_LIMIT..=SCALE_LIMIT).contains(&ratio) {
                let at = if c.iter().all(|x| x.abs() < 1e6) {
                    format!("[{:.2}, {:.2}, {:.2}]", c[0], c[1], c[2])
                } else {
                    format!("[{:.3e}, {:.3e}, {:.3e}]", c[0], c[1], c[2])
                };
                return Err(FitError::Input(format!(
                    "{}: its vertices lie {radius:.3} cm RMS from their centroid {at}, \
                     {ratio:.3}× the model template's {template_radius:.3} cm; expected a \
                     registered scan in the model's units (centimetres: a scan in millimetres \
                     is 10× too large, one in metres 100× too small) within {SCALE_LIMIT}× of \
                     its size",
                    p.display()
                )));
            }
            let fit = facefit_model::rig::fit_rigid(&model.template, &mesh.positions);
            // A mirror image (one axis flipped by an exporter, or left and right swapped)
            // fits no rotation: the identity basis would learn the flip.
            if fit.mirrored {
                return Err(FitError::Input(format!(
                    "{}: it is a mirror image of the model's template (its best orthogonal \
                     alignment with the template is a reflection, not a rotation; the nearest \
                     rotation leaves {:.2} cm RMS); expected a scan in the model's \
                     right-handed axes (x to the subject's left, y up, z forward out of the \
                     face): was one axis flipped on export?",
                    p.display(),
                    fit.rms_residual
                )));
            }
            // Beyond the neck's reach no pose explains the turn: the fit would end far off,
            // without a word on why.
            let euler = facefit_model::rig::matrix_to_euler(&fit.rotation).map(f64::to_degrees);
            let margin = ROTATION_MARGIN_DEG;
            let past = (0..3).any(|a| {
                let [lo, hi] = neck[a].map(f64::to_degrees);
                euler[a] < lo - margin || euler[a] > hi + margin
            });
            if past {
                let reach: Vec<String> = (0..3)
                    .map(|a| {
                        let [lo, hi] = neck[a].map(f64::to_degrees);
                        format!("{} [{lo:.0}°, {hi:.0}°]", ["x", "y", "z"][a])
                    })
                    .collect();
                return Err(FitError::Input(format!(
                    "{}: its best rigid alignment with the model's template turns it by \
                     [{:.1}°, {:.1}°, {:.1}°] (the model's Euler angles), past what the \
                     model's neck reaches ({}, and {margin}° more); expected a scan in the \
                     model's axes (x to the subject's left, y up, z forward out of the face)",
                    p.display(),
                    euler[0],
                    euler[1],
                    euler[2],
                    reach.join(" ")
                )));
            }
            Ok(mesh.positions)
        })
        .collect()
}

/// Whether a path's file name starts with `.` (a hidden file on Unix and macOS).
pub fn is_hidden(path: &std::path::Path) -> bool {
    path.file_name()
        .is_some_and(|n| n.to_string_lossy().starts_with('.'))
}

/// The mesh files (`.obj`, `.ply`) of a folder, sorted by name; errors name the folder when
/// it is missing or holds none. Hidden files (names that start with `.`, such as the
/// `._scan.ply` that macOS leaves beside each file it copies) are skipped, as a shell's
/// `*.ply` skips them.
pub fn scan_files(dir: &std::path::Path) -> Result<Vec<std::path::PathBuf>, FitError> {
    let rd =
        std::fs::read_dir(dir).map_err(|e| FitError::Input(format!("{}: {e}", dir.display())))?;
    let mut out: Vec<_> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| !is_hidden(p))
        .filter(|p| {
            matches!(
                p.extension()
                    .and_then(|e| e.to_str())
                    .map(str::to_ascii_lowercase)
                    .as_deref(),
                Some("obj" | "ply")
            )
        })
        .collect();
    out.sort();
    // A folder named like a scan would otherwise fail in the reader with a bare OS error.
    if let Some(d) = out.iter().find(|p| p.is_dir()) {
        return Err(FitError::Input(format!(
            "{}: {} is a folder, expected a scan file (.obj or .ply); move it out or rename it",
            dir.display(),
            file_name(d)
        )));
    }
    if out.is_empty() {
        return Err(FitError::Input(format!(
            "{}: no .obj or .ply scans in the folder",
            dir.display()
        )));
    }
    // One scan in two formats (a conversion left beside its source) would count twice in
    // the fit and match one ground-truth entry by name at most.
    let mut by_name = std::collections::BTreeMap::new();
    for p in &out {
        let name = p
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        if let Some(first) = by_name.insert(name, p) {
            return Err(FitError::Input(format!(
                "{}: {} and {} are one scan name in two files; keep one of them",
                dir.display(),
                file_name(first),
                file_name(p)
            )));
        }
    }
    Ok(out)
}

fn file_name(p: &std::path::Path) -> String {
    p.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_scan_name_in_two_formats_is_refused_naming_both_files() {
        let dir = tempfile::tempdir().unwrap();
        for f in ["a.ply", "b.obj", "notes.txt"] {
            std::fs::write(dir.path().join(f), "").unwrap();
        }
        let names: Vec<_> = super::scan_files(dir.path())
            .unwrap()
            .iter()
            .map(|p| super::file_name(p))
            .collect();
        assert_eq!(names, ["a.ply", "b.obj"]);
        std::fs::write(dir.path().join("a.OBJ"), "").unwrap();
        let e = super::scan_files(dir.path()).unwrap_err().to_string();
        assert!(
            e.ends_with(": a.OBJ and a.ply are one scan name in two files; keep one of them"),
            "{e}"
        );
    }

    #[test]
    fn a_folder_named_like_a_scan_is_refused_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("a.ply"), "").unwrap();
        std::fs::create_dir(dir.path().join("b.obj")).unwrap();
        let e = super::scan_files(dir.path()).unwrap_err().to_string();
        assert!(
            e.starts_with(&dir.path().display().to_string())
                && e.contains(": b.obj is a folder, expected a scan file (.obj or .ply)"),
            "{e}"
        );
    }
}
