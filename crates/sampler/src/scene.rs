//! Scene specs: everything the renderer needs for one image, sampled independently per
//! scene. Scene `index` of seed `seed` depends only on `(seed, index)`: each aspect
//! (identity, expression, pose, assets, lighting, camera) draws from its own ChaCha8
//! stream keyed by (seed, aspect) with stream number `index`, so any slice of scenes can be
//! sampled anywhere, in any order, and agrees; and changing, say, the expression library
//! does not change the identities.
//!
//! A [`SceneSpec`] (JSON, `data_schema/scene.schema.json`) holds the model reference, α,
//! β (named weights), the pose, asset ids and paths, hair colour, lighting, camera and
//! render settings, and the path of the posed control mesh the renderer reads, so a scene
//! can be re-rendered or its labels recomputed without the sampler.

use std::collections::{BTreeMap, BTreeSet};
use std::ops::Range;
use std::path::{Path, PathBuf};

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::assets::{AssetChoice, AssetConfig, AssetManifest, HairColour};
use crate::camera::{Camera, CameraConfig, Illumination, LightingConfig, RenderSettings};
use crate::error::{Result, SamplerError, read_json, write_json};
use crate::expression::ExpressionLibrary;
use crate::pose::{EyelidCorrection, JOINT_NAMES, Pose, PoseConfig, sample_pose};
use crate::prior::{IdentityPrior, PriorSampler};

/// Scene-spec file format version.
pub const SCENE_VERSION: u32 = 1;

/// The model a scene was sampled for.
#[derive(Clone, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelRef {
    /// Model file path.
    pub path: String,
    /// Content hash of the model file (e.g. `sha256:…`), when known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hash: Option<String>,
    /// Model name, when known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
}

/// Sampler configuration: what the model offers (dimensions, names) and every
/// distribution. Defaults are documented on each field.
#[derive(Clone, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SamplerConfig {
    /// The model scenes refer to.
    pub model: ModelRef,
    /// K, the model's identity dimension; the prior must match it.
    pub identity_dim: usize,
    /// The model's expression (blendshape) names, in basis order.
    pub expression_names: Vec<String>,
    /// Identity sampling scale σ; `None`: the prior's `sigma`, else 0.8 (the seed's).
    pub identity_sigma: Option<f64>,
    /// Pose, gaze, jaw and eyelid correction.
    pub pose: PoseConfig,
    /// Asset choice and hair colour.
    pub assets: AssetConfig,
    /// Environment lighting.
    pub lighting: LightingConfig,
    /// Camera.
    pub camera: CameraConfig,
    /// Render settings.
    pub render: RenderSettings,
    /// Path of each scene's posed control mesh, relative to the scenes' folder (no `.`
    /// or `..`); `{index}` becomes the zero-padded six-digit scene index (default
    /// `meshes/{index}.ply`).
    pub mesh_path_pattern: Option<String>,
}

impl SamplerConfig {
    /// Reads a configuration (JSON); validation happens in [`SceneSampler::new`].
    pub fn from_json_file(path: &Path) -> Result<Self> {
        read_json(path)
    }

    fn mesh_pattern(&self) -> &str {
        self.mesh_path_pattern
            .as_deref()
            .unwrap_or("meshes/{index}.ply")
    }

    fn validate(&self) -> Result<()> {
        if self.identity_dim == 0 {
            return Err(SamplerError::invalid("identity_dim", "must be at least 1"));
        }
        let mut seen = BTreeSet::new();
        for (i, n) in self.expression_names.iter().enumerate() {
            if !seen.insert(n) {
                return Err(SamplerError::invalid(
                    format!("expression_names[{i}]"),
                    format!("duplicate name '{n}'"),
                ));
            }
        }
        if let Some(s) = self.identity_sigma
            && !(s.is_finite() && s > 0.0)
        {
            return Err(SamplerError::invalid(
                "identity_sigma",
                format!("{s} is not a positive finite scale"),
            ));
        }
        self.pose.validate("pose", &self.expression_names)?;
        self.lighting.validate("lighting")?;
        self.camera.validate("camera")?;
        self.render.validate("render")?;
        if !self.mesh_pattern().contains("{index}") {
            return Err(SamplerError::invalid(
                "mesh_path_pattern",
                "must contain {index} so scenes get distinct meshes",
            ));
        }
        // The mesh is written at OUT/<pattern>: an absolute path or `..` would put it (and
        // overwrite whatever is there) outside the scenes' folder.
        let pattern = Path::new(self.mesh_pattern());
        if pattern.is_absolute()
            || pattern
                .components()
                .any(|c| !matches!(c, std::path::Component::Normal(_)))
        {
            return Err(SamplerError::invalid(
                "mesh_path_pattern",
                format!(
                    "{:?} leaves the scenes' folder, expected a relative path without `.` or \
                     `..`, such as \"meshes/{{index}}.ply\"",
                    self.mesh_pattern()
                ),
            ));
        }
        Ok(())
    }
}

/// Files the inputs came from, so errors can name them.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct LibraryFiles {
    /// The sampler configuration.
    pub config: Option<PathBuf>,
    /// The identity prior.
    pub prior: Option<PathBuf>,
    /// The expression library.
    pub expressions: Option<PathBuf>,
    /// The asset manifest.
    pub assets: Option<PathBuf>,
}

/// The libraries a scene draws from.
#[derive(Clone, Debug, PartialEq)]
pub struct Libraries {
    /// Identity prior over α.
    pub prior: IdentityPrior,
    /// Expression library.
    pub expressions: ExpressionLibrary,
    /// Asset manifest.
    pub assets: AssetManifest,
    /// Where they came from.
    pub files: LibraryFiles,
}

impl Libraries {
    /// Loads the libraries: the prior from `prior` (N(0, I) over `config.identity_dim`
    /// when `None`), the expression library from `expressions`
    /// ([`ExpressionLibrary::default_for`] the model's names when `None`), and the asset
    /// manifest from `assets`.
    pub fn load(
        config: &SamplerConfig,
        prior: Option<&Path>,
        expressions: Option<&Path>,
        assets: &Path,
    ) -> Result<Self> {
        let mut l = Self::with_manifest(
            config,
            prior,
            expressions,
            AssetManifest::from_json_file(assets)?,
        )?;
        l.files.assets = Some(assets.to_path_buf());
        Ok(l)
    }

    /// As [`Libraries::load`], with an asset manifest already in memory (validated here;
    /// its paths are kept as they are).
    pub fn with_manifest(
        config: &SamplerConfig,
        prior: Option<&Path>,
        expressions: Option<&Path>,
        assets: AssetManifest,
    ) -> Result<Self> {
        assets.validate()?;
        Ok(Self {
            prior: match prior {
                Some(p) => IdentityPrior::from_json_file(p)?,
                None => IdentityPrior::standard_normal(config.identity_dim),
            },
            expressions: match expressions {
                Some(p) => ExpressionLibrary::from_json_file(p)?,
                None => ExpressionLibrary::default_for(&config.expression_names),
            },
            assets,
            files: LibraryFiles {
                config: None,
                prior: prior.map(Path::to_path_buf),
                expressions: expressions.map(Path::to_path_buf),
                assets: None,
            },
        })
    }
}

/// The chosen expression.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExpressionChoice {
    /// Entry name in the library.
    pub name: String,
    /// Entry index in the library.
    pub library_index: usize,
}

/// Everything needed to render one image and compute its labels.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneSpec {
    /// File format version ([`SCENE_VERSION`]).
    pub version: u32,
    /// Scene index i.
    pub index: u64,
    /// Seed s; the scene depends only on (s, i).
    pub seed: u64,
    /// The model.
    pub model: ModelRef,
    /// Identity coefficients α, `[K]`, unit scale.
    pub identity: Vec<f64>,
    /// The expression entry drawn.
    pub expression: ExpressionChoice,
    /// Final blendshape weights β ∈ [0, 1] by name (expression + eyelid correction);
    /// absent names are 0.
    pub expression_weights: BTreeMap<String, f64>,
    /// Joint rotations and global translation.
    pub pose: Pose,
    /// The eyelid correction's draw and contribution.
    pub eyelid_correction: EyelidCorrection,
    /// Assets (ids, paths, mirrored flags) and hair colour.
    pub assets: AssetChoice,
    /// Environment lighting.
    pub illumination: Illumination,
    /// Camera intrinsics and extrinsics.
    pub camera: Camera,
    /// Render settings.
    pub render: RenderSettings,
    /// Path of the posed control mesh (template topology) the renderer reads.
    pub mesh: String,
}

impl SceneSpec {
    /// Reads a scene spec and checks it ([`SceneSpec::validate`]); errors name the file
    /// and the field.
    pub fn from_json_file(path: &Path) -> Result<Self> {
        let spec: Self = read_json(path)?;
        spec.validate().map_err(|e| e.in_file(path))?;
        Ok(spec)
    }

    /// Checks what `data_schema/scene.schema.json` states and the renderer relies on:
    /// version 1, finite numbers, weights and hair colour in [0, 1], a positive lighting
    /// intensity, a positive focal length, sensor width and distance, a rotation (orthonormal
    /// rows, determinant +1, to 1e-6), intrinsics that agree with the focal length, sensor
    /// and resolution (to 1e-9 relative), and render settings the renderer can honour.
    /// Errors name the field, e.g. `camera.focal_length_mm`.
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &str, message: String| Err(SamplerError::invalid(field, message));
        if self.version != SCENE_VERSION {
            return bad(
                "version",
                format!(
                    "unsupported version {}, expected {SCENE_VERSION}",
                    self.version
                ),
            );
        }
        if let Some(i) = self.identity.iter().position(|a| !a.is_finite()) {
            return bad(&format!("identity[{i}]"), "must be a finite number".into());
        }
        let unit = |field: String, v: f64| -> Result<()> {
            if (0.0..=1.0).contains(&v) {
                Ok(())
            } else {
                Err(SamplerError::invalid(
                    field,
                    format!("{v} is outside [0, 1]"),
                ))
            }
        };
        for (name, &w) in &self.expression_weights {
            unit(format!("expression_weights.{name}"), w)?;
        }
        for (name, &w) in &self.eyelid_correction.added_weights {
            unit(format!("eyelid_correction.added_weights.{name}"), w)?;
        }
        let finite = |field: String, v: &[f64]| -> Result<()> {
            match v.iter().position(|x| !x.is_finite()) {
                Some(k) => Err(SamplerError::invalid(
                    format!("{field}[{k}]"),
                    "must be a finite number",
                )),
                None => Ok(()),
            }
        };
        for (name, angles) in &self.pose.joints {
            finite(format!("pose.joints.{name}"), angles)?;
        }
        finite("pose.translation_cm".into(), &self.pose.translation_cm)?;
        let h = &self.assets.hair_colour;
        unit("assets.hair_colour.melanin".into(), h.melanin)?;
        unit(
            "assets.hair_colour.melanin_redness".into(),
            h.melanin_redness,
        )?;
        unit("assets.hair_colour.grey_fraction".into(), h.grey_fraction)?;
        let il = &self.illumination;
        if !(0.0..std::f64::consts::TAU).contains(&il.rotation_rad) {
            return bad(
                "illumination.rotation_rad",
                format!("{} is outside [0, 2π)", il.rotation_rad),
            );
        }
        if !(il.intensity.is_finite() && il.intensity > 0.0) {
            return bad(
                "illumination.intensity",
                format!("{} must be a finite number > 0", il.intensity),
            );
        }
        let c = &self.camera;
        for (field, v) in [
            ("camera.focal_length_mm", c.focal_length_mm),
            ("camera.sensor_width_mm", c.sensor_width_mm),
            ("camera.distance_cm", c.distance_cm),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return bad(field, format!("{v} must be a finite number > 0"));
            }
        }
        finite("camera.position_cm".into(), &c.position_cm)?;
        finite("camera.target_cm".into(), &c.target_cm)?;
        finite(
            "camera.world_to_camera_translation_cm".into(),
            &c.world_to_camera_translation_cm,
        )?;
        let r = &c.world_to_camera_rotation;
        for (i, row) in r.iter().enumerate() {
            finite(format!("camera.world_to_camera_rotation[{i}]"), row)?;
        }
        let dot = |a: &[f64; 3], b: &[f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
        let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
            - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
            + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
        let orthonormal = (0..3).all(|i| {
            (0..3).all(|j| (dot(&r[i], &r[j]) - f64::from(u8::from(i == j))).abs() <= 1e-6)
        });
        if !orthonormal || (det - 1.0).abs() > 1e-6 {
            return bad(
                "camera.world_to_camera_rotation",
                format!(
                    "not a rotation (rows must be orthonormal with determinant +1; determinant {det})"
                ),
            );
        }
        self.render.validate("render")?;
        if c.resolution != self.render.resolution {
            return bad(
                "camera.resolution",
                format!(
                    "{:?} differs from render.resolution {:?}",
                    c.resolution, self.render.resolution
                ),
            );
        }
        let [w, h] = c.resolution.map(f64::from);
        let f = c.focal_length_mm / c.sensor_width_mm * w;
        let want = [[f, 0.0, w / 2.0], [0.0, f, h / 2.0], [0.0, 0.0, 1.0]];
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * b.abs().max(1.0);
        let agrees = (0..3).all(|i| (0..3).all(|j| close(c.intrinsics_px[i][j], want[i][j])));
        if !agrees {
            return bad(
                "camera.intrinsics_px",
                format!(
                    "{:?} disagrees with focal_length_mm, sensor_width_mm and resolution, which give {want:?}",
                    c.intrinsics_px
                ),
            );
        }
        Ok(())
    }

    /// Writes the scene spec as pretty JSON, atomically (a temporary file beside it, renamed over
    /// it): a failed write leaves any earlier file whole.
    pub fn to_json_file(&self, path: &Path) -> Result<()> {
        write_json(path, self)
    }

    /// The hair colour of the scene.
    pub fn hair_colour(&self) -> HairColour {
        self.assets.hair_colour
    }
}

/// Aspects of a scene, each with its own random stream.
#[derive(Clone, Copy)]
enum Aspect {
    Identity = 1,
    Expression = 2,
    Pose = 3,
    Assets = 4,
    Lighting = 5,
    Camera = 6,
}

/// The random stream of `aspect` for scene `index` of `seed`: ChaCha8 keyed by
/// (seed, aspect), stream `index`. Distinct (seed, aspect, index) give distinct streams.
fn stream(seed: u64, aspect: Aspect, index: u64) -> ChaCha8Rng {
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    key[8..16].copy_from_slice(&(aspect as u64).to_le_bytes());
    key[16..24].copy_from_slice(b"facegen\0");
    let mut rng = ChaCha8Rng::from_seed(key);
    rng.set_stream(index);
    rng
}

/// A validated configuration with its libraries, ready to sample scenes.
#[derive(Clone, Debug)]
pub struct SceneSampler {
    config: SamplerConfig,
    libraries: Libraries,
    prior: PriorSampler,
    hdri_indices: Vec<usize>,
}

impl SceneSampler {
    /// Validates everything against everything else: the configuration, the prior
    /// (its dimension must equal `config.identity_dim`), the expression library against
    /// the model's expression and joint names, the asset manifest and the configuration's
    /// asset choices. Errors name the file (from `libraries.files`) and the field.
    pub fn new(config: &SamplerConfig, libraries: &Libraries) -> Result<Self> {
        let files = &libraries.files;
        let in_file = |f: &Option<PathBuf>| {
            let f = f.clone();
            move |e: SamplerError| match &f {
                Some(p) => e.in_file(p),
                None => e,
            }
        };
        config.validate().map_err(in_file(&files.config))?;
        let prior_err = in_file(&files.prior);
        libraries
            .prior
            .check_dim(config.identity_dim)
            .map_err(&prior_err)?;
        let mut prior = PriorSampler::new(&libraries.prior).map_err(&prior_err)?;
        if let Some(s) = config.identity_sigma {
            prior = prior.with_sigma(s).map_err(in_file(&files.config))?;
        }
        let joints: Vec<String> = JOINT_NAMES.iter().map(|s| s.to_string()).collect();
        libraries
            .expressions
            .validate(&config.expression_names, &joints)
            .map_err(in_file(&files.expressions))?;
        libraries
            .assets
            .validate()
            .map_err(in_file(&files.assets))?;
        config
            .assets
            .validate("assets", &libraries.assets)
            .map_err(|e| match (&e, &files.config, &files.assets) {
                // Empty grooms are the manifest's fault; the rest is the configuration's.
                (SamplerError::Invalid { field, .. }, _, Some(a)) if field.starts_with("hair.") => {
                    e.in_file(a)
                }
                (_, Some(c), _) => e.in_file(c),
                _ => e,
            })?;
        let hdri_indices = match &config.assets.hdri_ids {
            Some(ids) => ids
                .iter()
                .map(|id| {
                    libraries
                        .assets
                        .hdris
                        .iter()
                        .position(|h| &h.id == id)
                        .expect("validated")
                })
                .collect(),
            None => (0..libraries.assets.hdris.len()).collect(),
        };
        Ok(Self {
            config: config.clone(),
            libraries: libraries.clone(),
            prior,
            hdri_indices,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &SamplerConfig {
        &self.config
    }

    /// The identity prior's sampling scale σ: the configuration's `identity_sigma`, else
    /// the prior's `sigma`, else [`crate::prior::SEED_SIGMA`].
    pub fn identity_sigma(&self) -> f64 {
        self.prior.sigma()
    }

    /// Scene `index` of `seed`.
    pub fn sample(&self, seed: u64, index: u64) -> SceneSpec {
        let cfg = &self.config;
        let lib = &self.libraries;
        let identity = self
            .prior
            .sample(&mut stream(seed, Aspect::Identity, index));

        let mut rng = stream(seed, Aspect::Expression, index);
        let entry_idx = rng.random_range(0..lib.expressions.entries.len());
        let entry = &lib.expressions.entries[entry_idx];

        let (pose, eyelid_correction) = sample_pose(
            &cfg.pose,
            entry.pose.as_ref(),
            &mut stream(seed, Aspect::Pose, index),
        );
        let mut expression_weights = entry.weights.clone();
        for (name, w) in &eyelid_correction.added_weights {
            let v = expression_weights.entry(name.clone()).or_insert(0.0);
            *v = (*v + w).clamp(0.0, 1.0);
        }
        expression_weights.retain(|_, w| *w != 0.0);

        let assets = cfg
            .assets
            .sample(&lib.assets, &mut stream(seed, Aspect::Assets, index));
        let illumination = cfg.lighting.sample(
            &lib.assets,
            &self.hdri_indices,
            &mut stream(seed, Aspect::Lighting, index),
        );
        let camera = cfg.camera.sample(
            cfg.render.resolution,
            &mut stream(seed, Aspect::Camera, index),
        );
        SceneSpec {
            version: SCENE_VERSION,
            index,
            seed,
            model: cfg.model.clone(),
            identity,
            expression: ExpressionChoice {
                name: entry.name.clone(),
                library_index: entry_idx,
            },
            expression_weights,
            pose,
            eyelid_correction,
            assets,
            illumination,
            camera,
            render: cfg.render.clone(),
            mesh: cfg
                .mesh_pattern()
                .replace("{index}", &format!("{index:06}")),
        }
    }

    /// Scenes `indices` of `seed`, in parallel (rayon), in index order. Identical to
    /// sampling each alone.
    pub fn sample_batch(&self, seed: u64, indices: Range<u64>) -> Vec<SceneSpec> {
        let len = usize::try_from(indices.end.saturating_sub(indices.start))
            .expect("batch length fits in memory");
        (0..len)
            .into_par_iter()
            .map(|k| self.sample(seed, indices.start + k as u64))
            .collect()
    }

    /// Checks that a spec's assets exist in this sampler's manifest; errors name the
    /// manifest file (when known) and the spec field.
    pub fn check_assets(&self, spec: &SceneSpec) -> Result<()> {
        let lib = &self.libraries;
        let result = lib.assets.check_choice(&spec.assets).and_then(|()| {
            lib.assets
                .hdri(&spec.illumination.hdri_id, "illumination.hdri_id")
                .map(|_| ())
        });
        match (&lib.files.assets, result) {
            (Some(p), Err(e)) => Err(e.in_file(p)),
            (_, r) => r,
        }
    }
}

/// Scene `index` of `seed` (validates everything; for many scenes build a
/// [`SceneSampler`] once).
pub fn sample_scene(
    config: &SamplerConfig,
    libraries: &Libraries,
    seed: u64,
    index: u64,
) -> Result<SceneSpec> {
    Ok(SceneSampler::new(config, libraries)?.sample(seed, index))
}

/// Scenes `indices` of `seed`, in parallel, in index order.
pub fn sample_scenes(
    config: &SamplerConfig,
    libraries: &Libraries,
    seed: u64,
    indices: Range<u64>,
) -> Result<Vec<SceneSpec>> {
    Ok(SceneSampler::new(config, libraries)?.sample_batch(seed, indices))
}
