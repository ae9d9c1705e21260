//! Rotations, rigid-transform chains and linear blend skinning, batched over columns
//! (one column = one pose / one scan).
//!
//! **Euler convention** (the face model's, stated in `facefit-model`'s `skeleton` and
//! restated here because this crate knows nothing of faces; a test of the fit crate holds
//! the two together): angles `(a, b, c)` in radians give `R = Rx(a)·Ry(b)·Rz(c)`, applied
//! to column vectors (`x' = R x`): intrinsic rotations about X, then the new Y, then the
//! new Z. Equivalently extrinsic Z, then Y, then X.
//!
//! **Layouts.**
//! - Angles `[3J, N]`: joint `j`'s `(a, b, c)` at rows `3j..3j + 3`.
//! - Rotations `[9J, N]`: joint `j`'s 3×3 matrix row-major at rows `9j..9j + 9`
//!   (`R[r][c]` at row `9j + 3r + c`).
//! - Rigid transforms `[12J, N]`: joint `j`'s `[R | t]` as 9 rotation entries (row-major)
//!   then 3 translation entries, rows `12j..12j + 12`; it maps `x ↦ R x + t`.
//! - Points `[3V, N]`: vertex `v`'s xyz at rows `3v..3v + 3`.
//!
//! **Chain** (as SMPL's `batch_rigid_transform`): with rest joint positions `t_j` and local
//! rotations `R_j`, the local transform rotates about the joint, `L_j = [R_j | t_j − R_j t_j]`,
//! and the global one composes down the tree, `G_j = G_parent(j) ∘ L_j` (`G_root = L_root`).
//! `G_j` maps a rest-pose point to its posed position.
//!
//! **Skinning**: `y_v = Σ_j w_vj (R_j x_v + t_j)` with constant sparse weights `W: [V, J]`,
//! optionally plus a per-column offset `τ` (`y_v + τ`, the scan's translation) in the same
//! pass.
//!
//! **Kernels** ([`SkinKernel`]): one column at a time, over runs of vertices that share
//! their transforms. The backward sweep takes a run's vertices four at a time, coordinate
//! by coordinate ([`Points4`]: three loads and six shuffles turn four interleaved points
//! into x, y and z of four vertices), so that each operation is four vertices wide. Its
//! AVX2 build is written in vector intrinsics and its portable build in plain Rust, the
//! same operations in the same order: the two give the same bits (a test holds them to
//! each other), and the optimiser is not relied on to find the vector form.

#![allow(
    unsafe_code,
    reason = "the AVX2 builds of the skinning kernels: shuffles and their detection"
)]

use std::sync::Arc;

use rayon::prelude::*;

use crate::ops::sparse::SparseMatrix;
use crate::{ColumnWriter, Graph, Tensor};
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::__m256d;

type M3 = [f64; 9];

fn mul3(a: &[f64], b: &[f64]) -> M3 {
    let mut c = [0.0; 9];
    for r in 0..3 {
        for k in 0..3 {
            let a_rk = a[3 * r + k];
            for col in 0..3 {
                c[3 * r + col] += a_rk * b[3 * k + col];
            }
        }
    }
    c
}

fn mul3v(a: &[f64], x: &[f64]) -> [f64; 3] {
    [
        a[0] * x[0] + a[1] * x[1] + a[2] * x[2],
        a[3] * x[0] + a[4] * x[1] + a[5] * x[2],
        a[6] * x[0] + a[7] * x[1] + a[8] * x[2],
    ]
}

/// `aᵀ x`.
fn mul3tv(a: &[f64], x: &[f64]) -> [f64; 3] {
    [
        a[0] * x[0] + a[3] * x[1] + a[6] * x[2],
        a[1] * x[0] + a[4] * x[1] + a[7] * x[2],
        a[2] * x[0] + a[5] * x[1] + a[8] * x[2],
    ]
}

/// `⟨a, b⟩` over 9 entries.
fn frob(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(a, b)| a * b).sum()
}

/// `(Rx, Ry, Rz)` and their derivatives by their own angle.
fn axis_rotations(a: f64, b: f64, c: f64) -> ([M3; 3], [M3; 3]) {
    let (sa, ca) = a.sin_cos();
    let (sb, cb) = b.sin_cos();
    let (sc, cc) = c.sin_cos();
    let rx = [1.0, 0.0, 0.0, 0.0, ca, -sa, 0.0, sa, ca];
    let ry = [cb, 0.0, sb, 0.0, 1.0, 0.0, -sb, 0.0, cb];
    let rz = [cc, -sc, 0.0, sc, cc, 0.0, 0.0, 0.0, 1.0];
    let drx = [0.0, 0.0, 0.0, 0.0, -sa, -ca, 0.0, ca, -sa];
    let dry = [-sb, 0.0, cb, 0.0, 0.0, 0.0, -cb, 0.0, -sb];
    let drz = [-sc, -cc, 0.0, cc, -sc, 0.0, 0.0, 0.0, 0.0];
    ([rx, ry, rz], [drx, dry, drz])
}

pub(crate) fn euler_to_rotation<G: Graph + ?Sized>(g: &mut G, angles: &G::Var) -> G::Var {
    let av = g.value(angles);
    assert_eq!(
        av.rows() % 3,
        0,
        "euler_to_rotation: {} rows are not angle triples",
        av.rows()
    );
    let n_joints = av.rows() / 3;
    let mut out = vec![0.0; 9 * av.len() / 3];
    out.chunks_mut(9)
        .zip(av.as_slice().chunks(3))
        .for_each(|(r, e)| {
            let ([rx, ry, rz], _) = axis_rotations(e[0], e[1], e[2]);
            r.copy_from_slice(&mul3(&mul3(&rx, &ry), &rz));
        });
    let out = Tensor::from_vec(9 * n_joints, av.cols(), out);
    g.record(out, &[angles], |v| {
        let angles = v[0];
        Box::new(move |ctx| {
            let (gr, av) = (ctx.grad_output(), ctx.value(angles));
            let (da, _) = ctx.grad_mut(angles);
            da.as_mut_slice()
                .chunks_mut(3)
                .zip(av.as_slice().chunks(3))
                .zip(gr.as_slice().chunks(9))
                .for_each(|((d, e), g)| {
                    let ([rx, ry, rz], [drx, dry, drz]) = axis_rotations(e[0], e[1], e[2]);
                    let yz = mul3(&ry, &rz);
                    let xy = mul3(&rx, &ry);
                    d[0] += frob(g, &mul3(&drx, &yz));
                    d[1] += frob(g, &mul3(&mul3(&rx, &dry), &rz));
                    d[2] += frob(g, &mul3(&xy, &drz));
                });
        })
    })
}

fn check_parents(parents: &[Option<usize>]) {
    for (j, p) in parents.iter().enumerate() {
        if let Some(p) = p {
            assert!(
                *p < j,
                "rigid_chain: joint {j}'s parent {p} does not come before it"
            );
        }
    }
}

/// `t − R t`, the translation of a rotation by `R` about the point `t`.
fn about_point(r: &[f64], t: &[f64]) -> [f64; 3] {
    let rt = mul3v(r, t);
    [t[0] - rt[0], t[1] - rt[1], t[2] - rt[2]]
}

/// Forward chain for one column: `rot: [9J]`, `joints: [3J]`, `out: [12J]`.
fn chain_col(rot: &[f64], joints: &[f64], parents: &[Option<usize>], out: &mut [f64]) {
    for (j, parent) in parents.iter().enumerate() {
        let r = &rot[9 * j..9 * j + 9];
        let lt = about_point(r, &joints[3 * j..3 * j + 3]);
        let (head, tail) = out.split_at_mut(12 * j);
        let gj = &mut tail[..12];
        match parent {
            None => {
                gj[..9].copy_from_slice(r);
                gj[9..].copy_from_slice(&lt);
            }
            Some(p) => {
                let gp = &head[12 * p..12 * p + 12];
                gj[..9].copy_from_slice(&mul3(&gp[..9], r));
                let pt = mul3v(&gp[..9], &lt);
                for k in 0..3 {
                    gj[9 + k] = pt[k] + gp[9 + k];
                }
            }
        }
    }
}

/// Backward chain for one column; `d_global` (`[12J]`) is consumed as scratch.
fn chain_col_backward(
    rot: &[f64],
    joints: &[f64],
    global: &[f64],
    parents: &[Option<usize>],
    d_global: &mut [f64],
    d_rot: &mut [f64],
    d_joints: &mut [f64],
) {
    for j in (0..parents.len()).rev() {
        let r = &rot[9 * j..9 * j + 9];
        let t = &joints[3 * j..3 * j + 3];
        let lt = about_point(r, t);
        let dg: [f64; 12] = d_global[12 * j..12 * j + 12]
            .try_into()
            .expect("12 entries");
        let (dlr, dlt): (M3, [f64; 3]) = match parents[j] {
            None => (
                dg[..9].try_into().expect("9 entries"),
                [dg[9], dg[10], dg[11]],
            ),
            Some(p) => {
                let pr = &global[12 * p..12 * p + 9];
                let dp = &mut d_global[12 * p..12 * p + 12];
                // G.R = P.R·L.R and G.t = P.R·L.t + P.t.
                for row in 0..3 {
                    for col in 0..3 {
                        let mut s = dg[9 + row] * lt[col];
                        for k in 0..3 {
                            s += dg[3 * row + k] * r[3 * col + k];
                        }
                        dp[3 * row + col] += s;
                    }
                    dp[9 + row] += dg[9 + row];
                }
                let mut dlr = [0.0; 9];
                for row in 0..3 {
                    for col in 0..3 {
                        dlr[3 * row + col] =
                            (0..3).map(|k| pr[3 * k + row] * dg[3 * k + col]).sum();
                    }
                }
                (dlr, mul3tv(pr, &dg[9..]))
            }
        };
        // L.R = R and L.t = t − R t.
        let dr = &mut d_rot[9 * j..9 * j + 9];
        for row in 0..3 {
            for col in 0..3 {
                dr[3 * row + col] += dlr[3 * row + col] - dlt[row] * t[col];
            }
        }
        let rtd = mul3tv(r, &dlt);
        for k in 0..3 {
            d_joints[3 * j + k] += dlt[k] - rtd[k];
        }
    }
}

pub(crate) fn rigid_chain<G: Graph + ?Sized>(
    g: &mut G,
    rotations: &G::Var,
    joints: &G::Var,
    parents: &[Option<usize>],
) -> G::Var {
    let (rv, jv) = (g.value(rotations), g.value(joints));
    let n_joints = parents.len();
    assert_eq!(
        rv.rows(),
        9 * n_joints,
        "rigid_chain: rotations {:?} for {n_joints} joints",
        rv.shape()
    );
    assert_eq!(
        jv.shape(),
        (3 * n_joints, rv.cols()),
        "rigid_chain: joints {:?} do not fit",
        jv.shape()
    );
    check_parents(parents);
    let mut out = vec![0.0; 12 * n_joints * rv.cols()];
    if n_joints > 0 {
        out.par_chunks_mut(12 * n_joints)
            .enumerate()
            .for_each(|(c, o)| chain_col(rv.col(c), jv.col(c), parents, o));
    }
    let out = Tensor::from_vec(12 * n_joints, rv.cols(), out);
    g.record(out, &[rotations, joints], |v| {
        let (rotations, joints) = (v[0], v[1]);
        let parents = parents.to_vec();
        Box::new(move |ctx| {
            let (rv, jv, global, dg) = (
                ctx.value(rotations),
                ctx.value(joints),
                ctx.output(),
                ctx.grad_output(),
            );
            let nj = parents.len();
            let mut d_rot = vec![0.0; 9 * nj * rv.cols()];
            let mut d_joints = vec![0.0; 3 * nj * rv.cols()];
            if nj > 0 {
                d_rot
                    .par_chunks_mut(9 * nj)
                    .zip(d_joints.par_chunks_mut(3 * nj))
                    .enumerate()
                    .for_each(|(c, (dr, dj))| {
                        let mut scratch = dg.col(c).to_vec();
                        chain_col_backward(
                            rv.col(c),
                            jv.col(c),
                            global.col(c),
                            &parents,
                            &mut scratch,
                            dr,
                            dj,
                        );
                    });
            }
            if ctx.wants(rotations) {
                ctx.accumulate(rotations, Tensor::from_vec(9 * nj, rv.cols(), d_rot));
            }
            if ctx.wants(joints) {
                ctx.accumulate(joints, Tensor::from_vec(3 * nj, rv.cols(), d_joints));
            }
        })
    })
}

/// Four lanes of `f64`: the kernels below are written on them so that the compiler emits
/// one vector operation per line (lane 3 is padding where only three are meaningful).
type F4 = [f64; 4];

/// Four consecutive points `v..v + 4` coordinate by coordinate: `p[k][i]` is coordinate
/// `k` of point `v + i`. The rigid runs of the skinning backward work on these, so that
/// every operation is four vertices wide instead of one vertex's three coordinates.
pub type Points4 = [[f64; 4]; 3];

/// The four points of `x[..12]` (xyz interleaved) coordinate by coordinate.
///
/// # Panics
/// If `x` holds fewer than 12 values.
#[inline(always)]
pub fn deinterleave4(x: &[f64]) -> Points4 {
    let x = &x[..12];
    let mut p = [[0.0; 4]; 3];
    for (i, q) in x.chunks_exact(3).enumerate() {
        for k in 0..3 {
            p[k][i] = q[k];
        }
    }
    p
}

/// The four points of `p` interleaved again (xyz per point).
#[inline(always)]
pub fn interleave4(p: &Points4) -> [f64; 12] {
    let mut x = [0.0; 12];
    for (i, q) in x.chunks_exact_mut(3).enumerate() {
        for k in 0..3 {
            q[k] = p[k][i];
        }
    }
    x
}

/// [`deinterleave4`] with AVX2 shuffles: three loads, three lane swaps and three
/// in-lane shuffles (the same values).
///
/// # Safety
/// The CPU must support AVX2.
///
/// # Panics
/// If `x` holds fewer than 12 values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
pub unsafe fn deinterleave4_avx2(x: &[f64]) -> [__m256d; 3] {
    use std::arch::x86_64::{_mm256_loadu_pd, _mm256_permute2f128_pd, _mm256_shuffle_pd};
    let x = &x[..12];
    // SAFETY: `x` holds 12 values, the three loads' width.
    let (a, b, c) = unsafe {
        (
            _mm256_loadu_pd(x.as_ptr()),
            _mm256_loadu_pd(x.as_ptr().add(4)),
            _mm256_loadu_pd(x.as_ptr().add(8)),
        )
    };
    // a = x0 y0 z0 x1, b = y1 z1 x2 y2, c = z2 x3 y3 z3.
    let u = _mm256_permute2f128_pd(a, b, 0x30); // x0 y0 x2 y2
    let w = _mm256_permute2f128_pd(a, c, 0x21); // z0 x1 z2 x3
    let z = _mm256_permute2f128_pd(b, c, 0x30); // y1 z1 y3 z3
    [
        _mm256_shuffle_pd(u, w, 0b1010),
        _mm256_shuffle_pd(u, z, 0b0101),
        _mm256_shuffle_pd(w, z, 0b1010),
    ]
}

/// [`interleave4`] with AVX2 shuffles (the same values).
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
pub unsafe fn interleave4_avx2(p: [__m256d; 3]) -> [f64; 12] {
    use std::arch::x86_64::{_mm256_permute2f128_pd, _mm256_shuffle_pd, _mm256_storeu_pd};
    let [x, y, z] = p;
    let u = _mm256_shuffle_pd(x, y, 0b0000); // x0 y0 x2 y2
    let w = _mm256_shuffle_pd(z, x, 0b1010); // z0 x1 z2 x3
    let v = _mm256_shuffle_pd(y, z, 0b1111); // y1 z1 y3 z3
    let mut out = [0.0; 12];
    // SAFETY: `out` holds 12 values, the three stores' width.
    unsafe {
        _mm256_storeu_pd(out.as_mut_ptr(), _mm256_permute2f128_pd(u, w, 0x20));
        _mm256_storeu_pd(out.as_mut_ptr().add(4), _mm256_permute2f128_pd(v, u, 0x30));
        _mm256_storeu_pd(out.as_mut_ptr().add(8), _mm256_permute2f128_pd(w, v, 0x31));
    }
    out
}

/// The two weights of vertex `v`, a vertex of two influences.
#[inline(always)]
fn pair_weights(weights: &SparseMatrix, v: usize) -> [f64; 2] {
    let w = weights.row(v).1;
    [w[0], w[1]]
}

/// The two weights of the vertices `v..v + 4`, each of two influences, by influence
/// (their eight values are consecutive in the matrix, vertex after vertex).
#[inline(always)]
fn pair_weights4(weights: &SparseMatrix, v: usize) -> [F4; 2] {
    let w = &weights.row_values(v..v + 4)[..8];
    [[w[0], w[2], w[4], w[6]], [w[1], w[3], w[5], w[7]]]
}

/// The sum of four lanes, pairwise (the order every four-vertex sum is reduced in).
#[inline(always)]
fn sum_lanes(l: &F4) -> f64 {
    (l[0] + l[1]) + (l[2] + l[3])
}

/// The lanes of the four-vertex steps over a run of two-influence vertices:
/// `[n][k][m]` those of `w_n g_k [x, 1]_m`, and those of `g_k`.
type PairLanes = ([[[F4; 4]; 3]; 2], [F4; 3]);

/// Point `i` of `p`.
#[inline(always)]
fn point_of(p: &Points4, i: usize) -> [f64; 3] {
    [p[0][i], p[1][i], p[2][i]]
}

/// [`apply_columns`] for four points at once (the same operations in the same order).
#[inline(always)]
fn apply_columns4(c: &Columns, x: &Points4, tau: &F4) -> Points4 {
    let mut y = [[0.0; 4]; 3];
    for (k, y) in y.iter_mut().enumerate() {
        for i in 0..4 {
            y[i] = c[0][k] * x[0][i] + c[1][k] * x[1][i] + c[2][k] * x[2][i] + c[3][k] + tau[k];
        }
    }
    y
}

/// [`rotate_back`] for four gradients at once (the same operations in the same order).
#[inline(always)]
fn rotate_back4(r: &Rows, g: &Points4) -> Points4 {
    let mut d = [[0.0; 4]; 3];
    for (k, d) in d.iter_mut().enumerate() {
        for i in 0..4 {
            d[i] = r[0][k] * g[0][i] + r[1][k] * g[1][i] + r[2][k] * g[2][i];
        }
    }
    d
}

/// A transform `[R | t]` (12 entries, see the module docs) as the four columns of the
/// 3×4 matrix, lane 3 zero: `y = c0·x + c1·y + c2·z + c3`.
type Columns = [F4; 4];

/// The same transform as its three rows with the translation in lane 3:
/// `r_k = [R_k0, R_k1, R_k2, t_k]`.
type Rows = [F4; 3];

#[inline(always)]
fn columns_of(a: &[f64]) -> Columns {
    [
        [a[0], a[3], a[6], 0.0],
        [a[1], a[4], a[7], 0.0],
        [a[2], a[5], a[8], 0.0],
        [a[9], a[10], a[11], 0.0],
    ]
}

#[inline(always)]
fn rows_of(a: &[f64]) -> Rows {
    [
        [a[0], a[1], a[2], a[9]],
        [a[3], a[4], a[5], a[10]],
        [a[6], a[7], a[8], a[11]],
    ]
}

/// `Σ_k w_k m_k` over `M` matrices of `L` lanes each (`m_k` picked by `joints[k]`).
#[inline(always)]
fn blend_lanes<const M: usize, const L: usize>(
    m: &[[F4; L]],
    joints: &[usize; M],
    weights: &[f64; M],
) -> [F4; L] {
    let mut a = [[0.0; 4]; L];
    for (row, a) in a.iter_mut().enumerate() {
        for i in 0..4 {
            let mut s = weights[0] * m[joints[0]][row][i];
            for k in 1..M {
                s += weights[k] * m[joints[k]][row][i];
            }
            a[i] = s;
        }
    }
    a
}

/// A blended vertex's transform in column form (zeros unless `wanted.0`) and in row form
/// (zeros unless `wanted.1`), from the column's transforms in both forms.
#[inline(always)]
fn blend_forms<const M: usize>(
    cols: &[Columns],
    rows: &[Rows],
    joints: &[usize; M],
    weights: &[f64; M],
    wanted: (bool, bool),
) -> (Columns, Rows) {
    let c = if wanted.0 {
        blend_lanes(cols, joints, weights)
    } else {
        [[0.0; 4]; 4]
    };
    let r = if wanted.1 {
        blend_lanes(rows, joints, weights)
    } else {
        [[0.0; 4]; 3]
    };
    (c, r)
}

/// `A x + a_t + τ` for a transform in column form, lane 3 padding.
#[inline(always)]
fn apply_columns(c: &Columns, x: &[f64], tau: &F4) -> [f64; 3] {
    let mut o = [0.0; 4];
    for i in 0..4 {
        o[i] = c[0][i] * x[0] + c[1][i] * x[1] + c[2][i] * x[2] + c[3][i] + tau[i];
    }
    [o[0], o[1], o[2]]
}

/// `A_rotᵀ g` for a transform in row form.
#[inline(always)]
fn rotate_back(r: &Rows, g: [f64; 3]) -> [f64; 3] {
    let mut d = [0.0; 4];
    for i in 0..4 {
        d[i] = r[0][i] * g[0] + r[1][i] * g[1] + r[2][i] * g[2];
    }
    [d[0], d[1], d[2]]
}

/// The outer product `[g xᵀ | g]` in row form: `o_k = g_k·[x, 1]`.
#[inline(always)]
fn outer_rows(g: [f64; 3], x: &[f64]) -> Rows {
    let x4 = [x[0], x[1], x[2], 1.0];
    let mut o = [[0.0; 4]; 3];
    for (k, o) in o.iter_mut().enumerate() {
        for i in 0..4 {
            o[i] = g[k] * x4[i];
        }
    }
    o
}

/// `acc += w·o`, lane by lane.
#[inline(always)]
fn add_scaled(acc: &mut Rows, w: f64, o: &Rows) {
    for (a, o) in acc.iter_mut().zip(o) {
        for i in 0..4 {
            a[i] += w * o[i];
        }
    }
}

/// The vertices in skinning order, covering `0..V` front to back: maximal runs of
/// consecutive vertices moved rigidly by one transform (a single influence of weight 1:
/// most vertices of a face rig, whose loops then keep that transform and its gradient
/// in registers), maximal runs of consecutive vertices blended from the same two
/// transforms, and the other blended vertices one by one. The backward sweep takes both
/// kinds of run four vertices at a time ([`Points4`]).
#[derive(Clone, Copy, Debug)]
enum Span {
    /// Vertices `start..end`, all with weight 1 on transform `joint`.
    Rigid {
        start: usize,
        end: usize,
        joint: usize,
    },
    /// Vertices `start..end`, each with two influences, on the same two transforms
    /// `joints` (most blended vertices of a face rig; their weights are the matrix's).
    Blend2 {
        start: usize,
        end: usize,
        joints: [usize; 2],
    },
    /// One vertex with three influences (or one influence of weight other than 1,
    /// padded with weight 0).
    Blend3 {
        v: usize,
        joints: [usize; 3],
        weights: [f64; 3],
    },
    /// One vertex with more influences, blended from its sparse row.
    Blend(usize),
}

impl Span {
    /// The first vertex.
    fn start(&self) -> usize {
        match *self {
            Span::Rigid { start, .. } | Span::Blend2 { start, .. } => start,
            Span::Blend3 { v, .. } | Span::Blend(v) => v,
        }
    }

    /// One past the last vertex.
    fn end(&self) -> usize {
        match *self {
            Span::Rigid { end, .. } | Span::Blend2 { end, .. } => end,
            Span::Blend3 { v, .. } | Span::Blend(v) => v + 1,
        }
    }
}

fn spans(weights: &SparseMatrix) -> Vec<Span> {
    let mut out: Vec<Span> = Vec::new();
    for v in 0..weights.nrows() {
        let (joints, w) = weights.row(v);
        match (joints, w) {
            ([j], [w]) if *w == 1.0 => match out.last_mut() {
                Some(Span::Rigid { end, joint, .. }) if *end == v && *joint == *j => *end += 1,
                _ => out.push(Span::Rigid {
                    start: v,
                    end: v + 1,
                    joint: *j,
                }),
            },
            (&[j0, j1], _) => match out.last_mut() {
                Some(Span::Blend2 { end, joints, .. }) if *end == v && *joints == [j0, j1] => {
                    *end += 1
                }
                _ => out.push(Span::Blend2 {
                    start: v,
                    end: v + 1,
                    joints: [j0, j1],
                }),
            },
            _ if joints.len() <= 3 => {
                let (mut j3, mut w3) = ([0; 3], [0.0; 3]);
                j3[..joints.len()].copy_from_slice(joints);
                w3[..w.len()].copy_from_slice(w);
                out.push(Span::Blend3 {
                    v,
                    joints: j3,
                    weights: w3,
                });
            }
            _ => out.push(Span::Blend(v)),
        }
    }
    out
}

/// The column's transforms `[12J]` as [`Columns`] (forward) and [`Rows`] (backward).
fn transforms_as<const L: usize>(t: &[f64], f: fn(&[f64]) -> [F4; L]) -> Vec<[F4; L]> {
    t.chunks_exact(12).map(f).collect()
}

/// The blended transform of vertex `v` from its sparse row, in the form `f` gives.
fn blend_sparse<const L: usize>(
    weights: &SparseMatrix,
    v: usize,
    t: &[f64],
    f: fn(&[f64]) -> [F4; L],
) -> [F4; L] {
    let (joints, w) = weights.row(v);
    let mut a = [0.0; 12];
    for (&j, &w) in joints.iter().zip(w) {
        a.iter_mut()
            .zip(&t[12 * j..12 * j + 12])
            .for_each(|(a, t)| *a += w * t);
    }
    f(&a)
}

/// Forward skinning of one column: `y_v = T_v x_v + τ` (`τ` the column's offset), handed
/// to `put(v, y_v)` in vertex order `0..V`. `AVX2`: the caller is compiled for AVX2, and
/// the rigid runs and two-influence vertices run in explicit 4-wide vectors (the same
/// operations in the same order, so the same bits; the optimiser kept the portable
/// loops' transforms in scalars).
#[inline(always)]
fn skin_col_body<const AVX2: bool>(
    weights: &SparseMatrix,
    spans: &[Span],
    clip: std::ops::Range<usize>,
    t: &[f64],
    x: &[f64],
    tau: [f64; 3],
    put: &mut impl PosedSink,
) {
    let cols = transforms_as(t, columns_of);
    let tau = [tau[0], tau[1], tau[2], 0.0];
    for span in spans {
        match *span {
            Span::Rigid { start, end, joint } => {
                let (start, end) = (start.max(clip.start), end.min(clip.end));
                let c = cols[joint];
                #[cfg(target_arch = "x86_64")]
                if AVX2 {
                    #[allow(unsafe_code, reason = "the caller's build has AVX2")]
                    // SAFETY: `AVX2` is set only in the AVX2 build (`skin_col_avx2`).
                    unsafe {
                        rigid_run_avx2(&c, &tau, x, start..end, put)
                    };
                    continue;
                }
                for (i, x) in x[3 * start..3 * end].chunks_exact(3).enumerate() {
                    put.put(start + i, apply_columns(&c, x, &tau));
                }
            }
            Span::Blend2 { start, end, joints } => {
                let vs = start.max(clip.start)..end.min(clip.end);
                #[cfg(target_arch = "x86_64")]
                if AVX2 {
                    let pair = (&cols[joints[0]], &cols[joints[1]]);
                    #[allow(unsafe_code, reason = "the caller's build has AVX2")]
                    // SAFETY: `AVX2` is set only in the AVX2 build (`skin_col_avx2`).
                    unsafe {
                        blend2_run_avx2(pair, weights, &tau, x, vs, put)
                    };
                    continue;
                }
                for v in vs {
                    let c = blend_lanes(&cols, &joints, &pair_weights(weights, v));
                    put.put(v, apply_columns(&c, &x[3 * v..3 * v + 3], &tau));
                }
            }
            Span::Blend3 { v, joints, weights } => {
                let c = blend_lanes(&cols, &joints, &weights);
                put.put(v, apply_columns(&c, &x[3 * v..3 * v + 3], &tau));
            }
            Span::Blend(v) => {
                let c = blend_sparse(weights, v, t, columns_of);
                put.put(v, apply_columns(&c, &x[3 * v..3 * v + 3], &tau));
            }
        }
    }
}

/// The posed point `A x + a_t + τ` when `needs` (a constant of the caller), else zeros.
#[inline(always)]
fn posed_point(needs: bool, c: impl FnOnce() -> Columns, xp: &[f64], tau: &F4) -> [f64; 3] {
    if needs {
        apply_columns(&c(), xp, tau)
    } else {
        [0.0; 3]
    }
}

/// Where forward skinning puts each posed point `y_v`, vertex by vertex in order `0..V`
/// (a trait rather than a closure so that it is inlined into the kernel's AVX2 build).
pub trait PosedSink {
    /// Takes `y_v`.
    fn put(&mut self, v: usize, y: [f64; 3]);
}

/// The posed points pushed into fresh storage.
impl PosedSink for ColumnWriter<'_> {
    #[inline(always)]
    fn put(&mut self, _: usize, y: [f64; 3]) {
        self.push3(y);
    }
}

/// Where backward skinning gets `∂L/∂y_v`, vertex by vertex in order `0..V`.
pub trait PosedGrad {
    /// Whether [`PosedGrad::grad`] reads the posed point `y_v` (else the kernel passes
    /// zeros and does not compute it).
    const NEEDS_POINT: bool;
    /// `∂L/∂y_v` for vertex `v` at its posed position `y_v`.
    fn grad(&mut self, v: usize, y: [f64; 3]) -> [f64; 3];
    /// `∂L/∂y` for the four vertices `v..v + 4` at their posed points `y` (zeros unless
    /// [`PosedGrad::NEEDS_POINT`]), coordinate by coordinate; by default
    /// [`PosedGrad::grad`] for each in order.
    #[inline(always)]
    #[allow(
        clippy::needless_range_loop,
        reason = "each vertex's three coordinates go to its lane"
    )]
    fn grad4(&mut self, v: usize, y: Points4) -> Points4 {
        let mut g = [[0.0; 4]; 3];
        for i in 0..4 {
            let gi = self.grad(v + i, point_of(&y, i));
            for k in 0..3 {
                g[k][i] = gi[k];
            }
        }
        g
    }
    /// [`PosedGrad::grad4`] on AVX2 vectors, for the kernels' AVX2 build: the same
    /// values (by default it is [`PosedGrad::grad4`]).
    ///
    /// # Safety
    /// The CPU must support AVX2.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn grad4_avx2(&mut self, v: usize, y: [__m256d; 3]) -> [__m256d; 3] {
        // SAFETY: `__m256d` and `[f64; 4]` have the same size and every bit pattern is
        // a valid value of both.
        unsafe {
            std::mem::transmute(self.grad4(v, std::mem::transmute::<[__m256d; 3], Points4>(y)))
        }
    }
}

/// `∂L/∂y` given as a point column `[3V]`.
pub struct GradColumn<'a>(pub &'a [f64]);

impl PosedGrad for GradColumn<'_> {
    const NEEDS_POINT: bool = false;
    #[inline(always)]
    fn grad(&mut self, v: usize, _: [f64; 3]) -> [f64; 3] {
        let g = &self.0[3 * v..3 * v + 3];
        [g[0], g[1], g[2]]
    }
    #[inline(always)]
    fn grad4(&mut self, v: usize, _: Points4) -> Points4 {
        deinterleave4(&self.0[3 * v..3 * v + 12])
    }
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn grad4_avx2(&mut self, v: usize, _: [__m256d; 3]) -> [__m256d; 3] {
        // SAFETY: the caller's contract.
        unsafe { deinterleave4_avx2(&self.0[3 * v..3 * v + 12]) }
    }
}

/// Where backward skinning puts `∂L/∂x_v`, vertex by vertex in order `0..V`.
pub trait RestGrad {
    /// Whether `∂L/∂x` is wanted at all (else it is not computed).
    const WANTED: bool;
    /// Takes `∂L/∂x_v`.
    fn put(&mut self, v: usize, d: [f64; 3]);
    /// Takes `∂L/∂x` of the four vertices `v..v + 4`, coordinate by coordinate; by
    /// default [`RestGrad::put`] for each in order.
    #[inline(always)]
    fn put4(&mut self, v: usize, d: Points4) {
        for i in 0..4 {
            self.put(v + i, point_of(&d, i));
        }
    }
    /// [`RestGrad::put4`] from AVX2 vectors (by default, it).
    ///
    /// # Safety
    /// The CPU must support AVX2.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn put4_avx2(&mut self, v: usize, d: [__m256d; 3]) {
        // SAFETY: as in `PosedGrad::grad4_avx2`.
        self.put4(v, unsafe {
            std::mem::transmute::<[__m256d; 3], Points4>(d)
        });
    }
}

/// `∂L/∂x` not wanted.
pub struct NoRestGrad;

impl RestGrad for NoRestGrad {
    const WANTED: bool = false;
    #[inline(always)]
    fn put(&mut self, _: usize, _: [f64; 3]) {}
}

/// The first gradient of the rest points: pushed into fresh storage.
impl RestGrad for ColumnWriter<'_> {
    const WANTED: bool = true;
    #[inline(always)]
    fn put(&mut self, _: usize, d: [f64; 3]) {
        self.push3(d);
    }
    #[inline(always)]
    fn put4(&mut self, _: usize, d: Points4) {
        self.push12(interleave4(&d));
    }
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn put4_avx2(&mut self, _: usize, d: [__m256d; 3]) {
        // SAFETY: the caller's contract.
        self.push12(unsafe { interleave4_avx2(d) });
    }
}

/// Added into an existing gradient column `[3V]`.
pub struct AddRestGrad<'a>(pub &'a mut [f64]);

impl RestGrad for AddRestGrad<'_> {
    const WANTED: bool = true;
    #[inline(always)]
    fn put(&mut self, v: usize, d: [f64; 3]) {
        let o = &mut self.0[3 * v..3 * v + 3];
        o[0] += d[0];
        o[1] += d[1];
        o[2] += d[2];
    }
}

/// Backward skinning of one column: takes `g_v = ∂L/∂y_v` from `gy`, puts `A_rotᵀ g_v`
/// into `dx`, adds `w_vj [g_v x_vᵀ | g_v]` into `dt` (`[12J]`), and returns `Σ_v g_v`
/// (`∂L/∂τ`).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn skin_col_backward_body<P: PosedGrad, D: RestGrad, const AVX2: bool>(
    weights: &SparseMatrix,
    spans: &[Span],
    t: &[f64],
    x: &[f64],
    tau: [f64; 3],
    gy: &mut P,
    dt: &mut [f64],
    dx: &mut D,
) -> [f64; 3] {
    let rows = transforms_as(t, rows_of);
    let cols = if P::NEEDS_POINT {
        transforms_as(t, columns_of)
    } else {
        Vec::new()
    };
    let mut sw = Sweep {
        tau: [tau[0], tau[1], tau[2], 0.0],
        acc: vec![[[0.0; 4]; 3]; 2 * rows.len()],
        nj: rows.len(),
        dtau: [0.0; 3],
        gy,
        dx,
    };
    // Which forms of a blended vertex's transform the sweep needs.
    let wanted = (P::NEEDS_POINT, D::WANTED);
    for span in spans {
        match *span {
            Span::Rigid { start, end, joint } => {
                let r = rows[joint];
                let c = if P::NEEDS_POINT {
                    cols[joint]
                } else {
                    [[0.0; 4]; 4]
                };
                // Four vertices at a time, coordinate by coordinate: lane `i` of
                // `a4[k][m]` sums `g_k·[x, 1]_m` over every fourth vertex of the run.
                let quads = (end - start) / 4;
                let vs = start..start + 4 * quads;
                #[cfg(target_arch = "x86_64")]
                // SAFETY: the caller's contract (`AVX2` only where the CPU has it).
                let a4 = if AVX2 {
                    unsafe { rigid_quads_avx2(&mut sw, vs, &c, &r, x) }
                } else {
                    rigid_quads(&mut sw, vs, &c, &r, x)
                };
                #[cfg(not(target_arch = "x86_64"))]
                let a4 = rigid_quads(&mut sw, vs, &c, &r, x);
                let mut a: Rows = [[0.0; 4]; 3];
                for (a, a4) in a.iter_mut().zip(&a4) {
                    for m in 0..4 {
                        a[m] = sum_lanes(&a4[m]);
                    }
                }
                for v in start + 4 * quads..end {
                    let xp = &x[3 * v..3 * v + 3];
                    let g = sw
                        .gy
                        .grad(v, posed_point(P::NEEDS_POINT, || c, xp, &sw.tau));
                    if D::WANTED {
                        sw.dx.put(v, rotate_back(&r, g));
                    }
                    let o = outer_rows(g, xp);
                    for (a, o) in a.iter_mut().zip(&o) {
                        for i in 0..4 {
                            a[i] += o[i];
                        }
                    }
                }
                add_scaled(&mut sw.acc[joint], 1.0, &a);
                sw.dtau.iter_mut().zip(&a).for_each(|(s, a)| *s += a[3]);
            }
            // The blended transforms are computed here, where they inline into the
            // caller's build, and only where needed (constants of the caller); handed
            // over as closures they compiled to calls into baseline (SSE2) code.
            Span::Blend2 { start, end, joints } => {
                let quads = (end - start) / 4;
                if quads > 0 {
                    let vs = start..start + 4 * quads;
                    let forms = (&cols[..], &rows[..]);
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: the caller's contract (`AVX2` only where the CPU has it).
                    let (a4, g4) = if AVX2 {
                        unsafe { blended_quads_avx2(&mut sw, weights, vs, joints, x, forms) }
                    } else {
                        blended_quads(&mut sw, weights, vs, joints, x, forms)
                    };
                    #[cfg(not(target_arch = "x86_64"))]
                    let (a4, g4) = blended_quads(&mut sw, weights, vs, joints, x, forms);
                    for (j, a4) in joints.into_iter().zip(&a4) {
                        for (acc, a4) in sw.acc[j].iter_mut().zip(a4) {
                            for m in 0..4 {
                                acc[m] += sum_lanes(&a4[m]);
                            }
                        }
                    }
                    for (s, g) in sw.dtau.iter_mut().zip(&g4) {
                        *s += sum_lanes(g);
                    }
                }
                for v in start + 4 * quads..end {
                    let w = pair_weights(weights, v);
                    let (c, r) = blend_forms(&cols, &rows, &joints, &w, wanted);
                    let influences = joints.into_iter().zip(w);
                    sw.blended(v, &x[3 * v..3 * v + 3], c, r, influences);
                }
            }
            Span::Blend3 { v, joints, weights } => {
                let (c, r) = blend_forms(&cols, &rows, &joints, &weights, wanted);
                let influences = joints.into_iter().zip(weights);
                sw.blended(v, &x[3 * v..3 * v + 3], c, r, influences);
            }
            Span::Blend(v) => {
                let (js, ws) = weights.row(v);
                let c = if wanted.0 {
                    blend_sparse(weights, v, t, columns_of)
                } else {
                    [[0.0; 4]; 4]
                };
                let r = if wanted.1 {
                    blend_sparse(weights, v, t, rows_of)
                } else {
                    [[0.0; 4]; 3]
                };
                let influences = js.iter().copied().zip(ws.iter().copied());
                sw.blended(v, &x[3 * v..3 * v + 3], c, r, influences);
            }
        }
    }
    let (acc, dtau) = (sw.acc, sw.dtau);
    let (even, odd) = acc.split_at(acc.len() / 2);
    // Row form `[R_k0, R_k1, R_k2, t_k]` back to the 12-entry layout.
    for (dt, (a, b)) in dt.chunks_exact_mut(12).zip(even.iter().zip(odd)) {
        let mut a = *a;
        add_scaled(&mut a, 1.0, b);
        for k in 0..3 {
            dt[3 * k] += a[k][0];
            dt[3 * k + 1] += a[k][1];
            dt[3 * k + 2] += a[k][2];
            dt[9 + k] += a[k][3];
        }
    }
    dtau
}

/// The running state of one column's backward skinning sweep.
struct Sweep<'a, P, D> {
    /// The column's offset `τ`, lane 3 zero.
    tau: F4,
    /// `∂L/∂T_j` per joint, in row form, in two copies summed at the end: rigid runs
    /// and even blended vertices add into `acc[j]`, odd blended vertices into
    /// `acc[nj + j]`, so that consecutive vertices on the same joints do not wait on
    /// each other's update.
    acc: Vec<Rows>,
    /// The number of joints `J`.
    nj: usize,
    /// `∂L/∂τ`.
    dtau: [f64; 3],
    gy: &'a mut P,
    dx: &'a mut D,
}

impl<P: PosedGrad, D: RestGrad> Sweep<'_, P, D> {
    /// One blended vertex `v` at rest point `xp`: its blended transform in column form
    /// `c` (zeros unless the gradient needs the posed point) and in row form `r` (zeros
    /// unless `∂L/∂x` is wanted), its `influences` `(joint, weight)`.
    #[inline(always)]
    fn blended(
        &mut self,
        v: usize,
        xp: &[f64],
        c: Columns,
        r: Rows,
        influences: impl Iterator<Item = (usize, f64)>,
    ) {
        let g = self
            .gy
            .grad(v, posed_point(P::NEEDS_POINT, || c, xp, &self.tau));
        self.dtau.iter_mut().zip(g).for_each(|(s, g)| *s += g);
        if D::WANTED {
            self.dx.put(v, rotate_back(&r, g));
        }
        let o = outer_rows(g, xp);
        let half = self.nj * (v & 1);
        for (j, w) in influences {
            add_scaled(&mut self.acc[half + j], w, &o);
        }
    }
}

/// The two-influence vertices `vs` (a multiple of four, all on the two transforms
/// `joints`) four at a time, coordinate by coordinate, from the column's transforms in
/// both forms (`forms`): the same blended transforms and posed points as
/// [`Sweep::blended`]; the transforms' and the offset's gradient come back in lanes.
#[inline(always)]
fn blended_quads<P: PosedGrad, D: RestGrad>(
    sw: &mut Sweep<'_, P, D>,
    weights: &SparseMatrix,
    vs: std::ops::Range<usize>,
    joints: [usize; 2],
    x: &[f64],
    forms: (&[Columns], &[Rows]),
) -> PairLanes {
    let [j0, j1] = joints;
    // `a4[n][k][m]`: lanes of `w_n g_k [x, 1]_m`; `g4[k]`: lanes of `g_k`.
    let mut a4 = [[[[0.0; 4]; 4]; 3]; 2];
    let mut g4 = [[0.0; 4]; 3];
    for v in vs.step_by(4) {
        let w = pair_weights4(weights, v);
        let xp = deinterleave4(&x[3 * v..3 * v + 12]);
        let y = if P::NEEDS_POINT {
            let (c0, c1) = (&forms.0[j0], &forms.0[j1]);
            let mut y = [[0.0; 4]; 3];
            for (k, y) in y.iter_mut().enumerate() {
                for i in 0..4 {
                    // As `blend_lanes` then `apply_columns`, lane by lane.
                    let c = |m: usize| w[0][i] * c0[m][k] + w[1][i] * c1[m][k];
                    y[i] = c(0) * xp[0][i] + c(1) * xp[1][i] + c(2) * xp[2][i] + c(3) + sw.tau[k];
                }
            }
            y
        } else {
            [[0.0; 4]; 3]
        };
        let g = sw.gy.grad4(v, y);
        if D::WANTED {
            let (r0, r1) = (&forms.1[j0], &forms.1[j1]);
            let mut d = [[0.0; 4]; 3];
            for (k, d) in d.iter_mut().enumerate() {
                for i in 0..4 {
                    // As `blend_lanes` then `rotate_back`, lane by lane.
                    let r = |m: usize| w[0][i] * r0[m][k] + w[1][i] * r1[m][k];
                    d[i] = r(0) * g[0][i] + r(1) * g[1][i] + r(2) * g[2][i];
                }
            }
            sw.dx.put4(v, d);
        }
        for (s, g) in g4.iter_mut().zip(&g) {
            for i in 0..4 {
                s[i] += g[i];
            }
        }
        for (a, w) in a4.iter_mut().zip(&w) {
            for (a, g) in a.iter_mut().zip(&g) {
                for i in 0..4 {
                    let wg = w[i] * g[i];
                    a[0][i] += wg * xp[0][i];
                    a[1][i] += wg * xp[1][i];
                    a[2][i] += wg * xp[2][i];
                    a[3][i] += wg;
                }
            }
        }
    }
    (a4, g4)
}

/// `g_k·[x, 1]_m` summed in lanes over a rigid run's quads: `a4[k][m][i]` sums every
/// fourth vertex of `vs` (a multiple of four vertices, on one transform: `c` its column
/// form, `r` its row form), which are posed, handed to the gradient and pushed back
/// four at a time.
#[inline(always)]
fn rigid_quads<P: PosedGrad, D: RestGrad>(
    sw: &mut Sweep<'_, P, D>,
    vs: std::ops::Range<usize>,
    c: &Columns,
    r: &Rows,
    x: &[f64],
) -> [[F4; 4]; 3] {
    let mut a4 = [[[0.0; 4]; 4]; 3];
    for v in vs.step_by(4) {
        let xp = deinterleave4(&x[3 * v..3 * v + 12]);
        let y = if P::NEEDS_POINT {
            apply_columns4(c, &xp, &sw.tau)
        } else {
            [[0.0; 4]; 3]
        };
        let g = sw.gy.grad4(v, y);
        if D::WANTED {
            sw.dx.put4(v, rotate_back4(r, &g));
        }
        for (a, g) in a4.iter_mut().zip(&g) {
            for i in 0..4 {
                a[0][i] += g[i] * xp[0][i];
                a[1][i] += g[i] * xp[1][i];
                a[2][i] += g[i] * xp[2][i];
                a[3][i] += g[i];
            }
        }
    }
    a4
}

/// [`rigid_quads`] in AVX2 vectors: the same operations in the same order, so the same
/// bits.
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn rigid_quads_avx2<P: PosedGrad, D: RestGrad>(
    sw: &mut Sweep<'_, P, D>,
    vs: std::ops::Range<usize>,
    c: &Columns,
    r: &Rows,
    x: &[f64],
) -> [[F4; 4]; 3] {
    use std::arch::x86_64::{_mm256_add_pd, _mm256_mul_pd, _mm256_setzero_pd, _mm256_storeu_pd};
    // SAFETY (these three): the caller's contract.
    let tau = unsafe { splat_avx2(&[sw.tau]) }[0];
    let cb = unsafe { splat_avx2(c) };
    let rb = unsafe { splat_avx2(r) };
    let mut a = [[_mm256_setzero_pd(); 4]; 3];
    for v in vs.step_by(4) {
        // SAFETY (this block): the caller's contract; the slice holds four points.
        let xp = unsafe { deinterleave4_avx2(&x[3 * v..3 * v + 12]) };
        let y = if P::NEEDS_POINT {
            std::array::from_fn(|k| {
                let s = _mm256_add_pd(
                    _mm256_mul_pd(cb[0][k], xp[0]),
                    _mm256_mul_pd(cb[1][k], xp[1]),
                );
                let s = _mm256_add_pd(s, _mm256_mul_pd(cb[2][k], xp[2]));
                _mm256_add_pd(_mm256_add_pd(s, cb[3][k]), tau[k])
            })
        } else {
            [_mm256_setzero_pd(); 3]
        };
        // SAFETY: the caller's contract.
        let g = unsafe { sw.gy.grad4_avx2(v, y) };
        if D::WANTED {
            let d = std::array::from_fn(|k| {
                let s = _mm256_add_pd(_mm256_mul_pd(rb[0][k], g[0]), _mm256_mul_pd(rb[1][k], g[1]));
                _mm256_add_pd(s, _mm256_mul_pd(rb[2][k], g[2]))
            });
            // SAFETY: the caller's contract.
            unsafe { sw.dx.put4_avx2(v, d) };
        }
        for (a, g) in a.iter_mut().zip(g) {
            a[0] = _mm256_add_pd(a[0], _mm256_mul_pd(g, xp[0]));
            a[1] = _mm256_add_pd(a[1], _mm256_mul_pd(g, xp[1]));
            a[2] = _mm256_add_pd(a[2], _mm256_mul_pd(g, xp[2]));
            a[3] = _mm256_add_pd(a[3], g);
        }
    }
    let mut out = [[[0.0; 4]; 4]; 3];
    for (o, a) in out.iter_mut().zip(a) {
        for (o, a) in o.iter_mut().zip(a) {
            // SAFETY: `o` is four values, the store's width.
            unsafe { _mm256_storeu_pd(o.as_mut_ptr(), a) };
        }
    }
    out
}

/// Every value of `m` broadcast to a vector, by plain loops (nested `map`s over
/// closures compiled to calls outside the AVX2 build, once per run).
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn splat_avx2<const L: usize>(m: &[F4; L]) -> [[__m256d; 4]; L] {
    use std::arch::x86_64::{_mm256_set1_pd, _mm256_setzero_pd};
    let mut out = [[_mm256_setzero_pd(); 4]; L];
    for (o, m) in out.iter_mut().zip(m) {
        for (o, &m) in o.iter_mut().zip(m) {
            *o = _mm256_set1_pd(m);
        }
    }
    out
}

/// [`blended_quads`] in AVX2 vectors: the same operations in the same order, so the
/// same bits.
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn blended_quads_avx2<P: PosedGrad, D: RestGrad>(
    sw: &mut Sweep<'_, P, D>,
    weights: &SparseMatrix,
    vs: std::ops::Range<usize>,
    joints: [usize; 2],
    x: &[f64],
    forms: (&[Columns], &[Rows]),
) -> PairLanes {
    use std::arch::x86_64::{
        _mm256_add_pd, _mm256_loadu_pd, _mm256_mul_pd, _mm256_setzero_pd, _mm256_storeu_pd,
    };
    let [j0, j1] = joints;
    // SAFETY (these four): the caller's contract.
    let tau = unsafe { splat_avx2(&[sw.tau]) }[0];
    // The column form is there only when the gradient needs the posed points.
    let (c0, c1) = if P::NEEDS_POINT {
        unsafe { (splat_avx2(&forms.0[j0]), splat_avx2(&forms.0[j1])) }
    } else {
        ([[_mm256_setzero_pd(); 4]; 4], [[_mm256_setzero_pd(); 4]; 4])
    };
    let (r0, r1) = unsafe { (splat_avx2(&forms.1[j0]), splat_avx2(&forms.1[j1])) };
    let mut a4 = [[[_mm256_setzero_pd(); 4]; 3]; 2];
    let mut g4 = [_mm256_setzero_pd(); 3];
    for v in vs.step_by(4) {
        let w = pair_weights4(weights, v);
        // SAFETY: `w` is two rows of four values, the loads' width.
        let w = unsafe {
            [
                _mm256_loadu_pd(w[0].as_ptr()),
                _mm256_loadu_pd(w[1].as_ptr()),
            ]
        };
        let blend = |m0: __m256d, m1: __m256d| {
            _mm256_add_pd(_mm256_mul_pd(w[0], m0), _mm256_mul_pd(w[1], m1))
        };
        // SAFETY (this block): the caller's contract; the slice holds four points.
        let xp = unsafe { deinterleave4_avx2(&x[3 * v..3 * v + 12]) };
        let y = if P::NEEDS_POINT {
            std::array::from_fn(|k| {
                let c = |m: usize| blend(c0[m][k], c1[m][k]);
                let s = _mm256_add_pd(_mm256_mul_pd(c(0), xp[0]), _mm256_mul_pd(c(1), xp[1]));
                let s = _mm256_add_pd(s, _mm256_mul_pd(c(2), xp[2]));
                _mm256_add_pd(_mm256_add_pd(s, c(3)), tau[k])
            })
        } else {
            [_mm256_setzero_pd(); 3]
        };
        // SAFETY: the caller's contract.
        let g = unsafe { sw.gy.grad4_avx2(v, y) };
        if D::WANTED {
            let d = std::array::from_fn(|k| {
                let r = |m: usize| blend(r0[m][k], r1[m][k]);
                let s = _mm256_add_pd(_mm256_mul_pd(r(0), g[0]), _mm256_mul_pd(r(1), g[1]));
                _mm256_add_pd(s, _mm256_mul_pd(r(2), g[2]))
            });
            // SAFETY: the caller's contract.
            unsafe { sw.dx.put4_avx2(v, d) };
        }
        for (s, g) in g4.iter_mut().zip(g) {
            *s = _mm256_add_pd(*s, g);
        }
        for (a, w) in a4.iter_mut().zip(w) {
            for (a, g) in a.iter_mut().zip(g) {
                let wg = _mm256_mul_pd(w, g);
                a[0] = _mm256_add_pd(a[0], _mm256_mul_pd(wg, xp[0]));
                a[1] = _mm256_add_pd(a[1], _mm256_mul_pd(wg, xp[1]));
                a[2] = _mm256_add_pd(a[2], _mm256_mul_pd(wg, xp[2]));
                a[3] = _mm256_add_pd(a[3], wg);
            }
        }
    }
    // Stored by plain loops: nested `map`s compiled to calls outside the AVX2 build, once
    // per run (runs are short).
    let mut out: PairLanes = ([[[[0.0; 4]; 4]; 3]; 2], [[0.0; 4]; 3]);
    for (o, a) in out.0.iter_mut().zip(&a4) {
        for (o, a) in o.iter_mut().zip(a) {
            for (o, a) in o.iter_mut().zip(a) {
                // SAFETY: `o` is four values, the store's width.
                unsafe { _mm256_storeu_pd(o.as_mut_ptr(), *a) };
            }
        }
    }
    for (o, g) in out.1.iter_mut().zip(&g4) {
        // SAFETY: as above.
        unsafe { _mm256_storeu_pd(o.as_mut_ptr(), *g) };
    }
    out
}

/// [`apply_columns`] in AVX2 vectors, the transform's columns `c` and the offset `tau`
/// in registers: the same operations in the same order, so the same bits.
///
/// # Safety
/// The CPU must support AVX2; `x` holds at least three values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
#[allow(unsafe_code, reason = "AVX2 intrinsics on the caller's values")]
unsafe fn apply_columns_avx2(c: &[__m256d; 4], x: &[f64], tau: __m256d) -> [f64; 3] {
    use std::arch::x86_64::{_mm256_add_pd, _mm256_mul_pd, _mm256_set1_pd, _mm256_storeu_pd};
    let m = |k: usize| _mm256_mul_pd(c[k], _mm256_set1_pd(x[k]));
    let y = _mm256_add_pd(_mm256_add_pd(_mm256_add_pd(m(0), m(1)), m(2)), c[3]);
    let mut o = [0.0; 4];
    // SAFETY: `o` is four values, the store's width.
    unsafe { _mm256_storeu_pd(o.as_mut_ptr(), _mm256_add_pd(y, tau)) };
    [o[0], o[1], o[2]]
}

/// A transform's columns in registers.
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
#[allow(unsafe_code, reason = "AVX2 loads of the caller's values")]
unsafe fn columns_avx2(c: &Columns) -> [__m256d; 4] {
    // SAFETY: each column is four values, the load's width.
    c.map(|c| unsafe { std::arch::x86_64::_mm256_loadu_pd(c.as_ptr()) })
}

/// The rigid run `vs` on one transform (column form `c`) posed and handed to `put`: as
/// the portable loop of [`skin_col_body`], in AVX2 vectors.
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
#[allow(unsafe_code, reason = "AVX2 intrinsics on the caller's values")]
unsafe fn rigid_run_avx2(
    c: &Columns,
    tau: &F4,
    x: &[f64],
    vs: std::ops::Range<usize>,
    put: &mut impl PosedSink,
) {
    // SAFETY (this function): the caller's contract.
    let c = unsafe { columns_avx2(c) };
    let tau = unsafe { std::arch::x86_64::_mm256_loadu_pd(tau.as_ptr()) };
    for v in vs {
        put.put(v, unsafe {
            apply_columns_avx2(&c, &x[3 * v..3 * v + 3], tau)
        });
    }
}

/// The two-influence vertices `vs` on the transforms `pair` (column form) blended by
/// their weights, posed and handed to `put`: as the portable loop of [`skin_col_body`]
/// ([`blend_lanes`] then [`apply_columns`]), in AVX2 vectors.
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
#[allow(unsafe_code, reason = "AVX2 intrinsics on the caller's values")]
unsafe fn blend2_run_avx2(
    pair: (&Columns, &Columns),
    weights: &SparseMatrix,
    tau: &F4,
    x: &[f64],
    vs: std::ops::Range<usize>,
    put: &mut impl PosedSink,
) {
    use std::arch::x86_64::{_mm256_add_pd, _mm256_mul_pd, _mm256_set1_pd};
    // SAFETY (this function): the caller's contract.
    let (c0, c1) = unsafe { (columns_avx2(pair.0), columns_avx2(pair.1)) };
    let tau = unsafe { std::arch::x86_64::_mm256_loadu_pd(tau.as_ptr()) };
    for v in vs {
        let [w0, w1] = pair_weights(weights, v).map(|w| _mm256_set1_pd(w));
        let c: [__m256d; 4] = std::array::from_fn(|m| {
            _mm256_add_pd(_mm256_mul_pd(w0, c0[m]), _mm256_mul_pd(w1, c1[m]))
        });
        put.put(v, unsafe {
            apply_columns_avx2(&c, &x[3 * v..3 * v + 3], tau)
        });
    }
}

/// [`skin_col_body`] compiled for AVX2 (four lanes per instruction instead of two).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn skin_col_avx2(
    weights: &SparseMatrix,
    spans: &[Span],
    clip: std::ops::Range<usize>,
    t: &[f64],
    x: &[f64],
    tau: [f64; 3],
    put: &mut impl PosedSink,
) {
    skin_col_body::<true>(weights, spans, clip, t, x, tau, put);
}

/// [`skin_col_backward_body`] compiled for AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments)]
fn skin_col_backward_avx2<P: PosedGrad, D: RestGrad>(
    weights: &SparseMatrix,
    spans: &[Span],
    t: &[f64],
    x: &[f64],
    tau: [f64; 3],
    gy: &mut P,
    dt: &mut [f64],
    dx: &mut D,
) -> [f64; 3] {
    // SAFETY: this build runs only where AVX2 was detected.
    unsafe { skin_col_backward_body::<P, D, true>(weights, spans, t, x, tau, gy, dt, dx) }
}

/// Whether the AVX2 builds of the kernels may run.
fn use_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Linear blend skinning one column at a time, for [`Graph::skin`] and for fused ops
/// built on it: the weights `[V, J]`, their vertex spans (rigid runs, blended vertices by
/// influence count) found once, and the kernel build (AVX2 where the CPU has it; both
/// builds give the same bits).
#[derive(Clone, Debug)]
pub struct SkinKernel {
    weights: SparseMatrix,
    spans: Arc<[Span]>,
    avx2: bool,
}

impl SkinKernel {
    /// The kernel for skinning weights `[V, J]`.
    pub fn new(weights: &SparseMatrix) -> Self {
        Self {
            weights: weights.clone(),
            spans: spans(weights).into(),
            avx2: use_avx2(),
        }
    }

    /// The same kernel with its AVX2 build off when `on` is false (it is on only where
    /// the CPU has AVX2 in any case): for tests that hold the two builds to each other.
    pub fn with_avx2(mut self, on: bool) -> Self {
        self.avx2 &= on;
        self
    }

    /// The skinning weights `[V, J]`.
    pub fn weights(&self) -> &SparseMatrix {
        &self.weights
    }

    /// Skins one column: transforms `t: [12J]`, rest points `x: [3V]`, offset `τ`;
    /// hands `y_v = Σ_j w_vj (R_j x_v + t_j) + τ` to `put` for `v` in `0..V`.
    pub fn forward(&self, t: &[f64], x: &[f64], tau: [f64; 3], put: &mut impl PosedSink) {
        self.forward_spans(&self.spans, 0..self.weights.nrows(), t, x, tau, put);
    }

    /// [`SkinKernel::forward`] for the vertices `vertices` only (in order), for a pass
    /// that needs part of the posed mesh first.
    ///
    /// # Panics
    /// If `vertices` is not within `0..V`.
    pub fn forward_range(
        &self,
        vertices: std::ops::Range<usize>,
        t: &[f64],
        x: &[f64],
        tau: [f64; 3],
        put: &mut impl PosedSink,
    ) {
        assert!(
            vertices.start <= vertices.end && vertices.end <= self.weights.nrows(),
            "SkinKernel::forward_range: {vertices:?} outside 0..{}",
            self.weights.nrows()
        );
        // Spans are in vertex order: those that hold a vertex of the range.
        let first = self.spans.partition_point(|s| s.end() <= vertices.start);
        let last = self.spans.partition_point(|s| s.start() < vertices.end);
        let spans = &self.spans[first..last.max(first)];
        self.forward_spans(spans, vertices, t, x, tau, put);
    }

    /// Forward over `spans`, rigid runs clipped to `clip`.
    fn forward_spans(
        &self,
        spans: &[Span],
        clip: std::ops::Range<usize>,
        t: &[f64],
        x: &[f64],
        tau: [f64; 3],
        put: &mut impl PosedSink,
    ) {
        #[cfg(target_arch = "x86_64")]
        if self.avx2 {
            #[allow(
                unsafe_code,
                reason = "`avx2` is true only where the CPU's AVX2 support was detected"
            )]
            // SAFETY: `use_avx2` detected AVX2, the only feature `skin_col_avx2` needs.
            unsafe {
                return skin_col_avx2(&self.weights, spans, clip, t, x, tau, put);
            }
        }
        skin_col_body::<false>(&self.weights, spans, clip, t, x, tau, put);
    }

    /// Backward of [`SkinKernel::forward`] for one column: `∂L/∂y_v` from `gy` (vertex
    /// order), `∂L/∂x_v` into `dx`, `∂L/∂t` added into `dt: [12J]`; returns `∂L/∂τ`.
    #[allow(clippy::too_many_arguments)]
    pub fn backward<P: PosedGrad, D: RestGrad>(
        &self,
        t: &[f64],
        x: &[f64],
        tau: [f64; 3],
        gy: &mut P,
        dt: &mut [f64],
        dx: &mut D,
    ) -> [f64; 3] {
        let (w, s) = (&self.weights, &self.spans);
        #[cfg(target_arch = "x86_64")]
        if self.avx2 {
            #[allow(
                unsafe_code,
                reason = "`avx2` is true only where the CPU's AVX2 support was detected"
            )]
            // SAFETY: `use_avx2` detected AVX2, the only feature the kernel needs.
            unsafe {
                return skin_col_backward_avx2(w, s, t, x, tau, gy, dt, dx);
            }
        }
        // SAFETY: the portable build asks nothing of the CPU.
        unsafe { skin_col_backward_body::<P, D, false>(w, s, t, x, tau, gy, dt, dx) }
    }
}

/// One column's [`SkinKernel::backward`] with `∂L/∂y` given as a column, for a
/// [`RestGrad`] chosen at run time (one dynamic call per column).
trait RestGradDyn {
    fn backward(
        &mut self,
        k: &SkinKernel,
        t: &[f64],
        x: &[f64],
        gy: &mut GradColumn<'_>,
        dt: &mut [f64],
    ) -> [f64; 3];
}

impl<D: RestGrad> RestGradDyn for D {
    fn backward(
        &mut self,
        k: &SkinKernel,
        t: &[f64],
        x: &[f64],
        gy: &mut GradColumn<'_>,
        dt: &mut [f64],
    ) -> [f64; 3] {
        k.backward(t, x, [0.0; 3], gy, dt, self)
    }
}

/// The offset `τ` of column `c` of `[3, N]` offsets (zero without them).
fn offset_of(tau: Option<&Tensor>, c: usize) -> [f64; 3] {
    tau.map_or([0.0; 3], |t| [t.get(0, c), t.get(1, c), t.get(2, c)])
}

pub(crate) fn skin<G: Graph + ?Sized>(
    g: &mut G,
    transforms: &G::Var,
    rest: &G::Var,
    weights: &SparseMatrix,
    translation: Option<&G::Var>,
) -> G::Var {
    let (tv, xv) = (g.value(transforms), g.value(rest));
    let (n_verts, n_joints) = (weights.nrows(), weights.ncols());
    assert_eq!(
        tv.rows(),
        12 * n_joints,
        "skin: transforms {:?} for {n_joints} joints",
        tv.shape()
    );
    assert_eq!(
        xv.shape(),
        (3 * n_verts, tv.cols()),
        "skin: rest points {:?} do not fit",
        xv.shape()
    );
    let tau = translation.map(|t| g.value(t));
    if let Some(tau) = tau {
        assert_eq!(
            tau.shape(),
            (3, tv.cols()),
            "skin: offsets {:?} are not [3, {}]",
            tau.shape(),
            tv.cols()
        );
    }
    let kernel = SkinKernel::new(weights);
    let out = Tensor::from_par_columns_push(xv.rows(), xv.cols(), |c, o| {
        kernel.forward(tv.col(c), xv.col(c), offset_of(tau, c), o);
    });
    let inputs: Vec<&G::Var> = [Some(transforms), Some(rest), translation]
        .into_iter()
        .flatten()
        .collect();
    g.record(out, &inputs, |v| {
        let (transforms, rest, translation) = (v[0], v[1], v.get(2).copied());
        Box::new(move |ctx| {
            let (tv, xv, gy) = (ctx.value(transforms), ctx.value(rest), ctx.grad_output());
            let (nv, nj, n) = (kernel.weights.nrows(), kernel.weights.ncols(), tv.cols());
            if nv == 0 || nj == 0 {
                return;
            }
            let mut d_t = vec![0.0; 12 * nj * n];
            let mut d_tau = vec![0.0; 3 * n];
            // Column `c`'s backward into `dx`, its `dt` and `dtau` (the offset does not
            // change the gradients: it is passed as zero).
            let column = |c: usize, dt: &mut [f64], dtau: &mut [f64], dx: &mut dyn RestGradDyn| {
                let (t, x, g) = (tv.col(c), xv.col(c), &mut GradColumn(gy.col(c)));
                let s = dx.backward(&kernel, t, x, g, dt);
                dtau.copy_from_slice(&s);
            };
            if ctx.wants(rest) && !ctx.has_grad(rest) {
                // The first gradient of the rest points, pushed into fresh storage.
                let items: Vec<(&mut [f64], &mut [f64])> =
                    d_t.chunks_mut(12 * nj).zip(d_tau.chunks_mut(3)).collect();
                let dx = Tensor::from_par_columns_push_with(3 * nv, items, |c, (dt, dtau), d| {
                    column(c, dt, dtau, d);
                });
                ctx.accumulate(rest, dx);
            } else if ctx.wants(rest) {
                let (dx, _) = ctx.grad_mut(rest);
                d_t.par_chunks_mut(12 * nj)
                    .zip(d_tau.par_chunks_mut(3))
                    .zip(dx.as_mut_slice().par_chunks_mut(3 * nv))
                    .enumerate()
                    .for_each(|(c, ((dt, dtau), dx))| column(c, dt, dtau, &mut AddRestGrad(dx)));
            } else {
                d_t.par_chunks_mut(12 * nj)
                    .zip(d_tau.par_chunks_mut(3))
                    .enumerate()
                    .for_each(|(c, (dt, dtau))| column(c, dt, dtau, &mut NoRestGrad));
            }
            if ctx.wants(transforms) {
                ctx.accumulate(transforms, Tensor::from_vec(12 * nj, n, d_t));
            }
            if let Some(tr) = translation
                && ctx.wants(tr)
            {
                ctx.accumulate(tr, Tensor::from_vec(3, n, d_tau));
            }
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gradcheck::random_tensor;

    /// Weights `[V, 5]` with every span kind: rigid runs on two joints, then vertices
    /// with 2, 3 and 4 influences and one with a single influence of weight 0.5, then a
    /// run of six vertices on the same two joints and a rigid run of five (so that the
    /// kernels' four-vertex steps run, with the vertices left over).
    fn mixed_weights() -> SparseMatrix {
        let mut trip = Vec::new();
        for v in 0..7 {
            trip.push((v, 1 + v / 4, 1.0));
        }
        let blended: [&[(usize, f64)]; 4] = [
            &[(0, 0.25), (2, 0.75)],
            &[(1, 0.5), (3, 0.3), (4, 0.2)],
            &[(0, 0.1), (1, 0.2), (2, 0.3), (4, 0.4)],
            &[(3, 0.5)],
        ];
        for (i, row) in blended.iter().enumerate() {
            for &(j, w) in row.iter() {
                trip.push((7 + i, j, w));
            }
        }
        for i in 0..6 {
            let w = 0.1 + 0.13 * i as f64;
            trip.extend([(11 + i, 1, w), (11 + i, 3, 1.0 - w)]);
        }
        for v in 17..22 {
            trip.push((v, 4, 1.0));
        }
        SparseMatrix::from_triplets(22, 5, &trip).expect("weights")
    }

    /// `∂L/∂y = y` (the loss `½‖y‖²`), recording the points it is given.
    struct SquaredNorm(Vec<[f64; 3]>);

    impl PosedGrad for SquaredNorm {
        const NEEDS_POINT: bool = true;
        fn grad(&mut self, v: usize, y: [f64; 3]) -> [f64; 3] {
            assert_eq!(v, self.0.len(), "vertices arrive in order");
            self.0.push(y);
            y
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_avx2_kernels_give_the_portable_bits() {
        if !use_avx2() {
            return;
        }
        let w = mixed_weights();
        let (t, x, gy) = (
            random_tensor(60, 1, 1),
            random_tensor(66, 1, 2),
            random_tensor(66, 1, 3),
        );
        let tau = [0.3, -0.2, 0.7];
        let kernel = |avx2: bool| SkinKernel {
            avx2,
            ..SkinKernel::new(&w)
        };
        let forward = |avx2: bool| {
            Tensor::from_par_columns_push(66, 1, |_, o| {
                kernel(avx2).forward(t.col(0), x.col(0), tau, o)
            })
        };
        assert_eq!(forward(true), forward(false));
        // Backward with the gradient as a column, and from the posed point.
        let backward = |avx2: bool| {
            let k = kernel(avx2);
            let mut dt = vec![0.5; 60];
            let mut dtau = [[0.0; 3]];
            let items: Vec<(&mut [f64], &mut [f64; 3])> = vec![(&mut dt, &mut dtau[0])];
            let dx = Tensor::from_par_columns_push_with(66, items, |_, (dt, dtau), d| {
                let g = &mut GradColumn(gy.col(0));
                *dtau = k.backward(t.col(0), x.col(0), tau, g, dt, d);
            });
            let mut added = vec![1.0; 66];
            let mut dt2 = vec![0.0; 60];
            let mut from_point = SquaredNorm(Vec::new());
            let d = &mut AddRestGrad(&mut added);
            k.backward(t.col(0), x.col(0), tau, &mut from_point, &mut dt2, d);
            (dt, dtau, dx, added, dt2, from_point.0)
        };
        let (a, b) = (backward(true), backward(false));
        assert_eq!(a.0, b.0);
        assert_eq!(a.1, b.1);
        assert_eq!(a.2, b.2);
        assert_eq!(a.3, b.3);
        assert_eq!(a.4, b.4);
        assert_eq!(a.5, b.5);
        // The points the kernel hands to the gradient are the forward pass's.
        let posed = forward(false);
        for (v, y) in a.5.iter().enumerate() {
            assert_eq!(y, &posed.as_slice()[3 * v..3 * v + 3]);
        }
        // `∂L/∂y` from the points equals it given as their column; pushed equals added
        // less what it was added to.
        let k = kernel(false);
        let mut dt = vec![0.0; 60];
        let pushed = Tensor::from_par_columns_push_with(66, vec![&mut dt], |_, dt, d| {
            let g = &mut GradColumn(posed.col(0));
            k.backward(t.col(0), x.col(0), tau, g, dt, d);
        });
        assert_eq!(dt, a.4);
        for (p, s) in pushed.as_slice().iter().zip(&a.3) {
            assert!((p + 1.0 - s).abs() < 1e-12, "{p} vs {s}");
        }
    }

    /// Records the points handed to it.
    struct Points(Vec<(usize, [f64; 3])>);

    impl PosedSink for Points {
        fn put(&mut self, v: usize, y: [f64; 3]) {
            self.0.push((v, y));
        }
    }

    /// Every range of vertices, inside rigid runs, across span boundaries and empty, in
    /// both builds: the range's vertices in order, with the points of the whole forward.
    #[test]
    fn forward_over_a_range_gives_that_range_of_the_whole() {
        let w = mixed_weights();
        let (t, x) = (random_tensor(60, 1, 1), random_tensor(66, 1, 2));
        let tau = [0.3, -0.2, 0.7];
        for avx2 in [false, use_avx2()] {
            let kernel = SkinKernel {
                avx2,
                ..SkinKernel::new(&w)
            };
            let mut whole = Points(Vec::new());
            kernel.forward(t.col(0), x.col(0), tau, &mut whole);
            for start in 0..=22 {
                for end in start..=22 {
                    let mut part = Points(Vec::new());
                    kernel.forward_range(start..end, t.col(0), x.col(0), tau, &mut part);
                    assert_eq!(part.0, whole.0[start..end], "{start}..{end}, avx2 {avx2}");
                }
            }
        }
    }

    /// The posed points' gradient `∂L/∂y = y` (`L = ½Σ‖y‖²`) through the kernel's
    /// backward, against the formulas vertex by vertex with each vertex's blended
    /// transform `T_v = Σ_j w_vj T_j`: `∂L/∂x_v = R_vᵀ g_v`, `∂L/∂T_j = Σ_v w_vj [g_v x_vᵀ |
    /// g_v]`, `∂L/∂τ = Σ_v g_v`; in both builds, over the mixed weights (whose runs take
    /// the four-vertex steps) and over every prefix of them.
    #[test]
    fn backward_equals_the_blended_transform_formulas() {
        let w = mixed_weights();
        let (t, x) = (random_tensor(60, 1, 4), random_tensor(66, 1, 5));
        let tau = [0.3, -0.2, 0.7];
        for nv in [1, 4, 5, 11, 14, 15, 16, 17, 20, 21, 22] {
            let mut trip = Vec::new();
            for v in 0..nv {
                let (j, ws) = w.row(v);
                trip.extend(j.iter().zip(ws).map(|(&j, &a)| (v, j, a)));
            }
            let w = SparseMatrix::from_triplets(nv, 5, &trip).expect("weights");
            let (t, x) = (t.col(0), &x.col(0)[..3 * nv]);
            let mut dt = vec![0.0; 60];
            let (mut dx, mut dtau) = (vec![0.0; 3 * nv], [0.0; 3]);
            for v in 0..nv {
                let mut tv = [0.0; 12];
                let (js, ws) = w.row(v);
                for (&j, &a) in js.iter().zip(ws) {
                    tv.iter_mut()
                        .zip(&t[12 * j..])
                        .for_each(|(s, t)| *s += a * t);
                }
                let xv = &x[3 * v..3 * v + 3];
                let y: [f64; 3] = std::array::from_fn(|k| {
                    (0..3).map(|m| tv[3 * k + m] * xv[m]).sum::<f64>() + tv[9 + k] + tau[k]
                });
                for m in 0..3 {
                    dx[3 * v + m] = (0..3).map(|k| tv[3 * k + m] * y[k]).sum();
                }
                for (&j, &a) in js.iter().zip(ws) {
                    for k in 0..3 {
                        for m in 0..3 {
                            dt[12 * j + 3 * k + m] += a * y[k] * xv[m];
                        }
                        dt[12 * j + 9 + k] += a * y[k];
                    }
                }
                (0..3).for_each(|k| dtau[k] += y[k]);
            }
            for avx2 in [false, use_avx2()] {
                let k = SkinKernel {
                    avx2,
                    ..SkinKernel::new(&w)
                };
                let mut got_dt = vec![0.0; 60];
                let mut added = vec![0.0; 3 * nv];
                let mut g = SquaredNorm(Vec::new());
                let got_tau =
                    k.backward(t, x, tau, &mut g, &mut got_dt, &mut AddRestGrad(&mut added));
                let case = format!("{nv} vertices, avx2 {avx2}");
                for (name, a, b) in [
                    ("transforms", &got_dt[..], &dt[..]),
                    ("rest points", &added[..], &dx[..]),
                    ("offset", &got_tau[..], &dtau[..]),
                ] {
                    for (i, (a, b)) in a.iter().zip(b).enumerate() {
                        assert!(
                            (a - b).abs() <= 1e-12 * (1.0 + b.abs()),
                            "{case}: {name} {i}: {a} vs {b}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn every_span_kind_appears_in_the_mixed_weights() {
        let order = spans(&mixed_weights());
        let kinds: Vec<&str> = order
            .iter()
            .map(|s| match s {
                Span::Rigid { .. } => "rigid",
                Span::Blend2 { .. } => "blend2",
                Span::Blend3 { .. } => "blend3",
                Span::Blend(_) => "blend",
            })
            .collect();
        assert_eq!(
            kinds,
            [
                "rigid", "rigid", "blend2", "blend3", "blend", "blend3", "blend2", "rigid"
            ]
        );
    }
}
