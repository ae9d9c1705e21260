//! The gauge fix: `Φ A` is all the data determine, so any invertible `M` gives the same
//! fit with `Φ' = Φ M⁻¹`, `A' = M A`. We choose `M` so that the training coefficients are
//! decorrelated with unit variance and the components are ordered by variance:
//! with `C = cov(A) = Q D Qᵀ`, whiten `Ã = D^{-½} Qᵀ A`, `Φ̃ = Φ Q D^{½}`; then with
//! `Φ̃ᵀΦ̃ = P Λ Pᵀ` (Λ descending) rotate `Φ' = Φ̃ P`, `A' = Pᵀ Ã`. `P` is orthogonal, so
//! `cov(A') = I` still, the columns of `Φ'` are orthogonal and `‖φ'_k‖² = λ_k` is the
//! variance (cm²) that component `k` explains.

use crate::FitError;
use crate::linalg::{a_b, at_b};
use faer::{Mat, MatRef, Side};

/// Re-expresses `(Φ [D, K], A [K, N])` in the gauge of the module docs.
pub fn fix_gauge(
    phi: MatRef<'_, f64>,
    a: MatRef<'_, f64>,
) -> Result<(Mat<f64>, Mat<f64>), FitError> {
    let (k, n) = (a.nrows(), a.ncols());
    let mean: Vec<f64> = (0..k)
        .map(|i| (0..n).map(|j| a[(i, j)]).sum::<f64>() / n as f64)
        .collect();
    let c = Mat::from_fn(k, k, |i, j| {
        (0..n)
            .map(|s| (a[(i, s)] - mean[i]) * (a[(j, s)] - mean[j]))
            .sum::<f64>()
            / (n as f64 - 1.0).max(1.0)
    });
    let eig = c
        .self_adjoint_eigen(Side::Lower)
        .map_err(|e| FitError::LinAlg(format!("{e:?}")))?;
    let d = eig.S().column_vector();
    let q = eig.U();
    let floor = 1e-12 * (0..k).map(|i| d[i]).fold(0.0f64, f64::max).max(1e-300);
    let sd: Vec<f64> = (0..k).map(|i| d[i].max(floor).sqrt()).collect();
    // M = D^{-½} Qᵀ, M⁻¹ = Q D^{½}.
    let m = Mat::from_fn(k, k, |i, j| q[(j, i)] / sd[i]);
    let m_inv = Mat::from_fn(k, k, |i, j| q[(i, j)] * sd[j]);
    let phi_w = a_b(phi, m_inv.as_ref());
    let a_w = a_b(m.as_ref(), a);
    let g = at_b(phi_w.as_ref(), phi_w.as_ref());
    let eig = g
        .self_adjoint_eigen(Side::Lower)
        .map_err(|e| FitError::LinAlg(format!("{e:?}")))?;
    let u = eig.U();
    let p = Mat::from_fn(k, k, |i, j| u[(i, k - 1 - j)]);
    let phi_out = a_b(phi_w.as_ref(), p.as_ref());
    let a_out = at_b(p.as_ref(), a_w.as_ref());
    Ok((phi_out, a_out))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gauge_keeps_the_product_and_whitens_coefficients() {
        let (d, k, n) = (30, 4, 50);
        let mut s = 12345u64;
        let mut rnd = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) - 0.5
        };
        let phi = Mat::from_fn(d, k, |_, _| rnd());
        let a = Mat::from_fn(k, n, |i, _| rnd() * (i + 1) as f64 + 0.3);
        let (p2, a2) = fix_gauge(phi.as_ref(), a.as_ref()).unwrap();
        let before = a_b(phi.as_ref(), a.as_ref());
        let after = a_b(p2.as_ref(), a2.as_ref());
        for i in 0..d {
            for j in 0..n {
                assert!((before[(i, j)] - after[(i, j)]).abs() < 1e-10);
            }
        }
        for i in 0..k {
            let mi: f64 = (0..n).map(|s| a2[(i, s)]).sum::<f64>() / n as f64;
            for j in 0..k {
                let mj: f64 = (0..n).map(|s| a2[(j, s)]).sum::<f64>() / n as f64;
                let c: f64 = (0..n)
                    .map(|s| (a2[(i, s)] - mi) * (a2[(j, s)] - mj))
                    .sum::<f64>()
                    / (n - 1) as f64;
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((c - want).abs() < 1e-10, "cov[{i},{j}] = {c}");
            }
        }
        let norms: Vec<f64> = (0..k)
            .map(|j| p2.col(j).iter().map(|x| x * x).sum())
            .collect();
        assert!(
            norms.windows(2).all(|w| w[0] >= w[1]),
            "ordered by variance: {norms:?}"
        );
    }
}
