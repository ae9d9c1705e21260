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
    Ok(fit_errors(template, basis, targets)?.per_target_mm)
}

/// The errors of the least-squares fit `V̄0 + B c` of a set of target meshes, mm.
#[derive(Clone, Debug, PartialEq)]
pub struct FitErrors {
    /// `[N]`: each target's RMS vertex error `√(Σ_v ‖y_v − ŷ_v‖² / V)`.
    pub per_target_mm: Vec<f64>,
    /// `[V]`: each vertex's RMS error over the targets `√(Σ_n ‖y_nv − ŷ_nv‖² / N)`.
    pub per_vertex_mm: Vec<f64>,
}

/// [`fit_rms_mm`] with the per-vertex errors as well (for a picture of where a basis
/// fails), from the same fit.
pub fn fit_errors(
    template: &[[f64; 3]],
    basis: MatRef<'_, f64>,
    targets: &[Vec<[f64; 3]>],
) -> Result<FitErrors, FitError> {
    let nv = template.len();
    let n = targets.len();
    let y = Mat::from_fn(3 * nv, n, |r, c| {
        targets[c][r / 3][r % 3] - template[r / 3][r % 3]
    });
    let c = lstsq(basis, y.as_ref(), 0.0)?;
    let fit = if basis.ncols() == 0 {
        Mat::zeros(3 * nv, n)
    } else {
        a_b(basis, c.as_ref())
    };
    let mut per_vertex = vec![0.0; nv];
    let per_target_mm = (0..n)
        .map(|s| {
            let mut ss = 0.0;
            for (v, acc) in per_vertex.iter_mut().enumerate() {
                let d2: f64 = (0..3)
                    .map(|k| (y[(3 * v + k, s)] - fit[(3 * v + k, s)]).powi(2))
                    .sum();
                ss += d2;
                *acc += d2;
            }
            10.0 * (ss / nv as f64).sqrt()
        })
        .collect();
    let per_vertex_mm = per_vertex
        .iter()
        .map(|e| 10.0 * (e / n.max(1) as f64).sqrt())
        .collect();
    Ok(FitErrors {
        per_target_mm,
        per_vertex_mm,
    })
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Random targets about a random template: the per-target and per-vertex errors are
    /// two sums of the same squared residuals (`V Σ_n e_n² = N Σ_v e_v²`), the mean face
    /// leaves every offset, and a basis that spans the offsets fits them exactly.
    #[test]
    fn per_target_and_per_vertex_errors_share_their_residuals() {
        let mut seed = 0x9e37_79b9_7f4a_7c15u64;
        let mut uniform = || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let (nv, n) = (40, 6);
        let template: Vec<[f64; 3]> = (0..nv).map(|_| [uniform(), uniform(), uniform()]).collect();
        let targets: Vec<Vec<[f64; 3]>> = (0..n)
            .map(|_| template.iter().map(|p| p.map(|x| x + uniform())).collect())
            .collect();
        let basis = Mat::from_fn(3 * nv, 2, |_, _| uniform());
        let e = fit_errors(&template, basis.as_ref(), &targets).unwrap();
        assert_eq!((e.per_target_mm.len(), e.per_vertex_mm.len()), (n, nv));
        let by_target: f64 = e.per_target_mm.iter().map(|x| x * x).sum::<f64>() * nv as f64;
        let by_vertex: f64 = e.per_vertex_mm.iter().map(|x| x * x).sum::<f64>() * n as f64;
        assert!(
            (by_target - by_vertex).abs() < 1e-9 * by_target,
            "{by_target} {by_vertex}"
        );
        assert_eq!(
            e.per_target_mm,
            fit_rms_mm(&template, basis.as_ref(), &targets).unwrap()
        );
        // K = 0: the residual is the offset itself.
        let none = fit_errors(&template, Mat::<f64>::zeros(3 * nv, 0).as_ref(), &targets).unwrap();
        for (s, t) in targets.iter().enumerate() {
            let ss: f64 = t
                .iter()
                .zip(&template)
                .map(|(a, b)| (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>())
                .sum();
            let want = 10.0 * (ss / nv as f64).sqrt();
            assert!((none.per_target_mm[s] - want).abs() < 1e-12 * want);
        }
        // The offsets themselves as the basis: no error left.
        let exact = Mat::from_fn(3 * nv, n, |r, c| {
            targets[c][r / 3][r % 3] - template[r / 3][r % 3]
        });
        let fitted = fit_errors(&template, exact.as_ref(), &targets).unwrap();
        assert!(fitted.per_vertex_mm.iter().all(|&x| x < 1e-9), "{fitted:?}");
    }
}
