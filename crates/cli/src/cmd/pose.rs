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
    after_help = "Example:\n  echo '{\"expression\": {\"mouthSmile_L\": 0.8, \"mouthSmile_R\": 0.8}, \"pose\": {\"jaw\": [0.2, 0, 0]}}' > p.json\n  facefit pose --model base.npz --params p.json --out smile.obj --picture smile.png\n  \
    facefit pose --model run/model.npz --params run/params.json --scan scan_0003 --out fit3.obj\n\nParameters (data_schema/pose_params.schema.json): identity [K], expression {name: w},\npose {neck|jaw|eye_l|eye_r: [x, y, z] radians}, translation [x, y, z] cm; absent = 0.\nExpression weights more than 0.01 outside [0, 1], angles past the joint limits, identity\ncoefficients past ±5 (unit variance) and translations past ±10 m are posed as given, with\na note; unknown names, missing or extra numbers and values too large to pose are refused.\nA per-scan file (params.json, truth.json) needs --scan: one of its scans, by name or index."
)]
pub struct Args {
    /// Model file (.npz).
    #[arg(long)]
    pub model: PathBuf,
    /// Pose parameters (JSON); absent = all zero (the template). Also a per-scan file
    /// (params.json of train or fit, synth's truth.json) with --scan.
    #[arg(long)]
    pub params: Option<PathBuf>,
    /// The scan of a per-scan --params file to pose: its file name (scan_0003.ply), its
    /// name without the extension, or its index in the file (from 0).
    #[arg(long, requires = "params")]
    pub scan: Option<String>,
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
        Some(p) => read_params(p, args.scan.as_deref())?,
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

/// The parameters in `path`: a pose-parameters file, or with `scan` one entry of a
/// per-scan file (params.json, truth.json). Either given where the other is needed is
/// refused, saying what the file holds.
fn read_params(path: &std::path::Path, scan: Option<&str>) -> Result<PoseParams> {
    use super::{synth, train};
    // Not JSON: said as such, whichever of the three kinds the file was meant to be (the
    // pose-parameters reader would name the first field it does not know, such as a
    // truth.json's `format`).
    let value: serde_json::Value = crate::read_json(path)?;
    let format = value.get("format");
    let is = |f: &str| format.and_then(|v| v.as_str()) == Some(f);
    let entries: Vec<(String, PoseParams)> = match format {
        Some(_) if is(train::PARAMS_FORMAT) => {
            let what = "the params.json that train and fit write";
            let file: train::ScanParamsFile =
                crate::read_json_format(path, train::PARAMS_FORMAT, what)?;
            file.scans.into_iter().map(|s| (s.file, s.params)).collect()
        }
        Some(_) if is(synth::TRUTH_FORMAT) => {
            let what = "the truth.json that synth writes";
            let truth: synth::Truth = crate::read_json_format(path, synth::TRUTH_FORMAT, what)?;
            truth
                .scans
                .into_iter()
                .map(|s| (s.file, s.params))
                .collect()
        }
        Some(other) => anyhow::bail!(
            // One set of pose parameters has no `format`: a file with another is neither.
            "{}: format: {other}, expected {:?} (the params.json that train and fit write) or \
             {:?} (the truth.json that synth writes); a file of one set of pose parameters \
             has no \"format\" field",
            path.display(),
            train::PARAMS_FORMAT,
            synth::TRUTH_FORMAT
        ),
        None => {
            if let Some(name) = scan {
                anyhow::bail!(
                    "--scan {name}: {} holds one set of pose parameters, not a scan per \
                     entry (params.json of train or fit, or synth's truth.json); leave out \
                     --scan",
                    path.display()
                );
            }
            return Ok(PoseParams::read(path)?);
        }
    };
    let first = entries.first().map_or("none", |e| e.0.as_str());
    let Some(name) = scan else {
        anyhow::bail!(
            "{}: the parameters of {} scan(s); choose one with --scan NAME (such as {first}) or \
             its index, 0 to {}",
            path.display(),
            entries.len(),
            entries.len().saturating_sub(1)
        );
    };
    let stem = |f: &str| {
        std::path::Path::new(f)
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
    };
    let found = entries
        .iter()
        .position(|e| e.0 == name)
        .or_else(|| {
            entries
                .iter()
                .position(|e| stem(&e.0).as_deref() == Some(name))
        })
        .or_else(|| name.parse::<usize>().ok().filter(|&i| i < entries.len()));
    match found {
        Some(i) => Ok(entries.into_iter().nth(i).map(|e| e.1).unwrap_or_default()),
        None => anyhow::bail!(
            "--scan {name}: not a scan of {} ({} scan(s), such as {first}, or an index 0 to {})",
            path.display(),
            entries.len(),
            entries.len().saturating_sub(1)
        ),
    }
}

/// Largest identity coefficient that [`note_outside_limits`] passes without a note, in
/// standard deviations.
const MAX_IDENTITY_SIGMA: f64 = 5.0;
/// How far an expression weight may lie outside `[0, 1]` without a note: the fits' quartic
/// barrier is soft, so fitted weights of a neutral scan lie a few thousandths below 0.
const EXPRESSION_SLACK: f64 = 0.01;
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
                // Past 3e306 rad the angle in degrees overflows: said in radians.
                let shown = match v.to_degrees() {
                    d if d.is_finite() => format!("{}°", crate::fixed(d, 1)),
                    _ => format!("{} rad", crate::number(v, Some(4))),
                };
                outside.push(format!(
                    "{name} {axis} = {shown} (limits [{:.1}°, {:.1}°])",
                    lo.to_degrees(),
                    hi.to_degrees()
                ));
            }
        }
    }
    for (i, &w) in theta.expression.iter().enumerate() {
        if !(-EXPRESSION_SLACK..=1.0 + EXPRESSION_SLACK).contains(&w) {
            outside.push(format!(
                "{} = {} (weights lie in [0, 1])",
                model.expression_names[i],
                crate::fixed(w, 4)
            ));
        }
    }
    // α is unit-variance (synth draws N(0, I), train whitens): past 5σ is no face the
    // training data held.
    for (k, &a) in theta.identity.iter().enumerate() {
        if a.abs() > MAX_IDENTITY_SIGMA {
            outside.push(format!(
                "identity[{k}] = {} (coefficients have unit variance; |α| > {MAX_IDENTITY_SIGMA} is past {MAX_IDENTITY_SIGMA}σ)",
                crate::number(a, Some(4))
            ));
        }
    }
    let far = MAX_COORDINATE / 100.0;
    for (c, axis) in ["x", "y", "z"].iter().enumerate() {
        let t = theta.translation[c];
        if t.abs() > MAX_COORDINATE {
            outside.push(format!(
                "translation {axis} = {} cm (beyond ±{far} m of the origin)",
                crate::number(t, Some(4))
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
