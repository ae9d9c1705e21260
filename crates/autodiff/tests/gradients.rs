//! Finite-difference checks of every op's backward rule on random inputs of random
//! sizes (f64, central differences, relative tolerance 1e-6; see `gradcheck`).

use facefit_autodiff::gradcheck::{check_gradients, random_tensor};
use facefit_autodiff::{Graph, SparseMatrix, Tape, Tensor, Var};
use proptest::prelude::*;

fn config() -> ProptestConfig {
    ProptestConfig {
        cases: 12,
        ..ProptestConfig::default()
    }
}

/// Runs the checker and turns a mismatch into a proptest failure with its message.
fn check<F>(f: F, inputs: &[Tensor]) -> Result<(), TestCaseError>
where
    F: Fn(&mut Tape, &[Var]) -> Var,
{
    check_gradients(f, inputs).map_err(|e| TestCaseError::fail(e.to_string()))
}

fn rand(rows: usize, cols: usize, seed: u64) -> Tensor {
    random_tensor(rows, cols, seed)
}

/// A tensor with entries in `[lo, hi)`.
fn rand_in(rows: usize, cols: usize, seed: u64, lo: f64, hi: f64) -> Tensor {
    let t = random_tensor(rows, cols, seed);
    Tensor::from_vec(
        rows,
        cols,
        t.as_slice()
            .iter()
            .map(|x| lo + (x + 1.0) / 2.0 * (hi - lo))
            .collect(),
    )
}

/// A random sparse `[r, c]` matrix with about 40% of entries set.
fn rand_sparse(r: usize, c: usize, seed: u64) -> SparseMatrix {
    let mask = random_tensor(r, c, seed ^ 0xabc);
    let vals = random_tensor(r, c, seed);
    let mut t = Vec::new();
    for i in 0..r {
        for j in 0..c {
            if mask.get(i, j) < -0.2 {
                t.push((i, j, vals.get(i, j)));
            }
        }
    }
    SparseMatrix::from_triplets(r, c, &t).expect("entries are in range")
}

/// Sparse skinning weights `[V, J]`: up to 3 joints per vertex, rows summing to 1.
fn rand_weights(n_verts: usize, n_joints: usize, seed: u64) -> SparseMatrix {
    let w = rand_in(n_verts, 3, seed, 0.1, 1.0);
    let pick = rand_in(n_verts, 3, seed ^ 7, 0.0, n_joints as f64 - 1e-9);
    let mut t = Vec::new();
    for v in 0..n_verts {
        let total: f64 = (0..3).map(|k| w.get(v, k)).sum();
        for k in 0..3 {
            t.push((v, pick.get(v, k) as usize, w.get(v, k) / total));
        }
    }
    SparseMatrix::from_triplets(n_verts, n_joints, &t).expect("entries are in range")
}

/// Rig-like skinning weights `[V, J]`: runs of vertices moved rigidly by one joint
/// (weight 1, the fast path of skinning) between blended vertices.
fn rand_rig_weights(n_verts: usize, n_joints: usize, seed: u64) -> SparseMatrix {
    let blended = rand_weights(n_verts, n_joints, seed);
    let kind = rand_in(n_verts, 2, seed ^ 11, 0.0, 1.0);
    let mut t = Vec::new();
    let mut joint = 0;
    for v in 0..n_verts {
        if kind.get(v, 0) < 0.6 {
            if kind.get(v, 1) < 0.3 {
                joint = (joint + 1) % n_joints;
            }
            t.push((v, joint, 1.0));
        } else {
            let (cols, w) = blended.row(v);
            t.extend(cols.iter().zip(w).map(|(&j, &w)| (v, j, w)));
        }
    }
    SparseMatrix::from_triplets(n_verts, n_joints, &t).expect("entries are in range")
}

/// A random joint tree in topological order: joint 0 is the root.
fn rand_parents(n_joints: usize, seed: u64) -> Vec<Option<usize>> {
    let r = rand_in(n_joints, 1, seed, 0.0, 1.0);
    (0..n_joints)
        .map(|j| {
            if j == 0 {
                None
            } else {
                Some((r.get(j, 0) * j as f64) as usize)
            }
        })
        .collect()
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn matmul_both_params(m in 1usize..6, k in 1usize..5, n in 1usize..5, s in any::<u64>()) {
        check(|t, x| t.matmul(&x[0], &x[1]), &[rand(m, k, s), rand(k, n, s ^ 1)])?;
    }

    #[test]
    fn matmul_constant_left(m in 1usize..6, k in 1usize..5, n in 1usize..5, s in any::<u64>()) {
        let a = rand(m, k, s);
        check(move |t, x| { let a = t.constant(a.clone()); t.matmul(&a, &x[0]) }, &[rand(k, n, s ^ 1)])?;
    }

    #[test]
    fn matmul_add(m in 1usize..6, k in 1usize..5, n in 1usize..5, s in any::<u64>()) {
        let (a, b) = (rand(m, k, s), rand(k, n, s ^ 1));
        check(|t, x| t.matmul_add(&x[0], &x[1], &x[2]), &[a.clone(), b.clone(), rand(m, n, s ^ 2)])?;
        // A column added to every column.
        check(|t, x| t.matmul_add(&x[0], &x[1], &x[2]), &[a, b, rand(m, 1, s ^ 3)])?;
    }

    #[test]
    fn matmul_add_rows(m in 2usize..9, k in 1usize..5, n in 1usize..5, cut in 0usize..8, s in any::<u64>()) {
        // Two row ranges with a gap between them: [0, c) and [c + 1, m).
        let c = cut % (m - 1);
        let rows: Vec<std::ops::Range<usize>> =
            [0..c, c + 1..m].into_iter().filter(|r| !r.is_empty()).collect();
        let (a, b) = (rand(m, k, s), rand(k, n, s ^ 1));
        check(|t, x| t.matmul_add_rows(&x[0], &x[1], &x[2], &rows), &[a.clone(), b.clone(), rand(m, n, s ^ 2)])?;
        check(|t, x| t.matmul_add_rows(&x[0], &x[1], &x[2], &rows), &[a, b, rand(m, 1, s ^ 3)])?;
    }

    #[test]
    fn transpose(r in 1usize..6, c in 1usize..6, s in any::<u64>()) {
        check(|t, x| t.transpose(&x[0]), &[rand(r, c, s)])?;
    }

    #[test]
    fn sparse_matmul(r in 1usize..7, c in 1usize..7, m in 1usize..4, s in any::<u64>()) {
        let sp = rand_sparse(r, c, s);
        check(|t, x| t.sparse_matmul(&sp, &x[0]), &[rand(c, m, s ^ 2)])?;
    }

    #[test]
    fn sparse_matmul_vec3(r in 1usize..6, c in 1usize..6, m in 1usize..4, s in any::<u64>()) {
        let sp = rand_sparse(r, c, s);
        check(|t, x| t.sparse_matmul_vec3(&sp, &x[0]), &[rand(3 * c, m, s ^ 2)])?;
    }

    #[test]
    fn sparse_sum_squares_vec3(r in 1usize..6, c in 1usize..6, m in 1usize..11, s in any::<u64>()) {
        // Up to 10 columns: whole groups of four and a partial last group.
        let sp = rand_sparse(r, c, s);
        check(|t, x| t.sparse_sum_squares_vec3(&sp, &x[0], None), &[rand(3 * c, m, s ^ 2)])?;
        let offset = rand(3 * r, 1, s ^ 3);
        check(|t, x| t.sparse_sum_squares_vec3(&sp, &x[0], Some(offset.as_slice())), &[rand(3 * c, m, s ^ 2)])?;
        // With the L2 term, as the first gradient of x and added to an earlier one.
        check(|t, x| t.sparse_sum_squares_vec3_and_l2(&sp, &x[0]), &[rand(3 * c, m, s ^ 4)])?;
        check(|t, x| {
            let e = t.sparse_sum_squares_vec3_and_l2(&sp, &x[0]);
            let q = t.sum(&x[0]);
            let e = t.rows(&e, 1, 1);
            t.add(&e, &q)
        }, &[rand(3 * c, m, s ^ 5)])?;
        // Weighted, with the gradient from the forward pass; scaled after, and added to
        // an earlier gradient.
        let w = [0.7, 1.3];
        check(|t, x| t.sparse_energy_and_l2_loss(&sp, &x[0], w).0, &[rand(3 * c, m, s ^ 6)])?;
        check(|t, x| {
            let e = t.sparse_energy_and_l2_loss(&sp, &x[0], w).0;
            let e = t.scale(&e, -0.6);
            let q = t.sum(&x[0]);
            t.add(&e, &q)
        }, &[rand(3 * c, m, s ^ 7)])?;
    }

    #[test]
    fn add_sub_mul(r in 1usize..6, c in 1usize..5, s in any::<u64>()) {
        let inputs = [rand(r, c, s), rand(r, c, s ^ 3)];
        check(|t, x| t.add(&x[0], &x[1]), &inputs)?;
        check(|t, x| t.sub(&x[0], &x[1]), &inputs)?;
        check(|t, x| t.mul(&x[0], &x[1]), &inputs)?;
        // The same node on both sides: contributions must accumulate.
        check(|t, x| t.mul(&x[0], &x[0]), &inputs[..1])?;
        check(|t, x| t.sub(&x[0], &x[0]), &inputs[..1])?;
    }

    #[test]
    fn scale_and_scale_by(r in 1usize..6, c in 1usize..5, s in any::<u64>()) {
        check(|t, x| t.scale(&x[0], -1.7), &[rand(r, c, s)])?;
        check(|t, x| t.scale_by(&x[0], &x[1]), &[rand(r, c, s), rand(1, 1, s ^ 5)])?;
        check(|t, x| t.scale_by(&x[0], &x[1]), &[rand(1, 1, s), rand(1, 1, s ^ 5)])?;
    }

    #[test]
    fn add_col(r in 1usize..6, c in 1usize..5, s in any::<u64>()) {
        check(|t, x| t.add_col(&x[0], &x[1]), &[rand(r, c, s), rand(r, 1, s ^ 5)])?;
    }

    #[test]
    fn square_sqrt_map(r in 1usize..6, c in 1usize..5, s in any::<u64>()) {
        check(|t, x| t.square(&x[0]), &[rand(r, c, s)])?;
        check(|t, x| t.sqrt_eps(&x[0], 1e-3), &[rand_in(r, c, s, 0.05, 2.0)])?;
        check(|t, x| t.map(&x[0], f64::sin, f64::cos), &[rand(r, c, s)])?;
    }

    #[test]
    fn barrier4(r in 1usize..6, c in 1usize..5, s in any::<u64>()) {
        // Central differences of (lo − x)⁴ err by about h²/(lo − x)² relative, so points
        // within 0.05 of a bound (where that exceeds the tolerance) move 0.1 away from it.
        let (lo, hi) = (-0.3, 0.4);
        let x = rand(r, c, s);
        let x = Tensor::from_vec(
            r,
            c,
            x.as_slice()
                .iter()
                .map(|&v| {
                    if (v - lo).abs() < 0.05 {
                        lo - 0.1
                    } else if (v - hi).abs() < 0.05 {
                        hi + 0.1
                    } else {
                        v
                    }
                })
                .collect(),
        );
        check(|t, x| t.barrier4(&x[0], lo, hi), &[x])?;
    }

    #[test]
    fn reductions(r in 1usize..6, c in 1usize..5, s in any::<u64>()) {
        let w: Vec<f64> = rand_in(r, 1, s ^ 9, 0.1, 2.0).into_vec();
        check(|t, x| t.sum(&x[0]), &[rand(r, c, s)])?;
        check(|t, x| t.sum_squares(&x[0]), &[rand(r, c, s)])?;
        check(|t, x| t.weighted_sum_squares(&x[0], &w), &[rand(r, c, s)])?;
        check(|t, x| t.inner(&x[0], &x[1]), &[rand(r, c, s), rand(r, c, s ^ 1)])?;
        check(|t, x| t.row_sums(&x[0]), &[rand(r, c, s)])?;
        check(|t, x| t.col_sums(&x[0]), &[rand(r, c, s)])?;
    }

    #[test]
    fn reshape_rows_cols(r in 1usize..6, c in 1usize..5, s in any::<u64>(), a in 0usize..6, b in 0usize..5) {
        let (start_r, start_c) = (a % r, b % c);
        check(|t, x| t.reshape(&x[0], c, r), &[rand(r, c, s)])?;
        check(|t, x| t.rows(&x[0], start_r, r - start_r), &[rand(r, c, s)])?;
        check(|t, x| t.cols(&x[0], start_c, c - start_c), &[rand(r, c, s)])?;
    }

    #[test]
    fn concat(r in 1usize..5, c in 1usize..4, s in any::<u64>()) {
        check(|t, x| t.concat_rows(&[&x[0], &x[1], &x[0]]), &[rand(r, c, s), rand(r + 1, c, s ^ 1)])?;
        check(|t, x| t.concat_cols(&[&x[0], &x[1], &x[0]]), &[rand(r, c, s), rand(r, c + 1, s ^ 1)])?;
    }

    #[test]
    fn gather_scatter(n in 1usize..6, c in 1usize..4, idx in prop::collection::vec(0u32..6, 1..8), s in any::<u64>()) {
        let idx: Vec<u32> = idx.into_iter().map(|i| i % n as u32).collect();
        let l = idx.len();
        check(|t, x| t.gather_rows(&x[0], &idx), &[rand(n, c, s)])?;
        check(|t, x| t.scatter_add_rows(&x[0], &idx, n), &[rand(l, c, s)])?;
        check(|t, x| t.gather_vec3(&x[0], &idx), &[rand(3 * n, c, s)])?;
        check(|t, x| t.scatter_add_vec3(&x[0], &idx, n), &[rand(3 * l, c, s)])?;
    }

    #[test]
    fn point_geometry(m in 1usize..5, n in 1usize..4, s in any::<u64>()) {
        let (a, b) = (rand(3 * m, n, s), rand(3 * m, n, s ^ 1));
        check(|t, x| t.cross3(&x[0], &x[1]), &[a.clone(), b.clone()])?;
        check(|t, x| t.dot3(&x[0], &x[1]), &[a.clone(), b.clone()])?;
        check(|t, x| t.norm_sq3(&x[0]), std::slice::from_ref(&a))?;
        check(|t, x| t.normalize3(&x[0], 1e-9), std::slice::from_ref(&a))?;
        check(|t, x| t.scale_points(&x[0], &x[1]), &[a.clone(), rand(m, n, s ^ 2)])?;
        check(|t, x| t.add_translation(&x[0], &x[1]), &[a, rand(3, n, s ^ 3)])?;
    }

    #[test]
    fn euler_to_rotation(j in 1usize..4, n in 1usize..3, s in any::<u64>()) {
        check(|t, x| t.euler_to_rotation(&x[0]), &[rand_in(3 * j, n, s, -3.0, 3.0)])?;
    }

    #[test]
    fn rigid_chain(j in 1usize..5, n in 1usize..3, s in any::<u64>()) {
        let parents = rand_parents(j, s);
        // Any 3×3 matrices, not only rotations: the op is linear-algebraic in them.
        check(|t, x| t.rigid_chain(&x[0], &x[1], &parents), &[rand(9 * j, n, s), rand(3 * j, n, s ^ 1)])?;
    }

    #[test]
    fn skin(v in 1usize..6, j in 1usize..4, n in 1usize..3, s in any::<u64>()) {
        let w = rand_weights(v, j, s);
        check(|t, x| t.skin(&x[0], &x[1], &w), &[rand(12 * j, n, s), rand(3 * v, n, s ^ 1)])?;
    }

    #[test]
    fn skin_rigid_runs_and_translation(v in 1usize..12, j in 1usize..4, n in 1usize..3, s in any::<u64>()) {
        let w = rand_rig_weights(v, j, s);
        let inputs = [rand(12 * j, n, s), rand(3 * v, n, s ^ 1), rand(3, n, s ^ 2)];
        check(|t, x| t.skin(&x[0], &x[1], &w), &inputs[..2])?;
        check(|t, x| t.skin_translate(&x[0], &x[1], &w, &x[2]), &inputs)?;
    }

    #[test]
    fn skin_adds_to_a_rest_gradient_already_there(v in 1usize..12, j in 1usize..4, n in 1usize..3, s in any::<u64>()) {
        // `Σx²` is recorded after skinning, so backward reaches it first: skinning then
        // adds into an existing gradient of the rest points instead of creating it.
        let w = rand_rig_weights(v, j, s);
        let inputs = [rand(12 * j, n, s), rand(3 * v, n, s ^ 1), rand(3, n, s ^ 2)];
        check(
            |t, x| {
                let y = t.skin_translate(&x[0], &x[1], &w, &x[2]);
                let a = t.sum_squares(&y);
                let b = t.sum_squares(&x[1]);
                t.add(&a, &b)
            },
            &inputs,
        )?;
    }

    #[test]
    fn euler_chain_skin_end_to_end(v in 1usize..6, n in 1usize..3, s in any::<u64>()) {
        // The skeleton of the face model: a root (neck) with three children.
        let parents = [None, Some(0), Some(0), Some(0)];
        let w = rand_weights(v, 4, s);
        check(
            |t, x| {
                let r = t.euler_to_rotation(&x[0]);
                let g = t.rigid_chain(&r, &x[1], &parents);
                let y = t.skin(&g, &x[2], &w);
                let y = t.add_translation(&y, &x[3]);
                t.sum_squares(&y)
            },
            &[rand_in(12, n, s, -1.5, 1.5), rand(12, n, s ^ 1), rand(3 * v, n, s ^ 2), rand(3, n, s ^ 3)],
        )?;
    }
}

#[test]
fn checker_rejects_a_wrong_derivative() {
    // d/dx sin x = cos x, not −cos x: the checker must notice.
    let err = check_gradients(
        |t, x| t.map(&x[0], f64::sin, |a| -a.cos()),
        &[rand(3, 2, 1)],
    );
    assert!(err.is_err(), "a wrong backward rule passed the check");
}

#[test]
fn checker_rejects_a_slightly_wrong_derivative() {
    // A 1e-4 relative error is far above the 1e-6 tolerance.
    let err = check_gradients(
        |t, x| t.map(&x[0], |a| a * a * a, |a| 3.0 * a * a * (1.0 + 1e-4)),
        &[rand(4, 1, 2)],
    );
    assert!(err.is_err(), "a 1e-4 relative error passed the check");
}

#[test]
fn checker_rejects_a_missing_gradient() {
    // A custom op that forgets to propagate anything.
    let err = check_gradients(
        |t, x| {
            let v = t.value(&x[0]).clone();
            t.record(v, &[&x[0]], |_| Box::new(|_| {}))
        },
        &[rand(2, 2, 3)],
    );
    assert!(
        err.is_err(),
        "an op without a backward rule passed the check"
    );
}
