//! `IdentityPrior::expected_square_norm`, the mean of `‖Φα‖²` over the prior's draws, against
//! the average over draws from `PriorSampler` (full and diagonal components, a σ other than
//! 1) and against the closed form of N(0, I).

use facefit_sampler::{CovarianceMatrix, IdentityPrior, PriorComponent, PriorSampler};
use faer::Mat;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// `‖Φα‖²` for `Φ` `[R, K]`.
fn square_norm(phi: &Mat<f64>, alpha: &[f64]) -> f64 {
    (0..phi.nrows())
        .map(|r| {
            (0..phi.ncols())
                .map(|k| phi[(r, k)] * alpha[k])
                .sum::<f64>()
                .powi(2)
        })
        .sum()
}

#[test]
fn expected_square_norm_is_the_mean_over_draws() {
    let (rows, k) = (30, 4);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for trial in 0..4 {
        let phi = Mat::from_fn(rows, k, |_, _| rng.random::<f64>() - 0.5);
        let gram = phi.transpose() * &phi;
        // A full component Σ = A Aᵀ + 0.1 I and a diagonal one (stored full: a prior's
        // components share one covariance type; the test below has the Diag form), with
        // nonzero means.
        let a = Mat::from_fn(k, k, |_, _| rng.random::<f64>() - 0.5);
        let full: Vec<Vec<f64>> = (0..k)
            .map(|i| {
                (0..k)
                    .map(|j| {
                        (0..k).map(|m| a[(i, m)] * a[(j, m)]).sum::<f64>()
                            + if i == j { 0.1 } else { 0.0 }
                    })
                    .collect()
            })
            .collect();
        let mean = |rng: &mut ChaCha8Rng| (0..k).map(|_| 2.0 * rng.random::<f64>() - 1.0).collect();
        let mut prior = IdentityPrior::standard_normal(k);
        prior.covariance_type = facefit_sampler::CovarianceType::Full;
        let diag: Vec<f64> = (0..k).map(|_| 0.2 + rng.random::<f64>()).collect();
        prior.components = vec![
            PriorComponent {
                weight: 0.3,
                mean: mean(&mut rng),
                covariance: CovarianceMatrix::Full(full),
            },
            PriorComponent {
                weight: 0.7,
                mean: mean(&mut rng),
                covariance: CovarianceMatrix::Full(
                    (0..k)
                        .map(|i| (0..k).map(|j| if i == j { diag[i] } else { 0.0 }).collect())
                        .collect(),
                ),
            },
        ];
        let sigma = 0.6 + 0.2 * trial as f64;
        let want = prior.expected_square_norm(gram.as_ref(), sigma);
        let sampler = PriorSampler::new(&prior)
            .unwrap()
            .with_sigma(sigma)
            .unwrap();
        let n = 200_000;
        let got = (0..n)
            .map(|_| square_norm(&phi, &sampler.sample(&mut rng)))
            .sum::<f64>()
            / f64::from(n);
        assert!(
            (got - want).abs() <= 0.02 * want,
            "trial {trial}: mean over draws {got}, formula {want}"
        );
    }
}

#[test]
fn standard_normal_gives_the_squared_frobenius_norm() {
    let (rows, k) = (12, 5);
    let phi = Mat::from_fn(rows, k, |r, c| ((r * 7 + c * 3) % 11) as f64 - 5.0);
    let gram = phi.transpose() * &phi;
    let frobenius: f64 = (0..rows)
        .flat_map(|r| (0..k).map(move |c| (r, c)))
        .map(|(r, c)| phi[(r, c)].powi(2))
        .sum();
    let prior = IdentityPrior::standard_normal(k);
    for sigma in [0.5, 1.0, 2.0] {
        let got = prior.expected_square_norm(gram.as_ref(), sigma);
        let want = sigma * sigma * frobenius;
        assert!(
            (got - want).abs() <= 1e-12 * want,
            "σ {sigma}: {got} vs {want}"
        );
    }
    // A σ whose square overflows: infinite, not NaN.
    assert_eq!(
        prior.expected_square_norm(gram.as_ref(), 1e200),
        f64::INFINITY
    );
}
