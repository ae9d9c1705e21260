//! EM on the reference prior problem: 100,000 samples × 53 dimensions, 8 full-covariance
//! components (a synthetic well-separated mixture), timed per iteration and to
//! convergence, with scikit-learn's `GaussianMixture` run on the same data in the same
//! run (scripts/sklearn_gmm.py; skipped with a note when no Python with scikit-learn is
//! found, see scripts/setup-python.sh).
//!
//! Run: `cargo bench -p facefit-sampler --bench gmm`

#![allow(clippy::print_stdout)] // A benchmark's report is its output.

#[path = "../tests/support/mod.rs"]
mod support;

use std::sync::OnceLock;

use facefit_sampler::{CovarianceType, GaussianMixture, GmmConfig, em_step, fit};
use faer::Mat;

const N: usize = 100_000;
const DIM: usize = 53;
const N_COMP: usize = 8;

fn config() -> GmmConfig {
    GmmConfig {
        n_components: N_COMP,
        covariance_type: CovarianceType::Full,
        n_init: 1,
        seed: 0,
        ..GmmConfig::default()
    }
}

fn data() -> &'static Mat<f64> {
    static DATA: OnceLock<Mat<f64>> = OnceLock::new();
    DATA.get_or_init(|| support::mixture_data(N, DIM, N_COMP, 4.0, 2024).0)
}

fn fitted() -> &'static GaussianMixture {
    static FIT: OnceLock<GaussianMixture> = OnceLock::new();
    FIT.get_or_init(|| fit(data().as_ref(), &config()).expect("fit").0)
}

/// One EM iteration (E-step + M-step) from the fitted mixture.
#[divan::bench(sample_count = 10, sample_size = 1)]
fn em_iteration_100k_53d_8full() -> f64 {
    em_step(data().as_ref(), fitted(), 1e-6).expect("em step").1
}

/// A whole fit: k-means initialisation and EM to convergence (tol 1e-3).
#[divan::bench(sample_count = 3, sample_size = 1)]
fn fit_to_convergence_100k_53d_8full() -> f64 {
    fit(data().as_ref(), &config())
        .expect("fit")
        .1
        .mean_log_likelihood
}

fn main() {
    let x = data();
    let (_, ours) = fit(x.as_ref(), &config()).expect("fit");
    println!(
        "facefit EM  N={N} D={DIM} C={N_COMP} full: mean log-lik {:.6}, n_iter {}, \
         init {:.3} s, EM {:.3} s ({:.1} ms/iteration), threads {}",
        ours.mean_log_likelihood,
        ours.n_iter,
        ours.init_seconds,
        ours.em_seconds,
        1e3 * ours.seconds_per_iteration(),
        rayon::current_num_threads(),
    );
    match support::python_with_sklearn() {
        Some(python) => {
            let dir = tempfile::tempdir().expect("tempdir");
            let npy = dir.path().join("x.npy");
            support::write_npy(&npy, x);
            let theirs = support::run_sklearn(&python, &npy, &config(), 3);
            println!(
                "sklearn {}  same data: mean log-lik {:.6}, n_iter {}, fit {:.3} s, \
                 {:.1} ms/iteration (E+M, timed after the fit)",
                theirs.sklearn_version,
                theirs.mean_log_likelihood,
                theirs.n_iter,
                theirs.fit_seconds,
                1e3 * theirs.seconds_per_iteration.unwrap_or(f64::NAN),
            );
            println!(
                "|Δ mean log-lik| = {:.2e} nats",
                (ours.mean_log_likelihood - theirs.mean_log_likelihood).abs()
            );
        }
        None => {
            println!("sklearn: skipped (no Python with scikit-learn; run scripts/setup-python.sh)")
        }
    }
    divan::main();
}
