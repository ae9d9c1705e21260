//! Posing the full ICT model (K = 100, E = 53): one mesh, and a batch of 101 meshes, in f32
//! and f64, against faer's raw GEMM of the batch's blend-shape product (the floor).
//! Threads: run with `RAYON_NUM_THREADS=1` and `=2`.
//!
//! `cargo bench -p facefit-model --bench pose`

use facefit_model::forward::Theta;
use facefit_model::{Evaluator, FaceModel, Real};
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par};
use std::sync::OnceLock;

fn main() {
    divan::main();
}

const N: usize = 101;

fn model() -> &'static FaceModel {
    static M: OnceLock<FaceModel> = OnceLock::new();
    M.get_or_init(|| {
        facefit_model::ict::import(&facefit_testdata::ict_dir(), 100)
            .unwrap()
            .0
    })
}

fn thetas<T: Real>(m: &FaceModel) -> Vec<Theta<T>> {
    (0..N)
        .map(|n| {
            let mut t = Theta::zeros(m.n_identity(), m.n_expressions());
            for (k, a) in t.identity.iter_mut().enumerate() {
                *a = T::of(((n * 31 + k * 7) % 13) as f64 / 6.0 - 1.0);
            }
            t.expression[n % 53] = T::of(0.5);
            t.pose[0] = [T::of(0.1), T::of(-0.05), T::of(0.02)];
            t
        })
        .collect()
}

fn par() -> Par {
    Par::rayon(0)
}

/// Blend-shape flops of the batch: 2·3V·(K+E)·N.
fn flops(m: &FaceModel) -> u64 {
    (2 * 3 * m.n_vertices() * (m.n_identity() + m.n_expressions()) * N) as u64
}

#[divan::bench(types = [f32, f64], sample_count = 10)]
fn pose_one<T: Real>(bencher: divan::Bencher) {
    let m = model();
    let ev = Evaluator::<T>::new(m);
    let t = &thetas::<T>(m)[0];
    bencher.bench(|| ev.pose(divan::black_box(t)));
}

#[divan::bench(types = [f32, f64], sample_count = 10)]
fn pose_batch<T: Real>(bencher: divan::Bencher) {
    let m = model();
    let ev = Evaluator::<T>::new(m);
    let ts = thetas::<T>(m);
    bencher
        .counter(divan::counter::ItemsCount::new(flops(m)))
        .bench(|| ev.pose_batch(divan::black_box(&ts), par()));
}

#[divan::bench(types = [f32, f64], sample_count = 10)]
fn raw_gemm_floor<T: Real>(bencher: divan::Bencher) {
    let m = model();
    let ev = Evaluator::<T>::new(m);
    let coeffs = Mat::<T>::from_fn(ev.basis.ncols(), N, |r, c| {
        T::of(((r + c) % 7) as f64 * 0.1)
    });
    let mut out = Mat::<T>::zeros(ev.basis.nrows(), N);
    bencher
        .counter(divan::counter::ItemsCount::new(flops(m)))
        .bench_local(|| {
            matmul(
                out.as_mut(),
                Accum::Replace,
                ev.basis.as_ref(),
                coeffs.as_ref(),
                T::of(1.0),
                par(),
            )
        });
}
