//! `facefit import-ict`: the ICT-FaceKit folder → a facefit model file, a rig report and a
//! picture of the skin weights.

use crate::picture::{self, View};
use anyhow::{Context, Result};
use facefit_model::skeleton::N_INFLUENCES;
use facefit_model::{FaceModel, file, ict};
use std::path::PathBuf;

/// Arguments of `facefit import-ict`.
#[derive(clap::Args, Debug)]
#[command(
    after_help = "Example:\n  tar -xJf ../shared/ict-facekit/FaceXModel.tar.xz -C /tmp\n  facefit import-ict /tmp/FaceXModel --out base.npz"
)]
pub struct Args {
    /// The original ICT-FaceKit `FaceXModel/` folder (OBJ files + vertex_indices.json).
    pub dir: PathBuf,
    /// Output model file (.npz).
    #[arg(long)]
    pub out: PathBuf,
    /// Keep the first K (0 to 100) of ICT's 100 identity modes; 0 gives the mean face with
    /// its expressions only.
    #[arg(long, default_value_t = 100)]
    pub identity_components: usize,
    /// Store float arrays as f32 (half the size; about 1e-6 cm error on a face).
    #[arg(long)]
    pub f32: bool,
    /// Skin-weight picture (PNG); default: the output path with `_skin.png`.
    #[arg(long)]
    pub picture: Option<PathBuf>,
}

/// Influence colours for the skin-weight picture: base grey, neck orange, jaw green, eyes
/// blue and magenta.
pub const INFLUENCE_COLOURS: [[f64; 3]; N_INFLUENCES] = [
    [0.55, 0.55, 0.55],
    [0.95, 0.55, 0.1],
    [0.1, 0.75, 0.2],
    [0.15, 0.35, 0.95],
    [0.8, 0.2, 0.8],
];

/// Runs the import.
pub fn run(args: Args) -> Result<()> {
    // The flag before any work, named as the user gave it (the importer's own check names
    // the folder's field).
    if args.identity_components > ict::IDENTITY_MODES {
        anyhow::bail!(
            "--identity-components {}: expected 0 to {} (ICT has {} identity modes)",
            args.identity_components,
            ict::IDENTITY_MODES,
            ict::IDENTITY_MODES
        );
    }
    // Every output before any work: extension, folder, not a folder.
    let npz = args
        .out
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("npz"));
    if !npz {
        anyhow::bail!(
            "--out {}: model files are NumPy archives; name the file .npz",
            args.out.display()
        );
    }
    crate::check_output(&args.out, "--out")?;
    let (picture, picture_flag) = match &args.picture {
        Some(p) => (p.clone(), "--picture"),
        None => (sibling(&args.out, "_skin.png"), "--out (its skin picture)"),
    };
    picture::check_png_path(&picture, picture_flag)?;
    let report_path = sibling(&args.out, "_rig.json");
    crate::check_output(&report_path, "--out (its rig report)")?;
    let t0 = std::time::Instant::now();
    let (model, report) = ict::import(&args.dir, args.identity_components)
        .with_context(|| format!("importing {}", args.dir.display()))?;
    let precision = if args.f32 {
        file::Precision::F32
    } else {
        file::Precision::F64
    };
    // The picture and the report are staged before the model is written and put in place
    // after it, so that a failure on the way replaces none of the three.
    let staged = [
        picture::stage_png(&skin_image(&model), &picture)?,
        crate::stage_json(&report_path, &report)?,
    ];
    file::save_as(&model, &args.out, precision)?;
    for s in staged {
        s.commit()?;
    }
    crate::say(&format!(
        "imported {} in {:.1} s: V = {}, {} faces, K = {}, E = {}\n\
         eye spheres: L centre {:.3?} r {:.3} cm (rms {:.3} mm), R centre {:.3?} r {:.3} cm (rms {:.3} mm)\n\
         jaw: axis {:.3?}, jawOpen = {:.2}°, pivot {:.2?} cm; lower-teeth rigid rms {:.3} mm\n\
         jawOpen reproduced by the jaw rotation: rms {:.3} mm over {} vertices (displacement rms {:.2} mm)\n\
         wrote {}, {}, {}",
        args.dir.display(),
        t0.elapsed().as_secs_f64(),
        model.n_vertices(),
        model.topology.n_faces(),
        model.n_identity(),
        model.n_expressions(),
        report.eye_spheres[0].centre,
        report.eye_spheres[0].radius,
        report.eye_spheres[0].rms_residual_mm,
        report.eye_spheres[1].centre,
        report.eye_spheres[1].radius,
        report.eye_spheres[1].rms_residual_mm,
        report.jaw_axis,
        report.jaw_angle_deg,
        report.jaw_pivot,
        report.lower_teeth_rigid_rms_mm,
        report.jaw_rms_mm,
        report.jaw_measured_vertices,
        report.jaw_displacement_rms_mm,
        args.out.display(),
        report_path.display(),
        picture.display()
    ));
    Ok(())
}

/// Paints the skin weights (front and side views).
pub fn skin_image(model: &FaceModel) -> image::RgbImage {
    let colours: Vec<[f64; 3]> = model
        .skin_weights
        .iter()
        .map(|w| {
            std::array::from_fn(|c| {
                (0..N_INFLUENCES)
                    .map(|i| w[i] * INFLUENCE_COLOURS[i][c])
                    .sum()
            })
        })
        .collect();
    picture::render(
        &model.template,
        &visible_shell(model),
        &colours,
        &[View::Front, View::Side],
        512,
    )
}

/// The faces a picture should show: without the transparent layers over the eyes
/// (lacrimal fluid, eye blend, eye occlusion), which would hide the eyeballs.
pub fn visible_shell(model: &FaceModel) -> facefit_mesh::Topology {
    let hidden: Vec<std::ops::RangeInclusive<u32>> = model
        .regions
        .iter()
        .filter(|r| {
            ["lacrimal_fluid", "eye_blend", "eye_occlusion"]
                .iter()
                .any(|h| r.name.starts_with(h))
        })
        .map(|r| r.first..=r.last)
        .collect();
    let faces: Vec<&[u32]> = model
        .topology
        .faces()
        .filter(|f| !f.iter().any(|v| hidden.iter().any(|h| h.contains(v))))
        .collect();
    facefit_mesh::Topology::from_polygons(&faces)
}

/// `dir/stem<suffix>` for an output path `dir/stem.ext`.
pub fn sibling(path: &std::path::Path, suffix: &str) -> PathBuf {
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!("{stem}{suffix}"))
}
