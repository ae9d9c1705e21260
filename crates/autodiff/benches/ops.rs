//! The trainer's heaviest ops at the reference problem's size (V = 26,719 vertices,
//! N = 101 scans, K = 53 components, 4 joints), forward + backward, next to faer's raw
//! GEMMs in the same run. Throughput is reported in flops (read "Gitem/s" as GFLOP/s,
//! counting one multiply-add as 2 flops).
//!
//! Like `facefit`, the benchmark runs on [`facefit_autodiff::alloc::LargeBlockCache`], so
//! repeated arrays are not page-faulted in afresh every iteration.
//!
//! Run: `cargo bench -p facefit-autodiff --bench ops`

use divan::Bencher;
use divan::counter::ItemsCount;
use facefit_autodiff::gradcheck::random_tensor;
use facefit_autodiff::{Graph, SparseMatrix, Tape, Tensor};
use faer::linalg::matmul::matmul;
use faer::{Accum, Par};

#[global_allocator]
static ALLOC: facefit_autodiff::alloc::LargeBlockCache = facefit_autodiff::alloc::LargeBlockCache;

const V: usize = 26_719;
const N: usize = 101;
const K: usize = 53;
const J: usize = 4;

fn main() {
    divan::main();
}

/// Flops of one `[3V, K] × [K, N]` product.
const GEMM_FLOPS: usize = 2 * 3 * V * K * N;

/// faer's own product, `C = A·B`: the floor a tape matmul's forward can reach.
#[divan::bench(sample_count = 10, sample_size = 1)]
fn faer_matmul_forward(bencher: Bencher) {
    let (a, b) = (random_tensor(3 * V, K, 1), random_tensor(K, N, 2));
    let mut c = Tensor::zeros(3 * V, N);
    bencher
        .counter(ItemsCount::new(GEMM_FLOPS))
        .bench_local(|| {
            matmul(
                c.as_mat_mut(),
                Accum::Replace,
                a.as_mat(),
                b.as_mat(),
                1.0,
                Par::rayon(0),
            );
        });
}

/// faer's three products of a forward + backward (`A·B`, `dC·Bᵀ`, `Aᵀ·dC`): the floor of
/// the tape's `matmul` with both inputs as params.
#[divan::bench(sample_count = 10, sample_size = 1)]
fn faer_matmul_three_gemms(bencher: Bencher) {
    let (a, b, dc) = (
        random_tensor(3 * V, K, 1),
        random_tensor(K, N, 2),
        random_tensor(3 * V, N, 3),
    );
    let (mut c, mut da, mut db) = (
        Tensor::zeros(3 * V, N),
        Tensor::zeros(3 * V, K),
        Tensor::zeros(K, N),
    );
    bencher
        .counter(ItemsCount::new(3 * GEMM_FLOPS))
        .bench_local(|| {
            let par = Par::rayon(0);
            matmul(
                c.as_mat_mut(),
                Accum::Replace,
                a.as_mat(),
                b.as_mat(),
                1.0,
                par,
            );
            matmul(
                da.as_mat_mut(),
                Accum::Replace,
                dc.as_mat(),
                b.as_mat().transpose(),
                1.0,
                par,
            );
            matmul(
                db.as_mat_mut(),
                Accum::Replace,
                a.as_mat().transpose(),
                dc.as_mat(),
                1.0,
                par,
            );
        });
}

/// The tape's `matmul`, both inputs params: record, then a VJP sweep with a given seed.
#[divan::bench(sample_count = 10, sample_size = 1)]
fn tape_matmul_forward_backward(bencher: Bencher) {
    let (a, b, dc) = (
        random_tensor(3 * V, K, 1),
        random_tensor(K, N, 2),
        random_tensor(3 * V, N, 3),
    );
    bencher
        .counter(ItemsCount::new(3 * GEMM_FLOPS))
        .bench_local(|| {
            let mut tape = Tape::new();
            let (pa, pb) = (tape.param(a.clone()), tape.param(b.clone()));
            let c = tape.matmul(&pa, &pb);
            divan::black_box(tape.backward_with(c, dc.clone()));
        });
}

/// Skin weights as in the face model: each vertex bound to the root and one child.
fn weights() -> SparseMatrix {
    let mut t = Vec::with_capacity(2 * V);
    for v in 0..V {
        t.push((v, 0, 0.7));
        t.push((v, 1 + v % (J - 1), 0.3));
    }
    SparseMatrix::from_triplets(V, J, &t).expect("entries are in range")
}

/// Flops of skinning (per vertex and column: blend 2×12 multiply-adds, apply 9 + 3), for
/// the forward pass only; backward does about twice as much.
const SKIN_FLOPS: usize = V * N * (2 * 2 * 12 + 2 * 9 + 3);

#[divan::bench(sample_count = 10, sample_size = 1)]
fn tape_skin_forward(bencher: Bencher) {
    let (w, tr, rest) = (
        weights(),
        random_tensor(12 * J, N, 1),
        random_tensor(3 * V, N, 2),
    );
    bencher
        .counter(ItemsCount::new(SKIN_FLOPS))
        .bench_local(|| {
            let mut tape = Tape::new();
            let (t, x) = (tape.param(tr.clone()), tape.param(rest.clone()));
            divan::black_box(tape.skin(&t, &x, &w));
        });
}

#[divan::bench(sample_count = 10, sample_size = 1)]
fn tape_skin_forward_backward(bencher: Bencher) {
    skin_forward_backward(bencher.counter(ItemsCount::new(3 * SKIN_FLOPS)), weights());
}

/// Skinning by `w` forward and backward on the tape, at the reference size.
fn skin_forward_backward(bencher: Bencher, w: SparseMatrix) {
    let (tr, rest, dy) = (
        random_tensor(12 * J, N, 1),
        random_tensor(3 * V, N, 2),
        random_tensor(3 * V, N, 3),
    );
    bencher.bench_local(|| {
        let mut tape = Tape::new();
        let (t, x) = (tape.param(tr.clone()), tape.param(rest.clone()));
        let y = tape.skin(&t, &x, &w);
        divan::black_box(tape.backward_with(y, dy.clone()));
    });
}

/// Skin weights with every vertex moved rigidly: runs of 70 vertices on the joints in
/// turn (most of a face rig's vertices are in such runs).
fn rigid_weights() -> SparseMatrix {
    let t: Vec<(usize, usize, f64)> = (0..V).map(|v| (v, (v / 70) % J, 1.0)).collect();
    SparseMatrix::from_triplets(V, J, &t).expect("entries are in range")
}

/// Skinning rigid runs forward and backward, counted in bytes moved: the rest points
/// and the output gradient read, the posed points and the rest points' gradient
/// written (`4 · 3V · N` values): against the machine's memory rate, not its flops.
#[divan::bench(sample_count = 10, sample_size = 1)]
fn tape_skin_rigid_forward_backward(bencher: Bencher) {
    let bytes = divan::counter::BytesCount::new(4 * 3 * V * N * 8);
    skin_forward_backward(bencher.counter(bytes), rigid_weights());
}

/// A Laplacian-like stencil over `V` points: each row the point and 6 neighbours.
fn stencil() -> SparseMatrix {
    let mut t = Vec::with_capacity(7 * V);
    for v in 0..V {
        t.push((v, v, 6.0));
        for d in [1, 2, 163, V - 1, V - 2, V - 163] {
            t.push((v, (v + d) % V, -1.0));
        }
    }
    SparseMatrix::from_triplets(V, V, &t).expect("entries are in range")
}

/// The smoothness term's product `(L ⊗ I₃)·Φ` on `Φ: [3V, K]`, forward only.
#[divan::bench(sample_count = 10, sample_size = 1)]
fn tape_sparse_vec3_forward(bencher: Bencher) {
    let (l, phi) = (stencil(), random_tensor(3 * V, K, 4));
    bencher.bench_local(|| {
        let mut tape = Tape::new();
        let p = tape.param(phi.clone());
        divan::black_box(tape.sparse_matmul_vec3(&l, &p));
    });
}

/// The same, forward + backward (`(Lᵀ ⊗ I₃)·∂Y`).
#[divan::bench(sample_count = 10, sample_size = 1)]
fn tape_sparse_vec3_forward_backward(bencher: Bencher) {
    let (l, phi, dy) = (
        stencil(),
        random_tensor(3 * V, K, 4),
        random_tensor(3 * V, K, 5),
    );
    bencher.bench_local(|| {
        let mut tape = Tape::new();
        let p = tape.param(phi.clone());
        let y = tape.sparse_matmul_vec3(&l, &p);
        divan::black_box(tape.backward_with(y, dy.clone()));
    });
}

/// The smoothness energy `Σ‖(L ⊗ I₃)·φ_k‖²` on `Φ: [3V, K]`, forward + backward.
#[divan::bench(sample_count = 10, sample_size = 1)]
fn tape_sparse_energy_forward_backward(bencher: Bencher) {
    let (l, phi) = (stencil(), random_tensor(3 * V, K, 4));
    bencher.bench_local(|| {
        let mut tape = Tape::new();
        let p = tape.param(phi.clone());
        let e = tape.sparse_sum_squares_vec3(&l, &p, None);
        divan::black_box(tape.backward(e));
    });
}

/// The smoothness energy, forward only.
#[divan::bench(sample_count = 10, sample_size = 1)]
fn tape_sparse_energy_forward(bencher: Bencher) {
    let (l, phi) = (stencil(), random_tensor(3 * V, K, 4));
    bencher.bench_local(|| {
        let mut tape = Tape::new();
        let p = tape.param(phi.clone());
        divan::black_box(tape.sparse_sum_squares_vec3(&l, &p, None));
    });
}
