//! Measures of a basis: the least-squares fit of neutral identities `y ≈ V̄0 + Φc` (no pose)
//! and its RMS vertex error `√(Σ_v ‖y_v − ŷ_v‖² / V)` in mm; the clean-PCA reference basis
//! of noise-free training identities; per-scan vertex-error statistics; conversion of
//! trained parameters to the pose-parameter JSON.

use crate::FitError;
use crate::linalg::{a_b, lstsq, pca};
use crate::problem::Params;
use facefit_model::skeleton::{JOINT_NAMES, N_JOINTS};
use facefit_model::{FaceModel, PoseParams};
use faer::{Mat, MatRef};

/// RMS, mean and maximum of the per-vertex distance, mm.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ErrorStats {
    /// `√(mean ‖d_v‖²)`.
    pub rms_mm: f64,
    /// `mean ‖d_v‖`.
    pub mean_mm: f64,
    /// `max ‖d_v‖`.
    pub max_mm: f64,
}

/// Error statistics between two `[3V]` position columns (cm in, mm out).
pub fn error_stats(a: &[f64], b: &[f64]) -> ErrorStats {
    let d: Vec<f64> = a
        .chunks_exact(3)
        .zip(b.chunks_exact(3))
        .map(|(p, q)| {
            10.0 * ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
        })
        .collect();
    let n = d.len().max(1) as f64;
    ErrorStats {
        rms_mm: (d.iter().map(|x| x * x).sum::<f64>() / n).sqrt(),
        mean_mm: d.iter().sum::<f64>() / n,
        max_mm: d.iter().fold(0.0, |m: f64, x| m.max(*x)),
    }
}

/// RMS error (mm) of the least-squares fit `V̄0 + B c` of each target `[V]` mesh; `B` is
/// `[3V, K]` (`K = 0` gives the mean face).
pub fn fit_rms_mm(
    template: &[[f64; 3]],
    basis: MatRef<'_, f64>,
    targets: &[Vec<[f64; 3]>],
) -> Result<Vec<f64>, FitError> {
    let nv = template.len();
    let y = Mat::from_fn(3 * nv, targets.len(), |r, c| {
        targets[c][r / 3][r % 3] - template[r / 3][r % 3]
    });
    let c = lstsq(basis, y.as_ref(), 0.0)?;
    let fit = if basis.ncols() == 0 {
        Mat::zeros(3 * nv, targets.len())
    } else {
        a_b(basis, c.as_ref())
    };
    Ok((0..targets.len())
        .map(|s| {
            let ss: f64 = (0..3 * nv).map(|r| (y[(r, s)] - fit[(r, s)]).powi(2)).sum();
            10.0 * (ss / nv as f64).sqrt()
        })
        .collect())
}

/// The clean-PCA reference: uncentred PCA (`K` components) of the noise-free neutral
/// training identities `Φ_base α_n`.
pub fn clean_pca_basis(
    base: &FaceModel,
    alphas: &[Vec<f64>],
    k: usize,
) -> Result<Mat<f64>, FitError> {
    let kb = base.n_identity();
    let a = Mat::from_fn(kb, alphas.len(), |i, j| {
        alphas[j].get(i).copied().unwrap_or(0.0)
    });
    let r = a_b(base.identity_basis.as_ref(), a.as_ref());
    Ok(pca(r.as_ref(), k)?.0)
}

/// Scan `s`'s parameters as pose-parameter JSON.
pub fn scan_params(model: &FaceModel, p: &Params, s: usize) -> PoseParams {
    let identity = (0..p.identity.rows())
        .map(|i| p.identity.get(i, s))
        .collect();
    let expression = (0..p.expression.rows())
        .map(|i| (model.expression_names[i].clone(), p.expression.get(i, s)))
        .collect();
    let pose = (0..N_JOINTS)
        .map(|j| {
            (
                JOINT_NAMES[j].to_string(),
                std::array::from_fn(|a| p.pose.get(3 * j + a, s)),
            )
        })
        .collect();
    PoseParams {
        identity,
        expression,
        pose,
        translation: std::array::from_fn(|c| p.translation.get(c, s)),
    }
}
