//! Gaussian mixtures fitted by expectation-maximisation: the identity prior of the seed
//! (§ "identity prior"), p(α) = Σ_c w_c N(α; μ_c, Σ_c).
//!
//! The algorithm follows scikit-learn's `GaussianMixture` step for step so that the two
//! reach the same optimum on the same data:
//! - initialisation: k-means (greedy k-means++ seeding, then Lloyd iterations) gives hard
//!   responsibilities, from which one M-step gives the starting parameters
//!   ([`InitMethod::KMeans`], sklearn's `init_params="kmeans"`); or the k-means++ seeds
//!   alone ([`InitMethod::KMeansPlusPlus`], sklearn's `"k-means++"`);
//! - E-step: log r_nc = log w_c + log N(x_n; μ_c, Σ_c) − logsumexp_c(…), with
//!   log N = −½(D log 2π + ‖(x − μ)ᵀ P_c‖²) + Σ_j log P_c,jj where P_c = L_c⁻ᵀ and
//!   Σ_c = L_c L_cᵀ (Cholesky); for the whole sample block this is one GEMM X·[P_1 … P_C];
//! - M-step: N_c = Σ_n r_nc + 10ε, μ_c = Σ_n r_nc x_n / N_c,
//!   Σ_c = Σ_n r_nc (x_n − μ_c)(x_n − μ_c)ᵀ / N_c + reg_covar·I, w_c = N_c / N;
//! - the lower bound is the mean log-likelihood per sample before each M-step; EM stops
//!   when it changes by less than `tol`, or after `max_iter` iterations; of `n_init`
//!   restarts the one with the largest final lower bound wins;
//! - unlike sklearn, a fit needs [`min_samples_per_component`] per component (full: more
//!   than D, diag: 2), and a restart that ends with a component holding fewer effective
//!   samples Σ_n r_nc, or with its spread collapsed onto the `reg_covar` floor, is kept only
//!   when no restart is healthy, and then refused ([`DegenerateComponent`]); BIC selection
//!   never chooses such a fit.
//!
//! Samples are processed in blocks of rows in parallel (rayon); each block does its
//! dense work as faer GEMMs, so the N×D×C products run near the machine's peak.

use std::ops::RangeInclusive;
use std::time::Instant;

use faer::linalg::matmul::matmul;
use faer::linalg::matmul::triangular::{self, BlockStructure};
use faer::{Accum, Mat, MatRef, Par, Side};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Result, SamplerError};
use crate::prior::{CovarianceMatrix, IdentityPrior, PriorComponent, PriorFitSummary};

/// Rows per parallel work item. 128 rows × (C·D ≤ 512) f64 keeps the block's GEMM output
/// in L2.
const BLOCK_ROWS: usize = 128;

/// A component's own variance along a direction (its covariance less the `reg_covar` floor)
/// at or below this fraction of the floor counts as collapsed: along that direction the
/// component's spread is the floor's, not its samples'.
const COLLAPSE_FRACTION: f64 = 1e-2;

/// Responsibilities are soft, so a component's effective sample count Σ_n r_nc is checked
/// against the minimum less this slack: one holding the minimum to within half a sample
/// passes.
const EFFECTIVE_SAMPLE_SLACK: f64 = 0.5;

/// Shape of each component's covariance.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CovarianceType {
    /// A full symmetric positive-definite D×D matrix per component.
    Full,
    /// A diagonal matrix (D variances) per component.
    Diag,
}

impl CovarianceType {
    /// sklearn's name of the type (`"full"`, `"diag"`).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Full => "full",
            Self::Diag => "diag",
        }
    }
}

/// How EM's starting parameters are chosen.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum InitMethod {
    /// k-means (k-means++ seeding + Lloyd iterations to convergence) labels as hard
    /// responsibilities; sklearn's default `init_params="kmeans"`.
    KMeans,
    /// The k-means++ seeds alone as the component means (sklearn's `"k-means++"`).
    KMeansPlusPlus,
}

/// The fewest samples one component needs: more than D (that is, D + 1) for a full
/// covariance, since fewer span at most a (D − 1)-dimensional subspace and leave the
/// covariance singular but for the floor; 2 for a diagonal one, since one sample has no
/// spread.
pub fn min_samples_per_component(covariance_type: CovarianceType, dim: usize) -> usize {
    match covariance_type {
        CovarianceType::Full => dim + 1,
        CovarianceType::Diag => 2,
    }
}

/// The most components that `n` samples in `dim` dimensions support, each holding
/// [`min_samples_per_component`] on average: ⌊n / min⌋ (0: not even one).
pub fn max_supported_components(n: usize, dim: usize, covariance_type: CovarianceType) -> usize {
    n / min_samples_per_component(covariance_type, dim)
}

/// A component that EM left too thin to serve in a prior: it holds fewer effective samples
/// (Σ_n r_nc) than its covariance needs ([`min_samples_per_component`]), or its own spread
/// along some direction has collapsed onto the `reg_covar` floor, where the data themselves
/// spread more. Drawn from, such a component gives near-copies of one identity.
#[derive(Clone, Debug, PartialEq)]
pub struct DegenerateComponent {
    /// Index c of the component, as `components[c]` of the prior it would have become.
    pub component: usize,
    /// Number of components C of the fit.
    pub n_components: usize,
    /// Covariance shape of the fit.
    pub covariance_type: CovarianceType,
    /// Σ_n r_nc: the samples the component holds after EM.
    pub effective_samples: f64,
    /// The samples a component of this shape needs.
    pub min_samples: usize,
    /// The component's own smallest variance (its covariance less the floor), squared data
    /// units: along coefficient [`Self::smallest_variance_dimension`] (diag) or along its
    /// covariance's least eigenvector (full).
    pub smallest_variance: f64,
    /// The coefficient of the smallest variance (diag); `None` for full covariances.
    pub smallest_variance_dimension: Option<usize>,
    /// Whether that variance is at the floor (≤ 1% of `reg_covar`).
    pub collapsed: bool,
    /// The covariance floor of the fit.
    pub reg_covar: f64,
    /// How many of the C components are degenerate; this one holds the fewest samples.
    pub n_degenerate: usize,
}

impl DegenerateComponent {
    /// Whether the component holds fewer effective samples than it needs.
    pub fn too_few_samples(&self) -> bool {
        self.effective_samples < self.min_samples as f64 - EFFECTIVE_SAMPLE_SLACK
    }

    /// A one-line reason, for tables:
    /// `components[2]: 1.0 samples (needs 2), variance at the floor`.
    pub fn summary(&self) -> String {
        let mut parts = Vec::new();
        if self.too_few_samples() {
            parts.push(format!(
                "{:.1} samples (needs {})",
                self.effective_samples, self.min_samples
            ));
        }
        if self.collapsed {
            parts.push("variance at the floor".to_string());
        }
        format!("components[{}]: {}", self.component, parts.join(", "))
    }
}

impl std::fmt::Display for DegenerateComponent {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "components[{}] of {} holds {:.2} effective samples (Σ_n r_nc)",
            self.component, self.n_components, self.effective_samples
        )?;
        if self.too_few_samples() {
            match self.covariance_type {
                CovarianceType::Full => write!(
                    f,
                    ", fewer than the {} a full covariance in {} dimensions needs (more than D)",
                    self.min_samples,
                    self.min_samples - 1
                )?,
                CovarianceType::Diag => write!(
                    f,
                    ", fewer than the {} a diagonal covariance needs",
                    self.min_samples
                )?,
            }
        }
        if self.collapsed {
            let along = match self.smallest_variance_dimension {
                Some(j) => format!("its variance along coefficient {j}"),
                None => "its covariance's smallest eigenvalue".to_string(),
            };
            write!(
                f,
                "; {along} is {:.3e}: the covariance floor reg_covar = {:e} plus {:.1e} from its \
                 samples",
                self.reg_covar + self.smallest_variance,
                self.reg_covar,
                self.smallest_variance
            )?;
        }
        if self.n_degenerate > 1 {
            write!(f, " ({} more component(s) likewise)", self.n_degenerate - 1)?;
        }
        write!(
            f,
            "; such a component draws near-copies of one identity: fit fewer components or more \
             samples"
        )
    }
}

/// Settings of an EM fit. Defaults are scikit-learn's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GmmConfig {
    /// Number of mixture components C (≥ 1).
    pub n_components: usize,
    /// Covariance shape (default full).
    pub covariance_type: CovarianceType,
    /// Number of restarts; the one with the best final lower bound is kept (default 1).
    pub n_init: usize,
    /// EM iteration cap per restart (default 100).
    pub max_iter: usize,
    /// Convergence threshold on the change of the mean log-likelihood per sample, nats
    /// (default 1e-3).
    pub tol: f64,
    /// Added to every covariance diagonal, in the data's squared units (default 1e-6).
    pub reg_covar: f64,
    /// Initialisation (default k-means).
    pub init: InitMethod,
    /// Lloyd iteration cap of the k-means initialisation (default 300).
    pub kmeans_max_iter: usize,
    /// k-means stops when the summed squared centre shift falls below this fraction of
    /// the mean per-feature variance (default 1e-4, sklearn's `tol`).
    pub kmeans_tol: f64,
    /// Seed of the ChaCha8 stream used by the initialisation.
    pub seed: u64,
}

impl Default for GmmConfig {
    fn default() -> Self {
        Self {
            n_components: 1,
            covariance_type: CovarianceType::Full,
            n_init: 1,
            max_iter: 100,
            tol: 1e-3,
            reg_covar: 1e-6,
            init: InitMethod::KMeans,
            kmeans_max_iter: 300,
            kmeans_tol: 1e-4,
            seed: 0,
        }
    }
}

/// Covariances of all components.
#[derive(Clone, Debug, PartialEq)]
pub enum Covariances {
    /// C matrices, each [D, D].
    Full(Vec<Mat<f64>>),
    /// [C, D] variances.
    Diag(Mat<f64>),
}

impl Covariances {
    /// The covariance type.
    pub fn covariance_type(&self) -> CovarianceType {
        match self {
            Self::Full(_) => CovarianceType::Full,
            Self::Diag(_) => CovarianceType::Diag,
        }
    }
}

/// A fitted mixture: p(x) = Σ_c w_c N(x; μ_c, Σ_c).
#[derive(Clone, Debug, PartialEq)]
pub struct GaussianMixture {
    /// `[C]` mixing weights, summing to 1.
    pub weights: Vec<f64>,
    /// [C, D] component means, in the data's units.
    pub means: Mat<f64>,
    /// Component covariances, in the data's squared units.
    pub covariances: Covariances,
}

/// What a fit did, for logs and benchmarks.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FitReport {
    /// Per restart, the lower bound (mean log-likelihood per sample, nats, of the
    /// parameters before each M-step) after each EM iteration.
    pub lower_bounds: Vec<Vec<f64>>,
    /// Index of the restart that was kept.
    pub best_init: usize,
    /// EM iterations of the kept restart.
    pub n_iter: usize,
    /// Whether the kept restart met `tol` before `max_iter`.
    pub converged: bool,
    /// Final lower bound of the kept restart, nats per sample.
    pub lower_bound: f64,
    /// Mean log-likelihood per sample of the returned mixture on the fitted data, nats
    /// (sklearn's `score(X)`).
    pub mean_log_likelihood: f64,
    /// Wall time of all initialisations (k-means), seconds.
    pub init_seconds: f64,
    /// Wall time of all EM iterations of all restarts, seconds.
    pub em_seconds: f64,
    /// EM iterations summed over restarts.
    pub total_iterations: usize,
}

impl FitReport {
    /// Mean wall time of one EM iteration (E-step + M-step), seconds.
    pub fn seconds_per_iteration(&self) -> f64 {
        self.em_seconds / self.total_iterations.max(1) as f64
    }
}

/// Precomputed per-component quantities for log-densities.
enum Precisions {
    /// `factors` is [D, C·D] = [P_1 … P_C] with P_c = L_c⁻ᵀ (upper triangular);
    /// `offsets` is [C, C·D] flattened: μ_cᵀ P_c, i.e. [C·D].
    Full {
        factors: Mat<f64>,
        offsets: Vec<f64>,
        log_det: Vec<f64>,
    },
    /// `precisions` [C, D] = 1/σ²; `sqrt_precisions` [C, D].
    Diag {
        precisions: Mat<f64>,
        log_det: Vec<f64>,
    },
}

impl Precisions {
    fn new(means: MatRef<'_, f64>, covariances: &Covariances) -> Result<Self> {
        let (n_comp, dim) = (means.nrows(), means.ncols());
        match covariances {
            Covariances::Full(covs) => {
                let mut factors = Mat::<f64>::zeros(dim, n_comp * dim);
                let mut offsets = vec![0.0; n_comp * dim];
                let mut log_det = vec![0.0; n_comp];
                for (c, cov) in covs.iter().enumerate() {
                    let llt = cov.llt(Side::Lower).map_err(|_| {
                        SamplerError::Fit(format!(
                            "component {c}: covariance is not positive definite (ill-defined \
                             empirical covariance); use fewer components, a larger reg_covar, \
                             or rescale the data"
                        ))
                    })?;
                    let l = llt.L();
                    let mut l_inv = Mat::<f64>::zeros(dim, dim);
                    faer::linalg::triangular_inverse::invert_lower_triangular(
                        l_inv.as_mut(),
                        l,
                        Par::Seq,
                    );
                    let mut block = factors.as_mut().submatrix_mut(0, c * dim, dim, dim);
                    block.copy_from(l_inv.transpose());
                    log_det[c] = -(0..dim).map(|j| l[(j, j)].ln()).sum::<f64>();
                    for j in 0..dim {
                        // (μᵀP)_j = Σ_i μ_i P_ij, P upper triangular.
                        offsets[c * dim + j] = (0..=j).map(|i| means[(c, i)] * block[(i, j)]).sum();
                    }
                }
                Ok(Self::Full {
                    factors,
                    offsets,
                    log_det,
                })
            }
            Covariances::Diag(vars) => {
                let mut precisions = Mat::<f64>::zeros(n_comp, dim);
                let mut log_det = vec![0.0; n_comp];
                for c in 0..n_comp {
                    for j in 0..dim {
                        let v = vars[(c, j)];
                        if !(v > 0.0 && v.is_finite()) {
                            return Err(SamplerError::Fit(format!(
                                "component {c}: variance {j} is {v}, not positive; use fewer \
                                 components, a larger reg_covar, or rescale the data"
                            )));
                        }
                        precisions[(c, j)] = 1.0 / v;
                        log_det[c] -= 0.5 * v.ln();
                    }
                }
                Ok(Self::Diag {
                    precisions,
                    log_det,
                })
            }
        }
    }
}

fn col_slice<'a>(m: MatRef<'a, f64>, j: usize) -> &'a [f64] {
    m.col(j)
        .try_as_col_major()
        .expect("owned matrices are column major")
        .as_slice()
}

/// For a block of rows, writes log w_c + log N(x_n; μ_c, Σ_c) into `out` ([nb, C] row-major).
fn weighted_log_prob_block(
    x: MatRef<'_, f64>,
    log_weights: &[f64],
    means: MatRef<'_, f64>,
    prec: &Precisions,
    out: &mut [f64],
) {
    let (nb, dim) = (x.nrows(), x.ncols());
    let n_comp = log_weights.len();
    let half_log_2pi_d = 0.5 * dim as f64 * (2.0 * std::f64::consts::PI).ln();
    let mut sq = vec![0.0; n_comp * nb];
    match prec {
        Precisions::Full {
            factors,
            offsets,
            log_det,
        } => {
            let mut y = Mat::<f64>::zeros(nb, n_comp * dim);
            for c in 0..n_comp {
                // Y_c = X_b P_c, P_c upper triangular: the triangular kernel halves the work.
                triangular::matmul(
                    y.as_mut().submatrix_mut(0, c * dim, nb, dim),
                    BlockStructure::Rectangular,
                    Accum::Replace,
                    x,
                    BlockStructure::Rectangular,
                    factors.as_ref().submatrix(0, c * dim, dim, dim),
                    BlockStructure::TriangularUpper,
                    1.0,
                    Par::Seq,
                );
            }
            for c in 0..n_comp {
                let acc = &mut sq[c * nb..(c + 1) * nb];
                for j in 0..dim {
                    let col = col_slice(y.as_ref(), c * dim + j);
                    let off = offsets[c * dim + j];
                    for (a, &v) in acc.iter_mut().zip(col) {
                        let t = v - off;
                        *a += t * t;
                    }
                }
                let k = log_weights[c] + log_det[c] - half_log_2pi_d;
                for (i, &s) in acc.iter().enumerate() {
                    out[i * n_comp + c] = k - 0.5 * s;
                }
            }
        }
        Precisions::Diag {
            precisions,
            log_det,
        } => {
            for c in 0..n_comp {
                let acc = &mut sq[c * nb..(c + 1) * nb];
                for j in 0..dim {
                    let col = x.col(j);
                    let (mu, p) = (means[(c, j)], precisions[(c, j)]);
                    for (i, a) in acc.iter_mut().enumerate() {
                        let t = col[i] - mu;
                        *a += t * t * p;
                    }
                }
                let k = log_weights[c] + log_det[c] - half_log_2pi_d;
                for (i, &s) in acc.iter().enumerate() {
                    out[i * n_comp + c] = k - 0.5 * s;
                }
            }
        }
    }
}

/// Turns one row of weighted log-probabilities into responsibilities in place; returns the
/// row's log-likelihood log Σ_c exp(row_c).
fn normalise_row(row: &mut [f64]) -> f64 {
    let max = row.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if max == f64::NEG_INFINITY {
        return max;
    }
    let sum: f64 = row.iter().map(|&v| (v - max).exp()).sum();
    let lse = max + sum.ln();
    for v in row.iter_mut() {
        *v = (*v - lse).exp();
    }
    lse
}

/// E-step over all samples. Writes responsibilities into `resp` ([N, C] row-major) when
/// given and returns the total log-likelihood Σ_n log p(x_n).
fn e_step(
    x: MatRef<'_, f64>,
    weights: &[f64],
    means: MatRef<'_, f64>,
    prec: &Precisions,
    resp: Option<&mut [f64]>,
) -> f64 {
    let n_comp = weights.len();
    let log_weights: Vec<f64> = weights.iter().map(|w| w.ln()).collect();
    let block = |b: usize, chunk: &mut [f64]| -> f64 {
        let nb = chunk.len() / n_comp;
        let xb = x.subrows(b * BLOCK_ROWS, nb);
        weighted_log_prob_block(xb, &log_weights, means, prec, chunk);
        chunk.chunks_mut(n_comp).map(normalise_row).sum::<f64>()
    };
    match resp {
        Some(resp) => resp
            .par_chunks_mut(BLOCK_ROWS * n_comp)
            .enumerate()
            .map(|(b, chunk)| block(b, chunk))
            .sum(),
        None => {
            let n = x.nrows();
            (0..n.div_ceil(BLOCK_ROWS))
                .into_par_iter()
                .map(|b| {
                    let nb = BLOCK_ROWS.min(n - b * BLOCK_ROWS);
                    let mut chunk = vec![0.0; nb * n_comp];
                    block(b, &mut chunk)
                })
                .sum()
        }
    }
}

/// Per-sample log-likelihoods log p(x_n).
fn log_likelihoods(
    x: MatRef<'_, f64>,
    weights: &[f64],
    means: MatRef<'_, f64>,
    prec: &Precisions,
) -> Vec<f64> {
    let n_comp = weights.len();
    let log_weights: Vec<f64> = weights.iter().map(|w| w.ln()).collect();
    let mut out = vec![0.0; x.nrows()];
    out.par_chunks_mut(BLOCK_ROWS)
        .enumerate()
        .for_each(|(b, dst)| {
            let nb = dst.len();
            let mut chunk = vec![0.0; nb * n_comp];
            weighted_log_prob_block(
                x.subrows(b * BLOCK_ROWS, nb),
                &log_weights,
                means,
                prec,
                &mut chunk,
            );
            for (d, row) in dst.iter_mut().zip(chunk.chunks_mut(n_comp)) {
                *d = normalise_row(row);
            }
        });
    out
}

/// M-step: maximum-likelihood weights, means and covariances (+ reg_covar) from
/// responsibilities `resp` ([N, C] row-major).
fn m_step(
    x: MatRef<'_, f64>,
    resp: &[f64],
    n_comp: usize,
    covariance_type: CovarianceType,
    reg_covar: f64,
) -> GaussianMixture {
    let (n, dim) = (x.nrows(), x.ncols());
    let r = MatRef::from_row_major_slice(resp, n, n_comp);
    // N_c, with sklearn's 10ε guard against empty components.
    let nk: Vec<f64> = (0..n_comp)
        .map(|c| {
            (0..n.div_ceil(BLOCK_ROWS))
                .into_par_iter()
                .map(|b| {
                    let rows = b * BLOCK_ROWS..(b * BLOCK_ROWS + BLOCK_ROWS).min(n);
                    rows.map(|i| resp[i * n_comp + c]).sum::<f64>()
                })
                .sum::<f64>()
                + 10.0 * f64::EPSILON
        })
        .collect();
    let mut means = Mat::<f64>::zeros(n_comp, dim);
    matmul(
        means.as_mut(),
        Accum::Replace,
        r.transpose(),
        x,
        1.0,
        Par::rayon(0),
    );
    for c in 0..n_comp {
        for j in 0..dim {
            means[(c, j)] /= nk[c];
        }
    }
    let means_ref = means.as_ref();
    let n_blocks = n.div_ceil(BLOCK_ROWS);
    let covariances = match covariance_type {
        CovarianceType::Full => {
            // Scatter S_c = Σ_n r_nc (x_n − μ_c)(x_n − μ_c)ᵀ: per block W = √r ⊙ (X_b − μ_c),
            // S_c += WᵀW (lower triangle only), reduced over blocks.
            let zero = || vec![Mat::<f64>::zeros(dim, dim); n_comp];
            let scatter = (0..n_blocks)
                .into_par_iter()
                .fold(zero, |mut acc, b| {
                    let r0 = b * BLOCK_ROWS;
                    let nb = BLOCK_ROWS.min(n - r0);
                    let xb = x.subrows(r0, nb);
                    let mut w = Mat::<f64>::zeros(nb, dim);
                    for (c, s) in acc.iter_mut().enumerate() {
                        let sqrt_r: Vec<f64> = (0..nb)
                            .map(|i| resp[(r0 + i) * n_comp + c].sqrt())
                            .collect();
                        for j in 0..dim {
                            let mu = means_ref[(c, j)];
                            let src = xb.col(j);
                            let dst = w.col_mut(j).try_as_col_major_mut().unwrap().as_slice_mut();
                            for (i, d) in dst.iter_mut().enumerate() {
                                *d = sqrt_r[i] * (src[i] - mu);
                            }
                        }
                        triangular::matmul(
                            s.as_mut(),
                            BlockStructure::TriangularLower,
                            Accum::Add,
                            w.transpose(),
                            BlockStructure::Rectangular,
                            w.as_ref(),
                            BlockStructure::Rectangular,
                            1.0,
                            Par::Seq,
                        );
                    }
                    acc
                })
                .reduce(zero, |mut a, b| {
                    for (sa, sb) in a.iter_mut().zip(&b) {
                        *sa += sb;
                    }
                    a
                });
            let covs = scatter
                .into_iter()
                .enumerate()
                .map(|(c, s)| {
                    Mat::from_fn(dim, dim, |i, j| {
                        let v = if i >= j { s[(i, j)] } else { s[(j, i)] } / nk[c];
                        if i == j { v + reg_covar } else { v }
                    })
                })
                .collect();
            Covariances::Full(covs)
        }
        CovarianceType::Diag => {
            let zero = || vec![0.0; n_comp * dim];
            let sums = (0..n_blocks)
                .into_par_iter()
                .fold(zero, |mut acc, b| {
                    let r0 = b * BLOCK_ROWS;
                    let nb = BLOCK_ROWS.min(n - r0);
                    for c in 0..n_comp {
                        for j in 0..dim {
                            let mu = means_ref[(c, j)];
                            let col = x.col(j);
                            let mut s = 0.0;
                            for i in 0..nb {
                                let t = col[r0 + i] - mu;
                                s += resp[(r0 + i) * n_comp + c] * t * t;
                            }
                            acc[c * dim + j] += s;
                        }
                    }
                    acc
                })
                .reduce(zero, |mut a, b| {
                    for (x, y) in a.iter_mut().zip(&b) {
                        *x += y;
                    }
                    a
                });
            Covariances::Diag(Mat::from_fn(n_comp, dim, |c, j| {
                sums[c * dim + j] / nk[c] + reg_covar
            }))
        }
    };
    let weights = nk.iter().map(|&v| v / n as f64).collect::<Vec<_>>();
    let total: f64 = weights.iter().sum();
    GaussianMixture {
        weights: weights.iter().map(|w| w / total).collect(),
        means,
        covariances,
    }
}

fn squared_row_norms(x: MatRef<'_, f64>) -> Vec<f64> {
    let mut out = vec![0.0; x.nrows()];
    for j in 0..x.ncols() {
        let col = x.col(j);
        for (i, o) in out.iter_mut().enumerate() {
            *o += col[i] * col[i];
        }
    }
    out
}

/// ‖x_n − x_row‖² for all n.
fn squared_distances_to_row(x: MatRef<'_, f64>, row: usize) -> Vec<f64> {
    let mut out = vec![0.0; x.nrows()];
    for j in 0..x.ncols() {
        let col = x.col(j);
        let c = col[row];
        for (i, o) in out.iter_mut().enumerate() {
            let t = col[i] - c;
            *o += t * t;
        }
    }
    out
}

/// Greedy k-means++ seeding (Arthur & Vassilvitskii 2007, with sklearn's
/// `2 + ⌊ln k⌋` local trials per centre): returns the row indices of the k seeds.
pub fn kmeans_plusplus_seeds(x: MatRef<'_, f64>, k: usize, rng: &mut ChaCha8Rng) -> Vec<usize> {
    let n = x.nrows();
    let n_local_trials = 2 + (k as f64).ln().floor() as usize;
    let mut seeds = Vec::with_capacity(k);
    let first = rng.random_range(0..n);
    seeds.push(first);
    let mut closest = squared_distances_to_row(x, first);
    let mut potential: f64 = closest.iter().sum();
    while seeds.len() < k {
        let mut cumulative = Vec::with_capacity(n);
        let mut acc = 0.0;
        for &d in &closest {
            acc += d;
            cumulative.push(acc);
        }
        let candidates: Vec<usize> = (0..n_local_trials)
            .map(|_| {
                let u = rng.random::<f64>() * potential;
                cumulative.partition_point(|&c| c < u).min(n - 1)
            })
            .collect();
        let trials: Vec<(Vec<f64>, f64)> = candidates
            .par_iter()
            .map(|&cand| {
                let mut d = squared_distances_to_row(x, cand);
                for (di, &ci) in d.iter_mut().zip(&closest) {
                    *di = di.min(ci);
                }
                let pot = d.iter().sum();
                (d, pot)
            })
            .collect();
        let (best, _) = trials
            .iter()
            .enumerate()
            .min_by(|a, b| a.1.1.total_cmp(&b.1.1))
            .expect("at least two local trials");
        seeds.push(candidates[best]);
        potential = trials[best].1;
        closest.clone_from(&trials[best].0);
    }
    seeds
}

/// Labels of the nearest centre for every row and the squared distance to it.
fn assign(x: MatRef<'_, f64>, x_norms: &[f64], centres: MatRef<'_, f64>) -> (Vec<usize>, Vec<f64>) {
    let (n, k) = (x.nrows(), centres.nrows());
    let c_norms = squared_row_norms(centres);
    let mut labels = vec![0usize; n];
    let mut dists = vec![0.0; n];
    labels
        .par_chunks_mut(BLOCK_ROWS)
        .zip(dists.par_chunks_mut(BLOCK_ROWS))
        .enumerate()
        .for_each(|(b, (lab, dis))| {
            let r0 = b * BLOCK_ROWS;
            let nb = lab.len();
            let mut g = Mat::<f64>::zeros(nb, k);
            matmul(
                g.as_mut(),
                Accum::Replace,
                x.subrows(r0, nb),
                centres.transpose(),
                1.0,
                Par::Seq,
            );
            for i in 0..nb {
                let mut best = (0, f64::INFINITY);
                for c in 0..k {
                    let d = x_norms[r0 + i] - 2.0 * g[(i, c)] + c_norms[c];
                    if d < best.1 {
                        best = (c, d);
                    }
                }
                lab[i] = best.0;
                dis[i] = best.1.max(0.0);
            }
        });
    (labels, dists)
}

/// Lloyd's k-means from k-means++ seeds; returns the labels of every row (`[N]` in 0..k).
/// Stops when the labels no longer change or the summed squared centre shift falls below
/// `tol` × (mean per-feature variance), as sklearn's `KMeans(algorithm="lloyd")`.
pub fn kmeans_labels(
    x: MatRef<'_, f64>,
    k: usize,
    max_iter: usize,
    tol: f64,
    rng: &mut ChaCha8Rng,
) -> Vec<usize> {
    let (n, dim) = (x.nrows(), x.ncols());
    let seeds = kmeans_plusplus_seeds(x, k, rng);
    let mut centres = Mat::from_fn(k, dim, |c, j| x[(seeds[c], j)]);
    let x_norms = squared_row_norms(x);
    let mean_var = (0..dim)
        .map(|j| {
            let col = x.col(j);
            let m = (0..n).map(|i| col[i]).sum::<f64>() / n as f64;
            (0..n).map(|i| (col[i] - m).powi(2)).sum::<f64>() / n as f64
        })
        .sum::<f64>()
        / dim as f64;
    let tol = tol * mean_var;
    let (mut labels, mut dists) = assign(x, &x_norms, centres.as_ref());
    for _ in 0..max_iter {
        // New centres: means of the assigned rows; an empty cluster takes the row that is
        // farthest from its centre (sklearn relocates empty clusters the same way).
        let mut sums = Mat::<f64>::zeros(k, dim);
        let mut counts = vec![0usize; k];
        for (i, &l) in labels.iter().enumerate() {
            counts[l] += 1;
            for j in 0..dim {
                sums[(l, j)] += x[(i, j)];
            }
        }
        let mut far: Vec<usize> = (0..n).collect();
        far.sort_unstable_by(|&a, &b| dists[b].total_cmp(&dists[a]));
        let mut far = far.into_iter();
        let mut shift = 0.0;
        for c in 0..k {
            for j in 0..dim {
                let new = if counts[c] > 0 {
                    sums[(c, j)] / counts[c] as f64
                } else {
                    f64::NAN
                };
                sums[(c, j)] = new;
            }
            if counts[c] == 0 {
                let row = far.next().expect("n ≥ k rows");
                for j in 0..dim {
                    sums[(c, j)] = x[(row, j)];
                }
            }
            for j in 0..dim {
                shift += (sums[(c, j)] - centres[(c, j)]).powi(2);
            }
        }
        centres = sums;
        let (new_labels, new_dists) = assign(x, &x_norms, centres.as_ref());
        let unchanged = new_labels == labels;
        labels = new_labels;
        dists = new_dists;
        if unchanged || shift <= tol {
            break;
        }
    }
    labels
}

/// Validates the data and the configuration against each other.
fn check_inputs(x: MatRef<'_, f64>, config: &GmmConfig) -> Result<()> {
    let (n, dim) = (x.nrows(), x.ncols());
    if config.n_components == 0 {
        return Err(SamplerError::invalid("n_components", "must be at least 1"));
    }
    if dim == 0 {
        return Err(SamplerError::invalid(
            "data",
            "samples have zero dimensions",
        ));
    }
    let per = min_samples_per_component(config.covariance_type, dim);
    if n < config.n_components * per {
        let why = match config.covariance_type {
            CovarianceType::Full => format!("a full covariance needs more than D = {dim}"),
            CovarianceType::Diag => "a diagonal covariance needs at least 2".to_string(),
        };
        return Err(SamplerError::invalid(
            "data",
            format!(
                "{n} sample(s) in {dim} dimension(s); a fit of {} {} component(s) needs at least \
                 {} ({per} per component: {why})",
                config.n_components,
                config.covariance_type.as_str(),
                config.n_components * per
            ),
        ));
    }
    if config.n_init == 0 {
        return Err(SamplerError::invalid("n_init", "must be at least 1"));
    }
    if config.tol.is_nan() || config.tol < 0.0 {
        return Err(SamplerError::invalid("tol", "must be non-negative"));
    }
    if config.reg_covar.is_nan() || config.reg_covar < 0.0 {
        return Err(SamplerError::invalid("reg_covar", "must be non-negative"));
    }
    for j in 0..dim {
        let col = x.col(j);
        if let Some(i) = (0..n).find(|&i| !col[i].is_finite()) {
            return Err(SamplerError::invalid(
                format!("data[{i}][{j}]"),
                format!("{} is not finite", col[i]),
            ));
        }
    }
    Ok(())
}

/// Fits a Gaussian mixture to `data` ([N, D], one sample per row) by EM; returns the
/// best of `config.n_init` restarts and a report. A restart that ends with a degenerate
/// component (see [`DegenerateComponent`]) or loses positive definiteness is kept only when
/// no restart is healthy.
///
/// Errors: invalid configuration, non-finite data, or fewer samples than
/// `n_components` × [`min_samples_per_component`] ([`SamplerError::Invalid`]); a covariance
/// that loses positive definiteness during EM in every restart ([`SamplerError::Fit`]); a
/// best restart with a degenerate component ([`SamplerError::Degenerate`]).
pub fn fit(data: MatRef<'_, f64>, config: &GmmConfig) -> Result<(GaussianMixture, FitReport)> {
    let (mixture, report, degenerate) = fit_checked(data, config)?;
    match degenerate {
        Some(d) => Err(SamplerError::Degenerate(d)),
        None => Ok((mixture, report)),
    }
}

/// The restart a fit keeps.
struct Kept {
    lower_bound: f64,
    mixture: GaussianMixture,
    init: usize,
    converged: bool,
    n_iter: usize,
    degenerate: Option<DegenerateComponent>,
}

/// [`fit`], returning the kept restart's degeneracy instead of refusing it.
fn fit_checked(
    data: MatRef<'_, f64>,
    config: &GmmConfig,
) -> Result<(GaussianMixture, FitReport, Option<DegenerateComponent>)> {
    check_inputs(data, config)?;
    let n = data.nrows();
    let n_comp = config.n_components;
    let spread = data_spread(data, config.covariance_type);
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let mut resp = vec![0.0; n * n_comp];
    let mut best: Option<Kept> = None;
    let mut failure = None;
    let mut lower_bounds = Vec::new();
    let (mut init_seconds, mut em_seconds, mut total_iterations) = (0.0, 0.0, 0);
    for init in 0..config.n_init {
        let t0 = Instant::now();
        let mut mixture = initial_mixture(data, config, &mut rng, &mut resp);
        init_seconds += t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let mut history = Vec::new();
        let mut lower_bound = f64::NEG_INFINITY;
        let mut converged = false;
        let mut failed = None;
        for _ in 0..config.max_iter {
            let prec = match Precisions::new(mixture.means.as_ref(), &mixture.covariances) {
                Ok(p) => p,
                Err(e) => {
                    failed = Some(e);
                    break;
                }
            };
            let total = e_step(
                data,
                &mixture.weights,
                mixture.means.as_ref(),
                &prec,
                Some(&mut resp),
            );
            mixture = m_step(
                data,
                &resp,
                n_comp,
                config.covariance_type,
                config.reg_covar,
            );
            let previous = lower_bound;
            lower_bound = total / n as f64;
            history.push(lower_bound);
            total_iterations += 1;
            if (lower_bound - previous).abs() < config.tol {
                converged = true;
                break;
            }
        }
        em_seconds += t1.elapsed().as_secs_f64();
        let n_iter = history.len();
        lower_bounds.push(history);
        if let Some(e) = failed {
            failure.get_or_insert(e);
            continue;
        }
        let degenerate = degeneracy(&mixture, n, config.reg_covar, &spread);
        // A healthy restart beats a degenerate one; otherwise the larger lower bound wins.
        let better =
            best.as_ref()
                .is_none_or(|b| match (b.degenerate.is_some(), degenerate.is_some()) {
                    (true, false) => true,
                    (false, true) => false,
                    _ => lower_bound > b.lower_bound,
                });
        if better {
            best = Some(Kept {
                lower_bound,
                mixture,
                init,
                converged,
                n_iter,
                degenerate,
            });
        }
    }
    let Some(kept) = best else {
        return Err(failure.expect("n_init ≥ 1 restarts, each kept or failed"));
    };
    let mean_log_likelihood = kept.mixture.score(data)?;
    Ok((
        kept.mixture,
        FitReport {
            lower_bounds,
            best_init: kept.init,
            n_iter: kept.n_iter,
            converged: kept.converged,
            lower_bound: kept.lower_bound,
            mean_log_likelihood,
            init_seconds,
            em_seconds,
            total_iterations,
        },
        kept.degenerate,
    ))
}

/// The data's own spread, against which a component's collapse is judged: the variance of
/// each coefficient (diag), or the smallest eigenvalue of the data's covariance (full).
fn data_spread(x: MatRef<'_, f64>, covariance_type: CovarianceType) -> Vec<f64> {
    let ones = vec![1.0; x.nrows()];
    match m_step(x, &ones, 1, covariance_type, 0.0).covariances {
        Covariances::Diag(v) => (0..v.ncols()).map(|j| v[(0, j)]).collect(),
        Covariances::Full(covs) => vec![smallest_eigenvalue(covs[0].as_ref())],
    }
}

/// The smallest eigenvalue of a symmetric matrix; NaN where the decomposition fails.
fn smallest_eigenvalue(a: MatRef<'_, f64>) -> f64 {
    a.self_adjoint_eigenvalues(Side::Lower)
        .ok()
        .and_then(|v| v.first().copied())
        .unwrap_or(f64::NAN)
}

/// The most degenerate component of `mixture` fitted to `n` samples (the fewest effective
/// samples among those that are degenerate), or `None` when every component is healthy.
/// `spread` is [`data_spread`] of the same data.
fn degeneracy(
    mixture: &GaussianMixture,
    n: usize,
    reg_covar: f64,
    spread: &[f64],
) -> Option<DegenerateComponent> {
    let (n_comp, dim) = (mixture.n_components(), mixture.dim());
    let covariance_type = mixture.covariances.covariance_type();
    let min_samples = min_samples_per_component(covariance_type, dim);
    let floor = COLLAPSE_FRACTION * reg_covar;
    let found: Vec<DegenerateComponent> = (0..n_comp)
        .filter_map(|c| {
            // The component's own smallest variance, among the directions in which the
            // data spread more than the floor (a coefficient the data hold constant is
            // the data's, not a collapse).
            let (smallest_variance, smallest_variance_dimension, judged) =
                match &mixture.covariances {
                    Covariances::Diag(v) => {
                        let own = |j: usize| v[(c, j)] - reg_covar;
                        let pick = |eligible: &dyn Fn(usize) -> bool| {
                            (0..dim)
                                .filter(|&j| eligible(j))
                                .min_by(|&a, &b| own(a).total_cmp(&own(b)))
                        };
                        match pick(&|j| spread[j] > floor) {
                            Some(j) => (own(j), Some(j), true),
                            None => {
                                let j = pick(&|_| true).expect("dim ≥ 1");
                                (own(j), Some(j), false)
                            }
                        }
                    }
                    Covariances::Full(covs) => (
                        smallest_eigenvalue(covs[c].as_ref()) - reg_covar,
                        None,
                        spread[0] > floor,
                    ),
                };
            let d = DegenerateComponent {
                component: c,
                n_components: n_comp,
                covariance_type,
                effective_samples: mixture.weights[c] * n as f64,
                min_samples,
                smallest_variance,
                smallest_variance_dimension,
                collapsed: judged && smallest_variance <= floor,
                reg_covar,
                n_degenerate: 0,
            };
            (d.too_few_samples() || d.collapsed).then_some(d)
        })
        .collect();
    let n_degenerate = found.len();
    found
        .into_iter()
        .min_by(|a, b| a.effective_samples.total_cmp(&b.effective_samples))
        .map(|d| DegenerateComponent { n_degenerate, ..d })
}

/// One EM iteration from `mixture`: E-step, then M-step with `reg_covar`. Returns the
/// new mixture and the lower bound (mean log-likelihood per sample, nats, of `mixture`).
pub fn em_step(
    data: MatRef<'_, f64>,
    mixture: &GaussianMixture,
    reg_covar: f64,
) -> Result<(GaussianMixture, f64)> {
    mixture.check_dim(data)?;
    let n_comp = mixture.n_components();
    let prec = Precisions::new(mixture.means.as_ref(), &mixture.covariances)?;
    let mut resp = vec![0.0; data.nrows() * n_comp];
    let total = e_step(
        data,
        &mixture.weights,
        mixture.means.as_ref(),
        &prec,
        Some(&mut resp),
    );
    let next = m_step(
        data,
        &resp,
        n_comp,
        mixture.covariances.covariance_type(),
        reg_covar,
    );
    Ok((next, total / data.nrows() as f64))
}

/// Starting parameters of one restart; `resp` is scratch of [N, C].
fn initial_mixture(
    x: MatRef<'_, f64>,
    config: &GmmConfig,
    rng: &mut ChaCha8Rng,
    resp: &mut [f64],
) -> GaussianMixture {
    let n_comp = config.n_components;
    resp.fill(0.0);
    match config.init {
        InitMethod::KMeans => {
            let labels = kmeans_labels(x, n_comp, config.kmeans_max_iter, config.kmeans_tol, rng);
            for (i, &l) in labels.iter().enumerate() {
                resp[i * n_comp + l] = 1.0;
            }
        }
        InitMethod::KMeansPlusPlus => {
            for (c, &i) in kmeans_plusplus_seeds(x, n_comp, rng).iter().enumerate() {
                resp[i * n_comp + c] = 1.0;
            }
        }
    }
    m_step(x, resp, n_comp, config.covariance_type, config.reg_covar)
}

impl GaussianMixture {
    /// Number of components C.
    pub fn n_components(&self) -> usize {
        self.weights.len()
    }

    /// Dimension D of the samples.
    pub fn dim(&self) -> usize {
        self.means.ncols()
    }

    /// Per-sample log-likelihoods log p(x_n), nats, for `data` [N, D].
    pub fn score_samples(&self, data: MatRef<'_, f64>) -> Result<Vec<f64>> {
        self.check_dim(data)?;
        let prec = Precisions::new(self.means.as_ref(), &self.covariances)?;
        Ok(log_likelihoods(
            data,
            &self.weights,
            self.means.as_ref(),
            &prec,
        ))
    }

    /// The most likely component of each sample of `data` [N, D] (the largest
    /// responsibility; sklearn's `predict`), each in `0..C`.
    pub fn predict(&self, data: MatRef<'_, f64>) -> Result<Vec<usize>> {
        self.check_dim(data)?;
        let prec = Precisions::new(self.means.as_ref(), &self.covariances)?;
        let c = self.n_components();
        let mut resp = vec![0.0; data.nrows() * c];
        e_step(
            data,
            &self.weights,
            self.means.as_ref(),
            &prec,
            Some(&mut resp),
        );
        Ok(resp
            .chunks(c)
            .map(|row| {
                // The first of equal maxima, as argmax does; a NaN row gives component 0.
                (0..c).fold(0, |best, k| if row[k] > row[best] { k } else { best })
            })
            .collect())
    }

    /// Mean log-likelihood per sample, nats (sklearn's `score`).
    pub fn score(&self, data: MatRef<'_, f64>) -> Result<f64> {
        self.check_dim(data)?;
        let prec = Precisions::new(self.means.as_ref(), &self.covariances)?;
        let total = e_step(data, &self.weights, self.means.as_ref(), &prec, None);
        Ok(total / data.nrows() as f64)
    }

    /// Number of free parameters: C·D means, C−1 weights, and C·D(D+1)/2 (full) or C·D
    /// (diag) covariance entries.
    pub fn n_parameters(&self) -> usize {
        let (c, d) = (self.n_components(), self.dim());
        let cov = match self.covariances {
            Covariances::Full(_) => c * d * (d + 1) / 2,
            Covariances::Diag(_) => c * d,
        };
        cov + c * d + c - 1
    }

    /// Bayesian information criterion on `data` (sklearn's definition):
    /// −2·N·score(X) + n_parameters·ln N. Lower is better.
    pub fn bic(&self, data: MatRef<'_, f64>) -> Result<f64> {
        let n = data.nrows() as f64;
        Ok(-2.0 * self.score(data)? * n + self.n_parameters() as f64 * n.ln())
    }

    /// The mixture as a serialisable identity prior with sampling scale `sigma`
    /// (`None`: use the sampler's default).
    pub fn to_prior(&self, sigma: Option<f64>, fit: Option<PriorFitSummary>) -> IdentityPrior {
        let dim = self.dim();
        let components = (0..self.n_components())
            .map(|c| PriorComponent {
                weight: self.weights[c],
                mean: (0..dim).map(|j| self.means[(c, j)]).collect(),
                covariance: match &self.covariances {
                    Covariances::Full(covs) => CovarianceMatrix::Full(
                        (0..dim)
                            .map(|i| (0..dim).map(|j| covs[c][(i, j)]).collect())
                            .collect(),
                    ),
                    Covariances::Diag(v) => {
                        CovarianceMatrix::Diag((0..dim).map(|j| v[(c, j)]).collect())
                    }
                },
            })
            .collect();
        IdentityPrior {
            version: 1,
            dim,
            covariance_type: self.covariances.covariance_type(),
            sigma,
            components,
            fit,
        }
    }

    fn check_dim(&self, data: MatRef<'_, f64>) -> Result<()> {
        if data.ncols() != self.dim() {
            return Err(SamplerError::invalid(
                "data",
                format!(
                    "samples have {} dimensions, the mixture has {}",
                    data.ncols(),
                    self.dim()
                ),
            ));
        }
        Ok(())
    }
}

/// One row of a BIC table.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BicRow {
    /// Number of components C.
    pub n_components: usize,
    /// BIC on the fitted data (lower is better); NaN where no fit was made or it failed.
    pub bic: f64,
    /// Mean log-likelihood per sample, nats; NaN as for `bic`.
    pub mean_log_likelihood: f64,
    /// EM iterations of the kept restart.
    pub n_iter: usize,
    /// Whether the kept restart converged.
    pub converged: bool,
    /// Why this C cannot be chosen: too few samples for it, a degenerate component
    /// ([`DegenerateComponent::summary`]), or EM's failure; `None` for a healthy fit.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rejected: Option<String>,
}

/// The result of [`select_by_bic`].
#[derive(Clone, Debug)]
pub struct BicSelection {
    /// One row per C in the range, in increasing C.
    pub table: Vec<BicRow>,
    /// The C with the lowest BIC among the healthy fits.
    pub best_n_components: usize,
    /// The mixture fitted with that C.
    pub best: GaussianMixture,
    /// Its fit report.
    pub best_report: FitReport,
}

/// Fits one mixture per C in `n_components` (other settings from `config`) and picks the
/// one with the lowest BIC. A C whose fit is not healthy is never chosen: more components
/// than the samples support ([`max_supported_components`]; not fitted), a fit that ends
/// with a degenerate component, or one whose covariance loses positive definiteness; its
/// row says why.
///
/// Errors: invalid data or configuration, or no healthy C in the range (the error of the
/// smallest C).
pub fn select_by_bic(
    data: MatRef<'_, f64>,
    n_components: RangeInclusive<usize>,
    config: &GmmConfig,
) -> Result<BicSelection> {
    if n_components.is_empty() {
        return Err(SamplerError::invalid(
            "n_components",
            "the range of component counts is empty",
        ));
    }
    let (n, dim) = (data.nrows(), data.ncols());
    let supported = max_supported_components(n, dim, config.covariance_type);
    let mut table = Vec::new();
    let mut best: Option<(f64, usize, GaussianMixture, FitReport)> = None;
    let mut first_error = None;
    for c in n_components {
        let cfg = GmmConfig {
            n_components: c,
            ..config.clone()
        };
        let rejected_row = |reason: String| BicRow {
            n_components: c,
            bic: f64::NAN,
            mean_log_likelihood: f64::NAN,
            n_iter: 0,
            converged: false,
            rejected: Some(reason),
        };
        if let Err(e) = check_inputs(data, &cfg) {
            if c <= supported {
                return Err(e);
            }
            table.push(rejected_row(format!(
                "{n} samples support at most {supported} component(s)"
            )));
            first_error.get_or_insert(e);
            continue;
        }
        let (mixture, report, degenerate) = match fit_checked(data, &cfg) {
            Ok(f) => f,
            Err(e @ SamplerError::Fit(_)) => {
                table.push(rejected_row(e.to_string()));
                first_error.get_or_insert(e);
                continue;
            }
            Err(e) => return Err(e),
        };
        let bic = mixture.bic(data)?;
        table.push(BicRow {
            n_components: c,
            bic,
            mean_log_likelihood: report.mean_log_likelihood,
            n_iter: report.n_iter,
            converged: report.converged,
            rejected: degenerate.as_ref().map(DegenerateComponent::summary),
        });
        if let Some(d) = degenerate {
            first_error.get_or_insert(SamplerError::Degenerate(d));
            continue;
        }
        if best.as_ref().is_none_or(|b| bic < b.0) {
            best = Some((bic, c, mixture, report));
        }
    }
    let Some((_, best_n_components, best, best_report)) = best else {
        return Err(first_error.expect("a non-empty range, each C chosen or rejected"));
    };
    Ok(BicSelection {
        table,
        best_n_components,
        best,
        best_report,
    })
}
