//! Rotations, rigid-transform chains and linear blend skinning, batched over columns
//! (one column = one pose / one scan).
//!
//! **Euler convention** (the one place it is stated): angles `(a, b, c)` in radians give
//! `R = Rx(a)·Ry(b)·Rz(c)`, applied to column vectors (`x' = R x`): intrinsic rotations
//! about X, then the new Y, then the new Z. Equivalently extrinsic Z, then Y, then X.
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

use rayon::prelude::*;

use crate::ops::sparse::SparseMatrix;
use crate::{Graph, Tensor};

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

/// `Σ_j w_vj T_j` for vertex `v` (12 entries) from one column of transforms.
fn blend(weights: &SparseMatrix, v: usize, transforms: &[f64]) -> [f64; 12] {
    let (joints, w) = weights.row(v);
    let mut a = [0.0; 12];
    for (&j, &w) in joints.iter().zip(w) {
        a.iter_mut()
            .zip(&transforms[12 * j..12 * j + 12])
            .for_each(|(a, t)| *a += w * t);
    }
    a
}

/// The vertices in skinning order: maximal runs of consecutive vertices moved rigidly by
/// one transform (a single influence of weight 1: most vertices of a face rig, whose
/// loops then keep that transform and its gradient in registers), and blended vertices.
#[derive(Clone, Copy, Debug)]
enum Span {
    /// Vertices `start..end`, all with weight 1 on transform `joint`.
    Rigid {
        start: usize,
        end: usize,
        joint: usize,
    },
    /// One vertex with up to three influences (unused ones have weight 0), blended
    /// without reading the sparse row.
    Blend3 {
        v: usize,
        joints: [usize; 3],
        weights: [f64; 3],
    },
    /// One vertex with more influences, blended from its sparse row.
    Blend(usize),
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

/// `y = A x + a_t + τ` for the 12-entry transform `a`.
#[inline(always)]
fn apply_transform(a: &[f64; 12], x: &[f64], tau: [f64; 3], o: &mut [f64]) {
    o[0] = a[0] * x[0] + a[1] * x[1] + a[2] * x[2] + a[9] + tau[0];
    o[1] = a[3] * x[0] + a[4] * x[1] + a[5] * x[2] + a[10] + tau[1];
    o[2] = a[6] * x[0] + a[7] * x[1] + a[8] * x[2] + a[11] + tau[2];
}

/// `d += A_rotᵀ g`.
#[inline(always)]
fn add_rotated_back(a: &[f64; 12], g: [f64; 3], d: &mut [f64]) {
    d[0] += a[0] * g[0] + a[3] * g[1] + a[6] * g[2];
    d[1] += a[1] * g[0] + a[4] * g[1] + a[7] * g[2];
    d[2] += a[2] * g[0] + a[5] * g[1] + a[8] * g[2];
}

/// `Σ_k w_k T_{j_k}` over three influences.
#[inline(always)]
fn blend3(t: &[f64], joints: &[usize; 3], weights: &[f64; 3]) -> [f64; 12] {
    let (t0, t1, t2) = (
        &t[12 * joints[0]..12 * joints[0] + 12],
        &t[12 * joints[1]..12 * joints[1] + 12],
        &t[12 * joints[2]..12 * joints[2] + 12],
    );
    let mut a = [0.0; 12];
    for i in 0..12 {
        a[i] = weights[0] * t0[i] + weights[1] * t1[i] + weights[2] * t2[i];
    }
    a
}

/// Adds `w_k [g xᵀ | g]` into the gradients of three influences.
#[inline(always)]
fn add_blend3_backward(
    dt: &mut [f64],
    joints: &[usize; 3],
    weights: &[f64; 3],
    g: [f64; 3],
    x: &[f64],
) {
    let mut outer = [0.0; 12];
    for r in 0..3 {
        outer[3 * r] = g[r] * x[0];
        outer[3 * r + 1] = g[r] * x[1];
        outer[3 * r + 2] = g[r] * x[2];
        outer[9 + r] = g[r];
    }
    for (&j, &w) in joints.iter().zip(weights) {
        dt[12 * j..12 * j + 12]
            .iter_mut()
            .zip(outer)
            .for_each(|(d, o)| *d += w * o);
    }
}

fn transform_of(t: &[f64], j: usize) -> [f64; 12] {
    let mut a = [0.0; 12];
    a.copy_from_slice(&t[12 * j..12 * j + 12]);
    a
}

/// Forward skinning of one column: `y_v = T_v x_v + τ` (`τ` the column's offset).
fn skin_col(
    weights: &SparseMatrix,
    spans: &[Span],
    t: &[f64],
    x: &[f64],
    tau: [f64; 3],
    out: &mut [f64],
) {
    for span in spans {
        match *span {
            Span::Rigid { start, end, joint } => {
                let a = transform_of(t, joint);
                let (xs, os) = (&x[3 * start..3 * end], &mut out[3 * start..3 * end]);
                for (o, x) in os.chunks_exact_mut(3).zip(xs.chunks_exact(3)) {
                    apply_transform(&a, x, tau, o);
                }
            }
            Span::Blend3 { v, joints, weights } => {
                let a = blend3(t, &joints, &weights);
                apply_transform(&a, &x[3 * v..3 * v + 3], tau, &mut out[3 * v..3 * v + 3]);
            }
            Span::Blend(v) => {
                let a = blend(weights, v, t);
                apply_transform(&a, &x[3 * v..3 * v + 3], tau, &mut out[3 * v..3 * v + 3]);
            }
        }
    }
}

/// Backward skinning of one column for `gy = ∂L/∂y`: adds `A_rotᵀ g_v` into `dx` (when
/// wanted), `w_vj [g_v x_vᵀ | g_v]` into `dt`, and returns `Σ_v g_v` (`∂L/∂τ`).
fn skin_col_backward(
    weights: &SparseMatrix,
    spans: &[Span],
    t: &[f64],
    x: &[f64],
    gy: &[f64],
    dt: &mut [f64],
    mut dx: Option<&mut [f64]>,
) -> [f64; 3] {
    let mut dtau = [0.0; 3];
    for span in spans {
        match *span {
            Span::Rigid { start, end, joint } => {
                let a = transform_of(t, joint);
                let mut acc = [0.0; 12];
                let (xs, gs) = (&x[3 * start..3 * end], &gy[3 * start..3 * end]);
                for (i, (xp, gp)) in xs.chunks_exact(3).zip(gs.chunks_exact(3)).enumerate() {
                    let g = [gp[0], gp[1], gp[2]];
                    if let Some(dx) = dx.as_deref_mut() {
                        let v = 3 * (start + i);
                        add_rotated_back(&a, g, &mut dx[v..v + 3]);
                    }
                    for r in 0..3 {
                        acc[3 * r] += g[r] * xp[0];
                        acc[3 * r + 1] += g[r] * xp[1];
                        acc[3 * r + 2] += g[r] * xp[2];
                        acc[9 + r] += g[r];
                    }
                }
                dt[12 * joint..12 * joint + 12]
                    .iter_mut()
                    .zip(acc)
                    .for_each(|(d, a)| *d += a);
                dtau.iter_mut().zip(&acc[9..]).for_each(|(s, a)| *s += a);
            }
            Span::Blend3 { v, joints, weights } => {
                let (xp, gp) = (&x[3 * v..3 * v + 3], &gy[3 * v..3 * v + 3]);
                let g = [gp[0], gp[1], gp[2]];
                dtau.iter_mut().zip(g).for_each(|(s, g)| *s += g);
                if let Some(dx) = dx.as_deref_mut() {
                    let a = blend3(t, &joints, &weights);
                    add_rotated_back(&a, g, &mut dx[3 * v..3 * v + 3]);
                }
                add_blend3_backward(dt, &joints, &weights, g, xp);
            }
            Span::Blend(v) => {
                let (xp, gp) = (&x[3 * v..3 * v + 3], &gy[3 * v..3 * v + 3]);
                let g = [gp[0], gp[1], gp[2]];
                dtau.iter_mut().zip(g).for_each(|(s, g)| *s += g);
                if let Some(dx) = dx.as_deref_mut() {
                    let a = blend(weights, v, t);
                    add_rotated_back(&a, g, &mut dx[3 * v..3 * v + 3]);
                }
                let (joints, w) = weights.row(v);
                for (&j, &w) in joints.iter().zip(w) {
                    let dtj = &mut dt[12 * j..12 * j + 12];
                    for r in 0..3 {
                        let wg = w * g[r];
                        dtj[3 * r] += wg * xp[0];
                        dtj[3 * r + 1] += wg * xp[1];
                        dtj[3 * r + 2] += wg * xp[2];
                        dtj[9 + r] += wg;
                    }
                }
            }
        }
    }
    dtau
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
    let offset = |c: usize| tau.map_or([0.0; 3], |t| [t.get(0, c), t.get(1, c), t.get(2, c)]);
    let order = spans(weights);
    let out = Tensor::from_par_columns_mut(xv.rows(), xv.cols(), |c, o| {
        skin_col(weights, &order, tv.col(c), xv.col(c), offset(c), o);
    });
    let inputs: Vec<&G::Var> = [Some(transforms), Some(rest), translation]
        .into_iter()
        .flatten()
        .collect();
    g.record(out, &inputs, |v| {
        let (transforms, rest, translation) = (v[0], v[1], v.get(2).copied());
        let weights = weights.clone();
        Box::new(move |ctx| {
            let (tv, xv, gy) = (ctx.value(transforms), ctx.value(rest), ctx.grad_output());
            let (nv, nj, n) = (weights.nrows(), weights.ncols(), tv.cols());
            if nv == 0 || nj == 0 {
                return;
            }
            let mut d_t = vec![0.0; 12 * nj * n];
            let mut d_tau = vec![0.0; 3 * n];
            let column = |c: usize, dt: &mut [f64], dtau: &mut [f64], dx: Option<&mut [f64]>| {
                let s =
                    skin_col_backward(&weights, &order, tv.col(c), xv.col(c), gy.col(c), dt, dx);
                dtau.copy_from_slice(&s);
            };
            let per_column = d_t.par_chunks_mut(12 * nj).zip(d_tau.par_chunks_mut(3));
            if ctx.wants(rest) && !ctx.has_grad(rest) {
                // The first gradient of the rest points: each column zeroed in cache by
                // the thread that fills it.
                let items: Vec<(&mut [f64], &mut [f64])> =
                    d_t.chunks_mut(12 * nj).zip(d_tau.chunks_mut(3)).collect();
                let dx = Tensor::from_par_columns_with(3 * nv, items, |c, (dt, dtau), dx| {
                    column(c, dt, dtau, Some(dx));
                });
                ctx.accumulate(rest, dx);
            } else if ctx.wants(rest) {
                let (dx, _) = ctx.grad_mut(rest);
                per_column
                    .zip(dx.as_mut_slice().par_chunks_mut(3 * nv))
                    .enumerate()
                    .for_each(|(c, ((dt, dtau), dx))| column(c, dt, dtau, Some(dx)));
            } else {
                per_column
                    .enumerate()
                    .for_each(|(c, (dt, dtau))| column(c, dt, dtau, None));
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
