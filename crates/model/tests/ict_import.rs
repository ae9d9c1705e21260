//! The ICT import on the real data: counts, bases reproduce the original OBJs, the derived
//! rig behaves (eyes rotate rigidly about their sphere centres, the jaw reproduces jawOpen),
//! the model file round-trips, and the forward pass agrees in f32, f64 and batches.

use approx::assert_abs_diff_eq;
use facefit_mesh::read_mesh;
use facefit_model::forward::{Theta, to_points};
use facefit_model::skeleton::{EYE_L, EYE_R, JAW};
use facefit_model::{Evaluator, FaceModel, file, ict};
use std::sync::OnceLock;

fn model() -> &'static (FaceModel, ict::RigReport) {
    static M: OnceLock<(FaceModel, ict::RigReport)> = OnceLock::new();
    M.get_or_init(|| ict::import(&facefit_testdata::ict_dir(), 100).expect("import ICT"))
}

#[test]
fn counts_match_the_ict_folder() {
    let (m, _) = model();
    assert_eq!(m.n_vertices(), 26_719);
    let quads = m.topology.faces().filter(|f| f.len() == 4).count();
    let tris = m.topology.faces().filter(|f| f.len() == 3).count();
    assert_eq!((quads, tris), (25_836, 548));
    assert_eq!(m.n_expressions(), 53);
    assert_eq!(m.n_identity(), 100);
    assert_eq!(m.landmarks.len(), 68);
}

/// More identity modes than ICT ships are refused naming the field, before any file is
/// read (the CLI names its flag before calling the importer).
#[test]
fn more_identity_modes_than_ict_has_are_refused() {
    let dir = facefit_testdata::ict_dir();
    let e = ict::import(&dir, ict::IDENTITY_MODES + 1).unwrap_err();
    let text = e.to_string();
    assert!(
        text.contains("identity_components: 101 requested, ICT has 100 identity modes"),
        "{text}"
    );
}

#[test]
fn template_plus_basis_reproduces_the_original_objs() {
    let (m, _) = model();
    let dir = facefit_testdata::ict_dir();
    let ev = Evaluator::<f64>::new(m);
    let check = |theta: Theta<f64>, obj: &str| {
        let want = read_mesh(dir.join(obj)).unwrap();
        let got = to_points(&ev.pose(&theta));
        let err = got
            .iter()
            .zip(&want.positions)
            .flat_map(|(a, b)| (0..3).map(move |c| (a[c] - b[c]).abs()))
            .fold(0.0, f64::max);
        assert!(err < 1e-5, "{obj}: max deviation {err} cm");
    };
    for i in [0, 1, 37, 99] {
        let mut t = Theta::zeros(100, 53);
        t.identity[i] = 1.0;
        check(t, &format!("identity{i:03}.obj"));
    }
    for (j, name) in m.expression_names.iter().enumerate() {
        let mut t = Theta::zeros(100, 53);
        t.expression[j] = 1.0;
        check(t, &format!("{name}.obj"));
    }
}

#[test]
fn zero_parameters_give_the_template() {
    let (m, _) = model();
    // Exact up to the rounding of Σ w_i x with Σ w_i = 1.
    let x = Evaluator::<f64>::new(m).pose(&Theta::zeros(100, 53));
    for (a, b) in to_points(&x).iter().zip(&m.template) {
        for c in 0..3 {
            assert_abs_diff_eq!(a[c], b[c], epsilon = 1e-12);
        }
    }
}

#[test]
fn skin_weights_sum_to_one() {
    let (m, _) = model();
    for w in &m.skin_weights {
        assert_abs_diff_eq!(w.iter().sum::<f64>(), 1.0, epsilon = 1e-12);
        assert!(w.iter().all(|&x| x >= 0.0));
    }
}

#[test]
fn eye_rotation_is_rigid_about_the_fitted_centre() {
    let (m, report) = model();
    let ev = Evaluator::<f64>::new(m);
    for (joint, region, sphere) in [(EYE_L, "eyeball_l", 0), (EYE_R, "eyeball_r", 1)] {
        let s = report.eye_spheres[sphere];
        // The ICT sclera is not a perfect sphere (it flattens towards the iris): ≈0.6 mm.
        assert!(
            s.rms_residual_mm < 1.0,
            "sclera sphere fit residual {} mm",
            s.rms_residual_mm
        );
        assert!(
            (s.radius - 1.5).abs() < 0.2,
            "eyeball radius {} cm",
            s.radius
        );
        let c = ev.joint_template[joint];
        for (a, b) in c.iter().zip(s.centre) {
            assert_abs_diff_eq!(*a, b, epsilon = 1e-9);
        }
        let mut t = Theta::zeros(100, 53);
        t.pose[joint] = [0.2, -0.3, 0.0];
        let x = to_points(&ev.pose(&t));
        let r = m.regions.iter().find(|r| r.name == region).unwrap();
        // Rigid about c: every distance to the centre is preserved, and so are distances
        // between eyeball vertices.
        let d = |a: [f64; 3], b: [f64; 3]| {
            ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
        };
        let (first, last) = (r.first as usize, r.last as usize);
        for i in (first..=last).step_by(37) {
            assert_abs_diff_eq!(d(x[i], c), d(m.template[i], c), epsilon = 1e-9);
            assert_abs_diff_eq!(
                d(x[i], x[first]),
                d(m.template[i], m.template[first]),
                epsilon = 1e-9
            );
        }
        assert!(d(x[last], m.template[last]) > 0.1, "the eyeball must move");
    }
}

#[test]
fn jaw_rotation_reproduces_jaw_open() {
    let (m, report) = model();
    // One rotation explains the rigid parts to well under a millimetre; the lips and cheeks
    // keep a deformation no skin weight can give (≈3 mm of a 21 mm displacement rms).
    for (region, n, rms, _) in &report.jaw_by_region {
        if region == "teeth" || region == "gums_and_tongue" {
            assert!(
                *n > 1000 && *rms < 0.5,
                "{region}: jaw rms {rms} mm over {n} vertices"
            );
        }
    }
    assert!(
        report.jaw_rms_mm < 0.2 * report.jaw_displacement_rms_mm,
        "jaw rms {} mm",
        report.jaw_rms_mm
    );
    assert!(report.jaw_angle_deg > 5.0 && report.jaw_angle_deg < 40.0);
    // Posing the jaw joint at the fitted Euler angles gives that reproduction.
    let ev = Evaluator::<f64>::new(m);
    let mut t = Theta::zeros(100, 53);
    t.pose[JAW] = report.jaw_open_euler;
    let x = to_points(&ev.pose(&t));
    let j = m.expression_index("jawOpen").unwrap();
    let (mut se, mut n) = (0.0, 0);
    for v in 0..m.n_vertices() {
        let d: [f64; 3] = std::array::from_fn(|c| m.expression_basis[(3 * v + c, j)]);
        if d.iter().map(|x| x * x).sum::<f64>() > 0.05f64.powi(2) {
            se += (0..3)
                .map(|c| (x[v][c] - m.template[v][c] - d[c]).powi(2))
                .sum::<f64>();
            n += 1;
        }
    }
    let rms_mm = 10.0 * (se / n as f64).sqrt();
    assert_eq!(n, report.jaw_measured_vertices);
    assert_abs_diff_eq!(rms_mm, report.jaw_rms_mm, epsilon = 1e-6);
}

#[test]
fn model_file_round_trips() {
    let (m, _) = model();
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("m.npz");
    file::save(m, &p).unwrap();
    let back = file::load(&p).unwrap();
    // Field by field first, so that a failure says which part differs.
    assert!(back.topology == m.topology, "topology differs");
    assert!(back.template == m.template, "template differs");
    assert!(
        back.identity_basis == m.identity_basis,
        "identity basis differs"
    );
    assert!(
        back.expression_basis == m.expression_basis,
        "expression basis differs"
    );
    assert!(back.skeleton == m.skeleton, "skeleton differs");
    assert!(back.skin_weights == m.skin_weights, "skin weights differ");
    assert_eq!(&back, m);
}

/// The model file is what `numpy.load` reads, and what numpy writes back is a model file:
/// numpy opens ours and finds every array with its shape and values (the template's sum
/// to rounding, one basis entry to 1e-12), and the arrays re-saved by `np.savez` (stored
/// entries) and `np.savez_compressed` (deflated) load back equal to the original.
#[test]
fn numpy_reads_the_model_file_and_writes_one_back() {
    let Some(python) = facefit_testdata::python_with("numpy") else {
        if std::env::var("FACEFIT_SKIP_SKLEARN").is_ok_and(|v| v == "1") {
            return;
        }
        panic!(
            "no Python with numpy (tried $FACEFIT_PYTHON and .venv/bin/python): run \
             `scripts/setup-python.sh`, or set FACEFIT_SKIP_SKLEARN=1 to skip this test"
        );
    };
    let (m, _) = model();
    let dir = tempfile::tempdir().unwrap();
    let ours = dir.path().join("ours.npz");
    file::save(m, &ours).unwrap();
    let script = r#"
import json, sys
import numpy as np
src, stored, deflated = sys.argv[1:4]
with np.load(src) as z:
    arrays = {k: z[k] for k in z.files}
np.savez(stored, **arrays)
np.savez_compressed(deflated, **arrays)
print(json.dumps({
    "shapes": {k: list(v.shape) for k, v in arrays.items()},
    "template_sum": float(arrays["template"].sum()),
    "identity_3_100_1": float(arrays["identity_basis"][3, 100, 1]),
    "metadata": json.loads(arrays["metadata_json"].tobytes())["format"],
}))
"#;
    let (stored, deflated) = (
        dir.path().join("stored.npz"),
        dir.path().join("deflated.npz"),
    );
    let out = std::process::Command::new(&python)
        .args(["-c", script])
        .args([&ours, &stored, &deflated])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "numpy failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let got: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let v = m.n_vertices();
    let shape =
        |name: &str| -> Vec<usize> { serde_json::from_value(got["shapes"][name].clone()).unwrap() };
    assert_eq!(shape("template"), [v, 3]);
    assert_eq!(shape("identity_basis"), [m.n_identity(), v, 3]);
    assert_eq!(shape("expression_basis"), [m.n_expressions(), v, 3]);
    assert_eq!(shape("joint_regressor"), [4, v]);
    assert_eq!(shape("skin_weights"), [v, 5]);
    assert_eq!(shape("landmarks"), [68]);
    assert_eq!(got["metadata"], "facefit-model");
    // numpy sums pairwise and this in order: they differ by rounding, at most about
    // `3V·ε·Σ|x|` (2e-11 of it).
    let sum: f64 = m.template.iter().flatten().sum();
    let abs: f64 = m.template.iter().flatten().map(|x| x.abs()).sum();
    assert_abs_diff_eq!(
        got["template_sum"].as_f64().unwrap(),
        sum,
        epsilon = 1e-10 * abs
    );
    // Row 3·100 + 1 of the `[3V, K]` basis is vertex 100's y.
    let want = m.identity_basis[(3 * 100 + 1, 3)];
    assert_abs_diff_eq!(
        got["identity_3_100_1"].as_f64().unwrap(),
        want,
        epsilon = 1e-12
    );
    for path in [&stored, &deflated] {
        let back = file::load(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert!(&back == m, "{} differs from the model", path.display());
    }
}

#[test]
fn batch_and_f32_agree_with_single_f64() {
    let (m, _) = model();
    let ev64 = Evaluator::<f64>::new(m);
    let ev32 = Evaluator::<f32>::new(m);
    let thetas: Vec<Theta<f64>> = (0..3)
        .map(|n| {
            let mut t = Theta::zeros(100, 53);
            t.identity[n] = 1.5;
            t.expression[n + 10] = 0.7;
            t.pose = [
                [0.1 * n as f64, -0.2, 0.05],
                [0.2, 0.0, 0.01],
                [0.1, 0.2, 0.0],
                [-0.1, 0.1, 0.0],
            ];
            t.translation = [1.0, -2.0, 0.5 * n as f64];
            t
        })
        .collect();
    let batch = ev64.pose_batch(&thetas, faer::Par::rayon(0));
    for (n, t) in thetas.iter().enumerate() {
        let single = ev64.pose(t);
        let t32 = Theta {
            identity: t.identity.iter().map(|&x| x as f32).collect(),
            expression: t.expression.iter().map(|&x| x as f32).collect(),
            pose: t.pose.map(|p| p.map(|x| x as f32)),
            translation: t.translation.map(|x| x as f32),
        };
        let single32 = ev32.pose(&t32);
        for r in 0..single.len() {
            assert_abs_diff_eq!(batch[(r, n)], single[r], epsilon = 1e-10);
            assert_abs_diff_eq!(single32[r] as f64, single[r], epsilon = 1e-3);
        }
    }
}
