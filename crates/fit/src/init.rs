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
//!
//! **Registration through the base model** ([`initialise_with_base`], the default). To
//! first order the data cannot tell a neck rotation `δω × (x − t)` from an identity
//! component along that field, so any pose estimate made with an incomplete or biased
//! identity model moves part of every identity into the pose (and the un-posed
//! residuals then lack it; measured: held-out error 2.2–2.7 mm with [`initialise`] against
//! 0.85 mm for clean PCA). The base model's own identity basis is such a complete model
//! for its family of faces, so each scan is first registered with it (`Φ_base` fixed,
//! poses by Kabsch then by least squares on the six rigid fields jointly with `[Φ_base Ψ]`),
//! and the basis is learned from the residuals un-posed with those poses. `init = "pca"` in
//! the recipe selects [`initialise`] for scans from another family.

use crate::FitError;
use crate::linalg::{a_b, lstsq, pca};
use crate::problem::{N_POSE, Params, Problem};
use facefit_autodiff::Tensor;
use facefit_model::rig::{axis_angle, fit_rigid, matrix_to_euler};
use facefit_model::skeleton::{JOINT_PARENTS, N_JOINTS, euler_to_matrix, rigid_transforms};
use faer::{Mat, MatRef};
use rayon::prelude::*;

/// Pose of one scan from the rigid alignments: `(γ [J][3], τ)`.
fn align(
    problem: &Problem,
    dominated: &[Vec<usize>],
    rest: &[[f64; 3]],
    joints: &[[f64; 3]; N_JOINTS],
    scan: &[[f64; 3]],
    neck: Option<([f64; 3], [f64; 3])>,
) -> ([[f64; 3]; N_JOINTS], [f64; 3]) {
    let limits = &problem.model.skeleton.limits;
    let clamp = |j: usize, e: [f64; 3]| {
        std::array::from_fn(|a| e[a].clamp(limits[j][a][0], limits[j][a][1]))
    };
    let mut pose = [[0.0; 3]; N_JOINTS];
    let mut tau = [0.0; 3];
    let pick = |pts: &[[f64; 3]], idx: &[usize]| idx.iter().map(|&i| pts[i]).collect::<Vec<_>>();
    if let Some((angles, _)) = neck {
        pose[0] = angles;
    } else if dominated[0].len() >= 3 {
        let f = fit_rigid(&pick(rest, &dominated[0]), &pick(scan, &dominated[0]));
        pose[0] = clamp(0, matrix_to_euler(&f.rotation));
    }
    // τ from the (clamped) neck rotation about its joint: T = τ + t − R t; estimate T as
    // the mean offset over the neck's vertices.
    let r = euler_to_matrix(pose[0]);
    let t = joints[0];
    let rt = mat_vec(&r, t);
    let idx = &dominated[0];
    if let Some((_, t)) = neck {
        tau = t;
    } else if !idx.is_empty() {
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
    let det = a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1])
        - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
        + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0]);
    let col = |k: usize| {
        let mut m = a;
        for i in 0..3 {
            m[i][k] = b[i];
        }
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    [col(0) / det, col(1) / det, col(2) / det]
}

/// Euler angles of the four joints of one scan (radians).
type JointAngles = [[f64; 3]; N_JOINTS];

/// Un-posed residuals `x − V̄0` of every scan `[3V, N]` and the poses used, for the rest
/// estimate `V̄0 + Φα + Ψβ`; `neck` keeps given neck angles and translations instead of
/// re-estimating them by Kabsch.
fn unpose_all(
    problem: &Problem,
    dominated: &[Vec<usize>],
    phi: MatRef<'_, f64>,
    alpha: MatRef<'_, f64>,
    beta: MatRef<'_, f64>,
    neck: Option<(&[JointAngles], &[[f64; 3]])>,
) -> (Mat<f64>, Vec<JointAngles>, Vec<[f64; 3]>) {
    let m = &problem.model;
    let (nv, n) = (m.n_vertices(), problem.n_scans());
    let identity = a_b(phi, alpha);
    let expr = a_b(problem.expression_basis.as_mat(), beta);
    let res: Vec<_> = (0..n)
        .into_par_iter()
        .map(|s| {
            let scan: Vec<[f64; 3]> = problem
                .scans
                .col(s)
                .chunks_exact(3)
                .map(|p| [p[0], p[1], p[2]])
                .collect();
            let ident: Vec<[f64; 3]> = (0..nv)
                .map(|v| std::array::from_fn(|c| m.template[v][c] + identity[(3 * v + c, s)]))
                .collect();
            let rest: Vec<[f64; 3]> = (0..nv)
                .map(|v| std::array::from_fn(|c| ident[v][c] + expr[(3 * v + c, s)]))
                .collect();
            let joints = m.skeleton.joint_positions(&ident);
            let (g, t) = align(
                problem,
                dominated,
                &rest,
                &joints,
                &scan,
                neck.map(|(p, t)| (p[s][0], t[s])),
            );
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
    (
        r,
        res.iter().map(|x| x.0).collect(),
        res.iter().map(|x| x.1).collect(),
    )
}

/// The six linearised rigid motions of the head in the rest frame, `[3V, 6]`: rotations
/// about the neck joint's axes, weighted by each vertex's share of non-base skinning
/// `s_v = 1 − w_v,base` (`s_v · e_a × (x_v − t)`), then the three translations.
fn rigid_fields(problem: &Problem) -> Mat<f64> {
    let m = &problem.model;
    let t = m.skeleton.joint_positions(&m.template)[0];
    Mat::from_fn(3 * m.n_vertices(), 6, |r, j| {
        let (v, c) = (r / 3, r % 3);
        if j >= 3 {
            return f64::from(c == j - 3);
        }
        let s = 1.0 - m.skin_weights[v][0];
        let d: [f64; 3] = std::array::from_fn(|i| m.template[v][i] - t[i]);
        let mut e = [0.0; 3];
        e[j] = 1.0;
        let cr = [
            e[1] * d[2] - e[2] * d[1],
            e[2] * d[0] - e[0] * d[2],
            e[0] * d[1] - e[1] * d[0],
        ];
        s * cr[c]
    })
}

/// The joint least-squares design `[Φ | Ψ | rigid fields]`, `[3V, K + E + 6]`.
fn design(phi: MatRef<'_, f64>, psi: MatRef<'_, f64>, fields: MatRef<'_, f64>) -> Mat<f64> {
    let (k, e) = (phi.ncols(), psi.ncols());
    Mat::from_fn(phi.nrows(), k + e + fields.ncols(), |i, j| {
        if j < k {
            phi[(i, j)]
        } else if j < k + e {
            psi[(i, j - k)]
        } else {
            fields[(i, j - k - e)]
        }
    })
}

/// Applies the rigid-field coefficients `g` (`[6, N]`: a small neck rotation vector, then
/// a translation, per scan) to each scan's neck angles (kept inside `limits`) and `τ`.
fn apply_rigid_corrections(
    pose: &mut [JointAngles],
    tau: &mut [[f64; 3]],
    g: MatRef<'_, f64>,
    limits: &[[[f64; 2]; 3]; N_JOINTS],
) {
    for s in 0..pose.len() {
        let w = [g[(0, s)], g[(1, s)], g[(2, s)]];
        let angle = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
        if angle > 1e-12 {
            let r_new = mat3(&euler_to_matrix(pose[s][0]), &axis_angle(w, angle));
            let eul = matrix_to_euler(&r_new);
            pose[s][0] = std::array::from_fn(|a| eul[a].clamp(limits[0][a][0], limits[0][a][1]));
        }
        for c in 0..3 {
            tau[s][c] += g[(3 + c, s)];
        }
    }
}

fn mat3(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|k| a[i][k] * b[k][j]).sum()))
}

/// Initial parameters with `k` identity components (module docs); `rounds ≥ 1`.
///
/// Why the rigid fields: a neck-angle error in a scan's un-posing leaves the residual
/// `δω × (x − t)` on the head, and over all scans these span only three directions, which
/// PCA would happily absorb as identity modes (after which no later alignment can see the
/// error). So while the poses are estimated, the basis is kept orthogonal to the six rigid
/// fields, and their least-squares coefficients update the neck rotation
/// (`R ← R·exp([δω]×)`) and the translation instead. A last PCA without that constraint
/// gives the basis.
pub fn initialise(problem: &Problem, k: usize, rounds: usize) -> Result<Params, FitError> {
    let m = &problem.model;
    let (nv, n, e) = (m.n_vertices(), problem.n_scans(), m.n_expressions());
    let dominated: Vec<Vec<usize>> = (0..N_JOINTS)
        .map(|j| {
            (0..nv)
                .filter(|&v| m.skin_weights[v][j + 1] > 0.9)
                .collect()
        })
        .collect();
    let psi = problem.expression_basis.as_mat();
    let fields = rigid_fields(problem);
    let mut phi = Mat::<f64>::zeros(3 * nv, k);
    let mut alpha = Mat::<f64>::zeros(k, n);
    let mut beta = Mat::<f64>::zeros(e, n);
    let mut pose = vec![[[0.0; 3]; N_JOINTS]; n];
    let mut tau = vec![[0.0; 3]; n];
    let mut have_neck = false;
    let proj = |x: &Mat<f64>| -> Result<Mat<f64>, FitError> {
        let c = lstsq(fields.as_ref(), x.as_ref(), 0.0)?;
        let f = a_b(fields.as_ref(), c.as_ref());
        Ok(Mat::from_fn(x.nrows(), x.ncols(), |i, j| {
            x[(i, j)] - f[(i, j)]
        }))
    };
    for _ in 0..rounds.max(1) {
        let neck = have_neck.then_some((pose.as_slice(), tau.as_slice()));
        let (r, p, t) = unpose_all(
            problem,
            &dominated,
            phi.as_ref(),
            alpha.as_ref(),
            beta.as_ref(),
            neck,
        );
        pose = p;
        tau = t;
        let mut g = Mat::<f64>::zeros(6, n);
        for _ in 0..2 {
            let expr = a_b(psi, beta.as_ref());
            let x = Mat::from_fn(3 * nv, n, |i, j| r[(i, j)] - expr[(i, j)]);
            phi = pca(proj(&x)?.as_ref(), k)?.0;
            let all = design(phi.as_ref(), psi, fields.as_ref());
            let c = lstsq(all.as_ref(), r.as_ref(), 1e-6)?;
            beta = Mat::from_fn(e, n, |i, j| c[(k + i, j)].clamp(0.0, 1.0));
            alpha = Mat::from_fn(k, n, |i, j| c[(i, j)]);
            g = Mat::from_fn(6, n, |i, j| c[(k + e + i, j)]);
        }
        apply_rigid_corrections(&mut pose, &mut tau, g.as_ref(), &m.skeleton.limits);
        have_neck = true;
    }
    // Final basis: PCA of the un-posed residuals without the rigid constraint.
    let (r, p, t) = unpose_all(
        problem,
        &dominated,
        phi.as_ref(),
        alpha.as_ref(),
        beta.as_ref(),
        Some((&pose, &tau)),
    );
    pose = p;
    tau = t;
    for _ in 0..2 {
        let expr = a_b(psi, beta.as_ref());
        let x = Mat::from_fn(3 * nv, n, |i, j| r[(i, j)] - expr[(i, j)]);
        phi = pca(x.as_ref(), k)?.0;
        let both = Mat::from_fn(3 * nv, k + e, |i, j| {
            if j < k { phi[(i, j)] } else { psi[(i, j - k)] }
        });
        let c = lstsq(both.as_ref(), r.as_ref(), 1e-6)?;
        beta = Mat::from_fn(e, n, |i, j| c[(k + i, j)].clamp(0.0, 1.0));
        let expr = a_b(psi, beta.as_ref());
        let x = Mat::from_fn(3 * nv, n, |i, j| r[(i, j)] - expr[(i, j)]);
        alpha = lstsq(phi.as_ref(), x.as_ref(), 1e-6)?;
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
pub fn initialise_fixed(
    problem: &Problem,
    basis: &Tensor,
    rounds: usize,
) -> Result<Params, FitError> {
    let m = &problem.model;
    let (nv, n, e) = (m.n_vertices(), problem.n_scans(), m.n_expressions());
    let k = basis.cols();
    let phi = basis.as_mat();
    let dominated: Vec<Vec<usize>> = (0..N_JOINTS)
        .map(|j| {
            (0..nv)
                .filter(|&v| m.skin_weights[v][j + 1] > 0.9)
                .collect()
        })
        .collect();
    let psi = problem.expression_basis.as_mat();
    let fields = rigid_fields(problem);
    let mut alpha = Mat::<f64>::zeros(k, n);
    let mut beta = Mat::<f64>::zeros(e, n);
    let mut pose = vec![[[0.0; 3]; N_JOINTS]; n];
    let mut tau = vec![[0.0; 3]; n];
    let mut have_neck = false;
    let limits = &m.skeleton.limits;
    for _ in 0..rounds.max(1) {
        let neck = have_neck.then_some((pose.as_slice(), tau.as_slice()));
        let (r, p, t) = unpose_all(
            problem,
            &dominated,
            phi,
            alpha.as_ref(),
            beta.as_ref(),
            neck,
        );
        pose = p;
        tau = t;
        // The basis spans the identities, so the rigid fields' coefficients are the
        // neck-pose corrections (no projection needed, unlike in `initialise`).
        let all = design(phi, psi, fields.as_ref());
        let c = lstsq(all.as_ref(), r.as_ref(), 1e-6)?;
        beta = Mat::from_fn(e, n, |i, j| c[(k + i, j)].clamp(0.0, 1.0));
        alpha = Mat::from_fn(k, n, |i, j| c[(i, j)]);
        let g = c.as_ref().subrows(k + e, 6);
        apply_rigid_corrections(&mut pose, &mut tau, g, limits);
        have_neck = true;
    }
    // Jaw and eyes once more for the final rest estimate, then α and β.
    let (r, p, t) = unpose_all(
        problem,
        &dominated,
        phi,
        alpha.as_ref(),
        beta.as_ref(),
        Some((&pose, &tau)),
    );
    pose = p;
    tau = t;
    let both = Mat::from_fn(3 * nv, k + e, |i, j| {
        if j < k { phi[(i, j)] } else { psi[(i, j - k)] }
    });
    let c = lstsq(both.as_ref(), r.as_ref(), 1e-6)?;
    beta = Mat::from_fn(e, n, |i, j| c[(k + i, j)].clamp(0.0, 1.0));
    let expr = a_b(psi, beta.as_ref());
    let x = Mat::from_fn(3 * nv, n, |i, j| r[(i, j)] - expr[(i, j)]);
    alpha = lstsq(phi, x.as_ref(), 1e-6)?;
    Ok(Params {
        basis: basis.clone(),
        identity: Tensor::from_mat(alpha.as_ref()),
        expression: Tensor::from_mat(beta.as_ref()),
        pose: Tensor::from_fn(N_POSE, n, |r, c| pose[c][r / 3][r % 3]),
        translation: Tensor::from_fn(3, n, |r, c| tau[c][r]),
    })
}

/// Initial parameters with `k` components registered through the base model's own
/// identity basis (module docs, "Registration through the base model").
pub fn initialise_with_base(
    problem: &Problem,
    k: usize,
    rounds: usize,
    smoothing: usize,
) -> Result<Params, FitError> {
    let m = &problem.model;
    let (nv, n) = (m.n_vertices(), problem.n_scans());
    let base = Tensor::from_mat(m.identity_basis.as_ref());
    let reg = initialise_fixed(problem, &base, rounds)?;
    let dominated: Vec<Vec<usize>> = (0..N_JOINTS)
        .map(|j| {
            (0..nv)
                .filter(|&v| m.skin_weights[v][j + 1] > 0.9)
                .collect()
        })
        .collect();
    let pose: Vec<[[f64; 3]; N_JOINTS]> = (0..n)
        .map(|s| std::array::from_fn(|j| std::array::from_fn(|a| reg.pose.get(3 * j + a, s))))
        .collect();
    let tau: Vec<[f64; 3]> = (0..n)
        .map(|s| std::array::from_fn(|c| reg.translation.get(c, s)))
        .collect();
    let (r, _, _) = unpose_all(
        problem,
        &dominated,
        base.as_mat(),
        reg.identity.as_mat(),
        reg.expression.as_mat(),
        Some((&pose, &tau)),
    );
    let expr = a_b(problem.expression_basis.as_mat(), reg.expression.as_mat());
    let mut x = Mat::from_fn(3 * nv, n, |i, j| r[(i, j)] - expr[(i, j)]);
    smooth(m, &mut x, smoothing);
    let (phi, alpha) = pca(x.as_ref(), k)?;
    Ok(Params {
        basis: Tensor::from_mat(phi.as_ref()),
        identity: Tensor::from_mat(alpha.as_ref()),
        expression: reg.expression,
        pose: reg.pose,
        translation: reg.translation,
    })
}

/// `iters` steps of umbrella smoothing `x_v ← x_v + ½ (mean of neighbours − x_v)` on each
/// column of `[3V, N]` residuals before PCA: scan noise is white per vertex while identity
/// fields are smooth, so a few steps remove most noise and little shape.
fn smooth(m: &facefit_model::FaceModel, x: &mut Mat<f64>, iters: usize) {
    if iters == 0 {
        return;
    }
    let nv = m.n_vertices();
    let edges = facefit_mesh::Edges::new(&m.topology);
    let mut nbr: Vec<Vec<u32>> = vec![Vec::new(); nv];
    for &[a, b] in &edges.edges {
        nbr[a as usize].push(b);
        nbr[b as usize].push(a);
    }
    x.par_col_iter_mut().for_each(|col| {
        let col = col
            .try_as_col_major_mut()
            .expect("owned columns are contiguous")
            .as_slice_mut();
        let mut cur: Vec<f64> = col.to_vec();
        let mut next = cur.clone();
        for _ in 0..iters {
            for v in 0..nv {
                if nbr[v].is_empty() {
                    continue;
                }
                let inv = 1.0 / nbr[v].len() as f64;
                for c in 0..3 {
                    let mean: f64 =
                        nbr[v].iter().map(|&u| cur[3 * u as usize + c]).sum::<f64>() * inv;
                    next[3 * v + c] = 0.5 * (cur[3 * v + c] + mean);
                }
            }
            std::mem::swap(&mut cur, &mut next);
        }
        for (d, s) in col.iter_mut().zip(&cur) {
            *d = *s;
        }
    });
}
