//! Forward values against independent references, the conventions, the no-gradient
//! path, and the tape's bookkeeping.

use approx::assert_relative_eq;
use facefit_autodiff::gradcheck::random_tensor;
use facefit_autodiff::{Graph, NoTape, SparseError, SparseMatrix, Tape, Tensor, Var};

fn mat3(r: &Tensor, joint: usize, col: usize) -> [[f64; 3]; 3] {
    let mut m = [[0.0; 3]; 3];
    for (i, row) in m.iter_mut().enumerate() {
        for (k, e) in row.iter_mut().enumerate() {
            *e = r.get(9 * joint + 3 * i + k, col);
        }
    }
    m
}

fn mul(a: [[f64; 3]; 3], b: [[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let mut c = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            c[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    c
}

fn det(m: [[f64; 3]; 3]) -> f64 {
    m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
}

#[test]
fn matmul_matches_the_naive_triple_loop() {
    let (a, b) = (random_tensor(7, 5, 1), random_tensor(5, 3, 2));
    let mut g = NoTape;
    let c = g.matmul(&a, &b);
    for i in 0..7 {
        for j in 0..3 {
            let want: f64 = (0..5).map(|k| a.get(i, k) * b.get(k, j)).sum();
            assert_relative_eq!(c.get(i, j), want, max_relative = 1e-14);
        }
    }
}

#[test]
fn sparse_products_match_dense_ones() {
    // S = [[1, 0, 2], [0, 0, 0], [0, 3, 0]] with a duplicate entry summed: (0, 2) = 1.5 + 0.5.
    let s =
        SparseMatrix::from_triplets(3, 3, &[(0, 0, 1.0), (0, 2, 1.5), (2, 1, 3.0), (0, 2, 0.5)])
            .unwrap();
    assert_eq!(s.nnz(), 3);
    let x = random_tensor(3, 2, 3);
    let mut g = NoTape;
    let y = g.sparse_matmul(&s, &x);
    for j in 0..2 {
        assert_relative_eq!(
            y.get(0, j),
            x.get(0, j) + 2.0 * x.get(2, j),
            max_relative = 1e-14
        );
        assert_eq!(y.get(1, j), 0.0);
        assert_relative_eq!(y.get(2, j), 3.0 * x.get(1, j), max_relative = 1e-14);
    }
    // The vec3 form applies the same stencil to each coordinate of each point.
    let p = random_tensor(9, 2, 4);
    let q = g.sparse_matmul_vec3(&s, &p);
    for j in 0..2 {
        for d in 0..3 {
            assert_relative_eq!(
                q.get(d, j),
                p.get(d, j) + 2.0 * p.get(6 + d, j),
                max_relative = 1e-14
            );
            assert_relative_eq!(q.get(6 + d, j), 3.0 * p.get(3 + d, j), max_relative = 1e-14);
        }
    }
}

#[test]
fn sparse_from_faer_keeps_the_entries() {
    use faer::sparse::{SparseRowMat, Triplet};
    let m = SparseRowMat::<usize, f64>::try_new_from_triplets(
        2,
        3,
        &[
            Triplet::new(0, 1, 2.0),
            Triplet::new(1, 0, -1.0),
            Triplet::new(1, 2, 4.0),
        ],
    )
    .unwrap();
    let s = SparseMatrix::from_faer(m.as_ref());
    assert_eq!((s.nrows(), s.ncols(), s.nnz()), (2, 3, 3));
    assert_eq!(s.row(1), (&[0, 2][..], &[-1.0, 4.0][..]));
}

#[test]
fn sparse_rejects_entries_outside_the_shape() {
    let err = SparseMatrix::from_triplets(2, 2, &[(0, 0, 1.0), (2, 1, 1.0)]).unwrap_err();
    assert!(
        matches!(
            err,
            SparseError::OutOfBounds {
                entry: 1,
                row: 2,
                ..
            }
        ),
        "{err}"
    );
    let err = SparseMatrix::from_triplets(2, 2, &[(0, 0, f64::NAN)]).unwrap_err();
    assert!(
        matches!(err, SparseError::NotFinite { entry: 0, .. }),
        "{err}"
    );
}

#[test]
fn rotations_are_orthonormal_with_unit_determinant() {
    let angles = random_tensor(3 * 5, 4, 7);
    let mut g = NoTape;
    let r = g.euler_to_rotation(&angles);
    for j in 0..5 {
        for c in 0..4 {
            let m = mat3(&r, j, c);
            let mut mt = m;
            for (i, row) in mt.iter_mut().enumerate() {
                for (k, e) in row.iter_mut().enumerate() {
                    *e = m[k][i];
                }
            }
            let id = mul(m, mt);
            for (i, row) in id.iter().enumerate() {
                for (k, e) in row.iter().enumerate() {
                    assert_relative_eq!(*e, if i == k { 1.0 } else { 0.0 }, epsilon = 1e-14);
                }
            }
            assert_relative_eq!(det(m), 1.0, epsilon = 1e-14);
        }
    }
}

#[test]
fn euler_convention_is_rx_ry_rz_on_column_vectors() {
    let (a, b, c): (f64, f64, f64) = (0.3, -0.7, 1.1);
    let rx = [
        [1.0, 0.0, 0.0],
        [0.0, a.cos(), -a.sin()],
        [0.0, a.sin(), a.cos()],
    ];
    let ry = [
        [b.cos(), 0.0, b.sin()],
        [0.0, 1.0, 0.0],
        [-b.sin(), 0.0, b.cos()],
    ];
    let rz = [
        [c.cos(), -c.sin(), 0.0],
        [c.sin(), c.cos(), 0.0],
        [0.0, 0.0, 1.0],
    ];
    let want = mul(mul(rx, ry), rz);
    let mut g = NoTape;
    let r = g.euler_to_rotation(&Tensor::from_vec(3, 1, vec![a, b, c]));
    let got = mat3(&r, 0, 0);
    for i in 0..3 {
        for k in 0..3 {
            assert_relative_eq!(got[i][k], want[i][k], epsilon = 1e-15);
        }
    }
    // A quarter turn about z takes x to y (right-handed, column vectors).
    let r = g.euler_to_rotation(&Tensor::from_vec(
        3,
        1,
        vec![0.0, 0.0, std::f64::consts::FRAC_PI_2],
    ));
    let m = mat3(&r, 0, 0);
    assert_relative_eq!(m[1][0], 1.0, epsilon = 1e-15);
    assert_relative_eq!(m[0][0], 0.0, epsilon = 1e-15);
}

/// Applies joint `j`'s `[R | t]` from a `[12J, N]` column to a point.
fn apply(tr: &Tensor, j: usize, col: usize, x: [f64; 3]) -> [f64; 3] {
    let e = |k: usize| tr.get(12 * j + k, col);
    [0, 1, 2].map(|r| e(3 * r) * x[0] + e(3 * r + 1) * x[1] + e(3 * r + 2) * x[2] + e(9 + r))
}

#[test]
fn rigid_chain_rotates_children_about_their_joints() {
    // Root at (0, 0, 1) rotated a quarter turn about z; child at (1, 0, 1), unrotated.
    let parents = [None, Some(0)];
    let mut angles = vec![0.0; 6];
    angles[2] = std::f64::consts::FRAC_PI_2;
    let joints = Tensor::from_vec(6, 1, vec![0.0, 0.0, 1.0, 1.0, 0.0, 1.0]);
    let mut g = NoTape;
    let r = g.euler_to_rotation(&Tensor::from_vec(6, 1, angles));
    let tr = g.rigid_chain(&r, &joints, &parents);
    // Each joint's rest position maps to its posed position: the root stays put (it
    // rotates about itself), the child swings about the root from +x to +y.
    let root = apply(&tr, 0, 0, [0.0, 0.0, 1.0]);
    let child = apply(&tr, 1, 0, [1.0, 0.0, 1.0]);
    for (got, want) in root
        .iter()
        .zip([0.0, 0.0, 1.0])
        .chain(child.iter().zip([0.0, 1.0, 1.0]))
    {
        assert_relative_eq!(*got, want, epsilon = 1e-15);
    }
    // Zero angles give identity transforms whatever the joint positions.
    let r0 = g.euler_to_rotation(&Tensor::zeros(6, 1));
    let id = g.rigid_chain(&r0, &random_tensor(6, 1, 3), &parents);
    for j in 0..2 {
        let x = [0.3, -0.2, 0.9];
        let y = apply(&id, j, 0, x);
        for k in 0..3 {
            assert_relative_eq!(y[k], x[k], epsilon = 1e-15);
        }
    }
}

#[test]
fn skin_with_one_shared_transform_applies_it() {
    // Weights rows sum to 1, so blending copies of one transform gives that transform.
    let w = SparseMatrix::from_triplets(
        3,
        2,
        &[(0, 0, 0.25), (0, 1, 0.75), (1, 1, 1.0), (2, 0, 1.0)],
    )
    .unwrap();
    let one = random_tensor(12, 1, 5);
    let mut both = one.as_slice().to_vec();
    both.extend_from_slice(one.as_slice());
    let transforms = Tensor::from_vec(24, 1, both);
    let rest = random_tensor(9, 1, 6);
    let mut g = NoTape;
    let posed = g.skin(&transforms, &rest, &w);
    for v in 0..3 {
        let x = [0, 1, 2].map(|k| rest.get(3 * v + k, 0));
        let want = apply(&transforms, 0, 0, x);
        for (k, want) in want.iter().enumerate() {
            assert_relative_eq!(posed.get(3 * v + k, 0), *want, max_relative = 1e-13);
        }
    }
}

#[test]
fn gather_and_scatter_are_adjoint() {
    // ⟨gather(x), y⟩ = ⟨x, scatter(y)⟩ for any x, y: scatter-add is gather's transpose.
    let idx = [2, 0, 2, 1];
    let (x, y) = (random_tensor(9, 2, 1), random_tensor(12, 2, 2));
    let mut g = NoTape;
    let gx = g.gather_vec3(&x, &idx);
    let sy = g.scatter_add_vec3(&y, &idx, 3);
    let lhs = g.inner(&gx, &y).item();
    let rhs = g.inner(&x, &sy).item();
    assert_relative_eq!(lhs, rhs, max_relative = 1e-14);
    assert_eq!(gx.get(0, 1), x.get(6, 1));
}

#[test]
fn normalize_gives_unit_vectors() {
    let mut g = NoTape;
    let n = g.normalize3(&random_tensor(12, 3, 8), 0.0);
    let sq = g.norm_sq3(&n);
    for &s in sq.as_slice() {
        assert_relative_eq!(s, 1.0, epsilon = 1e-14);
    }
}

/// A small composed model, written once for any graph.
fn model<G: Graph>(g: &mut G, inputs: &[Tensor], weights: &SparseMatrix) -> G::Var {
    let parents = [None, Some(0), Some(0), Some(0)];
    let angles = g.param(inputs[0].clone());
    let joints = g.param(inputs[1].clone());
    let rest = g.param(inputs[2].clone());
    let r = g.euler_to_rotation(&angles);
    let tr = g.rigid_chain(&r, &joints, &parents);
    let y = g.skin(&tr, &rest, weights);
    let n = g.normalize3(&y, 1e-9);
    let b = g.barrier4(&n, -0.5, 0.5);
    g.sum(&b)
}

#[test]
fn no_tape_computes_the_same_values_and_stores_nothing() {
    let w = SparseMatrix::from_triplets(
        4,
        4,
        &[
            (0, 0, 1.0),
            (1, 1, 0.5),
            (1, 0, 0.5),
            (2, 2, 1.0),
            (3, 3, 1.0),
        ],
    )
    .unwrap();
    let inputs = [
        random_tensor(12, 3, 1),
        random_tensor(12, 3, 2),
        random_tensor(12, 3, 3),
    ];
    let mut tape = Tape::new();
    let on_tape = model(&mut tape, &inputs, &w);
    let mut none = NoTape;
    let off_tape = model(&mut none, &inputs, &w);
    assert_eq!(tape.value(&on_tape).as_slice(), off_tape.as_slice());
    // NoTape has no storage at all: nothing can be recorded.
    assert_eq!(std::mem::size_of::<NoTape>(), 0);
    // 3 params + 6 ops.
    assert_eq!(tape.len(), 9);
}

#[test]
fn constants_get_no_gradient_and_unrelated_params_get_none() {
    let mut t = Tape::new();
    let a = t.param(random_tensor(3, 3, 1));
    let unused = t.param(random_tensor(2, 2, 2));
    let c = t.constant(random_tensor(3, 3, 3));
    let p = t.matmul(&c, &a);
    let loss = t.sum_squares(&p);
    let grads = t.backward(loss);
    assert!(grads.wrt(a).is_some());
    assert!(grads.wrt(c).is_none());
    assert!(grads.wrt(unused).is_none());
}

/// What an op that computes its gradient in forward asks first: on a tape, whatever
/// leads to a param; without one, nothing.
#[test]
fn a_gradient_is_wanted_through_whatever_leads_to_a_param() {
    let mut t = Tape::new();
    let a = t.param(random_tensor(3, 3, 1));
    let c = t.constant(random_tensor(3, 3, 3));
    let cc = t.matmul(&c, &c);
    let p = t.matmul(&c, &a);
    assert!(t.wants_grad(&a) && t.wants_grad(&p));
    assert!(!t.wants_grad(&c) && !t.wants_grad(&cc));
    assert!(!NoTape.wants_grad(&random_tensor(2, 2, 4)));
}

#[test]
fn reshape_shares_storage() {
    let mut g = NoTape;
    let x = random_tensor(6, 4, 1);
    let y = g.reshape(&x, 3, 8);
    assert_eq!(y.shape(), (3, 8));
    assert!(std::ptr::eq(x.as_slice().as_ptr(), y.as_slice().as_ptr()));
}

#[test]
#[should_panic(expected = "matmul: inner dimensions differ")]
fn matmul_shape_mismatch_names_the_op() {
    let mut g = NoTape;
    g.matmul(&Tensor::zeros(2, 3), &Tensor::zeros(2, 3));
}

#[test]
#[should_panic(expected = "parent 2 does not come before it")]
fn rigid_chain_rejects_parents_out_of_order() {
    let mut g = NoTape;
    g.rigid_chain(
        &Tensor::zeros(27, 1),
        &Tensor::zeros(9, 1),
        &[None, Some(2), Some(0)],
    );
}

#[test]
#[should_panic(expected = "the loss must be [1, 1]")]
fn backward_needs_a_scalar_loss() {
    let mut t = Tape::new();
    let a = t.param(Tensor::zeros(2, 1));
    t.backward(a);
}

#[test]
fn fused_ops_equal_their_compositions() {
    let mut g = NoTape;
    // D + A·B against A·B then the sum, for a full addend and a broadcast column.
    let (a, b) = (random_tensor(7, 4, 1), random_tensor(4, 5, 2));
    let ab = g.matmul(&a, &b);
    let d = random_tensor(7, 5, 3);
    let want = g.add(&ab, &d);
    let got = g.matmul_add(&a, &b, &d);
    let col = random_tensor(7, 1, 4);
    let want_col = g.add_col(&ab, &col);
    let got_col = g.matmul_add(&a, &b, &col);
    for (got, want) in [(&got, &want), (&got_col, &want_col)] {
        for (x, y) in got.as_slice().iter().zip(want.as_slice()) {
            assert_relative_eq!(*x, *y, max_relative = 1e-13, epsilon = 1e-13);
        }
    }
    // Skinning with the offset in the same pass, on weights mixing rigid runs and blends.
    let w = SparseMatrix::from_triplets(
        6,
        3,
        &[
            (0, 1, 1.0),
            (1, 1, 1.0),
            (2, 0, 0.3),
            (2, 2, 0.7),
            (3, 2, 1.0),
            (4, 2, 1.0),
            (5, 0, 0.5),
        ],
    )
    .unwrap();
    let (tr, rest, tau) = (
        random_tensor(36, 2, 5),
        random_tensor(18, 2, 6),
        random_tensor(3, 2, 7),
    );
    let skinned = g.skin(&tr, &rest, &w);
    let want = g.add_translation(&skinned, &tau);
    let got = g.skin_translate(&tr, &rest, &w, &tau);
    for (x, y) in got.as_slice().iter().zip(want.as_slice()) {
        assert_relative_eq!(*x, *y, max_relative = 1e-13, epsilon = 1e-13);
    }
    // ‖(S ⊗ I₃)·X‖² against the product then the sum of squares.
    let s = SparseMatrix::from_triplets(3, 4, &[(0, 0, 2.0), (0, 3, -1.0), (2, 1, 0.5)]).unwrap();
    // Nine columns: two whole groups of four and a partial one.
    let x = random_tensor(12, 9, 8);
    let y = g.sparse_matmul_vec3(&s, &x);
    let want = g.sum_squares(&y).item();
    let got = g.sparse_sum_squares_vec3(&s, &x, None).item();
    assert_relative_eq!(got, want, max_relative = 1e-13);
    // With an offset column: ‖(S ⊗ I₃)·x_j − c‖² summed over columns.
    let c = random_tensor(9, 1, 9);
    let cc = g.scale(&c, -1.0);
    let r = g.add_col(&y, &cc);
    let want = g.sum_squares(&r).item();
    let got = g.sparse_sum_squares_vec3(&s, &x, Some(c.as_slice())).item();
    assert_relative_eq!(got, want, max_relative = 1e-13);
    // With the L2 term: the energy and Σx² side by side.
    let both = g.sparse_sum_squares_vec3_and_l2(&s, &x);
    assert_eq!(both.shape(), (2, 1));
    let energy = g.sparse_sum_squares_vec3(&s, &x, None).item();
    assert_relative_eq!(both.get(0, 0), energy, max_relative = 1e-13);
    assert_relative_eq!(
        both.get(1, 0),
        g.sum_squares(&x).item(),
        max_relative = 1e-13
    );
}

/// The weighted gather of interleaved points equals the sum written out.
#[test]
fn weighted_gather_sums_the_stencil_row() {
    use facefit_autodiff::lanes::{Lanes3, weighted_gather};
    let pts: Vec<Lanes3> = (0..5)
        .map(|i| {
            Lanes3(std::array::from_fn(|d| {
                std::array::from_fn(|l| (i * 12 + d * 4 + l) as f64 * 0.1 - 2.0)
            }))
        })
        .collect();
    let terms = [(3, 0.5), (0, -1.25), (3, 2.0), (4, 0.75)];
    let got = weighted_gather(&pts, terms.iter().copied());
    for d in 0..3 {
        for l in 0..4 {
            let want: f64 = terms.iter().map(|&(i, w)| w * pts[i][d][l]).sum();
            assert_relative_eq!(got[d][l], want, max_relative = 1e-15, epsilon = 1e-15);
        }
    }
    assert_eq!(
        weighted_gather(&pts, std::iter::empty()),
        Lanes3([[0.0; 4]; 3])
    );
    // The AVX2 build gives the same bits.
    #[cfg(target_arch = "x86_64")]
    if facefit_autodiff::ops::avx2_fma_detected() {
        #[allow(unsafe_code, reason = "the AVX2 build, on a CPU that has AVX2")]
        // SAFETY: AVX2 was detected; the stores write the four lanes of each coordinate.
        let wide = unsafe {
            let acc = facefit_autodiff::lanes::weighted_gather_avx2(&pts, terms.iter().copied());
            let mut out = Lanes3([[0.0; 4]; 3]);
            for (o, a) in out.0.iter_mut().zip(acc) {
                std::arch::x86_64::_mm256_storeu_pd(o.as_mut_ptr(), a);
            }
            out
        };
        let bits = |p: &Lanes3| p.0.map(|c| c.map(f64::to_bits));
        assert_eq!(bits(&wide), bits(&got));
    }
}

/// The `f32` products agree with the `f64` ones to `f32` rounding, in value and in every
/// input's gradient, for a full addend and a broadcast column.
#[test]
fn f32_products_agree_with_f64_to_rounding() {
    let (m, k, n) = (5000, 40, 9);
    let inputs = [
        random_tensor(m, k, 11),
        random_tensor(k, n, 12),
        random_tensor(m, n, 13),
        random_tensor(m, 1, 14),
    ];
    let seed = random_tensor(m, n, 15);
    for addend in [2, 3] {
        let run = |f32: bool| {
            let mut t = Tape::new();
            let x: Vec<Var> = inputs.iter().map(|x| t.param(x.clone())).collect();
            let y = if f32 {
                t.matmul_add_f32(&x[0], &x[1], &x[addend])
            } else {
                t.matmul_add(&x[0], &x[1], &x[addend])
            };
            let value = t.value(&y).clone();
            let g = t.backward_with(y, seed.clone());
            let grads: Vec<Tensor> = [0, 1, addend]
                .iter()
                .map(|&i| g.wrt(x[i]).expect("a gradient").clone())
                .collect();
            (value, grads)
        };
        let (v64, g64) = run(false);
        let (v32, g32) = run(true);
        let close = |a: &Tensor, b: &Tensor, what: &str| {
            let scale = b.max_abs().max(1e-30);
            let err = a
                .as_slice()
                .iter()
                .zip(b.as_slice())
                .map(|(x, y)| (x - y).abs())
                .fold(0.0, f64::max);
            assert!(
                err <= 2e-6 * scale,
                "{what}: max error {err} against scale {scale}"
            );
        };
        close(&v32, &v64, "value");
        for (i, (a, b)) in g32.iter().zip(&g64).enumerate() {
            close(a, b, &format!("gradient {i}"));
        }
    }
}

/// Point products over many columns (four columns per matrix pass) equal the same
/// products column by column, and their backward is the adjoint: ⟨S x, y⟩ = ⟨x, Sᵀ y⟩.
/// Some rows of `S` and of `Sᵀ` are empty, as most of a joint regressor's transpose is.
#[test]
fn grouped_point_products_match_column_products_and_their_adjoint() {
    let mut t = Vec::new();
    let (r, c) = (30, 25);
    let vals = random_tensor(r, c, 21);
    for i in 0..r {
        for j in 0..c {
            if (i * 7 + j * 3) % 5 == 0 && i % 4 != 1 && j % 6 != 2 {
                t.push((i, j, vals.get(i, j)));
            }
        }
    }
    let s = SparseMatrix::from_triplets(r, c, &t).unwrap();
    let cols = 37;
    let x = random_tensor(3 * c, cols, 22);
    let mut g = NoTape;
    let y = g.sparse_matmul_vec3(&s, &x);
    for j in 0..cols {
        let xj = Tensor::from_vec(3 * c, 1, x.col(j).to_vec());
        let yj = g.sparse_matmul_vec3(&s, &xj);
        for (a, b) in y.col(j).iter().zip(yj.as_slice()) {
            assert_relative_eq!(*a, *b, max_relative = 1e-13, epsilon = 1e-13);
        }
    }
    let seed = random_tensor(3 * r, cols, 23);
    let mut tape = Tape::new();
    let xv = tape.param(x.clone());
    let yv = tape.sparse_matmul_vec3(&s, &xv);
    let grads = tape.backward_with(yv, seed.clone());
    let dx = grads.wrt(xv).unwrap();
    let lhs: f64 = y
        .as_slice()
        .iter()
        .zip(seed.as_slice())
        .map(|(a, b)| a * b)
        .sum();
    let rhs: f64 = x
        .as_slice()
        .iter()
        .zip(dx.as_slice())
        .map(|(a, b)| a * b)
        .sum();
    assert_relative_eq!(lhs, rhs, max_relative = 1e-12);
}

/// `matmul_add_rows` equals `matmul_add` with `A`'s rows outside the ranges zeroed, in
/// value and in the gradients of `B` and `D`, on a tall output (the row-block path) and
/// a short one.
#[test]
fn matmul_add_rows_equals_matmul_add_with_zeroed_rows() {
    for m in [10_000, 37] {
        let rows = [0..m / 3, m / 3 + 5..m / 2, m / 2 + 1..m - 2];
        let inside = |i: usize| rows.iter().any(|r| r.contains(&i));
        let (k, n) = (6, 9);
        let a = random_tensor(m, k, 1);
        let a_zeroed = Tensor::from_fn(m, k, |i, j| if inside(i) { a.get(i, j) } else { 0.0 });
        let (b, d, seed) = (
            random_tensor(k, n, 2),
            random_tensor(m, n, 3),
            random_tensor(m, n, 4),
        );
        let run = |a: &Tensor, ranged: bool| {
            let mut t = Tape::new();
            let (av, bv, dv) = (
                t.constant(a.clone()),
                t.param(b.clone()),
                t.param(d.clone()),
            );
            let y = if ranged {
                t.matmul_add_rows(&av, &bv, &dv, &rows)
            } else {
                t.matmul_add(&av, &bv, &dv)
            };
            let value = t.value(&y).clone();
            let grads = t.backward_with(y, seed.clone());
            (
                value,
                grads.wrt(bv).unwrap().clone(),
                grads.wrt(dv).unwrap().clone(),
            )
        };
        let (got, want) = (run(&a, true), run(&a_zeroed, false));
        for (g, w) in [(&got.0, &want.0), (&got.1, &want.1), (&got.2, &want.2)] {
            for (x, y) in g.as_slice().iter().zip(w.as_slice()) {
                assert_relative_eq!(*x, *y, max_relative = 1e-12, epsilon = 1e-12);
            }
        }
    }
}

/// `Y = D + A·B` on `rows` (`matmul_add_rows`, or `matmul_add_rows_f32` with `f32`) and
/// its backward for `seed`: `[Y, ∂A, ∂B, ∂D]`.
fn affine_rows_and_grads(
    [a, b, d]: [&Tensor; 3],
    rows: &[std::ops::Range<usize>],
    seed: &Tensor,
    f32: bool,
) -> [Tensor; 4] {
    let mut t = Tape::new();
    let (av, bv, dv) = (t.param(a.clone()), t.param(b.clone()), t.param(d.clone()));
    let y = if f32 {
        t.matmul_add_rows_f32(&av, &bv, &dv, rows)
    } else {
        t.matmul_add_rows(&av, &bv, &dv, rows)
    };
    let value = t.value(&y).clone();
    let g = t.backward_with(y, seed.clone());
    [
        value,
        g.wrt(av).unwrap().clone(),
        g.wrt(bv).unwrap().clone(),
        g.wrt(dv).unwrap().clone(),
    ]
}

/// `matmul_add_rows_f32` agrees with `matmul_add_rows` to `f32` rounding, in value and in
/// the gradients of `A` (zero outside the ranges), `B` and `D`.
#[test]
fn matmul_add_rows_f32_agrees_with_f64_to_rounding() {
    let (m, k, n) = (6000, 12, 7);
    let rows = [3..1500, 1600..1601, 2000..5990];
    let (a, b) = (random_tensor(m, k, 5), random_tensor(k, n, 6));
    let (d, seed) = (random_tensor(m, 1, 7), random_tensor(m, n, 8));
    let run = |f32: bool| affine_rows_and_grads([&a, &b, &d], &rows, &seed, f32);
    let (got, want) = (run(true), run(false));
    for (name, (g, w)) in ["value", "dA", "dB", "dD"]
        .iter()
        .zip(got.iter().zip(&want))
    {
        let scale = w.max_abs();
        for (x, y) in g.as_slice().iter().zip(w.as_slice()) {
            assert!((x - y).abs() <= 2e-6 * scale, "{name}: {x} vs {y}");
        }
    }
    // Rows outside the ranges: the output is D and A gets no gradient.
    assert_eq!(got[0].get(0, 3), d.get(0, 0));
    assert_eq!(got[1].get(1550, 2), 0.0);
}

/// The `f32` products give the same bits on any thread count: each part of rows is one
/// task and `∂B` sums the parts in order.
#[test]
fn f32_products_do_not_depend_on_the_thread_count() {
    let (m, k, n) = (9000, 10, 6);
    let rows = [0..4100, 4200..8999];
    let (a, b) = (random_tensor(m, k, 31), random_tensor(k, n, 32));
    let (d, seed) = (random_tensor(m, n, 33), random_tensor(m, n, 34));
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("a pool");
        pool.install(|| affine_rows_and_grads([&a, &b, &d], &rows, &seed, true))
    };
    assert_eq!(run(1), run(3));
}

/// The tall `f64` backward (one pass over row blocks for `∂A` and `∂B`) equals the
/// formulas written out as loops, `∂A_i = ∂C_i·Bᵀ` on the ranges' rows (added to a
/// gradient `A` already has, zero elsewhere) and `∂B = Σ_i A_iᵀ·∂C_i` over them, and
/// gives the same bits on any thread count.
#[test]
fn tall_f64_backward_equals_the_formulas_on_any_thread_count() {
    let (m, k, n) = (9000, 7, 5);
    let rows = [2..3000, 3001..3002, 4100..8990];
    let (a, b) = (random_tensor(m, k, 41), random_tensor(k, n, 42));
    let d = random_tensor(m, n, 43);
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("a pool");
        pool.install(|| {
            let mut t = Tape::new();
            let (av, bv, dv) = (t.param(a.clone()), t.param(b.clone()), t.param(d.clone()));
            let y = t.matmul_add_rows(&av, &bv, &dv, &rows);
            // Recorded after the product, so backward reaches it first: `∂A` then
            // accumulates into the gradient this term gave.
            let q = t.sum_squares(&av);
            let w = t.sum_squares(&y);
            let l = t.add(&w, &q);
            let yv = t.value(&y).clone();
            let g = t.backward(l);
            (yv, g.wrt(av).unwrap().clone(), g.wrt(bv).unwrap().clone())
        })
    };
    let (y, da, db) = run(1);
    assert_eq!((y.clone(), da.clone(), db.clone()), run(3));
    let inside = |i: usize| rows.iter().any(|r| r.contains(&i));
    // ∂L/∂Y = 2Y for L = Σ Y² + Σ A².
    let dc = |i: usize, j: usize| 2.0 * y.get(i, j);
    for i in [0, 2, 2999, 3000, 3001, 3002, 5000, 8989, 8990, 8999] {
        for c in 0..k {
            let mut want = 2.0 * a.get(i, c);
            if inside(i) {
                want += (0..n).map(|j| dc(i, j) * b.get(c, j)).sum::<f64>();
            }
            assert_relative_eq!(da.get(i, c), want, max_relative = 1e-12, epsilon = 1e-12);
        }
    }
    for c in 0..k {
        for j in 0..n {
            let want: f64 = (0..m)
                .filter(|&i| inside(i))
                .map(|i| a.get(i, c) * dc(i, j))
                .sum();
            assert_relative_eq!(db.get(c, j), want, max_relative = 1e-11);
        }
    }
}

/// `matmul_add_pair` equals `matmul_add` then `matmul_add_rows`, in both values and in
/// every input's gradient, with an op on `Y1` recorded between its two outputs, for a tall
/// problem (the row-block path) and a small one; `matmul_add_pair_f32` gives the bits
/// of `matmul_add_f32` then `matmul_add_rows_f32`.
#[test]
fn the_affine_pair_equals_the_two_products_apart() {
    for (m, f32) in [(20_000, false), (40, false), (20_000, true), (40, true)] {
        let (k, e, n) = (3, 4, 5);
        let inputs = [
            random_tensor(m, k, 1),
            random_tensor(k, n, 2),
            random_tensor(m, 1, 3),
            random_tensor(m, e, 4),
            random_tensor(e, n, 5),
        ];
        let rows = [1..m / 3, m / 2..m - 7];
        let run = |pair: bool| {
            let mut g = Tape::new();
            let v: Vec<Var> = inputs.iter().map(|x| g.param(x.clone())).collect();
            let (y1v, y1, y2) = if pair {
                let (a, e) = ([&v[0], &v[1], &v[2]], [&v[3], &v[4]]);
                let (y1, pending) = if f32 {
                    g.matmul_add_pair_f32(a, e, &rows)
                } else {
                    g.matmul_add_pair(a, e, &rows)
                };
                let q = g.sum_squares(&y1);
                (g.value(&y1).clone(), q, g.record_pending(pending))
            } else if f32 {
                let y1 = g.matmul_add_f32(&v[0], &v[1], &v[2]);
                let q = g.sum_squares(&y1);
                let y2 = g.matmul_add_rows_f32(&v[3], &v[4], &y1, &rows);
                (g.value(&y1).clone(), q, y2)
            } else {
                let y1 = g.matmul_add(&v[0], &v[1], &v[2]);
                let q = g.sum_squares(&y1);
                let y2 = g.matmul_add_rows(&v[3], &v[4], &y1, &rows);
                (g.value(&y1).clone(), q, y2)
            };
            let y2v = [y1v, g.value(&y2).clone()];
            let s = g.sum_squares(&y2);
            let l = g.add(&s, &y1);
            let grads = g.backward(l);
            let gs: Vec<Tensor> = v.iter().map(|x| grads.wrt(*x).unwrap().clone()).collect();
            (y2v, gs)
        };
        let ((y_pair, g_pair), (y_apart, g_apart)) = (run(true), run(false));
        if f32 {
            assert_eq!(y_pair, y_apart, "m {m}: f32 values");
            assert_eq!(g_pair, g_apart, "m {m}: f32 gradients");
            continue;
        }
        for (yp, ya) in y_pair.iter().zip(&y_apart) {
            for (a, b) in yp.as_slice().iter().zip(ya.as_slice()) {
                assert_relative_eq!(*a, *b, max_relative = 1e-12, epsilon = 1e-12);
            }
        }
        for (i, (ga, gb)) in g_pair.iter().zip(&g_apart).enumerate() {
            let scale = gb.max_abs();
            for (a, b) in ga.as_slice().iter().zip(gb.as_slice()) {
                assert!(
                    (a - b).abs() <= 1e-12 * scale,
                    "m {m}, input {i}: {a} vs {b}"
                );
            }
        }
    }
}

/// `matmul_add_pair_blocks` equals `matmul_add_pair` on the matrix its blocks hold, in
/// both outputs and every input's gradient, for a tall problem (the row-block path) and
/// a small one, with a broadcast and a full addend; the floor drops what it should.
#[test]
fn the_block_pair_equals_the_dense_pair_on_the_kept_matrix() {
    use facefit_autodiff::BlockRows;
    use std::sync::Arc;
    for (m, broadcast) in [(20_000, true), (20_000, false), (40, true), (300, false)] {
        let (k, ne, n) = (3, 6, 5);
        // E: zero blocks, blocks of tiny entries and full blocks, by block and column.
        let r = random_tensor(m, ne, 4);
        let e = Tensor::from_fn(m, ne, |i, j| match (i / 256 + j) % 3 {
            0 => 0.0,
            1 => 1e-6 * r.get(i, j),
            _ => r.get(i, j),
        });
        let blocks = Arc::new(BlockRows::new(&e, 1e-5));
        let kept = blocks.to_tensor();
        let dropped = (0..m).flat_map(|i| (0..ne).map(move |j| (i, j)));
        let max_dropped = dropped
            .map(|(i, j)| (e.get(i, j) - kept.get(i, j)).abs())
            .fold(0.0, f64::max);
        assert!(
            max_dropped > 0.0 && max_dropped <= 1e-5,
            "m {m}: {max_dropped}"
        );
        let inputs = [
            random_tensor(m, k, 1),
            random_tensor(k, n, 2),
            random_tensor(m, if broadcast { 1 } else { n }, 3),
            random_tensor(ne, n, 5),
        ];
        let run = |with_blocks: bool| {
            let mut g = Tape::new();
            let v: Vec<Var> = inputs.iter().map(|x| g.param(x.clone())).collect();
            let a = [&v[0], &v[1], &v[2]];
            let (y1, pending) = if with_blocks {
                g.matmul_add_pair_blocks(a, &blocks, &v[3])
            } else {
                let ev = g.constant(kept.clone());
                g.matmul_add_pair(a, [&ev, &v[3]], std::slice::from_ref(&(0..m)))
            };
            let q = g.sum_squares(&y1);
            let y2 = g.record_pending(pending);
            let values = [g.value(&y1).clone(), g.value(&y2).clone()];
            let s = g.sum_squares(&y2);
            let l = g.add(&s, &q);
            let grads = g.backward(l);
            let gs: Vec<Tensor> = v.iter().map(|x| grads.wrt(*x).unwrap().clone()).collect();
            (values, gs)
        };
        let ((y_blocks, g_blocks), (y_dense, g_dense)) = (run(true), run(false));
        for (yb, yd) in y_blocks.iter().zip(&y_dense) {
            for (a, b) in yb.as_slice().iter().zip(yd.as_slice()) {
                assert_relative_eq!(*a, *b, max_relative = 1e-12, epsilon = 1e-12);
            }
        }
        for (i, (ga, gb)) in g_blocks.iter().zip(&g_dense).enumerate() {
            let scale = gb.max_abs();
            for (a, b) in ga.as_slice().iter().zip(gb.as_slice()) {
                assert!(
                    (a - b).abs() <= 1e-12 * scale,
                    "m {m}, input {i}: {a} vs {b}"
                );
            }
        }
    }
}
