//! The command-line layer: argument parsing, progress, logging and run folders. Only this
//! crate touches clap, terminals and the file-system layout of a run; the libraries return
//! typed errors and never print.

pub mod cmd;
pub mod font;
pub mod picture;
pub mod plot;

use anyhow::{Context, Result};
use std::path::Path;

/// Prints a line for the user (the one place the binaries print results). A closed pipe
/// (`facefit info m.npz | head`) is not an error.
pub fn say(text: &str) {
    use std::io::Write;
    let _ = writeln!(std::io::stdout().lock(), "{text}");
}

/// The repository the defaults come from (`<repo>/scripts/render.py`, `<repo>/.venv`,
/// `<repo>/../shared/hdri`): `$FACEFIT_ROOT` if set; else the checkout the binary was
/// built from, if it is still there; else the nearest folder above the executable that
/// holds `scripts/render.py` (a binary copied into an image beside its repository).
pub fn repo_root() -> std::path::PathBuf {
    if let Some(root) = std::env::var_os("FACEFIT_ROOT") {
        return root.into();
    }
    let built = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let holds_scripts = |p: &Path| p.join("scripts/render.py").is_file();
    if holds_scripts(&built) {
        return built;
    }
    std::env::current_exe()
        .ok()
        .and_then(|exe| {
            exe.ancestors()
                .skip(1)
                .find(|p| holds_scripts(p))
                .map(Path::to_path_buf)
        })
        .unwrap_or(built)
}

/// A command stopped by Ctrl-C or SIGTERM before it finished, its state saved (the command
/// has said where): the process exits with [`INTERRUPTED_STATUS`], so that a script's
/// next step does not run on outputs that were never written.
#[derive(Debug)]
pub struct Interrupted;

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("interrupted")
    }
}

impl std::error::Error for Interrupted {}

/// The exit status of an [`Interrupted`] command (128 + SIGINT, the shells' convention).
pub const INTERRUPTED_STATUS: u8 = 130;

/// The process exit status for a command's result, printing the error chain (`error: …:
/// …`) on failure; [`INTERRUPTED_STATUS`] without a message for [`Interrupted`].
pub fn exit_code(result: Result<()>) -> std::process::ExitCode {
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) if e.is::<Interrupted>() => std::process::ExitCode::from(INTERRUPTED_STATUS),
        Err(e) => {
            use std::io::Write;
            let _ = writeln!(std::io::stderr().lock(), "{}", error_line(&e));
            std::process::ExitCode::FAILURE
        }
    }
}

/// The line the binaries print for an error: `error: ` and [`error_text`].
pub fn error_line(e: &anyhow::Error) -> String {
    format!("error: {}", error_text(e))
}

/// An error's chain (`a: b: c`) as the tools show it, on stderr and in logs: every number
/// that would print as dozens of digits (a value near ±1e308 or 5e-324 written out in full,
/// wherever in the chain it was formatted) in exponent form.
pub fn error_text(e: &anyhow::Error) -> String {
    compact_numbers(&format!("{e:#}"))
}

/// `text` with each run of more than 24 digits and points that reads as a number written
/// as `{:e}` (the same value, shortest form); other text as it was.
fn compact_numbers(text: &str) -> String {
    let number = |c: char| c.is_ascii_digit() || c == '.';
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    while let Some(start) = rest.find(|c: char| c.is_ascii_digit()) {
        let end = rest[start..]
            .find(|c| !number(c))
            .map_or(rest.len(), |n| start + n);
        let run = &rest[start..end];
        out.push_str(&rest[..start]);
        match run.parse::<f64>() {
            Ok(v) if run.len() > 24 => out.push_str(&format!("{v:e}")),
            _ => out.push_str(run),
        }
        rest = &rest[end..];
    }
    out.push_str(rest);
    out
}

/// Reads and parses a JSON file (a leading byte-order mark is skipped); errors name the
/// file, line and column.
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read", path.display()))?;
    parse_json(&text, path)
}

/// Parses JSON text read from `path`; the error is `file: field: message at line L column
/// C` ([`facefit_model::JsonError`]), the shape of every JSON error of the tools.
fn parse_json<T: serde::de::DeserializeOwned>(text: &str, path: &Path) -> Result<T> {
    facefit_model::json_from_str(text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
}

/// [`read_json`] for a file that says what it is in a top-level `"format"`: a file of
/// another format (another command's output given by mistake) is refused naming the format
/// found and the one expected, `what` the file is, before its fields are read.
pub fn read_json_format<T: serde::de::DeserializeOwned>(
    path: &Path,
    format: &str,
    what: &str,
) -> Result<T> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read", path.display()))?;
    let value: serde_json::Value = parse_json(&text, path)?;
    let found = match value.get("format") {
        Some(serde_json::Value::String(f)) if f == format => return parse_json(&text, path),
        Some(f) => format!("format: {f}, expected {format:?}"),
        None if value.is_object() => {
            format!("no \"format\" field, expected \"format\": {format:?}")
        }
        None => format!("not a JSON object, expected one with \"format\": {format:?}"),
    };
    anyhow::bail!("{}: {found} ({what})", path.display())
}

/// `x` as a person reads it: plainly, or in exponent form where plain digits would run
/// long (`1e300` rather than three hundred digits), to `digits` significant digits in
/// that form where given.
pub fn number(x: f64, digits: Option<usize>) -> String {
    if x == 0.0 || !x.is_finite() || (1e-4..1e6).contains(&x.abs()) {
        format!("{x}")
    } else if let Some(d) = digits {
        format!("{x:.*e}", d.saturating_sub(1))
    } else {
        format!("{x:e}")
    }
}

/// `x` to `decimals` places, or as [`number`] with four significant digits where that
/// would run past a million (a mesh posed ten kilometres away) or round to zero.
pub fn fixed(x: f64, decimals: usize) -> String {
    if x == 0.0 || !x.is_finite() || (1e-4..1e6).contains(&x.abs()) {
        format!("{x:.decimals$}")
    } else {
        number(x, Some(4))
    }
}

/// Checks an output path before any work ([`facefit_mesh::check_destination`]): its folder
/// exists and it is not itself a folder. `flag` names the argument in the error.
pub fn check_output(path: &Path, flag: &str) -> Result<()> {
    facefit_mesh::check_destination(path).with_context(|| flag.to_string())
}

/// [`check_output`] for a JSON output of a command that reads meshes and other files:
/// it names none of `inputs` (`(path, flag)`: writing it would replace that input), it
/// does not end in `.obj` or `.ply` (the JSON would replace a scan, or be read as one the
/// next time its folder is), and a file already there is not one of this project's files
/// of another kind (its `"format"` other than `writes`, such as a scan folder's
/// `truth.json`, which `facefit fit --out scans/truth.json` replaced with fitted
/// parameters).
pub fn check_json_output(
    path: &Path,
    flag: &str,
    inputs: &[(&Path, &str)],
    writes: Option<&str>,
) -> Result<()> {
    check_output(path, flag)?;
    if let Some((input, input_flag)) = inputs.iter().find(|(p, _)| same_file(path, p)) {
        anyhow::bail!(
            "{flag} {}: is the {input_flag} file {}; writing it would replace that input: \
             name another file",
            path.display(),
            input.display()
        );
    }
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    if let Some(ext @ ("obj" | "ply")) = ext.as_deref() {
        anyhow::bail!(
            "{flag} {}: a .{ext} name, but this output is JSON; expected a .json file \
             (a .{ext} beside the scans would be read as a scan)",
            path.display()
        );
    }
    if let Some(found) = json_format_of(path).filter(|f| Some(f.as_str()) != writes) {
        let expected = writes.map_or(String::new(), |w| format!(" or an earlier {w:?} file"));
        anyhow::bail!(
            "{flag} {}: holds a {found:?} file, which this command would replace with \
             another kind; expected a new path{expected}: name another file",
            path.display()
        );
    }
    Ok(())
}

/// The `"format"` of an existing JSON file of this project (at most 256 MiB), if it has one.
fn json_format_of(path: &Path) -> Option<String> {
    let len = std::fs::metadata(path).ok()?.len();
    if len > 256 << 20 {
        return None;
    }
    let bytes = std::fs::read(path).ok()?;
    let value: serde_json::Value = serde_json::from_slice(&bytes).ok()?;
    let format = value.get("format")?.as_str()?;
    format.starts_with("facefit-").then(|| format.to_string())
}

/// [`check_output`] for a mesh, with its format (`.obj` or `.ply`) from the extension.
pub fn check_mesh_output(path: &Path, flag: &str) -> Result<facefit_mesh::MeshFormat> {
    facefit_mesh::check_mesh_destination(path).with_context(|| flag.to_string())
}

/// Whether `a` and `b` name the same file, so that writing one would destroy the other:
/// where both exist, the same file on disk (on Unix the same device and inode, so a hard
/// link counts; elsewhere the same resolved path); otherwise the same path once their
/// folders are resolved (either may not exist yet).
pub fn same_file(a: &Path, b: &Path) -> bool {
    if let (Ok(x), Ok(y)) = (std::fs::metadata(a), std::fs::metadata(b)) {
        #[cfg(unix)]
        {
            use std::os::unix::fs::MetadataExt;
            return (x.dev(), x.ino()) == (y.dev(), y.ino());
        }
        #[cfg(not(unix))]
        let _ = (x, y);
    }
    let resolve = |p: &Path| {
        p.canonicalize().ok().or_else(|| {
            let dir = match p.parent() {
                Some(d) if !d.as_os_str().is_empty() => d,
                _ => Path::new("."),
            };
            Some(dir.canonicalize().ok()?.join(p.file_name()?))
        })
    };
    match (resolve(a), resolve(b)) {
        (Some(x), Some(y)) => x == y,
        _ => a == b,
    }
}

/// Stages pretty JSON ([`facefit_mesh::stage`]): written beside `path`, in place once
/// committed. The folder must exist.
pub fn stage_json<T: serde::Serialize>(path: &Path, value: &T) -> Result<facefit_mesh::Staged> {
    use std::io::Write;
    let text = serde_json::to_string_pretty(value)?;
    Ok(facefit_mesh::stage(path, |w| w.write_all(text.as_bytes()))?)
}

/// Writes pretty JSON atomically (temporary file in the same folder, then rename).
pub fn write_json<T: serde::Serialize>(path: &Path, value: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(value)?;
    write_atomic(path, text.as_bytes())
}

/// Writes one of many small JSON files: atomic (rename) but not synced, see
/// [`facefit_mesh::Durability::RenameOnly`]; the folder must exist.
pub fn write_json_unsynced<T: serde::Serialize>(path: &Path, value: &T) -> Result<()> {
    use std::io::Write;
    let text = serde_json::to_vec_pretty(value)?;
    facefit_mesh::write_atomic_with(path, facefit_mesh::Durability::RenameOnly, |w| {
        w.write_all(&text)
    })?;
    Ok(())
}

/// Writes bytes atomically (temporary file in the same folder, then rename), creating the
/// folder if needed.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir)
        .with_context(|| format!("{}: cannot create folder", dir.display()))?;
    facefit_mesh::write_atomic(path, |w| w.write_all(bytes))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::{compact_numbers, fixed, number};

    /// A number written out in full in an error comes out in exponent form, the same value;
    /// other numbers, and digit runs that are not one number, are left as they were.
    #[test]
    fn error_lines_show_numbers_compactly() {
        for v in [1e308, -1e308, 5e-324, 1.7976931348623157e308, 123456.75e200] {
            let shown = compact_numbers(&format!("f.json: x = {v}: too large"));
            let (head, tail) = shown.split_once(" = ").unwrap();
            assert_eq!(head, "f.json: x");
            let n = tail.strip_suffix(": too large").unwrap();
            assert!(n.len() < 24, "{shown}");
            assert_eq!(n.parse::<f64>().unwrap(), v, "{shown}");
        }
        for kept in [
            "scan_0001.ply: line 12: 26719 vertices, 0.5 mm, 18446744073709551615",
            "1.2.3.4.5.6.7.8.9.10.11.12.13.14",
            "",
        ] {
            assert_eq!(compact_numbers(kept), kept);
        }
    }

    /// Plain where plain is short; otherwise a short exponent form that reads back to the
    /// value within its four significant digits (before, `info` printed a mesh posed at
    /// 1e308 cm with three hundred digits per coordinate).
    #[test]
    fn numbers_stay_short_and_read_back() {
        assert_eq!(fixed(-13.5694, 3), "-13.569");
        assert_eq!(fixed(0.0, 3), "0.000");
        assert_eq!(fixed(f64::INFINITY, 3), "inf");
        assert_eq!(number(0.25, None), "0.25");
        assert_eq!(number(1e300, None), "1e300");
        assert_eq!(number(1e300, Some(4)), "1.000e300");
        assert_eq!(number(-2.5e-300, Some(4)), "-2.500e-300");
        assert_eq!(number(-0.25, Some(4)), "-0.25");
        assert_eq!(fixed(57.29577951308232, 1), "57.3");
        assert_eq!(fixed(5.7e301, 1), "5.700e301");
        for exponent in [-300, -20, -5, 6, 7, 20, 300] {
            for mantissa in [1.0, -2.5, 9.87654] {
                let x = mantissa * 10f64.powi(exponent);
                let shown = fixed(x, 3);
                assert!(shown.contains('e') && shown.len() <= 12, "{x}: {shown}");
                let back: f64 = shown.parse().unwrap();
                assert!(((back - x) / x).abs() < 5e-4, "{x}: {shown}");
            }
        }
    }
}
