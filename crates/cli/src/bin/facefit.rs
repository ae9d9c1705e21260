//! `facefit`: build, pose, subdivide and learn face models.

use clap::{Parser, Subcommand};
use facefit_cli::cmd;

/// Training frees and reallocates the same large arrays every step; keeping them avoids a
/// page fault per 4 KiB (half the step at the reference size).
#[global_allocator]
static ALLOC: facefit_autodiff::alloc::LargeBlockCache = facefit_autodiff::alloc::LargeBlockCache;

/// Learn a parametric 3D face model from registered scans, and use it.
#[derive(Parser, Debug)]
#[command(name = "facefit", version, long_about = None, after_help = "Quick start:\n  facefit import-ict FaceXModel/ --out base.npz\n  facefit info base.npz\n  facefit pose --model base.npz --params p.json --out posed.obj")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Import the ICT-FaceKit FaceXModel folder as a model file, deriving a rig.
    ImportIct(cmd::import_ict::Args),
    /// Print what a model file holds, a mesh's counts and extent, or a summary of the tools' JSON files.
    Info(cmd::info::Args),
    /// Evaluate the model for given parameters and write the mesh.
    Pose(cmd::pose::Args),
    /// Catmull-Clark subdivision of a mesh (the surface Blender renders).
    Subdivide(cmd::subdivide::Args),
    /// Fit a Gaussian-mixture prior over identity coefficients.
    Gmm(cmd::gmm::Args),
    /// Draw registered scans from a model, with ground truth.
    Synth(cmd::synth::Args),
    /// Learn the identity basis from registered scans.
    Train(cmd::train::Args),
    /// Fit per-scan parameters with the identity basis fixed.
    Fit(cmd::fit::Args),
    /// Held-out error of a learned basis against the PCA, oracle and mean-face references.
    Evaluate(cmd::train::EvaluateArgs),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::ImportIct(a) => cmd::import_ict::run(a),
        Command::Info(a) => cmd::info::run(a),
        Command::Pose(a) => cmd::pose::run(a),
        Command::Subdivide(a) => cmd::subdivide::run(a),
        Command::Gmm(a) => cmd::gmm::run(a),
        Command::Synth(a) => cmd::synth::run(a),
        Command::Train(a) => cmd::train::run(a),
        Command::Fit(a) => cmd::fit::run(a),
        Command::Evaluate(a) => cmd::train::evaluate(a),
    };
    facefit_cli::exit_code(result)
}
