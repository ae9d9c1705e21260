//! `facefit pose`: evaluates `F(θ, Φ)` for the parameters in a JSON file and writes the
//! posed control mesh (OBJ or PLY), optionally with a picture.

use crate::picture::{self, View};
use anyhow::{Context, Result};
use facefit_mesh::Mesh;
use facefit_model::{Evaluator, PoseParams};
use std::path::PathBuf;

/// Arguments of `facefit pose`.
#[derive(clap::Args, Debug)]
#[command(
    after_help = "Example:\n  echo '{\"expression\": {\"mouthSmile_L\": 0.8, \"mouthSmile_R\": 0.8}, \"pose\": {\"jaw\": [0.2, 0, 0]}}' > p.json\n  facefit pose --model base.npz --params p.json --out smile.obj --picture smile.png\n\nParameters (data_schema/pose_params.schema.json): identity [K], expression {name: w},\npose {neck|jaw|eye_l|eye_r: [x, y, z] radians}, translation [x, y, z] cm; absent = 0.\nExpression weights outside [0, 1], angles past the joint limits, identity coefficients past\n±5 (unit variance) and translations past ±10 m are posed as given, with a note; unknown\nnames, missing or extra numbers and values too large to pose are refused."
)]
pub struct Args {
    /// Model file (.npz).
    #[arg(long)]
    pub model: PathBuf,
    /// Pose parameters (JSON); absent = all zero (the template).
    #[arg(long)]
    pub params: Option<PathBuf>,
    /// Output mesh (.obj or .ply).
    #[arg(long)]
    pub out: PathBuf,
    /// Also write a front + side picture (PNG).
    #[arg(long)]
    pub picture: Option<PathBuf>,
}

/// Poses and writes the mesh.
pub fn run(args: Args) -> Result<()> {
    // Every output before any work: format, folder, not a folder.
    crate::check_mesh_output(&args.out, "--out")?;
    if let Some(p) = &args.picture {
        picture::check_png_path(p, "--picture")?;
    }
    let model = facefit_model::file::load(&args.model)?;
    let params = match &args.params {
        Some(p) => PoseParams::read(p)?,
        None => PoseParams::default(),
    };
    let ev = Evaluator::<f64>::new(&model);
    let source = args
        .params
        .as_ref()
        .map_or("params".into(), |p| p.display().to_string());
    let theta = ev
        .theta(&model, &params)
        .map_err(|m| anyhow::anyhow!("{source}: {m}"))?;
    let x = ev.pose(&theta);
    let mesh = Mesh {
        positions: facefit_model::forward::to_points(&x),
        topology: model.topology.clone(),
    };
    // Finite parameters can still overflow (1e308 times a basis entry): refused here, with
    // the file named, before the picture is drawn or the mesh written.
    mesh.check_finite()
        .map_err(|e| anyhow::anyhow!("{source}: the parameters are too large to pose: {e}"))?;
    note_outside_limits(&model, &theta);
    // The picture is staged before the mesh is written and put in place after it, so that
    // a failure on the way replaces neither.
    let staged = match &args.picture {
        Some(p) => {
            let grey = vec![[0.75, 0.62, 0.55]; mesh.n_vertices()];
            let img = picture::render(
                &mesh.positions,
                &super::import_ict::visible_shell(&model),
                &grey,
                &[View::Front, View::Side],
                512,
            );
            Some(picture::stage_png(&img, p)?)
        }
        None => None,
    };
    facefit_mesh::write_mesh(&args.out, &mesh).context("cannot write the posed mesh")?;
    if let Some(s) = staged {
        s.commit()?;
    }
    match &args.picture {
        Some(p) => crate::say(&format!("wrote {} and {}", args.out.display(), p.display())),
        None => crate::say(&format!("wrote {}", args.out.display())),
    }
    Ok(())
}

/// Largest identity coefficient that [`note_outside_limits`] passes without a note, in
/// standard deviations.
const MAX_IDENTITY_SIGMA: f64 = 5.0;
/// Largest translation component, cm, that passes without a note (import-ict's bound on
/// coordinates).
const MAX_COORDINATE: f64 = facefit_model::ict::MAX_COORDINATE;

/// Says which joint angles lie outside the model's limits, which expression weights
/// outside `[0, 1]`, which identity coefficients past [`MAX_IDENTITY_SIGMA`] and which
/// translation components past [`MAX_COORDINATE`]: posed as given, but not a face the
/// model describes.
fn note_outside_limits(
    model: &facefit_model::FaceModel,
    theta: &facefit_model::forward::Theta<f64>,
) {
    use facefit_model::skeleton::JOINT_NAMES;
    let mut outside = Vec::new();
    for (j, name) in JOINT_NAMES.iter().enumerate() {
        for (a, axis) in ["x", "y", "z"].iter().enumerate() {
            let [lo, hi] = model.skeleton.limits[j][a];
            let v = theta.pose[j][a];
            if v < lo || v > hi {
                outside.push(format!(
                    "{name} {axis} = {}° (limits [{:.1}°, {:.1}°])",
                    compact(v.to_degrees(), 1),
                    lo.to_degrees(),
                    hi.to_degrees()
                ));
            }
        }
    }
    for (i, &w) in theta.expression.iter().enumerate() {
        if !(0.0..=1.0).contains(&w) {
            outside.push(format!(
                "{} = {} (weights lie in [0, 1])",
                model.expression_names[i],
                compact(w, usize::MAX)
            ));
        }
    }
    // α is unit-variance (synth draws N(0, I), train whitens): past 5σ is no face the
    // training data held.
    for (k, &a) in theta.identity.iter().enumerate() {
        if a.abs() > MAX_IDENTITY_SIGMA {
            outside.push(format!(
                "identity[{k}] = {} (coefficients have unit variance; |α| > {MAX_IDENTITY_SIGMA} is past {MAX_IDENTITY_SIGMA}σ)",
                compact(a, usize::MAX)
            ));
        }
    }
    let far = MAX_COORDINATE / 100.0;
    for (c, axis) in ["x", "y", "z"].iter().enumerate() {
        let t = theta.translation[c];
        if t.abs() > MAX_COORDINATE {
            outside.push(format!(
                "translation {axis} = {} cm (beyond ±{far} m of the origin)",
                compact(t, usize::MAX)
            ));
        }
    }
    if !outside.is_empty() {
        crate::say(&format!(
            "note: outside the model's range, posed as given: {}",
            outside.join("; ")
        ));
    }
}

/// `x` for a message: fixed-point with `decimals` (`usize::MAX`: the shortest form that
/// reads back the same) from 1e-4 to 1e6, scientific notation beyond, where fixed-point
/// would print hundreds of digits (1e300).
fn compact(x: f64, decimals: usize) -> String {
    if x == 0.0 || (1e-4..1e6).contains(&x.abs()) {
        if decimals == usize::MAX {
            format!("{x}")
        } else {
            format!("{x:.decimals$}")
        }
    } else {
        format!("{x:.3e}")
    }
}

#[cfg(test)]
mod tests {
    use super::compact;

    #[test]
    fn huge_and_tiny_values_print_in_scientific_notation() {
        assert_eq!(compact(1e300, usize::MAX), "1.000e300");
        assert_eq!(compact(-2.5e-300, usize::MAX), "-2.500e-300");
        assert_eq!(compact(1.5, usize::MAX), "1.5");
        assert_eq!(compact(-0.25, usize::MAX), "-0.25");
        assert_eq!(compact(57.29577951308232, 1), "57.3");
        assert_eq!(compact(5.7e301, 1), "5.700e301");
        assert_eq!(compact(0.0, 1), "0.0");
    }
}
