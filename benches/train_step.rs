//! The reference training step of DESIGN.md: N = 101 synthetic scans of the full ICT mesh
//! (V = 26,719), K = 53 identity components, E = 53 expressions, 4 joints, every loss term
//! of `fit/default.toml` on; one full-batch forward + backward + Adam update through
//! `Trainer::step` (what `facefit train` calls per iteration). Also the forward alone
//! (`NoTape`: the whole loss, and the posed meshes only) and the floor: faer's raw GEMMs of
//! the step (Φα, Ψβ forward; dΦ = dS·αᵀ, dα = Φᵀ·dS, dβ = Ψᵀ·dX backward),
//! 2·N·3V·(3K + 2E) ≈ 4.3 GFLOP.
//!
//! Before the benchmarks a per-phase breakdown is printed once (tape forward by term,
//! backward, Adam, and the step op by op, forward and backward, from a profiled tape; then
//! the products, faer's square-product rate and the memory rate on `[3V, N]` arrays);
//! set `FACEFIT_BENCH_NO_BREAKDOWN=1` to skip it, `FACEFIT_BENCH_PRODUCTS=f32` to break down
//! the step with `products = "f32"` instead. `FACEFIT_BENCH_EXPRESSION_FLOOR=0` runs
//! everything with the exact expression product instead of the recipe's
//! `expression_floor`.
//! Threads: run with `RAYON_NUM_THREADS=1` and `=2`.
//!
//! `cargo bench -p facefit-fit --bench train_step`

#![allow(
    clippy::print_stderr,
    reason = "a benchmark reports its setup and breakdown"
)]

use facefit_autodiff::{Graph, NoTape, NodeTime, Tape};
use facefit_fit::problem::{Basis, N_POSE, Params, Problem, TERM_ORDER, Vars, forward, loss};
use facefit_fit::synth::{SynthOptions, synth_scan};
use facefit_fit::{AdamState, Products, Tensor, TrainConfig, Trainer, Weights};
use facefit_model::{Evaluator, FaceModel};
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par};
use rayon::prelude::*;
use std::sync::OnceLock;
use std::time::Instant;

#[global_allocator]
static ALLOC: facefit_autodiff::alloc::LargeBlockCache = facefit_autodiff::alloc::LargeBlockCache;

const N: usize = 101;
const K: usize = 53;

fn main() {
    if std::env::var_os("FACEFIT_BENCH_NO_BREAKDOWN").is_none() {
        breakdown();
    }
    divan::main();
}

struct Setup {
    problem: Problem,
    params: Params,
    config: TrainConfig,
}

/// The model, 101 synthetic scans (default synth options, seed 1) and the ground-truth
/// parameters as the starting point (the step's cost does not depend on the values).
fn setup() -> &'static Setup {
    static S: OnceLock<Setup> = OnceLock::new();
    S.get_or_init(|| {
        let t0 = Instant::now();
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
        let mut config = TrainConfig::default_recipe();
        if let Ok(floor) = std::env::var("FACEFIT_BENCH_EXPRESSION_FLOOR") {
            config.expression_floor = floor.parse().expect("a floor in cm, e.g. 0");
        }
        let positions: Vec<Vec<[f64; 3]>> = scans.iter().map(|s| s.positions.clone()).collect();
        let mut problem =
            Problem::new(&model, &positions, None, &config.surface_region).expect("problem");
        problem.set_expression_floor(config.expression_floor);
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
        eprintln!(
            "setup: N = {N}, V = {}, K = {K}, E = {e}, surface V_s = {}, expression floor {} cm \
             (Ψβ keeps {:.1}% of Ψ), {:.1} s",
            problem.n_vertices(),
            problem.surface.vertices.len(),
            config.expression_floor,
            100.0 * problem.expression_blocks.kept(),
            t0.elapsed().as_secs_f64()
        );
        Setup {
            problem,
            params,
            config,
        }
    })
}

fn trainer() -> Trainer {
    trainer_with(Products::F64)
}

fn trainer_with(products: Products) -> Trainer {
    let s = setup();
    let config = TrainConfig {
        products,
        ..s.config.clone()
    };
    Trainer::new(s.problem.clone(), config, s.params.clone(), Basis::Learned)
}

/// One `Trainer::step`: tape forward of every term, backward, Adam on the five groups.
#[divan::bench(sample_count = 5, sample_size = 1)]
fn train_step(bencher: divan::Bencher) {
    let mut t = trainer();
    bencher.bench_local(|| t.step().expect("finite step"));
}

/// The same step with the dense products in `f32` (`products = "f32"`).
#[divan::bench(sample_count = 5, sample_size = 1)]
fn train_step_f32(bencher: divan::Bencher) {
    let mut t = trainer_with(Products::F32);
    bencher.bench_local(|| t.step().expect("finite step"));
}

/// The whole loss without gradients (`Trainer::evaluate`, on `NoTape`).
#[divan::bench(sample_count = 3, sample_size = 1)]
fn loss_notape(bencher: divan::Bencher) {
    let t = trainer();
    bencher.bench_local(|| t.evaluate());
}

/// The forward pass `F(θ, Φ)` alone (`Trainer::posed`, on `NoTape`).
#[divan::bench(sample_count = 3, sample_size = 1)]
fn forward_notape(bencher: divan::Bencher) {
    let t = trainer();
    bencher.bench_local(|| t.posed());
}

/// The floor: the five dense products of the step on faer, outputs preallocated.
#[divan::bench(sample_count = 5, sample_size = 1)]
fn gemm_floor(bencher: divan::Bencher) {
    let s = setup();
    let rows = 3 * s.problem.n_vertices();
    let e = s.problem.model.n_expressions();
    let phi = s.params.basis.as_mat();
    let alpha = s.params.identity.as_mat();
    let psi = s.problem.expression_basis.as_mat();
    let beta = s.params.expression.as_mat();
    let mut phi_alpha = Mat::<f64>::zeros(rows, N);
    let mut psi_beta = Mat::<f64>::zeros(rows, N);
    let grad = Mat::<f64>::from_fn(rows, N, |i, j| ((i * 7 + j * 13) % 17) as f64 * 1e-3);
    let mut d_phi = Mat::<f64>::zeros(rows, K);
    let mut d_alpha = Mat::<f64>::zeros(K, N);
    let mut d_beta = Mat::<f64>::zeros(e, N);
    let par = Par::rayon(0);
    eprintln!(
        "gemm_floor: {:.2} GFLOP per step",
        (2 * N * rows * (3 * K + 2 * e)) as f64 * 1e-9
    );
    bencher.bench_local(|| {
        matmul(phi_alpha.as_mut(), Accum::Replace, phi, alpha, 1.0, par);
        matmul(psi_beta.as_mut(), Accum::Replace, psi, beta, 1.0, par);
        matmul(
            d_phi.as_mut(),
            Accum::Replace,
            grad.as_ref(),
            alpha.transpose(),
            1.0,
            par,
        );
        matmul(
            d_alpha.as_mut(),
            Accum::Replace,
            phi.transpose(),
            grad.as_ref(),
            1.0,
            par,
        );
        matmul(
            d_beta.as_mut(),
            Accum::Replace,
            psi.transpose(),
            grad.as_ref(),
            1.0,
            par,
        );
        divan::black_box((&phi_alpha, &psi_beta, &d_phi, &d_alpha, &d_beta));
    });
}

/// Weights with only `name` kept at its recipe value (`"none"`: every weight zero).
fn only(w: &Weights, name: &str) -> Weights {
    let mut o = Weights {
        vertex: 0.0,
        normal: 0.0,
        expression_barrier: 0.0,
        pose_barrier: 0.0,
        identity_l2: 0.0,
        basis_l2: 0.0,
        smoothness: 0.0,
        edge_length: 0.0,
        curvature: 0.0,
        degenerate: 0.0,
    };
    match name {
        "vertex" => o.vertex = w.vertex,
        "normal" => o.normal = w.normal,
        "expression_barrier" => o.expression_barrier = w.expression_barrier,
        "pose_barrier" => o.pose_barrier = w.pose_barrier,
        "identity_l2" => o.identity_l2 = w.identity_l2,
        "basis_l2" => o.basis_l2 = w.basis_l2,
        "smoothness" => o.smoothness = w.smoothness,
        "edge_length" => o.edge_length = w.edge_length,
        "curvature" => o.curvature = w.curvature,
        "degenerate" => o.degenerate = w.degenerate,
        "none" => {}
        _ => unreachable!("{name}"),
    }
    o
}

/// Fastest of five timings of `f`, ms (the least disturbed by other work on a shared
/// machine).
fn best_ms(mut f: impl FnMut()) -> f64 {
    (0..reps())
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .fold(f64::INFINITY, f64::min)
}

/// How many times the breakdown runs each figure, keeping the fastest:
/// `FACEFIT_BENCH_REPS`, 5 unless set (more on a noisy machine).
fn reps() -> usize {
    std::env::var("FACEFIT_BENCH_REPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .filter(|&n| n > 0)
        .unwrap_or(5)
}

/// Prints where one step's time goes, from the public pieces `Trainer::step` is made of.
/// Per term: the loss with that term alone, minus the loss with none (which records the
/// identity meshes, the rest points and the frames, but no skinning: the posed meshes
/// are made inside the data terms' op, so the vertex and normal lines include skinning);
/// fastest of five. Then the whole step phase by phase and, from a profiled tape
/// ([`Tape::profiled`]), op by op, forward and backward: each figure the fastest of five
/// steps.
fn breakdown() {
    let s = setup();
    let mut problem = s.problem.clone();
    if std::env::var("FACEFIT_BENCH_PRODUCTS").as_deref() == Ok("f32") {
        problem.products = Products::F32;
    }
    let p = &problem;
    let w = &s.config.weights;
    let threads = rayon::current_num_threads();
    let fwd = best_ms(|| {
        let mut tape = Tape::new();
        let v = Vars::on(&mut tape, &s.params, Basis::Learned);
        divan::black_box(forward(&mut tape, p, &v));
    });
    let loss_with = |w: &Weights| {
        best_ms(|| {
            let mut tape = Tape::new();
            let v = Vars::on(&mut tape, &s.params, Basis::Learned);
            divan::black_box(loss(&mut tape, p, &v, w, Basis::Learned).total);
        })
    };
    let none = loss_with(&only(w, "none"));
    eprintln!(
        "breakdown ({threads} threads, products {:?}), ms, each figure the fastest of {}:",
        p.products,
        reps()
    );
    eprintln!("  tape forward F(θ, Φ)        {fwd:8.1}");
    eprintln!("  tape loss with no term      {none:8.1}");
    let mut sum_terms = 0.0;
    for name in TERM_ORDER {
        let t = loss_with(&only(w, name)) - none;
        sum_terms += t;
        eprintln!("  tape term {name:<18} {t:8.1}");
    }
    // The full step, phase by phase (as in Trainer::step).
    let mut adam: Vec<AdamState> = s
        .params
        .groups()
        .iter()
        .map(|t| AdamState::new(t.rows(), t.cols()))
        .collect();
    let mut params = s.params.clone();
    let (mut tf, mut tb, mut ta, mut tdrop) = (vec![], vec![], vec![], vec![]);
    let mut by_op: Vec<Vec<OpTime>> = Vec::new();
    for _ in 0..reps() {
        let t0 = Instant::now();
        let mut tape = Tape::profiled();
        let v = Vars::on(&mut tape, &params, Basis::Learned);
        let l = loss(&mut tape, p, &v, w, Basis::Learned);
        let _ = tape.value(&l.total).item();
        let t1 = Instant::now();
        let (grads, nodes) = tape.backward_profiled(l.total);
        drop(tape);
        let t2 = Instant::now();
        let handles = v.groups();
        let lr = &s.config.learning_rates;
        let base = [
            lr.basis,
            lr.identity,
            lr.expression,
            lr.pose,
            lr.translation,
        ];
        for (((x, h), st), r) in params
            .groups_mut()
            .into_iter()
            .zip(handles)
            .zip(&mut adam)
            .zip(base)
        {
            if let Some(g) = grads.wrt(*h) {
                st.step(&s.config.adam, r, x, g);
            }
        }
        let t3 = Instant::now();
        drop(grads);
        let t4 = Instant::now();
        tf.push((t1 - t0).as_secs_f64() * 1e3);
        tb.push((t2 - t1).as_secs_f64() * 1e3);
        ta.push((t3 - t2).as_secs_f64() * 1e3);
        tdrop.push((t4 - t3).as_secs_f64() * 1e3);
        by_op.push(op_times(&nodes));
    }
    let best = |v: Vec<f64>| v.into_iter().fold(f64::INFINITY, f64::min);
    let (tf, tb, ta, tdrop) = (best(tf), best(tb), best(ta), best(tdrop));
    eprintln!("  (sum of terms               {sum_terms:8.1})");
    eprintln!("  tape forward, whole loss    {tf:8.1}");
    eprintln!("  backward                    {tb:8.1}");
    eprintln!("  Adam (5 groups)             {ta:8.1}");
    eprintln!("  drop tape and gradients     {tdrop:8.1}");
    eprintln!("  step total                  {:8.1}", tf + tb + ta + tdrop);
    print_op_times(&by_op);
    gemm_breakdown();
    let mut g = NoTape;
    let t = best_ms(|| {
        let v = Vars::on(&mut g, &s.params, Basis::Learned);
        divan::black_box(loss(&mut g, p, &v, w, Basis::Learned).total);
    });
    eprintln!("  NoTape whole loss           {t:8.1}");
    let (hits, misses) = facefit_autodiff::alloc::LargeBlockCache::counts();
    eprintln!(
        "  large blocks: {hits} reused, {misses} from the system, {:.0} MB cached",
        facefit_autodiff::alloc::LargeBlockCache::cached_bytes() as f64 / 1e6
    );
    // Last, so that its arrays do not count in the cache figures above.
    memory_breakdown(3 * p.n_vertices());
}

/// One op's share of a step: its name, its nodes and their forward and backward ms.
struct OpTime {
    op: String,
    nodes: usize,
    forward: f64,
    backward: f64,
}

/// The profiled nodes of one step summed by op, in order of first appearance.
fn op_times(nodes: &[NodeTime]) -> Vec<OpTime> {
    let mut ops: Vec<OpTime> = Vec::new();
    for n in nodes {
        let i = match ops.iter().position(|o| o.op == n.op) {
            Some(i) => i,
            None => {
                ops.push(OpTime {
                    op: n.op.clone(),
                    nodes: 0,
                    forward: 0.0,
                    backward: 0.0,
                });
                ops.len() - 1
            }
        };
        ops[i].nodes += 1;
        ops[i].forward += n.forward_ms;
        ops[i].backward += n.backward_ms;
    }
    ops
}

/// The step's time by op (each figure the fastest over the profiled steps, which
/// record the same nodes), largest first; ops under 0.5 ms in all are summed on one line.
fn print_op_times(steps: &[Vec<OpTime>]) {
    let best = |f: fn(&OpTime) -> f64, i: usize| {
        steps.iter().map(|s| f(&s[i])).fold(f64::INFINITY, f64::min)
    };
    let mut rows: Vec<(String, usize, f64, f64)> = (0..steps[0].len())
        .map(|i| {
            let o = &steps[0][i];
            (
                o.op.clone(),
                o.nodes,
                best(|o| o.forward, i),
                best(|o| o.backward, i),
            )
        })
        .collect();
    rows.sort_by(|a, b| (b.2 + b.3).total_cmp(&(a.2 + a.3)));
    eprintln!("  by op (profiled tape), forward / backward:");
    let (mut rest, mut rest_ops) = ((0.0, 0.0), 0);
    for (op, nodes, f, b) in &rows {
        if f + b >= 0.5 {
            eprintln!("    {op:<40} {nodes:>3} nodes {f:7.1} {b:7.1}");
        } else {
            rest = (rest.0 + f, rest.1 + b);
            rest_ops += 1;
        }
    }
    eprintln!(
        "    ({rest_ops} other ops)                           {:7.1} {:7.1}",
        rest.0, rest.1
    );
}

/// The step's five products through the tape's `product` (fastest of five each), summed:
/// `Φα`, `Ψβ`, `dS·αᵀ`, `Φᵀ·dS`, `Ψᵀ·dX` (with `dX = dS`), ms.
fn five_products<T: facefit_autodiff::ops::dense::Scalar>(
    phi: MatRef<'_, T>,
    alpha: MatRef<'_, T>,
    psi: MatRef<'_, T>,
    beta: MatRef<'_, T>,
    grad: MatRef<'_, T>,
) -> f64 {
    use facefit_autodiff::ops::dense::product;
    let (rows, k, e, n) = (phi.nrows(), phi.ncols(), psi.ncols(), alpha.ncols());
    let mut out = Mat::<T>::zeros(rows, n);
    let mut d_phi = Mat::<T>::zeros(rows, k);
    let mut d_alpha = Mat::<T>::zeros(k, n);
    let mut d_beta = Mat::<T>::zeros(e, n);
    best_ms(|| product(out.as_mut(), Accum::Replace, phi, alpha))
        + best_ms(|| product(out.as_mut(), Accum::Replace, psi, beta))
        + best_ms(|| product(d_phi.as_mut(), Accum::Replace, grad, alpha.transpose()))
        + best_ms(|| product(d_alpha.as_mut(), Accum::Replace, phi.transpose(), grad))
        + best_ms(|| product(d_beta.as_mut(), Accum::Replace, psi.transpose(), grad))
}

/// Each of the floor's five GEMMs alone, ms (fastest of five).
fn gemm_breakdown() {
    let s = setup();
    let rows = 3 * s.problem.n_vertices();
    let e = s.problem.model.n_expressions();
    let phi = s.params.basis.as_mat();
    let alpha = s.params.identity.as_mat();
    let psi = s.problem.expression_basis.as_mat();
    let beta = s.params.expression.as_mat();
    let grad = Mat::<f64>::from_fn(rows, N, |i, j| ((i * 7 + j * 13) % 17) as f64 * 1e-3);
    let par = Par::rayon(0);
    let mut out = Mat::<f64>::zeros(rows, N);
    let t1 = best_ms(|| matmul(out.as_mut(), Accum::Replace, phi, alpha, 1.0, par));
    let t2 = best_ms(|| matmul(out.as_mut(), Accum::Replace, psi, beta, 1.0, par));
    let mut d_phi = Mat::<f64>::zeros(rows, K);
    let t3 = best_ms(|| {
        matmul(
            d_phi.as_mut(),
            Accum::Replace,
            grad.as_ref(),
            alpha.transpose(),
            1.0,
            par,
        )
    });
    let mut d_alpha = Mat::<f64>::zeros(K, N);
    let t4 = best_ms(|| {
        matmul(
            d_alpha.as_mut(),
            Accum::Replace,
            phi.transpose(),
            grad.as_ref(),
            1.0,
            par,
        )
    });
    let mut d_beta = Mat::<f64>::zeros(e, N);
    let t5 = best_ms(|| {
        matmul(
            d_beta.as_mut(),
            Accum::Replace,
            psi.transpose(),
            grad.as_ref(),
            1.0,
            par,
        )
    });
    // The same product sequentially, and as (dSᵀ·Φ)ᵀ (output [N, K], rows split).
    let t4s = best_ms(|| {
        matmul(
            d_alpha.as_mut(),
            Accum::Replace,
            phi.transpose(),
            grad.as_ref(),
            1.0,
            Par::Seq,
        )
    });
    let mut d_alpha_t = Mat::<f64>::zeros(N, K);
    let t4t = best_ms(|| {
        matmul(
            d_alpha_t.as_mut(),
            Accum::Replace,
            grad.transpose(),
            phi,
            1.0,
            par,
        )
    });
    let gf = |k: usize, t: f64| (2 * rows * N * k) as f64 * 1e-6 / t;
    eprintln!(
        "  GEMM Φα    [3V,K]·[K,N]     {t1:8.1}  ({:.1} GFLOP/s)",
        gf(K, t1)
    );
    eprintln!(
        "  GEMM Ψβ    [3V,E]·[E,N]     {t2:8.1}  ({:.1} GFLOP/s)",
        gf(e, t2)
    );
    eprintln!(
        "  GEMM dS·αᵀ [3V,N]·[N,K]     {t3:8.1}  ({:.1} GFLOP/s)",
        gf(K, t3)
    );
    eprintln!(
        "  GEMM Φᵀ·dS [K,3V]·[3V,N]    {t4:8.1}  ({:.1} GFLOP/s)",
        gf(K, t4)
    );
    eprintln!(
        "  GEMM Φᵀ·dS, Par::Seq        {t4s:8.1}  ({:.1} GFLOP/s)",
        gf(K, t4s)
    );
    eprintln!(
        "  GEMM (dSᵀ·Φ)ᵀ [N,3V]·[3V,K] {t4t:8.1}  ({:.1} GFLOP/s)",
        gf(K, t4t)
    );
    eprintln!(
        "  GEMM Ψᵀ·dX [E,3V]·[3V,N]    {t5:8.1}  ({:.1} GFLOP/s)",
        gf(e, t5)
    );
    // The same products through the tape's own `product` (row- or inner-split, each block
    // a sequential faer product on one rayon thread).
    use facefit_autodiff::ops::dense::product;
    let p1 = best_ms(|| product(out.as_mut(), Accum::Replace, phi, alpha));
    let p3 = best_ms(|| {
        product(
            d_phi.as_mut(),
            Accum::Replace,
            grad.as_ref(),
            alpha.transpose(),
        )
    });
    let p4 = best_ms(|| {
        product(
            d_alpha.as_mut(),
            Accum::Replace,
            phi.transpose(),
            grad.as_ref(),
        )
    });
    eprintln!(
        "  product Φα / dS·αᵀ / Φᵀ·dS    {p1:8.1} {p3:8.1} {p4:8.1}  (faer: {t1:.1} {t3:.1} {t4:.1})"
    );
    // All five through `product`, in f64 and in f32 (`products = "f32"`).
    let to32 =
        |m: MatRef<'_, f64>| Mat::<f32>::from_fn(m.nrows(), m.ncols(), |i, j| m[(i, j)] as f32);
    let f64_ms = five_products(phi, alpha, psi, beta, grad.as_ref());
    let f32_ms = five_products(
        to32(phi).as_ref(),
        to32(alpha).as_ref(),
        to32(psi).as_ref(),
        to32(beta).as_ref(),
        to32(grad.as_ref()).as_ref(),
    );
    eprintln!("  the five products via product: f64 {f64_ms:.1} ms, f32 {f32_ms:.1} ms");
    // What faer reaches on this machine on a large square product, the shape it is
    // fastest on: the rate a floor can honestly assume here.
    let n2 = 2048;
    let (a, b) = (
        Mat::<f64>::from_fn(n2, n2, |i, j| ((i + 2 * j) % 7) as f64),
        Mat::<f64>::from_fn(n2, n2, |i, j| ((3 * i + j) % 5) as f64),
    );
    let mut c = Mat::<f64>::zeros(n2, n2);
    let sq = best_ms(|| matmul(c.as_mut(), Accum::Replace, a.as_ref(), b.as_ref(), 1.0, par));
    let (a32, b32) = (to32(a.as_ref()), to32(b.as_ref()));
    let mut c32 = Mat::<f32>::zeros(n2, n2);
    let sq32 = best_ms(|| {
        matmul(
            c32.as_mut(),
            Accum::Replace,
            a32.as_ref(),
            b32.as_ref(),
            1.0,
            par,
        )
    });
    let gflop = 2.0 * (n2 * n2 * n2) as f64 / 1e9;
    eprintln!(
        "  faer square {n2}³: f64 {:.1} GFLOP/s, f32 {:.1} GFLOP/s: the step's 4.29 GFLOP take {:.0} / {:.0} ms at those rates",
        gflop / (sq / 1e3),
        gflop / (sq32 / 1e3),
        4.29 / (gflop / (sq / 1e3)) * 1e3,
        4.29 / (gflop / (sq32 / 1e3)) * 1e3,
    );
}

/// What streaming one `[3V, N]` array (65 MB for the reference problem) costs on this
/// machine, the unit every op outside the products pays in: fastest of six passes, each
/// on arrays that the previous passes did not touch (three sets rotated, 0.6 GB in all,
/// so that a pass does not find its arrays in the last-level cache). Reports reading one
/// array, `a = b − c` (two reads, one write over an array not in cache: what skinning with
/// its residual does) and `a += b`.
fn memory_breakdown(rows: usize) {
    const CHUNK: usize = 1 << 16;
    let len = rows * N;
    let fill = |k: usize| -> Vec<f64> {
        (0..len)
            .into_par_iter()
            .map(|i| (i % 1009) as f64 * 1e-3 + k as f64)
            .collect()
    };
    let mut sets: Vec<[Vec<f64>; 3]> = (0..3)
        .map(|s| [fill(3 * s), fill(3 * s + 1), fill(3 * s + 2)])
        .collect();
    let fastest = |sets: &mut Vec<[Vec<f64>; 3]>, f: &dyn Fn(&mut [Vec<f64>; 3])| {
        (0..6)
            .map(|r| {
                let set = &mut sets[r % 3];
                let t = Instant::now();
                f(set);
                t.elapsed().as_secs_f64() * 1e3
            })
            .fold(f64::INFINITY, f64::min)
    };
    // Eight partial sums per chunk, so that the sum is not one chain of dependent adds.
    let read = fastest(&mut sets, &|[a, _, _]| {
        let total: f64 = a
            .par_chunks(CHUNK)
            .map(|c| {
                let mut acc = [0.0; 8];
                for x in c.chunks_exact(8) {
                    for (s, x) in acc.iter_mut().zip(x) {
                        *s += x;
                    }
                }
                acc.iter().sum::<f64>()
            })
            .sum();
        divan::black_box(total);
    });
    let sub = fastest(&mut sets, &|[a, b, c]| {
        a.par_chunks_mut(CHUNK)
            .zip(b.par_chunks(CHUNK))
            .zip(c.par_chunks(CHUNK))
            .for_each(|((a, b), c)| {
                for ((a, b), c) in a.iter_mut().zip(b).zip(c) {
                    *a = b - c;
                }
            });
    });
    let add = fastest(&mut sets, &|[a, b, _]| {
        a.par_chunks_mut(CHUNK)
            .zip(b.par_chunks(CHUNK))
            .for_each(|(a, b)| a.iter_mut().zip(b).for_each(|(a, b)| *a += b));
    });
    let mb = (len * 8) as f64 / 1e6;
    eprintln!(
        "  memory, one [3V, N] array ({mb:.0} MB): read {read:.1} ms ({:.1} GB/s), a = b − c {sub:.1} ms, a += b {add:.1} ms",
        mb / read
    );
}
