//! `facefit synth`: registered scans drawn from a model with known ground truth (see
//! `facefit_fit::synth`), written as `scan_0000.ply …` and then `truth.json`
//! (`data_schema/synth_truth.schema.json`), into a folder that holds no other draw (one
//! that does is refused unless `--overwrite`, which removes it first); [`Truth::read`]
//! reads and checks `truth.json` against the model the scans were drawn from.

use anyhow::{Context, Result, bail};
use facefit_fit::synth::{SynthOptions, synth_scan};
use facefit_mesh::Mesh;
use facefit_model::{Evaluator, PoseParams};
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// Arguments of `facefit synth`.
#[derive(clap::Args, Debug)]
#[command(
    after_help = "Example:\n  facefit synth --model base.npz --count 101 --seed 1 --out scans/\n  facefit synth --model base.npz --count 50 --seed 2 --neutral --out heldout/\n  (a folder that holds scans or truth.json is refused unless --overwrite is given)"
)]
pub struct Args {
    /// Model file (.npz).
    #[arg(long)]
    pub model: PathBuf,
    /// Number of scans, 1 to 1,000,000.
    #[arg(long, value_parser = parse_count)]
    pub count: usize,
    /// Seed; scan i draws from stream i of this seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Mesh format.
    #[arg(long, default_value = "ply", value_parser = ["ply", "obj"])]
    pub format: String,
    /// Gaussian noise per coordinate (mm).
    #[arg(long, default_value_t = 0.5)]
    pub noise_mm: f64,
    /// Upper bound of each active expression weight.
    #[arg(long, default_value_t = 0.3)]
    pub expression_intensity: f64,
    /// Active expressions per scan.
    #[arg(long, default_value_t = 3)]
    pub active_expressions: usize,
    /// Neck angles uniform in ±this per axis (degrees).
    #[arg(long, default_value_t = 10.0)]
    pub neck_deg: f64,
    /// Jaw opening uniform in [0, this] (degrees).
    #[arg(long, default_value_t = 3.0)]
    pub jaw_deg: f64,
    /// Eye pitch and yaw uniform in ±this (degrees).
    #[arg(long, default_value_t = 5.0)]
    pub eye_deg: f64,
    /// Translation uniform in ±this per axis (cm; at most 1000).
    #[arg(long, default_value_t = 1.0)]
    pub translation_cm: f64,
    /// Neutral identities: no pose, expression, translation or noise (so none of the
    /// flags that set them may be given with it).
    #[arg(long, conflicts_with_all = [
        "noise_mm", "expression_intensity", "active_expressions", "neck_deg", "jaw_deg",
        "eye_deg", "translation_cm",
    ])]
    pub neutral: bool,
    /// Replace the scans and truth.json of an earlier draw in --out (removed first);
    /// without it such a folder is refused.
    #[arg(long)]
    pub overwrite: bool,
}

/// The most scans one call draws (about 1 MB each at ICT's resolution).
pub const MAX_COUNT: usize = 1_000_000;

fn parse_count(text: &str) -> Result<usize, String> {
    match text.parse::<usize>() {
        Ok(n) if (1..=MAX_COUNT).contains(&n) => Ok(n),
        _ => Err(format!(
            "expected a number of scans from 1 to {MAX_COUNT} (the most one call draws)"
        )),
    }
}

/// One scan's entry in `truth.json`.
#[derive(serde::Serialize, serde::Deserialize, Debug, Clone)]
pub struct TruthScan {
    /// File name inside the folder.
    pub file: String,
    /// Ground-truth parameters.
    pub params: PoseParams,
}

/// `truth.json`.
#[derive(serde::Serialize, serde::Deserialize, Debug, Clone)]
pub struct Truth {
    /// `"facefit-synth-truth"`.
    pub format: String,
    /// 1.
    pub version: u32,
    /// Model the scans were drawn from.
    pub model: String,
    /// Units of lengths.
    pub units: String,
    /// How the scans were drawn.
    pub options: SynthOptions,
    /// One entry per scan.
    pub scans: Vec<TruthScan>,
}

/// `truth.json`'s `format`.
pub const TRUTH_FORMAT: &str = "facefit-synth-truth";
/// `truth.json`'s `version`.
pub const TRUTH_VERSION: u32 = 1;

impl Truth {
    /// Reads `truth.json` at `path` and checks it against its schema and the base model
    /// `base` the scans were drawn from ([`Truth::check`]); errors name the file and the
    /// field.
    pub fn read(path: &Path, base: &facefit_model::FaceModel) -> Result<Truth> {
        let truth: Truth =
            crate::read_json_format(path, TRUTH_FORMAT, "the truth.json that synth writes")?;
        if let Err(e) = truth.check(base) {
            bail!("{}: {e}", path.display());
        }
        Ok(truth)
    }

    /// Checks what `synth` writes and readers rely on: `format`, `version` and `units` as
    /// `data_schema/synth_truth.schema.json` says, the ranges of `options` `≥ 0`, at least
    /// one scan, each file listed once, and each scan's parameters against `base`: all `K`
    /// identity coefficients, expressions and joints that `base` has, the angles of every
    /// joint, every value finite, expression weights in `[0, 1]` and angles within `±π`.
    /// The error names the field.
    pub fn check(&self, base: &facefit_model::FaceModel) -> Result<(), String> {
        if self.format != TRUTH_FORMAT {
            return Err(format!(
                "format: {:?}, expected {TRUTH_FORMAT:?}",
                self.format
            ));
        }
        if self.version != TRUTH_VERSION {
            return Err(format!(
                "version: {}, this reader reads version {TRUTH_VERSION}",
                self.version
            ));
        }
        if self.units != "cm" {
            return Err(format!(
                "units: {:?}, expected \"cm\" (the model's unit)",
                self.units
            ));
        }
        let o = &self.options;
        for (name, v) in [
            ("noise_mm", o.noise_mm),
            ("expression_intensity", o.expression_intensity),
            ("neck_deg", o.neck_deg),
            ("jaw_deg", o.jaw_deg),
            ("eye_deg", o.eye_deg),
            ("translation_cm", o.translation_cm),
        ] {
            if !v.is_finite() || v < 0.0 {
                return Err(format!("options.{name}: {v}, expected a finite number ≥ 0"));
            }
        }
        if self.scans.is_empty() {
            return Err("scans: empty, expected one entry per scan".into());
        }
        let k = base.n_identity();
        let mut seen = std::collections::BTreeMap::new();
        for (i, scan) in self.scans.iter().enumerate() {
            if let Some(j) = seen.insert(scan.file.as_str(), i) {
                return Err(format!(
                    "scans[{i}].file: {:?} is listed twice (also scans[{j}])",
                    scan.file
                ));
            }
            let at = format!("scans[{i}].params");
            let p = &scan.params;
            if p.identity.len() != k {
                return Err(format!(
                    "{at}.identity: {} coefficients, the base model has K = {k}",
                    p.identity.len()
                ));
            }
            if let Some(c) = p.identity.iter().position(|a| !a.is_finite()) {
                return Err(format!(
                    "{at}.identity[{c}]: {}, expected a finite number",
                    p.identity[c]
                ));
            }
            // Expression and joint names against the base, and every value finite.
            p.to_theta(base).map_err(|e| format!("{at}: {e}"))?;
            // An absent joint would read as at rest, and evaluate's neck error would
            // measure against that.
            if let Some(joint) = facefit_model::skeleton::JOINT_NAMES
                .iter()
                .find(|j| !p.pose.contains_key(**j))
            {
                return Err(format!(
                    "{at}.pose.{joint}: absent, expected the angles of all {} joints (synth writes them)",
                    facefit_model::skeleton::N_JOINTS
                ));
            }
            if let Some((name, w)) = p.expression.iter().find(|(_, w)| !(0.0..=1.0).contains(*w)) {
                return Err(format!(
                    "{at}.expression.{name}: {}, expected a weight in [0, 1]",
                    crate::number(*w, None)
                ));
            }
            for (joint, angles) in &p.pose {
                if let Some(a) = angles.iter().position(|x| x.abs() > std::f64::consts::PI) {
                    return Err(format!(
                        "{at}.pose.{joint}[{a}]: {} rad, expected an angle within ±π",
                        crate::number(angles[a], None)
                    ));
                }
            }
        }
        Ok(())
    }
}

/// Refuses ranges the draw cannot honour, naming the flag: every length and angle finite
/// and `≥ 0`, translations within ten metres, expression weights in `[0, 1]`, no more
/// active expressions than the model has. Says where an angle range reaches past the
/// model's joint limits, to which the draws are clamped.
fn check_ranges(args: &Args, model: &facefit_model::FaceModel) -> Result<()> {
    for (flag, v) in [
        ("--noise-mm", args.noise_mm),
        ("--expression-intensity", args.expression_intensity),
        ("--neck-deg", args.neck_deg),
        ("--jaw-deg", args.jaw_deg),
        ("--eye-deg", args.eye_deg),
        ("--translation-cm", args.translation_cm),
    ] {
        if !v.is_finite() || v < 0.0 {
            bail!("{flag} {v}: must be a finite number ≥ 0");
        }
    }
    // Scans drawn that far off (about every axis) are no head in centimetres: the
    // template import refuses such coordinates, and past ~1e12 the offset leaves no
    // precision for the shape.
    let far = facefit_model::ict::MAX_COORDINATE;
    if args.translation_cm > far {
        bail!(
            "--translation-cm {}: translations lie within ±{far} cm (10 m) of the template",
            args.translation_cm
        );
    }
    if args.expression_intensity > 1.0 {
        bail!(
            "--expression-intensity {}: expression weights lie in [0, 1]",
            args.expression_intensity
        );
    }
    let e = model.n_expressions();
    if args.active_expressions > e {
        bail!(
            "--active-expressions {}: the model has {e} expressions",
            args.active_expressions
        );
    }
    if args.neutral {
        return Ok(());
    }
    use facefit_model::skeleton::{EYE_L, JAW, JOINT_NAMES, NECK};
    let lim = &model.skeleton.limits;
    for (flag, deg, joint, axes) in [
        ("--neck-deg", args.neck_deg, NECK, &[0, 1, 2][..]),
        ("--jaw-deg", args.jaw_deg, JAW, &[0][..]),
        ("--eye-deg", args.eye_deg, EYE_L, &[0, 1][..]),
    ] {
        let reach = deg.to_radians();
        // The jaw opens one way only: its range is [0, reach], the others ±reach.
        let low = if joint == JAW { 0.0 } else { -reach };
        if axes
            .iter()
            .any(|&a| low < lim[joint][a][0] || reach > lim[joint][a][1])
        {
            let limits: Vec<String> = axes
                .iter()
                .map(|&a| {
                    let [lo, hi] = lim[joint][a];
                    format!("[{:.1}°, {:.1}°]", lo.to_degrees(), hi.to_degrees())
                })
                .collect();
            crate::say(&format!(
                "note: {flag} {deg} reaches past the {} limits {}; the draws are clamped to them",
                JOINT_NAMES[joint],
                limits.join(" ")
            ));
        }
    }
    Ok(())
}

/// What an earlier draw left in `dir`: its scans (`scan_*.ply`, `scan_*.obj`), sorted,
/// whether it holds `truth.json`, and the other mesh files (which `train` and `fit` would
/// read beside the scans). Empty where `dir` does not exist; an error where it is not a
/// folder.
fn earlier_draw(dir: &Path) -> Result<(Vec<String>, bool, Vec<String>)> {
    if !dir.exists() {
        return Ok((Vec::new(), false, Vec::new()));
    }
    if !dir.is_dir() {
        bail!(
            "{}: not a folder; --out names the folder of scans",
            dir.display()
        );
    }
    let (mut scans, mut others) = (Vec::new(), Vec::new());
    let entries =
        std::fs::read_dir(dir).with_context(|| format!("{}: cannot read", dir.display()))?;
    for entry in entries {
        let entry = entry.with_context(|| format!("{}: cannot read", dir.display()))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        let ext = Path::new(&name)
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        if matches!(ext.as_deref(), Some("ply" | "obj")) {
            if name.starts_with("scan_") {
                scans.push(name);
            } else {
                others.push(name);
            }
        }
    }
    scans.sort();
    others.sort();
    Ok((scans, dir.join("truth.json").exists(), others))
}

/// `4 scans (scan_0000.ply … scan_0003.ply) and truth.json`.
fn describe_draw(scans: &[String], truth: bool) -> String {
    let listed = match scans {
        [] => String::new(),
        [one] => format!("1 scan ({one})"),
        [first, .., last] => format!("{} scans ({first} … {last})", scans.len()),
    };
    match (listed.is_empty(), truth) {
        (false, true) => format!("{listed} and truth.json"),
        (false, false) => listed,
        (true, _) => "truth.json".into(),
    }
}

/// Writes scans `0..count` into `dir` with `write(i, path)` in parallel, named
/// `scan_{i:04}.{ext}`; returns each file name with what `write` returned. Where one
/// fails, the scans written are removed again and the error says so: a draw is in the
/// folder whole or not at all.
fn write_scans<T: Send>(
    dir: &Path,
    count: usize,
    ext: &str,
    write: impl Fn(usize, &Path) -> Result<T> + Sync,
) -> Result<Vec<(String, T)>> {
    let results: Vec<(String, Result<T>)> = (0..count)
        .into_par_iter()
        .map(|i| {
            let file = format!("scan_{i:04}.{ext}");
            let r = write(i, &dir.join(&file));
            (file, r)
        })
        .collect();
    let Some(i) = results.iter().position(|r| r.1.is_err()) else {
        return Ok(results
            .into_iter()
            .map(|(f, r)| (f, r.expect("no error")))
            .collect());
    };
    let written: Vec<String> = results
        .iter()
        .filter(|r| r.1.is_ok())
        .map(|r| r.0.clone())
        .collect();
    let left: Vec<&String> = written
        .iter()
        .filter(|f| std::fs::remove_file(dir.join(f)).is_err())
        .collect();
    let (file, error) = results.into_iter().nth(i).expect("the failed scan");
    let Err(error) = error else {
        unreachable!("scan {i} failed")
    };
    let what = if left.is_empty() {
        format!(
            "{} of the {count} scans had been written to {} and are removed again; no truth.json was written",
            written.len(),
            dir.display()
        )
    } else {
        format!(
            "{} of the {count} scans had been written to {}, and {} of them could not be removed ({}…); no truth.json was written, so the folder holds an incomplete draw",
            written.len(),
            dir.display(),
            left.len(),
            left[0]
        )
    };
    Err(error.context(format!("{file}: cannot write; {what}")))
}

/// Draws and writes the scans.
pub fn run(args: Args) -> Result<()> {
    // An earlier draw in the folder is not mixed with this one: refused unless asked,
    // before any work.
    let (old_scans, old_truth, others) = earlier_draw(&args.out)?;
    if !others.is_empty() {
        bail!(
            "{}: holds mesh files synth did not write ({}{}); train and fit read every .ply and .obj of a folder, so they would be read with the new scans: choose another --out",
            args.out.display(),
            others[..others.len().min(3)].join(", "),
            if others.len() > 3 { ", …" } else { "" }
        );
    }
    let earlier = !old_scans.is_empty() || old_truth;
    if earlier && !args.overwrite {
        bail!(
            "{}: holds {} of an earlier draw; pass --overwrite to replace them, or choose another --out",
            args.out.display(),
            describe_draw(&old_scans, old_truth)
        );
    }
    let model = facefit_model::file::load(&args.model)?;
    check_ranges(&args, &model)?;
    let ev = Evaluator::<f64>::new(&model);
    // What the draw applies: a neutral draw has no pose, expression, translation or noise,
    // and records its ranges as 0.
    let opts = if args.neutral {
        SynthOptions {
            seed: args.seed,
            noise_mm: 0.0,
            expression_intensity: 0.0,
            active_expressions: 0,
            neck_deg: 0.0,
            jaw_deg: 0.0,
            eye_deg: 0.0,
            translation_cm: 0.0,
            neutral: true,
        }
    } else {
        SynthOptions {
            seed: args.seed,
            noise_mm: args.noise_mm,
            expression_intensity: args.expression_intensity,
            active_expressions: args.active_expressions,
            neck_deg: args.neck_deg,
            jaw_deg: args.jaw_deg,
            eye_deg: args.eye_deg,
            translation_cm: args.translation_cm,
            neutral: false,
        }
    };
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("{}: cannot create", args.out.display()))?;
    if earlier {
        // truth.json first: a removal that fails part-way leaves no truth listing scans
        // that are gone.
        let paths = old_truth
            .then(|| "truth.json".to_string())
            .iter()
            .chain(&old_scans)
            .map(|f| args.out.join(f))
            .collect::<Vec<_>>();
        for p in paths {
            std::fs::remove_file(&p)
                .with_context(|| format!("{}: cannot remove (--overwrite)", p.display()))?;
        }
        crate::say(&format!(
            "--overwrite: removed {} from {}",
            describe_draw(&old_scans, old_truth),
            args.out.display()
        ));
    }
    let scans = write_scans(&args.out, args.count, &args.format, |i, path| {
        let s = synth_scan(&model, &ev, &opts, i as u64);
        let mesh = Mesh {
            positions: s.positions,
            topology: model.topology.clone(),
        };
        facefit_mesh::write_mesh(path, &mesh)?;
        Ok(s.params)
    })?
    .into_iter()
    .map(|(file, params)| TruthScan { file, params })
    .collect();
    let truth = Truth {
        format: TRUTH_FORMAT.into(),
        version: TRUTH_VERSION,
        model: args.model.display().to_string(),
        units: "cm".into(),
        options: opts,
        scans,
    };
    // Last: a folder with truth.json holds the whole draw.
    crate::write_json(&args.out.join("truth.json"), &truth)?;
    crate::say(&format!(
        "wrote {} scans and truth.json to {}",
        args.count,
        args.out.display()
    ));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A draw whose third scan cannot be written leaves no scan of it behind, and the
    /// error names the scan and says what became of the others.
    #[test]
    fn a_draw_that_fails_part_way_removes_what_it_wrote() {
        let dir = tempfile::tempdir().unwrap();
        let e = write_scans(dir.path(), 5, "ply", |i, path| {
            if i == 2 {
                bail!("disk full");
            }
            std::fs::write(path, b"scan")?;
            Ok(i)
        })
        .unwrap_err();
        let text = format!("{e:#}");
        assert!(
            text.contains("scan_0002.ply: cannot write")
                && text.contains("4 of the 5 scans had been written")
                && text.contains("are removed again")
                && text.contains("no truth.json")
                && text.ends_with("disk full"),
            "{text}"
        );
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
        // A draw that succeeds returns each name with its value, in order.
        let done = write_scans(dir.path(), 3, "obj", |i, path| {
            std::fs::write(path, b"scan")?;
            Ok(10 * i)
        })
        .unwrap();
        assert_eq!(
            done,
            [
                ("scan_0000.obj".to_string(), 0),
                ("scan_0001.obj".to_string(), 10),
                ("scan_0002.obj".to_string(), 20)
            ]
        );
    }

    /// An earlier draw is told apart from other mesh files, and described for the user.
    #[test]
    fn an_earlier_draw_is_found_and_described() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(
            earlier_draw(&dir.path().join("none")).unwrap(),
            (vec![], false, vec![])
        );
        for f in [
            "scan_0001.PLY",
            "scan_0000.obj",
            "face.ply",
            "notes.txt",
            "truth.json",
        ] {
            std::fs::write(dir.path().join(f), b"").unwrap();
        }
        let (scans, truth, others) = earlier_draw(dir.path()).unwrap();
        assert_eq!(scans, ["scan_0000.obj", "scan_0001.PLY"]);
        assert!(truth);
        assert_eq!(others, ["face.ply"]);
        assert_eq!(
            describe_draw(&scans, truth),
            "2 scans (scan_0000.obj … scan_0001.PLY) and truth.json"
        );
        assert_eq!(describe_draw(&scans[..1], false), "1 scan (scan_0000.obj)");
        assert_eq!(describe_draw(&[], true), "truth.json");
        let file = dir.path().join("notes.txt");
        let e = earlier_draw(&file).unwrap_err().to_string();
        assert!(e.contains("notes.txt: not a folder"), "{e}");
    }

    #[test]
    fn count_is_capped() {
        assert_eq!(parse_count("1"), Ok(1));
        assert_eq!(parse_count("1000000"), Ok(MAX_COUNT));
        for bad in ["0", "1000001", "18446744073709551615", "-1", "x"] {
            let e = parse_count(bad).unwrap_err();
            assert!(e.contains("from 1 to 1000000"), "{bad}: {e}");
        }
    }
}
