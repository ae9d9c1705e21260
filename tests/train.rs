//! End-to-end tests of `facefit synth`, `train`, `evaluate` and `fit` on the real ICT model,
//! scaled down for CI (a base model with K = 20 modes, 8 scans, K = 4, 2 Adam iterations),
//! and bad input that must fail before any work, naming the file.

use std::path::{Path, PathBuf};
use std::process::Command;

fn facefit() -> Command {
    Command::new(env!("CARGO_BIN_EXE_facefit"))
}

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The base model, imported once per test process (the ICT folder is unpacked by the
/// facefit-testdata crate into target/ict).
fn base(dir: &Path) -> PathBuf {
    let ict = std::env::var_os("FACEFIT_ICT_DIR")
        .map_or_else(|| root().join("target/ict/FaceXModel"), PathBuf::from);
    assert!(
        ict.is_dir(),
        "{}: ICT folder missing (run cargo test -p facefit-testdata first)",
        ict.display()
    );
    let out = dir.join("base.npz");
    let st = facefit()
        .args(["import-ict"])
        .arg(&ict)
        .arg("--out")
        .arg(&out)
        .args(["--identity-components", "20"])
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    out
}

fn run(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "{text}");
    text
}

/// Runs a command that must stop as on Ctrl-C (exit status 130); its stdout and stderr.
fn interrupted(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(out.status.code(), Some(130), "{text}");
    text
}

fn fails(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    assert!(!out.status.success());
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// The report of a finished run: loss.png at its fixed size, error.png holding the two
/// 512-pixel views plus title and colour bar, report.json agreeing with the log, and the
/// peak memory in the summary (known and positive on Linux).
fn check_report(run_dir: &Path, summary: &str, iterations: u64) {
    let report = run_dir.join("report");
    let dims = |f: &str| image::image_dimensions(report.join(f)).unwrap();
    assert_eq!(dims("loss.png"), (900, 600));
    let (w, h) = dims("error.png");
    assert!(w >= 2 * 512 + 60 && h >= 512 + 40, "error.png is {w}×{h}");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(report.join("report.json")).unwrap())
            .unwrap();
    assert_eq!(v["format"], "facefit-train-report", "{v}");
    assert_eq!(v["iterations"], iterations, "{v}");
    let log = std::fs::read_to_string(run_dir.join("train_log.jsonl")).unwrap();
    let last: serde_json::Value = serde_json::from_str(log.lines().last().unwrap()).unwrap();
    assert_eq!(v["final_loss"], last["loss"], "{v}");
    assert_eq!(v["final_terms"], last["terms"], "{v}");
    // Every field the schema names, and no other.
    let schema: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(root().join("data_schema/train_report.schema.json")).unwrap(),
    )
    .unwrap();
    for (doc, sch) in [
        (&v, &schema),
        (&v["vertex_error"], &schema["properties"]["vertex_error"]),
    ] {
        let mut keys: Vec<&String> = doc.as_object().unwrap().keys().collect();
        keys.sort();
        let named: Vec<&String> = sch["properties"].as_object().unwrap().keys().collect();
        let required: Vec<&str> = sch["required"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| r.as_str().unwrap())
            .collect();
        let mut sorted = named.clone();
        sorted.sort();
        assert_eq!(keys, sorted, "report.json fields vs the schema");
        assert_eq!(required.len(), named.len(), "every field is required");
    }
    let e = &v["vertex_error"];
    let (max, median, scale) = (
        e["max_mm"].as_f64().unwrap(),
        e["median_mm"].as_f64().unwrap(),
        e["colour_scale_mm"].as_f64().unwrap(),
    );
    assert!(0.0 < median && median <= scale && scale <= max, "{e}");
    // The heatmap is the per-vertex RMS over scans, so the overall RMS lies within it.
    let rms = v["training_rms_mm"].as_f64().unwrap();
    assert!(rms <= max && rms > 0.0, "{v}");
    // `facefit info` summarises the report and the parameters.
    let said = run(facefit().arg("info").arg(report.join("report.json")));
    assert!(
        said.contains(&format!("iterations {iterations}, "))
            && said.contains(&format!("training fit: RMS {rms:.3} mm")),
        "{said}"
    );
    let said = run(facefit().arg("info").arg(run_dir.join("params.json")));
    assert!(
        said.contains("(per-scan parameters, facefit-scan-params v1)")
            && said.contains("\n  neck   largest |angle| x ")
            && said.contains("\n  fit error: RMS "),
        "{said}"
    );
    assert!(
        summary.contains(&format!("max {max:.2} mm, median {median:.2} mm")),
        "{summary}"
    );
    if cfg!(target_os = "linux") {
        let peak = v["peak_resident_bytes"].as_u64().unwrap_or(0);
        // Eight ICT scans and the trainer's state need well over 50 MiB.
        assert!(peak > 50 << 20, "peak_resident_bytes {peak}: {v}");
        assert!(
            summary.contains("peak memory ") && !summary.contains("unknown"),
            "{summary}"
        );
    } else {
        assert!(v["peak_resident_bytes"].is_null(), "{v}");
        assert!(summary.contains("peak memory unknown"), "{summary}");
    }
}

#[test]
fn train_learns_a_basis_better_than_the_mean_face_and_rejects_bad_input() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let model = base(d);
    let config = root().join("fit/default.toml");
    // `facefit train` with K = `k` on the scans in `scans`, into `out`.
    let train_cmd = |k: &str, scans: &Path, out: &Path| {
        let mut c = facefit();
        c.args(["train", "--components", k, "--model"])
            .arg(&model)
            .arg("--scans")
            .arg(scans)
            .arg("--out")
            .arg(out);
        c
    };
    run(facefit()
        .args(["synth", "--count", "8", "--seed", "1", "--model"])
        .arg(&model)
        .arg("--out")
        .arg(d.join("train")));
    run(facefit()
        .args([
            "synth",
            "--count",
            "4",
            "--seed",
            "2",
            "--neutral",
            "--model",
        ])
        .arg(&model)
        .arg("--out")
        .arg(d.join("held")));
    // Determinism: the same seed gives the same bytes.
    run(facefit()
        .args(["synth", "--count", "1", "--seed", "1", "--model"])
        .arg(&model)
        .arg("--out")
        .arg(d.join("again")));
    assert_eq!(
        std::fs::read(d.join("train/scan_0000.ply")).unwrap(),
        std::fs::read(d.join("again/scan_0000.ply")).unwrap()
    );

    let train = |out: &str| {
        let mut c = train_cmd("4", &d.join("train"), &d.join(out));
        c.args(["--max-iters", "2"]).arg("--config").arg(&config);
        c
    };
    let summary = run(&mut train("run"));
    for f in [
        "model.npz",
        "params.json",
        "train_log.jsonl",
        "checkpoint.bin",
        "report/loss.png",
        "report/error.png",
        "report/report.json",
    ] {
        assert!(d.join("run").join(f).is_file(), "{f} missing");
    }
    check_report(&d.join("run"), &summary, 2);
    // Training again into the finished run's folder: refused before any work, the run
    // untouched, unless --overwrite is given.
    let model_bytes = std::fs::read(d.join("run/model.npz")).unwrap();
    let e = fails(&mut train("run"));
    assert!(
        e.contains("holds a training run (checkpoint.bin, model.npz, params.json, train_log.jsonl, report/)")
            && e.contains("--resume")
            && e.contains("--overwrite"),
        "{e}"
    );
    assert_eq!(std::fs::read(d.join("run/model.npz")).unwrap(), model_bytes);
    let again = run(train("run").arg("--overwrite"));
    assert!(
        again.contains("trained 2 iterations")
            && again.contains("--overwrite: removed the earlier run's checkpoint.bin, model.npz, params.json, train_log.jsonl and report/"),
        "{again}"
    );
    assert_eq!(std::fs::read(d.join("run/model.npz")).unwrap(), model_bytes);
    // `facefit evaluate` of the run against the held-out scans, with `truth` as the
    // training truth.
    // (`evaluate_on`: against the scans in `heldout`, without the run's parameters.)
    let evaluate_on = |truth: &str, heldout: &str| {
        let mut c = facefit();
        c.args(["evaluate", "--model"])
            .arg(d.join("run/model.npz"))
            .arg("--base")
            .arg(&model)
            .arg("--train-truth")
            .arg(d.join(truth))
            .arg("--heldout")
            .arg(d.join(heldout));
        c
    };
    let evaluate = |truth: &str| {
        let mut c = evaluate_on(truth, "held");
        c.arg("--params").arg(d.join("run/params.json"));
        c
    };
    let json = d.join("eval.json");
    run(evaluate("train/truth.json").arg("--out").arg(&json));
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let (learned, mean) = (
        v["learned_mm"].as_f64().unwrap(),
        v["mean_face_mm"].as_f64().unwrap(),
    );
    assert!(
        learned < 0.9 * mean,
        "learned {learned} mm vs mean face {mean} mm"
    );
    assert!(v["neck"]["max_deg"].as_f64().unwrap() < 1.0, "{v}");
    // The held-out truth as the training truth: its identities are then training ones, so
    // the clean-PCA reference fits them exactly; said, and no ratio against it printed.
    let same = run(&mut evaluate_on("held/truth.json", "held"));
    assert!(
        same.contains("4 of the 4 held-out identities are training identities too")
            && !same.contains("vs clean PCA")
            && !same.contains("synth without --neutral"),
        "{same}"
    );
    // The training scans as the held-out set: not neutral, and every identity a
    // training one.
    let posed = run(&mut evaluate_on("train/truth.json", "train"));
    assert!(
        posed.contains("train/truth.json: the held-out scans were drawn with pose")
            && posed.contains("8 of the 8 held-out identities are training identities too"),
        "{posed}"
    );
    // The proper held-out set draws neither note.
    let clean = run(&mut evaluate("train/truth.json"));
    assert!(!clean.contains("note:"), "{clean}");
    // Parameters of scans the truth does not list: refused before any fit is reported.
    let out = evaluate("held/truth.json").output().unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(!out.status.success() && stdout.is_empty(), "{stdout}");
    assert!(
        stderr.contains("params.json: scans[4].file: \"scan_0004.ply\" is not in")
            && stderr.contains("held/truth.json"),
        "{stderr}"
    );

    // A base model of another K than the truth's coefficients: refused, naming the field.
    let ict = std::env::var_os("FACEFIT_ICT_DIR")
        .map_or_else(|| root().join("target/ict/FaceXModel"), PathBuf::from);
    let base5 = d.join("base5.npz");
    run(facefit()
        .arg("import-ict")
        .arg(&ict)
        .arg("--out")
        .arg(&base5)
        .args(["--identity-components", "5"]));
    let mut with_base5 = facefit();
    with_base5
        .args(["evaluate", "--model"])
        .arg(d.join("run/model.npz"))
        .arg("--base")
        .arg(&base5)
        .arg("--train-truth")
        .arg(d.join("train/truth.json"))
        .arg("--heldout")
        .arg(d.join("held"));
    let e = fails(&mut with_base5);
    assert!(
        e.contains(
            "train/truth.json: scans[0].params.identity: 20 coefficients, the base model has K = 5"
        ),
        "{e}"
    );

    // Interrupt after one iteration, resume: ends with the same parameters. The resumed
    // call names neither the recipe nor `--max-iters`: both come from the checkpoint.
    let stop = interrupted(train("split").arg("--stop-after").arg("1"));
    assert!(stop.contains("interrupted"), "{stop}");
    let resumed = run(train_cmd("4", &d.join("train"), &d.join("split"))
        .arg("--resume")
        .arg(d.join("split")));
    assert!(!resumed.contains("differs"), "{resumed}");
    check_report(&d.join("split"), &resumed, 2);
    assert_eq!(
        std::fs::read(d.join("run/params.json")).unwrap(),
        std::fs::read(d.join("split/params.json")).unwrap()
    );
    // A real SIGTERM once the iterations run: a checkpoint, exit status 130.
    let mut child = train_cmd("4", &d.join("train"), &d.join("signal"))
        .args(["--max-iters", "1000000"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut stdout = std::io::BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    while !line.contains("initialised") {
        line.clear();
        let n = std::io::BufRead::read_line(&mut stdout, &mut line).unwrap();
        assert!(n > 0, "train ended before its iterations");
    }
    std::thread::sleep(std::time::Duration::from_millis(500));
    let st = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(st.success());
    let mut rest = String::new();
    std::io::Read::read_to_string(&mut stdout, &mut rest).unwrap();
    assert_eq!(child.wait().unwrap().code(), Some(130), "{rest}");
    assert!(rest.contains("interrupted at iteration"), "{rest}");
    assert!(d.join("signal/checkpoint.bin").is_file());
    assert!(!d.join("signal/model.npz").exists());

    // Resumed with another recipe: said, key by key, before it goes on.
    let other = d.join("other.toml");
    let text = std::fs::read_to_string(&config).unwrap();
    std::fs::write(&other, text.replace("normal = 0.05", "normal = 0.06")).unwrap();
    interrupted(train("changed").arg("--stop-after").arg("1"));
    let resumed = run(train_cmd("4", &d.join("train"), &d.join("changed"))
        .args(["--max-iters", "2"])
        .arg("--config")
        .arg(&other)
        .arg("--resume")
        .arg(d.join("changed")));
    assert!(
        resumed.contains("other.toml differs") && resumed.contains("(weights.normal)"),
        "{resumed}"
    );

    // Resumed on other scans: refused before any work, naming what differs. One scan left
    // out, and one whose file holds another scan's coordinates.
    let resume_on = |scans: &Path| {
        let mut c = train_cmd("4", scans, &d.join("split"));
        c.arg("--resume").arg(d.join("split"));
        c
    };
    let fewer = d.join("fewer");
    std::fs::create_dir_all(&fewer).unwrap();
    for i in 1..8 {
        let f = format!("scan_{i:04}.ply");
        std::fs::copy(d.join("train").join(&f), fewer.join(&f)).unwrap();
    }
    let e = fails(&mut resume_on(&fewer));
    assert!(
        e.contains("fewer") && e.contains("7 scans, where the run was trained on 8"),
        "{e}"
    );
    std::fs::copy(d.join("train/scan_0002.ply"), fewer.join("scan_0000.ply")).unwrap();
    let e = fails(&mut resume_on(&fewer));
    assert!(
        e.contains("scan_0000.ply's coordinates differ") && e.contains("split/checkpoint.bin"),
        "{e}"
    );
    // Resumed with another base model (the same import stored in f32, so every template
    // coordinate moves by its rounding): refused, naming the flag.
    let rounded = d.join("base_f32.npz");
    run(facefit()
        .arg("import-ict")
        .arg(&ict)
        .arg("--out")
        .arg(&rounded)
        .args(["--identity-components", "20", "--f32"]));
    let mut other_base = facefit();
    other_base
        .args(["train", "--components", "4", "--model"])
        .arg(&rounded)
        .arg("--scans")
        .arg(d.join("train"))
        .arg("--out")
        .arg(d.join("split"))
        .arg("--resume")
        .arg(d.join("split"));
    let e = fails(&mut other_base);
    assert!(
        e.contains("--model")
            && e.contains("base_f32.npz")
            && e.contains("template, expressions or skin weights"),
        "{e}"
    );
    // A run trained on a region resumes on it without `--region`, and says so; naming
    // another is noted.
    interrupted(train("regional").args(["--region", "face", "--stop-after", "1"]));
    let resumed = run(train_cmd("4", &d.join("train"), &d.join("regional"))
        .arg("--resume")
        .arg(d.join("regional")));
    assert!(
        resumed.contains("(vertex term on region face)") && !resumed.contains("differs"),
        "{resumed}"
    );
    let resumed = run(train_cmd("4", &d.join("train"), &d.join("regional"))
        .args(["--region", "head_and_neck", "--resume"])
        .arg(d.join("regional")));
    assert!(
        resumed.contains("--region head_and_neck differs") && resumed.contains("(face)"),
        "{resumed}"
    );

    // Without `--config`, from a folder with no `fit/` in it: the built-in recipe.
    let fit_out = run(facefit()
        .current_dir(d)
        .args(["fit", "--max-iters", "1", "--model"])
        .arg(d.join("run/model.npz"))
        .arg("--scans")
        .arg(d.join("held"))
        .arg("--out")
        .arg(d.join("fit.json")));
    assert!(fit_out.contains("overall: RMS"), "{fit_out}");

    // A loss that turns non-finite: a run checkpointed at iteration 2 goes on with a
    // learning rate that throws the basis to 1e200 in one step. It stops saying so, and the
    // checkpoint on disk is still the last one whose loss was finite, from which a sane
    // recipe resumes.
    let text = std::fs::read_to_string(&config).unwrap();
    let every = d.join("every.toml");
    std::fs::write(
        &every,
        text.replace("checkpoint_every = 50", "checkpoint_every = 1"),
    )
    .unwrap();
    let wild = d.join("wild.toml");
    let wild_text =
        std::fs::read_to_string(&every)
            .unwrap()
            .replacen("basis = ", "basis = 1e200 # ", 1);
    std::fs::write(&wild, &wild_text).unwrap();
    assert!(wild_text.contains("basis = 1e200"));
    let wild_run = |cfg: &Path, extra: &[&str]| {
        let mut c = train_cmd("4", &d.join("train"), &d.join("wild"));
        c.arg("--config").arg(cfg).args(extra);
        c
    };
    let iteration_on_disk = || {
        let bytes = std::fs::read(d.join("wild/checkpoint.bin")).unwrap();
        let nl = bytes.iter().position(|&b| b == b'\n').unwrap();
        let header: serde_json::Value = serde_json::from_slice(&bytes[..nl]).unwrap();
        header["iteration"].as_u64().unwrap()
    };
    interrupted(&mut wild_run(&every, &["--stop-after", "2"]));
    assert_eq!(iteration_on_disk(), 2);
    // A periodic checkpoint is written beside the checkpoint and renamed onto it once its
    // step has succeeded: nothing is left beside it.
    let next = d.join("wild/.checkpoint.next.bin");
    assert!(!next.exists());
    let resume = d.join("wild");
    let out = wild_run(&wild, &["--resume", resume.to_str().unwrap()])
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{e}");
    assert!(
        e.contains("non-finite at iteration 3")
            && e.contains("the checkpoint it resumed from")
            && e.contains("wild/checkpoint.bin (iteration 2), is kept"),
        "{e}"
    );
    assert_eq!(iteration_on_disk(), 2);
    assert!(
        !next.exists(),
        "the failed step's checkpoint was left beside the good one"
    );
    let resumed = run(&mut wild_run(
        &config,
        &["--max-iters", "3", "--resume", resume.to_str().unwrap()],
    ));
    // The checkpoint kept is the one written under every.toml, not wild.toml.
    assert!(
        resumed.contains("(checkpoint_every, max_iters)"),
        "{resumed}"
    );
    assert!(d.join("wild/model.npz").is_file());

    // Bad input, each named.
    let empty = d.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let e = fails(
        train_cmd("2", &empty, &d.join("x"))
            .arg("--config")
            .arg(&config),
    );
    assert!(e.contains("empty") && e.contains("no .obj or .ply"), "{e}");
    let e = fails(
        train_cmd("2", &d.join("missing"), &d.join("x"))
            .arg("--config")
            .arg(&config),
    );
    assert!(e.contains("missing"), "{e}");
    let text = std::fs::read_to_string(&config).unwrap();
    for (name, bad, want) in [
        (
            "neg.toml",
            text.replace("normal = 0.05", "normal = -0.05"),
            "weights.normal",
        ),
        (
            "unknown.toml",
            format!("{text}\nlearnin_rate = 1\n"),
            "learnin_rate",
        ),
        (
            "region.toml",
            text.replace("surface_region = \"face\"", "surface_region = \"fac\""),
            "surface_region: region \"fac\" is not in the model",
        ),
    ] {
        let p = d.join(name);
        std::fs::write(&p, bad).unwrap();
        let e = fails(
            train_cmd("2", &d.join("train"), &d.join("x"))
                .arg("--config")
                .arg(&p),
        );
        assert!(e.contains(name) && e.contains(want), "{e}");
    }
    // A run folder that cannot be made: refused before the initialisation runs.
    let file = d.join("a-file");
    std::fs::write(&file, "").unwrap();
    let out = train_cmd("2", &d.join("train"), &file).output().unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(
        !out.status.success() && stderr.contains("a-file"),
        "{stderr}"
    );
    assert!(!stdout.contains("initialised"), "{stdout}");
    // A data region the model does not have: named, before the scans are read.
    let e = fails(train_cmd("2", &d.join("missing"), &d.join("x")).args(["--region", "nose"]));
    assert!(
        e.contains("--region: region \"nose\" is not in the model"),
        "{e}"
    );
    let bad_scans = d.join("bad");
    std::fs::create_dir_all(&bad_scans).unwrap();
    std::fs::copy(d.join("train/scan_0000.ply"), bad_scans.join("a.ply")).unwrap();
    std::fs::write(
        bad_scans.join("b.obj"),
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
    )
    .unwrap();
    let e = fails(
        train_cmd("1", &bad_scans, &d.join("x"))
            .arg("--config")
            .arg(&config),
    );
    assert!(e.contains("b.obj") && e.contains("vertices"), "{e}");
    std::fs::remove_file(bad_scans.join("b.obj")).unwrap();
    let obj = d.join("nan.obj");
    run(facefit()
        .args(["synth", "--count", "1", "--format", "obj", "--model"])
        .arg(&model)
        .arg("--out")
        .arg(d.join("objs")));
    let t = std::fs::read_to_string(d.join("objs/scan_0000.obj")).unwrap();
    let pos = t.find("\nv ").unwrap() + 3;
    std::fs::write(
        &obj,
        format!(
            "{}nan{}",
            &t[..pos],
            &t[pos + t[pos..].find(' ').unwrap()..]
        ),
    )
    .unwrap();
    std::fs::rename(&obj, bad_scans.join("nan.obj")).unwrap();
    let e = fails(
        train_cmd("1", &bad_scans, &d.join("x"))
            .arg("--config")
            .arg(&config),
    );
    assert!(e.contains("nan.obj"), "{e}");
    std::fs::remove_file(bad_scans.join("nan.obj")).unwrap();
    // The right vertex count but another face list (the first face's corners swapped).
    let first_face = t.find("\nf ").unwrap() + 1;
    let line_end = first_face + t[first_face..].find('\n').unwrap();
    let mut corners: Vec<&str> = t[first_face + 2..line_end].split(' ').collect();
    corners.swap(0, 1);
    std::fs::write(
        bad_scans.join("faces.obj"),
        format!(
            "{}f {}{}",
            &t[..first_face],
            corners.join(" "),
            &t[line_end..]
        ),
    )
    .unwrap();
    let e = fails(&mut train_cmd("1", &bad_scans, &d.join("x")));
    assert!(e.contains("faces.obj") && e.contains("face 0 is"), "{e}");
    std::fs::remove_file(bad_scans.join("faces.obj")).unwrap();
    // A truncated scan: named once, with the element where its data ran out.
    let ply = std::fs::read(d.join("train/scan_0001.ply")).unwrap();
    std::fs::write(bad_scans.join("cut.ply"), &ply[..ply.len() / 2]).unwrap();
    let e = fails(&mut train_cmd("1", &bad_scans, &d.join("x")));
    assert_eq!(e.matches("cut.ply").count(), 1, "{e}");
    assert!(
        e.contains("element '") && e.contains("unexpected end of data"),
        "{e}"
    );
    assert!(
        !d.join("x").exists(),
        "a run folder was made before the input was checked"
    );
}

/// `synth` refuses ranges it cannot draw from, naming the flag, before it writes anything,
/// and says where an angle range reaches past the model's joint limits.
#[test]
fn synth_refuses_impossible_ranges_naming_the_flag() {
    let tmp = tempfile::tempdir().unwrap();
    let model = root().join("assets/ict-lite.npz");
    let out = tmp.path().join("scans");
    let synth = |extra: &[&str]| {
        let mut c = facefit();
        c.args(["synth", "--count", "2", "--model"])
            .arg(&model)
            .arg("--out")
            .arg(&out)
            .args(extra);
        c
    };
    for (flag, value, want) in [
        ("--noise-mm", "nan", "finite number ≥ 0"),
        ("--neck-deg", "-5", "finite number ≥ 0"),
        ("--translation-cm", "inf", "finite number ≥ 0"),
        ("--translation-cm", "1e300", "within ±1000 cm (10 m)"),
        ("--expression-intensity", "1.5", "[0, 1]"),
        ("--active-expressions", "54", "53 expressions"),
    ] {
        let e = fails(&mut synth(&[&format!("{flag}={value}")]));
        assert!(e.contains(flag) && e.contains(want), "{flag}: {e}");
        assert!(!out.exists(), "{flag}: wrote before refusing");
    }
    let said = run(&mut synth(&["--neck-deg", "60"]));
    assert!(
        said.contains("--neck-deg 60 reaches past the neck limits") && said.contains("clamped"),
        "{said}"
    );
    let quiet = run(&mut synth(&["--neck-deg", "10", "--overwrite"]));
    assert!(!quiet.contains("note:"), "{quiet}");
}

/// The names of the entries of folder `dir`, sorted.
fn entries(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
}

/// The iterations of a run's log, in file order.
fn logged(run_dir: &Path) -> Vec<u64> {
    std::fs::read_to_string(run_dir.join("train_log.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["iteration"]
                .as_u64()
                .unwrap()
        })
        .collect()
}

/// `synth` never mixes two draws in one folder: a folder that holds scans or truth.json
/// is refused before any work unless --overwrite is given, which removes them first; a
/// folder with other mesh files is refused either way. A neutral draw refuses the flags
/// it would ignore and records the ranges it applied (none), and --count is capped.
#[test]
fn synth_keeps_one_draw_per_folder() {
    let tmp = tempfile::tempdir().unwrap();
    let model = root().join("assets/ict-lite.npz");
    let out = tmp.path().join("scans");
    let synth = |args: &[&str]| {
        let mut c = facefit();
        c.args(["synth", "--model"])
            .arg(&model)
            .arg("--out")
            .arg(&out)
            .args(args);
        c
    };
    run(&mut synth(&["--count", "4", "--seed", "1"]));
    let truth_before = std::fs::read(out.join("truth.json")).unwrap();
    let e = fails(&mut synth(&["--count", "2", "--seed", "9"]));
    assert!(
        e.contains(
            "holds 4 scans (scan_0000.ply … scan_0003.ply) and truth.json of an earlier draw"
        ) && e.contains("--overwrite"),
        "{e}"
    );
    assert_eq!(std::fs::read(out.join("truth.json")).unwrap(), truth_before);
    let said = run(&mut synth(&["--count", "2", "--seed", "9", "--overwrite"]));
    assert!(
        said.contains(
            "--overwrite: removed 4 scans (scan_0000.ply … scan_0003.ply) and truth.json"
        ),
        "{said}"
    );
    assert_eq!(
        entries(&out),
        ["scan_0000.ply", "scan_0001.ply", "truth.json"]
    );
    let truth: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("truth.json")).unwrap()).unwrap();
    assert_eq!(truth["scans"].as_array().unwrap().len(), 2);
    assert_eq!(truth["options"]["seed"], 9);
    // truth.json alone counts as a draw; a mesh file of another name is never removed.
    std::fs::remove_file(out.join("scan_0000.ply")).unwrap();
    std::fs::remove_file(out.join("scan_0001.ply")).unwrap();
    let e = fails(&mut synth(&["--count", "2"]));
    assert!(e.contains("holds truth.json of an earlier draw"), "{e}");
    std::fs::write(out.join("face.obj"), "v 0 0 0\n").unwrap();
    let e = fails(&mut synth(&["--count", "2", "--overwrite"]));
    assert!(
        e.contains("holds mesh files synth did not write (face.obj)"),
        "{e}"
    );
    assert_eq!(entries(&out), ["face.obj", "truth.json"]);

    // --neutral with a flag it would ignore: refused by the parser, nothing written.
    let held = tmp.path().join("held");
    for flag in [
        "--noise-mm=0.2",
        "--neck-deg=5",
        "--translation-cm=1",
        "--active-expressions=2",
    ] {
        let mut c = facefit();
        c.args(["synth", "--count", "2", "--neutral", flag, "--model"])
            .arg(&model)
            .arg("--out")
            .arg(&held);
        let e = fails(&mut c);
        let name = flag.split('=').next().unwrap();
        assert!(
            e.contains("'--neutral' cannot be used with") && e.contains(name),
            "{flag}: {e}"
        );
        assert!(!held.exists());
    }
    let mut c = facefit();
    c.args(["synth", "--count", "1", "--neutral", "--model"])
        .arg(&model)
        .arg("--out")
        .arg(&held);
    run(&mut c);
    let truth: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(held.join("truth.json")).unwrap()).unwrap();
    let o = &truth["options"];
    assert_eq!(o["neutral"], true, "{o}");
    for key in [
        "noise_mm",
        "expression_intensity",
        "neck_deg",
        "jaw_deg",
        "eye_deg",
        "translation_cm",
    ] {
        assert_eq!(o[key].as_f64(), Some(0.0), "{key}: {o}");
    }
    assert_eq!(o["active_expressions"], 0, "{o}");

    for count in ["0", "1000001", "18446744073709551615"] {
        let e = fails(&mut synth(&["--count", count, "--overwrite"]));
        assert!(e.contains("from 1 to 1000000"), "{count}: {e}");
    }
    let file = tmp.path().join("a-file");
    std::fs::write(&file, "").unwrap();
    let mut c = facefit();
    c.args(["synth", "--count", "1", "--model"])
        .arg(&model)
        .arg("--out")
        .arg(&file);
    let e = fails(&mut c);
    assert!(e.contains("a-file: not a folder"), "{e}");
}

/// `evaluate` checks the training truth (and the held-out one) against its schema and
/// the base model before any fit, naming the file and the field.
#[test]
fn evaluate_checks_the_truth_against_the_base_model() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let model = root().join("assets/ict-lite.npz");
    for (dir, extra) in [("train", &[][..]), ("held", &["--neutral"][..])] {
        run(facefit()
            .args(["synth", "--count", "2", "--seed", "3", "--model"])
            .arg(&model)
            .arg("--out")
            .arg(d.join(dir))
            .args(extra));
    }
    let evaluate = |truth: &Path| {
        let mut c = facefit();
        c.args(["evaluate", "--model"])
            .arg(&model)
            .arg("--base")
            .arg(&model)
            .arg("--train-truth")
            .arg(truth)
            .arg("--heldout")
            .arg(d.join("held"));
        c
    };
    let good = run(&mut evaluate(&d.join("train/truth.json")));
    assert!(good.contains("held-out identities: 2"), "{good}");
    let truth: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("train/truth.json")).unwrap())
            .unwrap();
    type Edit = fn(&mut serde_json::Value);
    let cases: [(&str, Edit, &str); 10] = [
        (
            "short",
            |t| {
                t["scans"][0]["params"]["identity"]
                    .as_array_mut()
                    .unwrap()
                    .truncate(3)
            },
            "scans[0].params.identity: 3 coefficients, the base model has K = 20",
        ),
        (
            "empty",
            |t| t["scans"][1]["params"]["identity"] = serde_json::json!([]),
            "scans[1].params.identity: 0 coefficients, the base model has K = 20",
        ),
        (
            "long",
            |t| {
                t["scans"][0]["params"]["identity"]
                    .as_array_mut()
                    .unwrap()
                    .push(0.5.into())
            },
            "scans[0].params.identity: 21 coefficients, the base model has K = 20",
        ),
        (
            "format",
            |t| t["format"] = "facefit-truth".into(),
            "format: \"facefit-truth\", expected \"facefit-synth-truth\"",
        ),
        (
            "version",
            |t| t["version"] = 2.into(),
            "version: 2, this reader reads version 1",
        ),
        (
            "units",
            |t| t["units"] = "mm".into(),
            "units: \"mm\", expected \"cm\"",
        ),
        (
            "neck",
            |t| t["scans"][0]["params"]["pose"]["neck"][1] = 1e308.into(),
            "scans[0].params.pose.neck[1]: 1e308 rad, expected an angle within ±π",
        ),
        (
            "no_jaw",
            |t| {
                t["scans"][1]["params"]["pose"]
                    .as_object_mut()
                    .unwrap()
                    .remove("jaw");
            },
            "scans[1].params.pose.jaw: absent, expected the angles of all 4 joints",
        ),
        (
            "expression",
            |t| t["scans"][1]["params"]["expression"]["noSuchShape"] = 0.5.into(),
            "scans[1].params: expression.noSuchShape: no such expression in the model",
        ),
        (
            "twice",
            |t| t["scans"][1]["file"] = t["scans"][0]["file"].clone(),
            "scans[1].file: \"scan_0000.ply\" is listed twice (also scans[0])",
        ),
    ];
    for (name, edit, want) in cases {
        let mut t = truth.clone();
        edit(&mut t);
        let path = d.join(format!("{name}.json"));
        std::fs::write(&path, serde_json::to_string(&t).unwrap()).unwrap();
        let out = evaluate(&path).output().unwrap();
        let (stdout, stderr) = (
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr),
        );
        assert!(
            !out.status.success() && stdout.is_empty(),
            "{name}: {stdout}"
        );
        assert!(
            stderr.contains(&format!("{name}.json: {want}")),
            "{name}: {stderr}"
        );
    }
    // The held-out truth is checked as well.
    let mut t: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("held/truth.json")).unwrap()).unwrap();
    t["scans"][0]["params"]["identity"] = serde_json::json!([1.0]);
    std::fs::write(d.join("held/truth.json"), t.to_string()).unwrap();
    let e = fails(&mut evaluate(&d.join("train/truth.json")));
    assert!(
        e.contains("held/truth.json: scans[0].params.identity: 1 coefficients"),
        "{e}"
    );
}

/// Runs a command that must fail before any work: non-zero status, nothing on stdout (no
/// fit reported), no panic, and `want` in the error; returns the error.
fn refused(cmd: &mut Command, want: &str) -> String {
    let out = cmd.output().unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    );
    assert!(!out.status.success(), "{want}: succeeded: {stdout}");
    assert!(
        stderr.contains(want) && !stderr.contains("panicked"),
        "expected {want:?} in: {stderr}"
    );
    assert!(stdout.is_empty(), "{want}: work was done: {stdout}");
    assert_eq!(stderr.trim_end().lines().count(), 1, "{stderr}");
    stderr
}

/// `fit` and `evaluate` refuse input that does not belong together before any work, with
/// the file, the field and what was expected named, and leave an earlier output as it was:
/// a scan in two formats, an output folder that is missing or an output that is a folder,
/// a learned model of another mesh than the base, a file of another format given as the
/// truth or the parameters, and parameters that do not match the model or the truth.
#[test]
fn fit_and_evaluate_refuse_mismatched_input_before_any_work() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let model = root().join("assets/ict-lite.npz");
    run(facefit()
        .args(["synth", "--count", "2", "--seed", "3", "--model"])
        .arg(&model)
        .arg("--out")
        .arg(d.join("train")));
    run(facefit()
        .args([
            "synth",
            "--count",
            "2",
            "--seed",
            "4",
            "--neutral",
            "--model",
        ])
        .arg(&model)
        .arg("--out")
        .arg(d.join("held")));
    let fit_with = |model: &Path, scans: &Path, out: &Path| {
        let mut c = facefit();
        c.args(["fit", "--max-iters", "0", "--model"])
            .arg(model)
            .arg("--scans")
            .arg(scans)
            .arg("--out")
            .arg(out);
        c
    };
    let fit = |scans: &Path, out: &Path| fit_with(&model, scans, out);
    // `facefit info` summarises the ground truth.
    let said = run(facefit().arg("info").arg(d.join("train/truth.json")));
    assert!(
        said.contains("(synth ground truth, facefit-synth-truth v1)")
            && said.contains("seed 3: noise 0.5 mm")
            && said.contains("scans 2 (scan_0000.ply … scan_0001.ply), identity K = 20"),
        "{said}"
    );
    // pose --scan: synth's ground truth of a scan, posed with the base model, is the
    // scan without its noise (0.5 mm per coordinate: about 0.87 mm RMS per vertex); by
    // name, by stem and by index the same mesh.
    let truth_json = d.join("train/truth.json");
    let pose_scan = |scan: &str, out: &Path| {
        let mut c = facefit();
        c.args(["pose", "--model"])
            .arg(&model)
            .arg("--params")
            .arg(&truth_json)
            .args(["--scan", scan, "--out"])
            .arg(out);
        c
    };
    let (by_name, by_index) = (d.join("clean_name.ply"), d.join("clean_index.ply"));
    run(&mut pose_scan("scan_0001.ply", &by_name));
    run(&mut pose_scan("1", &by_index));
    assert_eq!(
        std::fs::read(&by_name).unwrap(),
        std::fs::read(&by_index).unwrap()
    );
    run(&mut pose_scan("scan_0001", &by_index));
    assert_eq!(
        std::fs::read(&by_name).unwrap(),
        std::fs::read(&by_index).unwrap()
    );
    let clean = facefit_mesh::read_mesh(&by_name).unwrap();
    let noisy = facefit_mesh::read_mesh(d.join("train/scan_0001.ply")).unwrap();
    let rms_mm = 10.0
        * (clean
            .positions
            .iter()
            .zip(&noisy.positions)
            .map(|(a, b)| (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>())
            .sum::<f64>()
            / clean.positions.len() as f64)
            .sqrt();
    assert!(
        (0.75..1.0).contains(&rms_mm),
        "clean against noisy scan: {rms_mm} mm RMS"
    );
    refused(
        &mut pose_scan("scan_0007", &by_name),
        "--scan scan_0007: not a scan of ",
    );
    let mut without = facefit();
    without
        .args(["pose", "--model"])
        .arg(&model)
        .arg("--params")
        .arg(&truth_json)
        .arg("--out")
        .arg(&by_name);
    refused(
        &mut without,
        "the parameters of 2 scan(s); choose one with --scan NAME",
    );
    let params = d.join("params.json");
    // A hidden file named like a scan (macOS's `._NAME` beside a copied file) is skipped.
    let apple_double = d.join("train/._scan_0000.ply");
    std::fs::write(&apple_double, b"\x00\x05\x16\x07\x00\x02\x00\x00").unwrap();
    let said = run(&mut fit(&d.join("train"), &params));
    assert!(said.contains("over 2 scans"), "{said}");
    std::fs::remove_file(&apple_double).unwrap();
    // fit --picture: the per-vertex error heatmap, front and side with a colour bar; its
    // figures are those of the fits (the largest per-vertex RMS is at least the overall
    // RMS); refused before any work where it is no PNG or is the --out file; kept whole
    // when a later fit is refused.
    let png = d.join("fit_error.png");
    let said = run(fit(&d.join("train"), &params).arg("--picture").arg(&png));
    let (w, h) = image::image_dimensions(&png).unwrap();
    assert!(
        w >= 2 * 512 + 60 && h >= 512 + 40,
        "fit_error.png is {w}×{h}"
    );
    let figure = |key: &str| -> f64 {
        let at = said.find(key).unwrap_or_else(|| panic!("{key}: {said}")) + key.len();
        said[at..].split(' ').next().unwrap().parse().unwrap()
    };
    let (overall, max, median) = (
        figure("overall: RMS "),
        figure("per-vertex RMS error, max "),
        figure("median "),
    );
    assert!(
        0.0 < median && median <= max && overall <= max + 0.005,
        "overall {overall}, max {max}, median {median}: {said}"
    );
    let picture = std::fs::read(&png).unwrap();
    refused(
        fit(&d.join("train"), &params)
            .arg("--picture")
            .arg(d.join("fit_error.jpg")),
        "pictures are written as PNG",
    );
    let both = d.join("both.png");
    refused(
        fit(&d.join("train"), &both).arg("--picture").arg(&both),
        "is also the --out file",
    );
    assert!(!both.exists());
    let keep = d.join("keep.json");
    std::fs::write(&keep, "earlier output\n").unwrap();
    let kept = || assert_eq!(std::fs::read_to_string(&keep).unwrap(), "earlier output\n");

    // fit: one scan in two formats, refused naming both files.
    let twice = d.join("twice");
    std::fs::create_dir_all(&twice).unwrap();
    for (from, to) in [
        ("scan_0000.ply", "scan_0000.ply"),
        ("scan_0001.ply", "scan_0001.ply"),
    ] {
        std::fs::copy(d.join("train").join(from), twice.join(to)).unwrap();
    }
    let mesh = facefit_mesh::read_mesh(twice.join("scan_0000.ply")).unwrap();
    facefit_mesh::write_mesh(twice.join("scan_0000.obj"), &mesh).unwrap();
    refused(
        &mut fit(&twice, &keep),
        "twice: scan_0000.obj and scan_0000.ply are one scan name in two files",
    );
    kept();
    refused(
        fit(&twice, &keep).arg("--picture").arg(&png),
        "are one scan name in two files",
    );
    kept();
    assert_eq!(std::fs::read(&png).unwrap(), picture);
    // fit: a scan in millimetres (10× the model's centimetres), refused naming it: fitted,
    // its scale would be absorbed as identity.
    // A folder of the first training scan as it is and the second moved by `f`.
    let moved = |name: &str, f: fn([f64; 3]) -> [f64; 3]| {
        let dir = d.join(name);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::copy(d.join("train/scan_0000.ply"), dir.join("scan_0000.ply")).unwrap();
        let mut mesh = facefit_mesh::read_mesh(d.join("train/scan_0001.ply")).unwrap();
        for p in &mut mesh.positions {
            *p = f(*p);
        }
        facefit_mesh::write_mesh(dir.join("scan_0001.ply"), &mesh).unwrap();
        dir
    };
    let mm = moved("mm", |p| p.map(|x| 10.0 * x));
    let e = refused(&mut fit(&mm, &keep), "scan_0001.ply: its vertices lie ");
    assert!(
        e.contains("× the model template's")
            && e.contains("a scan in millimetres is 10× too large"),
        "{e}"
    );
    kept();
    // fit: a scan in other axes (z up: turned 90° about x), refused naming it: no pose
    // within the neck's limits explains the turn, and the fit would end centimetres off.
    let z_up = moved("z_up", |p| [p[0], -p[2], p[1]]);
    let e = refused(
        &mut fit(&z_up, &keep),
        "scan_0001.ply: its best rigid alignment with the model's template turns it by [",
    );
    assert!(
        e.contains("past what the model's neck reaches (x [") && e.contains("y up, z forward"),
        "{e}"
    );
    kept();
    // fit: a mirror image (x flipped, as a left-handed export writes it), refused naming
    // it: no rotation fits it, and the basis would learn the flip.
    let mirrored = moved("mirrored", |p| [-p[0], p[1], p[2]]);
    let e = refused(
        &mut fit(&mirrored, &keep),
        "scan_0001.ply: it is a mirror image of the model's template",
    );
    assert!(e.contains("was one axis flipped on export?"), "{e}");
    kept();
    // fit: an output that is a folder, or in a folder that does not exist.
    refused(&mut fit(&d.join("train"), &twice), "--out: ");
    let e = refused(
        &mut fit(&d.join("train"), &d.join("no/params.json")),
        "--out: ",
    );
    assert!(
        e.contains("no/params.json: the folder") && e.contains("does not exist"),
        "{e}"
    );
    assert!(!d.join("no").exists());
    // fit: an output that is one of its inputs or another kind of file, refused with the
    // inputs kept (before, `--out scans/scan_0000.ply` replaced a scan with the parameters'
    // JSON and `--out scans/truth.json` the ground truth).
    let scan = d.join("train/scan_0000.ply");
    let (scan_bytes, truth_bytes) = (
        std::fs::read(&scan).unwrap(),
        std::fs::read(d.join("train/truth.json")).unwrap(),
    );
    refused(
        &mut fit(&d.join("train"), &scan),
        "scan_0000.ply: a .ply name, but this output is JSON; expected a .json file",
    );
    refused(
        &mut fit(&d.join("train"), &model),
        "ict-lite.npz: is the --model file",
    );
    refused(
        &mut fit(&d.join("train"), &d.join("train/truth.json")),
        "truth.json: holds a \"facefit-synth-truth\" file, which this command would replace",
    );
    assert_eq!(std::fs::read(&scan).unwrap(), scan_bytes);
    assert_eq!(
        std::fs::read(d.join("train/truth.json")).unwrap(),
        truth_bytes
    );
    // A model with one vertex more than the scans (unused by its faces).
    let mut m = facefit_model::file::load(&model).unwrap();
    let v = m.n_vertices();
    m.template.push([0.0; 3]);
    m.skin_weights.push(m.skin_weights[0]);
    for basis in [&mut m.identity_basis, &mut m.expression_basis] {
        let old = basis.clone();
        *basis = faer::Mat::from_fn(3 * v + 3, old.ncols(), |r, c| {
            if r < 3 * v { old[(r, c)] } else { 0.0 }
        });
    }
    let wider = d.join("wider.npz");
    facefit_model::file::save(&m, &wider).unwrap();
    refused(
        &mut fit_with(&wider, &d.join("train"), &keep),
        &format!(".ply: {v} vertices, the model has {}", v + 1),
    );
    kept();

    // evaluate, with the fitted parameters.
    let evaluate = |learned: &Path, truth: &Path, params: &Path, out: &Path| {
        let mut c = facefit();
        c.args(["evaluate", "--base"])
            .arg(&model)
            .arg("--model")
            .arg(learned)
            .arg("--train-truth")
            .arg(truth)
            .arg("--heldout")
            .arg(d.join("held"))
            .arg("--params")
            .arg(params)
            .arg("--out")
            .arg(out);
        c
    };
    let truth = d.join("train/truth.json");
    let good = run(&mut evaluate(&model, &truth, &params, &d.join("eval.json")));
    assert!(good.contains("neck angles: max error"), "{good}");
    // --picture: two rows of front and side views (learned basis, then clean PCA), each
    // 512 pixels tall, coloured by their own errors.
    let png = d.join("held.png");
    let said = run(evaluate(&model, &truth, &params, &d.join("eval.json"))
        .arg("--picture")
        .arg(&png));
    assert!(said.contains(&format!("wrote {}", png.display())), "{said}");
    let img = image::open(&png).unwrap().to_rgb8();
    assert!(
        img.width() >= 1024 && img.height() >= 2 * 512,
        "{:?}",
        img.dimensions()
    );
    let picture = std::fs::read(&png).unwrap();
    refused(
        evaluate(&model, &truth, &params, &png)
            .arg("--picture")
            .arg(&png),
        "is also the --out file",
    );
    refused(
        evaluate(&model, &truth, &params, &d.join("eval.json"))
            .arg("--picture")
            .arg(d.join("held.jpg")),
        "pictures are written as PNG",
    );
    // A failed evaluation keeps the earlier picture.
    let _ = evaluate(
        &d.join("no_model.npz"),
        &truth,
        &params,
        &d.join("eval.json"),
    )
    .arg("--picture")
    .arg(&png)
    .output()
    .unwrap();
    assert_eq!(std::fs::read(&png).unwrap(), picture);
    refused(&mut evaluate(&model, &truth, &params, &twice), "--out: ");
    // evaluate: the figures written over an input, or over parameters, refused.
    refused(
        &mut evaluate(&model, &truth, &params, &truth),
        "truth.json: is the --train-truth file",
    );
    refused(
        &mut evaluate(&model, &truth, &params, &params),
        "params.json: is the --params file",
    );
    let other_params = d.join("params_copy.json");
    std::fs::copy(&params, &other_params).unwrap();
    refused(
        &mut evaluate(&model, &truth, &params, &other_params),
        "params_copy.json: holds a \"facefit-scan-params\" file",
    );
    assert_eq!(
        std::fs::read(d.join("train/truth.json")).unwrap(),
        truth_bytes
    );
    refused(
        &mut evaluate(&model, &truth, &params, &d.join("no/eval.json")),
        "does not exist",
    );
    assert!(!d.join("no").exists());
    refused(
        &mut evaluate(&wider, &truth, &params, &keep),
        &format!("wider.npz: {} vertices and", v + 1),
    );
    kept();
    refused(
        &mut evaluate(&model, &params, &params, &keep),
        "params.json: format: \"facefit-scan-params\", expected \"facefit-synth-truth\"",
    );
    kept();
    refused(
        &mut evaluate(&model, &truth, &truth, &keep),
        "train/truth.json: format: \"facefit-synth-truth\", expected \"facefit-scan-params\"",
    );
    kept();
    let fitted: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&params).unwrap()).unwrap();
    type Edit = fn(&mut serde_json::Value);
    let cases: [(&str, Edit, &str); 9] = [
        (
            "version",
            |p| p["version"] = 2.into(),
            "version: 2, this reader reads version 1",
        ),
        (
            "empty",
            |p| p["scans"] = serde_json::json!([]),
            "scans: empty, expected one entry per training scan",
        ),
        (
            "short",
            |p| {
                p["scans"][0]["params"]["identity"]
                    .as_array_mut()
                    .unwrap()
                    .pop();
            },
            "scans[0].params.identity: 19 coefficients, --model has K = 20",
        ),
        (
            "other",
            |p| p["scans"][1]["file"] = "scan_0007.ply".into(),
            "scans[1].file: \"scan_0007.ply\" is not in",
        ),
        (
            "twice",
            |p| p["scans"][1]["file"] = p["scans"][0]["file"].clone(),
            "scans[1].file: \"scan_0000.ply\" is listed twice (also scans[0])",
        ),
        (
            "fewer",
            |p| {
                p["scans"].as_array_mut().unwrap().pop();
            },
            "scans: 1 entry, ",
        ),
        (
            "neck",
            |p| {
                p["scans"][1]["params"]["pose"]
                    .as_object_mut()
                    .unwrap()
                    .remove("neck");
            },
            "scans[1].params.pose.neck: absent",
        ),
        (
            "expression",
            |p| p["scans"][0]["params"]["expression"]["jawOpn"] = 0.5.into(),
            "scans[0].params: expression.jawOpn: no such expression in the model (did you mean jawOpen?)",
        ),
        (
            "array",
            |p| *p = serde_json::json!([p.clone()]),
            "not a JSON object",
        ),
    ];
    for (name, edit, want) in cases {
        let mut p = fitted.clone();
        edit(&mut p);
        let path = d.join(format!("{name}.json"));
        std::fs::write(&path, serde_json::to_string(&p).unwrap()).unwrap();
        refused(
            &mut evaluate(&model, &truth, &path, &keep),
            &format!("{name}.json: {want}"),
        );
        kept();
    }
    let e = refused(
        &mut evaluate(&model, &truth, &d.join("fewer.json"), &keep),
        "train/truth.json lists 2 scans (scan_0001.ply without one)",
    );
    assert!(
        e.contains("expected the parameters of every training scan"),
        "{e}"
    );
    // A number beyond f64 (how an infinity reads in JSON).
    let text = serde_json::to_string(&fitted).unwrap();
    let at = text.find("\"neck\":[").unwrap() + "\"neck\":[".len();
    let huge = d.join("huge.json");
    std::fs::write(&huge, format!("{}1e999,{}", &text[..at], &text[at..])).unwrap();
    refused(
        &mut evaluate(&model, &truth, &huge, &keep),
        "huge.json: scans[0].params.pose.neck[0]: number out of range (beyond ±1.8e308), \
         expected a finite number at line 1",
    );
    kept();
}

/// A run folder holds one run: a fresh run with --overwrite removes the earlier run's
/// outputs when it starts (so that a failed one leaves only its own log, and its error
/// speaks of no checkpoint but its own), a run resumed into another folder starts with the
/// earlier log, and every path the run writes is checked before the training.
#[test]
fn a_run_folder_never_mixes_two_runs() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let model = root().join("assets/ict-lite.npz");
    run(facefit()
        .args(["synth", "--count", "4", "--seed", "1", "--model"])
        .arg(&model)
        .arg("--out")
        .arg(d.join("scans")));
    let train_for = |out: &str, iters: &str| {
        let mut c = facefit();
        c.args([
            "train",
            "--components",
            "2",
            "--max-iters",
            iters,
            "--model",
        ])
        .arg(&model)
        .arg("--scans")
        .arg(d.join("scans"))
        .arg("--out")
        .arg(d.join(out));
        c
    };
    let train = |out: &str| train_for(out, "3");
    // `--out DIR/` names the outputs as DIR/model.npz, not DIR//model.npz.
    let first = run(&mut train("run/"));
    assert!(
        first.contains("trained 3 iterations in")
            && first.contains(&format!("wrote {}", d.join("run/model.npz").display()))
            && !first.contains("//"),
        "{first}"
    );
    let text = std::fs::read_to_string(root().join("fit/default.toml")).unwrap();
    let wild = d.join("wild.toml");
    let line = text.lines().find(|l| l.starts_with("identity = ")).unwrap();
    std::fs::write(&wild, text.replace(line, "identity = 1e300")).unwrap();
    let out = train("run")
        .arg("--overwrite")
        .arg("--config")
        .arg(&wild)
        .output()
        .unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stdout.contains(
            "--overwrite: removed the earlier run's checkpoint.bin, model.npz, params.json, train_log.jsonl and report/"
        ),
        "{stdout}"
    );
    assert!(
        stderr.contains("non-finite at iteration 1")
            && stderr.contains("this run has no checkpoint")
            && !stderr.contains("is kept"),
        "{stderr}"
    );
    // Only the failed run's own log is left.
    assert_eq!(entries(&d.join("run")), ["train_log.jsonl"]);
    assert_eq!(logged(&d.join("run")), [0]);
    let e = fails(&mut train("run"));
    assert!(
        e.contains("holds the outputs of an earlier run (train_log.jsonl) but no checkpoint.bin to resume from")
            && !e.contains("--resume"),
        "{e}"
    );
    run(train("run").arg("--overwrite"));
    assert_eq!(logged(&d.join("run")), [0, 1, 2]);

    // Resumed into another folder: its log starts with the earlier iterations.
    let resume = |from: &str, out: &str, iters: &str| {
        let mut c = facefit();
        c.args([
            "train",
            "--components",
            "2",
            "--max-iters",
            iters,
            "--model",
        ])
        .arg(&model)
        .arg("--scans")
        .arg(d.join("scans"))
        .arg("--out")
        .arg(d.join(out))
        .arg("--resume")
        .arg(d.join(from));
        c
    };
    let more = run(&mut resume("run", "more", "5"));
    assert!(
        more.contains("copied iterations 0 to 2 of")
            && more.contains("trained 2 more iterations (5 in all) in"),
        "{more}"
    );
    assert_eq!(logged(&d.join("more")), [0, 1, 2, 3, 4]);
    check_iterations(&d.join("more"), 5);
    let again = run(&mut resume("more", "more", "5"));
    assert!(
        again.contains("trained 0 more iterations (5 in all) in") && !again.contains("each"),
        "{again}"
    );
    let e = fails(&mut resume("run", "more", "6"));
    assert!(
        e.contains("holds the outputs of a run (checkpoint.bin") && e.contains("resume into"),
        "{e}"
    );

    // A checkpoint with a NaN: named at load, before any other work.
    std::fs::create_dir_all(d.join("nan")).unwrap();
    let mut bytes = std::fs::read(d.join("run/checkpoint.bin")).unwrap();
    let n = bytes.len();
    bytes[n - 8..].copy_from_slice(&f64::NAN.to_le_bytes());
    std::fs::write(d.join("nan/checkpoint.bin"), &bytes).unwrap();
    let out = resume("nan", "nan", "5").output().unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(
        !out.status.success()
            && stderr.contains("nan/checkpoint.bin: translation.v: NaN at row 2, column 3"),
        "{stderr}"
    );
    assert!(stdout.is_empty(), "{stdout}");

    // Paths the run writes, checked before the training: a file where report/ goes, a
    // stray model.npz with no checkpoint.
    std::fs::create_dir_all(d.join("rz")).unwrap();
    std::fs::write(d.join("rz/report"), "").unwrap();
    let out = train("rz").output().unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(
        !out.status.success()
            && stderr.contains("rz/report: a file, where the run writes its report folder"),
        "{stderr}"
    );
    assert!(!stdout.contains("initialised"), "{stdout}");
    assert_eq!(entries(&d.join("rz")), ["report"]);
    std::fs::create_dir_all(d.join("stray")).unwrap();
    std::fs::write(d.join("stray/model.npz"), "").unwrap();
    let e = fails(&mut train("stray"));
    assert!(
        e.contains("holds the outputs of an earlier run (model.npz) but no checkpoint.bin"),
        "{e}"
    );
    // No iteration: no figure per iteration.
    let none = run(&mut train_for("zero", "0"));
    assert!(
        none.contains("trained 0 iterations in") && !none.contains("each"),
        "{none}"
    );
}

/// report.json's iteration count.
fn check_iterations(run_dir: &Path, iterations: u64) {
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("report/report.json")).unwrap())
            .unwrap();
    assert_eq!(v["iterations"], iterations, "{v}");
}
