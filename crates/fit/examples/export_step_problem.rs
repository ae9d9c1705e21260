//! Exports the problem of the reference training step (`benches/train_step.rs`: the ICT
//! model with K = 53, 101 synthetic scans with seed 1, `TrainConfig::default_recipe()`,
//! ground-truth parameters) as plain `.npy` files, with our loss, gradients and two Adam
//! steps as `reference.json`, so that a peer implementation (`benches/peer/`) can be checked
//! against this one and timed on the same problem.
//!
//! `cd crates/fit && cargo run --release --example export_step_problem -- OUT_DIR`
//!
//! Every array keeps the shape the Rust docs give it (`[3V, N]` is written as a C-order
//! `(3V, N)` array; point `p`'s xyz at rows `3p..3p + 3`). Files:
//! - parameters: `basis` Φ `(3V, K)`, `identity` α `(K, N)`, `expression` β `(E, N)`,
//!   `pose` γ `(3J, N)` (row `3j + axis`), `translation` τ `(3, N)`; and the same five with
//!   the prefix `perturbed_`, a second point where every loss term is active;
//! - constants: `template` `(3V,)`, `expression_basis` Ψ `(3V, E)`, `scans` `(3V, N)`,
//!   `data_rows` `(3V,)`, `scan_normals` `(3V_s, N)`; the sparse `regressor` `[J, V]`,
//!   `skin` `[V, J + 1]` (influence 0 the static base frame) and `laplacian` `[V, V]` as
//!   COO triplets `NAME_rows`, `NAME_cols` (int64) and `NAME_vals`; every field of
//!   `SurfaceIndex` as `surface_FIELD` (`lap_entries` split into `surface_lap_cols` and
//!   `surface_lap_vals`); `joint_limits` `(J, 3, 2)` and `joint_parents` `(J,)` (−1 = root);
//! - `problem.json`: sizes, loss weights, each term's normalising constant and its full
//!   multiplier, `NORMAL_EPS`, learning rates and Adam settings, and the shape of every file;
//! - `reference.json`: at both points the loss total and each weighted term, and per
//!   parameter group the gradient's Frobenius norm and a few entries; then, from the
//!   ground truth, two Adam steps at the base learning rates: the norm of each group's
//!   change and the loss after them.

#![allow(clippy::print_stderr, reason = "an example reports what it wrote")]

use facefit_autodiff::{Graph, NoTape, SparseMatrix, Tape, Tensor};
use facefit_fit::problem::{Basis, GROUP_NAMES, N_POSE, Params, Problem, Vars, loss};
use facefit_fit::surface_terms::NORMAL_EPS;
use facefit_fit::synth::{SynthOptions, synth_scan};
use facefit_fit::{AdamState, TrainConfig};
use facefit_model::skeleton::{JOINT_PARENTS, N_JOINTS};
use facefit_model::{Evaluator, FaceModel};
use rayon::prelude::*;
use serde_json::{Map, Value, json};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[global_allocator]
static ALLOC: facefit_autodiff::alloc::LargeBlockCache = facefit_autodiff::alloc::LargeBlockCache;

/// Scans and identity components of the reference step.
const N: usize = 101;
const K: usize = 53;

/// The bench's `setup()`: model, problem, recipe and ground-truth parameters.
fn setup() -> (Problem, Params, TrainConfig) {
    let model: FaceModel = facefit_model::ict::import(&facefit_testdata::ict_dir(), K)
        .expect("ICT import")
        .0;
    let ev = Evaluator::<f64>::new(&model);
    let opts = SynthOptions {
        seed: 1,
        ..SynthOptions::default()
    };
    let scans: Vec<_> = (0..N as u64)
        .into_par_iter()
        .map(|i| synth_scan(&model, &ev, &opts, i))
        .collect();
    let config = TrainConfig::default_recipe();
    let positions: Vec<Vec<[f64; 3]>> = scans.iter().map(|s| s.positions.clone()).collect();
    let problem = Problem::new(&model, &positions, None, &config.surface_region).expect("problem");
    let resolved: Vec<_> = scans
        .iter()
        .map(|s| s.params.to_theta(&model).expect("resolve"))
        .collect();
    let e = model.n_expressions();
    let params = Params {
        basis: Tensor::from_mat(model.identity_basis.as_ref()),
        identity: Tensor::from_fn(K, N, |r, c| resolved[c].identity[r]),
        expression: Tensor::from_fn(e, N, |r, c| resolved[c].expression[r]),
        pose: Tensor::from_fn(N_POSE, N, |r, c| resolved[c].pose[r / 3][r % 3]),
        translation: Tensor::from_fn(3, N, |r, c| resolved[c].translation[r]),
    };
    (problem, params, config)
}

/// A deterministic pattern in `[−1, 1]`, different for every entry and group.
fn wiggle(group: usize, r: usize, c: usize) -> f64 {
    ((r as f64) * 0.7311 + (c as f64) * 1.913 + (group as f64) * 0.377).sin()
}

/// A second evaluation point where every term is active: expression weights and joint
/// angles pushed past their barriers, a basis noisy enough to collapse some triangles of
/// the identity meshes (the degenerate-face penalty), and shifted coefficients.
fn perturbed(p: &Params) -> Params {
    let shift = |t: &Tensor, group: usize, amp: f64| {
        Tensor::from_fn(t.rows(), t.cols(), |r, c| {
            t.get(r, c) + amp * wiggle(group, r, c)
        })
    };
    Params {
        basis: shift(&p.basis, 0, 0.02),
        identity: shift(&p.identity, 1, 0.3),
        expression: shift(&p.expression, 2, 0.3),
        pose: shift(&p.pose, 3, 0.6),
        translation: shift(&p.translation, 4, 0.2),
    }
}

// ---- NPY v1.0 ------------------------------------------------------------------------

/// Writes a C-order little-endian array: `descr` is `<f8` or `<i8`, `data` its bytes.
fn write_npy(path: &Path, descr: &str, shape: &[usize], data: &[u8]) {
    let dims = match shape {
        [n] => format!("({n},)"),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(usize::to_string)
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let mut header = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {dims}, }}");
    // Magic (6) + version (2) + header length (2) + header, padded with spaces and ended by
    // a newline to a multiple of 64 bytes.
    let unpadded = 10 + header.len() + 1;
    header.push_str(&" ".repeat(unpadded.next_multiple_of(64) - unpadded));
    header.push('\n');
    let mut f = std::io::BufWriter::new(
        std::fs::File::create(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())),
    );
    f.write_all(b"\x93NUMPY\x01\x00").expect("write");
    f.write_all(
        &u16::try_from(header.len())
            .expect("short header")
            .to_le_bytes(),
    )
    .expect("write");
    f.write_all(header.as_bytes()).expect("write");
    f.write_all(data).expect("write");
    f.flush().expect("write");
}

/// The export folder, and the manifest of what was written (name → shape and dtype).
struct Out {
    dir: PathBuf,
    files: Map<String, Value>,
    sparse: Map<String, Value>,
}

impl Out {
    fn f64s(&mut self, name: &str, shape: &[usize], v: &[f64]) {
        assert_eq!(shape.iter().product::<usize>(), v.len(), "{name}: shape");
        let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        write_npy(&self.dir.join(format!("{name}.npy")), "<f8", shape, &bytes);
        self.files
            .insert(name.into(), json!({"dtype": "float64", "shape": shape}));
    }

    fn i64s(&mut self, name: &str, shape: &[usize], v: &[i64]) {
        assert_eq!(shape.iter().product::<usize>(), v.len(), "{name}: shape");
        let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        write_npy(&self.dir.join(format!("{name}.npy")), "<i8", shape, &bytes);
        self.files
            .insert(name.into(), json!({"dtype": "int64", "shape": shape}));
    }

    /// A tensor `[r, c]` as a C-order `(r, c)` array (`(r,)` when `c == 1` and `flat`).
    fn tensor(&mut self, name: &str, t: &Tensor, flat: bool) {
        let (r, c) = t.shape();
        let row_major: Vec<f64> = (0..r)
            .flat_map(|i| (0..c).map(move |j| (i, j)))
            .map(|(i, j)| t.get(i, j))
            .collect();
        if flat && c == 1 {
            self.f64s(name, &[r], &row_major);
        } else {
            self.f64s(name, &[r, c], &row_major);
        }
    }

    /// A sparse matrix as COO triplets in row order.
    fn sparse(&mut self, name: &str, m: &SparseMatrix) {
        let (mut rows, mut cols, mut vals) = (vec![], vec![], vec![]);
        for i in 0..m.nrows() {
            let (c, v) = m.row(i);
            rows.extend(std::iter::repeat_n(i as i64, c.len()));
            cols.extend(c.iter().map(|&c| c as i64));
            vals.extend_from_slice(v);
        }
        let nnz = vals.len();
        self.i64s(&format!("{name}_rows"), &[nnz], &rows);
        self.i64s(&format!("{name}_cols"), &[nnz], &cols);
        self.f64s(&format!("{name}_vals"), &[nnz], &vals);
        self.sparse.insert(
            name.into(),
            json!({"shape": [m.nrows(), m.ncols()], "nnz": nnz}),
        );
    }

    fn params(&mut self, prefix: &str, p: &Params) {
        for (name, t) in GROUP_NAMES.iter().zip(p.groups()) {
            self.tensor(&format!("{prefix}{name}"), t, false);
        }
    }
}

fn u32s_to_i64(v: impl IntoIterator<Item = u32>) -> Vec<i64> {
    v.into_iter().map(i64::from).collect()
}

// ---- reference values ----------------------------------------------------------------

fn frobenius(t: &Tensor) -> f64 {
    t.as_slice().iter().map(|x| x * x).sum::<f64>().sqrt()
}

/// A few entries `[row, col, value]`: corners, the middle and the largest in magnitude.
fn samples(t: &Tensor) -> Vec<Value> {
    let (r, c) = t.shape();
    let arg_max = t
        .as_slice()
        .iter()
        .enumerate()
        .fold((0, 0.0_f64), |(bi, bv), (i, x)| {
            if x.abs() > bv { (i, x.abs()) } else { (bi, bv) }
        })
        .0;
    let mut at = vec![
        (0, 0),
        (r / 2, c / 2),
        (r / 3, (2 * c) / 3),
        (r - 1, c - 1),
        (arg_max % r, arg_max / r),
    ];
    at.dedup();
    at.into_iter()
        .map(|(i, j)| json!([i, j, t.get(i, j)]))
        .collect()
}

/// Loss terms and gradients of `params`, on a tape.
fn evaluate(problem: &Problem, config: &TrainConfig, params: &Params) -> (Value, Vec<Tensor>) {
    let mut tape = Tape::new();
    let v = Vars::on(&mut tape, params, Basis::Learned);
    let l = loss(&mut tape, problem, &v, &config.weights, Basis::Learned);
    let terms: Map<String, Value> = l
        .terms
        .iter()
        .map(|(n, x)| ((*n).to_string(), json!(tape.value(x).item())))
        .collect();
    let total = tape.value(&l.total).item();
    let grads = tape.backward(l.total);
    let handles = v.groups();
    let g: Vec<Tensor> = handles
        .iter()
        .map(|h| grads.wrt(**h).expect("every group has a gradient").clone())
        .collect();
    let per_group: Map<String, Value> = GROUP_NAMES
        .iter()
        .zip(&g)
        .map(|(name, g)| {
            (
                (*name).to_string(),
                json!({"norm": frobenius(g), "samples": samples(g)}),
            )
        })
        .collect();
    (
        json!({"loss": {"total": total, "terms": terms}, "grad": per_group}),
        g,
    )
}

fn main() {
    let dir = PathBuf::from(
        std::env::args()
            .nth(1)
            .expect("usage: export_step_problem OUT_DIR"),
    );
    std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    let t0 = Instant::now();
    let (problem, params, config) = setup();
    let s = &problem.surface;
    let (nv, e) = (problem.n_vertices(), problem.model.n_expressions());
    let ns = s.vertices.len();
    eprintln!(
        "setup: N = {N}, V = {nv}, K = {K}, E = {e}, V_s = {ns}, T = {}, edges = {}, {:.1} s",
        s.triangles.len(),
        s.edges.len(),
        t0.elapsed().as_secs_f64()
    );

    let mut out = Out {
        dir: dir.clone(),
        files: Map::new(),
        sparse: Map::new(),
    };
    out.params("", &params);
    let pert = perturbed(&params);
    out.params("perturbed_", &pert);
    out.tensor("template", &problem.template, true);
    out.tensor("expression_basis", &problem.expression_basis, false);
    out.tensor("scans", &problem.scans, false);
    out.f64s("data_rows", &[3 * nv], &problem.data_rows);
    out.tensor("scan_normals", &problem.scan_normals, false);
    out.sparse("regressor", &problem.regressor);
    out.sparse("skin", &problem.skin);
    out.sparse("laplacian", &problem.laplacian);
    out.i64s(
        "surface_vertices",
        &[ns],
        &u32s_to_i64(s.vertices.iter().copied()),
    );
    let nt = s.triangles.len();
    out.i64s(
        "surface_triangles_local",
        &[nt, 3],
        &u32s_to_i64(s.triangles_local.iter().flatten().copied()),
    );
    out.i64s(
        "surface_triangles",
        &[nt, 3],
        &u32s_to_i64(s.triangles.iter().flatten().copied()),
    );
    out.i64s(
        "surface_edges",
        &[s.edges.len(), 2],
        &u32s_to_i64(s.edges.iter().flatten().copied()),
    );
    out.f64s(
        "surface_template_edges_sq",
        &[s.edges.len()],
        &s.template_edges_sq,
    );
    out.i64s(
        "surface_lap_row_ptr",
        &[s.lap_row_ptr.len()],
        &s.lap_row_ptr.iter().map(|&x| x as i64).collect::<Vec<_>>(),
    );
    out.i64s(
        "surface_lap_cols",
        &[s.lap_entries.len()],
        &u32s_to_i64(s.lap_entries.iter().map(|e| e.0)),
    );
    out.f64s(
        "surface_lap_vals",
        &[s.lap_entries.len()],
        &s.lap_entries.iter().map(|e| e.1).collect::<Vec<_>>(),
    );
    out.f64s(
        "surface_template_laplacian",
        &[3 * ns],
        &s.template_laplacian,
    );
    out.f64s("surface_inv_min_area_sq", &[nt], &s.inv_min_area_sq);
    let limits: Vec<f64> = problem
        .model
        .skeleton
        .limits
        .iter()
        .flatten()
        .flatten()
        .copied()
        .collect();
    out.f64s("joint_limits", &[N_JOINTS, 3, 2], &limits);
    let parents: Vec<i64> = JOINT_PARENTS
        .iter()
        .map(|p| p.map_or(-1, |p| p as i64))
        .collect();
    out.i64s("joint_parents", &[N_JOINTS], &parents);

    // The normalising constants of `problem::loss`, and each term's full multiplier.
    let w = &config.weights;
    let (n, nvf, kf, nsf) = (N as f64, nv as f64, K as f64, ns as f64);
    let nd = problem.n_data_vertices as f64;
    let ne = s.edges.len().max(1) as f64;
    let ntf = nt.max(1) as f64;
    let normalisers = json!({
        "vertex": 100.0 / (n * nd),
        "normal": 1.0 / (n * nsf),
        "expression_barrier": 1.0 / n,
        "pose_barrier": 1.0 / n,
        "identity_l2": 1.0 / (n * kf),
        "basis_l2": 100.0 / (nvf * kf),
        "smoothness": 100.0 / (nvf * kf),
        "edge_length": 1e4 / (n * ne),
        "curvature": 100.0 / (n * nsf),
        "degenerate": 1.0 / (n * ntf),
    });
    let scales: Map<String, Value> = normalisers
        .as_object()
        .expect("object")
        .iter()
        .map(|(k, v)| {
            let wk = serde_json::to_value(w).expect("weights")[k]
                .as_f64()
                .expect("weight");
            (k.clone(), json!(wk * v.as_f64().expect("number")))
        })
        .collect();
    let problem_json = json!({
        "sizes": {
            "N": N, "V": nv, "K": K, "E": e, "J": N_JOINTS, "influences": N_JOINTS + 1,
            "V_s": ns, "T": nt, "edges": s.edges.len(),
            "data_vertices": problem.n_data_vertices,
        },
        "weights": w,
        "normalisers": normalisers,
        "term_scales": scales,
        "normal_eps": NORMAL_EPS,
        "learning_rates": config.learning_rates,
        "adam": config.adam,
        "surface_region": config.surface_region,
        "layout": "arrays keep the Rust shapes, C order: [3V, N] is (3V, N), point p's xyz at \
                   rows 3p..3p+3; rotations R = Rx(a) Ry(b) Rz(c); sparse matrices as COO",
        "files": out.files,
        "sparse": out.sparse,
    });

    // Reference values at both points, then two Adam steps from the ground truth.
    let t1 = Instant::now();
    let (at_truth, g0) = evaluate(&problem, &config, &params);
    let (at_perturbed, _) = evaluate(&problem, &config, &pert);
    let lr = &config.learning_rates;
    let rates = [
        lr.basis,
        lr.identity,
        lr.expression,
        lr.pose,
        lr.translation,
    ];
    let mut x = params.clone();
    let mut adam: Vec<AdamState> = params
        .groups()
        .iter()
        .map(|t| AdamState::new(t.rows(), t.cols()))
        .collect();
    let mut grads = g0;
    for step in 0..2 {
        if step > 0 {
            grads = evaluate(&problem, &config, &x).1;
        }
        for (((p, g), st), r) in x
            .groups_mut()
            .into_iter()
            .zip(&grads)
            .zip(&mut adam)
            .zip(rates)
        {
            st.step(&config.adam, r, p, g);
        }
    }
    let change: Map<String, Value> = GROUP_NAMES
        .iter()
        .zip(x.groups().iter().zip(params.groups()))
        .map(|(name, (a, b))| {
            let d: f64 = a
                .as_slice()
                .iter()
                .zip(b.as_slice())
                .map(|(a, b)| (a - b) * (a - b))
                .sum();
            ((*name).to_string(), json!(d.sqrt()))
        })
        .collect();
    let mut g = NoTape;
    let v = Vars::on(&mut g, &x, Basis::Learned);
    let after = loss(&mut g, &problem, &v, &config.weights, Basis::Learned)
        .total
        .item();
    let reference = json!({
        "ground_truth": at_truth,
        "perturbed": at_perturbed,
        "adam": {
            "steps": 2,
            "learning_rates": "base rates of the recipe, no schedule",
            "change_norm": change,
            "loss_total_after": after,
        },
    });
    eprintln!(
        "reference values (tape loss and backward at 2 points, 2 Adam steps): {:.1} s",
        t1.elapsed().as_secs_f64()
    );
    let write_json = |name: &str, v: &Value| {
        let path = dir.join(name);
        std::fs::write(&path, serde_json::to_string_pretty(v).expect("json") + "\n")
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    };
    write_json("problem.json", &problem_json);
    write_json("reference.json", &reference);
    eprintln!(
        "wrote {} arrays, problem.json and reference.json to {} ({:.1} s)",
        out.files.len(),
        dir.display(),
        t0.elapsed().as_secs_f64()
    );
}
