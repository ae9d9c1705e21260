//! `facegen render`: renders scene specs with Blender Cycles (`scripts/render.py`, run by
//! the `bpy` module of a project venv) and writes the ground truth of every image.
//!
//! For each scene spec `DIR/NAME.json` the output folder `OUT/NAME/` receives `image.png`,
//! `passes.exr` (depth, normal, position, material index), `segmentation.png` and, last,
//! `annotation.json`: a scene counts as done exactly when its annotation exists, so a
//! re-run (after a crash or Ctrl-C) renders only what is missing. Every file is written
//! under a temporary name and renamed into place. The labels are computed here, from the
//! model and the spec alone (see [`labels`]), so the same spec always gives the same labels;
//! Blender only reports, per landmark, the first opaque surface hit by the ray through it
//! (a deterministic ray cast against the rendered, subdivided surface), which decides the
//! visibility flag.
//!
//! Render jobs (`data_schema/render_job.schema.json`) are the fully resolved input of
//! render.py: paths, materials, camera and settings, nothing left to decide. Jobs go to `W`
//! long-lived Blender workers ([`worker`]) so Blender starts once per worker, not per image.

pub mod labels;
pub mod panorama;
pub mod worker;

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result, anyhow, bail};
use facefit_model::groom::{Groom, GroomRegion, mirror_map};
use facefit_model::{Evaluator, FaceModel};
use facefit_sampler::{
    GroomChoice, MAX_RESOLUTION, MAX_SAMPLES, MIN_RESOLUTION, RenderDevice, SceneSpec, SkyMoments,
};
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::{Value, json};

use super::sample::pose_scene;
use crate::repo_root;
use labels::{FaceLabels, Landmark, PinholeCamera, PointDef, Shader};
pub use panorama::read_panorama;

/// A landmark (a point of the surface) is visible when the first opaque surface along its
/// camera ray lies within this distance of it (cm): 2 mm. Pupils: [`label_visible`].
pub const VISIBILITY_TOLERANCE_CM: f64 = 0.2;
/// A landmark is visible only where its surface faces the camera by more than this
/// cosine between the face normal and the camera ray (cos 70°): at grazing incidence a
/// pixel covers centimetres of surface and the label cannot be pinned to one pixel.
pub const VISIBILITY_MIN_COSINE: f64 = 0.342;
/// How far a spec's mesh may lie from the spec's own identity, expression and pose (cm):
/// 1 µm, far above the rounding of a mesh file and far below anything visible.
pub const MESH_TOLERANCE_CM: f64 = 1e-4;
/// The posed mesh of a spec whose mesh file is absent, in its scene folder while it renders.
const POSED_MESH_TMP: &str = ".mesh.tmp.ply";
/// A pupil (an opening, see [`label_visible`]) is hidden by an opaque surface that lies
/// more than this nearer the camera than the pupil's centre along its ray (cm): 0.5 mm.
/// Nothing opaque belongs there (the cornea's front is 1.8 mm ahead, a closed lid's skin
/// 2.4–4 mm on ICT), and the aperture's own rim (±0.27 mm about the centre along the
/// pupil's axis) meets no ray to the centre within 75° of that axis.
pub const PUPIL_OCCLUSION_MARGIN_CM: f64 = 0.05;
/// Annotation format version.
pub const ANNOTATION_VERSION: u32 = 1;
/// Render job format version.
pub const JOB_VERSION: u32 = 1;

/// Where Cycles renders.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Device {
    /// CPU.
    Cpu,
    /// NVIDIA CUDA.
    Cuda,
    /// NVIDIA OptiX.
    Optix,
}

impl Device {
    fn name(self) -> &'static str {
        match self {
            Device::Cpu => "cpu",
            Device::Cuda => "cuda",
            Device::Optix => "optix",
        }
    }
}

/// Arguments of `facegen render`.
#[derive(clap::Args, Debug)]
#[command(
    after_help = "Example:\n  scripts/setup-render.sh\n  facegen render --scenes scenes/ --out renders/ --workers 2\n  facegen render --scenes scenes/ --out renders/ --shard 3/10   # or SLURM_ARRAY_TASK_ID\n\nOutputs per scene (OUT/NAME/): image.png, passes.exr, segmentation.png, annotation.json\n(landmarks, camera, lighting coefficients, skin/iris/hair appearance;\ndata_schema/annotation.schema.json, written last). See docs/rendering.md.\n\n<repo> below is $FACEFIT_ROOT, else the checkout the binary was built from, else the\nnearest folder above the binary that holds scripts/render.py."
)]
pub struct Args {
    /// Folder of scene specs (`*.json`, data_schema/scene.schema.json; hidden files, .name,
    /// are skipped).
    #[arg(long)]
    pub scenes: PathBuf,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Image width in pixels, 4 to 65,536 (the height keeps the spec's aspect ratio and
    /// must stay within the same limits, Blender's).
    #[arg(long, value_parser = clap::value_parser!(u32)
        .range(i64::from(MIN_RESOLUTION)..=i64::from(MAX_RESOLUTION)))]
    pub resolution: Option<u32>,
    /// Path-tracing samples per pixel, 1 to 16,777,216 (overrides the spec).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=i64::from(MAX_SAMPLES)))]
    pub samples: Option<u32>,
    /// Cycles device (overrides the spec; the spec's `gpu` means cuda).
    #[arg(long, value_enum)]
    pub device: Option<Device>,
    /// Render only shard i of N (0-based, scenes in name order, scene k goes to k mod N).
    /// Without it: SLURM_ARRAY_TASK_ID / SLURM_ARRAY_TASK_COUNT, or JOB_COMPLETION_INDEX
    /// (Kubernetes Indexed Job) with --shard-count or FACEGEN_SHARD_COUNT.
    #[arg(long)]
    pub shard: Option<String>,
    /// Number of shards for an index taken from JOB_COMPLETION_INDEX.
    #[arg(long, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    pub shard_count: Option<usize>,
    /// Number of long-lived Blender worker processes.
    #[arg(long, default_value_t = 1, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    pub workers: usize,
    /// Blender's Python (else FACEFIT_BLENDER_PYTHON, else `<repo>`/.venv/bin/python).
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// render.py (default `<repo>`/scripts/render.py).
    #[arg(long)]
    pub script: Option<PathBuf>,
    /// Model file (default: each spec's `model.path`).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Folder of HDR panoramas `ID.hdr`, used (with a note) when a spec's `hdri_path` does
    /// not exist on this machine (default `<repo>`/../shared/hdri).
    #[arg(long)]
    pub hdri_dir: Option<PathBuf>,
    /// Catmull-Clark levels at render time, at most 5 (each multiplies the faces by 4).
    #[arg(long, default_value_t = 3, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(0..=5))]
    pub subdivision_levels: usize,
    /// Preview: at most 64 pixels wide, at most 16 samples, no denoising.
    #[arg(long)]
    pub preview: bool,
}

/// The Blender interpreter: flag, then FACEFIT_BLENDER_PYTHON, then `<repo>`/.venv.
pub fn find_python(flag: Option<&Path>) -> Result<PathBuf> {
    let (path, from) = match (flag, std::env::var_os("FACEFIT_BLENDER_PYTHON")) {
        (Some(p), _) => (p.to_path_buf(), "--python"),
        (None, Some(p)) => (PathBuf::from(p), "FACEFIT_BLENDER_PYTHON"),
        (None, None) => (repo_root().join(".venv/bin/python"), "the default"),
    };
    if !path.exists() {
        bail!(
            "Blender's Python not found at {} ({from}): run scripts/setup-render.sh",
            path.display()
        );
    }
    Ok(path)
}

/// Shard `(i, n)` from the flag or the environment (Slurm array, Kubernetes Indexed Job).
pub fn resolve_shard(flag: Option<&str>, count: Option<usize>) -> Result<(usize, usize)> {
    let parse = |s: &str, what: &str| -> Result<usize> {
        s.trim()
            .parse()
            .with_context(|| format!("{what}: '{s}' is not a whole number"))
    };
    let (i, n) = if let Some(s) = flag {
        let (i, n) = s
            .split_once('/')
            .with_context(|| format!("--shard '{s}': expected i/N, for example 0/4"))?;
        (parse(i, "--shard")?, parse(n, "--shard")?)
    } else if let Ok(id) = std::env::var("SLURM_ARRAY_TASK_ID") {
        let n = match std::env::var("SLURM_ARRAY_TASK_COUNT") {
            Ok(n) => parse(&n, "SLURM_ARRAY_TASK_COUNT")?,
            Err(_) => count.context("SLURM_ARRAY_TASK_ID is set but not SLURM_ARRAY_TASK_COUNT")?,
        };
        // The task's place in its array, whatever the array's first index and step
        // (`--array=1-10`, `--array=0-98:2`).
        let id = parse(&id, "SLURM_ARRAY_TASK_ID")?;
        let env = |name: &str, default: usize| -> Result<usize> {
            std::env::var(name).map_or(Ok(default), |v| parse(&v, name))
        };
        let (min, step) = (
            env("SLURM_ARRAY_TASK_MIN", 0)?,
            env("SLURM_ARRAY_TASK_STEP", 1)?,
        );
        if id < min || step == 0 || (id - min) % step != 0 {
            bail!(
                "SLURM_ARRAY_TASK_ID {id} is not in the array that SLURM_ARRAY_TASK_MIN {min} \
                 and SLURM_ARRAY_TASK_STEP {step} describe"
            );
        }
        let i = (id - min) / step;
        if i >= n {
            bail!(
                "SLURM_ARRAY_TASK_ID {id}: task {i} of an array of SLURM_ARRAY_TASK_COUNT {n} \
                 tasks (from {min}, step {step}); the array's tasks must be consecutive"
            );
        }
        (i, n)
    } else if let Ok(i) = std::env::var("JOB_COMPLETION_INDEX") {
        let n = match (count, std::env::var("FACEGEN_SHARD_COUNT")) {
            (Some(n), _) => n,
            (None, Ok(n)) => parse(&n, "FACEGEN_SHARD_COUNT")?,
            (None, Err(_)) => {
                bail!("JOB_COMPLETION_INDEX is set: give --shard-count or FACEGEN_SHARD_COUNT")
            }
        };
        (parse(&i, "JOB_COMPLETION_INDEX")?, n)
    } else {
        (0, 1)
    };
    if n == 0 || i >= n {
        bail!("shard {i}/{n}: need 0 <= i < N");
    }
    Ok((i, n))
}

/// Per model: labels, stencils and the topology file the workers read.
struct ModelData {
    model: FaceModel,
    labels: FaceLabels,
    points: Vec<PointDef>,
    topology_file: PathBuf,
    /// The template's vertex symmetry, for mirrored grooms.
    mirror: Vec<u32>,
    /// The model's forward pass, to pose each spec's parameters.
    evaluator: Evaluator<f64>,
}

fn load_model(path: &Path, levels: usize, work: &Path, key: usize) -> Result<ModelData> {
    // The model file's errors name it themselves.
    let model = facefit_model::file::load(path).context("the scene's model")?;
    let labels = labels::face_labels(&model);
    let points =
        labels::point_defs(&model, levels).map_err(|e| anyhow!("{}: {e}", path.display()))?;
    let topology_file = work.join(format!("topology-{key}.json"));
    let topo = &model.topology;
    crate::write_json(
        &topology_file,
        &json!({
            "n_vertices": model.n_vertices(),
            "face_offsets": topo.face_offsets,
            "face_vertices": topo.face_vertices,
            "face_material": labels.face_material,
            "uvs": topo.uvs,
            "face_uvs": topo.face_uvs,
        }),
    )?;
    let mirror = mirror_map(&model.template);
    let evaluator = Evaluator::new(&model);
    Ok(ModelData {
        evaluator,
        model,
        labels,
        points,
        topology_file,
        mirror,
    })
}

/// Resolves `p` (from a spec in `base`): absolute, else relative to the spec's folder,
/// else relative to the working directory.
fn resolve(base: &Path, p: &str) -> PathBuf {
    let p = Path::new(p);
    if p.is_absolute() {
        return p.to_path_buf();
    }
    let b = base.join(p);
    if b.exists() { b } else { p.to_path_buf() }
}

/// A built-in asset (no file): an empty path or one starting with `builtin:`.
fn builtin(path: &str) -> bool {
    path.is_empty() || path.starts_with("builtin:")
}

/// Subsurface mean free paths of the default skin, RGB (m).
const SKIN_SSS_RADIUS_M: [f64; 3] = [0.0048, 0.0018, 0.0010];
/// Height of the meso-scale displacement map's full range (0 to 1), m (1 mm).
const DISPLACEMENT_COARSE_M: f64 = 0.001;
/// Height of the pore-scale displacement map's full range, m (0.1 mm).
const DISPLACEMENT_FINE_M: f64 = 0.0001;

/// A texture map of the spec: `None` for a built-in one, else its checked, absolute path.
fn texture_file(base: &Path, id: &str, field: &str, path: &str) -> Result<Option<PathBuf>> {
    if builtin(path) {
        return Ok(None);
    }
    let p = resolve(base, path);
    if !p.is_file() {
        bail!("texture '{id}': {field} map not found: {}", p.display());
    }
    Ok(Some(p.canonicalize()?))
}

/// Mean colour of an sRGB image in linear RGB.
fn mean_linear_colour(path: &Path) -> Result<[f64; 3]> {
    let img = image::open(path)
        .with_context(|| format!("reading texture {}", path.display()))?
        .to_rgb32f();
    let lin = |c: f32| {
        let c = f64::from(c);
        if c <= 0.04045 {
            c / 12.92
        } else {
            ((c + 0.055) / 1.055).powf(2.4)
        }
    };
    let mut sum = [0.0; 3];
    for p in img.pixels() {
        for k in 0..3 {
            sum[k] += lin(p[k]);
        }
    }
    let n = f64::from(img.width()) * f64::from(img.height());
    if n == 0.0 {
        bail!("texture {} has no pixels", path.display());
    }
    Ok(sum.map(|s| s / n))
}

/// Subsurface radii for a mean albedo: the default radii scaled per channel by the albedo
/// relative to the default skin's (so a redder albedo scatters red further), each factor
/// kept in [0.25, 4].
fn sss_radius(mean: [f64; 3]) -> [f64; 3] {
    const DEFAULT: [f64; 3] = [0.80, 0.57, 0.47];
    std::array::from_fn(|k| SKIN_SSS_RADIUS_M[k] * (mean[k] / DEFAULT[k]).clamp(0.25, 4.0))
}

fn iris_colour(id: &str) -> [f64; 3] {
    let id = id.to_ascii_lowercase();
    let table = [
        ("blue", [0.18, 0.32, 0.52]),
        ("green", [0.18, 0.32, 0.14]),
        ("hazel", [0.33, 0.22, 0.08]),
        ("grey", [0.38, 0.40, 0.43]),
        ("gray", [0.38, 0.40, 0.43]),
        ("amber", [0.45, 0.28, 0.06]),
    ];
    table
        .iter()
        .find(|(k, _)| id.contains(k))
        .map_or([0.22, 0.10, 0.04], |(_, c)| *c)
}

/// The job's materials: one per (shader, class) pair of the model, parameters from the
/// spec's assets where it names them, else the defaults documented here. `lash_strands`:
/// an eyelash groom is rendered, so the model's eyelash cards are hidden.
fn materials(
    pairs: &[(Shader, u8)],
    spec: &SceneSpec,
    base: &Path,
    lash_strands: bool,
) -> Result<Vec<Value>> {
    let t = &spec.assets.texture;
    let diffuse = texture_file(base, &t.id, "diffuse", &t.diffuse)?;
    let coarse = texture_file(base, &t.id, "displacement_coarse", &t.displacement_coarse)?;
    let fine = texture_file(base, &t.id, "displacement_fine", &t.displacement_fine)?;
    let rough = texture_file(base, &t.id, "roughness", &t.roughness)?;
    // Skin: the default albedo, or the texture's mean (linear RGB), which also tints the
    // subsurface radii (red light travels furthest in skin; a darker or redder albedo
    // shifts the mean free paths with it).
    let mut skin_colour = [0.80, 0.57, 0.47];
    let mut skin_radius = SKIN_SSS_RADIUS_M;
    if let Some(p) = &diffuse {
        let mean = mean_linear_colour(p)?;
        skin_colour = mean;
        skin_radius = sss_radius(mean);
    }
    let path_json = |p: &Option<PathBuf>| {
        p.as_ref()
            .map_or(Value::Null, |p| json!(p.display().to_string()))
    };
    let (diffuse, coarse, fine, rough) = (
        path_json(&diffuse),
        path_json(&coarse),
        path_json(&fine),
        path_json(&rough),
    );
    let iris = iris_colour(&spec.assets.eye_colour.id);
    Ok(pairs
        .iter()
        .map(|&(shader, class)| {
            let class_name = labels::CLASSES[class as usize].1;
            let mut m = match shader {
                Shader::Skin => json!({"base_color": skin_colour, "roughness": 0.45,
                    "subsurface_weight": 1.0, "subsurface_radius_m": skin_radius,
                    "subsurface_scale": 1.0, "diffuse_texture": diffuse, "roughness_texture": rough,
                    "displacement_coarse": coarse, "displacement_fine": fine,
                    "displacement_coarse_m": DISPLACEMENT_COARSE_M,
                    "displacement_fine_m": DISPLACEMENT_FINE_M}),
                Shader::Mouth => json!({"base_color": [0.45, 0.12, 0.12], "roughness": 0.3,
                    "subsurface_weight": 0.5, "subsurface_radius_m": [0.003, 0.001, 0.001],
                    "subsurface_scale": 1.0}),
                Shader::Teeth => json!({"base_color": [0.85, 0.82, 0.72], "roughness": 0.3}),
                Shader::Sclera => json!({"base_color": [0.85, 0.82, 0.78], "roughness": 0.25}),
                Shader::Cornea => json!({"base_color": [1.0, 1.0, 1.0], "roughness": 0.0,
                    "transmission_weight": 1.0, "ior": 1.376, "probe_passes_through": true,
                    "shadow_transparent": true}),
                Shader::Iris => json!({"base_color": iris, "roughness": 0.5}),
                Shader::Pupil => json!({"base_color": [0.01, 0.01, 0.01], "roughness": 0.5}),
                // ICT's eyelashes are solid cards (meant for an alpha texture): drawn dark they
                // read as a thick band along the lids, so they are hidden when an eyelash groom
                // replaces them. Otherwise alpha 0.6 (above Cycles' 0.5 pass threshold, so the
                // cards keep their class in the index pass).
                Shader::Eyelashes => json!({"base_color": [0.04, 0.03, 0.02], "roughness": 0.6,
                    "alpha": 0.6, "hidden": lash_strands}),
            };
            m["name"] = json!(format!("{shader:?}.{class_name}").to_lowercase());
            m["class_id"] = json!(class);
            m
        })
        .collect())
}

/// Eyelashes are darker than scalp hair: their melanin is moved this fraction of the way
/// from the spec's hair melanin to 1 (0.11 blond → 0.82, 0.5 → 0.9).
pub const LASH_MELANIN_DARKENING: f64 = 0.8;

/// Segmentation class of a groom region.
fn groom_class(region: GroomRegion) -> u8 {
    match region {
        GroomRegion::Scalp => labels::HAIR,
        GroomRegion::Beard => labels::BEARD,
        GroomRegion::Eyebrows => labels::BROWS,
        GroomRegion::Eyelashes => labels::EYELASHES,
    }
}

/// Whether strand `s` of a groom is an unpigmented (grey) fibre: a fixed hash of (scene
/// index, region, strand) below the grey fraction, so a spec always greys the same strands.
fn strand_is_grey(index: u64, region: usize, s: usize, grey_fraction: f64) -> bool {
    let mut z = index
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add((region as u64) << 40)
        .wrapping_add(s as u64);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    ((z >> 11) as f64 / (1u64 << 53) as f64) < grey_fraction
}

/// Places the spec's grooms (those with a file; `builtin:` ones are the model's own
/// geometry or nothing) on the posed mesh and writes each as a strands file for render.py:
/// little-endian f32, `N·P·3` point coordinates (model axes, cm, strand by strand) then
/// `N` grey flags (1 = unpigmented fibre). Returns the job's `hair` entries and the
/// annotation's list of rendered grooms.
#[allow(clippy::too_many_arguments)]
fn hair_jobs(
    spec: &SceneSpec,
    base: &Path,
    dir: &Path,
    md: &ModelData,
    positions: &[[f64; 3]],
    grooms: &mut HashMap<PathBuf, Arc<Groom>>,
) -> Result<(Vec<Value>, Vec<Value>)> {
    let a = &spec.assets;
    let colour = a.hair_colour;
    let slots: [(&str, Option<&GroomChoice>); 4] = [
        ("scalp", a.scalp.as_ref()),
        ("eyebrows", Some(&a.eyebrows)),
        ("beard", a.beard.as_ref()),
        ("eyelashes", Some(&a.eyelashes)),
    ];
    let (mut jobs, mut rendered) = (Vec::new(), Vec::new());
    for (k, (slot, choice)) in slots.into_iter().enumerate() {
        let Some(choice) = choice else { continue };
        if builtin(&choice.path) {
            continue;
        }
        let path = resolve(base, &choice.path);
        let groom = match grooms.get(&path) {
            Some(g) => g.clone(),
            None => {
                if !path.is_file() {
                    bail!(
                        "assets.{slot}: groom '{}' not found: {}",
                        choice.id,
                        path.display()
                    );
                }
                let g = Groom::read(&path)
                    .with_context(|| format!("assets.{slot}: groom '{}'", choice.id))?;
                g.check_topology(&md.model.topology, md.model.n_vertices(), &path)
                    .with_context(|| format!("assets.{slot}: groom '{}'", choice.id))?;
                let g = Arc::new(g);
                grooms.insert(path.clone(), g.clone());
                g
            }
        };
        let mirror = choice.mirrored.then_some(md.mirror.as_slice());
        let points = groom.place(positions, &md.model.topology, mirror);
        let n = groom.n_strands();
        let mut bytes = Vec::with_capacity((points.len() * 3 + n) * 4);
        for p in &points {
            for c in p {
                bytes.extend_from_slice(&(*c as f32).to_le_bytes());
            }
        }
        let mut n_grey = 0usize;
        for s in 0..n {
            let grey = strand_is_grey(spec.index, k, s, colour.grey_fraction);
            n_grey += usize::from(grey);
            bytes.extend_from_slice(&f32::from(u8::from(grey)).to_le_bytes());
        }
        let file = dir.join(format!(".hair-{slot}.tmp.f32"));
        crate::write_atomic(&file, &bytes)?;
        let class = groom_class(groom.region);
        let melanin = if groom.region == GroomRegion::Eyelashes {
            colour.melanin + LASH_MELANIN_DARKENING * (1.0 - colour.melanin)
        } else {
            colour.melanin
        };
        jobs.push(json!({
            "region": slot,
            "id": choice.id,
            "class_id": class,
            "strands": std::path::absolute(&file)?.display().to_string(),
            "n_strands": n,
            "points_per_strand": groom.points_per_strand,
            "root_radius_m": groom.root_radius_cm / 100.0,
            "tip_radius_m": groom.tip_radius_cm / 100.0,
            "material": {
                "melanin": melanin,
                "melanin_redness": colour.melanin_redness,
                "roughness": 0.3,
                "radial_roughness": 0.3,
                "coat": 0.0,
                "ior": 1.55,
                "random_color": 0.1,
                "random_roughness": 0.1,
            },
        }));
        rendered.push(json!({
            "region": slot,
            "id": choice.id,
            "path": path.display().to_string(),
            "mirrored": choice.mirrored,
            "n_strands": n,
            "n_grey_strands": n_grey,
            "segmentation_class": class,
            "mean_length_cm": groom.mean_strand_length_cm(),
            "melanin": melanin,
            "melanin_redness": colour.melanin_redness,
        }));
    }
    Ok((jobs, rendered))
}

/// One scene ready for Blender.
struct Prepared {
    name: String,
    spec_path: PathBuf,
    dir: PathBuf,
    job_path: PathBuf,
    camera: PinholeCamera,
    landmarks: Vec<Landmark>,
    /// Per landmark, the posed axis of a pupil ([`PointDef::pupil_axis`]).
    pupil_axes: Vec<Option<[f64; 3]>>,
    spec_json: Value,
    job: Value,
    hair: Vec<Value>,
    /// [`lighting_sh2`] of the scene.
    lighting: Value,
    /// [`appearance`] of the scene.
    appearance: Value,
}

/// The materials' colours as a network can regress them: the skin's albedo (its texture's
/// mean, linear RGB, or the default skin's) and the iris's, from the job's materials.
fn appearance(materials: &[Value]) -> Value {
    let colour = |prefix: &str| {
        materials
            .iter()
            .find(|m| m["name"].as_str().is_some_and(|n| n.starts_with(prefix)))
            .map_or(Value::Null, |m| m["base_color"].clone())
    };
    json!({"skin_albedo": colour("skin."), "iris_albedo": colour("iris.")})
}

/// The scene's panorama: its `hdri_path`, or, where that path does not exist on this
/// machine (specs sampled elsewhere), `dir/ID.hdr`, with `true` for such a stand-in. A
/// path that exists but is not a file is an error, not a reason to light with another sky.
fn hdri_path(spec: &SceneSpec, base: &Path, dir: &Path) -> Result<(PathBuf, bool)> {
    let given = resolve(base, &spec.illumination.hdri_path);
    if given.is_file() {
        return Ok((given, false));
    }
    if given.exists() {
        bail!(
            "illumination.hdri_path: {} is not a file (a panorama .hdr or .exr was expected)",
            given.display()
        );
    }
    let by_id = dir.join(format!("{}.hdr", spec.illumination.hdri_id));
    if by_id.is_file() {
        return Ok((by_id, true));
    }
    bail!(
        "HDRI '{}' not found: {} (nor {})",
        spec.illumination.hdri_id,
        given.display(),
        by_id.display()
    )
}

/// The samples per pixel and denoising a scene renders with: the spec's, under the flags.
fn samples_and_denoise(args: &Args, spec: &SceneSpec) -> (u32, bool) {
    let samples = args.samples.unwrap_or(spec.render.samples);
    if args.preview {
        (samples.min(16), false)
    } else {
        (samples, spec.render.denoise)
    }
}

/// Whether the scene folder `dir` holds a finished render of this spec with these flags:
/// its annotation (written last) records the same spec, resolution, samples, denoising and
/// subdivision levels. A spec sampled again, or other flags, make the scene render again.
fn rendered_already(args: &Args, spec_path: &Path, dir: &Path) -> bool {
    let Ok(annotation) = crate::read_json::<Value>(&dir.join("annotation.json")) else {
        return false;
    };
    let Ok(spec_json) = crate::read_json::<Value>(spec_path) else {
        return false;
    };
    let Ok(spec) = serde_json::from_value::<SceneSpec>(spec_json.clone()) else {
        return false;
    };
    let (samples, denoise) = samples_and_denoise(args, &spec);
    annotation["scene_parameters"] == spec_json
        && render_resolution(args, &spec).is_ok_and(|r| annotation["resolution"] == json!(r))
        && annotation["subdivision_levels"] == json!(args.subdivision_levels)
        && annotation["render"]["samples"] == json!(samples)
        && annotation["render"]["denoise"] == json!(denoise)
}

/// The image size a scene renders at: the spec's, or `--resolution` wide at the spec's
/// aspect ratio, then scaled to 64 pixels for `--preview`. Errors where `--resolution`
/// makes the height pass Blender's limit (which bpy would clamp silently, distorting the
/// image against the intrinsics in the annotation).
fn render_resolution(args: &Args, spec: &SceneSpec) -> Result<[u32; 2]> {
    let [w, h] = spec.render.resolution;
    let [w, h] = match args.resolution {
        Some(r) => {
            let height = (f64::from(r) * f64::from(h) / f64::from(w)).round();
            if height > f64::from(MAX_RESOLUTION) {
                bail!(
                    "--resolution {r}: at the spec's {w} × {h} pixels the height would be \
                     {height}, past Blender's {MAX_RESOLUTION}; give at most {}",
                    (f64::from(MAX_RESOLUTION) * f64::from(w) / f64::from(h)).floor()
                );
            }
            [r, (height as u32).max(MIN_RESOLUTION)]
        }
        None => [w, h],
    };
    Ok(if args.preview && w.max(h) > 64 {
        let s = 64.0 / f64::from(w.max(h));
        [
            ((f64::from(w) * s).round() as u32).max(MIN_RESOLUTION),
            ((f64::from(h) * s).round() as u32).max(MIN_RESOLUTION),
        ]
    } else {
        [w, h]
    })
}

/// What one batch loads once and every scene shares: the models, grooms and panoramas by
/// path, and Blender's answer, per Cycles device, to whether this machine has one.
struct Shared {
    models: HashMap<PathBuf, ModelData>,
    grooms: HashMap<PathBuf, Arc<Groom>>,
    /// The lighting of each HDR panorama by path: its integrals at full resolution, all
    /// its coefficients need at any turn and frame.
    panoramas: HashMap<PathBuf, SkyMoments>,
    devices: Devices,
    /// The specs' `hdri_path`s that were not on this machine and were lit by `--hdri-dir`
    /// instead (each noted once).
    stand_ins: HashSet<String>,
}

/// The vertex of `a` farthest from its counterpart in `b`, and that distance (NaN where
/// a coordinate is not finite).
fn max_distance(a: &[[f64; 3]], b: &[[f64; 3]]) -> (usize, f64) {
    a.iter()
        .zip(b)
        .map(|(p, q)| {
            ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
        })
        .enumerate()
        .fold(
            (0, 0.0),
            |(vi, d), (v, e)| if e > d || e.is_nan() { (v, e) } else { (vi, d) },
        )
}

/// The scene's lighting as order-2 spherical-harmonic coefficients (the HDRI turned and
/// scaled as Blender lights the scene), in the model frame and in the camera's (OpenCV:
/// x right, y down, z forward), for the annotation.
fn lighting_sh2(
    panoramas: &mut HashMap<PathBuf, SkyMoments>,
    hdri: &Path,
    spec: &SceneSpec,
) -> Result<Value> {
    let pano = match panoramas.get(hdri) {
        Some(p) => *p,
        None => {
            let p = read_panorama(hdri)?.moments();
            panoramas.insert(hdri.to_path_buf(), p);
            p
        }
    };
    let (rot, gain) = (spec.illumination.rotation_rad, spec.illumination.intensity);
    let identity = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let (model, camera) = (
        pano.project_sh2(rot, gain, identity),
        pano.project_sh2(rot, gain, spec.camera.world_to_camera_rotation),
    );
    panorama::check_finite_lighting(
        hdri,
        pano.largest_radiance(),
        gain,
        "illumination.intensity",
        model.iter().chain(&camera).flatten().copied(),
    )?;
    Ok(json!({"model": model, "camera": camera}))
}

/// Whether this machine has the GPUs scenes ask for, asked of Blender once per device
/// (a scene sent to a GPU that is not there would fail only after Blender started).
struct Devices {
    python: PathBuf,
    script: PathBuf,
    /// Per device (`cuda`, `optix`): `None` where found, else why not.
    answers: HashMap<String, Option<String>>,
}

impl Devices {
    /// `Ok` for `cpu` and a GPU device Blender finds; otherwise an error that starts with
    /// `origin` (what asked for the device).
    fn check(&mut self, device: &str, origin: &str) -> Result<()> {
        if device == "cpu" {
            return Ok(());
        }
        if !self.answers.contains_key(device) {
            let kind = device.to_uppercase();
            let (found, why) = worker::cycles_devices(&self.python, &self.script, &kind)?;
            let answer = found.is_empty().then(|| {
                format!(
                    "Blender's Cycles finds no {kind} device on this machine{}; render with --device cpu, or where there is one",
                    why.map_or(String::new(), |w| format!(" ({w})"))
                )
            });
            self.answers.insert(device.to_string(), answer);
        }
        match &self.answers[device] {
            None => Ok(()),
            Some(why) => bail!("{origin}: {why}"),
        }
    }
}

/// The Cycles device a scene renders on: `--device`, else the spec's (`gpu` is CUDA).
fn scene_device(args: &Args, spec: &SceneSpec) -> &'static str {
    args.device.map_or(
        match spec.render.device {
            RenderDevice::Cpu => "cpu",
            RenderDevice::Gpu => "cuda",
        },
        Device::name,
    )
}

fn prepare(
    args: &Args,
    spec_path: &Path,
    dir: &Path,
    shared: &mut Shared,
    work: &Path,
    hdri_dir: &Path,
) -> Result<Prepared> {
    // Parsed from the file (so that errors give its line) and checked, then kept verbatim.
    let spec = SceneSpec::from_json_file(spec_path).context("not a valid scene spec")?;
    let spec_json: Value = crate::read_json(spec_path)?;
    let device = scene_device(args, &spec);
    shared.devices.check(
        device,
        &format!("{}: render.device \"gpu\"", spec_path.display()),
    )?;
    let (models, grooms) = (&mut shared.models, &mut shared.grooms);
    let base = spec_path.parent().unwrap_or(Path::new("."));
    let model_path = match &args.model {
        Some(m) => m.clone(),
        None => resolve(base, &spec.model.path),
    };
    if !models.contains_key(&model_path) {
        let data = load_model(&model_path, args.subdivision_levels, work, models.len())?;
        models.insert(model_path.clone(), data);
    }
    let md = &models[&model_path];
    // The spec's identity, expression and pose, posed here: the labels follow the spec
    // whether or not `facegen sample` wrote its mesh.
    let posed = pose_scene(&md.model, &md.evaluator, &spec).with_context(|| {
        format!(
            "the scene's parameters do not fit the model {}",
            model_path.display()
        )
    })?;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let named_mesh = resolve(base, &spec.mesh);
    let mesh_path = if named_mesh.exists() {
        // The mesh errors name the file themselves.
        let mesh = facefit_mesh::read_mesh(&named_mesh).context("the scene's posed mesh")?;
        facefit_mesh::check_topology(&mesh, &md.model.topology, &named_mesh).with_context(
            || {
                format!(
                    "the scene's posed mesh does not match the model {}",
                    model_path.display()
                )
            },
        )?;
        mesh.check_finite()
            .with_context(|| format!("mesh {}", named_mesh.display()))?;
        let (v, d) = max_distance(&mesh.positions, &posed);
        if d.is_nan() || d > MESH_TOLERANCE_CM {
            bail!(
                "{}: the mesh is not the spec's identity, expression and pose (vertex {v} lies \
                 {d:.3e} cm from where the spec puts it; at most {MESH_TOLERANCE_CM:e} cm is \
                 allowed): sample the scene again, or delete the mesh to pose it from the spec",
                named_mesh.display()
            );
        }
        named_mesh
    } else {
        let path = dir.join(POSED_MESH_TMP);
        let mesh = facefit_mesh::Mesh {
            positions: posed.clone(),
            topology: md.model.topology.clone(),
        };
        facefit_mesh::write_mesh(&path, &mesh)?;
        path
    };
    let (hdri, stand_in) = hdri_path(&spec, base, hdri_dir)?;
    if stand_in && shared.stand_ins.insert(spec.illumination.hdri_path.clone()) {
        crate::say(&format!(
            "note: {}: illumination.hdri_path {} is not on this machine; lighting with {} (by its hdri_id)",
            spec_path.display(),
            spec.illumination.hdri_path,
            hdri.display()
        ));
    }
    let mut lighting = lighting_sh2(&mut shared.panoramas, &hdri, &spec)?;

    let resolution = render_resolution(args, &spec)?;
    let cam = &spec.camera;
    let f_px = cam.focal_length_mm / cam.sensor_width_mm * f64::from(resolution[0]);
    let (r, t) = (
        cam.world_to_camera_rotation,
        cam.world_to_camera_translation_cm,
    );
    let camera = PinholeCamera {
        intrinsics_px: [
            [f_px, 0.0, f64::from(resolution[0]) / 2.0],
            [0.0, f_px, f64::from(resolution[1]) / 2.0],
            [0.0, 0.0, 1.0],
        ],
        world_to_camera_cm: [
            [r[0][0], r[0][1], r[0][2], t[0]],
            [r[1][0], r[1][1], r[1][2], t[1]],
            [r[2][0], r[2][1], r[2][2], t[2]],
            [0.0, 0.0, 0.0, 1.0],
        ],
        resolution,
    };
    let positions = labels::evaluate(&md.points, &posed);
    let pupil_axes: Vec<Option<[f64; 3]>> = md
        .points
        .iter()
        .zip(&positions)
        .map(|(d, &p)| d.pupil_axis(p, &posed))
        .collect();
    let landmarks: Vec<Landmark> = md
        .points
        .iter()
        .zip(&positions)
        .map(|(d, &p)| {
            let (c, pixel) = camera.project(p);
            Landmark {
                name: d.name.clone(),
                vertices: d.vertices.clone(),
                position_cm: p,
                pixel,
                depth_cm: c[2],
                visible: false,
            }
        })
        .collect();

    let (samples, denoise) = samples_and_denoise(args, &spec);
    let abs = |p: &Path| -> Result<String> {
        Ok(std::path::absolute(p)
            .with_context(|| p.display().to_string())?
            .display()
            .to_string())
    };
    lighting["panorama"] = json!(match hdri.canonicalize() {
        Ok(p) => p.display().to_string(),
        Err(_) => abs(&hdri)?,
    });
    let (hair_job, hair) = hair_jobs(&spec, base, dir, md, &posed, grooms)?;
    let lash_strands = hair_job.iter().any(|h| h["region"] == "eyelashes");
    let job_materials = materials(&md.labels.materials, &spec, base, lash_strands)?;
    let appearance = appearance(&job_materials);
    let job = json!({
        "version": JOB_VERSION,
        "scene": spec_path.file_stem().map(|s| s.to_string_lossy().to_string()),
        "mesh": abs(&mesh_path)?,
        "topology": abs(&md.topology_file)?,
        "subdivision_levels": args.subdivision_levels,
        "materials": job_materials,
        "camera": {
            "focal_length_mm": cam.focal_length_mm,
            "sensor_width_mm": cam.sensor_width_mm,
            "resolution": resolution,
            "world_to_camera_rotation": r,
            "world_to_camera_translation_cm": t,
        },
        "world": {
            "hdri": abs(&hdri)?,
            "rotation_rad": spec.illumination.rotation_rad,
            "intensity": spec.illumination.intensity,
        },
        "render": {
            "samples": samples,
            "device": device,
            "denoise": denoise,
            "seed": (spec.index % (1 << 31)) as i64,
        },
        "outputs": {
            "image": abs(&dir.join(".image.tmp.png"))?,
            "passes": abs(&dir.join(".passes.tmp.exr"))?,
        },
        "probes": positions,
        "hair": hair_job,
    });
    let job_path = dir.join(".job.json");
    crate::write_json(&job_path, &job)?;
    Ok(Prepared {
        name: spec_path
            .file_stem()
            .map(|s| s.to_string_lossy().to_string())
            .unwrap_or_default(),
        spec_path: spec_path.to_path_buf(),
        dir: dir.to_path_buf(),
        job_path,
        camera,
        landmarks,
        pupil_axes,
        spec_json,
        job,
        hair,
        lighting,
        appearance,
    })
}

/// EXR channels by full name.
pub type Channels = HashMap<String, Vec<f32>>;

/// Named channels of an EXR file, `LAYER.CHANNEL` (`ViewLayer.Position.X`), `[w·h]` row-major
/// from the top row; with the data window size.
pub fn read_exr_channels(path: &Path) -> Result<(Channels, [usize; 2])> {
    use exr::prelude::*;
    let image = read()
        .no_deep_data()
        .largest_resolution_level()
        .all_channels()
        .all_layers()
        .all_attributes()
        .from_file(path)
        .with_context(|| format!("reading {}", path.display()))?;
    let mut out = HashMap::new();
    let mut size = [0, 0];
    for layer in &image.layer_data {
        size = [layer.size.0, layer.size.1];
        let prefix = layer.attributes.layer_name.as_ref().map(|t| t.to_string());
        for ch in &layer.channel_data.list {
            let name = match &prefix {
                Some(p) => format!("{p}.{}", ch.name),
                None => ch.name.to_string(),
            };
            out.insert(name, ch.sample_data.values_as_f32().collect());
        }
    }
    Ok((out, size))
}

/// The channel whose name ends with `suffix`.
pub fn channel<'a>(channels: &'a HashMap<String, Vec<f32>>, suffix: &str) -> Option<&'a [f32]> {
    channels
        .iter()
        .find(|(k, _)| k.ends_with(suffix))
        .map(|(_, v)| v.as_slice())
}

fn finish(p: &Prepared, result: &Value) -> Result<Value> {
    if result["ok"].as_bool() != Some(true) {
        bail!("{}", result["error"].as_str().unwrap_or("render failed"));
    }
    let [w, h] = p.camera.resolution;
    if result["resolution"] != json!([w, h]) {
        bail!(
            "Blender rendered {} but the labels are for {w}x{h}",
            result["resolution"]
        );
    }
    let passes_tmp = p.dir.join(".passes.tmp.exr");
    let (channels, size) = read_exr_channels(&passes_tmp)?;
    if size != [w as usize, h as usize] {
        bail!(
            "{}: {size:?} pixels, expected {w}x{h}",
            passes_tmp.display()
        );
    }
    let index = channel(&channels, "Material Index.X")
        .or_else(|| channel(&channels, "IndexMA.X"))
        .context("passes.exr has no material index pass")?;
    let seg: Vec<u8> = index
        .iter()
        .map(|&v| v.round().clamp(0.0, 255.0) as u8)
        .collect();
    let seg_img = image::GrayImage::from_raw(w, h, seg).context("segmentation size")?;
    let mut png = Vec::new();
    seg_img
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .context("encoding segmentation.png")?;
    crate::write_atomic(&p.dir.join("segmentation.png"), &png)?;

    let probes = result["probes"]
        .as_array()
        .context("result has no probes")?;
    let normals = result["probe_normals"]
        .as_array()
        .context("result has no probe normals")?;
    let m = &p.camera.world_to_camera_cm;
    // Camera centre c = −Rᵀt.
    let centre = [0, 1, 2].map(|k| -(m[0][k] * m[0][3] + m[1][k] * m[1][3] + m[2][k] * m[2][3]));
    let vec3 = |v: &Value| -> Option<[f64; 3]> {
        let a = v.as_array().filter(|a| a.len() == 3)?;
        let mut out = [0.0; 3];
        for (o, x) in out.iter_mut().zip(a) {
            *o = x.as_f64()?;
        }
        Some(out)
    };
    let mut landmarks = p.landmarks.clone();
    for (((lm, hit), normal), axis) in landmarks
        .iter_mut()
        .zip(probes)
        .zip(normals)
        .zip(&p.pupil_axes)
    {
        let inside = lm.depth_cm > 0.0
            && (0.0..f64::from(w)).contains(&lm.pixel[0])
            && (0.0..f64::from(h)).contains(&lm.pixel[1]);
        lm.visible =
            inside && label_visible(lm.position_cm, centre, vec3(hit), vec3(normal), *axis);
    }
    for (tmp, name) in [
        (".image.tmp.png", "image.png"),
        (".passes.tmp.exr", "passes.exr"),
    ] {
        std::fs::rename(p.dir.join(tmp), p.dir.join(name))
            .with_context(|| format!("renaming {} into place", p.dir.join(tmp).display()))?;
    }
    let classes: serde_json::Map<String, Value> = labels::CLASSES
        .iter()
        .map(|(id, n)| ((*n).to_string(), json!(id)))
        .collect();
    let annotation = json!({
        "version": ANNOTATION_VERSION,
        "scene": p.name,
        "spec": p.spec_path.display().to_string(),
        "image": "image.png",
        "segmentation": "segmentation.png",
        "segmentation_classes": classes,
        "depth": {"path": "passes.exr", "channel": "ViewLayer.Depth.Z",
                  "unit": "m, along the camera axis"},
        "normal": {"path": "passes.exr", "channels": ["ViewLayer.Normal.X", "ViewLayer.Normal.Y", "ViewLayer.Normal.Z"],
                   "frame": "world, Blender axes (x, -z_model, y_model)"},
        "position": {"path": "passes.exr", "channels": ["ViewLayer.Position.X", "ViewLayer.Position.Y", "ViewLayer.Position.Z"],
                     "frame": "world, Blender axes, m: model_cm = (x, z, -y) * 100"},
        "resolution": [w, h],
        "pixel_convention": "x right, y down, origin at the top-left corner of pixel (0, 0); pixel centres at +0.5",
        "camera": {
            "intrinsics_px": p.camera.intrinsics_px,
            "world_to_camera_cm": p.camera.world_to_camera_cm,
            "focal_length_mm": p.job["camera"]["focal_length_mm"],
            "sensor_width_mm": p.job["camera"]["sensor_width_mm"],
        },
        "subdivision_levels": p.job["subdivision_levels"],
        "visibility_tolerance_cm": VISIBILITY_TOLERANCE_CM,
        "visibility_min_cosine": VISIBILITY_MIN_COSINE,
        "pupil_occlusion_margin_cm": PUPIL_OCCLUSION_MARGIN_CM,
        "landmarks": landmarks,
        "render": p.job["render"],
        "hair": p.hair,
        "illumination_sh2": p.lighting,
        "appearance": p.appearance,
        "scene_parameters": p.spec_json,
    });
    crate::write_json(&p.dir.join("annotation.json"), &annotation)?;
    let _ = std::fs::remove_file(&p.job_path);
    let _ = std::fs::remove_file(p.dir.join(POSED_MESH_TMP));
    remove_strand_files(&p.job);
    Ok(result["timings"].clone())
}

/// Whether a label inside the image is seen (see the annotation schema): `point` is its
/// position, `camera` the camera centre, `hit` and `hit_normal` the first opaque surface
/// on the ray from the camera through the point (render.py's probe; `None` where the ray
/// meets nothing), `pupil_axis` a pupil's posed axis (`None` for a surface point).
///
/// A surface point is seen where the hit lies within [`VISIBILITY_TOLERANCE_CM`] of it
/// and faces the camera (|cos| ≥ [`VISIBILITY_MIN_COSINE`] between its normal and the
/// ray). A pupil is an opening, on no surface: the ray through its centre meets the inside
/// of the eyeball behind it. So it is seen where the hit is not nearer the camera than the
/// pupil by more than [`PUPIL_OCCLUSION_MARGIN_CM`] (no eyelid, lash card or skin in front
/// of it; no hit at all is nothing in front) and the pupil faces the camera: the cosine
/// between its axis and the ray back to the camera is at least the same bound.
pub fn label_visible(
    point: [f64; 3],
    camera: [f64; 3],
    hit: Option<[f64; 3]>,
    hit_normal: Option<[f64; 3]>,
    pupil_axis: Option<[f64; 3]>,
) -> bool {
    let norm = |v: [f64; 3]| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let ray = [0, 1, 2].map(|k| point[k] - camera[k]);
    let len = norm(ray);
    if !len.is_normal() {
        return false;
    }
    let ray = ray.map(|v| v / len);
    match pupil_axis {
        Some(axis) => {
            let unoccluded = hit.is_none_or(|q| {
                let along = dot([0, 1, 2].map(|k| q[k] - camera[k]), ray);
                along >= len - PUPIL_OCCLUSION_MARGIN_CM
            });
            unoccluded && -dot(axis, ray) >= VISIBILITY_MIN_COSINE
        }
        None => {
            let (Some(q), Some(n)) = (hit, hit_normal) else {
                return false;
            };
            let near = norm([0, 1, 2].map(|k| q[k] - point[k])) <= VISIBILITY_TOLERANCE_CM;
            near && dot(n, ray).abs() >= VISIBILITY_MIN_COSINE
        }
    }
}

/// Removes the temporary strands files a job named.
fn remove_strand_files(job: &Value) {
    for h in job["hair"].as_array().into_iter().flatten() {
        if let Some(f) = h["strands"].as_str() {
            let _ = std::fs::remove_file(f);
        }
    }
}

fn now_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// Says on stderr that a scene failed: above the progress bar where one is drawn, and as a
/// plain line where none is (stderr a file, as in a job array's logs).
fn say_failed(bar: &ProgressBar, spec_path: &Path, msg: &str) {
    let line = format!("failed {}: {msg}", spec_path.display());
    if bar.is_hidden() {
        use std::io::Write;
        let _ = writeln!(std::io::stderr().lock(), "{line}");
    } else {
        bar.println(line);
    }
}

/// Renders every scene of the shard that is not done yet.
pub fn run(args: Args) -> Result<()> {
    // The scenes first: a folder without any is the caller's mistake, whatever is installed.
    let mut specs: Vec<PathBuf> = std::fs::read_dir(&args.scenes)
        .with_context(|| format!("reading {}", args.scenes.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "json"))
        .filter(|p| !facefit_fit::is_hidden(p))
        .collect();
    specs.sort();
    if specs.is_empty() {
        bail!(
            "{}: no scene specs (.json) in the folder; facegen sample writes them",
            args.scenes.display()
        );
    }
    if let Some(m) = &args.model {
        // Every scene would fail on it: said once, before any starts.
        facefit_model::file::load(m).context("--model")?;
    }
    let python = find_python(args.python.as_deref())?;
    let script = args
        .script
        .clone()
        .unwrap_or_else(|| repo_root().join("scripts/render.py"));
    if !script.is_file() {
        bail!("render script not found: {}", script.display());
    }
    let hdri_dir = args
        .hdri_dir
        .clone()
        .unwrap_or_else(|| repo_root().join("../shared/hdri"));
    // A `--device` GPU that is not there would fail every scene: said once, before any
    // starts. A spec's `gpu` is checked (once) at the first scene that names it, which fails.
    let mut devices = Devices {
        python: python.clone(),
        script: script.clone(),
        answers: HashMap::new(),
    };
    if let Some(d) = args.device {
        devices.check(d.name(), &format!("--device {}", d.name()))?;
    }
    let (shard, n_shards) = resolve_shard(args.shard.as_deref(), args.shard_count)?;
    let n_all = specs.len();
    let specs: Vec<PathBuf> = specs
        .into_iter()
        .enumerate()
        .filter(|(k, _)| k % n_shards == shard)
        .map(|(_, p)| p)
        .collect();
    if specs.is_empty() {
        // More shards than scenes (a job array larger than the batch): not an error, but
        // worth a line in the job's log.
        crate::say(&format!(
            "note: shard {shard}/{n_shards} holds none of the {n_all} scene(s) in {} (scene k \
             goes to shard k mod {n_shards})",
            args.scenes.display()
        ));
    }
    let work = args.out.join(".facegen");
    std::fs::create_dir_all(&work).with_context(|| format!("creating {}", work.display()))?;
    let log_path = args.out.join(format!(
        "render-log-{}-shard{shard}of{n_shards}.jsonl",
        now_s() as u64
    ));
    let mut log = std::fs::File::create(&log_path)
        .with_context(|| format!("creating {}", log_path.display()))?;
    let mut write_log = |v: Value| {
        use std::io::Write;
        let _ = writeln!(log, "{v}");
    };

    let mut n_stale = 0usize;
    let todo: Vec<(PathBuf, PathBuf)> = specs
        .iter()
        .filter_map(|s| {
            let name = s.file_stem()?.to_string_lossy().to_string();
            let dir = args.out.join(&name);
            if rendered_already(&args, s, &dir) {
                return None;
            }
            if dir.join("annotation.json").is_file() {
                n_stale += 1;
            }
            Some((s.clone(), dir))
        })
        .collect();
    let n_skipped = specs.len() - todo.len();
    if n_stale > 0 {
        crate::say(&format!(
            "note: {n_stale} scene(s) in {} were rendered from another spec or with other \
             flags; rendering them again",
            args.out.display()
        ));
    }
    write_log(
        json!({"event": "start", "time": now_s(), "scenes": specs.len(),
        "already_done": n_skipped, "stale": n_stale, "shard": [shard, n_shards],
        "workers": args.workers}),
    );

    let bar = ProgressBar::new(todo.len() as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{bar:30} {pos}/{len} scenes  {elapsed_precise} elapsed, ETA {eta}  {msg}",
        )
        .expect("valid template"),
    );
    let started = Instant::now();
    let mut failures = 0usize;
    let mut shared = Shared {
        models: HashMap::new(),
        grooms: HashMap::new(),
        panoramas: HashMap::new(),
        devices,
        stand_ins: HashSet::new(),
    };

    let (job_tx, job_rx) = mpsc::channel::<usize>();
    let job_rx = Arc::new(Mutex::new(job_rx));
    let (res_tx, res_rx) = mpsc::channel::<(usize, Result<Value>)>();
    let mut prepared: Vec<Option<Prepared>> = Vec::new();
    let mut in_flight = 0usize;
    for (spec_path, dir) in &todo {
        match prepare(&args, spec_path, dir, &mut shared, &work, &hdri_dir) {
            Ok(p) => {
                prepared.push(Some(p));
                job_tx.send(prepared.len() - 1).expect("receiver alive");
                in_flight += 1;
            }
            Err(e) => {
                failures += 1;
                let msg = crate::error_text(&e);
                say_failed(&bar, spec_path, &msg);
                write_log(
                    json!({"event": "failed", "time": now_s(), "scene": spec_path, "error": msg}),
                );
                bar.inc(1);
            }
        }
    }
    drop(job_tx);
    let jobs: Arc<Vec<PathBuf>> = Arc::new(
        prepared
            .iter()
            .map(|p| p.as_ref().map(|p| p.job_path.clone()).unwrap_or_default())
            .collect(),
    );
    let mut threads = Vec::new();
    for _ in 0..args.workers.max(1).min(in_flight.max(1)) {
        let (rx, tx, jobs) = (job_rx.clone(), res_tx.clone(), jobs.clone());
        let mut w = worker::Worker::new(&python, &script);
        threads.push(std::thread::spawn(move || {
            loop {
                let next = rx.lock().expect("job queue").recv();
                let Ok(k) = next else { break };
                let r = w.render(&jobs[k]);
                if tx.send((k, r)).is_err() {
                    break;
                }
            }
        }));
    }
    drop(res_tx);
    let mut n_done = 0usize;
    for (k, r) in res_rx {
        let p = prepared[k].take().expect("one result per job");
        match r.and_then(|v| finish(&p, &v)) {
            Ok(timings) => {
                n_done += 1;
                write_log(
                    json!({"event": "done", "time": now_s(), "scene": p.spec_path, "timings": timings}),
                );
            }
            Err(e) => {
                failures += 1;
                let msg = crate::error_text(&e);
                say_failed(&bar, &p.spec_path, &msg);
                write_log(
                    json!({"event": "failed", "time": now_s(), "scene": p.spec_path, "error": msg}),
                );
            }
        }
        let hours = started.elapsed().as_secs_f64() / 3600.0;
        bar.set_message(format!(
            "{:.0} images/hour",
            n_done as f64 / hours.max(1e-9)
        ));
        bar.inc(1);
    }
    for t in threads {
        let _ = t.join();
    }
    bar.finish_and_clear();
    write_log(
        json!({"event": "end", "time": now_s(), "rendered": n_done, "failed": failures,
        "already_done": n_skipped}),
    );
    crate::say(&format!(
        "rendered {n_done}, already done {n_skipped}, failed {failures} (log {})",
        log_path.display()
    ));
    if failures > 0 {
        bail!("{failures} scene(s) failed; see {}", log_path.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Camera at the origin looking along +z at a point 40 cm away.
    const CAMERA: [f64; 3] = [0.0, 0.0, 0.0];
    const POINT: [f64; 3] = [0.0, 0.0, 40.0];
    const TOWARDS_CAMERA: Option<[f64; 3]> = Some([0.0, 0.0, -1.0]);

    fn at(z: f64) -> Option<[f64; 3]> {
        Some([0.0, 0.0, z])
    }

    #[test]
    fn a_surface_point_is_seen_where_its_ray_first_meets_it_facing_the_camera() {
        let seen = |hit, normal| label_visible(POINT, CAMERA, hit, normal, None);
        assert!(seen(at(40.0), TOWARDS_CAMERA));
        assert!(seen(at(39.85), TOWARDS_CAMERA));
        // Hidden by a surface 3 mm in front; a hit 3 mm behind is another surface.
        assert!(!seen(at(39.7), TOWARDS_CAMERA));
        assert!(!seen(at(40.3), TOWARDS_CAMERA));
        assert!(!seen(None, None));
        // Grazing: 80° between normal and ray.
        let grazing = Some([80f64.to_radians().sin(), 0.0, -80f64.to_radians().cos()]);
        assert!(!seen(at(40.0), grazing));
    }

    /// Measured on ICT: the ray through an open eye's pupil meets the inside of the eyeball
    /// 2.6 cm behind the pupil; a closed lid's skin lies 2.4–4 mm in front of it.
    #[test]
    fn a_pupil_is_seen_where_nothing_lies_in_front_of_it() {
        let seen = |hit, axis| label_visible(POINT, CAMERA, hit, Some([0.0; 3]), axis);
        // The back of the eyeball, whatever its normal: seen.
        assert!(seen(at(42.6), TOWARDS_CAMERA));
        assert!(seen(None, TOWARDS_CAMERA));
        assert!(seen(at(39.97), TOWARDS_CAMERA));
        // A closed lid 2.4 mm in front; a lash card 1 mm in front.
        assert!(!seen(at(39.76), TOWARDS_CAMERA));
        assert!(!seen(at(39.9), TOWARDS_CAMERA));
        // The pupil turned 75° from the camera, or away from it.
        let turned = Some([75f64.to_radians().sin(), 0.0, -75f64.to_radians().cos()]);
        assert!(!seen(at(42.6), turned));
        assert!(!seen(at(42.6), Some([0.0, 0.0, 1.0])));
        assert!(seen(at(42.6), Some([0.6, 0.0, -0.8])));
    }
}
