//! `facefit`: build, pose, subdivide and learn face models.

use clap::{Parser, Subcommand};
use facefit_cli::cmd;

/// Learn a parametric 3D face model from registered scans, and use it.
#[derive(Parser, Debug)]
#[command(name = "facefit", version, about, long_about = None, after_help = "Quick start:\n  facefit import-ict FaceXModel/ --out base.npz\n  facefit info base.npz\n  facefit pose --model base.npz --params p.json --out posed.obj")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Import the ICT-FaceKit FaceXModel folder as a model file, deriving a rig.
    ImportIct(cmd::import_ict::Args),
    /// Print what a model file holds.
    Info(cmd::info::Args),
    /// Evaluate the model for given parameters and write the mesh.
    Pose(cmd::pose::Args),
    /// Catmull-Clark subdivision of a mesh (the surface Blender renders).
    Subdivide(cmd::subdivide::Args),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::ImportIct(a) => cmd::import_ict::run(a),
        Command::Info(a) => cmd::info::run(a),
        Command::Pose(a) => cmd::pose::run(a),
        Command::Subdivide(a) => cmd::subdivide::run(a),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            #[allow(clippy::print_stderr)]
            {
                eprintln!("error: {e:#}");
            }
            std::process::ExitCode::FAILURE
        }
    }
}
