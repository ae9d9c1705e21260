//! Test support only: finds the real ICT-FaceKit `FaceXModel/` folder for tests and
//! benchmarks, and the Python that oracle scripts run in.
//!
//! Order: `$FACEFIT_ICT_DIR` if set; else `<workspace>/target/ict/FaceXModel`, unpacked on
//! first use from `<workspace>/../shared/ict-facekit/FaceXModel.tar.xz` (read-only; never
//! written to). Unpacking goes to a temporary sibling folder that is renamed into place, so
//! concurrent test binaries and an interrupted unpack never see a half-written folder.

use std::path::PathBuf;
use std::process::Command;
use std::sync::OnceLock;

/// The workspace root: the nearest folder above the running test's crate (the
/// `CARGO_MANIFEST_DIR` cargo sets at run time, else the current folder) that holds
/// `Cargo.lock`.
pub fn workspace_root() -> PathBuf {
    let start = std::env::var_os("CARGO_MANIFEST_DIR")
        .map(PathBuf::from)
        .or_else(|| std::env::current_dir().ok())
        .unwrap_or_else(|| PathBuf::from("."));
    start
        .ancestors()
        .find(|d| d.join("Cargo.lock").is_file())
        .unwrap_or(&start)
        .to_path_buf()
}

/// A Python interpreter for oracle scripts that can `import {modules}` (for example
/// `"numpy"` or `"sklearn, numpy"`): `$FACEFIT_PYTHON` if it can, else the project's
/// `.venv/bin/python` (`scripts/setup-python.sh`); `None` if neither can.
pub fn python_with(modules: &str) -> Option<PathBuf> {
    let import = format!("import {modules}");
    std::env::var_os("FACEFIT_PYTHON")
        .map(PathBuf::from)
        .into_iter()
        .chain([workspace_root().join(".venv/bin/python")])
        .find(|p| {
            Command::new(p)
                .args(["-c", &import])
                .output()
                .is_ok_and(|o| o.status.success())
        })
}

/// The shared data folder beside the checkout (`<root>/../shared`).
pub fn shared_dir() -> PathBuf {
    workspace_root().join("..").join("shared")
}

/// The ICT `FaceXModel/` folder, unpacked once per machine (cached under `target/ict`).
///
/// Panics with a message saying what is missing: tests cannot run without the data.
pub fn ict_dir() -> PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        if let Some(dir) = std::env::var_os("FACEFIT_ICT_DIR") {
            return PathBuf::from(dir);
        }
        let cache = workspace_root().join("target").join("ict");
        let dir = cache.join("FaceXModel");
        if dir.join("vertex_indices.json").is_file() {
            return dir;
        }
        let archive = shared_dir().join("ict-facekit").join("FaceXModel.tar.xz");
        assert!(
            archive.is_file(),
            "ICT data not found: set FACEFIT_ICT_DIR or provide {}",
            archive.display()
        );
        std::fs::create_dir_all(&cache).expect("create target/ict");
        let tmp = cache.join(format!("unpack-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp).expect("create unpack folder");
        let status = Command::new("tar")
            .arg("-xJf")
            .arg(&archive)
            .arg("-C")
            .arg(&tmp)
            .status()
            .expect("run tar");
        assert!(status.success(), "tar -xJf {} failed", archive.display());
        // Another process may have won the race; either way the folder is complete.
        if std::fs::rename(tmp.join("FaceXModel"), &dir).is_err() {
            assert!(dir.join("vertex_indices.json").is_file());
        }
        let _ = std::fs::remove_dir_all(&tmp);
        dir
    })
    .clone()
}

/// The ICT licence file, which must travel with any copy or derivative of the data.
pub fn ict_license() -> PathBuf {
    shared_dir().join("ict-facekit").join("LICENSE")
}

/// `n` pseudo-random bytes from `seed` (xorshift64; NULs and every other value occur), for
/// tests that feed readers binary garbage.
pub fn garbage_bytes(seed: u64, n: usize) -> Vec<u8> {
    let mut state = seed.max(1);
    (0..n)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 56) as u8
        })
        .collect()
}
