//! `facefit fit`: per-scan parameters `θ^k` with the model's identity basis fixed — the
//! same initialisation and loss as training with `Φ` frozen — and the vertex error of
//! each fit, with `--picture` as a per-vertex heatmap (the training report's
//! `error.png`, over the fitted scans).

use super::train::{optimise, prepare, write_params};
use anyhow::{Result, bail};
use facefit_fit::problem::{Basis, Problem};
use std::path::PathBuf;

/// Arguments of `facefit fit`.
#[derive(clap::Args, Debug)]
#[command(
    after_help = "Example:\n  facefit fit --model run/model.npz --scans scans/ --out params.json\n  facefit fit --model run/model.npz --scans scans/ --out params.json --picture fit_error.png\n  (the picture: per-vertex RMS error over the scans, mm, on the template, front and side)"
)]
pub struct Args {
    /// Model file (.npz).
    #[arg(long)]
    pub model: PathBuf,
    /// Folder of registered scans (.ply/.obj, formats may be mixed) in the model's topology;
    /// other files, and hidden ones (.name), are left alone.
    #[arg(long)]
    pub scans: PathBuf,
    /// Output parameters (JSON); its folder must exist. Not an input, and not a file of
    /// another kind (a scan folder's truth.json); an earlier parameters file is replaced.
    #[arg(long)]
    pub out: PathBuf,
    /// Recipe (TOML); without it, the built-in recipe (`fit/default.toml` of the source
    /// tree, compiled in).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override the recipe's max_iters (0: the closed-form initialisation alone).
    #[arg(long)]
    pub max_iters: Option<usize>,
    /// Also draw the per-vertex RMS error of the fits over the scans (mm) as a heatmap on
    /// the template, front and side (PNG). Written with the parameters, so a fit that
    /// fails replaces neither.
    #[arg(long)]
    pub picture: Option<PathBuf>,
}

/// Fits and prints the errors.
pub fn run(args: Args) -> Result<()> {
    // The output before any work: its folder exists, it is not a folder, and it is none
    // of the inputs (a scan named as --out was replaced by the parameters' JSON), nor
    // another kind of file (a scan folder's truth.json).
    let mut inputs = vec![(args.model.as_path(), "--model")];
    inputs.extend(args.config.as_deref().map(|c| (c, "--config")));
    crate::check_json_output(
        &args.out,
        "--out",
        &inputs,
        Some(super::train::PARAMS_FORMAT),
    )?;
    if let Some(p) = &args.picture {
        crate::picture::check_png_path(p, "--picture")?;
        for (other, flag, what) in [
            (Some(args.out.as_path()), "--out", "the parameters' JSON"),
            (Some(args.model.as_path()), "--model", "the model"),
            (args.config.as_deref(), "--config", "the recipe"),
        ] {
            if other.is_some_and(|o| crate::same_file(o, p)) {
                bail!(
                    "--picture {}: is also the {flag} file ({what}); name another file for \
                     the PNG",
                    p.display()
                );
            }
        }
    }
    let (model, mut config, files, scans) =
        prepare(&args.model, &args.scans, args.config.as_deref(), None)?;
    if let Some(m) = args.max_iters {
        config.max_iters = m;
    }
    let problem = Problem::new(&model, &scans, None, &config.surface_region)?;
    let basis = facefit_fit::Tensor::from_mat(model.identity_basis.as_ref());
    let params = facefit_fit::init::initialise_fixed(&problem, &basis, config.init_rounds)?;
    let mut trainer = facefit_fit::Trainer::new(problem, config, params, Basis::Frozen);
    let work = std::env::temp_dir().join(format!("facefit-fit-{}", std::process::id()));
    // No checkpoints: a fit is redone from its initialisation rather than resumed.
    let finished = optimise(&mut trainer, &work, None, "fit", false, None)?;
    let _ = std::fs::remove_dir_all(&work);
    if !finished {
        return Err(crate::Interrupted.into());
    }
    // The picture is staged first and put in place after the parameters, so that a failure
    // replaces neither.
    let staged = match &args.picture {
        Some(p) => {
            let (img, summary) = super::train::error_image(&trainer, "fitted scans");
            Some((crate::picture::stage_png(&img, p)?, summary))
        }
        None => None,
    };
    let stats = write_params(&trainer, &files, &args.out)?;
    for (f, s) in files.iter().zip(&stats) {
        crate::say(&format!(
            "{}: RMS {:.3} mm, mean {:.3} mm, max {:.3} mm",
            f.display(),
            s.rms_mm,
            s.mean_mm,
            s.max_mm
        ));
    }
    let n = stats.len() as f64;
    let rms = (stats.iter().map(|s| s.rms_mm * s.rms_mm).sum::<f64>() / n).sqrt();
    let mean = stats.iter().map(|s| s.mean_mm).sum::<f64>() / n;
    let max = stats.iter().fold(0.0f64, |m, s| m.max(s.max_mm));
    crate::say(&format!(
        "overall: RMS {rms:.3} mm, mean {mean:.3} mm, max {max:.3} mm over {} scans; wrote {}",
        stats.len(),
        args.out.display()
    ));
    if let (Some((staged, e)), Some(p)) = (staged, &args.picture) {
        staged.commit()?;
        crate::say(&format!(
            "wrote {}: per-vertex RMS error, max {:.2} mm, median {:.2} mm (colour scale to \
             {:.2} mm, the 99th percentile)",
            p.display(),
            e.max_mm,
            e.median_mm,
            e.colour_scale_mm
        ));
    }
    Ok(())
}
