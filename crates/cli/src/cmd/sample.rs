//! `facegen sample`: scene specs (JSON, one per image) and the posed control mesh each one
//! needs. Scene `i` depends only on `(seed, i)`, so any slice (`--start`, `--count`) can be
//! sampled on any machine and agrees.

use anyhow::{Context, Result, bail};
use facefit_model::forward::{Theta, to_points};
use facefit_model::skeleton::{EYE_L, JAW, JOINT_NAMES, NECK};
use facefit_model::{Evaluator, FaceModel};
use facefit_sampler::{
    Asset, AssetManifest, FaceTexture, HairLibrary, Libraries, ModelRef, SamplerConfig,
    SceneSampler, SceneSpec,
};
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// Refuses a prior (or `identity_sigma`) whose identities would not be faces of this
/// model: one that moves the template's vertices by more, RMS over the draws, than the
/// template's own size (its RMS distance from its centroid). A facefit model's learned
/// coefficients have unit variance, so a prior fitted to them moves the vertices by a
/// small part of that (on ICT the standard normal at the default σ = 0.8, 0.47 cm against
/// a 7.22 cm radius); a finite spread many times larger, or
/// coefficients of another model, would only give meshes that overflow or explode.
fn check_identity_spread(
    model: &facefit_model::FaceModel,
    prior: &facefit_sampler::IdentityPrior,
    sigma: f64,
    args: &Args,
) -> Result<()> {
    let phi = &model.identity_basis;
    if phi.ncols() == 0 {
        return Ok(());
    }
    let gram = phi.transpose() * phi;
    let rms_cm = (prior.expected_square_norm(gram.as_ref(), sigma)
        / model.n_vertices().max(1) as f64)
        .sqrt();
    let (_, size_cm) = facefit_mesh::centroid_and_rms_radius(&model.template);
    // Sums whose terms overflow to +∞ and −∞ give NaN: refused as well.
    if rms_cm.is_nan() || rms_cm > size_cm {
        bail!(
            "{}: drawn at sigma {}, its identities would move the template's vertices by {} \
             RMS, more than the template's own size ({:.2} cm RMS from its centroid): its \
             means, variances or sigma do not fit this model's identity coefficients (a \
             facefit model's learned coefficients have unit variance)",
            sampling_inputs(args).unwrap_or_else(|| "the default identity prior".into()),
            crate::number(sigma, Some(4)),
            if rms_cm.is_finite() {
                format!("{} cm", crate::fixed(rms_cm, 2))
            } else {
                "more than f64 holds".to_string()
            },
            size_cm
        );
    }
    Ok(())
}

/// `--prior P or --config C`, those of the two that were given: the inputs whose numbers
/// set the sampled distributions.
fn sampling_inputs(args: &Args) -> Option<String> {
    let inputs: Vec<String> = [("--prior", &args.prior), ("--config", &args.config)]
        .into_iter()
        .filter_map(|(flag, p)| p.as_ref().map(|p| format!("{flag} {}", p.display())))
        .collect();
    (!inputs.is_empty()).then(|| inputs.join(" or "))
}

/// Arguments of `facegen sample`.
#[derive(clap::Args, Debug)]
#[command(
    after_help = "Examples:\n  facegen sample --model base.npz --count 100 --seed 7 --out scenes/\n  facegen sample --model run/model.npz --prior prior.json --expressions lib.json \\\n      --assets assets/manifest.json --start 1000 --count 1000 --seed 7 --out scenes/\n\nWrites OUT/NNNNNN.json (data_schema/scene.schema.json) and OUT/meshes/NNNNNN.ply.\nWithout --assets, the built-in starter library is used: procedural skin, eye and mouth\nmaterials (`builtin:` assets), the starter grooms (short and medium hair, beard, eyebrows,\neyelashes; written to OUT/grooms/) and the 8 HDR panoramas of --hdri-dir.\nSampling again into OUT is safe: the same command rewrites nothing that differs, and an\nOUT holding other specs for these scenes (another seed, model or library) or other\ngrooms is refused unless --overwrite. A prior (or identity_sigma) whose identities would
move the template's vertices by more than its own size, and a scene whose sampled numbers
overflow (a prior's mean, variance or sigma, or a configured range, too large), are
refused before anything is written."
)]
pub struct Args {
    /// Model file (.npz).
    #[arg(long)]
    pub model: PathBuf,
    /// Identity prior (JSON from `facefit gmm`); default N(0, I) over the model's K.
    #[arg(long)]
    pub prior: Option<PathBuf>,
    /// Expression library (JSON); default: built from the model's expression names.
    #[arg(long)]
    pub expressions: Option<PathBuf>,
    /// Asset manifest (JSON); default: the built-in starter library.
    #[arg(long)]
    pub assets: Option<PathBuf>,
    /// Sampler configuration (JSON: every distribution); default: the documented defaults.
    /// Its `model`, `identity_dim` and `expression_names` come from --model: where the file
    /// sets the last two they must agree with it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// HDR panoramas for the starter library (NAME.hdr); default `<repo>`/../shared/hdri.
    #[arg(long)]
    pub hdri_dir: Option<PathBuf>,
    /// Number of scenes.
    #[arg(long, value_parser = clap::builder::RangedU64ValueParser::<u64>::new().range(1..))]
    pub count: u64,
    /// First scene index.
    #[arg(long, default_value_t = 0)]
    pub start: u64,
    /// Seed; scene i depends only on (seed, i).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Write the scene specs only (no posed meshes: `facegen render` poses each spec's
    /// parameters itself).
    #[arg(long)]
    pub no_meshes: bool,
    /// Starter library only: strand counts of the starter grooms relative to their
    /// defaults (40k short hair, 24k medium hair, 16k beard, 1.5k eyebrows, 480 eyelashes); strand radii
    /// grow by 1/√f so the coverage stays about the same.
    #[arg(long, default_value_t = 1.0)]
    pub hair_density: f64,
    /// Replace scene specs (and the starter grooms) in OUT that differ from what this
    /// command samples; without it such a folder is refused before anything is written.
    #[arg(long)]
    pub overwrite: bool,
}

/// Seed of the starter grooms: the library is the same for every sampling seed.
pub const STARTER_GROOM_SEED: u64 = 1;

/// Writes the starter grooms for `model` into `dir` (`ID.json`, data_schema/groom.md),
/// with strand counts scaled by `density`. A groom file already there with the same
/// content is kept; one that differs (another model or density: the scenes sampled into
/// the folder before use it) is refused unless `overwrite`.
pub fn write_starter_grooms(
    model: &FaceModel,
    dir: &Path,
    density: f64,
    overwrite: bool,
) -> Result<()> {
    use facefit_model::groom::starter::{StarterGroom, starter_groom};
    if !(density.is_finite() && density > 0.0 && density <= 10.0) {
        bail!("--hair-density {density}: expected 0 < f <= 10");
    }
    std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    StarterGroom::ALL
        .par_iter()
        .try_for_each(|&kind| -> Result<()> {
            let n = ((kind.default_strands() as f64 * density).round() as usize).max(1);
            let mut g = starter_groom(model, kind, n, STARTER_GROOM_SEED)
                .map_err(|e| anyhow::anyhow!("starter groom {}: {e}", kind.id()))?;
            g.root_radius_cm /= density.sqrt();
            g.tip_radius_cm /= density.sqrt();
            let path = dir.join(format!("{}.json", kind.id()));
            if path.exists() && !overwrite {
                let new = serde_json::to_vec(&g)?;
                if std::fs::read(&path).ok().as_deref() == Some(&new[..]) {
                    return Ok(());
                }
                bail!(
                    "{} holds another groom than this model and --hair-density {density} give; \
                     the scenes already sampled into this folder use it: sample into another \
                     folder, or pass --overwrite to replace it",
                    path.display()
                );
            }
            g.write(&path)?;
            Ok(())
        })
}

/// The built-in starter asset library: `builtin:` materials the render stage knows, the
/// starter grooms in `groom_dir` (a path as the scene specs will hold it, relative to their
/// folder; see [`write_starter_grooms`]; the eyelash groom follows the model's eyelash cards,
/// which the render then hides) and the
/// HDR panoramas in `hdri_dir`.
pub fn starter_manifest(hdri_dir: &Path, groom_dir: &str) -> AssetManifest {
    let builtin = |id: &str| Asset {
        id: id.into(),
        path: format!("builtin:{id}"),
    };
    let list = |ids: &[&str]| ids.iter().map(|i| builtin(i)).collect::<Vec<_>>();
    let grooms = |ids: &[&str]| {
        ids.iter()
            .map(|id| Asset {
                id: (*id).into(),
                path: format!("{groom_dir}/{id}.json"),
            })
            .collect::<Vec<_>>()
    };
    AssetManifest {
        version: 1,
        textures: ["skin_light", "skin_medium", "skin_dark"]
            .iter()
            .map(|id| FaceTexture {
                id: (*id).into(),
                diffuse: format!("builtin:{id}"),
                displacement_coarse: "builtin:flat".into(),
                displacement_fine: "builtin:flat".into(),
                roughness: String::new(),
            })
            .collect(),
        eye_colours: list(&["brown", "blue", "green", "hazel", "grey", "amber"]),
        mouth_textures: list(&["mouth"]),
        teeth_textures: list(&["teeth"]),
        tongue_textures: list(&["tongue"]),
        hair: HairLibrary {
            scalp: grooms(&["short_hair", "medium_hair"]),
            eyebrows: grooms(&["eyebrows"]),
            beard: grooms(&["beard"]),
            eyelashes: grooms(&["eyelashes"]),
        },
        hdris: AssetManifest::shared_hdris(hdri_dir),
    }
}

/// A sampler configuration for `model`: its K, expression names and joint limits.
pub fn config_for(
    model: &FaceModel,
    model_path: &Path,
    base: Option<&Path>,
) -> Result<SamplerConfig> {
    let mut c = match base {
        Some(p) => SamplerConfig::from_json_file(p)?,
        None => SamplerConfig::default(),
    };
    // Absolute, so that the specs render from any working directory.
    let model_path = std::fs::canonicalize(model_path)
        .with_context(|| format!("--model {}", model_path.display()))?;
    if let Some(p) = base {
        check_config_matches_model(&c, model, p, &model_path)?;
    }
    c.model = ModelRef {
        path: model_path.display().to_string(),
        hash: None,
        name: model_path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned()),
    };
    c.identity_dim = model.n_identity();
    c.expression_names = model.expression_names.clone();
    // Sample inside the model's own joint limits (the intersection with the configured ones).
    // A configured range that misses them, or is empty itself, leaves nothing to sample:
    // said with the field (`f64::clamp` would panic on it).
    let clamp = |d: &mut facefit_sampler::AngleDistribution, name: &str, joint: usize| {
        for (a, axis) in ["x", "y", "z"].iter().enumerate() {
            let [lo, hi] = model.skeleton.limits[joint][a];
            let (lower, upper) = (d.lower[a].max(lo), d.upper[a].min(hi));
            if lower > upper {
                let file = base.map_or("the default configuration".into(), |p| {
                    format!("--config {}", p.display())
                });
                let range = format!(
                    "[{}, {}] rad",
                    crate::number(d.lower[a], Some(4)),
                    crate::number(d.upper[a], Some(4))
                );
                if d.lower[a] > d.upper[a] {
                    bail!("{file}: pose.{name}: the {axis} range {range} is empty (lower > upper)");
                }
                bail!(
                    "{file}: pose.{name}: the {axis} range {range} leaves nothing inside the \
                     model's {} limits [{lo:.4}, {hi:.4}] rad; angles are drawn in the \
                     intersection",
                    JOINT_NAMES[joint]
                );
            }
            d.lower[a] = lower;
            d.upper[a] = upper;
            d.mean[a] = d.mean[a].clamp(lower, upper);
        }
        Ok(())
    };
    clamp(&mut c.pose.neck, "neck", NECK)?;
    clamp(&mut c.pose.gaze, "gaze", EYE_L)?;
    clamp(&mut c.pose.jaw, "jaw", JAW)?;
    Ok(c)
}

/// What a `--config` file says of the model must be true of `--model`, which fills these
/// fields: a K or expression list of another model is refused (the file's distributions
/// were written for that model), another model's path is replaced with a note.
fn check_config_matches_model(
    c: &SamplerConfig,
    model: &FaceModel,
    config: &Path,
    model_path: &Path,
) -> Result<()> {
    let fix = "leave the field out (sample fills it from --model) or give the model the \
               configuration was written for";
    if c.identity_dim != 0 && c.identity_dim != model.n_identity() {
        bail!(
            "--config {}: identity_dim is {}, but --model {} has K = {} identity modes; {fix}",
            config.display(),
            c.identity_dim,
            model_path.display(),
            model.n_identity()
        );
    }
    if !c.expression_names.is_empty() && c.expression_names != model.expression_names {
        let (i, found, want) = (0..)
            .map(|i| {
                (
                    i,
                    c.expression_names.get(i).map(String::as_str),
                    model.expression_names.get(i).map(String::as_str),
                )
            })
            .find(|(_, a, b)| a != b)
            .expect("the lists differ");
        let word = |n: Option<&str>| n.map_or_else(|| "nothing".to_string(), |n| format!("{n:?}"));
        bail!(
            "--config {}: expression_names ({} names) differ from --model {} ({} names) at \
             [{i}]: {} there, {} in the model; {fix}",
            config.display(),
            c.expression_names.len(),
            model_path.display(),
            model.expression_names.len(),
            word(found),
            word(want)
        );
    }
    if !c.model.path.is_empty() && !crate::same_file(Path::new(&c.model.path), model_path) {
        crate::say(&format!(
            "note: --config {} names the model {}; the scenes are sampled for --model {}",
            config.display(),
            c.model.path,
            model_path.display()
        ));
    }
    Ok(())
}

/// The posed control mesh of a scene.
pub fn pose_scene(
    model: &FaceModel,
    ev: &Evaluator<f64>,
    spec: &SceneSpec,
) -> Result<Vec<[f64; 3]>> {
    if spec.identity.len() > model.n_identity() {
        bail!(
            "identity has {} coefficients, the model has K = {}",
            spec.identity.len(),
            model.n_identity()
        );
    }
    let mut t = Theta::<f64>::zeros(model.n_identity(), model.n_expressions());
    t.identity[..spec.identity.len()].copy_from_slice(&spec.identity);
    for (name, &w) in &spec.expression_weights {
        let i = model
            .expression_index(name)
            .with_context(|| format!("expression_weights.{name}: not in the model"))?;
        t.expression[i] = w;
    }
    for (name, &angles) in &spec.pose.joints {
        let j = JOINT_NAMES
            .iter()
            .position(|n| n == name)
            .with_context(|| format!("pose.joints.{name}: unknown joint"))?;
        t.pose[j] = angles;
    }
    t.translation = spec.pose.translation_cm;
    Ok(to_points(&ev.pose(&t)))
}

/// Every check of `sample` that needs no output folder: the model, configuration, prior,
/// expression library and assets read and validated, the identity spread, and every scene
/// of `--start`/`--count` sampled once and checked as `facegen render` checks a spec.
/// `model` is `--model`'s, read by the caller. Nothing is written.
///
/// # Errors
/// The first input that is wrong, naming its file and field.
pub fn checked_sampler(args: &Args, model: &FaceModel) -> Result<SceneSampler> {
    let end = args.start.checked_add(args.count).with_context(|| {
        format!(
            "--start {} --count {}: the scene indices pass {}",
            args.start,
            args.count,
            u64::MAX
        )
    })?;
    let config = config_for(model, &args.model, args.config.as_deref())?;
    let hdri_dir = args
        .hdri_dir
        .clone()
        .unwrap_or_else(|| crate::repo_root().join("../shared/hdri"));
    // Absolute, as the model's path: a spec's paths must not depend on where it is rendered.
    let hdri_dir = std::fs::canonicalize(&hdri_dir)
        .or_else(|_| std::path::absolute(&hdri_dir))
        .with_context(|| format!("--hdri-dir {}", hdri_dir.display()))?;
    let mut libraries = match &args.assets {
        Some(a) => Libraries::load(
            &config,
            args.prior.as_deref(),
            args.expressions.as_deref(),
            a,
        )?,
        None => {
            let manifest = starter_manifest(&hdri_dir, "grooms");
            if let Some(missing) = manifest
                .hdris
                .iter()
                .find(|h| !Path::new(&h.path).is_file())
            {
                bail!(
                    "HDR panorama {} not found: pass --hdri-dir or --assets",
                    missing.path
                );
            }
            Libraries::with_manifest(
                &config,
                args.prior.as_deref(),
                args.expressions.as_deref(),
                manifest,
            )?
        }
    };
    // So that the sampler's errors in the configuration name its file.
    libraries.files.config = args.config.clone();
    libraries
        .prior
        .check_dim(model.n_identity())
        .map_err(|e| match &args.prior {
            Some(p) => e.in_file(p),
            None => e,
        })?;
    let sampler = SceneSampler::new(&config, &libraries)?;
    check_identity_spread(model, &libraries.prior, sampler.identity_sigma(), args)?;
    let bar = ProgressBar::new(args.count).with_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} scenes, {per_sec}, ETA {eta}")
            .expect("valid template"),
    );
    bar.set_message("checking");
    // Scene `i` is a function of (seed, i) alone, so each pass samples it afresh: memory
    // stays flat however many scenes are asked for, and nothing is written before every
    // scene has been checked.
    let scenes = || (args.start..end).into_par_iter();
    // A spec the renderer would refuse (a number that overflowed: a prior's mean, variance
    // or sigma, or a configured distribution, too large) is refused before anything is
    // written, naming the scene and the field.
    if let Some((i, e)) = scenes().find_map_first(|i| {
        bar.inc(1);
        sampler
            .sample(args.seed, i)
            .validate()
            .err()
            .map(|e| (i, e))
    }) {
        bar.finish_and_clear();
        bail!(
            "scene {i}: {e}: a sampled value overflowed; a mean, variance, sigma or range in {} \
             is too large",
            sampling_inputs(args).unwrap_or_else(|| "the defaults".into())
        );
    }
    bar.finish_and_clear();
    Ok(sampler)
}

/// Samples and writes the scenes.
pub fn run(args: Args) -> Result<()> {
    let t0 = std::time::Instant::now();
    let model = facefit_model::file::load(&args.model)?;
    let sampler = checked_sampler(&args, &model)?;
    let end = args.start + args.count;
    let scenes = || (args.start..end).into_par_iter();
    let bar = ProgressBar::new(args.count).with_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} scenes, {per_sec}, ETA {eta}")
            .expect("valid template"),
    );
    if !args.overwrite && args.out.is_dir() {
        refuse_other_specs(&args.out, &sampler, args.seed, args.start..end)
            .inspect_err(|_| bar.finish_and_clear())?;
    }
    if args.assets.is_none() {
        write_starter_grooms(
            &model,
            &args.out.join("grooms"),
            args.hair_density,
            args.overwrite,
        )?;
    }
    // The folder itself too: with --assets and --no-meshes nothing else makes it.
    let dirs = if args.no_meshes {
        args.out.clone()
    } else {
        args.out.join("meshes")
    };
    std::fs::create_dir_all(&dirs).with_context(|| format!("{}: cannot create", dirs.display()))?;
    let ev = Evaluator::<f64>::new(&model);
    bar.reset();
    bar.set_message("sampling");
    scenes().try_for_each(|i| -> Result<()> {
        let spec = &sampler.sample(args.seed, i);
        if !args.no_meshes {
            let path = args.out.join(&spec.mesh);
            let mesh = facefit_mesh::Mesh {
                positions: pose_scene(&model, &ev, spec)
                    .with_context(|| format!("scene {i}: cannot pose its parameters"))?,
                topology: model.topology.clone(),
            };
            facefit_mesh::write_mesh(&path, &mesh).with_context(|| {
                format!("scene {i}: {}: cannot write its posed mesh", path.display())
            })?;
        }
        crate::write_json_unsynced(&args.out.join(spec_file_name(i)), spec)?;
        bar.inc(1);
        Ok(())
    })?;
    bar.finish_and_clear();
    crate::say(&format!(
        "sampled scenes {}..{} (seed {}) into {} in {:.1} s",
        args.start,
        end,
        args.seed,
        args.out.display(),
        t0.elapsed().as_secs_f64()
    ));
    Ok(())
}

/// The file name of scene `index`'s spec.
fn spec_file_name(index: u64) -> String {
    format!("{index:06}.json")
}

/// Refuses, before anything is written, an `out` folder holding a spec for one of the
/// scenes `indices` that differs from what `sampler` draws for it (sampled with another
/// seed, model or library): replacing it would leave renders and specs of two batches side
/// by side. Specs that are the same (the same command run again) are fine.
fn refuse_other_specs(
    out: &Path,
    sampler: &SceneSampler,
    seed: u64,
    indices: std::ops::Range<u64>,
) -> Result<()> {
    let clash = indices.clone().into_par_iter().find_first(|&i| {
        let path = out.join(spec_file_name(i));
        path.exists()
            && SceneSpec::from_json_file(&path).ok().as_ref() != Some(&sampler.sample(seed, i))
    });
    if let Some(i) = clash {
        bail!(
            "{} already holds a different spec for scene {i} (another seed, model or library); \
             sample into another folder, or pass --overwrite to replace the specs of scenes \
             {}..{} (their renders are redone by the next facegen render)",
            out.join(spec_file_name(i)).display(),
            indices.start,
            indices.end
        );
    }
    Ok(())
}
