//! `facefit train` (learn the identity basis on registered scans) and `facefit evaluate`
//! (the acceptance figures: held-out least-squares error of a basis against the clean-PCA,
//! oracle and mean-face references, and recovered neck angles).
//!
//! A run folder holds `model.npz`, `params.json` (`data_schema/scan_params.schema.json`),
//! `train_log.jsonl` (`data_schema/train_log.schema.json`), `checkpoint.bin`, and
//! `report/loss.png`, `report/error.png`.

use super::synth::Truth;
use crate::picture::{self, View};
use anyhow::{Context, Result, bail};
use facefit_fit::evaluate::{clean_pca_basis, error_stats, fit_rms_mm, scan_params};
use facefit_fit::problem::{Basis, N_POSE, Params, Problem};
use facefit_fit::{FitError, TrainConfig, Trainer};
use facefit_model::PoseParams;
use faer::Mat;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// Arguments of `facefit train`.
#[derive(clap::Args, Debug)]
#[command(
    after_help = "Example:\n  facefit train --model base.npz --scans scans/ --components 53 --config fit/default.toml --out run/\n  (Ctrl-C writes run/checkpoint.bin; continue with --resume run/)"
)]
pub struct Args {
    /// Base model (.npz): template, expressions and rig are kept; the identity basis is learned.
    #[arg(long)]
    pub model: PathBuf,
    /// Folder of registered scans (.ply/.obj) in the model's topology.
    #[arg(long)]
    pub scans: PathBuf,
    /// Number of identity components K.
    #[arg(long)]
    pub components: usize,
    /// Training recipe (TOML).
    #[arg(long, default_value = "fit/default.toml")]
    pub config: PathBuf,
    /// Run folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Continue from RUN/checkpoint.bin.
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Override the recipe's max_iters.
    #[arg(long)]
    pub max_iters: Option<usize>,
    /// Restrict the vertex data term to this model region (e.g. face).
    #[arg(long)]
    pub region: Option<String>,
    /// Stop (as on Ctrl-C, writing a checkpoint) after this many iterations of this call.
    #[arg(long, hide = true)]
    pub stop_after: Option<usize>,
}

/// `params.json`: per-scan parameters.
#[derive(serde::Serialize, serde::Deserialize, Debug)]
pub struct ScanParamsFile {
    /// `"facefit-scan-params"`.
    pub format: String,
    /// 1.
    pub version: u32,
    /// One entry per scan, in file-name order.
    pub scans: Vec<ScanEntry>,
}

/// One scan's fitted parameters.
#[derive(serde::Serialize, serde::Deserialize, Debug)]
pub struct ScanEntry {
    /// File name of the scan.
    pub file: String,
    /// Fitted parameters.
    pub params: PoseParams,
    /// Vertex error of the fit.
    pub error: facefit_fit::evaluate::ErrorStats,
}

/// What [`prepare`] returns: the base model, the recipe, the scan paths and their
/// positions (`[N][V]`, cm).
pub type Prepared = (
    facefit_model::FaceModel,
    TrainConfig,
    Vec<PathBuf>,
    Vec<Vec<[f64; 3]>>,
);

/// Reads and checks everything a fit needs before any work.
pub fn prepare(model_path: &Path, scans_dir: &Path, config_path: &Path) -> Result<Prepared> {
    let config = TrainConfig::load(config_path)?;
    let model = facefit_model::file::load(model_path)?;
    let files = facefit_fit::scan_files(scans_dir)?;
    let scans = facefit_fit::read_scans(&model, &files)?;
    Ok((model, config, files, scans))
}

fn zero_params(problem: &Problem, k: usize) -> Params {
    let (nv, n, e) = (
        problem.n_vertices(),
        problem.n_scans(),
        problem.model.n_expressions(),
    );
    use facefit_fit::Tensor;
    Params {
        basis: Tensor::zeros(3 * nv, k),
        identity: Tensor::zeros(k, n),
        expression: Tensor::zeros(e, n),
        pose: Tensor::zeros(N_POSE, n),
        translation: Tensor::zeros(3, n),
    }
}

/// Runs Adam to the end with a progress bar, the JSONL log and checkpoints. Returns false
/// when interrupted (checkpoint written).
pub fn optimise(
    trainer: &mut Trainer,
    out: &Path,
    stop_after: Option<usize>,
    label: &str,
) -> Result<bool> {
    std::fs::create_dir_all(out).with_context(|| format!("{}: cannot create", out.display()))?;
    let stop = Arc::new(AtomicBool::new(false));
    {
        let s = stop.clone();
        // A second handler cannot be installed in one process; tests run one per process.
        let _ = ctrlc::set_handler(move || s.store(true, Ordering::SeqCst));
    }
    let log_path = out.join("train_log.jsonl");
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("{}: cannot open", log_path.display()))?;
    let ckpt = out.join("checkpoint.bin");
    let total = trainer.config.max_iters as u64;
    let bar = indicatif::ProgressBar::new(total);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{prefix} [{elapsed_precise}] {bar:30} {pos}/{len} ETA {eta} {msg}",
        )
        .expect("template"),
    );
    bar.set_prefix(label.to_string());
    bar.set_position(trainer.iteration as u64);
    let mut taken = 0usize;
    while !trainer.done() {
        if stop.load(Ordering::SeqCst) || stop_after.is_some_and(|s| taken >= s) {
            crate::write_atomic(&ckpt, &trainer.checkpoint())?;
            bar.abandon_with_message("interrupted");
            crate::say(&format!(
                "interrupted at iteration {}: checkpoint {}",
                trainer.iteration,
                ckpt.display()
            ));
            return Ok(false);
        }
        let report = match trainer.step() {
            Ok(r) => r,
            Err(e @ FitError::NonFinite { .. }) => {
                crate::write_atomic(&ckpt, &trainer.checkpoint())?;
                bar.abandon();
                bail!("{e}; the last good state is in {}", ckpt.display());
            }
            Err(e) => return Err(e.into()),
        };
        taken += 1;
        let mut line = serde_json::json!({
            "iteration": report.iteration,
            "loss": report.loss,
            "lr_factor": report.lr_factor,
            "seconds": report.seconds,
        });
        for (n, v) in &report.terms {
            line["terms"][n] = serde_json::json!(v);
        }
        writeln!(log, "{line}").with_context(|| format!("{}: cannot write", log_path.display()))?;
        bar.set_message(format!(
            "loss {:.5} ({:.2} s/it)",
            report.loss, report.seconds
        ));
        bar.inc(1);
        let every = trainer.config.checkpoint_every;
        if every > 0 && trainer.iteration.is_multiple_of(every) {
            crate::write_atomic(&ckpt, &trainer.checkpoint())?;
        }
    }
    bar.finish();
    crate::write_atomic(&ckpt, &trainer.checkpoint())?;
    Ok(true)
}

/// Writes `params.json` for the trainer's scans; returns the per-scan errors.
pub fn write_params(
    trainer: &Trainer,
    files: &[PathBuf],
    path: &Path,
) -> Result<Vec<facefit_fit::evaluate::ErrorStats>> {
    let posed = trainer.posed();
    let mut entries = Vec::new();
    let mut stats = Vec::new();
    for (s, f) in files.iter().enumerate() {
        let e = error_stats(posed.col(s), trainer.problem.scans.col(s));
        stats.push(e);
        entries.push(ScanEntry {
            file: f
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
            params: scan_params(&trainer.problem.model, &trainer.params, s),
            error: e,
        });
    }
    crate::write_json(
        path,
        &ScanParamsFile {
            format: "facefit-scan-params".into(),
            version: 1,
            scans: entries,
        },
    )?;
    Ok(stats)
}

fn loss_curve(log: &Path, out: &Path) -> Result<()> {
    use image::{Rgb, RgbImage};
    let text = std::fs::read_to_string(log).unwrap_or_default();
    let losses: Vec<f64> = text
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| v["loss"].as_f64())
        .filter(|x| *x > 0.0)
        .map(f64::log10)
        .collect();
    let (w, h, m) = (640u32, 400u32, 40u32);
    let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    for x in m..w - m {
        img.put_pixel(x, h - m, Rgb([0, 0, 0]));
    }
    for y in m..h - m {
        img.put_pixel(m, y, Rgb([0, 0, 0]));
    }
    if losses.len() >= 2 {
        let (lo, hi) = losses
            .iter()
            .fold((f64::MAX, f64::MIN), |(a, b), &x| (a.min(x), b.max(x)));
        let span = (hi - lo).max(1e-12);
        let px = |i: usize, y: f64| {
            let x = m as f64 + (w - 2 * m) as f64 * i as f64 / (losses.len() - 1) as f64;
            let yy = (h - m) as f64 - (h - 2 * m) as f64 * (y - lo) / span;
            (x, yy)
        };
        for i in 1..losses.len() {
            let (x0, y0) = px(i - 1, losses[i - 1]);
            let (x1, y1) = px(i, losses[i]);
            let steps = ((x1 - x0).abs().max((y1 - y0).abs()) as usize).max(1);
            for t in 0..=steps {
                let f = t as f64 / steps as f64;
                let (x, y) = (x0 + f * (x1 - x0), y0 + f * (y1 - y0));
                for d in 0..2 {
                    let (xi, yi) = (x as u32, (y as u32 + d).min(h - 1));
                    if xi < w {
                        img.put_pixel(xi, yi, Rgb([200, 30, 30]));
                    }
                }
            }
        }
    }
    picture::save_png(&img, out)
}

fn error_picture(trainer: &Trainer, out: &Path) -> Result<f64> {
    let posed = trainer.posed();
    let nv = trainer.problem.n_vertices();
    let n = trainer.problem.n_scans();
    let mut err = vec![0.0; nv];
    for s in 0..n {
        let (a, b) = (posed.col(s), trainer.problem.scans.col(s));
        for v in 0..nv {
            let d: f64 = (0..3).map(|c| (a[3 * v + c] - b[3 * v + c]).powi(2)).sum();
            err[v] += 10.0 * d.sqrt() / n as f64;
        }
    }
    let mut sorted = err.clone();
    sorted.sort_by(f64::total_cmp);
    let scale = sorted[(sorted.len() * 99) / 100].max(1e-9);
    let colours: Vec<[f64; 3]> = err.iter().map(|e| picture::heat(e / scale)).collect();
    let model = &trainer.problem.model;
    let img = picture::render(
        &model.template,
        &super::import_ict::visible_shell(model),
        &colours,
        &[View::Front, View::Side],
        512,
    );
    picture::save_png(&img, out)?;
    Ok(scale)
}

/// Trains and writes the run folder.
pub fn run(args: Args) -> Result<()> {
    let (model, mut config, files, scans) = prepare(&args.model, &args.scans, &args.config)?;
    if let Some(m) = args.max_iters {
        config.max_iters = m;
    }
    let k = args.components;
    if k == 0 || k > scans.len() {
        bail!(
            "--components {k}: must be between 1 and the number of scans ({})",
            scans.len()
        );
    }
    let problem = Problem::new(
        &model,
        &scans,
        args.region.as_deref(),
        &config.surface_region,
    )?;
    let mut trainer = match &args.resume {
        Some(dir) => {
            let path = dir.join("checkpoint.bin");
            let bytes =
                std::fs::read(&path).with_context(|| format!("{}: cannot read", path.display()))?;
            let params = zero_params(&problem, k);
            let mut t = Trainer::new(problem, config.clone(), params, Basis::Learned);
            t.restore(&bytes, &path)?;
            crate::say(&format!(
                "resumed {} at iteration {}",
                path.display(),
                t.iteration
            ));
            t
        }
        None => {
            let start = std::time::Instant::now();
            let params = match config.init {
                facefit_fit::Init::Base => facefit_fit::init::initialise_with_base(
                    &problem,
                    k,
                    config.init_rounds,
                    config.init_smoothing,
                )?,
                facefit_fit::Init::Pca => {
                    facefit_fit::init::initialise(&problem, k, config.init_rounds)?
                }
            };
            let t = Trainer::new(problem, config.clone(), params, Basis::Learned);
            crate::say(&format!(
                "initialised in {:.1} s; loss {:.5}",
                start.elapsed().as_secs_f64(),
                t.evaluate().last().map_or(0.0, |x| x.1)
            ));
            // A fresh run starts a fresh log.
            let _ = std::fs::remove_file(args.out.join("train_log.jsonl"));
            t
        }
    };
    let start = std::time::Instant::now();
    if !optimise(&mut trainer, &args.out, args.stop_after, "train")? {
        return Ok(());
    }
    // Gauge fix, then write everything.
    let (phi, alpha) = facefit_fit::gauge::fix_gauge(
        trainer.params.basis.as_mat(),
        trainer.params.identity.as_mat(),
    )?;
    trainer.params.basis = facefit_fit::Tensor::from_mat(phi.as_ref());
    trainer.params.identity = facefit_fit::Tensor::from_mat(alpha.as_ref());
    let mut learned = model.clone();
    learned.identity_basis = Mat::from_fn(phi.nrows(), phi.ncols(), |i, j| phi[(i, j)]);
    learned.notes.push(format!(
        "identity basis learned by facefit train from {} scans in {}, K = {k}",
        files.len(),
        args.scans.display()
    ));
    facefit_model::file::save(&learned, &args.out.join("model.npz"))?;
    let stats = write_params(&trainer, &files, &args.out.join("params.json"))?;
    let report = args.out.join("report");
    std::fs::create_dir_all(&report)?;
    loss_curve(&args.out.join("train_log.jsonl"), &report.join("loss.png"))?;
    let scale = error_picture(&trainer, &report.join("error.png"))?;
    let rms = (stats.iter().map(|s| s.rms_mm * s.rms_mm).sum::<f64>() / stats.len() as f64).sqrt();
    crate::say(&format!(
        "trained {} iterations in {:.1} s; training fit RMS {rms:.3} mm; wrote {}/model.npz, params.json, report/ (heatmap scale {scale:.2} mm)",
        trainer.iteration,
        start.elapsed().as_secs_f64(),
        args.out.display()
    ));
    Ok(())
}

/// Arguments of `facefit evaluate`.
#[derive(clap::Args, Debug)]
#[command(
    after_help = "Example:\n  facefit evaluate --model run/model.npz --base base.npz --train-truth scans/truth.json --heldout heldout/ --params run/params.json"
)]
pub struct EvaluateArgs {
    /// Learned model (.npz).
    #[arg(long)]
    pub model: PathBuf,
    /// Base model the training scans were drawn from (.npz).
    #[arg(long)]
    pub base: PathBuf,
    /// truth.json of the training scans (for the clean-PCA reference and neck angles).
    #[arg(long)]
    pub train_truth: PathBuf,
    /// Folder of held-out neutral identities.
    #[arg(long)]
    pub heldout: PathBuf,
    /// params.json of the training run (for the neck-angle error).
    #[arg(long)]
    pub params: Option<PathBuf>,
    /// Write the figures as JSON here.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Computes and prints the acceptance figures.
pub fn evaluate(args: EvaluateArgs) -> Result<()> {
    let learned = facefit_model::file::load(&args.model)?;
    let base = facefit_model::file::load(&args.base)?;
    let truth: Truth = crate::read_json(&args.train_truth)?;
    let files = facefit_fit::scan_files(&args.heldout)?;
    let held = facefit_fit::read_scans(&base, &files)?;
    let k = learned.n_identity();
    let mean = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
    let alphas: Vec<Vec<f64>> = truth
        .scans
        .iter()
        .map(|s| s.params.identity.clone())
        .collect();
    let clean = clean_pca_basis(&base, &alphas, k)?;
    let oracle = base.identity_basis.subcols(0, k.min(base.n_identity()));
    let r_learned = mean(&fit_rms_mm(
        &base.template,
        learned.identity_basis.as_ref(),
        &held,
    )?);
    let r_clean = mean(&fit_rms_mm(&base.template, clean.as_ref(), &held)?);
    let r_oracle = mean(&fit_rms_mm(&base.template, oracle, &held)?);
    let r_mean = mean(&fit_rms_mm(
        &base.template,
        Mat::<f64>::zeros(3 * base.n_vertices(), 0).as_ref(),
        &held,
    )?);
    crate::say(&format!(
        "held-out identities: {} (K = {k}); RMS vertex error of the least-squares fit, mm:",
        held.len()
    ));
    crate::say(&format!(
        "  learned basis   {r_learned:.3}  ({:+.1}% vs clean PCA)",
        100.0 * (r_learned / r_clean - 1.0)
    ));
    crate::say(&format!("  clean PCA       {r_clean:.3}"));
    crate::say(&format!("  ICT first {k}    {r_oracle:.3}"));
    crate::say(&format!("  mean face       {r_mean:.3}"));
    let mut neck = serde_json::Value::Null;
    if let Some(p) = &args.params {
        let fitted: ScanParamsFile = crate::read_json(p)?;
        let mut errs = Vec::new();
        for e in &fitted.scans {
            let t = truth
                .scans
                .iter()
                .find(|t| t.file == e.file)
                .with_context(|| format!("{}: {} not in truth.json", p.display(), e.file))?;
            let (a, b) = (
                e.params.pose.get("neck").copied().unwrap_or_default(),
                t.params.pose.get("neck").copied().unwrap_or_default(),
            );
            for c in 0..3 {
                errs.push((a[c] - b[c]).abs().to_degrees());
            }
        }
        let max = errs.iter().fold(0.0f64, |m, x| m.max(*x));
        let rms = mean(&errs);
        crate::say(&format!(
            "  neck angles: max error {max:.3}°, RMS {rms:.3}° over {} scans",
            fitted.scans.len()
        ));
        neck = serde_json::json!({"max_deg": max, "rms_deg": rms});
    }
    if let Some(out) = &args.out {
        crate::write_json(
            out,
            &serde_json::json!({"components": k, "n_heldout": held.len(), "learned_mm": r_learned, "clean_pca_mm": r_clean,
                "oracle_mm": r_oracle, "mean_face_mm": r_mean, "neck": neck}),
        )?;
    }
    let _ = N_POSE;
    Ok(())
}
