//! Property tests of the binaries on damaged input files: a file that the tools wrote (or
//! that the libraries give as the default) is changed at random — a value somewhere replaced by one
//! of the wrong type or range, a field removed or added, the text cut short or a byte
//! changed — and the command that reads it must either succeed or fail with a one-line
//! `error:` that names the file. It must never panic, abort or hang.
//!
//! Each kind of file is one proptest over its changes; `PROPTEST_CASES` sets the number of
//! cases (24 by default, so that the binary runs a few hundred times in all). The sampler's
//! configuration, whose numbers bound ranges that other numbers must lie in, is also swept
//! whole: every number in it replaced, one at a time, by each of a few values that break
//! ranges, through `facegen sample`'s checks in this process.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use proptest::prelude::*;
use serde_json::{Value, json};

fn run(bin: &str, args: &[&str]) -> Output {
    Command::new(bin)
        .args(args)
        .output()
        .expect("run the binary")
}

const FACEFIT: &str = env!("CARGO_BIN_EXE_facefit");
const FACEGEN: &str = env!("CARGO_BIN_EXE_facegen");

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// The files the cases start from, made once: a K = 10 import of ICT, two synth scans
/// with their truth.json, a pose-parameters file, an identity prior, a scene spec, the
/// training recipe, and the sampler's default configuration and expression library.
struct Inputs {
    _dir: tempfile::TempDir,
    model: PathBuf,
    scans: PathBuf,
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
                "--no-meshes",
                "--out",
                p(&scenes),
            ],
        ));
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
    Ok(())
}

fn config() -> ProptestConfig {
    ProptestConfig {
        cases: std::env::var("PROPTEST_CASES")
            .ok()
            .and_then(|c| c.parse().ok())
            .unwrap_or(24),
        failure_persistence: None,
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
        let i = inputs();
        let (_dir, file) = damaged_json(&i.scene, "000000.json", &changes, &cut, raw);
        acceptable(&run(FACEFIT, &["info", p(&file)]), &file)?;
    }

    /// `facefit info` of a damaged binary PLY scan.
    #[test]
    fn ply_scan(change in byte_change()) {
        let i = inputs();
        let (_dir, file) = damaged("scan.ply", &apply_bytes(&i.scan_ply, &change));
        acceptable(&run(FACEFIT, &["info", p(&file)]), &file)?;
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
/// joint range that missed the model's limits), and every refusal names the file.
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
            let mut at = &mut v;
            for step in path.as_array().unwrap() {
                at = match step {
                    Value::String(k) => &mut at[k.as_str()],
                    _ => &mut at[step.as_u64().unwrap() as usize],
                };
            }
            *at = json!(x);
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
                let e = format!("{e:#}");
                assert!(e.contains("sampler.json"), "{path} = {x}: {e}");
            }
        }
    }
    // Most of these values break their range; some (a scale of 1.5) are fine.
    assert!(
        refused > total / 3 && refused < total,
        "{refused} of {total} refused"
    );
}
