//! Small dense linear algebra on faer for the initialisation, the gauge fix and the
//! evaluation: uncentred PCA through the `N × N` Gram matrix and least squares through
//! the normal equations.
//!
//! PCA of `R = [r_1 … r_N]` (`[D, N]`, `D ≫ N`): `RᵀR = Q Λ Qᵀ`, then the top `K`
//! components give `R ≈ Φ A` with `Φ = R Q_K / √N` (so `Φ = U_K Λ_K^{½} / √N`) and
//! `A = √N Q_Kᵀ`, whose rows have unit second moment (`A Aᵀ / N = I`).

use crate::FitError;
use faer::linalg::solvers::Solve;
use faer::{Mat, MatRef, Par, Side};

/// `AᵀB` with faer's GEMM.
pub fn at_b(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Mat<f64> {
    let mut out = Mat::<f64>::zeros(a.ncols(), b.ncols());
    faer::linalg::matmul::matmul(
        out.as_mut(),
        faer::Accum::Replace,
        a.transpose(),
        b,
        1.0,
        Par::rayon(0),
    );
    out
}

/// `AB` with faer's GEMM.
pub fn a_b(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Mat<f64> {
    let mut out = Mat::<f64>::zeros(a.nrows(), b.ncols());
    faer::linalg::matmul::matmul(out.as_mut(), faer::Accum::Replace, a, b, 1.0, Par::rayon(0));
    out
}

/// Uncentred PCA (module docs): `(Φ [D, K], A [K, N])`, components by decreasing variance.
pub fn pca(r: MatRef<'_, f64>, k: usize) -> Result<(Mat<f64>, Mat<f64>), FitError> {
    let n = r.ncols();
    let k = k.min(n);
    let gram = at_b(r, r);
    let eig = gram
        .self_adjoint_eigen(Side::Lower)
        .map_err(|e| FitError::LinAlg(format!("{e:?}")))?;
    let s = eig.S().column_vector();
    let u = eig.U();
    // Eigenvalues ascend: take the last k, largest first.
    let q = Mat::from_fn(n, k, |i, j| u[(i, n - 1 - j)]);
    let lam: Vec<f64> = (0..k).map(|j| s[n - 1 - j].max(0.0)).collect();
    let sqrt_n = (n as f64).sqrt();
    let mut phi = a_b(r, q.as_ref());
    for (j, &l) in lam.iter().enumerate() {
        // R q_j has norm √λ_j; Φ_j = R q_j / √N. A zero eigenvalue leaves a zero column.
        if l <= 0.0 {
            phi.col_mut(j).fill(0.0);
        }
        for x in phi.col_mut(j).iter_mut() {
            *x /= sqrt_n;
        }
    }
    let a = Mat::from_fn(k, n, |i, j| sqrt_n * q[(j, i)]);
    Ok((phi, a))
}

/// Least squares `argmin_C ‖Y − B C‖² + ridge‖C‖²` for `B [D, M]`, `Y [D, N]` → `[M, N]`.
pub fn lstsq(b: MatRef<'_, f64>, y: MatRef<'_, f64>, ridge: f64) -> Result<Mat<f64>, FitError> {
    let m = b.ncols();
    if m == 0 {
        return Ok(Mat::zeros(0, y.ncols()));
    }
    let mut btb = at_b(b, b);
    let scale = (0..m)
        .map(|i| btb[(i, i)])
        .fold(0.0f64, f64::max)
        .max(1e-300);
    for i in 0..m {
        btb[(i, i)] += ridge + 1e-12 * scale;
    }
    let bty = at_b(b, y);
    let llt = btb
        .llt(Side::Lower)
        .map_err(|e| FitError::LinAlg(format!("normal equations: {e:?}")))?;
    Ok(llt.solve(&bty))
}
