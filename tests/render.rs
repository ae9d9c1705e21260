//! End-to-end tests of `facegen render` on the real ICT model with real Blender (bpy from
//! the project venv, `scripts/setup-render.sh`). With FACEFIT_SKIP_BLENDER=1 they pass
//! without Blender; without the venv they fail and say how to create it.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use facefit_cli::cmd::render::{channel, read_exr_channels};
use serde_json::{Value, json};

fn skip() -> bool {
    std::env::var("FACEFIT_SKIP_BLENDER").is_ok_and(|v| v == "1")
}

fn venv_python() -> PathBuf {
    let p = facefit_testdata::workspace_root().join(".venv/bin/python");
    assert!(
        p.exists(),
        "Blender's Python not found at {}: run scripts/setup-render.sh (or set FACEFIT_SKIP_BLENDER=1)",
        p.display()
    );
    p
}

/// The ICT model imported once, with the facefit binary.
fn model() -> &'static Path {
    static MODEL: OnceLock<PathBuf> = OnceLock::new();
    MODEL.get_or_init(|| {
        let dir = facefit_testdata::workspace_root().join("target/render-test");
        std::fs::create_dir_all(&dir).unwrap();
        let out = dir.join("base.npz");
        if !out.exists() {
            let st = Command::new(env!("CARGO_BIN_EXE_facefit"))
                .arg("import-ict")
                .arg(facefit_testdata::ict_dir())
                .arg("--out")
                .arg(&out)
                .status()
                .unwrap();
            assert!(st.success(), "facefit import-ict failed");
        }
        out
    })
}

/// A frontal scene spec (data_schema/scene.schema.json) with its posed mesh in `dir`: a
/// half smile, the head turned 0.15 rad and the eyes 0.2 rad to the model's left.
fn write_scene(dir: &Path, name: &str, index: u64, hdri: &str, width: u32) -> PathBuf {
    let smile = json!({"mouthSmile_L": 0.5, "mouthSmile_R": 0.5});
    write_scene_with(dir, name, index, hdri, width, smile)
}

/// [`write_scene`] with the expression weights `expression` instead of the half smile.
fn write_scene_with(
    dir: &Path,
    name: &str,
    index: u64,
    hdri: &str,
    width: u32,
    expression: Value,
) -> PathBuf {
    let mesh = dir.join(format!("{name}.ply"));
    let params = dir.join(format!("{name}.params.json"));
    std::fs::write(
        &params,
        json!({"expression": expression,
               "pose": {"neck": [0.0, 0.15, 0.0], "eye_l": [0.0, 0.2, 0.0], "eye_r": [0.0, 0.2, 0.0]}})
        .to_string(),
    )
    .unwrap();
    let st = Command::new(env!("CARGO_BIN_EXE_facefit"))
        .args(["pose", "--model"])
        .arg(model())
        .arg("--params")
        .arg(&params)
        .arg("--out")
        .arg(&mesh)
        .status()
        .unwrap();
    assert!(st.success());
    // Camera 45 cm in front of the face (+z), 85 mm on a 36 mm sensor: the face fills the
    // frame, so a pixel is well under 2 mm at 256 px.
    let (d, f, sw) = (45.0, 85.0, 36.0);
    let fpx = f / sw * f64::from(width);
    let spec = json!({
        "version": 1, "index": index, "seed": 7,
        "model": {"path": model().display().to_string()},
        "identity": [], "expression": {"name": "smile", "library_index": 0},
        "expression_weights": expression,
        "pose": {"joints": {"neck": [0.0, 0.15, 0.0], "jaw": [0.0, 0.0, 0.0],
                            "eye_l": [0.0, 0.2, 0.0], "eye_r": [0.0, 0.2, 0.0]},
                 "translation_cm": [0.0, 0.0, 0.0]},
        "eyelid_correction": {"applied": false, "gaze_pitch": 0.0, "added_weights": {}},
        "assets": {
            "texture": {"id": "plain", "diffuse": "", "displacement_coarse": "", "displacement_fine": ""},
            "eye_colour": {"id": "blue", "path": ""},
            "mouth": {"id": "plain", "path": ""}, "teeth": {"id": "plain", "path": ""},
            "tongue": {"id": "plain", "path": ""},
            "scalp": null,
            "eyebrows": {"id": "none", "path": "", "mirrored": false},
            "beard": null,
            "eyelashes": {"id": "none", "path": "", "mirrored": false},
            "hair_colour": {"melanin": 0.6, "melanin_redness": 0.2, "grey_fraction": 0.0}
        },
        "illumination": {"hdri_id": hdri, "hdri_path": format!("/nonexistent/{hdri}.hdr"),
                         "rotation_rad": 0.3, "intensity": 1.0},
        "camera": {
            "focal_length_mm": f, "sensor_width_mm": sw, "resolution": [width, width],
            "intrinsics_px": [[fpx, 0.0, f64::from(width) / 2.0], [0.0, fpx, f64::from(width) / 2.0], [0.0, 0.0, 1.0]],
            "distance_cm": d, "yaw": 0.0, "pitch": 0.0,
            "position_cm": [0.0, 2.0, d], "target_cm": [0.0, 2.0, 0.0],
            "world_to_camera_rotation": [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]],
            "world_to_camera_translation_cm": [0.0, 2.0, d]
        },
        "render": {"resolution": [width, width], "samples": 4, "device": "cpu", "denoise": false},
        "mesh": format!("{name}.ply")
    });
    let path = dir.join("scenes").join(format!("{name}.json"));
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::rename(&mesh, dir.join("scenes").join(format!("{name}.ply"))).unwrap();
    std::fs::write(&path, serde_json::to_string_pretty(&spec).unwrap()).unwrap();
    path
}

fn facegen(scenes: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_facegen"))
        .arg("render")
        .arg("--scenes")
        .arg(scenes)
        .arg("--out")
        .arg(out)
        .arg("--python")
        .arg(venv_python())
        .args(extra)
        .output()
        .unwrap()
}

/// Every render log (`render-log-*.jsonl`) in `out`, one after another.
fn render_logs(out: &Path) -> String {
    std::fs::read_dir(out)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().ends_with(".jsonl"))
        .map(|e| std::fs::read_to_string(e.path()).unwrap())
        .collect()
}

fn read(p: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn validate(schema: &str, file: &Path) {
    let schema = facefit_testdata::workspace_root()
        .join("data_schema")
        .join(schema);
    let code = "import json,sys,jsonschema; jsonschema.validate(json.load(open(sys.argv[2])), json.load(open(sys.argv[1])))";
    let st = Command::new(venv_python())
        .args(["-c", code])
        .arg(&schema)
        .arg(file)
        .status()
        .unwrap();
    assert!(
        st.success(),
        "{} does not validate against {}",
        file.display(),
        schema.display()
    );
}

#[test]
fn preview_render_end_to_end_with_schemas() {
    if skip() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    write_scene(tmp.path(), "a", 0, "studio", 256);
    let out = tmp.path().join("out");
    let o = facegen(
        &tmp.path().join("scenes"),
        &out,
        &["--preview", "--subdivision-levels", "2"],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let dir = out.join("a");
    for f in [
        "image.png",
        "passes.exr",
        "segmentation.png",
        "annotation.json",
    ] {
        assert!(dir.join(f).is_file(), "missing {f}");
    }
    let ann = read(&dir.join("annotation.json"));
    assert_eq!(ann["resolution"], json!([64, 64]));
    // Built-in materials: the default skin and the blue iris.
    assert_eq!(ann["appearance"]["skin_albedo"], json!([0.80, 0.57, 0.47]));
    assert_eq!(
        ann["scene_parameters"]["assets"]["eye_colour"]["id"],
        json!("blue")
    );
    assert_eq!(ann["appearance"]["iris_albedo"], json!([0.18, 0.32, 0.52]));
    assert_eq!(ann["landmarks"].as_array().unwrap().len(), 70);
    validate("annotation.schema.json", &dir.join("annotation.json"));
    validate("scene.schema.json", &tmp.path().join("scenes/a.json"));
    // `facefit info` summarises the annotation from its fields: counts as in the file.
    let info = |path: &Path| {
        let o = Command::new(env!("CARGO_BIN_EXE_facefit"))
            .arg("info")
            .arg(path)
            .output()
            .unwrap();
        let t =
            String::from_utf8_lossy(&o.stdout).to_string() + &String::from_utf8_lossy(&o.stderr);
        (o.status.success(), t)
    };
    let points = ann["landmarks"].as_array().unwrap();
    let seen = points
        .iter()
        .filter(|l| {
            l["visible"] == json!(true) && !l["name"].as_str().unwrap().starts_with("pupil")
        })
        .count();
    let (ok, t) = info(&dir.join("annotation.json"));
    assert!(
        ok && t.contains("(render annotation, version 1): scene a")
            && t.contains("64 × 64 pixels")
            && t.contains(&format!("landmarks: {seen} of 68 visible"))
            && t.contains("iris albedo [0.18, 0.32, 0.52]")
            && t.contains("level 2; image.png, segmentation.png, passes.exr\n")
            && !t.contains("missing"),
        "{t}"
    );
    // An image taken away is said; a landmark without its visibility is refused by field.
    std::fs::remove_file(dir.join("segmentation.png")).unwrap();
    let (ok, t) = info(&dir.join("annotation.json"));
    assert!(ok && t.contains("segmentation.png (missing)"), "{t}");
    let mut broken = ann.clone();
    broken["landmarks"][3]
        .as_object_mut()
        .unwrap()
        .remove("visible");
    let broken_path = tmp.path().join("broken.json");
    std::fs::write(&broken_path, broken.to_string()).unwrap();
    let (ok, t) = info(&broken_path);
    assert!(
        !ok && t.contains("broken.json") && t.contains("missing field `visible`"),
        "{t}"
    );
}

/// An image size past Blender's 65,536 pixels a side, which bpy would clamp silently (the
/// image no longer the size its intrinsics are for), is refused: as a flag by name, and
/// where `--resolution` gives a tall spec a height past it, as that scene's failure,
/// saying the widest it could take.
#[test]
fn sizes_past_blenders_limit_are_refused() {
    if skip() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let spec = write_scene(tmp.path(), "tall", 0, "studio", 64);
    let mut v = read(&spec);
    for key in ["render", "camera"] {
        v[key]["resolution"] = json!([64, 128]);
    }
    v["camera"]["intrinsics_px"][1][2] = json!(64.0);
    std::fs::write(&spec, v.to_string()).unwrap();
    let (scenes, out) = (tmp.path().join("scenes"), tmp.path().join("out"));
    for (flag, value) in [("--resolution", "65537"), ("--samples", "16777217")] {
        let o = facegen(&scenes, &out, &[flag, value]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(flag), "{flag}: {err}");
        assert!(!out.exists(), "{flag}");
    }
    let o = facegen(&scenes, &out, &["--resolution", "40000"]);
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        !o.status.success()
            && text.contains(
                "--resolution 40000: at the spec's 64 × 128 pixels the height would be 80000, \
                 past Blender's 65536; give at most 32768"
            ),
        "{text}"
    );
    assert!(!out.join("tall").join("annotation.json").exists());
}

/// A shard past the scenes (a job array larger than the batch) renders nothing and
/// succeeds, saying so in its log rather than in silence.
#[test]
fn a_shard_without_scenes_succeeds_and_says_so() {
    if skip() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    write_scene(tmp.path(), "a", 0, "studio", 64);
    write_scene(tmp.path(), "b", 1, "studio", 64);
    let out = tmp.path().join("out");
    let o = facegen(&tmp.path().join("scenes"), &out, &["--shard", "3/5"]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success()
            && stdout.contains("note: shard 3/5 holds none of the 2 scene(s)")
            && stdout.contains("rendered 0, already done 0, failed 0"),
        "{stdout}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(!out.join("a").exists() && !out.join("b").exists());
}

#[test]
fn labels_agree_with_pixels_and_are_reproducible() {
    if skip() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    write_scene(tmp.path(), "a", 3, "studio", 256);
    let out = tmp.path().join("out");
    let o = facegen(
        &tmp.path().join("scenes"),
        &out,
        &["--samples", "1", "--subdivision-levels", "2"],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let ann = read(&out.join("a/annotation.json"));
    let (ch, [w, h]) = read_exr_channels(&out.join("a/passes.exr")).unwrap();
    let pos = ["Position.X", "Position.Y", "Position.Z"].map(|c| channel(&ch, c).unwrap());
    let seg = image::open(out.join("a/segmentation.png"))
        .unwrap()
        .into_luma8();
    let mut n_visible = 0;
    let mut worst = 0.0f64;
    for lm in ann["landmarks"].as_array().unwrap() {
        let px = lm["pixel"].as_array().unwrap();
        let (x, y) = (
            px[0].as_f64().unwrap() as usize,
            px[1].as_f64().unwrap() as usize,
        );
        let name = lm["name"].as_str().unwrap();
        if name.starts_with("pupil") {
            // Eye classes around the projected pupils: 3 right eye, 4 left eye.
            let want = if name == "pupil_r" { 3 } else { 4 };
            assert_eq!(
                seg.get_pixel(x as u32, y as u32)[0],
                want,
                "{name} at ({x}, {y})"
            );
            continue;
        }
        if !lm["visible"].as_bool().unwrap() {
            continue;
        }
        n_visible += 1;
        let i = y * w + x;
        // Blender axes (m) back to model axes (cm). The pass holds the first sample of each
        // pixel, jittered within the pixel filter (±0.75 px): ≈ 0.3 mm per pixel at 45 cm,
        // 85 mm, 256 px, so the pixel containing the label is well inside 2 mm.
        let b = [pos[0][i], pos[1][i], pos[2][i]].map(f64::from);
        let m = [b[0] * 100.0, b[2] * 100.0, -b[1] * 100.0];
        let p: Vec<f64> = lm["position_cm"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        let d = ((m[0] - p[0]).powi(2) + (m[1] - p[1]).powi(2) + (m[2] - p[2]).powi(2)).sqrt();
        // The bound: 2 mm at every visible landmark.
        worst = worst.max(d);
        assert!(d < 0.2, "{name}: position pass {m:?} is {d} cm from {p:?}");
    }
    // Jaw-contour and inner-lip points sit at grazing incidence in a near-frontal view.
    assert!(n_visible >= 30, "only {n_visible} landmarks visible");
    // Measured: 36 visible, worst 0.06 cm (the pixel containing the label, one sample).
    assert!(worst < 0.2, "worst position-pass distance {worst} cm");
    assert!(h == 256);
    // Same spec -> same labels.
    let out2 = tmp.path().join("out2");
    let o = facegen(
        &tmp.path().join("scenes"),
        &out2,
        &["--samples", "1", "--subdivision-levels", "2"],
    );
    assert!(o.status.success());
    let ann2 = read(&out2.join("a/annotation.json"));
    assert_eq!(ann["landmarks"], ann2["landmarks"]);
}

/// The landmark named `name` of an annotation.
fn landmark<'a>(ann: &'a Value, name: &str) -> &'a Value {
    ann["landmarks"]
        .as_array()
        .unwrap()
        .iter()
        .find(|l| l["name"] == name)
        .unwrap()
}

/// A pupil label is the centre of ICT's pupil aperture: the aperture's rim vertices ring
/// it 1.35–1.45 mm from the pupil's axis, and that axis, from the eye joint through the
/// centre, is several degrees off the iris sphere's +z (which the label used to be centred
/// on, leaving it on the rim's nasal edge).
#[test]
fn pupil_label_is_the_centre_of_the_iris_aperture() {
    use facefit_cli::cmd::render::labels;
    let m = facefit_model::file::load(model()).unwrap();
    let defs = labels::point_defs(&m, 0).unwrap();
    for (name, iris) in [("pupil_r", "iris_r"), ("pupil_l", "iris_l")] {
        let p = labels::pupil(&m, iris).unwrap();
        let def = defs.iter().find(|d| d.name == name).unwrap();
        assert_eq!(def.vertices, p.rim);
        // At level 0 the label is the mean of the rim's control vertices.
        let at = labels::evaluate(std::slice::from_ref(def), &m.template)[0];
        for k in 0..3 {
            assert!((at[k] - p.centre[k]).abs() < 1e-9, "{name}: {at:?}");
        }
        let radius = |v: &u32| {
            let d: Vec<f64> = (0..3).map(|k| m.template[*v as usize][k] - at[k]).collect();
            let along: f64 = (0..3).map(|k| d[k] * p.axis[k]).sum();
            (d.iter().map(|x| x * x).sum::<f64>() - along * along).sqrt()
        };
        let r: Vec<f64> = p.rim.iter().map(radius).collect();
        let (lo, hi) = r
            .iter()
            .fold((f64::MAX, 0.0f64), |(a, b), &x| (a.min(x), b.max(x)));
        assert!(p.rim.len() >= 30, "{name}: {} rim vertices", p.rim.len());
        assert!(
            lo > 0.13 && hi < 0.15 && hi - lo < 0.01,
            "{name}: radii {lo}..{hi} cm"
        );
        let off_z = p.axis[2].clamp(-1.0, 1.0).acos().to_degrees();
        assert!((4.0..10.0).contains(&off_z), "{name}: axis {off_z}° off +z");
    }
}

/// ICT's pupil is a hole through the iris: the ray through its centre meets nothing until
/// the inside of the eyeball, so the pupils are labelled as openings. With open eyes both
/// are seen (they used to be hidden, judged by that far hit); with the lids closed
/// (eyeBlink at 1), the lids hide them though they stay in the frame, and the pupils'
/// pixels are the lids' skin.
#[test]
fn pupils_are_seen_through_open_eyes_and_hidden_by_closed_lids() {
    if skip() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    write_scene(tmp.path(), "open", 0, "studio", 128);
    let blink = json!({"eyeBlink_L": 1.0, "eyeBlink_R": 1.0});
    write_scene_with(tmp.path(), "closed", 0, "studio", 128, blink);
    let out = tmp.path().join("out");
    let o = facegen(
        &tmp.path().join("scenes"),
        &out,
        &["--samples", "1", "--subdivision-levels", "2"],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for (scene, open) in [("open", true), ("closed", false)] {
        let ann = read(&out.join(scene).join("annotation.json"));
        let seg = image::open(out.join(scene).join("segmentation.png"))
            .unwrap()
            .into_luma8();
        for (pupil, eye_class) in [("pupil_r", 3), ("pupil_l", 4)] {
            let lm = landmark(&ann, pupil);
            let px = lm["pixel"].as_array().unwrap();
            let (x, y) = (px[0].as_f64().unwrap(), px[1].as_f64().unwrap());
            assert!(
                (0.0..128.0).contains(&x) && (0.0..128.0).contains(&y),
                "{scene}: {lm}"
            );
            assert_eq!(
                lm["visible"].as_bool(),
                Some(open),
                "{scene}: {pupil} should be {}: {lm}",
                if open { "visible" } else { "hidden" }
            );
            // The pixel shows the eye through open lids, the lid's skin (class 1) over
            // closed ones.
            let class = seg.get_pixel(x as u32, y as u32)[0];
            assert_eq!(class, if open { eye_class } else { 1 }, "{scene}: {pupil}");
        }
    }
}

/// Pixels of class `class` in the rows `rows` and columns `cols` of a segmentation.
fn count_class(
    seg: &image::GrayImage,
    class: u8,
    rows: std::ops::Range<u32>,
    cols: std::ops::Range<u32>,
) -> usize {
    rows.flat_map(|y| cols.clone().map(move |x| (x, y)))
        .filter(|&(x, y)| seg.get_pixel(x, y)[0] == class)
        .count()
}

#[test]
fn strand_hair_gets_hair_and_beard_classes() {
    if skip() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    // The starter grooms, written by facegen sample (a quarter of the strands, thicker).
    let lib = tmp.path().join("lib");
    let o = Command::new(env!("CARGO_BIN_EXE_facegen"))
        .args([
            "sample",
            "--count",
            "1",
            "--no-meshes",
            "--hair-density",
            "0.25",
        ])
        .arg("--model")
        .arg(model())
        .arg("--hdri-dir")
        .arg(facefit_testdata::shared_dir().join("hdri"))
        .arg("--out")
        .arg(&lib)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let spec_path = write_scene(tmp.path(), "hairy", 0, "studio", 96);
    let mut spec = read(&spec_path);
    let groom = |id: &str, mirrored: bool| {
        json!({"id": id, "path": lib.join(format!("grooms/{id}.json")).display().to_string(),
               "mirrored": mirrored})
    };
    spec["assets"]["scalp"] = groom("short_hair", false);
    spec["assets"]["beard"] = groom("beard", true);
    spec["assets"]["eyebrows"] = groom("eyebrows", false);
    spec["assets"]["eyelashes"] = groom("eyelashes", true);
    // Step back to 60 cm and aim higher, so the top of the head is in the frame.
    spec["camera"]["distance_cm"] = json!(60.0);
    spec["camera"]["position_cm"] = json!([0.0, 4.0, 60.0]);
    spec["camera"]["target_cm"] = json!([0.0, 4.0, 0.0]);
    spec["camera"]["world_to_camera_translation_cm"] = json!([0.0, 4.0, 60.0]);
    spec["assets"]["hair_colour"] =
        json!({"melanin": 0.9, "melanin_redness": 0.1, "grey_fraction": 0.3});
    std::fs::write(&spec_path, spec.to_string()).unwrap();
    let out = tmp.path().join("out");
    let o = facegen(
        &tmp.path().join("scenes"),
        &out,
        &["--samples", "1", "--subdivision-levels", "1"],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let ann = read(&out.join("hairy/annotation.json"));
    validate("annotation.schema.json", &out.join("hairy/annotation.json"));
    let hair = ann["hair"].as_array().unwrap();
    assert_eq!(hair.len(), 4, "{hair:?}");
    // The eyelash strands replace ICT's cards and carry the eyelashes class.
    assert_eq!(hair[3]["region"], json!("eyelashes"), "{hair:?}");
    assert_eq!(hair[3]["segmentation_class"], json!(12), "{hair:?}");
    // The compact description of each groom: its strands' mean length (the starter
    // eyelashes are 0.3–1 cm, the short scalp hair longer) and melanin as rendered (the
    // eyelashes darkened 80% of the way to 1).
    let length = |i: usize| hair[i]["mean_length_cm"].as_f64().unwrap();
    assert!((0.3..1.0).contains(&length(3)), "{hair:?}");
    assert!(length(0) > length(3), "{hair:?}");
    let melanin = |i: usize| hair[i]["melanin"].as_f64().unwrap();
    assert!(
        (melanin(0) - 0.9).abs() < 1e-12 && (melanin(3) - 0.98).abs() < 1e-12,
        "{hair:?}"
    );
    assert_eq!(hair[0]["melanin_redness"], json!(0.1));
    let grey = hair[0]["n_grey_strands"].as_f64().unwrap() / hair[0]["n_strands"].as_f64().unwrap();
    assert!((grey - 0.3).abs() < 0.05, "grey fraction {grey}");
    let seg = image::open(out.join("hairy/segmentation.png"))
        .unwrap()
        .into_luma8();
    let px = |name: &str| -> [u32; 2] {
        let lm = ann["landmarks"]
            .as_array()
            .unwrap()
            .iter()
            .find(|l| l["name"] == name)
            .unwrap();
        let p = lm["pixel"].as_array().unwrap();
        [p[0].as_f64().unwrap() as u32, p[1].as_f64().unwrap() as u32]
    };
    // Scalp hair (class 10) above the forehead: rows above the brows by a quarter of the
    // brow-to-chin height (the hairline), between the outer brow ends.
    let (brow, chin) = (px("lm19")[1].min(px("lm24")[1]), px("lm08")[1]);
    let top = brow.saturating_sub((chin - brow) / 4);
    let hair_px = count_class(&seg, 10, 0..top, px("lm17")[0]..px("lm26")[0]);
    assert!(
        hair_px >= 20,
        "only {hair_px} hair pixels above the forehead"
    );
    // Beard (class 11) on the chin: between the mouth corners, below the lower lip.
    let beard_px = count_class(
        &seg,
        11,
        px("lm57")[1] + 1..(chin + 1).min(seg.height()),
        px("lm48")[0]..px("lm54")[0],
    );
    assert!(beard_px >= 5, "only {beard_px} beard pixels on the chin");
    // The strands files are temporary.
    let leftovers: Vec<_> = std::fs::read_dir(out.join("hairy"))
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains(".hair-"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

#[test]
fn bad_groom_is_a_failed_scene_naming_file_and_field() {
    if skip() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let spec_path = write_scene(tmp.path(), "bad", 0, "studio", 64);
    let bad = tmp.path().join("bad_groom.json");
    std::fs::write(
        &bad,
        json!({"version": 1, "name": "bad", "region": "scalp", "n_vertices": 26719,
               "n_faces": 26384, "points_per_strand": 2, "root_radius_cm": 0.01,
               "tip_radius_cm": 0.01, "root_face": [0], "root_uv": [[0.5, 2.0]],
               "points": [[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]]})
        .to_string(),
    )
    .unwrap();
    let mut spec = read(&spec_path);
    spec["assets"]["scalp"] =
        json!({"id": "bad", "path": bad.display().to_string(), "mirrored": false});
    std::fs::write(&spec_path, spec.to_string()).unwrap();
    let out = tmp.path().join("out");
    let o = facegen(&tmp.path().join("scenes"), &out, &["--preview"]);
    assert!(!o.status.success());
    let log = render_logs(&out);
    let stderr = log;
    assert!(
        stderr.contains("bad_groom.json")
            && stderr.contains("root_uv[0]")
            && stderr.contains("assets.scalp"),
        "{stderr}"
    );
}

/// Whether Blender's Cycles finds a CUDA device on this machine (as `facegen render` asks).
fn has_cuda() -> bool {
    let script = facefit_testdata::workspace_root().join("scripts/render.py");
    let out = Command::new(venv_python())
        .arg(script)
        .args(["--", "--devices", "CUDA"])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text
        .lines()
        .find_map(|l| l.strip_prefix("@result "))
        .expect("a device list");
    let v: Value = serde_json::from_str(line).unwrap();
    !v["devices"].as_array().unwrap().is_empty()
}

/// `--device cuda` where Blender finds no CUDA device: refused once, naming the flag,
/// before any scene starts or any output is written.
#[test]
fn a_missing_gpu_is_refused_before_any_scene() {
    if skip() || has_cuda() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    write_scene(tmp.path(), "a", 0, "studio", 64);
    let out = tmp.path().join("out");
    let o = facegen(&tmp.path().join("scenes"), &out, &["--device", "cuda"]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        stderr.contains("--device cuda: Blender's Cycles finds no CUDA device"),
        "{stderr}"
    );
    assert!(
        !out.exists(),
        "output written for a device that is not there"
    );
}

#[test]
fn resumes_and_isolates_failures() {
    if skip() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let scenes = tmp.path().join("scenes");
    let out = tmp.path().join("out");
    // One scene rendered before the batch: it must not be rendered again.
    write_scene(tmp.path(), "a", 0, "studio", 64);
    let flags = ["--preview", "--subdivision-levels", "1"];
    let o = facegen(&scenes, &out, &flags);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let a_done = std::fs::read_to_string(out.join("a/annotation.json")).unwrap();
    let b = write_scene(tmp.path(), "b", 1, "forest", 64);
    write_scene(tmp.path(), "c_missing_hdri", 2, "no_such_hdri", 64);
    write_scene(tmp.path(), "d_bad_mesh", 3, "studio", 64);
    // A mesh that does not match the model: one triangle.
    std::fs::write(
        tmp.path().join("scenes/d_bad_mesh.ply"),
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty double x\nproperty double y\nproperty double z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n",
    )
    .unwrap();
    // A spec that asks for a GPU: where there is none, that scene alone fails, without a
    // folder of its own.
    let gpu = write_scene(tmp.path(), "e_gpu", 4, "studio", 64);
    let mut spec = read(&gpu);
    spec["render"]["device"] = json!("gpu");
    std::fs::write(&gpu, spec.to_string()).unwrap();
    // A spec without its mesh is posed from its parameters; a mesh that is not the spec's
    // parameters, and a panorama path that is a folder, fail their scenes.
    write_scene(tmp.path(), "f_no_mesh", 5, "studio", 64);
    std::fs::remove_file(scenes.join("f_no_mesh.ply")).unwrap();
    let g = write_scene(tmp.path(), "g_other_mesh", 6, "studio", 64);
    let mut spec = read(&g);
    spec["identity"] = json!([0.5]);
    std::fs::write(&g, spec.to_string()).unwrap();
    let h = write_scene(tmp.path(), "h_hdri_folder", 7, "studio", 64);
    let mut spec = read(&h);
    spec["illumination"]["hdri_path"] = json!(tmp.path().display().to_string());
    std::fs::write(&h, spec.to_string()).unwrap();
    let cuda = has_cuda();
    let o = facegen(
        &scenes,
        &out,
        &["--preview", "--subdivision-levels", "1", "--workers", "2"],
    );
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    let (rendered, failed) = if cuda { (3, 4) } else { (2, 5) };
    assert!(
        stderr.contains(&format!("{failed} scene(s) failed")),
        "{stderr}"
    );
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        stdout.contains(&format!(
            "rendered {rendered}, already done 1, failed {failed}"
        )),
        "{stdout}"
    );
    assert_eq!(out.join("e_gpu").exists(), cuda);
    assert_eq!(
        std::fs::read_to_string(out.join("a/annotation.json")).unwrap(),
        a_done
    );
    assert!(out.join("b/annotation.json").is_file());
    let logs = render_logs(&out);
    assert!(logs.contains("HDRI 'no_such_hdri' not found"), "{logs}");
    assert!(logs.contains("does not match the model"), "{logs}");
    assert!(
        logs.contains("g_other_mesh.ply: the mesh is not the spec's identity, expression and pose"),
        "{logs}"
    );
    assert!(
        logs.contains("illumination.hdri_path") && logs.contains("is not a file"),
        "{logs}"
    );
    assert!(out.join("f_no_mesh/annotation.json").is_file());
    assert!(!out.join("f_no_mesh/.mesh.tmp.ply").exists());
    if !cuda {
        assert!(
            logs.contains(
                "e_gpu.json: render.device \\\"gpu\\\": Blender's Cycles finds no CUDA device"
            ),
            "{logs}"
        );
    }
    // The bad mesh is named once in its failure, not once per layer of the error.
    let bad_mesh = logs
        .lines()
        .find(|l| l.contains("\"failed\"") && l.contains("d_bad_mesh"))
        .unwrap();
    assert_eq!(bad_mesh.matches("d_bad_mesh.ply").count(), 1, "{bad_mesh}");
    // Re-run: nothing left but the bad scenes.
    let o = facegen(&scenes, &out, &flags);
    let done = 1 + rendered;
    assert!(
        String::from_utf8_lossy(&o.stdout)
            .contains(&format!("rendered 0, already done {done}, failed {failed}")),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
    // A spec that changed since its render (sampled again, say) is rendered again, and
    // so is every scene under other flags; the others stay done.
    let mut spec = read(&b);
    spec["illumination"]["intensity"] = json!(1.5);
    std::fs::write(&b, spec.to_string()).unwrap();
    let o = facegen(&scenes, &out, &flags);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        stdout.contains("1 scene(s)")
            && stdout.contains("another spec or with other flags")
            && stdout.contains(&format!(
                "rendered 1, already done {}, failed {failed}",
                done - 1
            )),
        "{stdout}"
    );
    assert_eq!(
        read(&out.join("b/annotation.json"))["scene_parameters"],
        spec
    );
    assert_eq!(
        std::fs::read_to_string(out.join("a/annotation.json")).unwrap(),
        a_done
    );
}

#[test]
fn missing_venv_says_what_to_run() {
    let tmp = tempfile::tempdir().unwrap();
    std::fs::write(tmp.path().join("000000.json"), "{}").unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_facegen"))
        .args(["render", "--scenes"])
        .arg(tmp.path())
        .arg("--out")
        .arg(tmp.path().join("out"))
        .args(["--python", "/nonexistent/python"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("run scripts/setup-render.sh"));
}

#[test]
fn a_folder_without_scenes_is_refused_naming_it() {
    let tmp = tempfile::tempdir().unwrap();
    let scenes = tmp.path().join("nothing-here");
    std::fs::create_dir_all(&scenes).unwrap();
    // A hidden file is no scene (macOS leaves `._NAME` beside each file it copies).
    std::fs::write(scenes.join("._000000.json"), b"\x00\x05\x16\x07").unwrap();
    let out = tmp.path().join("out");
    let o = Command::new(env!("CARGO_BIN_EXE_facegen"))
        .args(["render", "--scenes"])
        .arg(&scenes)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(
        err.contains("nothing-here") && err.contains("no scene specs"),
        "{err}"
    );
    assert!(!out.exists(), "an output folder was made for no scenes");
    // Counts that cannot run (zero workers used to wait forever) or would not fit in
    // memory, refused by name before anything starts.
    for (flag, value) in [
        ("--workers", "0"),
        ("--samples", "0"),
        ("--resolution", "0"),
        ("--shard-count", "0"),
        ("--subdivision-levels", "6"),
    ] {
        let o = Command::new(env!("CARGO_BIN_EXE_facegen"))
            .args(["render", "--scenes"])
            .arg(&scenes)
            .arg("--out")
            .arg(&out)
            .args([flag, value])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(flag), "{flag}: {err}");
        assert!(!out.exists(), "{flag}");
    }
    // A --model that cannot be read: said once, before any scene starts.
    let one = tmp.path().join("one-scene");
    std::fs::create_dir_all(&one).unwrap();
    std::fs::write(one.join("000000.json"), "{}").unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_facegen"))
        .args(["render", "--scenes"])
        .arg(&one)
        .arg("--out")
        .arg(&out)
        .arg("--model")
        .arg(tmp.path().join("no-model.npz"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("--model") && err.contains("no-model.npz"),
        "{err}"
    );
    assert!(!out.exists());
}

#[test]
fn sampled_scenes_render_end_to_end() {
    if skip() {
        return;
    }
    // facegen sample → facegen render: specs, meshes, images and labels, all schema-valid.
    let tmp = tempfile::tempdir().unwrap();
    let scenes = tmp.path().join("scenes");
    let hdri = facefit_testdata::shared_dir().join("hdri");
    let o = Command::new(env!("CARGO_BIN_EXE_facegen"))
        .args(["sample", "--count", "2", "--seed", "5"])
        .arg("--model")
        .arg(model())
        .arg("--hdri-dir")
        .arg(&hdri)
        .arg("--out")
        .arg(&scenes)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = tmp.path().join("out");
    let o = facegen(&scenes, &out, &["--preview", "--subdivision-levels", "1"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for i in 0..2 {
        let name = format!("{i:06}");
        validate("scene.schema.json", &scenes.join(format!("{name}.json")));
        let ann = out.join(&name).join("annotation.json");
        validate("annotation.schema.json", &ann);
        let ann = read(&ann);
        assert_eq!(ann["landmarks"].as_array().unwrap().len(), 70);
        let visible = ann["landmarks"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|l| l["visible"] == json!(true))
            .count();
        assert!(
            visible >= 10,
            "scene {name}: only {visible} visible landmarks"
        );
    }
}

/// A spec's diffuse texture is mapped through the model's UVs: with a red/green checker
/// in UV space, the rendered colour at each visible landmark is the checker cell of that
/// landmark vertex's UV. Displacement and roughness maps given in the spec render too.
#[test]
fn diffuse_texture_follows_the_model_uvs() {
    if skip() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let spec_path = write_scene(tmp.path(), "t", 0, "studio", 128);
    let cells = 4.0;
    let cell = |u: f64, v: f64| ((u * cells).floor() as i64 + (v * cells).floor() as i64) % 2;
    let n = 256u32;
    let checker = image::RgbImage::from_fn(n, n, |x, y| {
        // PNG rows run top-down; v runs bottom-up.
        let (u, v) = (
            (f64::from(x) + 0.5) / f64::from(n),
            1.0 - (f64::from(y) + 0.5) / f64::from(n),
        );
        if cell(u, v) == 0 {
            image::Rgb([230, 20, 20])
        } else {
            image::Rgb([20, 230, 20])
        }
    });
    let tex = tmp.path().join("checker.png");
    checker.save(&tex).unwrap();
    let grey = tmp.path().join("grey.png");
    image::RgbImage::from_pixel(16, 16, image::Rgb([128, 128, 128]))
        .save(&grey)
        .unwrap();
    let mut spec = read(&spec_path);
    spec["assets"]["texture"] = json!({"id": "checker", "diffuse": tex.display().to_string(),
        "displacement_coarse": grey.display().to_string(),
        "displacement_fine": grey.display().to_string(),
        "roughness": grey.display().to_string()});
    std::fs::write(&spec_path, spec.to_string()).unwrap();
    let out = tmp.path().join("out");
    let o = facegen(
        &tmp.path().join("scenes"),
        &out,
        &["--samples", "4", "--subdivision-levels", "1"],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let img = image::open(out.join("t/image.png")).unwrap().to_rgb8();
    let ann = read(&out.join("t/annotation.json"));
    // The annotation's skin albedo is the checker's mean in linear RGB: half its cells
    // (230, 20, 20), half (20, 230, 20).
    let linear = |c: f64| {
        let c = c / 255.0;
        if c <= 0.04045 {
            c / 12.92
        } else {
            ((c + 0.055) / 1.055).powf(2.4)
        }
    };
    let want = [
        (linear(230.0) + linear(20.0)) / 2.0,
        (linear(230.0) + linear(20.0)) / 2.0,
        linear(20.0),
    ];
    let albedo: Vec<f64> =
        serde_json::from_value(ann["appearance"]["skin_albedo"].clone()).unwrap();
    for k in 0..3 {
        assert!((albedo[k] - want[k]).abs() < 1e-3, "{albedo:?} vs {want:?}");
    }
    let m = facefit_model::file::load(model()).unwrap();
    let t = &m.topology;
    let (mut agree, mut judged) = (0, 0);
    for (i, lm) in ann["landmarks"]
        .as_array()
        .unwrap()
        .iter()
        .take(68)
        .enumerate()
    {
        if !lm["visible"].as_bool().unwrap() {
            continue;
        }
        let v = m.landmarks[i];
        let c = t.face_vertices.iter().position(|&x| x == v).unwrap();
        let [u, w] = t.uvs[t.face_uvs[c] as usize];
        // Skip landmarks within 0.03 of a cell border (SSS and the subdivided surface blur it).
        let near = |x: f64| ((x * cells) - (x * cells).round()).abs() < 0.03 * cells;
        if near(u) || near(w) {
            continue;
        }
        let px = lm["pixel"].as_array().unwrap();
        let p = img.get_pixel(
            px[0].as_f64().unwrap() as u32,
            px[1].as_f64().unwrap() as u32,
        );
        let red = p[0] > p[1];
        judged += 1;
        agree += usize::from(red == (cell(u, w) == 0));
    }
    assert!(
        judged >= 10,
        "only {judged} landmarks away from cell borders"
    );
    assert!(
        agree * 10 >= judged * 8,
        "texture colour matches the UV cell at {agree} of {judged} landmarks"
    );
}

/// The annotation's lighting coefficients are of the sky Blender renders: with the face
/// out of view, every pixel of the combined pass is the HDRI along that pixel's ray, turned
/// and scaled as the spec says, and `facefit_sampler::Panorama::radiance` (which the
/// coefficients integrate) reads the same values; with the turn reversed it does not. The
/// camera-frame coefficients light a normal as the model-frame ones light it in the model.
#[test]
fn lighting_coefficients_follow_the_rendered_sky() {
    if skip() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let width = 48u32;
    for (name, hdri, rotation, intensity) in [("a", "studio", 0.3, 1.0), ("b", "sunset", 2.5, 1.7)]
    {
        let spec_path = write_scene(tmp.path(), name, 0, hdri, width);
        let mut spec = read(&spec_path);
        // The face 1 m to the side: only sky in the frame.
        spec["camera"]["world_to_camera_translation_cm"] = json!([100.0, 2.0, 45.0]);
        spec["illumination"]["rotation_rad"] = json!(rotation);
        spec["illumination"]["intensity"] = json!(intensity);
        std::fs::write(&spec_path, spec.to_string()).unwrap();
    }
    let out = tmp.path().join("out");
    let o = facegen(
        &tmp.path().join("scenes"),
        &out,
        &["--samples", "4", "--subdivision-levels", "0"],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let hdri_dir = facefit_testdata::workspace_root().join("../shared/hdri");
    for name in ["a", "b"] {
        let ann = read(&out.join(name).join("annotation.json"));
        validate(
            "annotation.schema.json",
            &out.join(name).join("annotation.json"),
        );
        let sp = &ann["scene_parameters"];
        let hdri = sp["illumination"]["hdri_id"].as_str().unwrap();
        let rot = sp["illumination"]["rotation_rad"].as_f64().unwrap();
        let gain = sp["illumination"]["intensity"].as_f64().unwrap();
        let pano =
            facefit_cli::cmd::render::read_panorama(&hdri_dir.join(format!("{hdri}.hdr"))).unwrap();
        let r: Vec<Vec<f64>> =
            serde_json::from_value(sp["camera"]["world_to_camera_rotation"].clone()).unwrap();
        let k: Vec<Vec<f64>> =
            serde_json::from_value(ann["camera"]["intrinsics_px"].clone()).unwrap();
        let (ch, [w, h]) = read_exr_channels(&out.join(name).join("passes.exr")).unwrap();
        let rgb = ["Combined.R", "Combined.G", "Combined.B"].map(|c| channel(&ch, c).unwrap());
        // Relative error of each pixel against the lookup at its centre ray, for the
        // spec's turn and for the reversed one.
        let mut errors = [Vec::new(), Vec::new()];
        for y in 0..h {
            for x in 0..w {
                let c = [
                    (x as f64 + 0.5 - k[0][2]) / k[0][0],
                    (y as f64 + 0.5 - k[1][2]) / k[1][1],
                    1.0,
                ];
                // Model direction = Rᵀ·(camera direction).
                let m: [f64; 3] =
                    std::array::from_fn(|a| (0..3).map(|b| r[b][a] * c[b]).sum::<f64>());
                let got: Vec<f64> = rgb.iter().map(|ch| f64::from(ch[y * w + x])).collect();
                for (e, turn) in errors.iter_mut().zip([rot, -rot]) {
                    let want = pano.radiance(m, turn).map(|v| v * gain);
                    let norm = want.iter().sum::<f64>().max(1e-6);
                    e.push((0..3).map(|i| (got[i] - want[i]).abs()).sum::<f64>() / norm);
                }
            }
        }
        let median = |v: &mut Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        let (right, reversed) = (median(&mut errors[0]), median(&mut errors[1]));
        // Measured: 0.3% and 2.7% (4 samples of a jittered pixel), reversed 23% and 88%.
        assert!(
            right < 0.05,
            "{name}: median relative error {right} (reversed {reversed})"
        );
        assert!(
            reversed > 5.0 * right,
            "{name}: {right} vs reversed turn {reversed}"
        );

        // The two frames' coefficients light corresponding normals alike.
        let sh = |f: &str| -> facefit_sampler::Sh2 {
            serde_json::from_value(ann["illumination_sh2"][f].clone()).unwrap()
        };
        let (model, camera) = (sh("model"), sh("camera"));
        assert!(model[0][0] > 0.0, "{model:?}");
        for n in [[0.0, 1.0, 0.0], [0.6, 0.0, 0.8], [-0.36, -0.48, 0.8]] {
            let rn: [f64; 3] = std::array::from_fn(|a| (0..3).map(|b| r[a][b] * n[b]).sum());
            let (e_model, e_camera) = (
                facefit_sampler::irradiance(&model, n),
                facefit_sampler::irradiance(&camera, rn),
            );
            for c in 0..3 {
                assert!(
                    (e_model[c] - e_camera[c]).abs() < 1e-3 * (1.0 + e_model[c].abs()),
                    "{name}: {e_model:?} vs {e_camera:?}"
                );
            }
        }
    }
}

/// Each shared panorama reads alike from its Radiance HDR and its OpenEXR file: their
/// lighting coefficients agree within 2% of the constant term (the two files are the
/// same sky, RGBE-encoded and in half floats).
#[test]
fn hdr_and_exr_panoramas_give_the_same_lighting() {
    let dir = facefit_testdata::workspace_root().join("../shared/hdri");
    let identity = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    for name in ["studio", "sunset", "night"] {
        let read = |ext: &str| {
            facefit_cli::cmd::render::read_panorama(&dir.join(format!("{name}.{ext}")))
                .unwrap()
                .downsampled(256)
                .project_sh2(0.0, 1.0, identity)
        };
        let (hdr, exr) = (read("hdr"), read("exr"));
        for k in 0..3 {
            let scale = hdr[0][k].abs().max(1e-6);
            for l in 0..9 {
                assert!(
                    (hdr[l][k] - exr[l][k]).abs() < 0.02 * scale,
                    "{name}: coefficient {l} channel {k}: {} vs {}",
                    hdr[l][k],
                    exr[l][k]
                );
            }
        }
    }
    let e = facefit_cli::cmd::render::read_panorama(&dir.join("README.md"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("README.md"), "{e}");
}

/// `facegen lighting` gives the coefficients the annotations carry (the same panorama,
/// filtering and turn), says how well they light a diffuse sphere, draws the picture, and
/// refuses bad settings by name before reading anything.
#[test]
fn lighting_command_prints_the_annotation_coefficients() {
    let tmp = tempfile::tempdir().unwrap();
    let hdri = facefit_testdata::workspace_root().join("../shared/hdri/sunset.hdr");
    let (json_path, png) = (tmp.path().join("l.json"), tmp.path().join("l.png"));
    let o = Command::new(env!("CARGO_BIN_EXE_facegen"))
        .args([
            "lighting",
            "--rotation",
            "-1.2",
            "--intensity",
            "1.5",
            "--hdri",
        ])
        .arg(&hdri)
        .arg("--out")
        .arg(&json_path)
        .arg("--picture")
        .arg(&png)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        stdout.contains("Y2-2 xy") && stdout.contains("642 normals"),
        "{stdout}"
    );
    let v = read(&json_path);
    if !skip() {
        validate("lighting.schema.json", &json_path);
    }
    let got: facefit_sampler::Sh2 = serde_json::from_value(v["sh2"].clone()).unwrap();
    let identity = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let want = facefit_cli::cmd::render::read_panorama(&hdri)
        .unwrap()
        .project_sh2(-1.2, 1.5, identity);
    assert_eq!(got, want);
    // Nine coefficients light a diffuse surface within a few per cent of the sky itself.
    let rms = v["irradiance_rms_fraction"].as_f64().unwrap();
    assert!(rms > 0.0 && rms < 0.1, "{v}");
    // `facefit info` reads the label back: the panorama, turn and constant term.
    let o = Command::new(env!("CARGO_BIN_EXE_facefit"))
        .arg("info")
        .arg(&json_path)
        .output()
        .unwrap();
    let t = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success()
            && t.contains("(lighting label, model frame)")
            && t.contains("sunset.hdr turned -1.2 rad, × 1.5")
            && t.contains(&format!("L00 (R, G, B) {:.4}", want[0][0]))
            && t.contains(&format!("RMS {:.1}%", 100.0 * rms)),
        "{t}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert_eq!(image::image_dimensions(&png).unwrap(), (256, 256));
    for (flag, value, want) in [
        ("--intensity", "-1", "--intensity -1"),
        ("--rotation", "nan", "--rotation NaN"),
        ("--picture", "x.jpg", "name the file .png"),
    ] {
        let o = Command::new(env!("CARGO_BIN_EXE_facegen"))
            .args(["lighting", "--hdri", "/nonexistent/sky.hdr", flag, value])
            .output()
            .unwrap();
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && e.contains(want), "{flag}: {e}");
    }
    let o = Command::new(env!("CARGO_BIN_EXE_facegen"))
        .args(["lighting", "--hdri", "/nonexistent/sky.hdr"])
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && e.contains("/nonexistent/sky.hdr"),
        "{e}"
    );
}

/// A Blender worker does not outlive the process that started it (facegen interrupted by
/// Ctrl-C or SIGTERM, or killed): it notices within a second or two and exits, rather than
/// render on for nobody.
#[test]
fn a_worker_ends_with_the_process_that_started_it() {
    if skip() {
        return;
    }
    let script = facefit_testdata::workspace_root().join("scripts/render.py");
    // The worker's parent is this shell; its stdin stays open (an idle pipe).
    let mut shell = Command::new("sh")
        .arg("-c")
        .arg(format!(
            "sleep 60 | '{}' '{}' -- --worker >/dev/null 2>&1 & echo $!; wait",
            venv_python().display(),
            script.display()
        ))
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufRead::read_line(
        &mut std::io::BufReader::new(shell.stdout.take().unwrap()),
        &mut line,
    )
    .unwrap();
    let pid: u32 = line.trim().parse().unwrap();
    let alive = |pid: u32| {
        std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|s| {
            !s.rsplit(')')
                .next()
                .unwrap_or("")
                .trim_start()
                .starts_with('Z')
        })
    };
    // Killed while Blender is still loading, and again once it waits for jobs.
    std::thread::sleep(std::time::Duration::from_secs(2));
    assert!(alive(pid), "the worker did not start");
    shell.kill().unwrap();
    shell.wait().unwrap();
    let t = std::time::Instant::now();
    while alive(pid) && t.elapsed().as_secs() < 30 {
        std::thread::sleep(std::time::Duration::from_millis(200));
    }
    assert!(
        !alive(pid),
        "the worker outlived its parent by {:.1} s",
        t.elapsed().as_secs_f64()
    );
}

/// A worker that dies fails its scene with its exit status and the last lines of its
/// stderr, which say why (here an interpreter without Blender's module).
#[test]
fn a_dead_worker_says_why() {
    let tmp = tempfile::tempdir().unwrap();
    let scenes = tmp.path().join("scenes");
    let o = Command::new(env!("CARGO_BIN_EXE_facegen"))
        .args(["sample", "--model"])
        .arg(facefit_testdata::workspace_root().join("assets/ict-lite.npz"))
        .arg("--hdri-dir")
        .arg(facefit_testdata::shared_dir().join("hdri"))
        .args(["--count", "1", "--hair-density", "0.05", "--out"])
        .arg(&scenes)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let python = tmp.path().join("python");
    std::fs::write(
        &python,
        "#!/bin/sh\necho 'ModuleNotFoundError: No module named bpy' >&2\nexit 7\n",
    )
    .unwrap();
    std::fs::set_permissions(&python, std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
    let out = tmp.path().join("out");
    let o = Command::new(env!("CARGO_BIN_EXE_facegen"))
        .args(["render", "--preview", "--scenes"])
        .arg(&scenes)
        .arg("--out")
        .arg(&out)
        .arg("--python")
        .arg(&python)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let log = render_logs(&out);
    assert!(
        log.contains("exit status: 7") && log.contains("No module named bpy"),
        "{log}"
    );
}

/// `$FACEFIT_ROOT` moves every `<repo>` default (here the interpreter) to another folder.
#[test]
fn facefit_root_names_where_the_defaults_are() {
    let tmp = tempfile::tempdir().unwrap();
    std::fs::write(tmp.path().join("000000.json"), "{}").unwrap();
    let root = tmp.path().join("elsewhere");
    let o = Command::new(env!("CARGO_BIN_EXE_facegen"))
        .args(["render", "--scenes"])
        .arg(tmp.path())
        .arg("--out")
        .arg(tmp.path().join("out"))
        .env("FACEFIT_ROOT", &root)
        .env_remove("FACEFIT_BLENDER_PYTHON")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        err.contains(&format!("{}/.venv/bin/python", root.display())),
        "{err}"
    );
}

/// A Radiance HDR file of `w × h` pixels, each the RGBE bytes `rgbe` (flat, uncompressed
/// scanlines).
fn write_uniform_hdr(path: &Path, w: usize, h: usize, rgbe: [u8; 4]) {
    let mut bytes = format!("#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y {h} +X {w}\n").into_bytes();
    for _ in 0..w * h {
        bytes.extend(rgbe);
    }
    std::fs::write(path, bytes).unwrap();
}

/// `facegen lighting` projects even a 2 × 1 panorama exactly: a uniform sky of 1 has
/// `Y00 = 2√π` (the midpoint quadrature gave 5.5683) and no other term, and its
/// irradiance check says so.
#[test]
fn lighting_command_is_exact_for_a_coarse_uniform_sky() {
    let tmp = tempfile::tempdir().unwrap();
    let (hdri, json_path) = (tmp.path().join("one.hdr"), tmp.path().join("one.json"));
    // Mantissa 128, exponent 129: 128 · 2^(129 − 136) = 1.
    write_uniform_hdr(&hdri, 2, 1, [128, 128, 128, 129]);
    let o = Command::new(env!("CARGO_BIN_EXE_facegen"))
        .args(["lighting", "--hdri"])
        .arg(&hdri)
        .arg("--out")
        .arg(&json_path)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let label = read(&json_path);
    let sh: facefit_sampler::Sh2 = serde_json::from_value(label["sh2"].clone()).unwrap();
    let want = 2.0 * std::f64::consts::PI.sqrt();
    for k in 0..3 {
        assert!((sh[0][k] - want).abs() < 1e-12 * want, "{sh:?}");
        for row in &sh[1..] {
            assert!(row[k].abs() < 1e-12 * want, "{sh:?}");
        }
    }
    // Exact coefficients light a diffuse sphere exactly, and the check says so within its
    // own quadrature (7e-5 at 128 × 64), rather than measuring the two pixels' sampling
    // (it read RMS 29%, worst 50%).
    for field in ["irradiance_rms_fraction", "irradiance_worst_fraction"] {
        let v = label[field].as_f64().unwrap();
        assert!(v < 1e-3, "{field} {v}");
    }
}

/// An intensity that overflows the panorama's radiance (a valid file of 1.06e37 everywhere,
/// × 1e300; and × 1e271, where the radiance stays finite but its coefficients would not) is
/// refused naming the file and the intensity, before anything is printed or written; the
/// same file at intensity 1 is lit as usual.
#[test]
fn lighting_command_refuses_lighting_that_is_not_finite() {
    let tmp = tempfile::tempdir().unwrap();
    let hdri = tmp.path().join("huge.hdr");
    // 128 · 2^(252 − 136) = 2^123 ≈ 1.06e37.
    write_uniform_hdr(&hdri, 16, 8, [128, 128, 128, 252]);
    let (json_path, png) = (tmp.path().join("l.json"), tmp.path().join("l.png"));
    let run = |intensity: &str| {
        Command::new(env!("CARGO_BIN_EXE_facegen"))
            .args(["lighting", "--intensity", intensity, "--hdri"])
            .arg(&hdri)
            .arg("--out")
            .arg(&json_path)
            .arg("--picture")
            .arg(&png)
            .output()
            .unwrap()
    };
    for intensity in ["1e300", "1e271"] {
        let o = run(intensity);
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{intensity}: {e}");
        assert!(
            e.contains(&hdri.display().to_string())
                && e.contains(&format!("--intensity {intensity}"))
                && e.contains("not finite"),
            "{e}"
        );
        // Refused before anything is printed or written.
        assert!(
            o.stdout.is_empty(),
            "{}",
            String::from_utf8_lossy(&o.stdout)
        );
        assert!(
            !json_path.exists() && !png.exists(),
            "{intensity}: wrote output"
        );
    }
    let o = run("1");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let sh: facefit_sampler::Sh2 = serde_json::from_value(read(&json_path)["sh2"].clone()).unwrap();
    let want = 2.0 * std::f64::consts::PI.sqrt() * 2f64.powi(123);
    assert!((sh[0][0] - want).abs() < 1e-9 * want, "{sh:?}");
}

/// Bad panorama files are refused with a message that names the file, says what is wrong
/// and what was expected (and says it once): empty, truncated, a header too large, the
/// wrong kind of file, not 2:1, and a folder.
#[test]
fn lighting_command_names_what_is_wrong_with_a_bad_panorama() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let header =
        |w: usize, h: usize| format!("#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y {h} +X {w}\n");
    let studio_exr = std::fs::read(facefit_testdata::shared_dir().join("hdri/studio.exr")).unwrap();
    let png_bytes = {
        let mut b = Vec::new();
        image::RgbImage::new(4, 2)
            .write_to(&mut std::io::Cursor::new(&mut b), image::ImageFormat::Png)
            .unwrap();
        b
    };
    let mut truncated_hdr = header(8, 4).into_bytes();
    truncated_hdr.extend([128u8, 128, 128, 129].repeat(10));
    let cases: Vec<(&str, Vec<u8>, Vec<&str>)> = vec![
        ("empty.hdr", vec![], vec!["empty (0 bytes)", "Radiance HDR"]),
        (
            "header_only.hdr",
            header(8, 4).into_bytes(),
            vec!["truncated", "8 × 4 pixels", "pixel data ends early"],
        ),
        (
            "truncated.hdr",
            truncated_hdr,
            vec!["truncated", "8 × 4 pixels", "85 bytes"],
        ),
        (
            "huge.hdr",
            header(99_999_999, 99_999_999).into_bytes(),
            vec!["99999999 × 99999999 pixels", "too large", "16384 × 8192"],
        ),
        (
            "picture.hdr",
            png_bytes.clone(),
            vec!["not a Radiance HDR file", "'#?RADIANCE'", "a PNG file"],
        ),
        (
            "wide.hdr",
            [
                header(4000, 2).into_bytes(),
                [128u8, 128, 128, 129].repeat(8000),
            ]
            .concat(),
            vec!["4000 × 2 pixels", "not an equirectangular panorama", "2:1"],
        ),
        ("empty.exr", vec![], vec!["empty (0 bytes)", "OpenEXR"]),
        (
            "truncated.exr",
            studio_exr[..studio_exr.len() / 2].to_vec(),
            vec!["truncated", "1024 × 512 pixels", "pixel data ends early"],
        ),
        (
            "header.exr",
            studio_exr[..300].to_vec(),
            vec!["truncated", "OpenEXR header"],
        ),
        (
            "picture.exr",
            png_bytes,
            vec!["not an OpenEXR file", "a PNG file"],
        ),
        (
            "folder.hdr",
            vec![],
            vec!["a folder, not a panorama", "facegen sample --hdri-dir"],
        ),
    ];
    for (name, bytes, want) in cases {
        let path = dir.join(name);
        if name == "folder.hdr" {
            std::fs::create_dir(&path).unwrap();
        } else {
            std::fs::write(&path, bytes).unwrap();
        }
        let o = Command::new(env!("CARGO_BIN_EXE_facegen"))
            .args(["lighting", "--hdri"])
            .arg(&path)
            .output()
            .unwrap();
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{name}: {e}");
        assert!(
            e.contains(&format!("HDRI {}", path.display())),
            "{name}: {e}"
        );
        for w in want {
            assert!(e.contains(w), "{name}: no '{w}' in {e}");
        }
        // Each cause once, not the decoder's words repeated through the error chain.
        let line = e.trim().trim_start_matches("error: ");
        let words: Vec<&str> = line.split(": ").collect();
        for (i, a) in words.iter().enumerate() {
            assert!(!words[i + 1..].contains(a), "{name}: repeated '{a}' in {e}");
        }
    }
}

/// `facegen lighting` checks where it will write before any work, and writes its picture
/// and its coefficients both or neither.
#[test]
fn lighting_command_checks_its_outputs_first() {
    let tmp = tempfile::tempdir().unwrap();
    let picture = tmp.path().join("sky.png");
    let o = Command::new(env!("CARGO_BIN_EXE_facegen"))
        .args(["lighting", "--hdri"])
        .arg(facefit_testdata::shared_dir().join("hdri/studio.hdr"))
        .arg("--out")
        .arg(tmp.path().join("no/such/folder/sky.json"))
        .arg("--picture")
        .arg(&picture)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("--out") && err.contains("no/such/folder"),
        "{err}"
    );
    assert!(
        !picture.exists(),
        "the picture was written for a run that failed"
    );
}

/// An OpenEXR panorama holding negative radiance beyond compression noise (one pixel at
/// −5 in a sky of 1, or a sky of −1e6 everywhere) is refused naming the file and the
/// pixel; before, it was lit with negative light (an RMS error of 10^300 % for the second).
/// A sky negative by 1e-4 of its brightest, as lossy EXRs are, is lit as before.
#[test]
fn lighting_command_refuses_negative_radiance() {
    let tmp = tempfile::tempdir().unwrap();
    let write = |name: &str, px: fn(usize, usize) -> f32| {
        let path = tmp.path().join(name);
        exr::prelude::write_rgb_file(&path, 16, 8, |x, y| {
            let v = px(x, y);
            (v, 1.0f32.max(v), 1.0f32)
        })
        .unwrap();
        path
    };
    let cases = [
        (
            write("one.exr", |x, y| if (x, y) == (3, 2) { -5.0 } else { 1.0 }),
            "pixel 3 of row 2",
        ),
        (write("all.exr", |_, _| -1e6), "pixel 0 of row 0"),
    ];
    for (path, at) in cases {
        let o = Command::new(env!("CARGO_BIN_EXE_facegen"))
            .args(["lighting", "--hdri"])
            .arg(&path)
            .output()
            .unwrap();
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{e}");
        assert!(
            e.contains(&path.display().to_string())
                && e.contains(at)
                && e.contains("negative radiance; expected values ≥ 0"),
            "{e}"
        );
    }
    let noisy = write("noisy.exr", |x, _| if x == 0 { -1e-4 } else { 1.0 });
    let o = Command::new(env!("CARGO_BIN_EXE_facegen"))
        .args(["lighting", "--hdri"])
        .arg(&noisy)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// `--out` naming the panorama itself (through another spelling of its path) or the
/// picture is refused before any work, and both files are left as they were; before, the
/// JSON was written over the panorama, or the picture over the JSON.
#[test]
fn lighting_command_refuses_to_write_over_its_panorama_or_its_picture() {
    let tmp = tempfile::tempdir().unwrap();
    let hdri = tmp.path().join("sky.hdr");
    write_uniform_hdr(&hdri, 16, 8, [128, 128, 128, 129]);
    let original = std::fs::read(&hdri).unwrap();
    let picture = tmp.path().join("sky.png");
    std::fs::write(&picture, "earlier picture").unwrap();
    let run = |out: &Path, picture: Option<&Path>| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_facegen"));
        c.args(["lighting", "--hdri"])
            .arg(&hdri)
            .arg("--out")
            .arg(out);
        if let Some(p) = picture {
            c.arg("--picture").arg(p);
        }
        c.output().unwrap()
    };
    let dotted = tmp.path().join(".").join("sky.hdr");
    // Another name for the same file: the JSON written there would replace the panorama.
    let linked = tmp.path().join("linked.json");
    std::fs::hard_link(&hdri, &linked).unwrap();
    for (out, pic, want) in [
        (&hdri, None, "is the panorama given as --hdri"),
        (&dotted, None, "is the panorama given as --hdri"),
        (&linked, None, "is the panorama given as --hdri"),
        (&picture, Some(&picture), "is also the --picture"),
    ] {
        let o = run(out, pic.map(PathBuf::as_path));
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{}: {e}", out.display());
        assert!(
            e.contains(&format!("--out {}", out.display())) && e.contains(want),
            "{e}"
        );
        assert!(
            o.stdout.is_empty(),
            "{}",
            String::from_utf8_lossy(&o.stdout)
        );
        assert_eq!(std::fs::read(&hdri).unwrap(), original);
        assert_eq!(std::fs::read(&picture).unwrap(), b"earlier picture");
    }
    let o = run(&tmp.path().join("sky.json"), Some(&picture));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// The pupil shader covers the aperture's rim and the back of the eyeball (the dark
/// interior the aperture shows), centred on the aperture's own axis, and nothing of the
/// eye's front but the rim.
#[test]
fn the_pupil_shader_is_the_aperture_and_the_eye_interior() {
    use facefit_cli::cmd::render::labels::{self, Shader};
    let m = facefit_model::file::load(model()).unwrap();
    let fl = labels::face_labels(&m);
    for iris in ["iris_r", "iris_l"] {
        let p = labels::pupil(&m, iris).unwrap();
        let joint = labels::apply(&p.eye_joint, &m.template);
        let (mut front, mut back) = (Vec::new(), 0usize);
        for f in 0..m.topology.n_faces() {
            let k = fl.face_material[f];
            if k < 0 || fl.materials[k as usize].0 != Shader::Pupil {
                continue;
            }
            let face = m.topology.face(f);
            let c = [0, 1, 2].map(|k| {
                face.iter().map(|&v| m.template[v as usize][k]).sum::<f64>() / face.len() as f64
            });
            let d = [0, 1, 2].map(|k| c[k] - joint[k]);
            let n = d.iter().map(|x| x * x).sum::<f64>().sqrt();
            if n > 2.0 {
                continue; // the other eye
            }
            let angle = ((0..3).map(|k| d[k] * p.axis[k]).sum::<f64>() / n)
                .acos()
                .to_degrees();
            if angle > 90.0 {
                back += 1;
            } else {
                front.push(angle);
            }
        }
        assert!(back > 50, "{iris}: {back} faces of the eye's interior");
        assert!(!front.is_empty(), "{iris}: no pupil faces at the front");
        let worst = front.iter().cloned().fold(0.0f64, f64::max);
        assert!(
            worst < labels::PUPIL_APERTURE_HALF_ANGLE_DEG,
            "{iris}: a pupil face {worst}° off the aperture's axis"
        );
    }
}
