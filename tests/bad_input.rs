//! Property tests of the binaries on damaged input files: a file that the tools wrote (or
//! that the libraries give as the default) is changed at random — a value somewhere replaced by one
//! of the wrong type or range, a field removed or added, the text cut short or a byte
//! changed — and the command that reads it must either succeed or fail with a one-line
//! `error:` that names the file. It must never panic, abort or hang (a command still
//! running after 300 s is killed, and the test fails).
//!
//! Each kind of file is one proptest over its changes (the JSON files, a binary PLY scan,
//! an OBJ mesh, the TOML recipe, a groom, an asset manifest, a training checkpoint's header
//! and log); `PROPTEST_CASES` sets the number of
//! cases (24 by default, so that the binary runs a few hundred times in all). The sampler's
//! configuration, whose numbers bound ranges that other numbers must lie in, is also swept
//! whole: every number in it replaced, one at a time, by each of a few values that break
//! ranges, through `facegen sample`'s checks in this process; so is the training recipe,
//! through `facefit train` on two scans. And every JSON reader of
//! the tools reports a value of the wrong type in one shape: `FILE: FIELD: invalid type:
//! … at line L column C`.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use proptest::prelude::*;
use serde_json::{Value, json};

/// Longest a command may take before it is killed and the test fails: a hang on some
/// input is a failure, not a stalled run.
const LIMIT: Duration = Duration::from_secs(300);

/// Runs `bin` with `args` (no standard input), killing it after [`LIMIT`].
fn run<S: AsRef<std::ffi::OsStr> + std::fmt::Debug>(bin: &str, args: &[S]) -> Output {
    let mut child = Command::new(bin)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run the binary");
    // Read both pipes while waiting, so that a chatty command cannot block on a full one.
    let drain = |mut pipe: Box<dyn Read + Send>| {
        std::thread::spawn(move || {
            let mut bytes = Vec::new();
            pipe.read_to_end(&mut bytes).map(|_| bytes)
        })
    };
    let stdout = drain(Box::new(child.stdout.take().unwrap()));
    let stderr = drain(Box::new(child.stderr.take().unwrap()));
    let start = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().expect("wait for the binary") {
            break status;
        }
        if start.elapsed() > LIMIT {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{bin} {args:?}: still running after {LIMIT:?}, killed");
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    Output {
        status,
        stdout: stdout.join().unwrap().unwrap(),
        stderr: stderr.join().unwrap().unwrap(),
    }
}

const FACEFIT: &str = env!("CARGO_BIN_EXE_facefit");
const FACEGEN: &str = env!("CARGO_BIN_EXE_facegen");

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// The files the cases start from, made once: a K = 10 import of ICT, two synth scans
/// with their truth.json, a pose-parameters file, an identity prior, a scene spec, the
/// training recipe, the sampler's default configuration and expression library, the
/// starter asset manifest and eyelash groom, a lighting label, the template as OBJ, a
/// two-iteration training run (its checkpoint, log and params.json) and two held-out
/// neutral scans.
struct Inputs {
    _dir: tempfile::TempDir,
    model: PathBuf,
    scans: PathBuf,
    run: PathBuf,
    groom: String,
    manifest: String,
    lighting: String,
    params: String,
    obj: String,
    grooms: PathBuf,
    heldout: PathBuf,
    pose_params: String,
    truth: String,
    prior: String,
    scene: String,
    scan_ply: Vec<u8>,
    config: String,
    sampler_config: String,
    expressions: String,
}

fn inputs() -> &'static Inputs {
    static I: OnceLock<Inputs> = OnceLock::new();
    I.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let model = dir.path().join("base.npz");
        let ict = facefit_testdata::ict_dir();
        let ok = |o: Output| {
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        };
        ok(run(
            FACEFIT,
            &[
                "import-ict",
                p(&ict),
                "--out",
                p(&model),
                "--identity-components",
                "10",
            ],
        ));
        let scans = dir.path().join("scans");
        ok(run(
            FACEFIT,
            &[
                "synth",
                "--model",
                p(&model),
                "--count",
                "2",
                "--out",
                p(&scans),
            ],
        ));
        let scenes = dir.path().join("scenes");
        ok(run(
            FACEGEN,
            &[
                "sample",
                "--model",
                p(&model),
                "--count",
                "1",
                "--hair-density",
                "0.05",
                "--no-meshes",
                "--out",
                p(&scenes),
            ],
        ));
        let lighting = dir.path().join("lighting.json");
        let hdri = facefit_testdata::shared_dir().join("hdri");
        ok(run(
            FACEGEN,
            &[
                "lighting",
                "--hdri",
                p(&hdri.join("studio.hdr")),
                "--out",
                p(&lighting),
            ],
        ));
        let run_dir = dir.path().join("run");
        ok(run(
            FACEFIT,
            &[
                "train",
                "--model",
                p(&model),
                "--scans",
                p(&scans),
                "--components",
                "2",
                "--max-iters",
                "2",
                "--out",
                p(&run_dir),
            ],
        ));
        let obj = dir.path().join("neutral.obj");
        let neutral = dir.path().join("neutral.json");
        std::fs::write(&neutral, "{}").unwrap();
        ok(run(
            FACEFIT,
            &[
                "pose",
                "--model",
                p(&model),
                "--params",
                p(&neutral),
                "--out",
                p(&obj),
            ],
        ));
        let heldout = dir.path().join("heldout");
        ok(run(
            FACEFIT,
            &[
                "synth",
                "--model",
                p(&model),
                "--count",
                "2",
                "--seed",
                "9",
                "--neutral",
                "--out",
                p(&heldout),
            ],
        ));
        let grooms = scenes.join("grooms");
        let manifest = facefit_cli::cmd::sample::starter_manifest(&hdri, p(&grooms));
        let k = 10;
        let eye: Vec<Vec<f64>> = (0..k)
            .map(|i| (0..k).map(|j| f64::from(u8::from(i == j))).collect())
            .collect();
        let prior = json!({
            "version": 1, "dim": k, "covariance_type": "full", "sigma": 0.8,
            "components": [
                {"weight": 0.5, "mean": vec![0.1; k], "covariance": eye},
                {"weight": 0.5, "mean": vec![-0.1; k], "covariance": eye},
            ]
        });
        let pose_params = json!({
            "identity": [0.5, -1.0, 0.25],
            "expression": {"jawOpen": 0.3, "mouthSmile_L": 0.5},
            "pose": {"neck": [0.1, 0.2, 0.0], "jaw": [0.05, 0.0, 0.0], "eye_l": [0.0, 0.1, 0.0]},
            "translation": [0.0, 1.0, -2.0]
        });
        let read = |path: &Path| std::fs::read_to_string(path).unwrap();
        // Every distribution at its default; what comes from --model left out.
        let mut sampler_config =
            serde_json::to_value(facefit_sampler::SamplerConfig::default()).unwrap();
        for key in ["model", "identity_dim", "expression_names"] {
            sampler_config.as_object_mut().unwrap().remove(key);
        }
        let names = facefit_model::file::load(&model).unwrap().expression_names;
        let expressions = facefit_sampler::ExpressionLibrary::default_for(&names);
        Inputs {
            sampler_config: serde_json::to_string_pretty(&sampler_config).unwrap(),
            expressions: serde_json::to_string_pretty(&expressions).unwrap(),
            model,
            pose_params: serde_json::to_string_pretty(&pose_params).unwrap(),
            truth: read(&scans.join("truth.json")),
            prior: serde_json::to_string_pretty(&prior).unwrap(),
            scene: read(&scenes.join("000000.json")),
            scan_ply: std::fs::read(scans.join("scan_0000.ply")).unwrap(),
            groom: read(&grooms.join("eyelashes.json")),
            manifest: serde_json::to_string_pretty(&manifest).unwrap(),
            lighting: read(&lighting),
            params: read(&run_dir.join("params.json")),
            obj: read(&obj),
            run: run_dir,
            grooms: grooms.clone(),
            heldout,
            config: read(&facefit_testdata::workspace_root().join("fit/default.toml")),
            scans,
            _dir: dir,
        }
    })
}

/// Values of the wrong type or range, one of which a change puts somewhere.
fn odd_value(i: usize) -> Value {
    let odd = [
        json!(null),
        json!(true),
        json!(-1),
        json!(0),
        json!(1e308),
        json!(-1e308),
        json!(5e-324),
        json!(u64::MAX),
        json!(i64::MIN),
        json!(1.5),
        json!("x"),
        json!("NaN"),
        json!([]),
        json!([1, 2]),
        json!({}),
        json!({"a": 1}),
    ];
    odd[i % odd.len()].clone()
}

/// One change to a JSON document: follow `path` (each step picks a child by index, modulo
/// the count), then replace the value reached, remove it, or add an unknown key beside it.
#[derive(Clone, Debug)]
struct JsonChange {
    path: Vec<usize>,
    action: u8,
    value: usize,
}

fn json_change() -> impl Strategy<Value = JsonChange> {
    (
        prop::collection::vec(any::<usize>(), 0..6),
        0u8..8,
        any::<usize>(),
    )
        .prop_map(|(path, action, value)| JsonChange {
            path,
            action,
            value,
        })
}

fn apply(v: &mut Value, c: &JsonChange, depth: usize) {
    let step = c.path.get(depth).copied();
    match v {
        Value::Object(m) if !m.is_empty() && step.is_some() => {
            let key = m.keys().nth(step.unwrap() % m.len()).unwrap().clone();
            let child = m.get_mut(&key).unwrap();
            let leaf = depth + 1 == c.path.len() || !(child.is_object() || child.is_array());
            match c.action {
                0 if leaf => {
                    m.remove(&key);
                }
                1 if leaf => {
                    m.insert("unexpected_field".into(), json!(1));
                }
                _ if leaf => *child = odd_value(c.value),
                _ => apply(child, c, depth + 1),
            }
        }
        Value::Array(a) if !a.is_empty() && step.is_some() => {
            let i = step.unwrap() % a.len();
            let leaf = depth + 1 == c.path.len() || !(a[i].is_object() || a[i].is_array());
            match c.action {
                0 if leaf => {
                    a.remove(i);
                }
                1 if leaf => a.push(a[i].clone()),
                _ if leaf => a[i] = odd_value(c.value),
                _ => apply(&mut a[i], c, depth + 1),
            }
        }
        _ => *v = odd_value(c.value),
    }
}

/// A change to a file's bytes: cut it short, or overwrite a few bytes.
#[derive(Clone, Debug)]
enum ByteChange {
    Cut(usize),
    Set(Vec<(usize, u8)>),
}

fn byte_change() -> impl Strategy<Value = ByteChange> {
    prop_oneof![
        any::<usize>().prop_map(ByteChange::Cut),
        prop::collection::vec((any::<usize>(), any::<u8>()), 1..8).prop_map(ByteChange::Set),
    ]
}

fn apply_bytes(bytes: &[u8], c: &ByteChange) -> Vec<u8> {
    let mut b = bytes.to_vec();
    match c {
        ByteChange::Cut(at) => b.truncate(at % b.len()),
        ByteChange::Set(edits) => {
            for &(at, x) in edits {
                let n = b.len();
                b[at % n] = x;
            }
        }
    }
    b
}

/// Where a damaged file's text (or bytes) get cut or edited, for the textual formats: at a
/// byte offset, snapped back to a character boundary.
fn text_change(text: &str, c: &ByteChange) -> String {
    match c {
        ByteChange::Cut(at) => {
            let mut at = at % text.len().max(1);
            while !text.is_char_boundary(at) {
                at -= 1;
            }
            text[..at].to_string()
        }
        ByteChange::Set(edits) => {
            let mut t = text.to_string();
            for &(at, x) in edits {
                let mut at = at % t.len().max(1);
                while !t.is_char_boundary(at) {
                    at -= 1;
                }
                let c = char::from(b" \n#=[]{}\",.0-e9x"[usize::from(x) % 16]);
                let end = t[at..].chars().next().map_or(at, |ch| at + ch.len_utf8());
                t.replace_range(at..end, c.encode_utf8(&mut [0; 4]));
            }
            t
        }
    }
}

/// The value of `v` at `path`, a JSON array of keys and indices (`["camera", "yaw", 0]`).
fn value_at<'a>(v: &'a mut Value, path: &Value) -> &'a mut Value {
    path.as_array()
        .unwrap()
        .iter()
        .fold(v, |at, step| match step {
            Value::String(k) => &mut at[k.as_str()],
            _ => &mut at[step.as_u64().unwrap() as usize],
        })
}

/// `text` shows a number as dozens of digits (`1e308` printed in full) where a few would do.
fn long_number(text: &str) -> bool {
    text.split(|c: char| !(c.is_ascii_digit() || c == '.'))
        .any(|run| run.len() > 24)
}

/// The command's outcome is acceptable: success, or exit status 1 with one `error:` line
/// that names `file` (by its file name). Never a panic, a signal or another status.
fn acceptable(o: &Output, file: &Path) -> Result<(), TestCaseError> {
    let stderr = String::from_utf8_lossy(&o.stderr);
    prop_assert!(!stderr.contains("panicked"), "panic: {stderr}");
    if o.status.success() {
        return Ok(());
    }
    prop_assert_eq!(o.status.code(), Some(1), "{}", stderr);
    let last = stderr.trim_end().lines().last().unwrap_or("");
    let name = file.file_name().unwrap().to_string_lossy();
    prop_assert!(
        last.starts_with("error: ") && last.contains(name.as_ref()),
        "expected one error line naming {}: {}",
        name,
        stderr
    );
    prop_assert!(!long_number(last), "a number shown in full: {}", last);
    Ok(())
}

fn config() -> ProptestConfig {
    ProptestConfig {
        cases: std::env::var("PROPTEST_CASES")
            .ok()
            .and_then(|c| c.parse().ok())
            .unwrap_or(24),
        // A failure's seed is kept in tests/bad_input.proptest-regressions, re-run first.
        failure_persistence: Some(Box::new(
            proptest::test_runner::FileFailurePersistence::WithSource("proptest-regressions"),
        )),
        ..ProptestConfig::default()
    }
}

/// Writes `text` as `name` in a fresh tempdir.
fn damaged(name: &str, bytes: &[u8]) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(name);
    std::fs::write(&path, bytes).unwrap();
    (dir, path)
}

/// `text` (a JSON document) as `name` in a fresh tempdir, damaged: its text cut or edited
/// (`raw`), or else its values changed.
fn damaged_json(
    text: &str,
    name: &str,
    changes: &[JsonChange],
    cut: &ByteChange,
    raw: bool,
) -> (tempfile::TempDir, PathBuf) {
    let text = if raw {
        text_change(text, cut)
    } else {
        let mut v: Value = serde_json::from_str(text).unwrap();
        for c in changes {
            apply(&mut v, c, 0);
        }
        serde_json::to_string_pretty(&v).unwrap()
    };
    damaged(name, text.as_bytes())
}

/// `facegen sample FLAG FILE` of `text` damaged as [`damaged_json`] does.
fn sample_with(
    flag: &str,
    text: &str,
    name: &str,
    changes: &[JsonChange],
    cut: &ByteChange,
    raw: bool,
) -> Result<(), TestCaseError> {
    let (dir, file) = damaged_json(text, name, changes, cut, raw);
    let out = dir.path().join("scenes");
    let model = p(&inputs().model);
    let o = run(
        FACEGEN,
        &[
            "sample",
            "--model",
            model,
            flag,
            p(&file),
            "--count",
            "2",
            "--no-meshes",
            "--out",
            p(&out),
        ],
    );
    acceptable(&o, &file)
}

/// `facefit info` of `text` damaged as [`damaged_json`] does.
fn info_of(
    text: &str,
    name: &str,
    changes: &[JsonChange],
    cut: &ByteChange,
    raw: bool,
) -> Result<(), TestCaseError> {
    let (_dir, file) = damaged_json(text, name, changes, cut, raw);
    acceptable(&run(FACEFIT, &["info", p(&file)]), &file)
}

/// `facefit train --resume` of a copy of the inputs' run with `file` (one of its files)
/// replaced by `bytes`, continued for one more iteration into a new folder.
fn resume_with(file: &str, bytes: &[u8]) -> Result<(), TestCaseError> {
    let i = inputs();
    let dir = tempfile::tempdir().unwrap();
    let resumed = dir.path().join("run");
    std::fs::create_dir(&resumed).unwrap();
    for f in [
        "checkpoint.bin",
        "model.npz",
        "params.json",
        "train_log.jsonl",
    ] {
        std::fs::copy(i.run.join(f), resumed.join(f)).unwrap();
    }
    let damaged = resumed.join(file);
    std::fs::write(&damaged, bytes).unwrap();
    let more = dir.path().join("more");
    let o = run(
        FACEFIT,
        &[
            "train",
            "--model",
            p(&i.model),
            "--scans",
            p(&i.scans),
            "--components",
            "2",
            "--resume",
            p(&resumed),
            "--out",
            p(&more),
            "--max-iters",
            "3",
        ],
    );
    acceptable(&o, &damaged)
}

/// `facegen render` of the scene spec `spec` in `scenes`, beside a copy of the inputs'
/// grooms (`eyelashes.json` replaced by `groom` where given), with a Python that is not
/// Blender's, `/bin/false`: the Rust side — reading and checking the spec, posing it,
/// reading, checking and placing its grooms — runs on every case, then the scene fails.
/// The command exits 0 or 1, a failed scene is named, and nothing panics.
fn render_with(scenes: &Path, spec: &Path, groom: Option<&Path>) -> Result<(), TestCaseError> {
    let i = inputs();
    let copy = scenes.join("grooms");
    std::fs::create_dir(&copy).unwrap();
    for g in std::fs::read_dir(&i.grooms).unwrap() {
        let g = g.unwrap().path();
        std::fs::copy(&g, copy.join(g.file_name().unwrap())).unwrap();
    }
    if let Some(groom) = groom {
        std::fs::copy(groom, copy.join("eyelashes.json")).unwrap();
    }
    let out = tempfile::tempdir().unwrap();
    let o = run(
        FACEGEN,
        &[
            "render",
            "--scenes",
            p(scenes),
            "--out",
            p(out.path()),
            "--preview",
            "--python",
            "/bin/false",
        ],
    );
    let stderr = String::from_utf8_lossy(&o.stderr);
    prop_assert!(!stderr.contains("panicked"), "panic: {}", stderr);
    prop_assert!(
        matches!(o.status.code(), Some(0 | 1)),
        "{:?}: {}",
        o.status,
        stderr
    );
    if !o.status.success() {
        let named = format!("failed {}", spec.display());
        prop_assert!(stderr.contains(&named), "{}", stderr);
    }
    prop_assert!(!long_number(&stderr), "a number shown in full: {}", stderr);
    Ok(())
}

proptest! {
    #![proptest_config(config())]

    /// `facefit pose --params` of damaged pose parameters.
    #[test]
    fn pose_parameters(changes in prop::collection::vec(json_change(), 1..4), cut in byte_change(), raw in any::<bool>()) {
        let i = inputs();
        let (dir, file) = damaged_json(&i.pose_params, "params.json", &changes, &cut, raw);
        let out = dir.path().join("posed.obj");
        let o = run(FACEFIT, &["pose", "--model", p(&i.model), "--params", p(&file), "--out", p(&out)]);
        acceptable(&o, &file)?;
    }

    /// `facefit pose --scan` and `facefit info` of a damaged synth truth.json.
    #[test]
    fn synth_truth(changes in prop::collection::vec(json_change(), 1..4), cut in byte_change(), raw in any::<bool>()) {
        let i = inputs();
        let (dir, file) = damaged_json(&i.truth, "truth.json", &changes, &cut, raw);
        let out = dir.path().join("posed.obj");
        let o = run(FACEFIT, &["pose", "--model", p(&i.model), "--params", p(&file), "--scan", "scan_0001", "--out", p(&out)]);
        acceptable(&o, &file)?;
        acceptable(&run(FACEFIT, &["info", p(&file)]), &file)?;
    }

    /// `facegen sample --prior` of a damaged identity prior.
    #[test]
    fn identity_prior(changes in prop::collection::vec(json_change(), 1..4), cut in byte_change(), raw in any::<bool>()) {
        sample_with("--prior", &inputs().prior, "prior.json", &changes, &cut, raw)?;
    }

    /// `facegen sample --config` of a damaged sampler configuration.
    #[test]
    fn sampler_configuration(changes in prop::collection::vec(json_change(), 1..4), cut in byte_change(), raw in any::<bool>()) {
        sample_with("--config", &inputs().sampler_config, "sampler.json", &changes, &cut, raw)?;
    }

    /// `facegen sample --expressions` of a damaged expression library.
    #[test]
    fn expression_library(changes in prop::collection::vec(json_change(), 1..4), cut in byte_change(), raw in any::<bool>()) {
        sample_with("--expressions", &inputs().expressions, "expressions.json", &changes, &cut, raw)?;
    }

    /// `facefit info` of a damaged scene spec (checked as `facegen render` checks it).
    #[test]
    fn scene_spec(changes in prop::collection::vec(json_change(), 1..4), cut in byte_change(), raw in any::<bool>()) {
        info_of(&inputs().scene, "000000.json", &changes, &cut, raw)?;
    }

    /// `facegen render` of a damaged scene spec (beside its grooms).
    #[test]
    fn render_scene_spec(changes in prop::collection::vec(json_change(), 1..4), cut in byte_change(), raw in any::<bool>()) {
        let (dir, file) = damaged_json(&inputs().scene, "000000.json", &changes, &cut, raw);
        render_with(dir.path(), &file, None)?;
    }

    /// `facegen render` of a scene spec whose eyelash groom is damaged (read, checked
    /// against the model's topology and placed on the posed mesh as render does).
    #[test]
    fn render_groom(changes in prop::collection::vec(json_change(), 1..4), cut in byte_change(), raw in any::<bool>()) {
        let (dir, file) = damaged_json(&inputs().groom, "eyelashes.json", &changes, &cut, raw);
        let spec = dir.path().join("scenes").join("000000.json");
        std::fs::create_dir(spec.parent().unwrap()).unwrap();
        std::fs::write(&spec, &inputs().scene).unwrap();
        render_with(spec.parent().unwrap(), &spec, Some(&file))?;
    }

    /// `facefit info` of a damaged binary PLY scan.
    #[test]
    fn ply_scan(change in byte_change()) {
        let i = inputs();
        let (_dir, file) = damaged("scan.ply", &apply_bytes(&i.scan_ply, &change));
        acceptable(&run(FACEFIT, &["info", p(&file)]), &file)?;
    }

    /// `facefit info` of a damaged groom (checked as `facegen render` checks it).
    #[test]
    fn groom(changes in prop::collection::vec(json_change(), 1..4), cut in byte_change(), raw in any::<bool>()) {
        info_of(&inputs().groom, "eyelashes.json", &changes, &cut, raw)?;
    }

    /// `facegen sample --assets` of a damaged asset manifest (the starter library's).
    #[test]
    fn asset_manifest(changes in prop::collection::vec(json_change(), 1..4), cut in byte_change(), raw in any::<bool>()) {
        sample_with("--assets", &inputs().manifest, "manifest.json", &changes, &cut, raw)?;
    }

    /// `facefit info` of a damaged lighting label.
    #[test]
    fn lighting_label(changes in prop::collection::vec(json_change(), 1..4), cut in byte_change(), raw in any::<bool>()) {
        info_of(&inputs().lighting, "lighting.json", &changes, &cut, raw)?;
    }

    /// `facefit train --resume` of a run whose checkpoint has a damaged header (its JSON
    /// line changed, or its text edited), or is cut short anywhere.
    #[test]
    fn training_checkpoint(changes in prop::collection::vec(json_change(), 1..4), cut in byte_change(), raw in any::<bool>()) {
        let i = inputs();
        let bytes = std::fs::read(i.run.join("checkpoint.bin")).unwrap();
        let nl = bytes.iter().position(|&b| b == b'\n').unwrap();
        let header = std::str::from_utf8(&bytes[..nl]).unwrap();
        let (head, body) = match (&cut, raw) {
            (ByteChange::Cut(at), true) => (Vec::new(), bytes[..at % bytes.len()].to_vec()),
            (_, true) => (text_change(header, &cut).into_bytes(), bytes[nl..].to_vec()),
            (_, false) => {
                let mut v: Value = serde_json::from_str(header).unwrap();
                for c in &changes {
                    apply(&mut v, c, 0);
                }
                (v.to_string().into_bytes(), bytes[nl..].to_vec())
            }
        };
        resume_with("checkpoint.bin", &[head, body].concat())?;
    }

    /// `facefit train --resume` of a run whose training log (JSON lines, copied into the
    /// continued run's log) is damaged.
    #[test]
    fn training_log(cut in byte_change()) {
        let log = std::fs::read_to_string(inputs().run.join("train_log.jsonl")).unwrap();
        resume_with("train_log.jsonl", text_change(&log, &cut).as_bytes())?;
    }

    /// `facefit gmm --coeffs`, `facefit pose --scan` and `facefit info` of a damaged
    /// RUN/params.json.
    #[test]
    fn run_parameters(changes in prop::collection::vec(json_change(), 1..4), cut in byte_change(), raw in any::<bool>()) {
        let i = inputs();
        let (dir, file) = damaged_json(&i.params, "params.json", &changes, &cut, raw);
        let prior = dir.path().join("prior.json");
        acceptable(&run(FACEFIT, &["gmm", "--coeffs", p(&file), "--out", p(&prior)]), &file)?;
        let posed = dir.path().join("posed.obj");
        let o = run(FACEFIT, &["pose", "--model", p(&i.model), "--params", p(&file), "--scan", "scan_0000", "--out", p(&posed)]);
        acceptable(&o, &file)?;
        acceptable(&run(FACEFIT, &["info", p(&file)]), &file)?;
    }

    /// `facefit evaluate` of the training run against the held-out scans, with a damaged
    /// `--params` (RUN/params.json) or `--train-truth` (the training scans' truth.json).
    #[test]
    fn evaluation_inputs(changes in prop::collection::vec(json_change(), 1..4), cut in byte_change(), raw in any::<bool>(), truth in any::<bool>()) {
        let i = inputs();
        let (text, name) = if truth { (&i.truth, "truth.json") } else { (&i.params, "params.json") };
        let (dir, file) = damaged_json(text, name, &changes, &cut, raw);
        let (truth_file, params) = if truth {
            (file.clone(), i.run.join("params.json"))
        } else {
            (i.scans.join("truth.json"), file.clone())
        };
        let out = dir.path().join("eval.json");
        let o = run(FACEFIT, &[
            "evaluate", "--model", p(&i.run.join("model.npz")), "--base", p(&i.model),
            "--train-truth", p(&truth_file), "--heldout", p(&i.heldout),
            "--params", p(&params), "--out", p(&out),
        ]);
        acceptable(&o, &file)?;
    }

    /// `facefit info` and `facefit subdivide` of a damaged OBJ mesh.
    #[test]
    fn obj_mesh(cut in byte_change()) {
        let i = inputs();
        let (dir, file) = damaged("mesh.obj", text_change(&i.obj, &cut).as_bytes());
        acceptable(&run(FACEFIT, &["info", p(&file)]), &file)?;
        let out = dir.path().join("level1.ply");
        acceptable(&run(FACEFIT, &["subdivide", "--levels", "1", p(&file), p(&out)]), &file)?;
    }

    /// `facefit fit --config` of a damaged training recipe (TOML), on the two scans.
    #[test]
    fn training_recipe(cut in byte_change()) {
        let i = inputs();
        let text = text_change(&i.config, &cut);
        let (dir, file) = damaged("recipe.toml", text.as_bytes());
        let out = dir.path().join("fitted.json");
        let o = run(FACEFIT, &["fit", "--model", p(&i.model), "--scans", p(&i.scans), "--config", p(&file), "--out", p(&out)]);
        acceptable(&o, &file)?;
    }
}

/// `facegen sample`'s checks ([`facefit_cli::cmd::sample::checked_sampler`]) on the default
/// configuration with each number replaced, one at a time, by each of a few values that
/// make a range empty, inverted, huge or tiny: never a panic (one was `f64::clamp` on a
/// joint range that missed the model's limits), every refusal names the file, and no
/// number in it is shown as hundreds of digits.
#[test]
fn every_number_of_the_sampler_configuration_at_odd_values() {
    use clap::Parser;
    #[derive(Parser)]
    struct Sample {
        #[command(flatten)]
        args: facefit_cli::cmd::sample::Args,
    }
    let i = inputs();
    let model = facefit_model::file::load(&i.model).unwrap();
    let base: Value = serde_json::from_str(&i.sampler_config).unwrap();
    fn numbers(v: &Value, at: &mut Vec<Value>, path: Vec<Value>) {
        match v {
            Value::Object(m) => {
                for (k, c) in m {
                    let mut p = path.clone();
                    p.push(json!(k));
                    numbers(c, at, p);
                }
            }
            Value::Array(a) => {
                for (j, c) in a.iter().enumerate() {
                    let mut p = path.clone();
                    p.push(json!(j));
                    numbers(c, at, p);
                }
            }
            Value::Number(_) => at.push(Value::Array(path)),
            _ => {}
        }
    }
    let mut paths = Vec::new();
    numbers(&base, &mut paths, Vec::new());
    assert!(paths.len() > 50, "{} numbers", paths.len());
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("sampler.json");
    let out = dir.path().join("scenes");
    let (mut refused, mut total) = (0, 0);
    for path in &paths {
        for x in [-1.0, 0.0, 1.5, 1e6, -1e308, 1e308, 5e-324, -5e-324] {
            let mut v = base.clone();
            *value_at(&mut v, path) = json!(x);
            std::fs::write(&file, v.to_string()).unwrap();
            let args = Sample::parse_from([
                "sample",
                "--model",
                p(&i.model),
                "--config",
                p(&file),
                "--count",
                "2",
                "--out",
                p(&out),
            ])
            .args;
            let r = std::panic::catch_unwind(|| {
                facefit_cli::cmd::sample::checked_sampler(&args, &model)
            });
            let r = r.unwrap_or_else(|_| panic!("panicked at {path} = {x}"));
            total += 1;
            if let Err(e) = r {
                refused += 1;
                // As the binary prints it.
                let e = facefit_cli::error_text(&e);
                assert!(e.contains("sampler.json"), "{path} = {x}: {e}");
                assert!(
                    !long_number(&e),
                    "{path} = {x}: a number shown in full: {e}"
                );
            }
        }
    }
    // Most of these values break their range; some (a scale of 1.5) are fine.
    assert!(
        refused > total / 3 && refused < total,
        "{refused} of {total} refused"
    );
}

/// Every JSON reader of the tools reports a value of the wrong type in one shape:
/// `FILE: FIELD: invalid type: …, expected … at line L column C`, with FIELD the value's
/// path and L the line it is on.
#[test]
fn json_errors_have_one_shape() {
    let i = inputs();
    let expressions: Value = serde_json::from_str(&i.expressions).unwrap();
    let name = expressions["entries"][1]["weights"]
        .as_object()
        .unwrap()
        .keys()
        .next()
        .unwrap()
        .clone();
    let pose = [
        "pose",
        "--model",
        "{model}",
        "--params",
        "{file}",
        "--out",
        "{out}.obj",
    ];
    let sample = |flag| {
        vec![
            "sample",
            "--model",
            "{model}",
            flag,
            "{file}",
            "--count",
            "1",
            "--no-meshes",
            "--out",
            "{out}",
        ]
    };
    let info = vec!["info", "{file}"];
    let cases: Vec<(&str, &str, Value, &str, Vec<&str>)> = vec![
        (
            "params.json",
            &i.pose_params,
            json!(["identity", 1]),
            FACEFIT,
            pose.to_vec(),
        ),
        (
            "truth.json",
            &i.truth,
            json!(["scans", 1, "params", "pose", "neck", 0]),
            FACEFIT,
            [&pose[..], &["--scan", "scan_0001"]].concat(),
        ),
        (
            "truth.json",
            &i.truth,
            json!(["options", "noise_mm"]),
            FACEFIT,
            info.clone(),
        ),
        (
            "000000.json",
            &i.scene,
            json!(["camera", "focal_length_mm"]),
            FACEFIT,
            info.clone(),
        ),
        (
            "lighting.json",
            &i.lighting,
            json!(["sh2", 2, 1]),
            FACEFIT,
            info.clone(),
        ),
        (
            "eyelashes.json",
            &i.groom,
            json!(["root_radius_cm"]),
            FACEFIT,
            info.clone(),
        ),
        (
            "prior.json",
            &i.prior,
            json!(["components", 1, "weight"]),
            FACEGEN,
            sample("--prior"),
        ),
        (
            "sampler.json",
            &i.sampler_config,
            json!(["pose", "gaze", "lower", 0]),
            FACEGEN,
            sample("--config"),
        ),
        (
            "expressions.json",
            &i.expressions,
            json!(["entries", 1, "weights", name]),
            FACEGEN,
            sample("--expressions"),
        ),
        (
            "manifest.json",
            &i.manifest,
            json!(["hair", "beard", 0, "id"]),
            FACEGEN,
            sample("--assets"),
        ),
    ];
    for (name, text, at, bin, args) in cases {
        // The path as serde_path_to_error writes it: `entries[1].weights.jawOpen`.
        let mut field = String::new();
        for step in at.as_array().unwrap() {
            match step {
                Value::String(k) if field.is_empty() => field += k,
                Value::String(k) => field += &format!(".{k}"),
                _ => field += &format!("[{step}]"),
            }
        }
        let mut v: Value = serde_json::from_str(text).unwrap();
        let x = value_at(&mut v, &at);
        // A marker of the wrong type that occurs once in the text.
        let (marker, found) = if x.is_string() {
            (json!(123456789), "integer `123456789`")
        } else {
            (json!("wrong-type"), "string \"wrong-type\"")
        };
        *x = marker;
        let text = serde_json::to_string_pretty(&v).unwrap();
        let line = 1 + text
            .lines()
            .position(|l| l.contains("123456789") || l.contains("wrong-type"))
            .unwrap();
        let (dir, file) = damaged(name, text.as_bytes());
        let out = dir.path().join("out");
        let args: Vec<String> = args
            .iter()
            .map(|a| {
                a.replace("{model}", p(&i.model))
                    .replace("{file}", p(&file))
                    .replace("{out}", p(&out))
            })
            .collect();
        let o = run(bin, &args);
        let stderr = String::from_utf8_lossy(&o.stderr);
        let last = stderr.trim_end().lines().last().unwrap_or("");
        let head = format!(
            "{}: {field}: invalid type: {found}, expected ",
            file.display()
        );
        let tail = format!(" at line {line} column ");
        assert!(
            o.status.code() == Some(1)
                && last.starts_with("error: ")
                && last.contains(&head)
                && last
                    .split(&tail)
                    .nth(1)
                    .is_some_and(|c| c.parse::<u32>().is_ok()),
            "{args:?}: expected a last line with `{head}…{tail}C`, got: {stderr}"
        );
    }
}

/// `facefit train --config` on the two scans with each number of the default recipe
/// replaced, one at a time, by a value that breaks its range: −1 and 0 for the counts;
/// −1, 0, 5e-324, 1e308, `nan` and `inf` for the rest. Each run trains, or stops with an
/// `error:` line (status 1): one refused before any work names the recipe and the key; a
/// run whose loss overflows says so. Never a panic, a signal or a hang.
#[test]
fn every_number_of_the_training_recipe_at_odd_values() {
    let i = inputs();
    let dir = tempfile::tempdir().unwrap();
    let lines: Vec<&str> = i.config.lines().collect();
    // (line, key, the value's text) of every `key = number`.
    let numbers: Vec<(usize, &str, &str)> = lines
        .iter()
        .enumerate()
        .filter_map(|(n, l)| {
            let (key, rest) = l.split_once('=')?;
            let value = rest.split('#').next()?.trim();
            value.parse::<f64>().ok()?;
            Some((n, key.trim(), value))
        })
        .collect();
    assert!(
        numbers.len() > 20,
        "{} numbers in the recipe",
        numbers.len()
    );
    let mut cases = Vec::new();
    for &(n, key, value) in &numbers {
        let odd: &[&str] = if value.parse::<i64>().is_ok() {
            &["-1", "0"]
        } else {
            &["-1.0", "0.0", "5e-324", "1e308", "nan", "inf"]
        };
        for x in odd {
            cases.push((n, key, *x));
        }
    }
    let next = std::sync::atomic::AtomicUsize::new(0);
    let refused = std::sync::atomic::AtomicUsize::new(0);
    std::thread::scope(|scope| {
        for worker in 0..2 {
            let (cases, lines, next, refused) = (&cases, &lines, &next, &refused);
            let dir = dir.path().join(format!("w{worker}"));
            scope.spawn(move || {
                std::fs::create_dir(&dir).unwrap();
                let recipe = dir.join("recipe.toml");
                loop {
                    let c = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some(&(n, key, x)) = cases.get(c) else {
                        break;
                    };
                    let mut text: Vec<String> = lines.iter().map(|l| l.to_string()).collect();
                    text[n] = format!("{key} = {x}");
                    std::fs::write(&recipe, text.join("\n")).unwrap();
                    let out = dir.join(format!("run{c}"));
                    let o = run(
                        FACEFIT,
                        &[
                            "train",
                            "--model",
                            p(&i.model),
                            "--scans",
                            p(&i.scans),
                            "--components",
                            "2",
                            "--config",
                            p(&recipe),
                            "--out",
                            p(&out),
                        ],
                    );
                    let stderr = String::from_utf8_lossy(&o.stderr);
                    let last = stderr.trim_end().lines().last().unwrap_or("");
                    assert!(!stderr.contains("panicked"), "{key} = {x}: {stderr}");
                    assert!(
                        !long_number(last),
                        "{key} = {x}: a number shown in full: {last}"
                    );
                    if o.status.success() {
                        continue;
                    }
                    assert!(
                        o.status.code() == Some(1) && last.starts_with("error: "),
                        "{key} = {x}: {:?}, {stderr}",
                        o.status
                    );
                    // Refused before training: the recipe and the key are named.
                    if !String::from_utf8_lossy(&o.stdout).contains("initialised in") {
                        refused.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        let leaf = key.rsplit('.').next().unwrap();
                        assert!(
                            last.contains("recipe.toml") && last.contains(leaf),
                            "{key} = {x}: expected the recipe and the key named: {last}"
                        );
                    }
                }
            });
        }
    });
    let refused = refused.into_inner();
    assert!(
        refused > cases.len() / 3 && refused < cases.len(),
        "{refused} of {} refused",
        cases.len()
    );
}
