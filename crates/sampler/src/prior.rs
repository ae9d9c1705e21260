//! The identity prior: a Gaussian mixture over the identity coefficients α (length K, unit
//! scale), stored as JSON (`data_schema/prior.schema.json`) and sampled as in the seed:
//! pick a component c with probability w_c, then α = μ_c + σ L_c z with z ~ N(0, I) and
//! Σ_c = L_c L_cᵀ, i.e. α ~ N(μ_c, σ² Σ_c). σ < 1 (the seed uses 0.8) trades diversity for
//! plausibility.
//!
//! [`IdentityPrior`] is plain data; [`PriorSampler::new`] validates it (dimensions agree,
//! weights non-negative and summing to 1, every covariance symmetric positive definite)
//! and factors the covariances once.

use std::path::Path;

use rand::{Rng, RngExt};
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::error::{Result, SamplerError, read_json, write_json};
use crate::gmm::CovarianceType;

/// The seed paper's sampling scale σ for identities.
pub const SEED_SIGMA: f64 = 0.8;

/// Tolerance on |Σ_c w_c − 1|.
const WEIGHT_SUM_TOL: f64 = 1e-6;

/// Relative tolerance on |A_ij − A_ji| for symmetry.
const SYMMETRY_TOL: f64 = 1e-9;

/// A Gaussian-mixture prior over identity coefficients (file format version 1).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IdentityPrior {
    /// File format version; 1.
    pub version: u32,
    /// K, the number of identity coefficients (the model's identity dimension).
    pub dim: usize,
    /// Shape of every component's covariance.
    pub covariance_type: CovarianceType,
    /// Sampling scale σ stored with the prior; `None`: [`SEED_SIGMA`] unless the sampler's
    /// configuration says otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma: Option<f64>,
    /// The C components.
    pub components: Vec<PriorComponent>,
    /// How the prior was fitted (informative only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fit: Option<PriorFitSummary>,
}

/// One mixture component.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PriorComponent {
    /// Mixing weight w_c ∈ [0, 1].
    pub weight: f64,
    /// `[K]` mean μ_c, identity-coefficient units.
    pub mean: Vec<f64>,
    /// Σ_c: `[K]``[K]` rows (full) or `[K]` variances (diag).
    pub covariance: CovarianceMatrix,
}

/// A component covariance as stored in JSON: an array of rows (full) or of numbers (diag),
/// told apart by its first entry, so that a bad entry is named as such (an untagged enum
/// would only say that the array matched neither).
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(untagged)]
pub enum CovarianceMatrix {
    /// `[K]``[K]`, row-major, symmetric positive definite.
    Full(Vec<Vec<f64>>),
    /// `[K]` positive variances.
    Diag(Vec<f64>),
}

impl<'de> Deserialize<'de> for CovarianceMatrix {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        /// One entry of the array: a variance or a row.
        enum Entry {
            Number(f64),
            Row(Vec<f64>),
        }
        impl<'de> Deserialize<'de> for Entry {
            fn deserialize<D: serde::Deserializer<'de>>(
                d: D,
            ) -> std::result::Result<Self, D::Error> {
                struct V;
                impl<'de> serde::de::Visitor<'de> for V {
                    type Value = Entry;
                    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                        f.write_str("a variance (number) or a covariance row (array of numbers)")
                    }
                    fn visit_f64<E>(self, v: f64) -> std::result::Result<Entry, E> {
                        Ok(Entry::Number(v))
                    }
                    fn visit_i64<E>(self, v: i64) -> std::result::Result<Entry, E> {
                        Ok(Entry::Number(v as f64))
                    }
                    fn visit_u64<E>(self, v: u64) -> std::result::Result<Entry, E> {
                        Ok(Entry::Number(v as f64))
                    }
                    fn visit_seq<A: serde::de::SeqAccess<'de>>(
                        self,
                        mut seq: A,
                    ) -> std::result::Result<Entry, A::Error> {
                        let mut row = Vec::new();
                        while let Some(x) = seq.next_element::<f64>()? {
                            row.push(x);
                        }
                        Ok(Entry::Row(row))
                    }
                }
                d.deserialize_any(V)
            }
        }
        let entries = Vec::<Entry>::deserialize(d)?;
        let (mut numbers, mut rows) = (Vec::new(), Vec::new());
        for e in entries {
            match e {
                Entry::Number(x) => numbers.push(x),
                Entry::Row(r) => rows.push(r),
            }
        }
        match (numbers.len(), rows.len()) {
            (_, 0) => Ok(CovarianceMatrix::Diag(numbers)),
            (0, _) => Ok(CovarianceMatrix::Full(rows)),
            (n, r) => Err(serde::de::Error::custom(format!(
                "covariance: {r} row(s) and {n} number(s), expected rows only (full) or numbers \
                 only (diag)"
            ))),
        }
    }
}

/// Provenance of a fitted prior.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PriorFitSummary {
    /// Number of samples (scans) the mixture was fitted to.
    pub n_samples: usize,
    /// Mean log-likelihood per sample on the fitted data, nats.
    pub mean_log_likelihood: f64,
    /// BIC on the fitted data.
    pub bic: f64,
    /// EM iterations of the kept restart.
    pub n_iter: usize,
    /// Whether EM converged.
    pub converged: bool,
    /// reg_covar used.
    pub reg_covar: f64,
    /// Number of restarts.
    pub n_init: usize,
}

impl IdentityPrior {
    /// N(0, I) over `dim` coefficients: the prior to use before a mixture is fitted.
    pub fn standard_normal(dim: usize) -> Self {
        Self {
            version: 1,
            dim,
            covariance_type: CovarianceType::Diag,
            sigma: None,
            components: vec![PriorComponent {
                weight: 1.0,
                mean: vec![0.0; dim],
                covariance: CovarianceMatrix::Diag(vec![1.0; dim]),
            }],
            fit: None,
        }
    }

    /// Reads and validates a prior file; errors name the file and the field.
    pub fn from_json_file(path: &Path) -> Result<Self> {
        let prior: Self = read_json(path)?;
        prior.validate().map_err(|e| e.in_file(path))?;
        Ok(prior)
    }

    /// Writes the prior as pretty JSON, atomically (a temporary file beside it, renamed over
    /// it): a failed write leaves any earlier file whole.
    pub fn to_json_file(&self, path: &Path) -> Result<()> {
        write_json(path, self)
    }

    /// Checks every invariant; see [`PriorSampler::new`].
    pub fn validate(&self) -> Result<()> {
        PriorSampler::new(self).map(|_| ())
    }

    /// Checks that the prior's dimension equals the model's identity dimension K.
    pub fn check_dim(&self, model_identity_dim: usize) -> Result<()> {
        if self.dim != model_identity_dim {
            return Err(SamplerError::invalid(
                "dim",
                format!(
                    "prior is over {} identity coefficients but the model's identity basis has {}",
                    self.dim, model_identity_dim
                ),
            ));
        }
        Ok(())
    }

    /// `E‖Φα‖²` for α drawn from this prior at scale σ (component c: `N(μ_c, σ² Σ_c)` with
    /// weight `w_c`), from the Gram matrix `G = ΦᵀΦ` `[K, K]` of the identity basis:
    /// `Σ_c w_c (μ_cᵀ G μ_c + σ² tr(Σ_c G))`. With `Φ` in cm, cm² summed over the mesh's
    /// `3V` coordinates. A σ² that overflows gives ∞ (never NaN) unless `tr(Σ_c G)` is 0.
    pub fn expected_square_norm(&self, gram: faer::MatRef<'_, f64>, sigma: f64) -> f64 {
        assert_eq!(
            (gram.nrows(), gram.ncols()),
            (self.dim, self.dim),
            "Gram matrix"
        );
        let k = self.dim;
        let mut total = 0.0;
        for c in &self.components {
            let mean_term: f64 = (0..k)
                .map(|i| {
                    (0..k)
                        .map(|j| c.mean[i] * gram[(i, j)] * c.mean[j])
                        .sum::<f64>()
                })
                .sum();
            let trace: f64 = match &c.covariance {
                CovarianceMatrix::Full(a) => (0..k)
                    .map(|i| (0..k).map(|j| a[i][j] * gram[(j, i)]).sum::<f64>())
                    .sum(),
                CovarianceMatrix::Diag(v) => (0..k).map(|i| v[i] * gram[(i, i)]).sum(),
            };
            let spread = if trace == 0.0 {
                0.0
            } else {
                sigma * sigma * trace
            };
            total += c.weight * (mean_term + spread);
        }
        total
    }

    /// Mixing weights `[C]`.
    pub fn weights(&self) -> Vec<f64> {
        self.components.iter().map(|c| c.weight).collect()
    }

    /// Mean of the mixture, Σ_c w_c μ_c, `[K]`.
    pub fn mixture_mean(&self) -> Vec<f64> {
        let mut m = vec![0.0; self.dim];
        for c in &self.components {
            for (mi, &v) in m.iter_mut().zip(&c.mean) {
                *mi += c.weight * v;
            }
        }
        m
    }

    /// Covariance of the mixture scaled by σ² on the components:
    /// Σ_c w_c (σ² Σ_c + μ_c μ_cᵀ) − m mᵀ, `[K]``[K]`.
    pub fn mixture_covariance(&self, sigma: f64) -> Vec<Vec<f64>> {
        let k = self.dim;
        let m = self.mixture_mean();
        let mut out = vec![vec![0.0; k]; k];
        for c in &self.components {
            for (i, row) in out.iter_mut().enumerate() {
                for (j, o) in row.iter_mut().enumerate() {
                    let cov = match &c.covariance {
                        CovarianceMatrix::Full(a) => a[i][j],
                        CovarianceMatrix::Diag(v) => {
                            if i == j {
                                v[i]
                            } else {
                                0.0
                            }
                        }
                    };
                    *o += c.weight * (sigma * sigma * cov + c.mean[i] * c.mean[j]);
                }
            }
        }
        for (i, row) in out.iter_mut().enumerate() {
            for (j, o) in row.iter_mut().enumerate() {
                *o -= m[i] * m[j];
            }
        }
        out
    }
}

/// A validated prior with factored covariances, ready to draw from.
#[derive(Clone, Debug)]
pub struct PriorSampler {
    dim: usize,
    sigma: f64,
    cumulative_weights: Vec<f64>,
    means: Vec<Vec<f64>>,
    /// Per component: lower Cholesky factor [K×K row-major] (full) or standard deviations
    /// `[K]` (diag).
    factors: Vec<Vec<f64>>,
    covariance_type: CovarianceType,
}

impl PriorSampler {
    /// Validates `prior` and factors its covariances. The sampling scale is
    /// `prior.sigma`, else [`SEED_SIGMA`]; override it with [`PriorSampler::with_sigma`].
    ///
    /// Errors ([`SamplerError::Invalid`], field named): `version` ≠ 1, `dim` = 0, no
    /// `components`, a weight outside [0, 1] or weights not summing to 1, a mean of the
    /// wrong length, a covariance of the wrong shape or type, not symmetric, or not
    /// positive definite (`components[c].covariance`), σ not positive.
    pub fn new(prior: &IdentityPrior) -> Result<Self> {
        let k = prior.dim;
        if prior.version != 1 {
            return Err(SamplerError::invalid(
                "version",
                format!("unsupported version {}, expected 1", prior.version),
            ));
        }
        if k == 0 {
            return Err(SamplerError::invalid("dim", "must be at least 1"));
        }
        if prior.components.is_empty() {
            return Err(SamplerError::invalid("components", "no components"));
        }
        let mut cumulative_weights = Vec::with_capacity(prior.components.len());
        let mut total = 0.0;
        let mut factors = Vec::with_capacity(prior.components.len());
        for (c, comp) in prior.components.iter().enumerate() {
            let field = |name: &str| format!("components[{c}].{name}");
            if !(0.0..=1.0).contains(&comp.weight) {
                return Err(SamplerError::invalid(
                    field("weight"),
                    format!("{} is not in [0, 1]", comp.weight),
                ));
            }
            total += comp.weight;
            cumulative_weights.push(total);
            if comp.mean.len() != k {
                return Err(SamplerError::invalid(
                    field("mean"),
                    format!("has {} entries, dim is {k}", comp.mean.len()),
                ));
            }
            if let Some(j) = comp.mean.iter().position(|v| !v.is_finite()) {
                return Err(SamplerError::invalid(
                    format!("components[{c}].mean[{j}]"),
                    "is not finite",
                ));
            }
            factors.push(factor(
                &comp.covariance,
                prior.covariance_type,
                k,
                &field("covariance"),
            )?);
        }
        if (total - 1.0).abs() > WEIGHT_SUM_TOL {
            return Err(SamplerError::invalid(
                "components[*].weight",
                format!("weights sum to {total}, expected 1 (±{WEIGHT_SUM_TOL})"),
            ));
        }
        let sigma = prior.sigma.unwrap_or(SEED_SIGMA);
        check_sigma(sigma, "sigma")?;
        Ok(Self {
            dim: k,
            sigma,
            cumulative_weights: cumulative_weights.iter().map(|w| w / total).collect(),
            means: prior.components.iter().map(|c| c.mean.clone()).collect(),
            factors,
            covariance_type: prior.covariance_type,
        })
    }

    /// The same sampler with sampling scale `sigma` (> 0).
    pub fn with_sigma(mut self, sigma: f64) -> Result<Self> {
        check_sigma(sigma, "sigma")?;
        self.sigma = sigma;
        Ok(self)
    }

    /// Dimension K.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Sampling scale σ.
    pub fn sigma(&self) -> f64 {
        self.sigma
    }

    /// Draws one α `[K]` ~ Σ_c w_c N(μ_c, σ² Σ_c). Consumes one uniform and K normals.
    pub fn sample<R: Rng + ?Sized>(&self, rng: &mut R) -> Vec<f64> {
        let u: f64 = rng.random();
        let c = self
            .cumulative_weights
            .partition_point(|&w| w <= u)
            .min(self.means.len() - 1);
        let z: Vec<f64> = (0..self.dim).map(|_| rng.sample(StandardNormal)).collect();
        let mean = &self.means[c];
        let f = &self.factors[c];
        let k = self.dim;
        match self.covariance_type {
            CovarianceType::Full => (0..k)
                .map(|i| {
                    let row = &f[i * k..i * k + i + 1];
                    let lz: f64 = row.iter().zip(&z).map(|(a, b)| a * b).sum();
                    mean[i] + self.sigma * lz
                })
                .collect(),
            CovarianceType::Diag => (0..k).map(|i| mean[i] + self.sigma * f[i] * z[i]).collect(),
        }
    }
}

fn check_sigma(sigma: f64, field: &str) -> Result<()> {
    if !(sigma > 0.0 && sigma.is_finite()) {
        return Err(SamplerError::invalid(
            field,
            format!("{sigma} is not a positive finite scale"),
        ));
    }
    Ok(())
}

/// Validates one covariance and returns its factor (see [`PriorSampler`]).
fn factor(
    cov: &CovarianceMatrix,
    covariance_type: CovarianceType,
    k: usize,
    field: &str,
) -> Result<Vec<f64>> {
    match (cov, covariance_type) {
        (CovarianceMatrix::Diag(v), CovarianceType::Diag) => {
            if v.len() != k {
                return Err(SamplerError::invalid(
                    field,
                    format!("has {} variances, dim is {k}", v.len()),
                ));
            }
            if let Some(j) = v.iter().position(|&x| !(x > 0.0 && x.is_finite())) {
                return Err(SamplerError::invalid(
                    format!("{field}[{j}]"),
                    format!("variance {} is not positive and finite", v[j]),
                ));
            }
            Ok(v.iter().map(|x| x.sqrt()).collect())
        }
        (CovarianceMatrix::Full(rows), CovarianceType::Full) => {
            if rows.len() != k {
                return Err(SamplerError::invalid(
                    field,
                    format!("has {} rows, dim is {k}", rows.len()),
                ));
            }
            if let Some(i) = rows.iter().position(|r| r.len() != k) {
                return Err(SamplerError::invalid(
                    format!("{field}[{i}]"),
                    format!("has {} entries, dim is {k}", rows[i].len()),
                ));
            }
            for (i, row) in rows.iter().enumerate() {
                for (j, &a) in row.iter().enumerate().take(i) {
                    let b = rows[j][i];
                    let scale = a.abs().max(b.abs()).max(f64::MIN_POSITIVE);
                    if !(a.is_finite() && b.is_finite()) || (a - b).abs() > SYMMETRY_TOL * scale {
                        return Err(SamplerError::invalid(
                            field,
                            format!("not symmetric: [{i}][{j}] = {a} but [{j}][{i}] = {b}"),
                        ));
                    }
                }
            }
            let m = faer::Mat::from_fn(k, k, |i, j| rows[i][j]);
            let llt = m.llt(faer::Side::Lower).map_err(|_| {
                SamplerError::invalid(
                    field,
                    "not positive definite (Cholesky factorisation failed)",
                )
            })?;
            let l = llt.L();
            let mut out = vec![0.0; k * k];
            for i in 0..k {
                for j in 0..=i {
                    out[i * k + j] = l[(i, j)];
                }
            }
            Ok(out)
        }
        (_, expected) => Err(SamplerError::invalid(
            field,
            format!(
                "shape does not match covariance_type \"{}\" ({})",
                expected.as_str(),
                match expected {
                    CovarianceType::Full => "expected [dim][dim] rows",
                    CovarianceType::Diag => "expected [dim] variances",
                }
            ),
        )),
    }
}
