//! Directional-derivative checks at sizes large enough (> 65,536 elements) to run every
//! op's parallel code path, which the small inputs of `gradients.rs` never reach.

use facefit_autodiff::gradcheck::{GradCheck, check_directional_derivative, random_tensor};
use facefit_autodiff::{Graph, SparseMatrix};

const POINTS: usize = 30_000;
const COLS: usize = 3;

/// A ring stencil: each point averages itself and its two neighbours (a Laplacian-like
/// sparse matrix of the size of a face mesh).
fn ring(n: usize) -> SparseMatrix {
    let mut t = Vec::new();
    for i in 0..n {
        t.push((i, i, 0.5));
        t.push((i, (i + 1) % n, 0.25));
        t.push((i, (i + n - 1) % n, 0.25));
    }
    SparseMatrix::from_triplets(n, n, &t).unwrap()
}

#[test]
fn large_point_pipeline_directional_derivative() {
    let s = ring(POINTS);
    let weights = {
        let mut t = Vec::new();
        for v in 0..POINTS {
            t.push((v, 0, 0.6));
            t.push((v, 1 + v % 3, 0.4));
        }
        SparseMatrix::from_triplets(POINTS, 4, &t).unwrap()
    };
    let parents = [None, Some(0), Some(0), Some(0)];
    let idx: Vec<u32> = (0..POINTS as u32).rev().step_by(2).collect();
    let row_w: Vec<f64> = (0..POINTS).map(|i| 1.0 + (i % 7) as f64).collect();
    let inputs = [
        random_tensor(3 * POINTS, COLS, 1),
        random_tensor(12, COLS, 2),
        random_tensor(12, COLS, 3),
        random_tensor(3, COLS, 4),
    ];
    let cfg = GradCheck {
        step: 1e-6,
        rtol: 1e-6,
        seed: 9,
    };
    let result = check_directional_derivative(
        |t, x| {
            let rot = t.euler_to_rotation(&x[1]);
            let tr = t.rigid_chain(&rot, &x[2], &parents);
            let posed = t.skin(&tr, &x[0], &weights);
            let posed = t.add_translation(&posed, &x[3]);
            let smooth = t.sparse_matmul_vec3(&s, &posed);
            let e = t.sub(&smooth, &x[0]);
            let n = t.cross3(&e, &posed);
            let n = t.normalize3(&n, 1e-6);
            let d = t.dot3(&n, &x[0]);
            let q = t.norm_sq3(&e);
            let qd = t.mul(&q, &d);
            let sc = t.scale_points(&posed, &qd);
            let g = t.gather_vec3(&sc, &idx);
            let back = t.scatter_add_vec3(&g, &idx, POINTS);
            let b = t.barrier4(&back, -0.5, 0.5);
            let r = t.sqrt_eps(&q, 1e-3);
            let l1 = t.sum(&b);
            let l2 = t.weighted_sum_squares(&r, &row_w);
            let l3 = t.sum_squares(&e);
            let l = t.add(&l1, &l2);
            t.add(&l, &l3)
        },
        &inputs,
        cfg,
    );
    assert!(result.is_ok(), "{}", result.unwrap_err());
}

#[test]
fn large_matmul_directional_derivative() {
    let inputs = [random_tensor(20_000, 7, 1), random_tensor(7, 11, 2)];
    let cfg = GradCheck {
        step: 1e-6,
        rtol: 1e-6,
        seed: 3,
    };
    let result = check_directional_derivative(
        |t, x| {
            let p = t.matmul(&x[0], &x[1]);
            let sq = t.square(&p);
            let c = t.col_sums(&sq);
            t.sum(&c)
        },
        &inputs,
        cfg,
    );
    assert!(result.is_ok(), "{}", result.unwrap_err());
}

#[test]
fn directional_check_rejects_a_wrong_derivative() {
    let cfg = GradCheck::default();
    let result = check_directional_derivative(
        |t, x| t.map(&x[0], f64::exp, |a| a.exp() * (1.0 + 1e-4)),
        &[random_tensor(100_000, 1, 5)],
        cfg,
    );
    assert!(
        result.is_err(),
        "a 1e-4 relative error passed the directional check"
    );
}
