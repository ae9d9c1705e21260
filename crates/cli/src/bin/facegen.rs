//! `facegen`: sample synthetic-face scenes and render them with ground truth.

use clap::{Parser, Subcommand};
use facefit_cli::cmd;

/// Generate labelled synthetic face images from a face model.
#[derive(Parser, Debug)]
#[command(name = "facegen", version, long_about = None, after_help = "Quick start:\n  facegen sample --model base.npz --count 4 --seed 1 --out scenes/\n  scripts/setup-render.sh\n  facegen render --scenes scenes/ --out renders/ --preview")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Sample scene specs (identity, expression, pose, gaze, assets, lighting, camera).
    Sample(cmd::sample::Args),
    /// Render scene specs with Blender Cycles, writing images and ground truth.
    Render(cmd::render::Args),
    /// An HDR panorama's lighting label: its order-2 spherical-harmonic coefficients.
    Lighting(cmd::lighting::Args),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Sample(a) => cmd::sample::run(a),
        Command::Render(a) => cmd::render::run(a),
        Command::Lighting(a) => cmd::lighting::run(a),
    };
    facefit_cli::exit_code(result)
}
