//! `facefit gmm`: a Gaussian-mixture prior over identity coefficients α (EM with k-means
//! initialisation, restarts, a covariance floor; BIC selection with `--components auto`).

use anyhow::{Context, Result, bail};
use facefit_model::params::json_kind;
use facefit_sampler::{
    CovarianceType, GmmConfig, PriorFitSummary, max_supported_components, min_samples_per_component,
};
use faer::Mat;
use std::path::{Path, PathBuf};

/// Arguments of `facefit gmm`.
#[derive(clap::Args, Debug)]
#[command(
    after_help = "Examples:\n  facefit gmm --coeffs run/params.json --components 4 --out prior.json\n  facefit gmm --coeffs alpha.npy --components auto --max-components 8 --out prior.json\n  \
    facefit gmm --coeffs run/params.json --components 3 --out prior.json --picture prior.png\n\nCoefficients: a .npy array [N, K] (f8 or f4), or JSON: [[...], ...], [{\"identity\": [...]}, ...],\nor {\"scans\": [{\"identity\": [...]} or {\"params\": {\"identity\": [...]}}, ...]}
(the per-scan parameters facefit train and fit write).

Samples per component: a full covariance over K coefficients needs more than K samples, a
diagonal one at least 2; C components need C times that. A fit that ends with a component
holding fewer effective samples (sum of its responsibilities), or whose spread along some
direction has collapsed onto the --reg-covar floor, is refused naming the component, its
effective count and what it needs; with --components auto such fits are listed as rejected
and never chosen."
)]
pub struct Args {
    /// Identity coefficients: .npy [N, K] or JSON (see below).
    #[arg(long)]
    pub coeffs: PathBuf,
    /// Number of components C, or `auto` to pick C by BIC over 1..=max-components.
    #[arg(long, default_value = "1")]
    pub components: String,
    /// Upper end of the BIC search with `--components auto`.
    #[arg(long, default_value_t = 8)]
    pub max_components: usize,
    /// Covariance shape.
    #[arg(long, value_enum, default_value_t = Covariance::Full)]
    pub covariance: Covariance,
    /// EM restarts; the best lower bound is kept.
    #[arg(long, default_value_t = 5)]
    pub n_init: usize,
    /// Added to each covariance diagonal (squared coefficient units).
    #[arg(long, default_value_t = 1e-6)]
    pub reg_covar: f64,
    /// Convergence tolerance on the mean log-likelihood per sample (nats).
    #[arg(long, default_value_t = 1e-3)]
    pub tol: f64,
    /// EM iteration cap per restart.
    #[arg(long, default_value_t = 200)]
    pub max_iter: usize,
    /// Sampling scale σ stored in the prior (draws use σ²Σ; the seed paper uses 0.8).
    #[arg(long, default_value_t = 0.8)]
    pub sigma: f64,
    /// Seed of the initialisation.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output prior (JSON, data_schema/prior.schema.json); its folder must exist, and a
    /// file already there is replaced only once the fit has succeeded.
    #[arg(long)]
    pub out: PathBuf,
    /// Also draw the fit (PNG): the samples over the first coefficient pairs (1–2, 3–4,
    /// 5–6, as many as K has), coloured by their most likely component, with each
    /// component's mean and its 1σ and 2σ ellipses (of Σ, not the sampling σ²Σ).
    #[arg(long)]
    pub picture: Option<PathBuf>,
}

/// Covariance shape of each component.
#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum Covariance {
    /// Full D×D covariances.
    Full,
    /// Diagonal covariances.
    Diag,
}

/// Refuses settings EM cannot run with, naming the flag.
fn check_flags(args: &Args) -> Result<()> {
    if args.components != "auto" {
        let c: usize = args.components.parse().with_context(|| {
            format!(
                "--components {}: expected a count or `auto`",
                args.components
            )
        })?;
        if c == 0 {
            bail!("--components 0: must be at least 1");
        }
    } else if args.max_components == 0 {
        bail!("--max-components 0: the BIC search needs at least 1");
    }
    for (flag, v) in [("--n-init", args.n_init), ("--max-iter", args.max_iter)] {
        if v == 0 {
            bail!("{flag} 0: must be at least 1");
        }
    }
    for (flag, v, positive) in [
        ("--reg-covar", args.reg_covar, false),
        ("--tol", args.tol, false),
        ("--sigma", args.sigma, true),
    ] {
        if !v.is_finite() || v < 0.0 || (positive && v == 0.0) {
            let want = if positive { "> 0" } else { "≥ 0" };
            bail!("{flag} {v}: must be a finite number {want}");
        }
    }
    Ok(())
}

/// Fits and writes the prior.
pub fn run(args: Args) -> Result<()> {
    check_flags(&args)?;
    // Before the fit: a folder, a missing folder or the coefficients themselves at `--out`
    // are refused before any work, and before the prior replaces anything.
    crate::check_output(&args.out, "--out")?;
    if crate::same_file(&args.out, &args.coeffs) {
        bail!(
            "--out {}: is the --coeffs file; the prior would replace the coefficients it is \
             fitted to: name another file",
            args.out.display()
        );
    }
    crate::check_json_output(&args.out, "--out", &[], None)?;
    if let Some(picture) = &args.picture {
        crate::picture::check_png_path(picture, "--picture")?;
        if crate::same_file(picture, &args.coeffs) {
            bail!(
                "--picture {}: is the --coeffs file; name another file",
                picture.display()
            );
        }
        if crate::same_file(picture, &args.out) {
            bail!(
                "--picture {}: is also the --out file; name two files, the prior's JSON and \
                 the PNG",
                picture.display()
            );
        }
    }
    let data = read_coefficients(&args.coeffs)?;
    let (n, d) = (data.nrows(), data.ncols());
    if args.picture.is_some() && d < 2 {
        bail!(
            "--picture: {} holds {d} coefficient per sample; the picture shows pairs of \
             coefficients (at least 2)",
            args.coeffs.display()
        );
    }
    let mut config = GmmConfig {
        covariance_type: match args.covariance {
            Covariance::Full => CovarianceType::Full,
            Covariance::Diag => CovarianceType::Diag,
        },
        n_init: args.n_init,
        max_iter: args.max_iter,
        tol: args.tol,
        reg_covar: args.reg_covar,
        seed: args.seed,
        ..GmmConfig::default()
    };
    // Each component needs more than D samples (full) or 2 (diag), or EM collapses it onto
    // the covariance floor and the likelihood (and BIC) become meaningless.
    let full = config.covariance_type == CovarianceType::Full;
    let supported = max_supported_components(n, d, config.covariance_type);
    let per = min_samples_per_component(config.covariance_type, d);
    let diag_hint = if full { ", or --covariance diag" } else { "" };
    if supported == 0 {
        bail!(
            "{}: {n} sample(s) in {d} dimensions cannot support even one {} component (each \
             needs at least {per}); use more samples{diag_hint}",
            args.coeffs.display(),
            config.covariance_type.as_str(),
        );
    }
    let (gmm, report) = if args.components == "auto" {
        let mut max_c = args.max_components;
        if max_c > supported {
            crate::say(&format!(
                "note: {n} samples in {d} dimensions support at most {supported} {} \
                 component(s) (at least {per} samples each); searching 1..={supported}{}",
                config.covariance_type.as_str(),
                if full {
                    " (use --covariance diag for more)"
                } else {
                    ""
                }
            ));
            max_c = supported;
        }
        let sel =
            facefit_sampler::select_by_bic(data.as_ref(), 1..=max_c, &config).map_err(|e| {
                let hint = format!("no C in 1..={max_c} gives a fit without one");
                fit_error(e, &args.coeffs, &hint)
            })?;
        let mut table = String::from("  C          BIC   mean log-lik   iters  converged\n");
        for r in &sel.table {
            let mark = match &r.rejected {
                _ if r.n_components == sel.best_n_components => "  <- best".to_string(),
                Some(why) => format!("  rejected: {why}"),
                None => String::new(),
            };
            table += &format!(
                "  {:<3} {:>12.2} {:>14.4} {:>7} {:>10}{mark}\n",
                r.n_components, r.bic, r.mean_log_likelihood, r.n_iter, r.converged
            );
        }
        crate::say(table.trim_end());
        (sel.best, sel.best_report)
    } else {
        config.n_components = args.components.parse().with_context(|| {
            format!(
                "--components {}: expected a count or `auto`",
                args.components
            )
        })?;
        if config.n_components > supported {
            bail!(
                "{}: {n} samples in {d} dimensions cannot support {} {} components (each \
                 needs at least {per} samples); use at most {supported}{diag_hint}",
                args.coeffs.display(),
                config.n_components,
                config.covariance_type.as_str(),
            );
        }
        facefit_sampler::fit(data.as_ref(), &config).map_err(|e| {
            let hint = "use a smaller --components, or --components auto, which skips such fits";
            fit_error(e, &args.coeffs, hint)
        })?
    };
    let summary = PriorFitSummary {
        n_samples: n,
        mean_log_likelihood: report.mean_log_likelihood,
        bic: gmm.bic(data.as_ref())?,
        n_iter: report.n_iter,
        converged: report.converged,
        reg_covar: config.reg_covar,
        n_init: config.n_init,
    };
    let prior = gmm.to_prior(Some(args.sigma), Some(summary));
    prior.validate()?;
    // The picture is staged first and put in place after the prior, so that a failure
    // replaces neither.
    let staged = match &args.picture {
        Some(path) => {
            let labels = gmm.predict(data.as_ref())?;
            let img = prior_picture(data.as_ref(), &labels, &prior);
            Some(crate::picture::stage_png(&img, path)?)
        }
        None => None,
    };
    // Atomically: a prior already at `--out` stays whole until the new one replaces it.
    crate::write_json(&args.out, &prior)?;
    if let Some(s) = staged {
        s.commit()?;
    }
    crate::say(&format!(
        "{} samples × {} dims → {} component(s), mean log-likelihood {:.4} nats, {} EM iterations ({}), {:.2} s; wrote {}",
        n,
        d,
        gmm.n_components(),
        report.mean_log_likelihood,
        report.n_iter,
        if report.converged {
            "converged"
        } else {
            "NOT converged"
        },
        report.init_seconds + report.em_seconds,
        args.out.display()
    ));
    if let Some(p) = &args.picture {
        crate::say(&format!("wrote {}", p.display()));
    }
    Ok(())
}

/// Width and height of one panel of [`prior_picture`], pixels.
const PANEL: (u32, u32) = (440, 450);

/// The fit drawn over the first coefficient pairs (up to three panels): each sample a dot
/// in the colour of `labels` (its most likely component), each component's mean a square
/// and its 1σ and 2σ ellipses (the marginal of Σ over the pair: the contours holding 39%
/// and 86% of a 2-D Gaussian's mass), with a legend of every component's weight in as
/// many rows as it needs (colours from `plot::series_colour`, distinct however many
/// components there are).
pub fn prior_picture(
    data: faer::MatRef<'_, f64>,
    labels: &[usize],
    prior: &facefit_sampler::IdentityPrior,
) -> image::RgbImage {
    use crate::plot::{self, Frame, Scatter};
    use facefit_sampler::CovarianceMatrix;
    let pairs: Vec<(usize, usize)> = [(0, 1), (2, 3), (4, 5)]
        .into_iter()
        .filter(|&(_, j)| j < data.ncols())
        .collect();
    let (title_h, row_h) = (50u32, 30u32);
    let width = PANEL.0 * pairs.len() as u32 + 20;
    // Legend: one swatch and weight per component, left to right, wrapping into rows.
    let mut legend = Vec::with_capacity(prior.components.len());
    let (mut x, mut row) = (20i64, 0u32);
    for (c, comp) in prior.components.iter().enumerate() {
        let text = format!("{}: weight {:.2}", c + 1, comp.weight);
        let entry_w = 20 + i64::from(crate::font::text_size(&text, 2).0);
        if x > 20 && x + entry_w > i64::from(width) - 10 {
            (x, row) = (20, row + 1);
        }
        legend.push((x, row, text));
        x += entry_w + 24;
    }
    let legend_h = 14 + row_h * (row + 1);
    let height = title_h + PANEL.1 + legend_h;
    let mut img = image::RgbImage::from_pixel(width, height, plot::BACKGROUND);
    let colour = plot::series_colour;
    // Dots half-way to white, so that the ellipses over them stay legible.
    let light = |c: usize| image::Rgb(colour(c).0.map(|v| ((u16::from(v) + 255) / 2) as u8));
    let title = format!(
        "{} component(s) over K = {}, {} samples; ellipses 1 and 2 sigma",
        prior.components.len(),
        prior.dim,
        data.nrows()
    );
    plot::label(
        &mut img,
        i64::from(width) / 2,
        i64::from(title_h) / 2,
        &title,
        2,
        plot::Align::Centre,
    );
    for (p, &(i, j)) in pairs.iter().enumerate() {
        let points: Vec<(f64, f64, image::Rgb<u8>)> = (0..data.nrows())
            .map(|r| (data[(r, i)], data[(r, j)], light(labels[r])))
            .collect();
        let mut curves = Vec::new();
        let mut markers = Vec::new();
        for (c, comp) in prior.components.iter().enumerate() {
            let cov = match &comp.covariance {
                CovarianceMatrix::Full(m) => [[m[i][i], m[i][j]], [m[j][i], m[j][j]]],
                CovarianceMatrix::Diag(v) => [[v[i], 0.0], [0.0, v[j]]],
            };
            let mean = (comp.mean[i], comp.mean[j]);
            for (k, w) in [(1.0, 1), (2.0, 2)] {
                curves.push(plot::Curve {
                    points: plot::ellipse(mean, cov, k, 96),
                    colour: colour(c),
                    width: w,
                });
            }
            markers.push((mean.0, mean.1, colour(c)));
        }
        let (title, x, y) = (
            format!("coefficients {} and {}", i + 1, j + 1),
            format!("alpha {}", i + 1),
            format!("alpha {}", j + 1),
        );
        let left = 10 + i64::from(PANEL.0) * p as i64;
        let area = Frame {
            left,
            top: i64::from(title_h),
            right: left + i64::from(PANEL.0),
            bottom: i64::from(title_h + PANEL.1),
        };
        let panel = Scatter {
            title: &title,
            x_label: &x,
            y_label: &y,
            points: &points,
            curves: &curves,
            markers: &markers,
        };
        plot::scatter_panel(&mut img, area, &panel);
    }
    for (c, (x, row, text)) in legend.iter().enumerate() {
        let y = i64::from(title_h + PANEL.1 + 7 + row_h * row + row_h / 2);
        crate::font::fill(&mut img, *x, y - 7, 14, 14, colour(c));
        plot::label(&mut img, x + 20, y, text, 2, plot::Align::Left);
    }
    img
}

/// Reads coefficients `[N, K]` from `.npy` or JSON; errors name the file and entry.
pub fn read_coefficients(path: &Path) -> Result<Mat<f64>> {
    let is_npy = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("npy"));
    let rows: Vec<Vec<f64>> = if is_npy {
        let bytes =
            std::fs::read(path).with_context(|| format!("{}: cannot read", path.display()))?;
        let (k, flat) = read_npy_f64(&bytes).with_context(|| path.display().to_string())?;
        flat.chunks(k.max(1)).map(<[f64]>::to_vec).collect()
    } else {
        let v: serde_json::Value = crate::read_json(path)?;
        const SHAPES: &str = "expected [[...], ...], [{\"identity\": [...]}, ...] or \
                              {\"scans\": [...]} (the params.json that train and fit write)";
        let (entries, prefix) = match &v {
            serde_json::Value::Object(o) => {
                match o.get("format") {
                    None => {}
                    Some(serde_json::Value::String(f)) if f == crate::cmd::train::PARAMS_FORMAT => {
                    }
                    Some(f) => bail!(
                        "{}: format: {f}, expected {:?} (the params.json that train and fit \
                         write) or no \"format\"",
                        path.display(),
                        crate::cmd::train::PARAMS_FORMAT
                    ),
                }
                if let Some(ver) = o.get("version")
                    && ver.as_u64() != Some(u64::from(crate::cmd::train::PARAMS_VERSION))
                {
                    bail!(
                        "{}: version: {ver}, this reader reads version {}",
                        path.display(),
                        crate::cmd::train::PARAMS_VERSION
                    );
                }
                match o.get("scans") {
                    Some(serde_json::Value::Array(a)) => (a, "scans"),
                    Some(other) => bail!(
                        "{}: scans: {}, expected an array of per-scan entries",
                        path.display(),
                        json_kind(other)
                    ),
                    None => bail!("{}: an object without \"scans\", {SHAPES}", path.display()),
                }
            }
            serde_json::Value::Array(a) => (a, ""),
            other => bail!("{}: {}, {SHAPES}", path.display(), json_kind(other)),
        };
        if entries.is_empty() {
            let what = if prefix.is_empty() {
                "an empty array"
            } else {
                "scans: empty"
            };
            bail!("{}: {what}, expected one entry per scan", path.display());
        }
        entries
            .iter()
            .enumerate()
            .map(|(i, e)| {
                let (arr, field) = match (e.get("identity"), e.get("params")) {
                    (Some(a), _) => (a, format!("{prefix}[{i}].identity")),
                    (None, Some(p)) => (
                        p.get("identity").unwrap_or(&serde_json::Value::Null),
                        format!("{prefix}[{i}].params.identity"),
                    ),
                    (None, None) => (e, format!("{prefix}[{i}]")),
                };
                let Some(a) = arr.as_array() else {
                    let found = if arr.is_null() {
                        "absent"
                    } else {
                        json_kind(arr)
                    };
                    bail!(
                        "{}: {field}: {found}, expected an array of numbers (or an object with \
                         \"identity\")",
                        path.display()
                    );
                };
                a.iter()
                    .enumerate()
                    .map(|(j, x)| {
                        x.as_f64().with_context(|| {
                            format!(
                                "{}: {field}[{j}]: {}, expected a number",
                                path.display(),
                                json_kind(x)
                            )
                        })
                    })
                    .collect::<Result<Vec<f64>>>()
            })
            .collect::<Result<_>>()?
    };
    let n = rows.len();
    if n == 0 {
        bail!("{}: no coefficient rows", path.display());
    }
    let k = rows[0].len();
    if k == 0 {
        bail!(
            "{}: {n} rows of 0 coefficients, expected K ≥ 1 identity coefficients per row",
            path.display()
        );
    }
    if let Some((i, r)) = rows.iter().enumerate().find(|(_, r)| r.len() != k) {
        bail!(
            "{}: row {i} has {} coefficients, row 0 has {k}",
            path.display(),
            r.len()
        );
    }
    if let Some(i) = rows.iter().position(|r| r.iter().any(|x| !x.is_finite())) {
        bail!(
            "{}: row {i} holds a NaN or infinite coefficient",
            path.display()
        );
    }
    Ok(Mat::from_fn(n, k, |r, c| rows[r][c]))
}

/// A C-ordered 2-D float64 or float32 `.npy` array as (K, its N·K values as f64), with no
/// bytes after the data; the errors say what is wrong with the array (the caller names the file).
fn read_npy_f64(bytes: &[u8]) -> Result<(usize, Vec<f64>)> {
    let mut data = bytes;
    let npy = match facefit_model::file::npy_header(&mut data) {
        Ok(header) => npyz::NpyFile::with_header(header, data),
        Err(e) if e.kind() == std::io::ErrorKind::FileTooLarge => bail!("{e}"),
        Err(e) => return Err(e).context("not a .npy file (its header cannot be read)"),
    };
    let shape = npy.shape().to_vec();
    if shape.len() != 2 {
        bail!("shape {shape:?}, expected [N, K]");
    }
    if shape[1] == 0 {
        bail!(
            "shape {shape:?}: rows of 0 coefficients, expected K ≥ 1 identity coefficients per row"
        );
    }
    if npy.order() == npyz::Order::Fortran {
        bail!("Fortran-ordered arrays are not supported; save with np.ascontiguousarray");
    }
    let dtype = npy.dtype();
    let descr = dtype.descr();
    let item = match &dtype {
        npyz::DType::Plain(t)
            if t.type_char() == npyz::TypeChar::Float && matches!(t.size_field(), 4 | 8) =>
        {
            t.size_field()
        }
        _ => bail!("dtype {descr}: expected float64 or float32 data ('<f8' or '<f4')"),
    };
    let header = npy.header().clone();
    let data = npy.into_inner();
    let want = shape[0]
        .checked_mul(shape[1])
        .and_then(|len| len.checked_mul(item))
        .with_context(|| format!("shape {shape:?} is too large"))?;
    if (data.len() as u64) < want {
        bail!(
            "truncated: a {descr} array of shape {shape:?} needs {want} bytes of data after \
             its header, found {}",
            data.len()
        );
    }
    if (data.len() as u64) > want {
        // numpy writes nothing after the array: more bytes mean a shape that undercounts
        // the data (rows that would be silently left out) or two files run together.
        bail!(
            "{} bytes after the data: a {descr} array of shape {shape:?} is {want} bytes \
             after its header, found {}; expected the file to end with the array, as \
             np.save writes it",
            data.len() as u64 - want,
            data.len()
        );
    }
    let npy = npyz::NpyFile::with_header(header, data);
    let flat = if item == 8 {
        npy.into_vec::<f64>()?
    } else {
        npy.into_vec::<f32>()?.into_iter().map(f64::from).collect()
    };
    Ok((shape[1] as usize, flat))
}

/// A fit's error with the coefficients' file: a value it refused is named as in that file,
/// an EM failure is said to have come from fitting it; a degenerate component's error ends
/// with `hint` (what to change on the command line).
fn fit_error(e: facefit_sampler::SamplerError, coeffs: &Path, hint: &str) -> anyhow::Error {
    use facefit_sampler::SamplerError;
    match e {
        e @ (SamplerError::Invalid { .. } | SamplerError::Json { .. }) => e.in_file(coeffs).into(),
        e @ SamplerError::Degenerate(_) => {
            anyhow::anyhow!("fitting {}: {e} ({hint})", coeffs.display())
        }
        e => anyhow::Error::new(e).context(format!("fitting {}", coeffs.display())),
    }
}
