//! Our EM against scikit-learn's `GaussianMixture` (scripts/sklearn_gmm.py) on the same
//! data: best-of-n_init mean log-likelihood per sample must agree within 1e-3 nats.
//!
//! The data are well separated so that both implementations find the global optimum from
//! their (different) random k-means++ seeds; EM only finds local optima, so on overlapping
//! clusters the two could legitimately disagree.
//!
//! Needs Python with scikit-learn (`scripts/setup-python.sh`); set FACEFIT_SKIP_SKLEARN=1
//! to skip where it is not installed.

mod support;

use facefit_sampler::{CovarianceType, GmmConfig, fit};

fn compare(n: usize, dim: usize, n_comp: usize, covariance_type: CovarianceType, n_init: usize) {
    let Some(python) = support::python_with_sklearn() else {
        if support::skip_sklearn() {
            return;
        }
        panic!(
            "no Python with scikit-learn (tried $FACEFIT_PYTHON and .venv/bin/python): run \
             `scripts/setup-python.sh`, or set FACEFIT_SKIP_SKLEARN=1 to skip this test"
        );
    };
    let (x, _) = support::mixture_data(n, dim, n_comp, 4.0, 2024);
    let dir = tempfile::tempdir().unwrap();
    let npy = dir.path().join("x.npy");
    support::write_npy(&npy, &x);
    let config = GmmConfig {
        n_components: n_comp,
        covariance_type,
        n_init,
        seed: 0,
        ..GmmConfig::default()
    };
    let (_, ours) = fit(x.as_ref(), &config).unwrap();
    let theirs = support::run_sklearn(&python, &npy, &config, 0);
    let diff = (ours.mean_log_likelihood - theirs.mean_log_likelihood).abs();
    assert!(
        diff < 1e-3,
        "N={n} D={dim} C={n_comp} {covariance_type:?}: ours {} (n_iter {}), sklearn {} {} (n_iter {}): |Δ| = {diff}",
        ours.mean_log_likelihood,
        ours.n_iter,
        theirs.sklearn_version,
        theirs.mean_log_likelihood,
        theirs.n_iter
    );
}

#[test]
fn small_mixture_matches_sklearn_full() {
    compare(2_000, 3, 3, CovarianceType::Full, 3);
}

#[test]
fn small_mixture_matches_sklearn_diag() {
    compare(2_000, 3, 3, CovarianceType::Diag, 3);
}

#[test]
fn large_mixture_matches_sklearn_full() {
    compare(100_000, 53, 8, CovarianceType::Full, 2);
}

#[test]
fn large_mixture_matches_sklearn_diag() {
    compare(100_000, 53, 8, CovarianceType::Diag, 2);
}
