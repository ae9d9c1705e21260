//! `facefit train` (learn the identity basis on registered scans) and `facefit evaluate`
//! (the acceptance figures: held-out least-squares error of a basis against the clean-PCA,
//! oracle and mean-face references, and recovered neck angles).
//!
//! A run folder holds `model.npz`, `params.json` (`data_schema/scan_params.schema.json`),
//! `train_log.jsonl` (`data_schema/train_log.schema.json`), `checkpoint.bin`, and the
//! report: `report/loss.png` (the total and each weighted term against the iteration, log
//! scale, with a legend), `report/error.png` (per-vertex RMS error of the training fit over
//! the scans, mm, front and side, with a colour bar) and `report/report.json`
//! (`data_schema/train_report.schema.json`: final loss, error figures and the process's peak
//! resident memory). A folder holds one run: a fresh run refuses a folder with another's
//! outputs unless `--overwrite`, which removes them as the new run starts.

use super::synth::Truth;
use crate::picture::{self, View};
use anyhow::{Context, Result, bail};
use facefit_fit::evaluate::{
    FitErrors, clean_pca_basis, error_stats, fit_errors, fit_rms_mm, scan_params,
};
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
    after_help = "Example:\n  facefit train --model base.npz --scans scans/ --components 53 --out run/\n  (the built-in recipe, fit/default.toml; --config recipe.toml trains with another)\n  (Ctrl-C or SIGTERM writes run/checkpoint.bin and exits with status 130; continue with --resume run/;\n   a folder that holds a run is refused unless --resume or --overwrite is given;\n   --resume run/ --out other/ continues it in an empty other/, its log starting with run/'s)\n\nWrites run/model.npz, params.json, train_log.jsonl and report/: loss.png (each loss term\nper iteration), error.png (per-vertex error heatmap, mm) and report.json (peak memory)."
)]
pub struct Args {
    /// Base model (.npz): template, expressions and rig are kept; the identity basis is learned.
    #[arg(long)]
    pub model: PathBuf,
    /// Folder of registered scans (.ply/.obj) in the model's topology; hidden files (.name)
    /// are skipped.
    #[arg(long)]
    pub scans: PathBuf,
    /// Number of identity components K.
    #[arg(long)]
    pub components: usize,
    /// Training recipe (TOML); without it, the built-in recipe (`fit/default.toml` of the
    /// source tree, compiled in).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Run folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Continue from RUN/checkpoint.bin, with the recipe (and max_iters) the run was
    /// trained with unless --config (or --max-iters) is given.
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Override the recipe's max_iters.
    #[arg(long)]
    pub max_iters: Option<usize>,
    /// Start afresh in an --out folder that holds an earlier run's outputs (its checkpoint,
    /// log, model, parameters and report are removed once the new run's initialisation has
    /// succeeded); without it such a folder is refused.
    #[arg(long, conflicts_with = "resume")]
    pub overwrite: bool,
    /// Restrict the vertex data term to this model region (e.g. face). A resumed run keeps
    /// the region it was trained with unless this names another.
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

/// `params.json`'s `format`.
pub const PARAMS_FORMAT: &str = "facefit-scan-params";
/// `params.json`'s `version`.
pub const PARAMS_VERSION: u32 = 1;

impl ScanParamsFile {
    /// Reads `params.json` at `path` for `facefit evaluate` and checks it against the
    /// learned model and the training truth ([`ScanParamsFile::check`]); errors name the
    /// file and the field.
    pub fn read(
        path: &Path,
        model: &facefit_model::FaceModel,
        truth: &Truth,
        truth_path: &Path,
    ) -> Result<ScanParamsFile> {
        let file: ScanParamsFile = crate::read_json_format(
            path,
            PARAMS_FORMAT,
            "the params.json that train and fit write",
        )?;
        if let Err(e) = file.check(model, truth, truth_path) {
            bail!("{}: {e}", path.display());
        }
        Ok(file)
    }

    /// Checks what `evaluate` relies on: `version` as
    /// `data_schema/scan_params.schema.json` says, one entry for each scan of the training
    /// truth (`truth`, read from `truth_path`) and no other, each listed once, and each
    /// entry's parameters against the learned `model`: all `K` identity coefficients,
    /// expressions and joints the model has, every value finite, and the neck angles that
    /// are compared. The error names the field.
    pub fn check(
        &self,
        model: &facefit_model::FaceModel,
        truth: &Truth,
        truth_path: &Path,
    ) -> Result<(), String> {
        if self.version != PARAMS_VERSION {
            return Err(format!(
                "version: {}, this reader reads version {PARAMS_VERSION}",
                self.version
            ));
        }
        if self.scans.is_empty() {
            return Err("scans: empty, expected one entry per training scan".into());
        }
        let k = model.n_identity();
        let mut seen = std::collections::BTreeMap::new();
        for (i, entry) in self.scans.iter().enumerate() {
            if let Some(j) = seen.insert(entry.file.as_str(), i) {
                return Err(format!(
                    "scans[{i}].file: {:?} is listed twice (also scans[{j}])",
                    entry.file
                ));
            }
            if !truth.scans.iter().any(|t| t.file == entry.file) {
                return Err(format!(
                    "scans[{i}].file: {:?} is not in {}; expected the parameters of the scans it lists",
                    entry.file,
                    truth_path.display()
                ));
            }
            let at = format!("scans[{i}].params");
            let p = &entry.params;
            if p.identity.len() != k {
                return Err(format!(
                    "{at}.identity: {} coefficients, --model has K = {k} (parameters of another model?)",
                    p.identity.len()
                ));
            }
            p.to_theta(model).map_err(|e| format!("{at}: {e}"))?;
            if !p.pose.contains_key("neck") {
                return Err(format!(
                    "{at}.pose.neck: absent, expected the fitted neck angles (evaluate compares them with the truth's)"
                ));
            }
        }
        let missing: Vec<&str> = truth
            .scans
            .iter()
            .map(|t| t.file.as_str())
            .filter(|f| !seen.contains_key(f))
            .collect();
        if !missing.is_empty() {
            return Err(format!(
                "scans: {} {}, {} lists {} scans ({}{} without one); expected the parameters of every training scan",
                self.scans.len(),
                if self.scans.len() == 1 {
                    "entry"
                } else {
                    "entries"
                },
                truth_path.display(),
                truth.scans.len(),
                missing[..missing.len().min(3)].join(", "),
                if missing.len() > 3 { ", …" } else { "" }
            ));
        }
        Ok(())
    }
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

/// Reads and checks everything a fit needs before any work: the recipe at `config_path`,
/// or the built-in one ([`TrainConfig::default_recipe`]) when none is given.
pub fn prepare(
    model_path: &Path,
    scans_dir: &Path,
    config_path: Option<&Path>,
    data_region: Option<&str>,
) -> Result<Prepared> {
    let config = match config_path {
        Some(path) => TrainConfig::load(path)?,
        None => TrainConfig::default_recipe(),
    };
    let model = facefit_model::file::load(model_path)?;
    // The regions are named before the scans are read.
    let recipe = config_path.map_or("the built-in recipe".into(), |p| p.display().to_string());
    facefit_fit::problem::check_region(&model, &config.surface_region)
        .with_context(|| format!("{recipe}: surface_region"))?;
    if let Some(name) = data_region {
        facefit_fit::problem::check_region(&model, name).context("--region")?;
    }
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

/// Runs Adam to the end with a progress bar, the JSONL log and, with `checkpoints`,
/// `out/checkpoint.bin`. Returns false when interrupted (the checkpoint written).
/// `resumed_from` is the checkpoint the trainer was restored from and its iteration, for
/// a loss that turns non-finite to say which checkpoint of this run is left.
pub fn optimise(
    trainer: &mut Trainer,
    out: &Path,
    stop_after: Option<usize>,
    label: &str,
    checkpoints: bool,
    resumed_from: Option<(&Path, usize)>,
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
    // A periodic checkpoint before its step has succeeded.
    let next = out.join(".checkpoint.next.bin");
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
    let first = trainer.iteration;
    // The iteration of the last checkpoint this call wrote from a step that succeeded.
    let mut saved: Option<usize> = None;
    while !trainer.done() {
        if stop.load(Ordering::SeqCst) || stop_after.is_some_and(|s| taken >= s) {
            bar.abandon_with_message("interrupted");
            if checkpoints {
                facefit_mesh::write_atomic(&ckpt, |w| trainer.write_checkpoint(w))?;
                crate::say(&format!(
                    "interrupted at iteration {}: checkpoint {}",
                    trainer.iteration,
                    ckpt.display()
                ));
            } else {
                crate::say(&format!(
                    "interrupted at iteration {}: nothing written",
                    trainer.iteration
                ));
            }
            return Ok(false);
        }
        // At a checkpoint iteration (past the call's first: a fresh start is cheap to redo,
        // a resumed one is on disk) the state is written beside the checkpoint and renamed
        // onto it only once its step has succeeded (loss and gradients finite), so that the
        // checkpoint on disk is always one whose loss was finite: a run that turns
        // non-finite keeps the last good one. (Written to disk first rather than held: the
        // state is about 100 MB for ICT's 101 scans.)
        let (every, at) = (trainer.config.checkpoint_every, trainer.iteration);
        let pending = if checkpoints && every > 0 && at > first && at.is_multiple_of(every) {
            facefit_mesh::write_atomic(&next, |w| trainer.write_checkpoint(w))?;
            Some(at)
        } else {
            None
        };
        let stepped = trainer.step();
        if stepped.is_err() && pending.is_some() {
            let _ = std::fs::remove_file(&next);
        }
        let report = match stepped {
            Ok(r) => r,
            Err(e @ FitError::NonFinite { .. }) => {
                bar.abandon();
                // Only a checkpoint of this run is spoken of: one this call wrote, or the
                // one it resumed from.
                let kept = match (saved, resumed_from) {
                    _ if !checkpoints => bail!("{e}"),
                    (Some(i), _) => format!(
                        "the last good checkpoint of this run, of iteration {i}, is kept in {}",
                        ckpt.display()
                    ),
                    (None, Some((from, i))) => format!(
                        "the checkpoint it resumed from, {} (iteration {i}), is kept",
                        from.display()
                    ),
                    (None, None) => format!(
                        "this run has no checkpoint: none was written before it (checkpoint_every = {every})"
                    ),
                };
                bail!("{e}; {kept}");
            }
            Err(e) => return Err(e.into()),
        };
        if let Some(i) = pending {
            std::fs::rename(&next, &ckpt)
                .with_context(|| format!("{}: cannot write", ckpt.display()))?;
            saved = Some(i);
        }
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
    }
    bar.finish();
    if checkpoints {
        facefit_mesh::write_atomic(&ckpt, |w| trainer.write_checkpoint(w))?;
    }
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
            format: PARAMS_FORMAT.into(),
            version: 1,
            scans: entries,
        },
    )?;
    Ok(stats)
}

/// One record of `train_log.jsonl` as the report reads it.
#[derive(Clone, Debug, PartialEq)]
pub struct LogRecord {
    /// 0-based iteration.
    pub iteration: u64,
    /// Total loss.
    pub loss: f64,
    /// Each weighted term by name.
    pub terms: std::collections::BTreeMap<String, f64>,
}

/// Reads the training log, one record per iteration in iteration order. A resumed run
/// appends to the log and may repeat iterations logged after its checkpoint; the last
/// record of an iteration wins. Unreadable lines are skipped (the log is for people).
pub fn read_log(path: &Path) -> Vec<LogRecord> {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let mut by_iteration = std::collections::BTreeMap::new();
    for v in text
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
    {
        let (Some(iteration), Some(loss)) = (v["iteration"].as_u64(), v["loss"].as_f64()) else {
            continue;
        };
        let terms = v["terms"]
            .as_object()
            .map(|t| {
                t.iter()
                    .filter_map(|(k, x)| Some((k.clone(), x.as_f64()?)))
                    .collect()
            })
            .unwrap_or_default();
        by_iteration.insert(
            iteration,
            LogRecord {
                iteration,
                loss,
                terms,
            },
        );
    }
    by_iteration.into_values().collect()
}

/// Size of `report/loss.png`, pixels.
pub const LOSS_PNG_SIZE: (u32, u32) = (900, 600);

/// Draws the loss curve: the total and each weighted term against the iteration, log-scale
/// loss. Terms are listed by their last value, largest first (the legend then reads in the
/// order the lines end); a term that is 0 throughout has no line and says so in the legend.
pub fn loss_chart(records: &[LogRecord]) -> image::RgbImage {
    use crate::plot::{INK, LogChart, Series, log_line_chart, series_colour};
    let mut names: Vec<(String, f64)> = Vec::new();
    for r in records {
        for (n, v) in &r.terms {
            match names.iter_mut().find(|(m, _)| m == n) {
                Some(e) => e.1 = *v,
                None => names.push((n.clone(), *v)),
            }
        }
    }
    names.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    let mut series = vec![Series {
        name: "total".into(),
        colour: INK,
        width: 5,
        points: records
            .iter()
            .map(|r| (r.iteration as f64, r.loss))
            .collect(),
    }];
    for (k, (name, _)) in names.iter().enumerate() {
        let points: Vec<(f64, f64)> = records
            .iter()
            .map(|r| {
                let v = r.terms.get(name).copied().unwrap_or(f64::NAN);
                (r.iteration as f64, v)
            })
            .collect();
        let drawn = points.iter().any(|p| p.1 > 0.0);
        series.push(Series {
            name: if drawn {
                name.clone()
            } else {
                format!("{name} = 0")
            },
            colour: series_colour(k),
            width: 2,
            points,
        });
    }
    let title = match records.last() {
        Some(r) => format!(
            "Training loss: {} at iteration {}",
            short(r.loss),
            r.iteration
        ),
        None => "Training loss: no iterations logged".into(),
    };
    log_line_chart(&LogChart {
        title: &title,
        x_label: "iteration",
        y_label: "loss",
        series: &series,
        size: LOSS_PNG_SIZE,
        min_x_step: 1.0,
    })
}

/// Four significant digits, in exponent form outside [0.01, 10⁴).
fn short(x: f64) -> String {
    if x != 0.0 && !(1e-2..1e4).contains(&x.abs()) {
        format!("{x:.3e}")
    } else {
        format!("{x:.4}")
    }
}

/// Per-vertex error of the training fit, millimetres.
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct ErrorSummary {
    /// Largest per-vertex RMS error.
    pub max_mm: f64,
    /// Median per-vertex RMS error.
    pub median_mm: f64,
    /// Top of the colour scale: the 99th percentile (larger errors show in its colour).
    pub colour_scale_mm: f64,
}

/// Per-vertex RMS over the scans of the distance between fit and scan, mm:
/// `e_v = sqrt(Σ_s ‖x_sv − y_sv‖² / N)` for `[3V]` columns `posed`, `scans` in cm.
pub fn per_vertex_rms_mm(posed: faer::MatRef<f64>, scans: faer::MatRef<f64>) -> Vec<f64> {
    let (nv, n) = (posed.nrows() / 3, posed.ncols());
    let mut err = vec![0.0; nv];
    for s in 0..n {
        let (a, b) = (posed.col(s), scans.col(s));
        for (v, e) in err.iter_mut().enumerate() {
            *e += (0..3)
                .map(|c| (a[3 * v + c] - b[3 * v + c]).powi(2))
                .sum::<f64>();
        }
    }
    // cm → mm.
    err.iter()
        .map(|e| 10.0 * (e / n.max(1) as f64).sqrt())
        .collect()
}

/// The per-vertex RMS error of the trainer's fits over its scans (`per_vertex_rms_mm`) as a
/// heatmap on the template, front and side, with a colour bar from 0 to the 99th
/// percentile; `scans` names them in the title ("training scans", "fitted scans").
pub fn error_image(trainer: &Trainer, scans: &str) -> (image::RgbImage, ErrorSummary) {
    let err = per_vertex_rms_mm(trainer.posed().as_mat(), trainer.problem.scans.as_mat());
    let mut sorted = err.clone();
    sorted.sort_by(f64::total_cmp);
    let at = |q: f64| sorted[((sorted.len() - 1) as f64 * q).round() as usize];
    let summary = ErrorSummary {
        max_mm: at(1.0),
        median_mm: at(0.5),
        colour_scale_mm: at(0.99).max(1e-9),
    };
    let colours: Vec<[f64; 3]> = err
        .iter()
        .map(|e| picture::heat(e / summary.colour_scale_mm))
        .collect();
    let model = &trainer.problem.model;
    let views = picture::render(
        &model.template,
        &super::import_ict::visible_shell(model),
        &colours,
        &[View::Front, View::Side],
        512,
    );
    let (img, _) = crate::plot::with_colour_bar(
        &views,
        &format!(
            "Per-vertex RMS fit error over {} {scans} (mm)",
            trainer.problem.n_scans()
        ),
        &format!(
            "max {:.2} mm, median {:.2} mm; colour scale 0 to {:.2} mm (99th percentile)",
            summary.max_mm, summary.median_mm, summary.colour_scale_mm
        ),
        summary.colour_scale_mm,
        "mm",
        picture::heat,
    );
    (img, summary)
}

/// The process's peak resident memory (VmHWM of `/proc/self/status`), bytes; `None` where
/// that is not available (not Linux, or no /proc).
pub fn peak_resident_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let mut words = line["VmHWM:".len()..].split_whitespace();
    let value: u64 = words.next()?.parse().ok()?;
    match words.next() {
        Some("kB") => Some(value * 1024),
        _ => None,
    }
}

/// `1.23 GiB`, `456.7 MiB`; "unknown" for `None`.
pub fn describe_bytes(bytes: Option<u64>) -> String {
    match bytes {
        None => "unknown (VmHWM needs Linux /proc)".into(),
        Some(b) if b >= 1 << 30 => format!("{:.2} GiB", b as f64 / f64::from(1u32 << 30)),
        Some(b) => format!("{:.1} MiB", b as f64 / f64::from(1u32 << 20)),
    }
}

/// `report/report.json` (`data_schema/train_report.schema.json`).
#[derive(serde::Serialize, Debug)]
pub struct ReportFile {
    /// `"facefit-train-report"`.
    pub format: &'static str,
    /// 1.
    pub version: u32,
    /// Iterations done in all (a resumed run counts the earlier ones).
    pub iterations: usize,
    /// Wall-clock seconds of this call's optimisation and of writing the run folder.
    pub seconds: f64,
    /// Total loss of the last logged iteration.
    pub final_loss: Option<f64>,
    /// Weighted terms of the last logged iteration.
    pub final_terms: std::collections::BTreeMap<String, f64>,
    /// RMS vertex error of the training fit over all scans and vertices, mm.
    pub training_rms_mm: f64,
    /// The per-vertex error shown in `error.png`.
    pub vertex_error: ErrorSummary,
    /// Peak resident memory of this process (VmHWM), bytes; null where unknown.
    pub peak_resident_bytes: Option<u64>,
}

/// Trains and writes the run folder.
pub fn run(args: Args) -> Result<()> {
    // An earlier run in the folder is not replaced unless asked: hours of training may be
    // in its checkpoint. Checked before any work, as is every path the run writes.
    let present = run_outputs(&args.out)?;
    let into_itself = args
        .resume
        .as_deref()
        .is_some_and(|dir| crate::same_file(dir, &args.out));
    if !present.is_empty() && !args.overwrite && !into_itself {
        let what = present.join(", ");
        let out = args.out.display();
        if let Some(dir) = &args.resume {
            bail!(
                "{out}: holds the outputs of a run ({what}); resume into {} itself, or into an --out folder that holds no run",
                dir.display()
            );
        } else if present.iter().any(|f| f == "checkpoint.bin") {
            bail!(
                "{out}: holds a training run ({what}); continue it with --resume {out}, or pass --overwrite to start afresh"
            );
        } else {
            bail!(
                "{out}: holds the outputs of an earlier run ({what}) but no checkpoint.bin to resume from; pass --overwrite to replace them, or choose another --out"
            );
        }
    }
    // A resumed run's checkpoint is read first: a bad one fails before any other work, and
    // the recipe it holds is the one the run goes on with unless `--config` names another.
    let resume = match &args.resume {
        Some(dir) => {
            let path = dir.join("checkpoint.bin");
            let bytes =
                std::fs::read(&path).with_context(|| format!("{}: cannot read", path.display()))?;
            // The whole file is checked here (header against arrays, every value finite),
            // before the scans are read.
            let at = facefit_fit::check_checkpoint(&bytes, &path)?;
            let stored = facefit_fit::checkpoint_config(&bytes, &path)?;
            let data = facefit_fit::checkpoint_data(&bytes, &path)?;
            Some((path, bytes, stored, data, at))
        }
        None => None,
    };
    // The vertex term's region: `--region`, else the one a resumed run was trained with.
    let stored_data = resume.as_ref().and_then(|r| r.3.as_ref());
    let region = match (&args.region, stored_data) {
        (Some(given), Some(d)) if d.data_region.as_ref() != Some(given) => {
            crate::say(&format!(
                "note: --region {given} differs from the region the run was trained with ({}); going on with {given}",
                d.data_region.as_deref().unwrap_or("every vertex")
            ));
            Some(given.clone())
        }
        (None, Some(d)) => d.data_region.clone(),
        (given, _) => given.clone(),
    };
    let (model, mut config, files, scans) = prepare(
        &args.model,
        &args.scans,
        args.config.as_deref(),
        region.as_deref(),
    )?;
    let names = files
        .iter()
        .map(|f| {
            f.file_name()
                .map_or_else(String::new, |n| n.to_string_lossy().into_owned())
        })
        .collect();
    let data = facefit_fit::TrainingData::new(names, &scans, region.clone(), &model);
    if let (Some((path, ..)), Some(stored)) = (&resume, stored_data) {
        if let Err(why) = stored.same_scans(&data) {
            bail!(
                "--scans {}: {why} ({}); resume with the scans the run was trained on, or start a fresh run",
                args.scans.display(),
                path.display()
            );
        }
        if let Err(why) = stored.same_model(&data) {
            bail!(
                "--model {}: {why} ({}); resume with the base model the run was trained with, or start a fresh run",
                args.model.display(),
                path.display()
            );
        }
    }
    if let (Some((_, _, Some(stored), ..)), None) = (&resume, &args.config) {
        config = stored.clone();
    }
    if let Some(m) = args.max_iters {
        config.max_iters = m;
    }
    if let (Some((path, _, Some(stored), ..)), Some(given)) = (&resume, &args.config) {
        let keys = config.differences(stored);
        if !keys.is_empty() {
            crate::say(&format!(
                "note: {} differs from the recipe {} was trained with ({}); going on with {}",
                given.display(),
                path.display(),
                keys.join(", "),
                given.display()
            ));
        }
    }
    let k = args.components;
    if k == 0 || k > scans.len() {
        bail!(
            "--components {k}: must be between 1 and the number of scans ({})",
            scans.len()
        );
    }
    let problem = Problem::new(&model, &scans, region.as_deref(), &config.surface_region)?;
    // The run folder before the initialisation's work, so that one that cannot be made
    // fails first.
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("{}: cannot create the run folder", args.out.display()))?;
    let resumed_from = resume.as_ref().map(|r| (r.0.clone(), r.4));
    let mut trainer = match resume {
        Some((path, bytes, ..)) => {
            let params = zero_params(&problem, k);
            let mut t = Trainer::new(problem, config.clone(), params, Basis::Learned);
            t.restore(&bytes, &path)?;
            crate::say(&format!(
                "resumed {} at iteration {}{}",
                path.display(),
                t.iteration,
                region
                    .as_ref()
                    .map_or(String::new(), |r| format!(" (vertex term on region {r})"))
            ));
            // Resumed into another folder: the log there starts with the earlier
            // iterations, where the resumed folder's log holds them all.
            if let Some(dir) = args.resume.as_deref().filter(|_| !into_itself)
                && let Some(said) = carry_log(
                    &dir.join("train_log.jsonl"),
                    &args.out.join("train_log.jsonl"),
                    t.iteration,
                )?
            {
                crate::say(&said);
            }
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
            // A fresh run starts in a folder that holds no other run's outputs, so that
            // none is left mixed with this one's (refused above without --overwrite).
            remove_run_outputs(&args.out)?;
            if !present.is_empty() {
                crate::say(&format!(
                    "--overwrite: removed the earlier run's {} from {}",
                    and_list(&present),
                    args.out.display()
                ));
            }
            t
        }
    };
    trainer.data = Some(data);
    let start = std::time::Instant::now();
    let first_iteration = trainer.iteration;
    let resumed_from = resumed_from.as_ref().map(|(p, i)| (p.as_path(), *i));
    if !optimise(
        &mut trainer,
        &args.out,
        args.stop_after,
        "train",
        true,
        resumed_from,
    )? {
        return Err(crate::Interrupted.into());
    }
    let optimise_seconds = start.elapsed().as_secs_f64();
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
    let log = read_log(&args.out.join("train_log.jsonl"));
    picture::save_png(&loss_chart(&log), &report.join("loss.png"))?;
    let (img, vertex_error) = error_image(&trainer, "training scans");
    picture::save_png(&img, &report.join("error.png"))?;
    let rms = (stats.iter().map(|s| s.rms_mm * s.rms_mm).sum::<f64>() / stats.len() as f64).sqrt();
    let seconds = start.elapsed().as_secs_f64();
    // Measured last, so that it covers the report pictures as well as the training.
    let peak = peak_resident_bytes();
    crate::write_json(
        &report.join("report.json"),
        &ReportFile {
            format: "facefit-train-report",
            version: 1,
            iterations: trainer.iteration,
            seconds,
            final_loss: log.last().map(|r| r.loss),
            final_terms: log.last().map(|r| r.terms.clone()).unwrap_or_default(),
            training_rms_mm: rms,
            vertex_error,
            peak_resident_bytes: peak,
        },
    )?;
    let taken = trainer.iteration - first_iteration;
    let trained = match resumed_from {
        Some(_) => format!(
            "trained {taken} more {} ({} in all)",
            iterations(taken),
            trainer.iteration
        ),
        None => format!("trained {taken} {}", iterations(taken)),
    };
    let each = if taken > 0 {
        format!(" ({:.2} s each)", optimise_seconds / taken as f64)
    } else {
        String::new()
    };
    crate::say(&format!(
        "{trained} in {optimise_seconds:.1} s{each}, then {:.1} s for the gauge fix and outputs; training fit RMS {rms:.3} mm (per vertex: max {:.2} mm, median {:.2} mm); peak memory {}; wrote {}, {}, {}",
        seconds - optimise_seconds,
        vertex_error.max_mm,
        vertex_error.median_mm,
        describe_bytes(peak),
        args.out.join("model.npz").display(),
        args.out.join("params.json").display(),
        report.join("").display()
    ));
    Ok(())
}

/// "iteration" or "iterations".
fn iterations(n: usize) -> &'static str {
    if n == 1 { "iteration" } else { "iterations" }
}

/// `a`, `a and b`, `a, b and c`.
fn and_list(items: &[String]) -> String {
    match items {
        [] => String::new(),
        [one] => one.clone(),
        [rest @ .., last] => format!("{} and {last}", rest.join(", ")),
    }
}

/// The files a run writes into its folder, besides `report/`.
pub const RUN_FILES: [&str; 4] = [
    "checkpoint.bin",
    "model.npz",
    "params.json",
    "train_log.jsonl",
];

/// The files of a run's `report/` folder.
pub const REPORT_FILES: [&str; 3] = ["loss.png", "error.png", "report.json"];

/// A periodic checkpoint before its step has succeeded (see [`optimise`]).
const NEXT_CHECKPOINT: &str = ".checkpoint.next.bin";

/// What an earlier run left in the run folder `out`: the [`RUN_FILES`] present, then
/// `report/` where it holds any of the [`REPORT_FILES`]; empty where `out` does not
/// exist. Refuses, naming the path and what the run writes there, an `out` that is not
/// a folder, a folder where a run file goes, and a file where `report/` goes.
pub fn run_outputs(out: &Path) -> Result<Vec<String>> {
    let kind = |p: &Path| match std::fs::symlink_metadata(p) {
        Ok(m) => Ok(Some(m.is_dir() || (m.is_symlink() && p.is_dir()))),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(anyhow::Error::new(e).context(format!("{}: cannot read", p.display()))),
    };
    match kind(out)? {
        None => return Ok(Vec::new()),
        Some(false) => bail!(
            "{}: not a folder; --out names the run folder (model.npz, params.json, train_log.jsonl, checkpoint.bin, report/)",
            out.display()
        ),
        Some(true) => {}
    }
    let mut present = Vec::new();
    let as_file = |p: &Path, what: &str| -> Result<bool> {
        match kind(p)? {
            Some(true) => bail!(
                "{}: a folder, where the run writes its {what} file; move it away or choose another --out",
                p.display()
            ),
            found => Ok(found.is_some()),
        }
    };
    for f in RUN_FILES.iter().chain(&[NEXT_CHECKPOINT]) {
        if as_file(&out.join(f), f)? && *f != NEXT_CHECKPOINT {
            present.push(f.to_string());
        }
    }
    let report = out.join("report");
    match kind(&report)? {
        Some(false) => bail!(
            "{}: a file, where the run writes its report folder ({}); move it away or choose another --out",
            report.display(),
            REPORT_FILES.join(", ")
        ),
        Some(true) => {
            let mut any = false;
            for f in REPORT_FILES {
                any |= as_file(&report.join(f), &format!("report/{f}"))?;
            }
            if any {
                present.push("report/".into());
            }
        }
        None => {}
    }
    Ok(present)
}

/// Removes what a run writes into `out` (the [`RUN_FILES`], a periodic checkpoint left
/// beside the checkpoint, the [`REPORT_FILES`], and `report/` where that leaves it
/// empty); other files are left alone.
fn remove_run_outputs(out: &Path) -> Result<()> {
    let files = RUN_FILES
        .iter()
        .chain(&[NEXT_CHECKPOINT])
        .map(|f| out.join(f))
        .chain(REPORT_FILES.iter().map(|f| out.join("report").join(f)));
    for p in files {
        match std::fs::remove_file(&p) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => {
                return Err(
                    anyhow::Error::new(e).context(format!("{}: cannot remove", p.display()))
                );
            }
        }
    }
    // Only where empty: a file of the user's in it stays.
    let _ = std::fs::remove_dir(out.join("report"));
    Ok(())
}

/// For a run resumed at `iteration` into another folder: writes the lines of iterations
/// `0..iteration` of the resumed folder's log `from` as the new log `to` (the last line of
/// an iteration, as [`read_log`] reads it), where `from` holds every one of them. Returns
/// what it did, or why it copied nothing, for the user; `None` at iteration 0.
pub fn carry_log(from: &Path, to: &Path, iteration: usize) -> Result<Option<String>> {
    if iteration == 0 {
        return Ok(None);
    }
    let fresh = format!("{} holds the iterations from {iteration} on", to.display());
    let text = match std::fs::read_to_string(from) {
        Ok(t) => t,
        Err(e) => {
            return Ok(Some(format!(
                "note: {}: cannot read ({e}); {fresh}",
                from.display()
            )));
        }
    };
    let mut lines = std::collections::BTreeMap::new();
    for line in text.lines() {
        if let Ok(v) = serde_json::from_str::<serde_json::Value>(line)
            && let Some(i) = v["iteration"].as_u64().filter(|i| *i < iteration as u64)
            && v["loss"].is_number()
        {
            lines.insert(i, line);
        }
    }
    if lines.len() != iteration {
        let missing: Vec<String> = (0..iteration as u64)
            .filter(|i| !lines.contains_key(i))
            .take(5)
            .map(|i| i.to_string())
            .collect();
        return Ok(Some(format!(
            "note: {} lacks iteration{} {}{} of the {iteration} before the checkpoint, so it is not copied; {fresh}",
            from.display(),
            if iteration - lines.len() > 1 { "s" } else { "" },
            missing.join(", "),
            if iteration - lines.len() > missing.len() {
                ", …"
            } else {
                ""
            }
        )));
    }
    let mut out = String::new();
    for line in lines.values() {
        out.push_str(line);
        out.push('\n');
    }
    crate::write_atomic(to, out.as_bytes())?;
    Ok(Some(format!(
        "copied iterations 0 to {} of {} into {}",
        iteration - 1,
        from.display(),
        to.display()
    )))
}

/// What makes the held-out figures mean less than they seem, from the held-out scans'
/// `truth.json` and the training one: scans drawn with pose, expression or noise, and
/// held-out identities that are training identities too (the clean-PCA reference then
/// fits them exactly).
pub fn heldout_notes(held: &Truth, train: &Truth) -> Vec<String> {
    let mut notes = Vec::new();
    if !held.options.neutral {
        notes.push(
            "the held-out scans were drawn with pose, expression, translation or noise (synth without --neutral); the figures assume neutral identities"
                .to_string(),
        );
    }
    let shared: Vec<&str> = held
        .scans
        .iter()
        .filter(|h| {
            train
                .scans
                .iter()
                .any(|t| t.params.identity == h.params.identity)
        })
        .map(|h| h.file.as_str())
        .collect();
    if !shared.is_empty() {
        notes.push(format!(
            "{} of the {} held-out identities are training identities too ({}{}): draw the held-out set with another seed",
            shared.len(),
            held.scans.len(),
            shared[..shared.len().min(3)].join(", "),
            if shared.len() > 3 { ", …" } else { "" }
        ));
    }
    notes
}

/// Arguments of `facefit evaluate`.
#[derive(clap::Args, Debug)]
#[command(
    after_help = "Example:\n  facefit evaluate --model run/model.npz --base base.npz --train-truth scans/truth.json --heldout heldout/ --params run/params.json\n  \
    (--out eval.json writes the figures, --picture heldout.png where the held-out fits fail)"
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
    /// params.json of the training run (for the neck-angle error): an entry for every scan
    /// of --train-truth, with --model's K identity coefficients.
    #[arg(long)]
    pub params: Option<PathBuf>,
    /// Write the figures as JSON here (its folder must exist; not an input, nor another of
    /// the project's files such as a truth.json or params.json).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Also draw where the held-out fits fail (PNG): the per-vertex RMS error of the
    /// learned basis above that of the clean-PCA reference, front and side, on one colour
    /// scale.
    #[arg(long)]
    pub picture: Option<PathBuf>,
}

/// Computes and prints the acceptance figures.
pub fn evaluate(args: EvaluateArgs) -> Result<()> {
    // Every input is read and checked before the fits, and the output's folder.
    if let Some(out) = &args.out {
        // The figures written over --train-truth or --params would destroy them.
        let mut inputs = vec![
            (args.model.as_path(), "--model"),
            (args.base.as_path(), "--base"),
            (args.train_truth.as_path(), "--train-truth"),
        ];
        inputs.extend(args.params.as_deref().map(|p| (p, "--params")));
        crate::check_json_output(out, "--out", &inputs, None)?;
    }
    if let Some(p) = &args.picture {
        picture::check_png_path(p, "--picture")?;
        if args.out.as_deref().is_some_and(|o| crate::same_file(o, p)) {
            bail!(
                "--picture {}: is also the --out file; name two files, the figures' JSON and \
                 the PNG",
                p.display()
            );
        }
    }
    let learned = facefit_model::file::load(&args.model)?;
    let base = facefit_model::file::load(&args.base)?;
    // The learned basis is measured on the base model's template and topology.
    if learned.n_vertices() != base.n_vertices() || !learned.topology.same_faces(&base.topology) {
        bail!(
            "--model {}: {} vertices and {} faces, --base {} has {} and {}; expected a model learned from scans of the base model",
            args.model.display(),
            learned.n_vertices(),
            learned.topology.n_faces(),
            args.base.display(),
            base.n_vertices(),
            base.topology.n_faces()
        );
    }
    let truth = Truth::read(&args.train_truth, &base)?;
    let fitted = args
        .params
        .as_deref()
        .map(|p| ScanParamsFile::read(p, &learned, &truth, &args.train_truth))
        .transpose()?;
    let files = facefit_fit::scan_files(&args.heldout)?;
    let held = facefit_fit::read_scans(&base, &files)?;
    // What `synth` recorded of the held-out scans, where it did: the figures assume
    // neutral identities that are not among the training ones.
    let held_truth_path = args.heldout.join("truth.json");
    let held_truth: Option<Truth> = held_truth_path
        .is_file()
        .then(|| Truth::read(&held_truth_path, &base))
        .transpose()?;
    let mean = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
    // Neck angle errors, degrees, of the run's fitted parameters against the truth.
    let neck_errors = match &fitted {
        Some(fitted) => {
            let mut errs = Vec::new();
            for e in &fitted.scans {
                // Checked above: every entry is a truth scan's, and both have the neck angles.
                let Some(t) = truth.scans.iter().find(|t| t.file == e.file) else {
                    continue;
                };
                let (a, b) = (
                    e.params.pose.get("neck").copied().unwrap_or_default(),
                    t.params.pose.get("neck").copied().unwrap_or_default(),
                );
                for c in 0..3 {
                    errs.push((a[c] - b[c]).abs().to_degrees());
                }
            }
            Some((errs, fitted.scans.len()))
        }
        None => None,
    };
    // Said once every input has been read and checked.
    for note in held_truth.iter().flat_map(|h| heldout_notes(h, &truth)) {
        crate::say(&format!("note: {}: {note}", held_truth_path.display()));
    }
    let k = learned.n_identity();
    let alphas: Vec<Vec<f64>> = truth
        .scans
        .iter()
        .map(|s| s.params.identity.clone())
        .collect();
    let clean = clean_pca_basis(&base, &alphas, k)?;
    let oracle = base.identity_basis.subcols(0, k.min(base.n_identity()));
    let learned_fit = fit_errors(&base.template, learned.identity_basis.as_ref(), &held)?;
    let clean_fit = fit_errors(&base.template, clean.as_ref(), &held)?;
    let r_learned = mean(&learned_fit.per_target_mm);
    let r_clean = mean(&clean_fit.per_target_mm);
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
    // Against a reference of (nearly) zero error (under a nanometre) a ratio says nothing.
    let versus = if r_clean > 1e-6 {
        format!(
            "  ({:+.1}% vs clean PCA)",
            100.0 * (r_learned / r_clean - 1.0)
        )
    } else {
        String::new()
    };
    crate::say(&format!("  {:<15} {r_learned:.3}{versus}", "learned basis"));
    crate::say(&format!("  {:<15} {r_clean:.3}", "clean PCA"));
    crate::say(&format!(
        "  {:<15} {r_oracle:.3}",
        format!("base first {k}")
    ));
    crate::say(&format!("  {:<15} {r_mean:.3}", "mean face"));
    let mut neck = serde_json::Value::Null;
    if let Some((errs, n)) = neck_errors {
        let max = errs.iter().fold(0.0f64, |m, x| m.max(*x));
        let rms = mean(&errs);
        crate::say(&format!(
            "  neck angles: max error {max:.3}°, RMS {rms:.3}° over {n} scans"
        ));
        neck = serde_json::json!({"max_deg": max, "rms_deg": rms});
    }
    // The picture is staged and put in place after the figures, so that a failure
    // replaces neither.
    let staged = match &args.picture {
        Some(p) => {
            let img = heldout_picture(&base, &learned_fit, &clean_fit, (r_learned, r_clean));
            Some(picture::stage_png(&img, p)?)
        }
        None => None,
    };
    if let Some(out) = &args.out {
        crate::write_json(
            out,
            &serde_json::json!({"components": k, "n_heldout": held.len(), "learned_mm": r_learned, "clean_pca_mm": r_clean,
                "oracle_mm": r_oracle, "mean_face_mm": r_mean, "neck": neck}),
        )?;
    }
    if let Some(s) = staged {
        s.commit()?;
        if let Some(p) = &args.picture {
            crate::say(&format!("wrote {}", p.display()));
        }
    }
    Ok(())
}

/// Where the held-out fits fail: the per-vertex RMS error over the held-out identities of
/// the learned basis (top) and of the clean-PCA reference (bottom), front and side views
/// of the base template, coloured on one scale (the larger of the two 99th percentiles),
/// each row labelled with its overall RMS (`rms`, mm: learned, clean).
fn heldout_picture(
    base: &facefit_model::FaceModel,
    learned: &FitErrors,
    clean: &FitErrors,
    rms: (f64, f64),
) -> image::RgbImage {
    let p99 = |e: &[f64]| {
        let mut v = e.to_vec();
        v.sort_by(f64::total_cmp);
        v.get(((v.len().max(1) - 1) as f64 * 0.99).round() as usize)
            .copied()
            .unwrap_or(0.0)
    };
    let scale = p99(&learned.per_vertex_mm)
        .max(p99(&clean.per_vertex_mm))
        .max(1e-9);
    let shell = super::import_ict::visible_shell(base);
    let row = |e: &[f64]| {
        let colours: Vec<[f64; 3]> = e.iter().map(|x| picture::heat(x / scale)).collect();
        picture::render(
            &base.template,
            &shell,
            &colours,
            &[View::Front, View::Side],
            512,
        )
    };
    let (top, bottom) = (row(&learned.per_vertex_mm), row(&clean.per_vertex_mm));
    let label_h = 36;
    let (w, h) = (top.width(), top.height());
    let mut img = image::RgbImage::from_pixel(w, 2 * (h + label_h), crate::plot::BACKGROUND);
    for (k, (part, text)) in [
        (&top, format!("learned basis: RMS {:.3} mm", rms.0)),
        (&bottom, format!("clean PCA reference: RMS {:.3} mm", rms.1)),
    ]
    .into_iter()
    .enumerate()
    {
        let y0 = k as u32 * (h + label_h);
        crate::plot::label(
            &mut img,
            i64::from(w) / 2,
            i64::from(y0 + label_h / 2),
            &text,
            2,
            crate::plot::Align::Centre,
        );
        image::imageops::replace(&mut img, part, 0, i64::from(y0 + label_h));
    }
    let n = learned.per_target_mm.len();
    let (out, _) = crate::plot::with_colour_bar(
        &img,
        &format!("Per-vertex RMS error of the least-squares fit over {n} held-out identities (mm)"),
        &format!("colour scale 0 to {scale:.2} mm (the larger 99th percentile of the two)"),
        scale,
        "mm",
        picture::heat,
    );
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plot::PALETTE;

    fn record(iteration: u64, terms: &[(&str, f64)]) -> String {
        let terms: serde_json::Map<String, serde_json::Value> = terms
            .iter()
            .map(|(n, v)| (n.to_string(), serde_json::json!(v)))
            .collect();
        let loss: f64 = terms.values().filter_map(|v| v.as_f64()).sum();
        serde_json::json!({"iteration": iteration, "loss": loss, "lr_factor": 1.0,
            "seconds": 0.1, "terms": terms})
        .to_string()
    }

    #[test]
    fn read_log_keeps_the_last_record_of_each_iteration_in_order() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("train_log.jsonl");
        // A run interrupted after iteration 2 whose checkpoint held iteration 1: the resumed
        // call logs 1 and 2 again; a torn last line is skipped.
        let lines = [
            record(0, &[("vertex", 4.0)]),
            record(1, &[("vertex", 3.0)]),
            record(2, &[("vertex", 2.5)]),
            record(1, &[("vertex", 3.1)]),
            record(2, &[("vertex", 2.0)]),
            "{\"iteration\": 3, \"lo".to_string(),
        ];
        std::fs::write(&path, lines.join("\n")).unwrap();
        let log = read_log(&path);
        let got: Vec<(u64, f64)> = log.iter().map(|r| (r.iteration, r.loss)).collect();
        assert_eq!(got, [(0, 4.0), (1, 3.1), (2, 2.0)]);
        assert_eq!(log[2].terms["vertex"], 2.0);
        assert!(read_log(&dir.path().join("missing.jsonl")).is_empty());
    }

    /// What an earlier run left is listed (the report only where it holds a report
    /// file), a path of the wrong kind is refused naming it, and the removal takes the
    /// run's outputs and nothing else.
    #[test]
    fn run_outputs_are_listed_checked_and_removed() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("run");
        assert!(run_outputs(&out).unwrap().is_empty());
        std::fs::create_dir_all(out.join("report")).unwrap();
        assert!(run_outputs(&out).unwrap().is_empty());
        for f in [
            "model.npz",
            "train_log.jsonl",
            ".checkpoint.next.bin",
            "notes.txt",
            "report/loss.png",
            "report/mine.txt",
        ] {
            std::fs::write(out.join(f), b"x").unwrap();
        }
        assert_eq!(
            run_outputs(&out).unwrap(),
            ["model.npz", "train_log.jsonl", "report/"]
        );
        assert_eq!(
            and_list(&run_outputs(&out).unwrap()),
            "model.npz, train_log.jsonl and report/"
        );
        remove_run_outputs(&out).unwrap();
        assert!(run_outputs(&out).unwrap().is_empty());
        assert!(!out.join(".checkpoint.next.bin").exists());
        // The user's files stay, and with them the report folder.
        assert!(out.join("notes.txt").is_file() && out.join("report/mine.txt").is_file());
        std::fs::remove_file(out.join("report/mine.txt")).unwrap();
        std::fs::write(out.join("report/error.png"), b"x").unwrap();
        remove_run_outputs(&out).unwrap();
        assert!(!out.join("report").exists());

        std::fs::write(out.join("report"), b"").unwrap();
        let e = run_outputs(&out).unwrap_err().to_string();
        assert!(
            e.contains("run/report: a file, where the run writes its report folder"),
            "{e}"
        );
        std::fs::remove_file(out.join("report")).unwrap();
        std::fs::create_dir_all(out.join("params.json")).unwrap();
        let e = run_outputs(&out).unwrap_err().to_string();
        assert!(
            e.contains("run/params.json: a folder, where the run writes its params.json file"),
            "{e}"
        );
        let e = run_outputs(&out.join("notes.txt")).unwrap_err().to_string();
        assert!(e.contains("notes.txt: not a folder"), "{e}");
    }

    /// A run resumed into another folder starts its log with the resumed folder's lines of
    /// the iterations before the checkpoint (the last of each), where every one is there.
    #[test]
    fn a_log_is_carried_only_when_it_holds_every_earlier_iteration() {
        let dir = tempfile::tempdir().unwrap();
        let (from, to) = (dir.path().join("a.jsonl"), dir.path().join("b/log.jsonl"));
        let lines = [
            record(0, &[("vertex", 4.0)]),
            record(1, &[("vertex", 3.0)]),
            record(1, &[("vertex", 3.5)]),
            record(2, &[("vertex", 2.5)]),
            record(3, &[("vertex", 2.0)]),
        ];
        std::fs::write(&from, lines.join("\n")).unwrap();
        assert_eq!(carry_log(&from, &to, 0).unwrap(), None);
        let said = carry_log(&from, &to, 3).unwrap().unwrap();
        assert!(said.starts_with("copied iterations 0 to 2 of"), "{said}");
        let copied: Vec<(u64, f64)> = read_log(&to)
            .iter()
            .map(|r| (r.iteration, r.loss))
            .collect();
        assert_eq!(copied, [(0, 4.0), (1, 3.5), (2, 2.5)]);
        assert_eq!(std::fs::read_to_string(&to).unwrap().lines().count(), 3);
        // Iteration 1 missing: nothing copied, and said.
        std::fs::remove_file(&to).unwrap();
        std::fs::write(&from, [&lines[0], &lines[3]].map(|l| l.as_str()).join("\n")).unwrap();
        let said = carry_log(&from, &to, 3).unwrap().unwrap();
        assert!(
            said.contains("lacks iteration 1 of the 3") && said.contains("from 3 on"),
            "{said}"
        );
        assert!(!to.exists());
        // Two missing: both named, in the plural.
        std::fs::write(&from, &lines[0]).unwrap();
        let said = carry_log(&from, &to, 3).unwrap().unwrap();
        assert!(said.contains("lacks iterations 1, 2 of the 3"), "{said}");
        let said = carry_log(&dir.path().join("none.jsonl"), &to, 3)
            .unwrap()
            .unwrap();
        assert!(said.contains("none.jsonl: cannot read"), "{said}");
        assert!(!to.exists());
    }

    #[test]
    fn loss_chart_draws_each_term_and_names_the_zero_ones() {
        let lines: Vec<LogRecord> = (0..50u64)
            .map(|i| {
                let f = i as f64;
                let terms = [
                    ("normal", 5e-3 * (1.0 + 0.1 * (f / 5.0).sin())),
                    ("vertex", 2.0 * (-f / 20.0).exp() + 0.3),
                    ("degenerate", if i < 10 { 0.0 } else { 1e-8 * f }),
                    ("pose_barrier", 0.0),
                ];
                LogRecord {
                    iteration: i,
                    loss: terms.iter().map(|t| t.1).sum(),
                    terms: terms.iter().map(|(n, v)| (n.to_string(), *v)).collect(),
                }
            })
            .collect();
        let img = loss_chart(&lines);
        assert_eq!(img.dimensions(), LOSS_PNG_SIZE);
        // Legend order is by last value: vertex, normal, degenerate, pose_barrier.
        let count = |c| img.pixels().filter(|p| **p == c).count();
        for (k, name) in ["vertex", "normal", "degenerate"].iter().enumerate() {
            assert!(count(PALETTE[k]) > 400, "{name}: no line");
        }
        // pose_barrier is 0 throughout: only its legend swatch has its colour.
        let swatch = count(PALETTE[3]);
        assert!(swatch > 0 && swatch < 150, "pose_barrier: {swatch} pixels");
    }

    #[test]
    fn per_vertex_rms_is_over_scans_in_millimetres() {
        // Two scans of one vertex, 0.3 cm and 0.4 cm away along x: RMS = 10·√((0.09 +
        // 0.16) / 2) mm.
        let posed = faer::Mat::<f64>::zeros(3, 2);
        let scans = faer::Mat::from_fn(3, 2, |i, j| if i == 0 { [0.3, 0.4][j] } else { 0.0 });
        let e = per_vertex_rms_mm(posed.as_ref(), scans.as_ref());
        approx::assert_relative_eq!(e[0], 10.0 * (0.125f64).sqrt(), max_relative = 1e-12);
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn peak_resident_memory_is_known_on_linux_and_counts_touched_pages() {
        let before = peak_resident_bytes().expect("VmHWM on Linux");
        assert!(before > 1 << 20, "{before} bytes");
        // Touch 256 MiB: the high-water mark must reach at least that (in bytes, not kB).
        let mut block = vec![0u8; 256 << 20];
        for i in (0..block.len()).step_by(4096) {
            block[i] = 1;
        }
        std::hint::black_box(&block);
        let after = peak_resident_bytes().unwrap();
        assert!(after >= 256 << 20, "{after} bytes after touching 256 MiB");
        assert!(after >= before);
    }

    #[test]
    fn bytes_are_described_for_people() {
        assert_eq!(describe_bytes(Some(3 << 29)), "1.50 GiB");
        assert_eq!(describe_bytes(Some(700 << 20)), "700.0 MiB");
        assert!(describe_bytes(None).starts_with("unknown"));
    }
}
