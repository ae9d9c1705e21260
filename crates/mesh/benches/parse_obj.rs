//! OBJ parsing throughput on the real ICT meshes (the neutral, 100 identities and 57
//! expressions, about 2.5 MB each).
//!
//! `cargo bench -p facefit-mesh --bench parse_obj`. divan reports time per iteration and,
//! through `counter(BytesCount)`, bytes per second: `in_memory` parses bytes already in
//! memory (the parser alone); `from_files` includes reading each file (page cache, not
//! disk, after the first pass).

use std::path::PathBuf;
use std::sync::OnceLock;

use divan::Bencher;
use divan::counter::BytesCount;
use facefit_mesh::{parse_obj, read_obj};

fn main() {
    divan::main();
}

fn paths() -> &'static [PathBuf] {
    static PATHS: OnceLock<Vec<PathBuf>> = OnceLock::new();
    PATHS.get_or_init(|| {
        let mut paths: Vec<PathBuf> = std::fs::read_dir(facefit_testdata::ict_dir())
            .expect("read ICT folder")
            .map(|e| e.expect("dir entry").path())
            .filter(|p| p.extension().is_some_and(|e| e == "obj"))
            .collect();
        paths.sort();
        paths
    })
}

fn files() -> &'static [(PathBuf, Vec<u8>)] {
    static FILES: OnceLock<Vec<(PathBuf, Vec<u8>)>> = OnceLock::new();
    FILES.get_or_init(|| {
        paths()
            .iter()
            .map(|p| (p.clone(), std::fs::read(p).expect("read OBJ")))
            .collect()
    })
}

fn total_bytes() -> usize {
    files().iter().map(|(_, b)| b.len()).sum()
}

/// All ICT OBJs parsed from memory, one after the other.
#[divan::bench(sample_count = 10, sample_size = 1)]
fn in_memory(bencher: Bencher) {
    let files = files();
    bencher.counter(BytesCount::new(total_bytes())).bench(|| {
        for (path, bytes) in files {
            divan::black_box(parse_obj(bytes, path).expect("parse"));
        }
    });
}

/// All ICT OBJs read from their files and parsed.
#[divan::bench(sample_count = 10, sample_size = 1)]
fn from_files(bencher: Bencher) {
    let paths = paths();
    bencher.counter(BytesCount::new(total_bytes())).bench(|| {
        for path in paths {
            divan::black_box(read_obj(path).expect("read"));
        }
    });
}

/// The neutral mesh alone, from memory.
#[divan::bench(sample_count = 50)]
fn neutral_in_memory(bencher: Bencher) {
    let (path, bytes) = files()
        .iter()
        .find(|(p, _)| p.ends_with("generic_neutral_mesh.obj"))
        .expect("neutral mesh");
    bencher
        .counter(BytesCount::new(bytes.len()))
        .bench(|| parse_obj(bytes, path).expect("parse"));
}
