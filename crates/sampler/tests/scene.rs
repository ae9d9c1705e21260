//! Scene sampling: independence per (seed, index), truncation, eyelid correction, JSON
//! round trips, and errors that name the file and field.

use std::collections::BTreeMap;
use std::path::Path;

use facefit_sampler::{
    AngleDistribution, Asset, AssetManifest, CovarianceMatrix, ExpressionLibrary, FaceTexture,
    HairLibrary, IdentityPrior, Libraries, LibraryFiles, PoseConfig, SamplerConfig, SceneSampler,
    SceneSpec, sample_pose, sample_scene,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

const NAMES: [&str; 12] = [
    "eyeBlink_L",
    "eyeBlink_R",
    "eyeWide_L",
    "eyeWide_R",
    "mouthSmile_L",
    "mouthSmile_R",
    "jawOpen",
    "browDown_L",
    "browDown_R",
    "mouthFrown_L",
    "mouthFrown_R",
    "eyeLookUp_L",
];

fn names() -> Vec<String> {
    NAMES.iter().map(|s| s.to_string()).collect()
}

fn assets(prefix: &str, n: usize) -> Vec<Asset> {
    (0..n)
        .map(|i| Asset {
            id: format!("{prefix}{i}"),
            path: format!("{prefix}/{i}.png"),
        })
        .collect()
}

fn manifest() -> AssetManifest {
    AssetManifest {
        version: 1,
        textures: (0..3)
            .map(|i| FaceTexture {
                id: format!("face{i}"),
                diffuse: format!("faces/{i}_albedo.png"),
                displacement_coarse: format!("faces/{i}_disp_coarse.exr"),
                displacement_fine: format!("faces/{i}_disp_fine.exr"),
                roughness: String::new(),
            })
            .collect(),
        eye_colours: assets("iris", 4),
        mouth_textures: assets("mouth", 1),
        teeth_textures: assets("teeth", 2),
        tongue_textures: assets("tongue", 1),
        hair: HairLibrary {
            scalp: assets("scalp", 3),
            eyebrows: assets("brows", 2),
            beard: assets("beard", 2),
            eyelashes: assets("lashes", 1),
        },
        hdris: AssetManifest::shared_hdris(Path::new("../shared/hdri")),
    }
}

fn config() -> SamplerConfig {
    SamplerConfig {
        identity_dim: 5,
        expression_names: names(),
        ..SamplerConfig::default()
    }
}

fn libraries() -> Libraries {
    Libraries {
        prior: IdentityPrior::standard_normal(5),
        expressions: ExpressionLibrary::default_for(&names()),
        assets: manifest(),
        files: LibraryFiles::default(),
    }
}

/// Truncated sampling never leaves the joint limits, even with limits at 0.3σ where
/// most of the untruncated mass lies outside.
#[test]
fn truncated_pose_never_leaves_the_limits() {
    let pose = PoseConfig {
        neck: AngleDistribution {
            mean: [0.1, 0.0, -0.05],
            std: [1.0, 2.0, 0.5],
            lower: [-0.2, -0.6, -0.15],
            upper: [0.3, 0.6, 0.1],
        },
        ..PoseConfig::default()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for _ in 0..100_000 {
        let (p, _) = sample_pose(&pose, None, &mut rng);
        for (joint, dist) in [
            ("neck", &pose.neck),
            ("eye_l", &pose.gaze),
            ("eye_r", &pose.gaze),
            ("jaw", &pose.jaw),
        ] {
            let a = p.joints[joint];
            #[allow(clippy::needless_range_loop)] // Three parallel arrays.
            for k in 0..3 {
                assert!(
                    dist.lower[k] <= a[k] && a[k] <= dist.upper[k],
                    "{joint}[{k}] = {} outside [{}, {}]",
                    a[k],
                    dist.lower[k],
                    dist.upper[k]
                );
            }
        }
    }
}

/// The eyelid correction fires with probability 0.5: over n = 10,000 scenes the count is
/// within 3 binomial standard deviations √(n/4) = 50 of n/2. When it fires, looking down
/// (pitch > 0) adds the blink shapes, looking up the wide shapes.
#[test]
fn eyelid_correction_fires_in_half_the_scenes() {
    let sampler = SceneSampler::new(&config(), &libraries()).unwrap();
    let n = 10_000u64;
    let specs = sampler.sample_batch(3, 0..n);
    let fired = specs.iter().filter(|s| s.eyelid_correction.applied).count() as f64;
    let sd = (n as f64 * 0.25).sqrt();
    assert!(
        (fired - n as f64 / 2.0).abs() <= 3.0 * sd,
        "fired in {fired} of {n}"
    );
    for s in specs.iter().filter(|s| s.eyelid_correction.applied) {
        let c = &s.eyelid_correction;
        let key = if c.gaze_pitch >= 0.0 {
            "eyeBlink_L"
        } else {
            "eyeWide_L"
        };
        assert!(c.added_weights.contains_key(key), "{c:?}");
        assert!(
            s.expression_weights
                .values()
                .all(|w| (0.0..=1.0).contains(w))
        );
    }
}

#[test]
fn scene_is_the_same_alone_or_in_a_batch_and_seeds_differ() {
    let (cfg, lib) = (config(), libraries());
    let sampler = SceneSampler::new(&cfg, &lib).unwrap();
    let batch = sampler.sample_batch(42, 100..200);
    for i in [100u64, 137, 199] {
        let alone = sample_scene(&cfg, &lib, 42, i).unwrap();
        assert_eq!(alone, batch[(i - 100) as usize]);
        assert_eq!(alone.index, i);
    }
    let other = sampler.sample(43, 137);
    assert_ne!(other.identity, batch[37].identity);
    assert_ne!(sampler.sample(42, 138).identity, batch[37].identity);
    // Aspects have separate streams: another expression library leaves identities alone.
    let mut lib2 = lib.clone();
    lib2.expressions.entries.truncate(3);
    let s2 = SceneSampler::new(&cfg, &lib2).unwrap().sample(42, 137);
    assert_eq!(s2.identity, batch[37].identity);
    assert_eq!(s2.camera, batch[37].camera);
}

#[test]
fn specs_round_trip_through_json() {
    let sampler = SceneSampler::new(&config(), &libraries()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    for spec in sampler.sample_batch(7, 0..20) {
        let text = serde_json::to_string(&spec).unwrap();
        let back: SceneSpec = serde_json::from_str(&text).unwrap();
        assert_eq!(back, spec);
        sampler.check_assets(&back).unwrap();
        let path = dir.path().join("scene.json");
        spec.to_json_file(&path).unwrap();
        assert_eq!(SceneSpec::from_json_file(&path).unwrap(), spec);
        assert_eq!(spec.mesh, format!("meshes/{:06}.ply", spec.index));
    }
}

/// A spec file of the wrong shape is refused naming the file, the field's path and the
/// line: a value of the wrong type deep inside, an unknown key, a missing field.
#[test]
fn spec_files_of_the_wrong_shape_name_the_field() {
    let sampler = SceneSampler::new(&config(), &libraries()).unwrap();
    let good: serde_json::Value = serde_json::to_value(sampler.sample(3, 0)).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("scene.json");
    type Edit = fn(&mut serde_json::Value);
    let cases: [(&str, Edit); 5] = [
        ("camera.focal_length_mm: invalid type: string", |v| {
            v["camera"]["focal_length_mm"] = "50".into()
        }),
        ("identity[2]: invalid type: null, expected f64", |v| {
            v["identity"][2] = serde_json::Value::Null
        }),
        ("illumination.hdri_idd: unknown field `hdri_idd`", |v| {
            let o = v["illumination"].as_object_mut().unwrap();
            let id = o.remove("hdri_id").unwrap();
            o.insert("hdri_idd".into(), id);
        }),
        ("camera: missing field `sensor_width_mm`", |v| {
            v["camera"]
                .as_object_mut()
                .unwrap()
                .remove("sensor_width_mm");
        }),
        ("pose.joints.neck: invalid length 2, expected", |v| {
            v["pose"]["joints"]["neck"] = serde_json::json!([0.0, 0.0])
        }),
    ];
    for (expect, edit) in cases {
        let mut v = good.clone();
        edit(&mut v);
        std::fs::write(&path, serde_json::to_string_pretty(&v).unwrap()).unwrap();
        let e = SceneSpec::from_json_file(&path).unwrap_err().to_string();
        assert!(
            e.starts_with(&format!("{}: {expect}", path.display())) && e.contains(" at line "),
            "expected {expect:?} in: {e}"
        );
    }
}

/// The camera looks at the target: the target maps to the optical axis, in front.
#[test]
fn camera_extrinsics_look_at_the_target() {
    let sampler = SceneSampler::new(&config(), &libraries()).unwrap();
    for spec in sampler.sample_batch(1, 0..50) {
        let c = &spec.camera;
        let p: Vec<f64> = (0..3)
            .map(|r| {
                (0..3)
                    .map(|k| c.world_to_camera_rotation[r][k] * c.target_cm[k])
                    .sum::<f64>()
                    + c.world_to_camera_translation_cm[r]
            })
            .collect();
        approx::assert_abs_diff_eq!(p[0], 0.0, epsilon = 1e-9);
        approx::assert_abs_diff_eq!(p[1], 0.0, epsilon = 1e-9);
        approx::assert_relative_eq!(p[2], c.distance_cm, max_relative = 1e-12);
    }
}

fn err_text(r: Result<SceneSampler, facefit_sampler::SamplerError>) -> (String, String) {
    let e = r.unwrap_err();
    (e.field().unwrap_or_default().to_string(), e.to_string())
}

#[test]
fn bad_inputs_name_file_and_field() {
    let cfg = config();
    let with_files = |mut lib: Libraries| {
        lib.files = LibraryFiles {
            config: Some("sampler.json".into()),
            prior: Some("prior.json".into()),
            expressions: Some("expressions.json".into()),
            assets: Some("assets.json".into()),
        };
        lib
    };

    // Prior over 4 coefficients, model with 5.
    let mut lib = with_files(libraries());
    lib.prior = IdentityPrior::standard_normal(4);
    let (field, text) = err_text(SceneSampler::new(&cfg, &lib));
    assert_eq!(field, "dim");
    assert!(
        text.starts_with("prior.json: dim:") && text.contains('5'),
        "{text}"
    );

    // Non-positive-definite covariance.
    let mut lib = with_files(libraries());
    lib.prior.covariance_type = facefit_sampler::CovarianceType::Full;
    let mut rows = vec![vec![0.0; 5]; 5];
    for (i, r) in rows.iter_mut().enumerate() {
        r[i] = if i == 2 { -1.0 } else { 1.0 };
    }
    lib.prior.components[0].covariance = CovarianceMatrix::Full(rows);
    let (field, text) = err_text(SceneSampler::new(&cfg, &lib));
    assert_eq!(field, "components[0].covariance");
    assert!(text.starts_with("prior.json:"), "{text}");

    // Empty asset library.
    let mut lib = with_files(libraries());
    lib.assets.eye_colours.clear();
    let (field, text) = err_text(SceneSampler::new(&cfg, &lib));
    assert_eq!(field, "eye_colours");
    assert!(
        text.starts_with("assets.json:") && text.contains("empty"),
        "{text}"
    );

    // Empty beard library while beards are wanted.
    let mut lib = with_files(libraries());
    lib.assets.hair.beard.clear();
    let (field, text) = err_text(SceneSampler::new(&cfg, &lib));
    assert_eq!(field, "hair.beard");
    assert!(text.starts_with("assets.json:"), "{text}");

    // Unknown HDRI id in the configuration.
    let mut cfg2 = cfg.clone();
    cfg2.assets.hdri_ids = Some(vec!["studio".into(), "moon".into()]);
    let (field, text) = err_text(SceneSampler::new(&cfg2, &with_files(libraries())));
    assert_eq!(field, "assets.hdri_ids[1]");
    assert!(
        text.starts_with("sampler.json:") && text.contains("moon"),
        "{text}"
    );

    // Unknown asset id in a spec.
    let sampler = SceneSampler::new(&cfg, &with_files(libraries())).unwrap();
    let mut spec = sampler.sample(0, 0);
    spec.assets.eye_colour.id = "violet".into();
    let e = sampler.check_assets(&spec).unwrap_err();
    assert_eq!(e.field(), Some("assets.eye_colour.id"));
    assert!(e.to_string().starts_with("assets.json:"), "{e}");

    // Unknown expression name in the library.
    let mut lib = with_files(libraries());
    lib.expressions.entries[3]
        .weights
        .insert("mouthSmile_X".into(), 0.5);
    let (field, text) = err_text(SceneSampler::new(&cfg, &lib));
    assert_eq!(field, "entries[3].weights.mouthSmile_X");
    assert!(text.starts_with("expressions.json:"), "{text}");

    // Unknown joint in an expression's pose.
    let mut lib = with_files(libraries());
    lib.expressions.entries[0].pose = Some(BTreeMap::from([("tail".into(), [0.0; 3])]));
    let (field, _) = err_text(SceneSampler::new(&cfg, &lib));
    assert_eq!(field, "entries[0].pose.tail");

    // Library names an expression the model lacks.
    let mut lib = with_files(libraries());
    lib.expressions.expression_names.push("tongueOut".into());
    let (field, _) = err_text(SceneSampler::new(&cfg, &lib));
    assert_eq!(field, "expression_names[12]");

    // Mean outside the joint limits.
    let mut cfg3 = cfg.clone();
    cfg3.pose.gaze.mean[0] = 1.0;
    let (field, text) = err_text(SceneSampler::new(&cfg3, &with_files(libraries())));
    assert_eq!(field, "pose.gaze[0]");
    assert!(text.starts_with("sampler.json:"), "{text}");
}

#[test]
fn manifest_file_errors_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("assets.json");
    let mut m = manifest();
    m.hair.eyelashes.clear();
    m.to_json_file(&path).unwrap();
    let e = AssetManifest::from_json_file(&path).unwrap_err();
    assert_eq!(e.field(), Some("hair.eyelashes"));
    assert!(e.to_string().contains("assets.json"), "{e}");
}

/// The default library: neutral, 4 intensities per non-gaze shape, the combinations whose
/// shapes exist (smile, blink, frown here), and jaw_drop.
#[test]
fn default_expression_library_contents() {
    let lib = ExpressionLibrary::default_for(&names());
    let joints: Vec<String> = facefit_sampler::JOINT_NAMES
        .iter()
        .map(|s| s.to_string())
        .collect();
    lib.validate(&names(), &joints).unwrap();
    let n_shapes = NAMES.iter().filter(|n| !n.starts_with("eyeLook")).count();
    let has = |n: &str| lib.entries.iter().any(|e| e.name == n);
    assert!(has("neutral") && has("smile") && has("blink") && has("frown") && has("jaw_drop"));
    assert!(
        !has("surprise"),
        "surprise needs brow shapes the model lacks"
    );
    assert_eq!(lib.entries.len(), 1 + 4 * n_shapes + 3 + 1);
}

/// Every sampled spec passes the checks a renderer applies to specs it reads, and each
/// value the renderer could not honour is refused naming its field.
#[test]
fn spec_checks_accept_sampled_specs_and_name_each_bad_field() {
    let sampler = SceneSampler::new(&config(), &libraries()).unwrap();
    for i in 0..200 {
        let spec = sampler.sample(3, i);
        spec.validate()
            .unwrap_or_else(|e| panic!("scene {i} fails its own checks: {e}"));
    }
    let good = sampler.sample(3, 0);
    type Edit = fn(&mut SceneSpec);
    let cases: [(&str, Edit); 16] = [
        ("version", |s| s.version = 2),
        ("identity[1]", |s| s.identity[1] = f64::NAN),
        ("expression_weights.jawOpen", |s| {
            s.expression_weights.insert("jawOpen".into(), 1e6);
        }),
        ("pose.translation_cm[2]", |s| {
            s.pose.translation_cm[2] = f64::INFINITY
        }),
        ("assets.hair_colour.melanin", |s| {
            s.assets.hair_colour.melanin = 7.0
        }),
        ("assets.hair_colour.grey_fraction", |s| {
            s.assets.hair_colour.grey_fraction = -3.0
        }),
        ("illumination.intensity", |s| {
            s.illumination.intensity = -1.0
        }),
        ("illumination.rotation_rad", |s| {
            s.illumination.rotation_rad = 7.0
        }),
        ("camera.focal_length_mm", |s| s.camera.focal_length_mm = 0.0),
        ("camera.sensor_width_mm", |s| s.camera.sensor_width_mm = 0.0),
        ("camera.world_to_camera_rotation", |s| {
            for row in &mut s.camera.world_to_camera_rotation {
                for x in row.iter_mut() {
                    *x *= 2.0;
                }
            }
        }),
        ("camera.intrinsics_px", |s| {
            s.camera.intrinsics_px[0][0] *= 1.01
        }),
        ("render.samples", |s| s.render.samples = 0),
        ("render.samples", |s| {
            s.render.samples = facefit_sampler::MAX_SAMPLES + 1
        }),
        ("render.resolution", |s| {
            let r = [facefit_sampler::MAX_RESOLUTION + 1, 64];
            s.render.resolution = r;
            s.camera.resolution = r;
        }),
        ("render.resolution", |s| {
            s.render.resolution = [3, 3];
            s.camera.resolution = [3, 3];
        }),
    ];
    for (field, edit) in cases {
        let mut spec = good.clone();
        edit(&mut spec);
        let e = spec.validate().expect_err(field);
        assert_eq!(e.field(), Some(field), "{e}");
    }
    // A mirror image is not a rotation either.
    let mut spec = good.clone();
    spec.camera.world_to_camera_rotation[0] = spec.camera.world_to_camera_rotation[0].map(|x| -x);
    assert_eq!(
        spec.validate().unwrap_err().field(),
        Some("camera.world_to_camera_rotation")
    );
    // Read from a file, the error names the file too.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("000000.json");
    let mut spec = good;
    spec.camera.focal_length_mm = -50.0;
    spec.to_json_file(&path).unwrap();
    let e = SceneSpec::from_json_file(&path).unwrap_err();
    assert!(
        e.to_string().contains("000000.json") && e.field() == Some("camera.focal_length_mm"),
        "{e}"
    );
}

/// A manifest's relative paths are taken from its own folder and made absolute, and a
/// file it names that is not there is refused at load, naming the field.
#[test]
fn manifest_paths_are_resolved_from_its_folder_and_must_exist() {
    let dir = tempfile::tempdir().unwrap();
    let mut m = manifest();
    m.hdris = vec![Asset {
        id: "sky".into(),
        path: "skies/sky.hdr".into(),
    }];
    let mut paths: Vec<String> = Vec::new();
    for t in &m.textures {
        paths.extend([
            t.diffuse.clone(),
            t.displacement_coarse.clone(),
            t.displacement_fine.clone(),
        ]);
    }
    for list in [
        &m.eye_colours,
        &m.mouth_textures,
        &m.teeth_textures,
        &m.tongue_textures,
        &m.hair.scalp,
        &m.hair.eyebrows,
        &m.hair.beard,
        &m.hair.eyelashes,
        &m.hdris,
    ] {
        paths.extend(list.iter().map(|a| a.path.clone()));
    }
    for p in &paths {
        let f = dir.path().join(p);
        std::fs::create_dir_all(f.parent().unwrap()).unwrap();
        std::fs::write(&f, b"x").unwrap();
    }
    let path = dir.path().join("manifest.json");
    m.to_json_file(&path).unwrap();
    let loaded = AssetManifest::from_json_file(&path).unwrap();
    let sky = Path::new(&loaded.hdris[0].path);
    assert!(sky.is_absolute(), "{}", sky.display());
    assert_eq!(
        sky.canonicalize().unwrap(),
        dir.path().join("skies/sky.hdr").canonicalize().unwrap()
    );
    assert!(Path::new(&loaded.textures[2].displacement_fine).is_absolute());

    std::fs::remove_file(dir.path().join("skies/sky.hdr")).unwrap();
    let e = AssetManifest::from_json_file(&path).unwrap_err();
    assert_eq!(e.field(), Some("hdris[0].path"), "{e}");
    assert!(e.to_string().contains("manifest.json"), "{e}");
}
