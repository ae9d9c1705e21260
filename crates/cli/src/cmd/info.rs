//! `facefit info`: what a model file holds, a mesh's counts and extent (so that a scan can
//! be checked against a model's vertex count and units before a fit), or a summary of the
//! JSON files the tools write: per-scan parameters, a synth truth.json, an identity prior,
//! a training report, a scene spec, a lighting label, a render's annotation, and the
//! assets scenes name (a groom, an asset manifest).

use anyhow::Result;
use facefit_model::skeleton::JOINT_NAMES;
use std::path::{Path, PathBuf};

/// Arguments of `facefit info`.
#[derive(clap::Args, Debug)]
#[command(
    after_help = "Examples:\n  facefit info base.npz\n  facefit info scans/scan_0000.ply\n  \
    facefit info run/params.json\n  facefit info prior.json\n  \
    facefit info renders/000000/annotation.json\n  facefit info scenes/grooms/beard.json"
)]
pub struct Args {
    /// Model file (.npz), a mesh (.obj, .ply) for its counts and extent, or one of the
    /// tools' JSON files (params.json, truth.json, a prior, report.json, a scene spec, a
    /// lighting label, a render's annotation.json, a groom, an asset manifest) for a
    /// summary.
    pub model: PathBuf,
}

/// Prints the summary.
pub fn run(args: Args) -> Result<()> {
    if facefit_mesh::MeshFormat::from_path(&args.model).is_ok() {
        return mesh_info(&args.model);
    }
    if args.model.is_dir() {
        anyhow::bail!(
            "{}: a directory, not a model file (.npz) or a mesh (.obj, .ply)",
            args.model.display()
        );
    }
    let json = args
        .model
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("json"));
    if json {
        return json_info(&args.model);
    }
    let m = facefit_model::file::load(&args.model)?;
    let t = &m.topology;
    let (quads, tris, other) = t.face_kinds();
    let ev = facefit_model::Evaluator::<f64>::new(&m);
    let mut s = format!(
        "{}\n  vertices V = {}, faces {} ({} quads, {} triangles, {} other), {} UVs, {} material groups\n  identity components K = {}, expressions E = {}, landmarks {}, units cm\n  joints (Euler R = Rx(a)·Ry(b)·Rz(c), radians):\n",
        args.model.display(),
        m.n_vertices(),
        t.n_faces(),
        quads,
        tris,
        other,
        t.uvs.len(),
        t.groups.len(),
        m.n_identity(),
        m.n_expressions(),
        m.landmarks.len()
    );
    for (j, name) in JOINT_NAMES.iter().enumerate() {
        let l = m.skeleton.limits[j].map(|a| a.map(f64::to_degrees));
        s += &format!(
            "    {:6} at {:7.3?} cm, regressor over {:4} vertices, limits (deg) x {:.0?} y {:.0?} z {:.0?}\n",
            name,
            ev.joint_template[j],
            m.skeleton.regressor[j].len(),
            l[0],
            l[1],
            l[2]
        );
    }
    s += &format!("  expressions: {}\n", m.expression_names.join(", "));
    s += &format!(
        "  regions: {}\n",
        m.regions
            .iter()
            .map(|r| r.name.as_str())
            .collect::<Vec<_>>()
            .join(", ")
    );
    for n in &m.notes {
        s += &format!("  note: {n}\n");
    }
    crate::say(s.trim_end());
    Ok(())
}

/// A mesh's vertex and face counts, UVs, material groups and extent (in its own units;
/// a scan for an ICT model is in centimetres).
fn mesh_info(path: &std::path::Path) -> Result<()> {
    let mesh = facefit_mesh::read_mesh(path)?;
    let t = &mesh.topology;
    let (quads, tris, other) = t.face_kinds();
    let (c, rms) = facefit_mesh::centroid_and_rms_radius(&mesh.positions);
    let (lo, hi) = facefit_mesh::bounding_box(mesh.positions.iter().copied());
    let mut s = format!(
        "{} (mesh)\n  vertices {}, faces {} ({} quads, {} triangles, {} other), {} UVs, {} material groups",
        path.display(),
        mesh.n_vertices(),
        t.n_faces(),
        quads,
        tris,
        other,
        t.uvs.len(),
        t.groups.len()
    );
    if mesh.n_vertices() > 0 {
        let f = |x: f64| crate::fixed(x, 3);
        s += &format!(
            "\n  extent x [{}, {}] y [{}, {}] z [{}, {}], centroid [{}, {}, {}], RMS distance \
             from it {} (the file's units)",
            f(lo[0]),
            f(hi[0]),
            f(lo[1]),
            f(hi[1]),
            f(lo[2]),
            f(hi[2]),
            f(c[0]),
            f(c[1]),
            f(c[2]),
            f(rms)
        );
    }
    crate::say(&s);
    Ok(())
}

/// What `info` says of a JSON file it does not describe.
const JSON_KINDS: &str = "per-scan parameters (params.json), a synth truth.json, an identity \
     prior (facefit gmm), a training report (report.json), a scene spec (facegen sample), a \
     lighting label (facegen lighting), a render's annotation.json (facegen render), a groom \
     (data_schema/groom.md) or an asset manifest (data_schema/asset_manifest.schema.json)";

/// A summary of one of the tools' JSON files, told apart by its `format` (a prior has none:
/// by its fields).
fn json_info(path: &Path) -> Result<()> {
    let value: serde_json::Value = crate::read_json(path)?;
    let format = value.get("format").and_then(|f| f.as_str());
    let text = match format {
        Some(super::train::PARAMS_FORMAT) => {
            let file: super::train::ScanParamsFile = crate::read_json_format(
                path,
                super::train::PARAMS_FORMAT,
                "the params.json that train and fit write",
            )?;
            let errors: Vec<_> = file.scans.iter().map(|s| s.error).collect();
            let params: Vec<_> = file.scans.iter().map(|s| (&s.file, &s.params)).collect();
            let mut t = format!(
                "{} (per-scan parameters, {})\n",
                path.display(),
                format_of(&value)
            );
            t += &params_summary(&params);
            if !errors.is_empty() {
                let n = errors.len() as f64;
                let rms = (errors.iter().map(|e| e.rms_mm * e.rms_mm).sum::<f64>() / n).sqrt();
                let max = errors.iter().fold(0.0f64, |m, e| m.max(e.max_mm));
                t += &format!("\n  fit error: RMS {rms:.3} mm over the scans, max {max:.3} mm");
            }
            t
        }
        Some(super::synth::TRUTH_FORMAT) => {
            let truth: super::synth::Truth = crate::read_json_format(
                path,
                super::synth::TRUTH_FORMAT,
                "the truth.json that synth writes",
            )?;
            let params: Vec<_> = truth.scans.iter().map(|s| (&s.file, &s.params)).collect();
            let o = &truth.options;
            format!(
                "{} (synth ground truth, {})\n  drawn from {} (units {}), seed {}: noise {} mm, \
                 {} expression(s) of intensity {}, neck ±{}°, jaw {}°, eyes ±{}°, translation \
                 ±{} cm{}\n{}",
                path.display(),
                format_of(&value),
                truth.model,
                truth.units,
                o.seed,
                o.noise_mm,
                o.active_expressions,
                o.expression_intensity,
                o.neck_deg,
                o.jaw_deg,
                o.eye_deg,
                o.translation_cm,
                if o.neutral { ", neutral" } else { "" },
                params_summary(&params)
            )
        }
        Some("facefit-train-report") => {
            let get = |k: &str| value.get(k).and_then(|v| v.as_f64());
            let peak = get("peak_resident_bytes")
                .map_or("unknown".to_string(), |b| format!("{:.2} GB", b / 1e9));
            format!(
                "{} (training report, {})\n  iterations {}, {} s, final loss {}\n  training fit: \
                 RMS {} mm over every scan and vertex; peak memory {peak}",
                path.display(),
                format_of(&value),
                get("iterations").map_or("?".into(), |v| v.to_string()),
                get("seconds").map_or("?".into(), |v| format!("{v:.1}")),
                get("final_loss").map_or("none".into(), |v| crate::fixed(v, 4)),
                get("training_rms_mm").map_or("?".into(), |v| format!("{v:.3}")),
            )
        }
        None if value.get("components").is_some() && value.get("dim").is_some() => {
            let prior = facefit_sampler::IdentityPrior::from_json_file(path)?;
            let weights: Vec<String> = prior
                .components
                .iter()
                .map(|c| format!("{:.3}", c.weight))
                .collect();
            let mut t = format!(
                "{} (identity prior, version {})\n  {} component(s) over K = {} coefficients, \
                 {} covariances, sampling scale sigma {}\n  weights {}",
                path.display(),
                prior.version,
                prior.components.len(),
                prior.dim,
                prior.covariance_type.as_str(),
                prior.sigma.map_or("default".into(), |s| s.to_string()),
                weights.join(", ")
            );
            if let Some(f) = &prior.fit {
                t += &format!(
                    "\n  fitted to {} samples: mean log-likelihood {:.4} nats, BIC {:.2}, {} EM \
                     iterations ({}), {} restart(s)",
                    f.n_samples,
                    f.mean_log_likelihood,
                    f.bic,
                    f.n_iter,
                    if f.converged {
                        "converged"
                    } else {
                        "not converged"
                    },
                    f.n_init
                );
            }
            t
        }
        None if value.get("camera").is_some() && value.get("illumination").is_some() => {
            // Checked as `facegen render` checks it, then shown aspect by aspect.
            facefit_sampler::SceneSpec::from_json_file(path)?;
            let mut t = format!(
                "{} (scene spec, version {}): scene {}, seed {}",
                path.display(),
                value["version"],
                value["index"],
                value["seed"]
            );
            for key in [
                "model",
                "identity",
                "expression",
                "pose",
                "assets",
                "illumination",
                "camera",
                "render",
                "mesh",
            ] {
                if let Some(v) = value.get(key) {
                    t += &format!("\n  {key:12} {}", shorten(&v.to_string(), 96));
                }
            }
            t
        }
        None if value.get("sh2").is_some() && value.get("hdri").is_some() => {
            lighting_summary(path)?
        }
        None if value.get("landmarks").is_some() && value.get("scene_parameters").is_some() => {
            annotation_summary(path)?
        }
        None if value.get("points_per_strand").is_some() && value.get("root_face").is_some() => {
            groom_summary(path)?
        }
        None if value.get("textures").is_some() && value.get("hair").is_some() => {
            manifest_summary(path)?
        }
        Some(other) => anyhow::bail!(
            "{}: a {other:?} file, not one info describes; expected {JSON_KINDS}",
            path.display()
        ),
        None => anyhow::bail!(
            "{}: JSON without a \"format\" field, and none of the kinds told apart by their \
             fields; expected {JSON_KINDS}",
            path.display()
        ),
    };
    crate::say(&text);
    Ok(())
}

/// A groom (data_schema/groom.md), checked as `facegen render` checks it before placing
/// it: strand and point counts, the topology its roots refer to, lengths and radii.
fn groom_summary(path: &Path) -> Result<String> {
    let g = facefit_model::groom::Groom::read(path)?;
    let region = serde_json::to_value(g.region)?;
    Ok(format!(
        "{} (groom {:?}, version {}, {} region)\n  {} strands of {} points, mean length {:.2} \
         cm, radius {} cm at the root to {} cm at the tip\n  roots on a mesh of {} vertices \
         and {} faces",
        path.display(),
        g.name,
        g.version,
        region.as_str().unwrap_or("?"),
        g.n_strands(),
        g.points_per_strand,
        g.mean_strand_length_cm(),
        g.root_radius_cm,
        g.tip_radius_cm,
        g.n_vertices,
        g.n_faces
    ))
}

/// An asset manifest (data_schema/asset_manifest.schema.json), checked as `facegen sample
/// --assets` checks it (every file it names exists): how many assets of each kind.
fn manifest_summary(path: &Path) -> Result<String> {
    let m = facefit_sampler::AssetManifest::from_json_file(path)?;
    let h = &m.hair;
    Ok(format!(
        "{} (asset manifest, version {})\n  {} face texture(s), {} eye colour(s), mouth {} / \
         teeth {} / tongue {} texture(s), {} HDR panorama(s)\n  grooms: {} scalp, {} \
         eyebrows, {} beard, {} eyelashes",
        path.display(),
        m.version,
        m.textures.len(),
        m.eye_colours.len(),
        m.mouth_textures.len(),
        m.teeth_textures.len(),
        m.tongue_textures.len(),
        m.hdris.len(),
        h.scalp.len(),
        h.eyebrows.len(),
        h.beard.len(),
        h.eyelashes.len()
    ))
}

/// A lighting label of `facegen lighting --out`, checked as written.
fn lighting_summary(path: &Path) -> Result<String> {
    let l: super::lighting::LightingLabel = crate::read_json(path)?;
    let dc = l.sh2[0];
    Ok(format!(
        "{} (lighting label, {} frame)\n  {} turned {} rad, × {}: L00 (R, G, B) {:.4} {:.4} \
         {:.4}\n  diffuse irradiance from the nine coefficients against the panorama's own: RMS \
         {:.1}%, worst {:.1}% of the brightest",
        path.display(),
        l.frame,
        l.hdri,
        l.rotation_rad,
        l.intensity,
        dc[0],
        dc[1],
        dc[2],
        100.0 * l.irradiance_rms_fraction,
        100.0 * l.irradiance_worst_fraction
    ))
}

/// The fields of a render's annotation.json that [`annotation_summary`] shows
/// (data_schema/annotation.schema.json; the others are not read).
#[derive(serde::Deserialize)]
struct Annotation {
    version: u32,
    scene: String,
    spec: String,
    image: String,
    segmentation: String,
    depth: AnnotationPass,
    resolution: [u32; 2],
    subdivision_levels: u32,
    render: AnnotationRender,
    landmarks: Vec<AnnotationLandmark>,
    appearance: AnnotationAppearance,
    #[serde(default)]
    hair: Vec<AnnotationHair>,
    illumination_sh2: AnnotationLighting,
}

#[derive(serde::Deserialize)]
struct AnnotationRender {
    samples: u32,
    device: String,
    denoise: bool,
}

#[derive(serde::Deserialize)]
struct AnnotationPass {
    path: String,
}

#[derive(serde::Deserialize)]
struct AnnotationLandmark {
    name: String,
    visible: bool,
}

#[derive(serde::Deserialize)]
struct AnnotationAppearance {
    skin_albedo: [f64; 3],
    iris_albedo: [f64; 3],
}

#[derive(serde::Deserialize)]
struct AnnotationHair {
    id: String,
    n_strands: u64,
}

#[derive(serde::Deserialize)]
struct AnnotationLighting {
    panorama: String,
    camera: [[f64; 3]; 9],
}

/// A render's annotation: what was rendered, how many landmarks are visible, the compact
/// appearance labels, and whether the images it names are beside it.
fn annotation_summary(path: &Path) -> Result<String> {
    let a: Annotation = crate::read_json(path)?;
    let dir = path.parent().unwrap_or(Path::new("."));
    let (pupils, points): (Vec<_>, Vec<_>) = a
        .landmarks
        .iter()
        .partition(|l| l.name.starts_with("pupil"));
    let seen = |ls: &[&AnnotationLandmark]| ls.iter().filter(|l| l.visible).count();
    let pupils_seen: Vec<&str> = pupils
        .iter()
        .filter(|l| l.visible)
        .map(|l| l.name.as_str())
        .collect();
    let hair: Vec<String> = a
        .hair
        .iter()
        .map(|h| format!("{} ({} strands)", h.id, h.n_strands))
        .collect();
    let files: Vec<String> = [&a.image, &a.segmentation, &a.depth.path]
        .iter()
        .map(|f| {
            let there = if dir.join(f).is_file() {
                ""
            } else {
                " (missing)"
            };
            format!("{f}{there}")
        })
        .collect();
    let (s, i, dc) = (
        a.appearance.skin_albedo,
        a.appearance.iris_albedo,
        a.illumination_sh2.camera[0],
    );
    Ok(format!(
        "{} (render annotation, version {}): scene {} from {}\n  {} × {} pixels, {} samples on \
         {}{}, subdivision level {}; {}\n  landmarks: {} of {} visible; pupils visible: {}\n  \
         skin albedo [{:.2}, {:.2}, {:.2}], iris albedo [{:.2}, {:.2}, {:.2}]; hair: {}\n  \
         lighting {}: L00 (R, G, B) {:.4} {:.4} {:.4}",
        path.display(),
        a.version,
        a.scene,
        a.spec,
        a.resolution[0],
        a.resolution[1],
        a.render.samples,
        a.render.device,
        if a.render.denoise { ", denoised" } else { "" },
        a.subdivision_levels,
        files.join(", "),
        seen(&points),
        points.len(),
        if pupils_seen.is_empty() {
            "none".to_string()
        } else {
            pupils_seen.join(", ")
        },
        s[0],
        s[1],
        s[2],
        i[0],
        i[1],
        i[2],
        if hair.is_empty() {
            "none".to_string()
        } else {
            hair.join(", ")
        },
        a.illumination_sh2.panorama,
        dc[0],
        dc[1],
        dc[2]
    ))
}

/// `text` cut to `max` characters, with `…` where it was cut.
fn shorten(text: &str, max: usize) -> String {
    match text.char_indices().nth(max) {
        Some((at, _)) => format!("{}…", &text[..at]),
        None => text.to_string(),
    }
}

/// `"FORMAT vN"` of a file that has both fields.
fn format_of(value: &serde_json::Value) -> String {
    let f = value.get("format").and_then(|f| f.as_str()).unwrap_or("?");
    let v = value.get("version").and_then(|v| v.as_u64()).unwrap_or(0);
    format!("{f} v{v}")
}

/// The scans' names, identity dimension and spread, expressions in use and the largest
/// angle of each joint, of `(file, params)` pairs.
fn params_summary(scans: &[(&String, &facefit_model::params::PoseParams)]) -> String {
    let n = scans.len();
    let (Some(first), Some(last)) = (scans.first(), scans.last()) else {
        return "  no scans".into();
    };
    let k = scans.iter().map(|s| s.1.identity.len()).max().unwrap_or(0);
    let values: Vec<f64> = scans
        .iter()
        .flat_map(|s| s.1.identity.iter().copied())
        .collect();
    let rms = (values.iter().map(|a| a * a).sum::<f64>() / values.len().max(1) as f64).sqrt();
    let mut used = std::collections::BTreeSet::new();
    let mut largest = 0.0f64;
    for (_, p) in scans {
        for (name, &w) in &p.expression {
            if w.abs() > 1e-3 {
                used.insert(name.as_str());
            }
            largest = largest.max(w.abs());
        }
    }
    let mut t = format!(
        "  scans {n} ({} … {}), identity K = {k} (RMS coefficient {rms:.3})\n  expressions: {} \
         non-zero (> 0.001) in some scan, largest weight {largest:.3}",
        first.0,
        last.0,
        used.len()
    );
    for joint in JOINT_NAMES.iter().copied() {
        let angles: Vec<[f64; 3]> = scans
            .iter()
            .filter_map(|s| s.1.pose.get(joint).copied())
            .collect();
        if angles.is_empty() {
            continue;
        }
        let max = (0..3).map(|a| {
            angles
                .iter()
                .fold(0.0f64, |m, g| m.max(g[a].abs()))
                .to_degrees()
        });
        let max: Vec<String> = max.map(|d| format!("{d:.2}")).collect();
        t += &format!(
            "\n  {joint:6} largest |angle| x {}°, y {}°, z {}°",
            max[0], max[1], max[2]
        );
    }
    t
}
