//! Properties of the EM fit and of sampling from the identity prior.

mod support;

use facefit_sampler::{
    CovarianceMatrix, CovarianceType, DegenerateComponent, GmmConfig, IdentityPrior,
    PriorComponent, PriorSampler, SamplerError, fit, max_supported_components,
    min_samples_per_component, select_by_bic,
};
use faer::Mat;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// EM's lower bound (log-likelihood of the parameters before each M-step) never decreases.
/// With reg_covar = 0 each M-step is the exact maximiser, so the sequence is monotone up to
/// rounding; random data (no cluster structure) makes EM take many small steps.
#[test]
fn em_never_lowers_the_log_likelihood() {
    for (seed, covariance_type) in [(1, CovarianceType::Full), (2, CovarianceType::Diag)] {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let x = Mat::from_fn(2_000, 5, |_, _| rand::RngExt::random::<f64>(&mut rng));
        let config = GmmConfig {
            n_components: 4,
            covariance_type,
            reg_covar: 0.0,
            tol: 0.0,
            max_iter: 60,
            n_init: 2,
            seed,
            ..GmmConfig::default()
        };
        let (_, report) = fit(x.as_ref(), &config).unwrap();
        for history in &report.lower_bounds {
            assert!(
                history.len() > 5,
                "EM stopped after {} iterations",
                history.len()
            );
            for (t, w) in history.windows(2).enumerate() {
                assert!(
                    w[1] >= w[0] - 1e-10 * w[0].abs().max(1.0),
                    "{covariance_type:?}: lower bound fell at iteration {}: {} -> {}",
                    t + 1,
                    w[0],
                    w[1]
                );
            }
        }
    }
}

/// On a well-separated mixture EM recovers each mean within a few standard errors: with
/// N_c ≈ 600 samples per component and unit-scale covariances the error of a mean
/// coordinate is ≈ 1/√600 ≈ 0.04, so 0.25 is > 5 standard errors.
#[test]
fn recovers_means_of_a_well_separated_mixture() {
    let (x, truth) = support::mixture_data(3_000, 4, 4, 6.0, 7);
    for covariance_type in [CovarianceType::Full, CovarianceType::Diag] {
        let config = GmmConfig {
            n_components: 4,
            covariance_type,
            n_init: 3,
            seed: 3,
            ..GmmConfig::default()
        };
        let (mixture, report) = fit(x.as_ref(), &config).unwrap();
        assert!(report.converged);
        for (c, mean) in truth.means.iter().enumerate() {
            let best = (0..4)
                .map(|k| {
                    (0..4)
                        .map(|j| (mixture.means[(k, j)] - mean[j]).abs())
                        .fold(0.0, f64::max)
                })
                .fold(f64::INFINITY, f64::min);
            assert!(
                best < 0.25,
                "{covariance_type:?}: mean {c} missed by {best}"
            );
        }
        // Weights too: each within 5 binomial standard errors √(w(1−w)/N).
        for w in &truth.weights {
            let se = (w * (1.0 - w) / 3_000.0).sqrt();
            let best = mixture
                .weights
                .iter()
                .map(|v| (v - w).abs())
                .fold(f64::INFINITY, f64::min);
            assert!(best < 5.0 * se, "weight {w} missed by {best}");
        }
    }
}

/// `predict` puts each sample of a well-separated mixture in the component it came from:
/// the samples it assigns to a component average to that component's mean, nearly every
/// sample goes to the nearest mean, and data of another dimension is refused.
#[test]
fn predict_assigns_samples_to_their_component() {
    let (x, _) = support::mixture_data(3_000, 4, 4, 6.0, 11);
    let config = GmmConfig {
        n_components: 4,
        n_init: 3,
        seed: 5,
        ..GmmConfig::default()
    };
    let (mixture, _) = fit(x.as_ref(), &config).unwrap();
    let labels = mixture.predict(x.as_ref()).unwrap();
    assert_eq!(labels.len(), 3_000);
    let mut sums = [[0.0f64; 4]; 4];
    let mut counts = [0usize; 4];
    let mut nearest = 0;
    for (i, &k) in labels.iter().enumerate() {
        assert!(k < 4);
        counts[k] += 1;
        for (j, sum) in sums[k].iter_mut().enumerate() {
            *sum += x[(i, j)];
        }
        let d2 = |c: usize| {
            (0..4)
                .map(|j| (x[(i, j)] - mixture.means[(c, j)]).powi(2))
                .sum::<f64>()
        };
        let closest = (0..4).fold(0, |b, c| if d2(c) < d2(b) { c } else { b });
        nearest += usize::from(closest == k);
    }
    assert!(nearest >= 2_970, "{nearest} of 3000 at their nearest mean");
    for (k, (sum, &count)) in sums.iter().zip(&counts).enumerate() {
        assert!(count > 300, "component {k}: {count} samples");
        for (j, &total) in sum.iter().enumerate() {
            let avg = total / count as f64;
            assert!(
                (avg - mixture.means[(k, j)]).abs() < 0.1,
                "component {k}, coordinate {j}: {avg} against {}",
                mixture.means[(k, j)]
            );
        }
    }
    assert!(mixture.predict(Mat::<f64>::zeros(3, 5).as_ref()).is_err());
}

/// BIC picks the true number of components on well-separated data.
#[test]
fn bic_selects_the_true_component_count() {
    let (x, _) = support::mixture_data(2_000, 3, 3, 8.0, 11);
    let config = GmmConfig {
        n_init: 2,
        seed: 5,
        ..GmmConfig::default()
    };
    let selection = select_by_bic(x.as_ref(), 1..=5, &config).unwrap();
    assert_eq!(selection.table.len(), 5);
    assert_eq!(selection.best_n_components, 3, "{:?}", selection.table);
}

fn prior_3d() -> IdentityPrior {
    IdentityPrior {
        version: 1,
        dim: 3,
        covariance_type: CovarianceType::Full,
        sigma: Some(1.0),
        components: vec![
            PriorComponent {
                weight: 0.3,
                mean: vec![1.0, -2.0, 0.5],
                covariance: CovarianceMatrix::Full(vec![
                    vec![1.0, 0.3, 0.0],
                    vec![0.3, 0.5, -0.1],
                    vec![0.0, -0.1, 0.8],
                ]),
            },
            PriorComponent {
                weight: 0.7,
                mean: vec![-1.0, 0.0, 2.0],
                covariance: CovarianceMatrix::Full(vec![
                    vec![0.4, 0.0, 0.1],
                    vec![0.0, 2.0, 0.5],
                    vec![0.1, 0.5, 1.0],
                ]),
            },
        ],
        fit: None,
    }
}

/// The sample mean and covariance of 100,000 draws (σ = 1) agree with the mixture's
/// analytic moments m = Σ w_c μ_c and Σ w_c (Σ_c + μ_c μ_cᵀ) − m mᵀ within 5 standard
/// errors. The standard error of each mean coordinate is √(Σ_ii / N); that of each
/// covariance entry is the sample standard deviation of (x_i − m_i)(x_j − m_j) over √N.
#[test]
fn samples_match_the_analytic_mixture_moments() {
    let prior = prior_3d();
    let sampler = PriorSampler::new(&prior).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(42);
    let n = 100_000;
    let draws: Vec<Vec<f64>> = (0..n).map(|_| sampler.sample(&mut rng)).collect();
    let m = prior.mixture_mean();
    let cov = prior.mixture_covariance(1.0);
    for i in 0..3 {
        let mean_i = draws.iter().map(|d| d[i]).sum::<f64>() / n as f64;
        let se = (cov[i][i] / n as f64).sqrt();
        assert!(
            (mean_i - m[i]).abs() < 5.0 * se,
            "mean[{i}] = {mean_i}, want {} ± {}",
            m[i],
            5.0 * se
        );
        for j in 0..3 {
            let prods: Vec<f64> = draws
                .iter()
                .map(|d| (d[i] - m[i]) * (d[j] - m[j]))
                .collect();
            let c = prods.iter().sum::<f64>() / n as f64;
            let var = prods.iter().map(|p| (p - c).powi(2)).sum::<f64>() / (n as f64 - 1.0);
            let se = (var / n as f64).sqrt();
            assert!(
                (c - cov[i][j]).abs() < 5.0 * se,
                "cov[{i}][{j}] = {c}, want {} ± {}",
                cov[i][j],
                5.0 * se
            );
        }
    }
}

#[test]
fn same_seed_gives_same_samples_and_different_seeds_differ() {
    let sampler = PriorSampler::new(&prior_3d())
        .unwrap()
        .with_sigma(0.8)
        .unwrap();
    let draw = |seed| {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..10)
            .map(|_| sampler.sample(&mut rng))
            .collect::<Vec<_>>()
    };
    assert_eq!(draw(9), draw(9));
    assert_ne!(draw(9), draw(10));
}

/// Scaling by σ scales the spread about each component mean: the covariance of a
/// one-component prior's draws is σ²Σ.
#[test]
fn sigma_scales_the_component_covariance() {
    let prior = IdentityPrior {
        components: vec![prior_3d().components[0].clone()],
        ..prior_3d()
    };
    let prior = IdentityPrior {
        components: vec![PriorComponent {
            weight: 1.0,
            ..prior.components[0].clone()
        }],
        ..prior
    };
    let sampler = PriorSampler::new(&prior).unwrap().with_sigma(0.5).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let n = 50_000;
    let v = (0..n)
        .map(|_| (sampler.sample(&mut rng)[0] - 1.0).powi(2))
        .sum::<f64>()
        / n as f64;
    // σ²Σ_00 = 0.25; the standard error of a variance estimate is ≈ σ²Σ_00·√(2/N).
    approx::assert_abs_diff_eq!(v, 0.25, epsilon = 5.0 * 0.25 * (2.0 / n as f64).sqrt());
}

fn field_of(err: SamplerError) -> String {
    err.field().expect("an Invalid error").to_string()
}

#[test]
fn invalid_priors_name_the_field() {
    let mut p = prior_3d();
    p.components[1].covariance = CovarianceMatrix::Full(vec![
        vec![1.0, 2.0, 0.0],
        vec![2.0, 1.0, 0.0],
        vec![0.0, 0.0, 1.0],
    ]);
    let err = p.validate().unwrap_err();
    assert!(err.to_string().contains("positive definite"), "{err}");
    assert_eq!(field_of(err), "components[1].covariance");

    let mut p = prior_3d();
    if let CovarianceMatrix::Full(rows) = &mut p.components[0].covariance {
        rows[0][1] = 0.31;
    }
    assert_eq!(
        field_of(p.validate().unwrap_err()),
        "components[0].covariance"
    );

    let mut p = prior_3d();
    p.components[0].weight = 0.5;
    assert_eq!(field_of(p.validate().unwrap_err()), "components[*].weight");

    let mut p = prior_3d();
    p.components[1].mean.pop();
    assert_eq!(field_of(p.validate().unwrap_err()), "components[1].mean");

    let mut p = prior_3d();
    p.components[0].covariance = CovarianceMatrix::Diag(vec![1.0; 3]);
    assert_eq!(
        field_of(p.validate().unwrap_err()),
        "components[0].covariance"
    );

    let err = prior_3d().check_dim(53).unwrap_err();
    assert!(err.to_string().contains("53"), "{err}");
    assert_eq!(field_of(err), "dim");
}

#[test]
fn prior_file_errors_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("prior.json");
    let mut p = prior_3d();
    p.components[1].covariance = CovarianceMatrix::Full(vec![
        vec![-1.0, 0.0, 0.0],
        vec![0.0, 1.0, 0.0],
        vec![0.0, 0.0, 1.0],
    ]);
    p.to_json_file(&path).unwrap();
    let err = IdentityPrior::from_json_file(&path)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("prior.json") && err.contains("components[1].covariance"),
        "{err}"
    );

    std::fs::write(&path, "{\"version\": 1").unwrap();
    let err = IdentityPrior::from_json_file(&path)
        .unwrap_err()
        .to_string();
    assert!(err.contains("prior.json"), "{err}");

    // Writes replace the file whole and leave nothing else beside it; a write that
    // cannot happen names the file and leaves the folder as it was.
    prior_3d().to_json_file(&path).unwrap();
    assert_eq!(IdentityPrior::from_json_file(&path).unwrap(), prior_3d());
    let names = |d: &std::path::Path| -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    };
    assert_eq!(names(dir.path()), ["prior.json"]);
    let missing = dir.path().join("no-such-folder/prior.json");
    let err = prior_3d().to_json_file(&missing).unwrap_err().to_string();
    assert!(err.contains("no-such-folder/prior.json"), "{err}");
    assert_eq!(names(dir.path()), ["prior.json"]);
}

/// A covariance entry of the wrong kind is named as such, where it is: a string inside a
/// row, a null row, rows mixed with variances.
#[test]
fn bad_covariance_entries_are_named_with_their_place() {
    let text = serde_json::to_string_pretty(&prior_3d()).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let full = v["components"][1]["covariance"].clone();
    assert!(
        full[0].is_array(),
        "prior_3d's second component is full: {full}"
    );
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("prior.json");
    for (entry, value, expect) in [
        (
            Some(1),
            serde_json::json!([1.0, "x", 0.0]),
            "invalid type: string \"x\", expected f64",
        ),
        (
            Some(2),
            serde_json::Value::Null,
            "invalid type: null, expected a variance (number) or a covariance row",
        ),
        (
            Some(0),
            serde_json::json!(1.0),
            "covariance: 2 row(s) and 1 number(s), expected rows only (full) or numbers only",
        ),
        (None, serde_json::json!("abc"), "expected a sequence"),
    ] {
        let mut bad = v.clone();
        let cov = &mut bad["components"][1]["covariance"];
        match entry {
            Some(i) => cov[i] = value,
            None => *cov = value,
        }
        let bad_text = serde_json::to_string_pretty(&bad).unwrap();
        std::fs::write(&path, &bad_text).unwrap();
        let err = IdentityPrior::from_json_file(&path)
            .unwrap_err()
            .to_string();
        // The line is the one of the second component's covariance (or past it).
        let first_line = bad_text
            .lines()
            .enumerate()
            .filter(|(_, l)| l.contains("\"covariance\""))
            .nth(1)
            .unwrap()
            .0
            + 1;
        let line: usize = err
            .split("at line ")
            .nth(1)
            .and_then(|t| t.split(' ').next())
            .and_then(|n| n.parse().ok())
            .unwrap_or_else(|| panic!("no line in {err}"));
        assert!(
            err.contains("prior.json") && err.contains(expect) && line >= first_line,
            "{err} (second covariance from line {first_line})"
        );
    }
}

/// A fitted mixture exported as a prior round-trips through JSON and validates.
#[test]
fn fitted_prior_round_trips_through_json() {
    let (x, _) = support::mixture_data(1_000, 3, 2, 5.0, 3);
    for covariance_type in [CovarianceType::Full, CovarianceType::Diag] {
        let config = GmmConfig {
            n_components: 2,
            covariance_type,
            ..GmmConfig::default()
        };
        let (mixture, _) = fit(x.as_ref(), &config).unwrap();
        let prior = mixture.to_prior(Some(0.8), None);
        prior.validate().unwrap();
        let text = serde_json::to_string(&prior).unwrap();
        let back: IdentityPrior = serde_json::from_str(&text).unwrap();
        assert_eq!(back, prior);
    }
}

#[test]
fn fit_rejects_bad_input() {
    let x = Mat::from_fn(
        10,
        2,
        |i, j| if (i, j) == (3, 1) { f64::NAN } else { i as f64 },
    );
    let err = fit(x.as_ref(), &GmmConfig::default()).unwrap_err();
    assert_eq!(field_of(err), "data[3][1]");
    let x = Mat::from_fn(3, 2, |i, _| i as f64);
    let config = GmmConfig {
        n_components: 4,
        ..GmmConfig::default()
    };
    assert_eq!(field_of(fit(x.as_ref(), &config).unwrap_err()), "data");
}

/// `n` draws of N(0, I) in `dim` dimensions (ChaCha8, `seed`), then `extra` rows.
fn normal_rows_and(n: usize, dim: usize, seed: u64, extra: &[&[f64]]) -> Mat<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let normal: Vec<f64> = (0..n * dim)
        .map(|_| rand::RngExt::sample::<f64, _>(&mut rng, rand_distr::StandardNormal))
        .collect();
    Mat::from_fn(n + extra.len(), dim, |i, j| {
        if i < n {
            normal[i * dim + j]
        } else {
            extra[i - n][j]
        }
    })
}

fn degenerate_of(err: SamplerError) -> DegenerateComponent {
    match err {
        SamplerError::Degenerate(d) => d,
        e => panic!("expected a degenerate component, got {e}"),
    }
}

/// The sample-count rule holds for every C, one component included: full needs more than
/// D samples per component, diag 2.
#[test]
fn every_component_count_needs_its_samples() {
    assert_eq!(min_samples_per_component(CovarianceType::Full, 3), 4);
    assert_eq!(min_samples_per_component(CovarianceType::Diag, 3), 2);
    assert_eq!(max_supported_components(7, 3, CovarianceType::Full), 1);
    assert_eq!(max_supported_components(8, 3, CovarianceType::Full), 2);
    assert_eq!(max_supported_components(3, 3, CovarianceType::Full), 0);
    assert_eq!(max_supported_components(5, 3, CovarianceType::Diag), 2);
    let cases = [
        // (N, D, C, covariance, accepted)
        (2, 3, 1, CovarianceType::Full, false),
        (3, 3, 1, CovarianceType::Full, false),
        (4, 3, 1, CovarianceType::Full, true),
        (7, 3, 2, CovarianceType::Full, false),
        (1, 3, 1, CovarianceType::Diag, false),
        (2, 3, 1, CovarianceType::Diag, true),
        (4, 3, 3, CovarianceType::Diag, false),
    ];
    for (n, dim, c, covariance_type, accepted) in cases {
        let x = normal_rows_and(n, dim, 5, &[]);
        let config = GmmConfig {
            n_components: c,
            covariance_type,
            ..GmmConfig::default()
        };
        let got = fit(x.as_ref(), &config);
        let case = format!("N={n} D={dim} C={c} {covariance_type:?}");
        if accepted {
            assert!(got.is_ok(), "{case}: {}", got.unwrap_err());
        } else {
            let err = got.unwrap_err();
            let text = err.to_string();
            let need = c * min_samples_per_component(covariance_type, dim);
            assert!(
                text.contains(&format!("needs at least {need}")),
                "{case}: {text}"
            );
            assert_eq!(field_of(err), "data", "{case}");
        }
    }
}

/// A component that ends on one far sample is refused, naming the component, its
/// effective count and what it needs, with either covariance shape.
#[test]
fn a_component_on_one_sample_is_refused() {
    let x = normal_rows_and(60, 3, 1, &[&[30.0, 30.0, 30.0]]);
    for (covariance_type, need) in [(CovarianceType::Full, 4), (CovarianceType::Diag, 2)] {
        let config = GmmConfig {
            n_components: 2,
            covariance_type,
            n_init: 2,
            ..GmmConfig::default()
        };
        let err = fit(x.as_ref(), &config).unwrap_err();
        let text = err.to_string();
        let d = degenerate_of(err);
        assert!(
            (d.effective_samples - 1.0).abs() < 1e-6,
            "{covariance_type:?}: {text}"
        );
        assert_eq!((d.n_components, d.min_samples), (2, need));
        assert!(d.too_few_samples() && d.collapsed, "{text}");
        assert!(
            text.contains(&format!("components[{}] of 2", d.component))
                && text.contains("1.00 effective samples")
                && text.contains(&format!("fewer than the {need}")),
            "{text}"
        );
    }
}

/// Enough samples, but all the same point: the component's spread is the floor's in every
/// direction, and it is refused though its count is met.
#[test]
fn a_component_collapsed_onto_the_floor_is_refused() {
    let far: &[f64] = &[30.0, 30.0, 30.0];
    let x = normal_rows_and(60, 3, 1, &[far; 5]);
    for covariance_type in [CovarianceType::Full, CovarianceType::Diag] {
        let config = GmmConfig {
            n_components: 2,
            covariance_type,
            ..GmmConfig::default()
        };
        let d = degenerate_of(fit(x.as_ref(), &config).unwrap_err());
        assert!((d.effective_samples - 5.0).abs() < 1e-6, "{d}");
        assert!(!d.too_few_samples() && d.collapsed, "{d}");
        assert!(d.smallest_variance.abs() < 1e-12, "{d}");
        assert!(
            d.to_string().contains("covariance floor reg_covar = 1e-6"),
            "{d}"
        );
    }
}

/// A coefficient the data themselves hold constant is not a collapse: both shapes fit
/// two clusters whose third coefficient is 0 throughout.
#[test]
fn a_coefficient_constant_in_the_data_is_not_a_collapse() {
    let (x, _) = support::mixture_data(400, 2, 2, 8.0, 4);
    let x = Mat::from_fn(400, 3, |i, j| if j < 2 { x[(i, j)] } else { 0.0 });
    for covariance_type in [CovarianceType::Full, CovarianceType::Diag] {
        let config = GmmConfig {
            n_components: 2,
            covariance_type,
            ..GmmConfig::default()
        };
        let (mixture, _) = fit(x.as_ref(), &config).unwrap();
        let mut w = mixture.weights.clone();
        w.sort_by(f64::total_cmp);
        assert!(w[0] > 0.2, "{covariance_type:?}: weights {w:?}");
    }
}

/// BIC would favour a component on an outlier (its floor-sized covariance makes the
/// outlier's density huge); selection rejects it and keeps the two real clusters. Counts
/// beyond what the samples support are listed as rejected, not fitted.
#[test]
fn bic_never_chooses_a_degenerate_fit() {
    let (x, _) = support::mixture_data(400, 3, 2, 8.0, 9);
    let x = Mat::from_fn(401, 3, |i, j| if i < 400 { x[(i, j)] } else { 60.0 });
    let config = GmmConfig {
        n_init: 2,
        ..GmmConfig::default()
    };
    let sel = select_by_bic(x.as_ref(), 1..=3, &config).unwrap();
    assert_eq!(sel.best_n_components, 2, "{:?}", sel.table);
    let three = &sel.table[2];
    assert!(
        three.bic < sel.table[1].bic,
        "the outlier's component should win on BIC alone: {:?}",
        sel.table
    );
    assert!(
        three
            .rejected
            .as_deref()
            .is_some_and(|r| r.contains("1.0 samples (needs 4)")),
        "{three:?}"
    );
    assert!(sel.table[..2].iter().all(|r| r.rejected.is_none()));

    let small = x.as_ref().subrows(0, 9);
    let sel = select_by_bic(small, 1..=4, &config).unwrap();
    assert_eq!(sel.table.len(), 4);
    for r in &sel.table[2..] {
        let why = r.rejected.as_deref().unwrap_or_default();
        assert!(why.contains("support at most 2"), "{r:?}");
        assert!(r.bic.is_nan());
    }
    assert!(sel.best_n_components <= 2);
}
