//! The forward pass `V = F(θ, Φ)` as small pure functions, and [`Evaluator`], which holds
//! the model's arrays converted once to `f32` or `f64` and poses one mesh or a batch.
//!
//! Steps, in order: [`blend_shapes`] `V̄ = V̄0 + [Φ Ψ]·[α; β]` (a fixed-order column sum; for a
//! batch one GEMM `[3V, K+E] × [K+E, N]`), joint positions `t = J V̄0 + (J Φ) α` (the
//! regressor applied to the basis once, at construction), [`skeleton::rigid_transforms`],
//! then [`skin`]: `V_v = Σ_i w_vi G_i V̄_v + τ`.

use crate::scalar::Real;
use crate::skeleton::{self, N_INFLUENCES, N_JOINTS, Rigid};
use crate::{FaceModel, PoseParams};
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par};
use rayon::prelude::*;

/// Numeric parameters `θ` of one mesh, in the evaluator's scalar type.
#[derive(Clone, Debug, PartialEq)]
pub struct Theta<T> {
    /// `α`, `[K]` identity coefficients.
    pub identity: Vec<T>,
    /// `β`, `[E]` expression weights.
    pub expression: Vec<T>,
    /// `γ`, `[J][3]` Euler angles per joint (radians, see [`skeleton`]).
    pub pose: [[T; 3]; N_JOINTS],
    /// `τ`, global translation (cm).
    pub translation: [T; 3],
}

impl<T: Real> Theta<T> {
    /// All-zero parameters: `F` gives back the template.
    pub fn zeros(n_identity: usize, n_expressions: usize) -> Self {
        Theta {
            identity: vec![T::default(); n_identity],
            expression: vec![T::default(); n_expressions],
            pose: [[T::default(); 3]; N_JOINTS],
            translation: [T::default(); 3],
        }
    }
}

/// `out = template + basis · coeffs` for one mesh; `template` and `out` are `[3V]`,
/// `basis` is `[3V, C]`, `coeffs` is `[C]`.
///
/// One column at a time in a fixed order (`out += c_k · basis[:, k]`, zero coefficients
/// skipped), so the result is the same bits whatever the buffers' addresses (a SIMD product
/// may split its loops by alignment and choose its own order of sums), and skipping the
/// zero weights of a sparse expression makes it about twice as fast as a product. It is
/// bound by reading the basis either way.
pub fn blend_shapes<T: Real>(template: &[T], basis: MatRef<'_, T>, coeffs: &[T], out: &mut [T]) {
    assert_eq!(basis.nrows(), template.len(), "basis rows");
    assert_eq!(basis.ncols(), coeffs.len(), "coefficient count");
    out.copy_from_slice(template);
    for (k, &c) in coeffs.iter().enumerate() {
        if c == T::default() {
            continue;
        }
        match basis.col(k).try_as_col_major() {
            Some(col) => {
                for (o, &b) in out.iter_mut().zip(col.as_slice()) {
                    *o += c * b;
                }
            }
            None => {
                for (r, o) in out.iter_mut().enumerate() {
                    *o += c * basis[(r, k)];
                }
            }
        }
    }
}

/// Linear blend skinning of one mesh in place: `x_v ← Σ_i w_vi G_i x_v + τ` for the
/// `[3V]` positions `x`, per-vertex sparse weights and the five influence frames.
pub fn skin<T: Real>(
    weights: &SkinWeights<T>,
    frames: &[Rigid<T>; N_INFLUENCES],
    translation: [T; 3],
    x: &mut [T],
) {
    x.par_chunks_mut(3 * 1024)
        .enumerate()
        .for_each(|(chunk, xs)| {
            for (i, p) in xs.chunks_exact_mut(3).enumerate() {
                let v = chunk * 1024 + i;
                let rest = [p[0], p[1], p[2]];
                let mut acc = translation;
                for &(inf, w) in weights.of(v) {
                    let y = frames[inf as usize].apply(rest);
                    for c in 0..3 {
                        acc[c] += w * y[c];
                    }
                }
                p.copy_from_slice(&acc);
            }
        });
}

/// Skin weights in compressed rows: for each vertex the non-zero `(influence, weight)`
/// pairs over `[base, neck, jaw, eye_l, eye_r]`.
#[derive(Clone, Debug)]
pub struct SkinWeights<T> {
    offsets: Vec<u32>,
    entries: Vec<(u8, T)>,
}

impl<T: Real> SkinWeights<T> {
    /// Compresses dense `[V][5]` weights, dropping exact zeros.
    pub fn from_dense(dense: &[[f64; N_INFLUENCES]]) -> Self {
        let mut offsets = Vec::with_capacity(dense.len() + 1);
        let mut entries = Vec::new();
        offsets.push(0);
        for row in dense {
            for (i, &w) in row.iter().enumerate() {
                if w != 0.0 {
                    entries.push((i as u8, T::of(w)));
                }
            }
            offsets.push(entries.len() as u32);
        }
        SkinWeights { offsets, entries }
    }

    /// The non-zero `(influence, weight)` pairs of vertex `v`.
    pub fn of(&self, v: usize) -> &[(u8, T)] {
        &self.entries[self.offsets[v] as usize..self.offsets[v + 1] as usize]
    }
}

/// The model's arrays in scalar type `T`, ready to pose meshes.
#[derive(Clone, Debug)]
pub struct Evaluator<T: Real> {
    /// `[3V]` template.
    pub template: Vec<T>,
    /// `[3V, K+E]`: identity columns then expression columns.
    pub basis: Mat<T>,
    /// Number of identity columns `K`.
    pub n_identity: usize,
    /// `[J][3]` joint positions of the template, `J V̄0` (cm).
    pub joint_template: [[T; 3]; N_JOINTS],
    /// `[3J, K]` joint-position basis `J Φ`: row `3j + c` is joint `j`'s coordinate `c`.
    pub joint_basis: Mat<T>,
    /// Compressed skin weights.
    pub skin_weights: SkinWeights<T>,
}

impl<T: Real> Evaluator<T> {
    /// Converts the model's `f64` arrays to `T` and precomputes `J V̄0` and `J Φ`.
    pub fn new(model: &FaceModel) -> Self {
        let v3 = 3 * model.n_vertices();
        let (k, e) = (model.n_identity(), model.n_expressions());
        let template: Vec<T> = model.template.iter().flatten().map(|&x| T::of(x)).collect();
        let basis = Mat::from_fn(v3, k + e, |r, c| {
            T::of(if c < k {
                model.identity_basis[(r, c)]
            } else {
                model.expression_basis[(r, c - k)]
            })
        });
        let joint_template = model.skeleton.joint_positions(&to_points(&template));
        let mut joint_basis = Mat::<f64>::zeros(3 * N_JOINTS, k);
        for (j, row) in model.skeleton.regressor.iter().enumerate() {
            for &(vtx, w) in row {
                for c in 0..3 {
                    for m in 0..k {
                        joint_basis[(3 * j + c, m)] +=
                            w * model.identity_basis[(3 * vtx as usize + c, m)];
                    }
                }
            }
        }
        Evaluator {
            template,
            basis,
            n_identity: k,
            joint_template,
            joint_basis: Mat::from_fn(3 * N_JOINTS, k, |r, c| T::of(joint_basis[(r, c)])),
            skin_weights: SkinWeights::from_dense(&model.skin_weights),
        }
    }

    /// Number of vertices `V`.
    pub fn n_vertices(&self) -> usize {
        self.template.len() / 3
    }

    /// Joint positions `t = J V̄0 + (J Φ) α` for identity coefficients `α` `[K]`.
    pub fn joint_positions(&self, identity: &[T]) -> [[T; 3]; N_JOINTS] {
        let mut t = self.joint_template;
        for (j, tj) in t.iter_mut().enumerate() {
            for (c, x) in tj.iter_mut().enumerate() {
                for (m, &a) in identity.iter().enumerate() {
                    *x += self.joint_basis[(3 * j + c, m)] * a;
                }
            }
        }
        t
    }

    fn coefficients(&self, theta: &Theta<T>) -> Vec<T> {
        assert_eq!(theta.identity.len(), self.n_identity, "identity length");
        assert_eq!(
            theta.expression.len(),
            self.basis.ncols() - self.n_identity,
            "expression length"
        );
        theta
            .identity
            .iter()
            .chain(&theta.expression)
            .copied()
            .collect()
    }

    /// Poses one mesh: `[3V]` positions (cm).
    pub fn pose(&self, theta: &Theta<T>) -> Vec<T> {
        let mut x = vec![T::default(); self.template.len()];
        blend_shapes(
            &self.template,
            self.basis.as_ref(),
            &self.coefficients(theta),
            &mut x,
        );
        let frames =
            skeleton::rigid_transforms(&theta.pose, &self.joint_positions(&theta.identity));
        skin(&self.skin_weights, &frames, theta.translation, &mut x);
        x
    }

    /// Poses a batch: `[3V, N]` (column `n` = mesh `n`), with one GEMM for all blend shapes
    /// and the skinning parallel over meshes.
    pub fn pose_batch(&self, thetas: &[Theta<T>], par: Par) -> Mat<T> {
        let n = thetas.len();
        let coeffs = Mat::from_fn(self.basis.ncols(), n, |r, c| {
            let t = &thetas[c];
            if r < self.n_identity {
                t.identity[r]
            } else {
                t.expression[r - self.n_identity]
            }
        });
        let mut out = Mat::from_fn(self.template.len(), n, |r, _| self.template[r]);
        matmul(
            out.as_mut(),
            Accum::Add,
            self.basis.as_ref(),
            coeffs.as_ref(),
            T::of(1.0),
            par,
        );
        out.par_col_iter_mut()
            .zip(thetas.par_iter())
            .for_each(|(col, theta)| {
                let x = col
                    .try_as_col_major_mut()
                    .expect("owned columns are contiguous")
                    .as_slice_mut();
                let frames =
                    skeleton::rigid_transforms(&theta.pose, &self.joint_positions(&theta.identity));
                skin(&self.skin_weights, &frames, theta.translation, x);
            });
        out
    }

    /// Converts JSON pose parameters (names resolved against the model) to [`Theta`].
    pub fn theta(&self, model: &FaceModel, params: &PoseParams) -> Result<Theta<T>, String> {
        let t = params.to_theta(model)?;
        Ok(Theta {
            identity: t.identity.iter().map(|&x| T::of(x)).collect(),
            expression: t.expression.iter().map(|&x| T::of(x)).collect(),
            pose: t.pose.map(|p| p.map(T::of)),
            translation: t.translation.map(T::of),
        })
    }
}

/// Views `[3V]` interleaved coordinates as `[V][3]` points (copying).
pub fn to_points<T: Real>(x: &[T]) -> Vec<[T; 3]> {
    x.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect()
}
