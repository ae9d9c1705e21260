//! Synthetic mixture data shared by the integration tests and the benchmarks.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;

use npyz::WriterBuilder;

use faer::Mat;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// Ground truth of a synthetic mixture.
pub struct Truth {
    pub weights: Vec<f64>,
    /// [C][D]
    pub means: Vec<Vec<f64>>,
    /// [C] lower Cholesky factors, [D][D] each.
    pub chol: Vec<Vec<Vec<f64>>>,
}

/// N samples [N, D] from a C-component full-covariance mixture whose means are
/// N(0, separation² I): for D = 53 and separation 4 the means are ≈ 41 units apart while
/// each component's spread is ≈ 1 per direction, so the global optimum is unambiguous.
/// Covariances are ½AAᵀ + ½I with A_ij ~ N(0, 1/D) (eigenvalues in ≈ [0.5, 2.5]); weights
/// are ∝ 1 + U(0, 1).
pub fn mixture_data(
    n: usize,
    dim: usize,
    n_comp: usize,
    separation: f64,
    seed: u64,
) -> (Mat<f64>, Truth) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let raw: Vec<f64> = (0..n_comp).map(|_| 1.0 + rng.random::<f64>()).collect();
    let total: f64 = raw.iter().sum();
    let weights: Vec<f64> = raw.iter().map(|w| w / total).collect();
    let means: Vec<Vec<f64>> = (0..n_comp)
        .map(|_| {
            (0..dim)
                .map(|_| separation * rng.sample::<f64, _>(StandardNormal))
                .collect()
        })
        .collect();
    let chol: Vec<Vec<Vec<f64>>> = (0..n_comp)
        .map(|_| {
            let a = Mat::from_fn(dim, dim, |_, _| {
                rng.sample::<f64, _>(StandardNormal) / (dim as f64).sqrt()
            });
            let cov = Mat::from_fn(dim, dim, |i, j| {
                let s: f64 = (0..dim).map(|k| a[(i, k)] * a[(j, k)]).sum();
                0.5 * s + if i == j { 0.5 } else { 0.0 }
            });
            let llt = cov.llt(faer::Side::Lower).expect("SPD by construction");
            let l = llt.L();
            (0..dim)
                .map(|i| {
                    (0..dim)
                        .map(|j| if j <= i { l[(i, j)] } else { 0.0 })
                        .collect()
                })
                .collect()
        })
        .collect();
    let mut cumulative = Vec::new();
    let mut acc = 0.0;
    for w in &weights {
        acc += w;
        cumulative.push(acc);
    }
    let mut x = Mat::<f64>::zeros(n, dim);
    let mut z = vec![0.0; dim];
    for i in 0..n {
        let u: f64 = rng.random();
        let c = cumulative.partition_point(|&w| w <= u).min(n_comp - 1);
        for v in z.iter_mut() {
            *v = rng.sample(StandardNormal);
        }
        for r in 0..dim {
            let lz: f64 = (0..=r).map(|k| chol[c][r][k] * z[k]).sum();
            x[(i, r)] = means[c][r] + lz;
        }
    }
    (
        x,
        Truth {
            weights,
            means,
            chol,
        },
    )
}

/// Writes `x` as a C-order float64 .npy file.
pub fn write_npy(path: &Path, x: &Mat<f64>) {
    let file = std::io::BufWriter::new(std::fs::File::create(path).expect("create .npy"));
    let mut writer = npyz::WriteOptions::<f64>::new()
        .default_dtype()
        .shape(&[x.nrows() as u64, x.ncols() as u64])
        .writer(file)
        .begin_nd()
        .expect("npy header");
    for i in 0..x.nrows() {
        for j in 0..x.ncols() {
            writer.push(&x[(i, j)]).expect("npy write");
        }
    }
    writer.finish().expect("npy finish");
}

/// The workspace root (two levels above this crate).
pub fn workspace_root() -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    // Canonical, so that a venv interpreter finds its pyvenv.cfg beside it.
    root.canonicalize().unwrap_or(root)
}

/// The Python interpreter for oracle scripts: `FACEFIT_PYTHON`, else the project venv.
/// Returns `None` when neither has scikit-learn.
pub fn python_with_sklearn() -> Option<PathBuf> {
    facefit_testdata::python_with("sklearn, numpy")
}

/// Whether the sklearn oracle may be skipped (`FACEFIT_SKIP_SKLEARN=1`).
pub fn skip_sklearn() -> bool {
    std::env::var("FACEFIT_SKIP_SKLEARN").is_ok_and(|v| v == "1")
}

/// Result of `scripts/sklearn_gmm.py`.
#[derive(Debug, serde::Deserialize)]
pub struct SklearnFit {
    pub mean_log_likelihood: f64,
    pub lower_bound: f64,
    pub n_iter: usize,
    pub converged: bool,
    pub fit_seconds: f64,
    pub seconds_per_iteration: Option<f64>,
    pub sklearn_version: String,
}

/// Runs the sklearn reference fit on `npy`.
pub fn run_sklearn(
    python: &Path,
    npy: &Path,
    config: &facefit_sampler::GmmConfig,
    timing_iterations: usize,
) -> SklearnFit {
    let script = workspace_root().join("scripts/sklearn_gmm.py");
    let out = Command::new(python)
        .arg(&script)
        .arg(npy)
        .args(["--n-components", &config.n_components.to_string()])
        .args(["--covariance-type", config.covariance_type.as_str()])
        .args(["--n-init", &config.n_init.to_string()])
        .args(["--reg-covar", &config.reg_covar.to_string()])
        .args(["--tol", &config.tol.to_string()])
        .args(["--max-iter", &config.max_iter.to_string()])
        .args(["--seed", &config.seed.to_string()])
        .args(["--timing-iterations", &timing_iterations.to_string()])
        .output()
        .expect("run sklearn_gmm.py");
    assert!(
        out.status.success(),
        "sklearn_gmm.py failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("sklearn_gmm.py prints JSON")
}
