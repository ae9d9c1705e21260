//! `facegen sample` end to end on the vendored model: scenes depend only on (seed, index),
//! each comes with its posed control mesh, and bad libraries fail naming the file.

use std::path::Path;
use std::process::{Command, Output};

fn facegen(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_facegen"))
        .args(args)
        .output()
        .unwrap()
}

fn model() -> String {
    facefit_testdata::workspace_root()
        .join("assets/ict-lite.npz")
        .display()
        .to_string()
}

fn hdri() -> String {
    facefit_testdata::shared_dir()
        .join("hdri")
        .display()
        .to_string()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn a_slice_agrees_with_the_batch_and_meshes_are_posed() {
    let dir = tempfile::tempdir().unwrap();
    let (all, one) = (dir.path().join("all"), dir.path().join("one"));
    let m = model();
    let o = facegen(&[
        "sample",
        "--model",
        &m,
        "--hdri-dir",
        &hdri(),
        "--count",
        "6",
        "--seed",
        "11",
        "--out",
        s(&all),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = facegen(&[
        "sample",
        "--model",
        &m,
        "--hdri-dir",
        &hdri(),
        "--start",
        "4",
        "--count",
        "1",
        "--seed",
        "11",
        "--out",
        s(&one),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let a = std::fs::read(all.join("000004.json")).unwrap();
    assert_eq!(
        a,
        std::fs::read(one.join("000004.json")).unwrap(),
        "scene 4 differs between batch and slice"
    );
    assert_ne!(a, std::fs::read(all.join("000003.json")).unwrap());
    assert_eq!(
        std::fs::read(all.join("meshes/000004.ply")).unwrap(),
        std::fs::read(one.join("meshes/000004.ply")).unwrap()
    );

    let spec = facefit_sampler::SceneSpec::from_json_file(&all.join("000004.json")).unwrap();
    let model = facefit_model::file::load(Path::new(&m)).unwrap();
    let ev = facefit_model::Evaluator::<f64>::new(&model);
    let want = facefit_cli::cmd::sample::pose_scene(&model, &ev, &spec).unwrap();
    let mesh = facefit_mesh::read_mesh(all.join(&spec.mesh)).unwrap();
    assert_eq!(mesh.positions, want);
    assert!(mesh.topology.same_faces(&model.topology));
    // `facefit info` checks the spec and shows it aspect by aspect.
    let o = Command::new(env!("CARGO_BIN_EXE_facefit"))
        .arg("info")
        .arg(all.join("000004.json"))
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        said.contains("000004.json (scene spec, version 1): scene 4, seed 11")
            && said.contains("\n  illumination {\"hdri_id\":"),
        "{said}"
    );
    // The scene is inside the model's joint limits.
    for (j, name) in facefit_model::skeleton::JOINT_NAMES.iter().enumerate() {
        let angles = spec.pose.joints[*name];
        for (a, (&x, [lo, hi])) in angles.iter().zip(model.skeleton.limits[j]).enumerate() {
            assert!(x >= lo && x <= hi, "{name}[{a}] = {x} outside [{lo}, {hi}]");
        }
    }
}

#[test]
fn bad_libraries_fail_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let prior = dir.path().join("prior.json");
    facefit_sampler::IdentityPrior::standard_normal(7)
        .to_json_file(&prior)
        .unwrap();
    let out = dir.path().join("out");
    let (m, h) = (model(), hdri());
    // `facegen sample` of the vendored model with the shared panoramas, into `out`.
    let sample = |extra: &[&str]| {
        let mut args = vec!["sample", "--model", &m, "--hdri-dir", &h];
        args.extend(extra);
        args.extend(["--out", s(&out)]);
        facegen(&args)
    };
    let o = sample(&["--prior", s(&prior), "--count", "2"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("prior.json: dim: ") && err.contains("20"),
        "{err}"
    );
    assert!(!err.contains("<in memory>"), "{err}");
    assert!(!out.join("000000.json").exists());
    let o = facegen(&[
        "sample",
        "--model",
        &model(),
        "--hdri-dir",
        s(dir.path()),
        "--count",
        "2",
        "--out",
        s(&out),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("--hdri-dir"), "{err}");
    // A missing or malformed prior: the file and the reason, each said once.
    let broken = dir.path().join("broken.json");
    std::fs::write(&broken, "{\"components\": [").unwrap();
    for (file, reason) in [
        (dir.path().join("missing.json"), "No such file"),
        (broken, "line 1"),
    ] {
        let o = sample(&["--prior", s(&file), "--count", "2"]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{err}");
        assert_eq!(err.matches(s(&file)).count(), 1, "{err}");
        assert_eq!(err.matches(reason).count(), 1, "{err}");
    }
    // Scene indices past u64: refused, not wrapped round to an empty range.
    let start = u64::MAX.to_string();
    let o = sample(&["--start", &start, "--count", "1"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("--start"), "{err}");
}

/// Sampling into a folder again: the same command changes nothing; another seed over the
/// same scenes, or grooms of another density, is refused before anything is written
/// unless `--overwrite`; the paths a spec holds do not depend on the working directory.
#[test]
fn sampling_again_never_mixes_two_batches() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("scenes");
    let m = model();
    let h = hdri();
    let sample = |extra: &[&str]| {
        let mut args = vec![
            "sample",
            "--model",
            &m,
            "--hdri-dir",
            &h,
            "--count",
            "2",
            "--hair-density",
            "0.05",
            "--out",
            s(&out),
        ];
        args.extend_from_slice(extra);
        facegen(&args)
    };
    let o = sample(&["--seed", "1"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let before = std::fs::read(out.join("000001.json")).unwrap();
    let groom = std::fs::read(out.join("grooms/beard.json")).unwrap();
    let o = sample(&["--seed", "1"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(std::fs::read(out.join("000001.json")).unwrap(), before);

    let o = sample(&["--seed", "9"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(
        err.contains("000000.json") && err.contains("--overwrite"),
        "{err}"
    );
    assert_eq!(std::fs::read(out.join("000001.json")).unwrap(), before);
    // Other indices with the same grooms are a new slice of the folder, not a clash.
    let o = sample(&["--seed", "9", "--start", "2"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Grooms of another density would change the scenes already sampled.
    let o = facegen(&[
        "sample",
        "--model",
        &m,
        "--hdri-dir",
        &h,
        "--count",
        "1",
        "--start",
        "5",
        "--hair-density",
        "0.1",
        "--out",
        s(&out),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("grooms"), "{err}");
    assert_eq!(std::fs::read(out.join("grooms/beard.json")).unwrap(), groom);
    assert!(!out.join("000005.json").exists());

    let o = sample(&["--seed", "9", "--overwrite"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let spec = facefit_sampler::SceneSpec::from_json_file(&out.join("000001.json")).unwrap();
    assert_eq!(spec.seed, 9);
    assert!(
        Path::new(&spec.model.path).is_absolute(),
        "{}",
        spec.model.path
    );
    assert!(
        Path::new(&spec.illumination.hdri_path).is_absolute(),
        "{}",
        spec.illumination.hdri_path
    );
}

/// A prior whose draws overflow (σ√Σ past f64) would give specs with `null` in place of
/// numbers, which no reader takes back, and one whose finite draws move the vertices by
/// more than the face's size gives no faces: both are refused before anything is written,
/// even with `--overwrite` and however many scenes are asked for, naming the inputs and
/// the spread; an invalid configuration, or one written for another model, is named as its
/// file.
#[test]
fn overflowing_draws_write_nothing_and_config_errors_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("scenes");
    let (m, h) = (model(), hdri());
    let sample = |extra: &[&str]| {
        let mut args = vec![
            "sample",
            "--model",
            &m,
            "--hdri-dir",
            &h,
            "--count",
            "2",
            "--no-meshes",
            "--hair-density",
            "0.05",
            "--out",
            s(&out),
        ];
        args.extend_from_slice(extra);
        facegen(&args)
    };
    let o = sample(&[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let before = std::fs::read(out.join("000000.json")).unwrap();

    let mut prior = facefit_sampler::IdentityPrior::standard_normal(20);
    prior.sigma = Some(1e160);
    if let facefit_sampler::CovarianceMatrix::Diag(v) = &mut prior.components[0].covariance {
        v[3] = 1e300;
    }
    let p = dir.path().join("wide.json");
    prior.to_json_file(&p).unwrap();
    let o = sample(&["--prior", s(&p), "--overwrite"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    let overflowing = format!(
        "--prior {}: drawn at sigma 1.000e160, its identities would move the template's \
         vertices by more than f64 holds RMS, more than the template's own size",
        p.display()
    );
    assert!(err.contains(&overflowing), "{err}");
    assert_eq!(std::fs::read(out.join("000000.json")).unwrap(), before);
    // Means of ±1e200: the sum of μ_i G_ij μ_j overflows to +∞ and −∞ (NaN), refused too.
    let mut far = facefit_sampler::IdentityPrior::standard_normal(20);
    for (i, m) in far.components[0].mean.iter_mut().enumerate() {
        *m = if i % 2 == 0 { 1e200 } else { -1e200 };
    }
    let pf = dir.path().join("far.json");
    far.to_json_file(&pf).unwrap();
    let o = sample(&["--prior", s(&pf), "--overwrite"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success()
            && err.contains(&format!("--prior {}: drawn at sigma 0.8, ", pf.display()))
            && err.contains("by more than f64 holds RMS"),
        "{err}"
    );
    assert_eq!(std::fs::read(out.join("000000.json")).unwrap(), before);
    // Finite but far too wide: the standard normal at σ = 100 moves ICT-lite's vertices by
    // tens of centimetres. From the configuration's `identity_sigma`, it names --config.
    let c = dir.path().join("wide_sigma.json");
    std::fs::write(&c, r#"{"identity_sigma": 100}"#).unwrap();
    let o = sample(&["--config", s(&c), "--overwrite"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success()
            && err.contains(&format!("--config {}: drawn at sigma 100, ", c.display()))
            && err.contains(" cm RMS, more than the template's own size ("),
        "{err}"
    );
    assert_eq!(std::fs::read(out.join("000000.json")).unwrap(), before);
    // The checks hold nothing per scene: a count far past what memory could hold is
    // refused before any scene, not aborted allocating for every scene.
    let o = facegen(&[
        "sample",
        "--model",
        &m,
        "--hdri-dir",
        &h,
        "--count",
        "100000000000",
        "--no-meshes",
        "--prior",
        s(&p),
        "--out",
        s(&out),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        o.status.code() == Some(1) && err.contains(&overflowing),
        "{:?}: {err}",
        o.status
    );
    assert_eq!(std::fs::read(out.join("000000.json")).unwrap(), before);

    let c = dir.path().join("sampler.json");
    std::fs::write(&c, r#"{"identity_sigma": -1}"#).unwrap();
    let o = sample(&["--config", s(&c), "--overwrite"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success()
            && err.contains(&format!(
                "{}: identity_sigma: -1 is not a positive finite scale",
                c.display()
            )),
        "{err}"
    );
    assert_eq!(std::fs::read(out.join("000000.json")).unwrap(), before);

    // A mesh pattern that leaves OUT would write (over) files outside it.
    std::fs::write(&c, r#"{"mesh_path_pattern": "../{index}.ply"}"#).unwrap();
    let o = sample(&["--config", s(&c), "--overwrite"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success()
            && err.contains(&format!(
                "{}: mesh_path_pattern: \"../{{index}}.ply\" leaves the scenes' folder",
                c.display()
            )),
        "{err}"
    );
    assert!(!dir.path().join("000000.ply").exists());

    // A configuration written for another model: its K and expression names are refused,
    // its model path is replaced with a note.
    let k = facefit_model::file::load(Path::new(&m)).unwrap();
    let mc = Path::new(&m).canonicalize().unwrap().display().to_string();
    let mut names = k.expression_names.clone();
    names.swap(0, 1);
    for (config, want) in [
        (
            format!(r#"{{"identity_dim": {}}}"#, k.n_identity() + 1),
            format!(
                "identity_dim is {}, but --model {} has K = {} identity modes",
                k.n_identity() + 1,
                mc,
                k.n_identity()
            ),
        ),
        (
            serde_json::json!({ "expression_names": names }).to_string(),
            format!(
                "expression_names ({n} names) differ from --model {mc} ({n} names) at [0]: {:?} \
                 there, {:?} in the model",
                names[0],
                k.expression_names[0],
                n = names.len()
            ),
        ),
    ] {
        std::fs::write(&c, &config).unwrap();
        let o = sample(&["--config", s(&c), "--overwrite"]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains(&format!("--config {}: {want}", c.display())),
            "{config}: {err}"
        );
        assert_eq!(std::fs::read(out.join("000000.json")).unwrap(), before);
    }
    // Joint ranges are drawn inside the model's limits: one that is empty, or that misses
    // them, is refused by field (it panicked in `f64::clamp`).
    let defaults = facefit_sampler::SamplerConfig::default().pose;
    let (mut jaw, mut neck) = (defaults.jaw, defaults.neck);
    jaw.upper[0] = -1.0;
    neck.lower[1] = 1.5;
    neck.upper[1] = 2.0;
    let [neck_lo, neck_hi] = k.skeleton.limits[facefit_model::skeleton::NECK][1];
    for (config, want) in [
        (
            serde_json::json!({ "pose": { "jaw": jaw } }),
            "pose.jaw: the x range [0, -1] rad is empty (lower > upper)".to_string(),
        ),
        (
            serde_json::json!({ "pose": { "neck": neck } }),
            format!(
                "pose.neck: the y range [1.5, 2] rad leaves nothing inside the model's neck \
                 limits [{neck_lo:.4}, {neck_hi:.4}] rad"
            ),
        ),
    ] {
        std::fs::write(&c, config.to_string()).unwrap();
        let o = sample(&["--config", s(&c), "--overwrite"]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            o.status.code() == Some(1)
                && !err.contains("panicked")
                && err.contains(&format!("--config {}: {want}", c.display())),
            "{config}: {err}"
        );
        assert_eq!(std::fs::read(out.join("000000.json")).unwrap(), before);
    }
    let same = serde_json::json!({
        "model": { "path": "elsewhere/model.npz" },
        "identity_dim": k.n_identity(),
        "expression_names": k.expression_names,
    });
    std::fs::write(&c, same.to_string()).unwrap();
    let o = sample(&["--config", s(&c), "--overwrite"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        String::from_utf8_lossy(&o.stdout).contains(&format!(
            "note: --config {} names the model elsewhere/model.npz; the scenes are sampled \
             for --model",
            c.display()
        )),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
    assert_eq!(std::fs::read(out.join("000000.json")).unwrap(), before);
    // The same model, named as --model names it: no note.
    let same = serde_json::json!({ "model": { "path": m } });
    std::fs::write(&c, same.to_string()).unwrap();
    let o = sample(&["--config", s(&c), "--overwrite"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        !String::from_utf8_lossy(&o.stdout).contains("note:"),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
}

/// `--assets`: the scenes draw from the given manifest (its ids, its files resolved against
/// its folder), no starter grooms are written, and `--no-meshes` into a folder that does not
/// exist yet works (it failed: nothing made the folder). `facefit info` summarises the
/// manifest and a groom.
#[test]
fn an_asset_manifest_is_sampled_from_as_given() {
    let dir = tempfile::tempdir().unwrap();
    let lib = dir.path().join("lib");
    let m = facefit_model::file::load(Path::new(&model())).unwrap();
    facefit_cli::cmd::sample::write_starter_grooms(&m, &lib.join("grooms"), 0.05, false).unwrap();
    let mut manifest = facefit_cli::cmd::sample::starter_manifest(Path::new(&hdri()), "grooms");
    manifest.eye_colours.truncate(2);
    manifest.eye_colours[1].id = "violet".into();
    manifest.hair.scalp.truncate(1);
    let file = lib.join("manifest.json");
    manifest.to_json_file(&file).unwrap();
    let out = dir.path().join("new").join("scenes");
    let o = facegen(&[
        "sample",
        "--model",
        &model(),
        "--assets",
        s(&file),
        "--count",
        "12",
        "--seed",
        "3",
        "--no-meshes",
        "--out",
        s(&out),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(!out.join("grooms").exists() && !out.join("meshes").exists());
    let mut eyes = std::collections::BTreeSet::new();
    for i in 0..12 {
        let text = std::fs::read_to_string(out.join(format!("{i:06}.json"))).unwrap();
        let spec: serde_json::Value = serde_json::from_str(&text).unwrap();
        let a = &spec["assets"];
        eyes.insert(a["eye_colour"]["id"].as_str().unwrap().to_string());
        let brows = lib.join("grooms/eyebrows.json");
        assert_eq!(a["eyebrows"]["path"], s(&brows), "scene {i}");
        if !a["scalp"].is_null() {
            assert_eq!(a["scalp"]["id"], "short_hair", "scene {i}");
        }
    }
    let both: std::collections::BTreeSet<String> = ["brown".into(), "violet".into()].into();
    assert_eq!(
        eyes, both,
        "12 scenes draw both of the manifest's eye colours"
    );

    let info = |path: &Path| {
        let o = Command::new(env!("CARGO_BIN_EXE_facefit"))
            .args(["info", s(path)])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8(o.stdout).unwrap()
    };
    let shown = info(&file);
    assert!(
        shown.contains("(asset manifest, version 1)")
            && shown.contains("3 face texture(s), 2 eye colour(s)")
            && shown.contains("8 HDR panorama(s)")
            && shown.contains("grooms: 1 scalp, 1 eyebrows, 1 beard, 1 eyelashes"),
        "{shown}"
    );
    let groom = facefit_model::groom::Groom::read(&lib.join("grooms/eyebrows.json")).unwrap();
    let shown = info(&lib.join("grooms/eyebrows.json"));
    assert!(
        shown.contains("(groom \"eyebrows\", version 1, eyebrows region)")
            && shown.contains(&format!(
                "{} strands of {} points",
                groom.n_strands(),
                groom.points_per_strand
            ))
            && shown.contains(&format!("roots on a mesh of {} vertices", m.n_vertices())),
        "{shown}"
    );
}
