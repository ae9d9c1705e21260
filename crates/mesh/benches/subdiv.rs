//! Catmull-Clark stencils on the full ICT mesh at level 3: stencil build, one mesh, and a
//! batch of 101 meshes (`[V, 303]`), against Blender's Subdivision Surface modifier.
//!
//! Run: `cargo bench -p facefit-mesh --bench subdiv`. Before divan's table, `main` prints
//! Blender's evaluation time for the same mesh and level (when `.venv` exists, see
//! `scripts/setup-render.sh`) and the achieved memory bandwidth of the products, counting
//! compulsory traffic: the output written once, the stencil's row pointers, column indices
//! and weights read once, and the input read once.

use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use facefit_mesh::{Subdivider, Topology};

const LEVELS: usize = 3;
const BATCH: usize = 101;

struct Ict {
    positions: Vec<[f64; 3]>,
    topology: Topology,
}

/// Minimal OBJ reader (v and f lines) for the ICT template.
fn ict() -> &'static Ict {
    static ICT: std::sync::OnceLock<Ict> = std::sync::OnceLock::new();
    ICT.get_or_init(|| {
        let text = std::fs::read_to_string(obj_path()).expect("read ICT neutral");
        let (mut positions, mut polygons) = (Vec::new(), Vec::<Vec<u32>>::new());
        for line in text.lines() {
            let mut it = line.split_whitespace();
            match it.next() {
                Some("v") => {
                    let p: Vec<f64> = it.take(3).map(|x| x.parse().expect("float")).collect();
                    positions.push([p[0], p[1], p[2]]);
                }
                Some("f") => polygons.push(
                    it.map(|c| {
                        c.split('/')
                            .next()
                            .expect("index")
                            .parse::<u32>()
                            .expect("u32")
                            - 1
                    })
                    .collect(),
                ),
                _ => {}
            }
        }
        Ict {
            positions,
            topology: Topology::from_polygons(&polygons),
        }
    })
}

fn obj_path() -> PathBuf {
    facefit_testdata::ict_dir().join("generic_neutral_mesh.obj")
}

fn subdivider() -> &'static Subdivider {
    static S: std::sync::OnceLock<Subdivider> = std::sync::OnceLock::new();
    S.get_or_init(|| {
        let m = ict();
        Subdivider::new(&m.topology, LEVELS, m.positions.len()).expect("valid ICT topology")
    })
}

fn batch_input() -> Vec<f64> {
    // 101 distinct meshes: the neutral, shifted per mesh (the stencil does not care).
    let m = ict();
    let mut x = vec![0.0; m.positions.len() * 3 * BATCH];
    for (j, p) in m.positions.iter().enumerate() {
        for k in 0..BATCH {
            for d in 0..3 {
                x[j * 3 * BATCH + 3 * k + d] = p[d] + 0.01 * k as f64;
            }
        }
    }
    x
}

#[divan::bench(sample_count = 5)]
fn build_stencil(bencher: divan::Bencher) {
    let m = ict();
    bencher.bench(|| Subdivider::new(&m.topology, LEVELS, m.positions.len()).expect("valid"));
}

#[divan::bench(sample_count = 20)]
fn apply_one_mesh(bencher: divan::Bencher) {
    let (s, m) = (subdivider(), ict());
    let x: Vec<f64> = m.positions.iter().flatten().copied().collect();
    let mut out = vec![0.0; s.n_refined_vertices() * 3];
    bencher.bench_local(|| s.apply_rows_into(&x, 3, &mut out));
}

#[divan::bench(sample_count = 3)]
fn apply_batch_101(bencher: divan::Bencher) {
    let s = subdivider();
    let x = batch_input();
    let mut out = vec![0.0; s.n_refined_vertices() * 3 * BATCH];
    bencher.bench_local(|| s.apply_rows_into(&x, 3 * BATCH, &mut out));
}

/// Median seconds of `reps` runs of `f`.
fn median_s(reps: usize, mut f: impl FnMut()) -> f64 {
    let mut t: Vec<f64> = (0..reps)
        .map(|_| {
            let start = Instant::now();
            f();
            start.elapsed().as_secs_f64()
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[reps / 2]
}

/// Blender's own evaluation time (seconds) for the same mesh and level, if the venv exists.
fn blender_eval_s() -> Option<f64> {
    let root = facefit_testdata::workspace_root();
    let python = std::env::var_os("FACEFIT_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| root.join(".venv/bin/python"));
    if !python.exists() {
        return None;
    }
    let out = std::env::temp_dir().join(format!("facefit-bench-subdiv-{}.npy", std::process::id()));
    let run = Command::new(python)
        .arg(root.join("scripts/blender_subdiv.py"))
        .args(["--", "--levels", &LEVELS.to_string()])
        .arg(obj_path())
        .arg(&out)
        .output()
        .ok()?;
    for suffix in ["npy", "face_sizes.npy", "corners.npy", "uvs.npy"] {
        let _ = std::fs::remove_file(out.with_extension(suffix));
    }
    let stdout = String::from_utf8_lossy(&run.stdout);
    stdout
        .lines()
        .find_map(|l| l.strip_prefix("blender_subdiv:"))?
        .split_whitespace()
        .find_map(|kv| kv.strip_prefix("eval_s="))?
        .parse()
        .ok()
}

#[allow(clippy::print_stdout, reason = "a benchmark reports its figures")]
fn main() {
    let m = ict();
    let start = Instant::now();
    let s = subdivider();
    let build_s = start.elapsed().as_secs_f64();
    let nnz = s.stencil().val().len();
    let (v0, vl) = (s.n_control_vertices(), s.n_refined_vertices());
    println!(
        "ICT level {LEVELS}: {v0} -> {vl} vertices, stencil nnz {nnz} ({:.1} per row), first build {build_s:.3} s",
        nnz as f64 / vl as f64
    );
    match blender_eval_s() {
        Some(t) => println!("Blender 5.0.1 SUBSURF level {LEVELS} (evaluate + to_mesh): {t:.3} s"),
        None => println!("Blender: no .venv (run scripts/setup-render.sh) — skipped"),
    }
    let stencil_bytes = (nnz * 16 + (vl + 1) * 8) as f64;
    for (name, width, reps) in [("one mesh", 3, 21), ("batch of 101", 3 * BATCH, 3)] {
        let x: Vec<f64> = if width == 3 {
            m.positions.iter().flatten().copied().collect()
        } else {
            batch_input()
        };
        let mut out = vec![0.0; vl * width];
        s.apply_rows_into(&x, width, &mut out);
        let t = median_s(reps, || s.apply_rows_into(&x, width, &mut out));
        let bytes = stencil_bytes + ((vl + v0) * width * 8) as f64;
        println!(
            "apply {name} (width {width}): {:.2} ms, {:.1} GB/s compulsory traffic ({:.2} GB moved)",
            t * 1e3,
            bytes / t / 1e9,
            bytes / 1e9
        );
    }
    divan::main();
}
