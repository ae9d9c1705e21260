//! `facefit synth`: registered scans drawn from a model with known ground truth (see
//! `facefit_fit::synth`), written as `scan_0000.ply …` plus `truth.json`
//! (`data_schema/synth_truth.schema.json`).

use anyhow::{Context, Result, bail};
use facefit_fit::synth::{SynthOptions, synth_scan};
use facefit_mesh::Mesh;
use facefit_model::{Evaluator, PoseParams};
use rayon::prelude::*;
use std::path::PathBuf;

/// Arguments of `facefit synth`.
#[derive(clap::Args, Debug)]
#[command(
    after_help = "Example:\n  facefit synth --model base.npz --count 101 --seed 1 --out scans/\n  facefit synth --model base.npz --count 50 --seed 2 --neutral --out heldout/"
)]
pub struct Args {
    /// Model file (.npz).
    #[arg(long)]
    pub model: PathBuf,
    /// Number of scans.
    #[arg(long)]
    pub count: usize,
    /// Seed; scan i draws from stream i of this seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Mesh format.
    #[arg(long, default_value = "ply", value_parser = ["ply", "obj"])]
    pub format: String,
    /// Gaussian noise per coordinate (mm).
    #[arg(long, default_value_t = 0.5)]
    pub noise_mm: f64,
    /// Upper bound of each active expression weight.
    #[arg(long, default_value_t = 0.3)]
    pub expression_intensity: f64,
    /// Active expressions per scan.
    #[arg(long, default_value_t = 3)]
    pub active_expressions: usize,
    /// Neck angles uniform in ±this per axis (degrees).
    #[arg(long, default_value_t = 10.0)]
    pub neck_deg: f64,
    /// Jaw opening uniform in [0, this] (degrees).
    #[arg(long, default_value_t = 3.0)]
    pub jaw_deg: f64,
    /// Eye pitch and yaw uniform in ±this (degrees).
    #[arg(long, default_value_t = 5.0)]
    pub eye_deg: f64,
    /// Translation uniform in ±this per axis (cm).
    #[arg(long, default_value_t = 1.0)]
    pub translation_cm: f64,
    /// Neutral identities: no pose, expression, translation or noise.
    #[arg(long)]
    pub neutral: bool,
}

/// One scan's entry in `truth.json`.
#[derive(serde::Serialize, serde::Deserialize, Debug, Clone)]
pub struct TruthScan {
    /// File name inside the folder.
    pub file: String,
    /// Ground-truth parameters.
    pub params: PoseParams,
}

/// `truth.json`.
#[derive(serde::Serialize, serde::Deserialize, Debug, Clone)]
pub struct Truth {
    /// `"facefit-synth-truth"`.
    pub format: String,
    /// 1.
    pub version: u32,
    /// Model the scans were drawn from.
    pub model: String,
    /// Units of lengths.
    pub units: String,
    /// How the scans were drawn.
    pub options: SynthOptions,
    /// One entry per scan.
    pub scans: Vec<TruthScan>,
}

/// Refuses ranges the draw cannot honour, naming the flag: every length and angle finite
/// and `≥ 0`, expression weights in `[0, 1]`, no more active expressions than the model
/// has. Says where an angle range reaches past the model's joint limits, to which the
/// draws are clamped.
fn check_ranges(args: &Args, model: &facefit_model::FaceModel) -> Result<()> {
    for (flag, v) in [
        ("--noise-mm", args.noise_mm),
        ("--expression-intensity", args.expression_intensity),
        ("--neck-deg", args.neck_deg),
        ("--jaw-deg", args.jaw_deg),
        ("--eye-deg", args.eye_deg),
        ("--translation-cm", args.translation_cm),
    ] {
        if !v.is_finite() || v < 0.0 {
            bail!("{flag} {v}: must be a finite number ≥ 0");
        }
    }
    if args.expression_intensity > 1.0 {
        bail!(
            "--expression-intensity {}: expression weights lie in [0, 1]",
            args.expression_intensity
        );
    }
    let e = model.n_expressions();
    if args.active_expressions > e {
        bail!(
            "--active-expressions {}: the model has {e} expressions",
            args.active_expressions
        );
    }
    if args.neutral {
        return Ok(());
    }
    use facefit_model::skeleton::{EYE_L, JAW, JOINT_NAMES, NECK};
    let lim = &model.skeleton.limits;
    for (flag, deg, joint, axes) in [
        ("--neck-deg", args.neck_deg, NECK, &[0, 1, 2][..]),
        ("--jaw-deg", args.jaw_deg, JAW, &[0][..]),
        ("--eye-deg", args.eye_deg, EYE_L, &[0, 1][..]),
    ] {
        let reach = deg.to_radians();
        // The jaw opens one way only: its range is [0, reach], the others ±reach.
        let low = if joint == JAW { 0.0 } else { -reach };
        if axes
            .iter()
            .any(|&a| low < lim[joint][a][0] || reach > lim[joint][a][1])
        {
            let limits: Vec<String> = axes
                .iter()
                .map(|&a| {
                    let [lo, hi] = lim[joint][a];
                    format!("[{:.1}°, {:.1}°]", lo.to_degrees(), hi.to_degrees())
                })
                .collect();
            crate::say(&format!(
                "note: {flag} {deg} reaches past the {} limits {}; the draws are clamped to them",
                JOINT_NAMES[joint],
                limits.join(" ")
            ));
        }
    }
    Ok(())
}

/// Draws and writes the scans.
pub fn run(args: Args) -> Result<()> {
    let model = facefit_model::file::load(&args.model)?;
    check_ranges(&args, &model)?;
    let ev = Evaluator::<f64>::new(&model);
    let opts = SynthOptions {
        seed: args.seed,
        noise_mm: args.noise_mm,
        expression_intensity: args.expression_intensity,
        active_expressions: args.active_expressions,
        neck_deg: args.neck_deg,
        jaw_deg: args.jaw_deg,
        eye_deg: args.eye_deg,
        translation_cm: args.translation_cm,
        neutral: args.neutral,
    };
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("{}: cannot create", args.out.display()))?;
    let scans: Vec<TruthScan> = (0..args.count)
        .into_par_iter()
        .map(|i| {
            let s = synth_scan(&model, &ev, &opts, i as u64);
            let file = format!("scan_{i:04}.{}", args.format);
            let mesh = Mesh {
                positions: s.positions,
                topology: model.topology.clone(),
            };
            facefit_mesh::write_mesh(args.out.join(&file), &mesh)?;
            Ok(TruthScan {
                file,
                params: s.params,
            })
        })
        .collect::<Result<_>>()?;
    let truth = Truth {
        format: "facefit-synth-truth".into(),
        version: 1,
        model: args.model.display().to_string(),
        units: "cm".into(),
        options: opts,
        scans,
    };
    crate::write_json(&args.out.join("truth.json"), &truth)?;
    crate::say(&format!(
        "wrote {} scans and truth.json to {}",
        args.count,
        args.out.display()
    ));
    Ok(())
}
