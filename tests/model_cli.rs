//! End-to-end tests of `facefit import-ict`, `info`, `pose` and `subdivide` on the real
//! ICT data: outputs agree with the library, and bad input gives clear errors without
//! touching earlier outputs.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

fn facefit(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_facefit"))
        .args(args)
        .output()
        .expect("run facefit")
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// One import (K = 10) shared by the tests of this binary. Its folder is read, never
/// written: the tests run in parallel threads, so each writes into a tempdir of its own
/// (two that once wrote `posed.obj` beside the model read each other's meshes).
fn model() -> &'static (tempfile::TempDir, PathBuf) {
    static M: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    M.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("base.npz");
        let ict = facefit_testdata::ict_dir();
        let o = facefit(&[
            "import-ict",
            p(&ict),
            "--out",
            p(&out),
            "--identity-components",
            "10",
        ]);
        assert!(o.status.success(), "import-ict failed: {}", text(&o));
        let t = text(&o);
        assert!(
            t.contains("V = 26719") && t.contains("K = 10") && t.contains("E = 53"),
            "{t}"
        );
        (dir, out)
    })
}

#[test]
fn import_writes_model_report_and_picture() {
    let (dir, m) = model();
    let img = image::open(dir.path().join("base_skin.png"))
        .unwrap()
        .to_rgb8();
    assert_eq!((img.width(), img.height()), (1024, 512));
    // The picture is not blank: many non-white pixels in both views.
    let painted = |x0: u32| {
        (x0..x0 + 512)
            .flat_map(|x| (0..512).map(move |y| (x, y)))
            .filter(|&(x, y)| img.get_pixel(x, y).0 != [255; 3])
            .count()
    };
    assert!(painted(0) > 30_000 && painted(512) > 30_000);
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("base_rig.json")).unwrap())
            .unwrap();
    assert!(report["jaw_angle_deg"].as_f64().unwrap() > 5.0);
    let o = facefit(&["info", p(m)]);
    assert!(o.status.success());
    let t = text(&o);
    assert!(
        t.contains("25836 quads, 548 triangles") && t.contains("eye_l") && t.contains("jawOpen"),
        "{t}"
    );
    // A mesh: its counts and extent, the RMS distance from the centroid as computed here.
    let posed = tempfile::tempdir().unwrap();
    let mesh_path = posed.path().join("template.ply");
    let o = facefit(&["pose", "--model", p(m), "--out", p(&mesh_path)]);
    assert!(o.status.success(), "{}", text(&o));
    let mesh = facefit_mesh::read_mesh(&mesh_path).unwrap();
    let n = mesh.positions.len() as f64;
    let c: [f64; 3] = std::array::from_fn(|a| mesh.positions.iter().map(|q| q[a]).sum::<f64>() / n);
    let rms = (mesh
        .positions
        .iter()
        .map(|q| (0..3).map(|a| (q[a] - c[a]).powi(2)).sum::<f64>())
        .sum::<f64>()
        / n)
        .sqrt();
    let o = facefit(&["info", p(&mesh_path)]);
    let t = text(&o);
    assert!(
        o.status.success()
            && t.contains("(mesh)")
            && t.contains("vertices 26719, faces 26384 (25836 quads, 548 triangles, 0 other)")
            && t.contains(&format!("RMS distance from it {rms:.3}")),
        "{t}"
    );
}

#[test]
fn pose_matches_the_library_forward_pass() {
    let (_, m) = model();
    let dir = tempfile::tempdir().unwrap();
    let params = dir.path().join("p.json");
    std::fs::write(
        &params,
        r#"{"identity": [1.0, -0.5], "expression": {"jawOpen": 0.4},
            "pose": {"neck": [0.1, 0.2, 0.0], "eye_r": [0.0, 0.3, 0.0]}, "translation": [1, 2, 3]}"#,
    )
    .unwrap();
    let model = facefit_model::file::load(m).unwrap();
    let ev = facefit_model::Evaluator::<f64>::new(&model);
    let pp: facefit_model::PoseParams =
        serde_json::from_str(&std::fs::read_to_string(&params).unwrap()).unwrap();
    let want = facefit_model::forward::to_points(&ev.pose(&ev.theta(&model, &pp).unwrap()));
    for ext in ["obj", "ply"] {
        let out = dir.path().join(format!("posed.{ext}"));
        let o = facefit(&[
            "pose",
            "--model",
            p(m),
            "--params",
            p(&params),
            "--out",
            p(&out),
        ]);
        assert!(o.status.success(), "{}", text(&o));
        let mesh = facefit_mesh::read_mesh(&out).unwrap();
        // OBJ and PLY both store enough digits for an exact round trip.
        assert_eq!(mesh.positions, want, "{ext}");
        assert!(mesh.topology.same_faces(&model.topology));
    }
}

#[test]
fn bad_params_fail_clearly_and_keep_the_old_output() {
    let (_, m) = model();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("keep.obj");
    std::fs::write(&out, "previous output\n").unwrap();
    for (body, expect) in [
        (
            r#"{"expression": {"notAShape": 1.0}}"#,
            "expression.notAShape",
        ),
        (r#"{"pose": {"knee": [0, 0, 0]}}"#, "pose.knee"),
        (r#"{"identiti": [1]}"#, "unknown field"),
        (r#"{"identity": [1, 2"#, "line 1"),
        (r#"{"identity": [0,0,0,0,0,0,0,0,0,0,0,1]}"#, "K = 10"),
        (
            r#"{"translation": [1, 2, 3, 4]}"#,
            "translation: expected 3 numbers [x, y, z] (cm), found 4 at line 1 column 29",
        ),
        (
            r#"{"pose": {"jaw": [0.1]}}"#,
            "pose.jaw: expected 3 angles [x, y, z] (radians), found 1",
        ),
        // A file of the tools with another format is none of the three kinds pose reads.
        (
            r#"{"format": "facefit-train-report", "version": 1}"#,
            r#"format: "facefit-train-report", expected "facefit-scan-params""#,
        ),
        (r#"{"format": 3}"#, "format: 3, expected"),
        // An array would be read as the fields by position: `[]` posed the template.
        ("[]", "an array, expected an object"),
        (
            r#"{"expression": {"jawopen": 0.5}}"#,
            "expression.jawopen: no such expression in the model (did you mean jawOpen?)",
        ),
        (
            r#"{"expression": {"smile": 0.5}}"#,
            "(did you mean mouthSmile_L, mouthSmile_R?)",
        ),
        (
            r#"{"expression": {"zzz": 0.5}}"#,
            "(the model's 53 expressions are listed by facefit info)",
        ),
        (
            r#"{"identity": [0.5, -1e999]}"#,
            "identity[1]: number out of range (beyond ±1.8e308), expected a finite number at \
             line 1 column 25",
        ),
        // Finite, but posing overflows to infinity.
        (
            r#"{"identity": [1.7e308, 1.7e308, 1.7e308, 1.7e308], "translation": [1.7e308, 0, 0]}"#,
            "bad.json: the parameters are too large to pose: vertex",
        ),
    ] {
        let params = dir.path().join("bad.json");
        std::fs::write(&params, body).unwrap();
        let o = facefit(&[
            "pose",
            "--model",
            p(m),
            "--params",
            p(&params),
            "--out",
            p(&out),
        ]);
        assert!(!o.status.success());
        let t = text(&o);
        assert!(
            t.contains(expect) && t.contains("bad.json"),
            "expected {expect:?} and the file name in: {t}"
        );
        assert!(!t.contains("panicked"), "{t}");
        assert_eq!(t.trim_end().lines().count(), 1, "{t}");
        assert_eq!(std::fs::read_to_string(&out).unwrap(), "previous output\n");
    }
    // Parameters too large to pose: no picture either.
    let pic = dir.path().join("overflow.png");
    let o = facefit(&[
        "pose",
        "--model",
        p(m),
        "--params",
        p(&dir.path().join("bad.json")),
        "--out",
        p(&out),
        "--picture",
        p(&pic),
    ]);
    assert!(
        !o.status.success() && text(&o).contains("too large to pose"),
        "{}",
        text(&o)
    );
    assert!(!pic.exists());
    assert_eq!(std::fs::read_to_string(&out).unwrap(), "previous output\n");
    // Outside the model's range: posed as given, and said.
    let params = dir.path().join("wide.json");
    std::fs::write(
        &params,
        r#"{"pose": {"neck": [0, 0, 1.0]}, "expression": {"mouthSmile_L": 1.5},
            "identity": [0, -7.5], "translation": [0, 0, 2e3]}"#,
    )
    .unwrap();
    let wide = dir.path().join("wide.obj");
    let o = facefit(&[
        "pose",
        "--model",
        p(m),
        "--params",
        p(&params),
        "--out",
        p(&wide),
    ]);
    let t = text(&o);
    assert!(o.status.success() && wide.is_file(), "{t}");
    assert!(
        t.contains("neck z = 57.3°")
            && t.contains("mouthSmile_L = 1.5")
            && t.contains("identity[1] = -7.5 (coefficients have unit variance")
            && !t.contains("identity[0]")
            && t.contains("translation z = 2000 cm (beyond ±10 m")
            && !t.contains("translation x"),
        "{t}"
    );
    // Outputs in formats that are not written: refused before the model is read, and
    // nothing is written (a .jpg would have held PNG bytes).
    let (stl, jpg) = (dir.path().join("x.stl"), dir.path().join("x.jpg"));
    let o = facefit(&["pose", "--model", "missing.npz", "--out", p(&stl)]);
    let t = text(&o);
    assert!(
        !o.status.success() && t.contains("--out") && t.contains("expected .obj or .ply"),
        "{t}"
    );
    let o = facefit(&[
        "pose",
        "--model",
        p(m),
        "--out",
        p(&wide),
        "--picture",
        p(&jpg),
    ]);
    let t = text(&o);
    assert!(
        !o.status.success() && t.contains("--picture") && t.contains("x.jpg") && t.contains(".png"),
        "{t}"
    );
    assert!(!stl.exists() && !jpg.exists());
    let o = facefit(&["info", p(&dir.path().join("missing.npz"))]);
    assert!(!o.status.success() && text(&o).contains("missing.npz"));
    let not_a_model = dir.path().join("not_a_model.npz");
    std::fs::write(&not_a_model, b"PK\x03\x04 definitely not a zip").unwrap();
    let o = facefit(&["info", p(&not_a_model)]);
    let t = text(&o);
    assert!(
        !o.status.success()
            && t.contains("not_a_model.npz: not a model file (.npz")
            && !t.contains("panicked"),
        "{t}"
    );
}

#[test]
fn subdivide_gives_blenders_counts_and_rejects_bad_meshes() {
    let dir = tempfile::tempdir().unwrap();
    let ict = facefit_testdata::ict_dir();
    let out = dir.path().join("level1.ply");
    let neutral = ict.join("generic_neutral_mesh.obj");
    let o = facefit(&["subdivide", "--levels", "1", p(&neutral), p(&out)]);
    assert!(o.status.success(), "{}", text(&o));
    let mesh = facefit_mesh::read_mesh(&out).unwrap();
    assert_eq!(
        (mesh.n_vertices(), mesh.topology.n_faces()),
        (106_117, 104_988)
    );
    let bad = dir.path().join("bad.obj");
    std::fs::write(&bad, "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\n").unwrap();
    let target = dir.path().join("x.obj");
    let o = facefit(&["subdivide", p(&bad), p(&target)]);
    let t = text(&o);
    assert!(!o.status.success() && t.contains("bad.obj:4"), "{t}");
    assert!(!target.exists());
    // An output format that is not written: refused before the input is read.
    let off = dir.path().join("x.off");
    let o = facefit(&["subdivide", p(&dir.path().join("missing.obj")), p(&off)]);
    let t = text(&o);
    assert!(
        !o.status.success() && t.contains("x.off") && t.contains("expected .obj or .ply"),
        "{t}"
    );
    assert!(!off.exists());
}

/// Model files that would have misled the commands are refused by each of them with the
/// file and the field named, never a panic: joint limits with lo > hi (which `synth`
/// clamps draws into), and a folder given as the model.
#[test]
fn inconsistent_model_files_are_refused_by_every_command() {
    let dir = tempfile::tempdir().unwrap();
    let lite = facefit_testdata::workspace_root().join("assets/ict-lite.npz");
    let mut m = facefit_model::file::load(&lite).unwrap();
    // The writer writes what it is given; the reader checks.
    m.skeleton.limits[1][0] = [0.6, 0.1];
    let bad = dir.path().join("bad_limits.npz");
    facefit_model::file::save(&m, &bad).unwrap();
    let out = dir.path().join("scans");
    let folder = dir.path().join("dir.npz");
    std::fs::create_dir(&folder).unwrap();
    for (model, expect) in [
        (
            &bad,
            "bad_limits.npz: joint_limits[1][0]: joint jaw, axis 0",
        ),
        (&folder, "dir.npz: a directory, not a model file (.npz)"),
    ] {
        for args in [
            vec!["info", p(model)],
            vec![
                "synth",
                "--model",
                p(model),
                "--count",
                "2",
                "--out",
                p(&out),
            ],
            vec![
                "pose",
                "--model",
                p(model),
                "--out",
                p(&dir.path().join("x.obj")),
            ],
        ] {
            let o = facefit(&args);
            let t = text(&o);
            assert!(
                !o.status.success() && t.contains(expect) && !t.contains("panicked"),
                "{args:?}: {t}"
            );
        }
    }
    assert!(!out.exists() && !dir.path().join("x.obj").exists());
}

#[test]
fn bad_output_paths_are_refused_before_any_work_and_keep_earlier_outputs() {
    let (_, m) = model();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().join("outputs");
    std::fs::create_dir_all(d.join("picdir.png")).unwrap();
    let keep_obj = d.join("keep3.obj");
    std::fs::write(&keep_obj, "precious\n").unwrap();
    let missing = d.join("no/such/folder/p.png");
    let folder = d.join("picdir.png");
    for (picture, expect) in [(&missing, "does not exist"), (&folder, "is a folder")] {
        let o = facefit(&[
            "pose",
            "--model",
            p(m),
            "--out",
            p(&keep_obj),
            "--picture",
            p(picture),
        ]);
        let t = text(&o);
        assert!(
            !o.status.success() && t.contains("--picture") && t.contains(expect),
            "{t}"
        );
        assert_eq!(std::fs::read_to_string(&keep_obj).unwrap(), "precious\n");
    }
    let o = facefit(&["pose", "--model", p(m), "--out", p(&d.join("no/x.obj"))]);
    let t = text(&o);
    assert!(
        !o.status.success() && t.contains("--out") && t.contains("does not exist"),
        "{t}"
    );
    // import-ict: a bad picture path, a model name that is not .npz, a rig report path that
    // is a folder; the earlier model stays.
    let keep_npz = d.join("keep2.npz");
    std::fs::write(&keep_npz, "precious\n").unwrap();
    let ict = facefit_testdata::ict_dir();
    let import = |out: &Path, picture: Option<&Path>| {
        let mut args = vec!["import-ict", p(&ict), "--out", p(out)];
        if let Some(pic) = picture {
            args.extend(["--picture", p(pic)]);
        }
        facefit(&args)
    };
    for (out, picture, expect) in [
        (&keep_npz, Some(missing.as_path()), "--picture"),
        (&keep_npz, Some(folder.as_path()), "is a folder"),
        (&d.join("keep2.model"), None, "name the file .npz"),
    ] {
        let o = import(out, picture);
        let t = text(&o);
        assert!(!o.status.success() && t.contains(expect), "{t}");
        assert!(!t.contains("imported"), "no import ran: {t}");
    }
    std::fs::create_dir(d.join("keep2_rig.json")).unwrap();
    let o = import(&keep_npz, None);
    let t = text(&o);
    assert!(
        !o.status.success() && t.contains("keep2_rig.json: is a folder"),
        "{t}"
    );
    assert_eq!(std::fs::read_to_string(&keep_npz).unwrap(), "precious\n");
    assert!(!d.join("keep2.model").exists() && !d.join("keep2_skin.png").exists());
    // A good picture path: both outputs are written, and no temporary file is left.
    let pic = d.join("posed.png");
    let o = facefit(&[
        "pose",
        "--model",
        p(m),
        "--out",
        p(&keep_obj),
        "--picture",
        p(&pic),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(facefit_mesh::read_mesh(&keep_obj).is_ok());
    assert_eq!(image::open(&pic).unwrap().width(), 1024);
    let names: Vec<String> = std::fs::read_dir(&d)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(!names.iter().any(|n| n.ends_with(".tmp")), "{names:?}");
}

/// Parameters with a byte-order mark are read; a huge weight is noted compactly; a weight
/// a few thousandths outside [0, 1], as the fits' soft barrier leaves them, is posed
/// without a note, and one past the 0.01 slack is noted to four decimals; an angle whose
/// degrees overflow is noted in radians.
#[test]
fn pose_reads_a_byte_order_mark_and_notes_weights_past_the_slack() {
    let (_, m) = model();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("posed.obj");
    let params = dir.path().join("params.json");
    for (text_in, noted) in [
        (
            "\u{feff}{\"expression\": {\"jawOpen\": 1e300}}",
            Some("jawOpen = 1.000e300 (weights lie in [0, 1])"),
        ),
        (
            r#"{"expression": {"jawOpen": -0.006, "mouthSmile_L": 1.004}}"#,
            None,
        ),
        (
            r#"{"expression": {"jawOpen": -0.0234567, "mouthSmile_L": 0.5}}"#,
            Some("jawOpen = -0.0235 (weights lie in [0, 1])"),
        ),
        // Finite in radians, infinite in degrees: said in radians.
        (
            r#"{"pose": {"neck": [1e308, 0, 0]}, "expression": {"mouthSmile_L": 0.5}}"#,
            Some("neck x = 1.000e308 rad (limits ["),
        ),
    ] {
        std::fs::write(&params, text_in).unwrap();
        let o = facefit(&[
            "pose",
            "--model",
            p(m),
            "--params",
            p(&params),
            "--out",
            p(&out),
        ]);
        let t = text(&o);
        assert!(o.status.success(), "{t}");
        assert!(t.lines().all(|l| l.len() < 300), "{t}");
        match noted {
            None => assert!(!t.contains("note:"), "{t}"),
            Some(want) => assert!(t.contains(want) && !t.contains("mouthSmile_L"), "{t}"),
        }
    }
}

#[test]
fn subdivide_refuses_files_that_are_not_meshes_and_levels_beyond_memory() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().join("subdivide");
    std::fs::create_dir_all(&d).unwrap();
    let ply = d.join("level0.ply");
    let neutral = facefit_testdata::ict_dir().join("generic_neutral_mesh.obj");
    facefit_mesh::write_mesh(&ply, &facefit_mesh::read_mesh(&neutral).unwrap()).unwrap();
    let renamed = d.join("renamed.obj");
    std::fs::copy(&ply, &renamed).unwrap();
    let garbage = d.join("garbage.obj");
    let bytes = facefit_testdata::garbage_bytes(0x9e37_79b9_7f4a_7c15u64, 2500);
    std::fs::write(&garbage, bytes).unwrap();
    let empty = d.join("empty.obj");
    std::fs::write(&empty, "").unwrap();
    let target = d.join("out.obj");
    for (input, expect) in [
        (&renamed, "looks like a PLY file"),
        (&garbage, "not a text OBJ file"),
        (&empty, "empty file"),
    ] {
        let o = facefit(&["subdivide", p(input), p(&target)]);
        let t = text(&o);
        assert!(
            !o.status.success() && t.contains(p(input)) && t.contains(expect),
            "{t}"
        );
        assert!(!target.exists());
    }
    // Ten levels of the ICT mesh (about 28 G vertices) fit no machine: refused with the
    // estimate before any work.
    let o = facefit(&["subdivide", "--levels", "10", p(&neutral), p(&target)]);
    let t = text(&o);
    assert!(
        !o.status.success()
            && t.contains("--levels 10")
            && t.contains("27.5 G vertices")
            && t.contains("GB of memory"),
        "{t}"
    );
    assert!(!target.exists());
    let o = facefit(&["subdivide", "--help"]);
    assert!(text(&o).contains("memory"), "{}", text(&o));
}

/// A mesh without faces (vertices only, in OBJ and in PLY) is refused naming the file and
/// what a mesh to subdivide needs, and the output of an earlier run is kept; before, its
/// vertices were written back unchanged as if subdivided.
#[test]
fn subdivide_refuses_a_mesh_without_faces_and_keeps_the_output() {
    let dir = tempfile::tempdir().unwrap();
    let target = dir.path().join("out.obj");
    std::fs::write(&target, "earlier output\n").unwrap();
    let obj = dir.path().join("points.obj");
    std::fs::write(&obj, "v 0 0 0\nv 1 0 0\nv 0 1 0\n").unwrap();
    let ply = dir.path().join("points.ply");
    std::fs::write(
        &ply,
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n\
         property float z\nend_header\n0 0 0\n1 0 0\n",
    )
    .unwrap();
    for (input, n) in [(&obj, 3), (&ply, 2)] {
        for levels in ["0", "2"] {
            let o = facefit(&["subdivide", "--levels", levels, p(input), p(&target)]);
            let t = text(&o);
            assert!(!o.status.success(), "{t}");
            assert!(
                t.contains(&format!("{}: {n} vertices and no faces", p(input)))
                    && t.contains("expected a mesh with at least one"),
                "{t}"
            );
            assert_eq!(
                std::fs::read_to_string(&target).unwrap(),
                "earlier output\n"
            );
        }
    }
}

/// A face that names one vertex at two corners (a triangle written as a quad, in OBJ and
/// in PLY) is refused naming the file, the face and its vertices, and the output of an
/// earlier run is kept; before, it was subdivided into faces with an edge from a vertex
/// to itself, a surface neither Catmull-Clark's rules nor Blender define.
#[test]
fn subdivide_refuses_a_face_with_a_repeated_vertex() {
    let dir = tempfile::tempdir().unwrap();
    let target = dir.path().join("out.ply");
    std::fs::write(&target, "earlier output\n").unwrap();
    let obj = dir.path().join("repeated.obj");
    std::fs::write(
        &obj,
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 4 3\nf 2 4 3 3\n",
    )
    .unwrap();
    let ply = dir.path().join("repeated.ply");
    std::fs::write(
        &ply,
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n\
         property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n\
         0 0 0\n1 0 0\n0 1 0\n3 0 0 1\n",
    )
    .unwrap();
    for (input, want) in [
        (
            &obj,
            "face 2 of 2 (counting from 1) has vertex 3 at more than one corner (its vertices, counting from 1: 2 4 3 3)",
        ),
        (
            &ply,
            "face 1 of 1 (counting from 1) has vertex 1 at more than one corner (its vertices, counting from 1: 1 1 2)",
        ),
    ] {
        let o = facefit(&["subdivide", p(input), p(&target)]);
        let t = text(&o);
        assert!(!o.status.success(), "{t}");
        assert!(
            t.contains(&format!("{}: {want}", p(input)))
                && t.contains("expected distinct vertices"),
            "{t}"
        );
        assert_eq!(
            std::fs::read_to_string(&target).unwrap(),
            "earlier output\n"
        );
    }
}

/// The output may be given as `--out`, as every other command names it, with the same
/// result as the positional OUTPUT; an output that is the input itself is refused and the
/// control mesh kept (before, `subdivide a.obj a.obj` replaced it with its refinement).
#[test]
fn subdivide_takes_out_and_never_replaces_its_input() {
    let dir = tempfile::tempdir().unwrap();
    let quad = dir.path().join("quad.obj");
    let text_in = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 4 3\n";
    std::fs::write(&quad, text_in).unwrap();
    let (a, b) = (dir.path().join("a.ply"), dir.path().join("b.ply"));
    let o = facefit(&["subdivide", "--levels", "2", p(&quad), p(&a)]);
    assert!(o.status.success(), "{}", text(&o));
    let o = facefit(&["subdivide", "--levels", "2", p(&quad), "--out", p(&b)]);
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    // 1 quad → 4 → 16 faces; 4 + 4 + 1 vertices at level 1, 25 at level 2.
    let mesh = facefit_mesh::read_mesh(&b).unwrap();
    assert_eq!((mesh.n_vertices(), mesh.topology.n_faces()), (25, 16));
    let same = dir.path().join(".").join("quad.obj");
    for args in [
        vec!["subdivide", p(&quad), p(&quad)],
        vec!["subdivide", p(&quad), "--out", p(&same)],
    ] {
        let o = facefit(&args);
        let t = text(&o);
        assert!(
            !o.status.success() && t.contains(": the same file as the input"),
            "{t}"
        );
        assert_eq!(std::fs::read_to_string(&quad).unwrap(), text_in);
    }
    let o = facefit(&["subdivide", p(&quad), p(&a), "--out", p(&b)]);
    assert!(
        !o.status.success() && text(&o).contains("cannot be used with"),
        "{}",
        text(&o)
    );
}

/// A variant of the ICT folder at `root/name`: every file a symbolic link to the real one
/// (no copies of 160 OBJs), except those in `changes`, which are written with the given
/// bytes or, for `None`, left out.
fn ict_variant(root: &Path, name: &str, changes: &[(&str, Option<Vec<u8>>)]) -> PathBuf {
    let dir = root.join(name);
    std::fs::create_dir(&dir).unwrap();
    for entry in std::fs::read_dir(facefit_testdata::ict_dir()).unwrap() {
        let path = entry.unwrap().path();
        let file = path.file_name().unwrap().to_str().unwrap().to_string();
        match changes.iter().find(|c| c.0 == file) {
            Some((_, Some(bytes))) => std::fs::write(dir.join(&file), bytes).unwrap(),
            Some((_, None)) => {}
            None => std::os::unix::fs::symlink(&path, dir.join(&file)).unwrap(),
        }
    }
    dir
}

/// An ICT file's text with `edit` applied to its `n`-th line (0-based) that starts with
/// `prefix` (`"v "`, `"f "`), and that line's 1-based number in the file.
fn edit_line(
    file: &str,
    prefix: &str,
    n: usize,
    edit: impl Fn(&str) -> String,
) -> (Vec<u8>, usize) {
    let text = std::fs::read_to_string(facefit_testdata::ict_dir().join(file)).unwrap();
    let mut line_no = 0;
    let mut seen = 0;
    let lines: Vec<String> = text
        .lines()
        .enumerate()
        .map(|(i, l)| {
            if l.starts_with(prefix) {
                seen += 1;
                if seen == n + 1 {
                    line_no = i + 1;
                    return edit(l);
                }
            }
            l.to_string()
        })
        .collect();
    assert!(line_no > 0, "{file} has no {prefix:?} line {n}");
    ((lines.join("\n") + "\n").into_bytes(), line_no)
}

/// Bad ICT folders, built from the real one, are refused by `import-ict` with one line that
/// names the file (and the line or field) and the problem: no panic, and nothing written
/// (an earlier model at `--out` keeps its bytes, no rig report or picture appears).
#[test]
fn import_ict_refuses_bad_folders_and_keeps_the_earlier_model() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path();
    let ict = facefit_testdata::ict_dir();
    let read = |f: &str| std::fs::read(ict.join(f)).unwrap();
    let neutral = "generic_neutral_mesh.obj";
    let json: serde_json::Value = serde_json::from_slice(&read("vertex_indices.json")).unwrap();
    let with_json = |edit: &dyn Fn(&mut serde_json::Value)| {
        let mut j = json.clone();
        edit(&mut j);
        Some(serde_json::to_vec(&j).unwrap())
    };
    let out_dir = root.join("out");
    std::fs::create_dir(&out_dir).unwrap();
    let out = out_dir.join("base.npz");
    let earlier = b"PK earlier model bytes".to_vec();
    std::fs::write(&out, &earlier).unwrap();

    // The neutral cut in the first coordinate of its 1000th vertex, and in its face list (a
    // whole number of lines, so that only the missing faces tell).
    let n_bytes = read(neutral);
    let starts = std::iter::once(0).chain(
        n_bytes
            .iter()
            .enumerate()
            .filter(|b| *b.1 == b'\n')
            .map(|(i, _)| i + 1),
    );
    let (cut_line, cut) = starts
        .enumerate()
        .filter(|&(_, i)| n_bytes[i..].starts_with(b"v "))
        .nth(999)
        .map(|(line, i)| (line + 1, i + 4))
        .unwrap();
    let face_cut = n_bytes.len() - 4000;
    let face_cut = n_bytes[..face_cut]
        .iter()
        .rposition(|&b| b == b'\n')
        .unwrap()
        + 1;
    let (word, word_line) = edit_line(neutral, "v ", 99, |l| {
        let mut t: Vec<&str> = l.split_whitespace().collect();
        t[2] = "1.2x";
        t.join(" ")
    });
    let (nan, nan_line) = edit_line(neutral, "v ", 99, |l| l.replacen("v ", "v nan ", 1));
    let (oob, oob_line) = edit_line(neutral, "f ", 9, |l| {
        let mut t: Vec<String> = l.split_whitespace().map(String::from).collect();
        let uv = t[1].split_once('/').map(|(_, uv)| uv.to_string()).unwrap();
        t[1] = format!("99999/{uv}");
        t.join(" ")
    });
    // identity003 with face 9's first two corners swapped; mouthSmile_L with an extra vertex.
    let (swapped, _) = edit_line("identity003.obj", "f ", 9, |l| {
        let mut t: Vec<&str> = l.split_whitespace().collect();
        t.swap(1, 2);
        t.join(" ")
    });
    let mut extra = read("mouthSmile_L.obj");
    extra.extend_from_slice(b"v 0 0 0\n");
    // jawOpen equal to the neutral, and the neutral moved down 5 mm (no rotation).
    let lowered: String = String::from_utf8(n_bytes.clone())
        .unwrap()
        .lines()
        .map(|l| match l.strip_prefix("v ") {
            Some(xyz) => {
                let c: Vec<f64> = xyz.split_whitespace().map(|x| x.parse().unwrap()).collect();
                format!("v {} {} {}\n", c[0], c[1] - 0.5, c[2])
            }
            None => format!("{l}\n"),
        })
        .collect();
    let file = root.join("a_file");
    std::fs::write(&file, "not a folder\n").unwrap();
    let k10 = ["--identity-components", "10"];

    let cases: Vec<(PathBuf, &[&str], Vec<String>)> = vec![
        (
            root.join("missing"),
            &[],
            vec!["missing: no such folder".into(), "FaceXModel".into()],
        ),
        (file.clone(), &[], vec!["a_file: not a folder".into()]),
        (
            ict_variant(root, "no_json", &[("vertex_indices.json", None)]),
            &[],
            vec!["no_json/vertex_indices.json: no such file".into()],
        ),
        (
            ict_variant(
                root,
                "not_json",
                &[("vertex_indices.json", Some(b"{ nope".to_vec()))],
            ),
            &[],
            vec![
                "vertex_indices.json: key must be a string at line 1 column 3".into(),
            ],
        ),
        (
            ict_variant(
                root,
                "wrong_type",
                &[(
                    "vertex_indices.json",
                    with_json(&|j| j["expressions"][3] = 7.into()),
                )],
            ),
            &[],
            vec!["vertex_indices.json: expressions[3]: invalid type: integer `7`, expected a string at line 1 column 59".into()],
        ),
        (
            ict_variant(
                root,
                "landmark_beyond",
                &[(
                    "vertex_indices.json",
                    with_json(&|j| j["idx_to_landmark_verts"][5] = 99_999.into()),
                )],
            ),
            &[],
            vec!["vertex_indices.json: idx_to_landmark_verts: vertex 99999 ≥ 26719".into()],
        ),
        (
            ict_variant(
                root,
                "unknown_shape",
                &[(
                    "vertex_indices.json",
                    with_json(&|j| j["expressions"][3] = "noSuchShape".into()),
                )],
            ),
            &[],
            vec![
                "noSuchShape.obj: no such file; listed under expressions in vertex_indices.json"
                    .into(),
            ],
        ),
        (
            ict_variant(root, "no_neutral", &[(neutral, None)]),
            &[],
            vec![format!(
                "no_neutral/{neutral}: no such file; the neutral mesh is the model's template"
            )],
        ),
        (
            ict_variant(
                root,
                "cut_neutral",
                &[(neutral, Some(n_bytes[..cut].to_vec()))],
            ),
            &[],
            vec![
                format!("{neutral}:{cut_line}: expected coordinate"),
                "found end of line".into(),
            ],
        ),
        (
            ict_variant(
                root,
                "cut_faces",
                &[(neutral, Some(n_bytes[..face_cut].to_vec()))],
            ),
            &[],
            vec![format!("cut_faces/{neutral}: faces:"), "cut short".into()],
        ),
        (
            ict_variant(root, "word", &[(neutral, Some(word))]),
            &[],
            vec![format!(
                "{neutral}:{word_line}: expected coordinate y of vertex 100, found '1.2x'"
            )],
        ),
        (
            ict_variant(root, "nan", &[(neutral, Some(nan))]),
            &[],
            vec![format!(
                "{neutral}:{nan_line}: coordinate x of vertex 100 is not finite ('nan')"
            )],
        ),
        (
            ict_variant(root, "face_beyond", &[(neutral, Some(oob))]),
            &[],
            vec![format!(
                "{neutral}:{oob_line}: face refers to vertex 99999 but the file has 26719 vertices"
            )],
        ),
        (
            ict_variant(root, "faces_differ", &[("identity003.obj", Some(swapped))]),
            &k10,
            vec![
                "identity003.obj: face 9 is".into(),
                "the template is generic_neutral_mesh.obj".into(),
            ],
        ),
        (
            ict_variant(root, "count_differs", &[("mouthSmile_L.obj", Some(extra))]),
            &k10,
            vec!["mouthSmile_L.obj: mesh has 26720 vertices, the template has 26719".into()],
        ),
        (
            ict_variant(root, "few_identities", &[("identity005.obj", None)]),
            &k10,
            vec!["identity005.obj: no such file; 10 identity modes requested".into()],
        ),
        (
            ict.clone(),
            &["--identity-components", "101"],
            vec![
                "--identity-components 101: expected 0 to 100 (ICT has 100 identity modes)".into(),
            ],
        ),
        (
            ict_variant(root, "jaw_still", &[("jawOpen.obj", Some(n_bytes.clone()))]),
            &k10,
            vec!["jaw_still/jawOpen.obj: rig: jawOpen moves only 0 teeth vertices".into()],
        ),
        (
            ict_variant(
                root,
                "jaw_slides",
                &[("jawOpen.obj", Some(lowered.into_bytes()))],
            ),
            &k10,
            vec!["jaw_slides/jawOpen.obj: rig: the lower teeth turn by 0.00° only".into()],
        ),
    ];
    for (dir, extra_args, expect) in &cases {
        let mut args = vec!["import-ict", p(dir), "--out", p(&out)];
        args.extend(extra_args.iter());
        let o = facefit(&args);
        let t = text(&o);
        assert!(!o.status.success(), "{dir:?} was imported: {t}");
        for e in expect {
            assert!(t.contains(e.as_str()), "expected {e:?} in: {t}");
        }
        assert!(
            !t.contains("panicked") && !t.contains("backtrace") && t.trim().lines().count() == 1,
            "{t}"
        );
        assert_eq!(std::fs::read(&out).unwrap(), earlier, "{t}");
    }
    let left: Vec<_> = std::fs::read_dir(&out_dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(left, [std::ffi::OsString::from("base.npz")]);
}

/// `info` on files that are no model: each refused in one line naming the file and what
/// it is instead, without a panic.
#[test]
fn info_refuses_files_that_are_not_models() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let empty = d.join("empty.npz");
    std::fs::write(&empty, b"").unwrap();
    let text_file = d.join("text.npz");
    std::fs::write(&text_file, "hello\n").unwrap();
    // An empty zip archive (its end-of-central-directory record alone): a zip, no model.
    let zip = d.join("zip.npz");
    let mut eocd = b"PK\x05\x06".to_vec();
    eocd.resize(22, 0);
    std::fs::write(&zip, eocd).unwrap();
    let folder = d.join("folder.npz");
    std::fs::create_dir(&folder).unwrap();
    let array = d.join("array.json");
    std::fs::write(&array, "[[1, 2]]").unwrap();
    let other = d.join("other.json");
    std::fs::write(&other, r#"{"format": "facefit-checkpoint", "version": 1}"#).unwrap();
    for (path, expect) in [
        (
            array,
            "array.json: JSON without a \"format\" field, and none of the kinds told apart by \
             their fields; expected per-scan parameters (params.json)",
        ),
        (
            other,
            "other.json: a \"facefit-checkpoint\" file, not one info describes",
        ),
        (d.join("missing.npz"), "missing.npz: No such file"),
        (
            folder,
            "folder.npz: a directory, not a model file (.npz) or a mesh (.obj, .ply)",
        ),
        (
            empty,
            "empty.npz: an empty file, expected a model file (.npz)",
        ),
        (text_file, "text.npz: not a model file (.npz"),
        (
            zip,
            "zip.npz: metadata_json: array missing from the model file: an archive of \
             nothing, not a facefit model",
        ),
    ] {
        let o = facefit(&["info", p(&path)]);
        let t = text(&o);
        assert!(
            !o.status.success()
                && t.contains(expect)
                && !t.contains("panicked")
                && t.trim().lines().count() == 1,
            "{t}"
        );
    }
}
