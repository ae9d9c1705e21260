//! The initialisation, and why: the lifted loss is non-convex in pose, and Adam from zero
//! would spend hundreds of full-batch steps only finding each scan's head rotation. The
//! closed-form steps below land next to the optimum, so Adam only refines.
//!
//! Each round, per scan: (1) rigid alignment per joint by Kabsch on the vertices that
//! joint dominates (skin weight > 0.9): the neck first, whose motion `x ↦ R x + T` gives
//! the neck angles and `τ = T − (t − R t)` (rotation about the neck joint `t`); then the
//! jaw and the eyes in the neck's frame. The source shape is the current rest estimate
//! `V̄0 + Φα + Ψβ` (the template in round one). (2) Un-posing: each vertex through the
//! inverse of its blended transform `Σ_i w_vi G_i`. Then, over all scans: (3) the
//! principal components of the un-posed residuals `r = x − V̄0 − Ψβ` (uncentred, since the
//! model has no mean term: this alone is close to clean PCA), and (4) `[α; β]` by least
//! squares against `[Φ Ψ]`, `β` clamped to `[0, 1]`, then `α` again for the clamped `β`.

use crate::FitError;
use crate::linalg::{a_b, lstsq, pca};
use crate::problem::{N_POSE, Params, Problem};
use facefit_autodiff::Tensor;
use facefit_model::rig::{fit_rigid, matrix_to_euler};
use facefit_model::skeleton::{JOINT_PARENTS, N_JOINTS, euler_to_matrix, rigid_transforms};
use faer::Mat;
use rayon::prelude::*;

/// Pose of one scan from the rigid alignments: `(γ [J][3], τ)`.
fn align(problem: &Problem, dominated: &[Vec<usize>], rest: &[[f64; 3]], joints: &[[f64; 3]; N_JOINTS], scan: &[[f64; 3]]) -> ([[f64; 3]; N_JOINTS], [f64; 3]) {
    let limits = &problem.model.skeleton.limits;
    let clamp = |j: usize, e: [f64; 3]| std::array::from_fn(|a| e[a].clamp(limits[j][a][0], limits[j][a][1]));
    let mut pose = [[0.0; 3]; N_JOINTS];
    let mut tau = [0.0; 3];
    let pick = |pts: &[[f64; 3]], idx: &[usize]| idx.iter().map(|&i| pts[i]).collect::<Vec<_>>();
    if dominated[0].len() >= 3 {
        let f = fit_rigid(&pick(rest, &dominated[0]), &pick(scan, &dominated[0]));
        pose[0] = clamp(0, matrix_to_euler(&f.rotation));
    }
    // τ from the (clamped) neck rotation about its joint: T = τ + t − R t; estimate T as
    // the mean offset over the neck's vertices.
    let r = euler_to_matrix(pose[0]);
    let t = joints[0];
    let rt = mat_vec(&r, t);
    let idx = &dominated[0];
    if !idx.is_empty() {
        for &i in idx {
            let y = mat_vec(&r, rest[i]);
            for c in 0..3 {
                tau[c] += scan[i][c] - y[c] - (t[c] - rt[c]);
            }
        }
        tau = tau.map(|x| x / idx.len() as f64);
    }
    // Children in the parent's (neck's) frame: q = Rᵀ(x − τ − (t − R t)).
    for j in 1..N_JOINTS {
        debug_assert_eq!(JOINT_PARENTS[j], Some(0));
        let idx = &dominated[j];
        if idx.len() < 3 {
            continue;
        }
        let q: Vec<[f64; 3]> = idx
            .iter()
            .map(|&i| {
                let d: [f64; 3] = std::array::from_fn(|c| scan[i][c] - tau[c] - (t[c] - rt[c]));
                mat_t_vec(&r, d)
            })
            .collect();
        let f = fit_rigid(&pick(rest, idx), &q);
        pose[j] = clamp(j, matrix_to_euler(&f.rotation));
    }
    (pose, tau)
}

fn mat_vec(m: &[[f64; 3]; 3], x: [f64; 3]) -> [f64; 3] {
    std::array::from_fn(|i| m[i][0] * x[0] + m[i][1] * x[1] + m[i][2] * x[2])
}
fn mat_t_vec(m: &[[f64; 3]; 3], x: [f64; 3]) -> [f64; 3] {
    std::array::from_fn(|i| m[0][i] * x[0] + m[1][i] * x[1] + m[2][i] * x[2])
}

fn solve3(a: [[f64; 3]; 3], b: [f64; 3]) -> [f64; 3] {
    let det = a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1]) - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
        + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0]);
    let col = |k: usize| {
        let mut m = a;
        for i in 0..3 {
            m[i][k] = b[i];
        }
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    [col(0) / det, col(1) / det, col(2) / det]
}

/// Initial parameters with `k` identity components (module docs); `rounds ≥ 1`.
pub fn initialise(problem: &Problem, k: usize, rounds: usize) -> Result<Params, FitError> {
    let m = &problem.model;
    let (nv, n, e) = (m.n_vertices(), problem.n_scans(), m.n_expressions());
    let dominated: Vec<Vec<usize>> = (0..N_JOINTS)
        .map(|j| (0..nv).filter(|&v| m.skin_weights[v][j + 1] > 0.9).collect())
        .collect();
    let scans: Vec<Vec<[f64; 3]>> = (0..n)
        .map(|c| problem.scans.col(c).chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect())
        .collect();
    let psi = problem.expression_basis.as_mat();
    let mut phi = Mat::<f64>::zeros(3 * nv, k);
    let mut alpha = Mat::<f64>::zeros(k, n);
    let mut beta = Mat::<f64>::zeros(e, n);
    let mut pose = vec![[[0.0; 3]; N_JOINTS]; n];
    let mut tau = vec![[0.0; 3]; n];
    for _ in 0..rounds.max(1) {
        let identity = a_b(phi.as_ref(), alpha.as_ref());
        let expr = a_b(psi, beta.as_ref());
        let residuals: Vec<Vec<f64>> = (0..n)
            .into_par_iter()
            .map(|s| {
                let ident: Vec<[f64; 3]> = (0..nv).map(|v| std::array::from_fn(|c| m.template[v][c] + identity[(3 * v + c, s)])).collect();
                let rest: Vec<[f64; 3]> = (0..nv).map(|v| std::array::from_fn(|c| ident[v][c] + expr[(3 * v + c, s)])).collect();
                let joints = m.skeleton.joint_positions(&ident);
                let (g, t) = align(problem, &dominated, &rest, &joints, &scans[s]);
                let frames = rigid_transforms(&g, &joints);
                let mut r = vec![0.0; 3 * nv];
                for v in 0..nv {
                    let w = &m.skin_weights[v];
                    let mut a = [[0.0; 3]; 3];
                    let mut b = t;
                    for (i, f) in frames.iter().enumerate() {
                        if w[i] != 0.0 {
                            for (row, arow) in a.iter_mut().enumerate() {
                                for (col, x) in arow.iter_mut().enumerate() {
                                    *x += w[i] * f.rotation[row][col];
                                }
                                b[row] += w[i] * f.translation[row];
                            }
                        }
                    }
                    let y: [f64; 3] = std::array::from_fn(|c| scans[s][v][c] - b[c]);
                    let x = solve3(a, y);
                    for c in 0..3 {
                        r[3 * v + c] = x[c] - m.template[v][c];
                    }
                }
                (g, t, r)
            })
            .map(|(g, t, r)| {
                let mut out = r;
                out.extend(g.iter().flatten());
                out.extend(t);
                out
            })
            .collect();
        let r = Mat::from_fn(3 * nv, n, |i, j| residuals[j][i]);
        for s in 0..n {
            let tail = &residuals[s][3 * nv..];
            pose[s] = std::array::from_fn(|j| std::array::from_fn(|a| tail[3 * j + a]));
            tau[s] = [tail[N_POSE], tail[N_POSE + 1], tail[N_POSE + 2]];
        }
        // Two alternations of PCA and expression least squares on the un-posed residuals.
        for _ in 0..2 {
            let expr = a_b(psi, beta.as_ref());
            let x = Mat::from_fn(3 * nv, n, |i, j| r[(i, j)] - expr[(i, j)]);
            let (p, _) = pca(x.as_ref(), k)?;
            phi = p;
            let both = Mat::from_fn(3 * nv, k + e, |i, j| if j < k { phi[(i, j)] } else { psi[(i, j - k)] });
            let c = lstsq(both.as_ref(), r.as_ref(), 1e-6)?;
            beta = Mat::from_fn(e, n, |i, j| c[(k + i, j)].clamp(0.0, 1.0));
            let expr = a_b(psi, beta.as_ref());
            let x = Mat::from_fn(3 * nv, n, |i, j| r[(i, j)] - expr[(i, j)]);
            alpha = lstsq(phi.as_ref(), x.as_ref(), 1e-6)?;
        }
    }
    Ok(Params {
        basis: Tensor::from_mat(phi.as_ref()),
        identity: Tensor::from_mat(alpha.as_ref()),
        expression: Tensor::from_mat(beta.as_ref()),
        pose: Tensor::from_fn(N_POSE, n, |r, c| pose[c][r / 3][r % 3]),
        translation: Tensor::from_fn(3, n, |r, c| tau[c][r]),
    })
}

/// Initial per-scan parameters for a fixed basis `Φ` (per-scan fitting): the same rounds
/// with step (3) skipped.
pub fn initialise_fixed(problem: &Problem, basis: &Tensor, rounds: usize) -> Result<Params, FitError> {
    let m = &problem.model;
    let (nv, n, e) = (m.n_vertices(), problem.n_scans(), m.n_expressions());
    let k = basis.cols();
    let phi = basis.as_mat();
    let dominated: Vec<Vec<usize>> = (0..N_JOINTS)
        .map(|j| (0..nv).filter(|&v| m.skin_weights[v][j + 1] > 0.9).collect())
        .collect();
    let psi = problem.expression_basis.as_mat();
    let mut alpha = Mat::<f64>::zeros(k, n);
    let mut beta = Mat::<f64>::zeros(e, n);
    let mut out = (vec![[[0.0; 3]; N_JOINTS]; n], vec![[0.0; 3]; n]);
    for _ in 0..rounds.max(1) {
        let identity = a_b(phi, alpha.as_ref());
        let expr = a_b(psi, beta.as_ref());
        let res: Vec<_> = (0..n)
            .into_par_iter()
            .map(|s| {
                let scan: Vec<[f64; 3]> = problem.scans.col(s).chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect();
                let ident: Vec<[f64; 3]> = (0..nv).map(|v| std::array::from_fn(|c| m.template[v][c] + identity[(3 * v + c, s)])).collect();
                let rest: Vec<[f64; 3]> = (0..nv).map(|v| std::array::from_fn(|c| ident[v][c] + expr[(3 * v + c, s)])).collect();
                let joints = m.skeleton.joint_positions(&ident);
                let (g, t) = align(problem, &dominated, &rest, &joints, &scan);
                let frames = rigid_transforms(&g, &joints);
                let mut r = vec![0.0; 3 * nv];
                for v in 0..nv {
                    let w = &m.skin_weights[v];
                    let mut a = [[0.0; 3]; 3];
                    let mut b = t;
                    for (i, f) in frames.iter().enumerate() {
                        if w[i] != 0.0 {
                            for row in 0..3 {
                                for col in 0..3 {
                                    a[row][col] += w[i] * f.rotation[row][col];
                                }
                                b[row] += w[i] * f.translation[row];
                            }
                        }
                    }
                    let y: [f64; 3] = std::array::from_fn(|c| scan[v][c] - b[c]);
                    let x = solve3(a, y);
                    for c in 0..3 {
                        r[3 * v + c] = x[c] - m.template[v][c];
                    }
                }
                (g, t, r)
            })
            .collect();
        let r = Mat::from_fn(3 * nv, n, |i, j| res[j].2[i]);
        for (s, (g, t, _)) in res.iter().enumerate() {
            out.0[s] = *g;
            out.1[s] = *t;
        }
        let both = Mat::from_fn(3 * nv, k + e, |i, j| if j < k { phi[(i, j)] } else { psi[(i, j - k)] });
        let c = lstsq(both.as_ref(), r.as_ref(), 1e-6)?;
        beta = Mat::from_fn(e, n, |i, j| c[(k + i, j)].clamp(0.0, 1.0));
        let expr = a_b(psi, beta.as_ref());
        let x = Mat::from_fn(3 * nv, n, |i, j| r[(i, j)] - expr[(i, j)]);
        alpha = lstsq(phi, x.as_ref(), 1e-6)?;
    }
    Ok(Params {
        basis: basis.clone(),
        identity: Tensor::from_mat(alpha.as_ref()),
        expression: Tensor::from_mat(beta.as_ref()),
        pose: Tensor::from_fn(N_POSE, n, |r, c| out.0[c][r / 3][r % 3]),
        translation: Tensor::from_fn(3, n, |r, c| out.1[c][r]),
    })
}
