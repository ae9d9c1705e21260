//! The [`Graph`] trait: one set of ops over two evaluators, the recording [`crate::Tape`]
//! and the inference [`crate::NoTape`]. Code written once against `G: Graph` runs with
//! gradients (on a tape) or without (recording nothing).
//!
//! Shapes are `[rows, cols]`, column-major. The point layout `[3M, N]` keeps point `p`'s
//! xyz at rows `3p..3p + 3` of each column; see [`crate::ops`] modules for the maths of
//! each family. Shape mismatches are programmer errors and panic with the op's name.

use faer::sparse::SparseRowMatRef;

use crate::ops::{dense, elementwise, geometry, reduce, rigid, shape, sparse};
use crate::tape::{BackwardFn, Var};
use crate::{SparseMatrix, Tensor};

/// An evaluator of array ops; see the module docs.
pub trait Graph {
    /// A handle to a value: [`Var`] on a tape, the [`Tensor`] itself without one.
    type Var: Clone;

    /// A leaf whose gradient is wanted.
    fn param(&mut self, value: Tensor) -> Self::Var;

    /// A leaf with no gradient.
    fn constant(&mut self, value: Tensor) -> Self::Var;

    /// The value behind a handle.
    fn value<'a>(&'a self, v: &'a Self::Var) -> &'a Tensor;

    /// Adds an op's output `value` computed from `inputs`. `backward` builds the op's
    /// backward rule from the inputs' tape handles (in the order given); it is called
    /// only by a recording graph and only when some input leads to a param. This is the
    /// extension point for ops defined outside this crate.
    fn record<F>(&mut self, value: Tensor, inputs: &[&Self::Var], backward: F) -> Self::Var
    where
        F: FnOnce(&[Var]) -> BackwardFn;

    /// Whether a gradient through `v` is wanted: `v` leads to a param and the graph
    /// records. An op whose backward would call `record`'s closure exactly when one of
    /// its inputs wants a gradient can ask this before it computes its value, to compute
    /// its gradient in the same pass ([`crate::Tape`]: the input's node requires a
    /// gradient; [`crate::NoTape`]: never).
    fn wants_grad(&self, v: &Self::Var) -> bool;

    /// `(rows, cols)` of a value.
    fn shape(&self, v: &Self::Var) -> (usize, usize) {
        self.value(v).shape()
    }

    // ---- dense -------------------------------------------------------------------

    /// `A·B`: `[m, k] × [k, n] → [m, n]` on faer's GEMM.
    fn matmul(&mut self, a: &Self::Var, b: &Self::Var) -> Self::Var {
        dense::matmul(self, a, b)
    }

    /// `D + A·B`: `[m, k] × [k, n]` plus `D: [m, n]`, or plus a column `D: [m, 1]` added
    /// to every column → `[m, n]`; one pass over the output.
    fn matmul_add(&mut self, a: &Self::Var, b: &Self::Var, d: &Self::Var) -> Self::Var {
        dense::matmul_add(self, a, b, d)
    }

    /// [`Graph::matmul_add`] with the rows of `A` outside `rows` taken as zero: they are
    /// not read and get no gradient, and the output there is `D`. For a constant `A`
    /// with long runs of zero rows (an expression basis that leaves the eyeballs and
    /// teeth still) the products skip them. `rows`: sorted, disjoint, non-empty ranges
    /// inside `0..m`.
    ///
    /// # Panics
    /// If the shapes do not fit or `rows` is not as described.
    fn matmul_add_rows(
        &mut self,
        a: &Self::Var,
        b: &Self::Var,
        d: &Self::Var,
        rows: &[std::ops::Range<usize>],
    ) -> Self::Var {
        dense::matmul_add_rows(self, a, b, d, rows)
    }

    /// `Y1 = D + A·B` and `Y2 = Y1 + E·F` (rows of `E` outside `rows` taken as zero, as
    /// [`Graph::matmul_add_rows`]) computed in one pass over blocks of rows, so that `Y1`
    /// is not read back from memory for the second product. `Y1` is recorded now; `Y2`
    /// is returned pending and recorded by [`Graph::record_pending`], so that ops on `Y1`
    /// may be recorded between the two (backward then reaches them after `Y2`).
    ///
    /// # Panics
    /// If the shapes do not fit (see [`Graph::matmul_add_rows`]).
    fn matmul_add_pair(
        &mut self,
        [a, b, d]: [&Self::Var; 3],
        [e, f]: [&Self::Var; 2],
        rows: &[std::ops::Range<usize>],
    ) -> (Self::Var, dense::PendingAffine<Self::Var>) {
        dense::matmul_add_pair(self, [a, b, d], [e, f], rows)
    }

    /// [`Graph::matmul_add_pair`] with the products in `f32` (as
    /// [`Graph::matmul_add_f32`]): the same bits as [`Graph::matmul_add_f32`] then
    /// [`Graph::matmul_add_rows_f32`], in one pass over row blocks.
    ///
    /// # Panics
    /// As [`Graph::matmul_add_pair`].
    fn matmul_add_pair_f32(
        &mut self,
        [a, b, d]: [&Self::Var; 3],
        [e, f]: [&Self::Var; 2],
        rows: &[std::ops::Range<usize>],
    ) -> (Self::Var, dense::PendingAffine<Self::Var>) {
        dense::matmul_add_pair_f32(self, [a, b, d], [e, f], rows)
    }

    /// [`Graph::matmul_add_pair`] with a constant `E` kept by blocks of rows
    /// ([`crate::BlockRows`]): `Y2 = Y1 + E·F` runs each block's product on its kept
    /// columns only, and backward gives `∂F = Eᵀ·∂Y2` block by block (no gradient for
    /// `E`). The products are those of the matrix the blocks hold
    /// ([`crate::BlockRows::to_tensor`]).
    ///
    /// # Panics
    /// If the shapes do not fit.
    fn matmul_add_pair_blocks(
        &mut self,
        [a, b, d]: [&Self::Var; 3],
        e: &std::sync::Arc<crate::BlockRows>,
        f: &Self::Var,
    ) -> (Self::Var, dense::PendingAffine<Self::Var>) {
        dense::matmul_add_pair_blocks(self, [a, b, d], e, f)
    }

    /// Records the second output of [`Graph::matmul_add_pair`],
    /// [`Graph::matmul_add_pair_f32`] or [`Graph::matmul_add_pair_blocks`].
    fn record_pending(&mut self, pending: dense::PendingAffine<Self::Var>) -> Self::Var {
        dense::record_pending(self, pending)
    }

    /// [`Graph::matmul_add`] with the products (forward and backward) in `f32`: the
    /// inputs and the output gradient are rounded to `f32` and the products accumulate in
    /// `f32` (relative error about `1e-7·√k`), everything else stays `f64`. About twice
    /// as fast as the `f64` product on the same cores.
    fn matmul_add_f32(&mut self, a: &Self::Var, b: &Self::Var, d: &Self::Var) -> Self::Var {
        dense::matmul_add_f32(self, a, b, d)
    }

    /// [`Graph::matmul_add_rows`] with the products in `f32` (as
    /// [`Graph::matmul_add_f32`]); only the rows in `rows` are rounded and multiplied.
    ///
    /// # Panics
    /// As [`Graph::matmul_add_rows`].
    fn matmul_add_rows_f32(
        &mut self,
        a: &Self::Var,
        b: &Self::Var,
        d: &Self::Var,
        rows: &[std::ops::Range<usize>],
    ) -> Self::Var {
        dense::matmul_add_rows_f32(self, a, b, d, rows)
    }

    /// `Xᵀ`: `[r, c] → [c, r]`.
    fn transpose(&mut self, x: &Self::Var) -> Self::Var {
        dense::transpose(self, x)
    }

    // ---- sparse ------------------------------------------------------------------

    /// `S·X` for a constant sparse `S: [r, c]` and `X: [c, m]` → `[r, m]`.
    fn sparse_matmul(&mut self, s: &SparseMatrix, x: &Self::Var) -> Self::Var {
        sparse::sparse_matmul(self, s, x, 1)
    }

    /// `(S ⊗ I₃)·X`: the stencil `S: [r, c]` applied to points `X: [3c, m]` → `[3r, m]`.
    fn sparse_matmul_vec3(&mut self, s: &SparseMatrix, x: &Self::Var) -> Self::Var {
        sparse::sparse_matmul(self, s, x, 3)
    }

    // ---- element-wise ------------------------------------------------------------

    /// `Σ_j ‖(S ⊗ I₃)·x_j − c‖²` for points `X: [3c, m]` and an optional constant column
    /// `c: [3r]` (zero if `None`) → `[1, 1]`: a quadratic stencil energy (such as
    /// `Σ‖L φ‖²`, or `Σ‖L x − L x̄‖²`) in one op.
    fn sparse_sum_squares_vec3(
        &mut self,
        s: &SparseMatrix,
        x: &Self::Var,
        offset: Option<&[f64]>,
    ) -> Self::Var {
        sparse::sparse_sum_squares_vec3(self, s, x, offset, false, crate::ops::avx2_fma_detected())
    }

    /// `[Σ_j ‖(S ⊗ I₃)·x_j‖², Σ‖x‖²]` (`[2, 1]`): [`Graph::sparse_sum_squares_vec3`] and
    /// [`Graph::sum_squares`] of the same points in one op, one pass each way (such as
    /// the smoothness and L2 penalties of a basis).
    fn sparse_sum_squares_vec3_and_l2(&mut self, s: &SparseMatrix, x: &Self::Var) -> Self::Var {
        sparse::sparse_sum_squares_vec3(self, s, x, None, true, crate::ops::avx2_fma_detected())
    }

    /// `w_s Σ_j ‖(S ⊗ I₃)·x_j‖² + w_l Σ‖x‖²` (`[1, 1]`) for weights `[w_s, w_l]`, and the
    /// two sums apart: the penalties of [`Graph::sparse_sum_squares_vec3_and_l2`] as a
    /// loss takes them. Where `x` wants a gradient it is computed with the value, in one
    /// pass over `x` (see `ops::sparse`); backward only scales it.
    fn sparse_energy_and_l2_loss(
        &mut self,
        s: &SparseMatrix,
        x: &Self::Var,
        weights: [f64; 2],
    ) -> (Self::Var, [f64; 2]) {
        sparse::sparse_energy_and_l2_loss(self, s, x, weights, crate::ops::avx2_fma_detected())
    }

    /// `a + b`, same shapes.
    fn add(&mut self, a: &Self::Var, b: &Self::Var) -> Self::Var {
        elementwise::add(self, a, b)
    }

    /// `a − b`, same shapes.
    fn sub(&mut self, a: &Self::Var, b: &Self::Var) -> Self::Var {
        elementwise::sub(self, a, b)
    }

    /// `a ⊙ b` (element-wise product), same shapes.
    fn mul(&mut self, a: &Self::Var, b: &Self::Var) -> Self::Var {
        elementwise::mul(self, a, b)
    }

    /// `c·x` for a constant `c`.
    fn scale(&mut self, x: &Self::Var, c: f64) -> Self::Var {
        elementwise::scale(self, x, c)
    }

    /// `s·x` for a scalar node `s: [1, 1]` (also the product of two scalars).
    fn scale_by(&mut self, x: &Self::Var, s: &Self::Var) -> Self::Var {
        elementwise::scale_by(self, x, s)
    }

    /// `X + c·1ᵀ`: adds the column `c: [n, 1]` to every column of `X: [n, m]`.
    fn add_col(&mut self, x: &Self::Var, c: &Self::Var) -> Self::Var {
        elementwise::add_col(self, x, c)
    }

    /// `x²` element-wise.
    fn square(&mut self, x: &Self::Var) -> Self::Var {
        elementwise::square(self, x)
    }

    /// `√(x + eps)` element-wise (`eps > 0` keeps the derivative finite at 0).
    fn sqrt_eps(&mut self, x: &Self::Var, eps: f64) -> Self::Var {
        elementwise::sqrt_eps(self, x, eps)
    }

    /// `f(x)` element-wise, with `df` its derivative `f′`.
    fn map<F, DF>(&mut self, x: &Self::Var, f: F, df: DF) -> Self::Var
    where
        F: Fn(f64) -> f64 + Sync,
        DF: Fn(f64) -> f64 + Send + Sync + 'static,
    {
        elementwise::map_with(self, x, f, df)
    }

    /// The quartic barrier `(lo − x)₊⁴ + (x − hi)₊⁴` element-wise: zero on `[lo, hi]`.
    fn barrier4(&mut self, x: &Self::Var, lo: f64, hi: f64) -> Self::Var {
        elementwise::barrier4(self, x, lo, hi)
    }

    // ---- reductions --------------------------------------------------------------

    /// `Σ x` over all elements → `[1, 1]`.
    fn sum(&mut self, x: &Self::Var) -> Self::Var {
        reduce::sum(self, x)
    }

    /// `Σ x²` over all elements → `[1, 1]`.
    fn sum_squares(&mut self, x: &Self::Var) -> Self::Var {
        reduce::sum_squares(self, x)
    }

    /// `Σᵢⱼ wᵢ xᵢⱼ²` for `X: [r, c]` and one weight per row (`row_weights.len() == r`)
    /// → `[1, 1]`.
    fn weighted_sum_squares(&mut self, x: &Self::Var, row_weights: &[f64]) -> Self::Var {
        reduce::weighted_sum_squares(self, x, row_weights)
    }

    /// `⟨a, b⟩ = Σ aᵢⱼ bᵢⱼ`, same shapes → `[1, 1]`.
    fn inner(&mut self, a: &Self::Var, b: &Self::Var) -> Self::Var {
        reduce::inner(self, a, b)
    }

    /// Sum of each row: `[r, c] → [r, 1]`.
    fn row_sums(&mut self, x: &Self::Var) -> Self::Var {
        reduce::row_sums(self, x)
    }

    /// Sum of each column: `[r, c] → [1, c]`.
    fn col_sums(&mut self, x: &Self::Var) -> Self::Var {
        reduce::col_sums(self, x)
    }

    // ---- layout ------------------------------------------------------------------

    /// The same column-major elements seen as `[rows, cols]` (no copy).
    fn reshape(&mut self, x: &Self::Var, rows: usize, cols: usize) -> Self::Var {
        shape::reshape(self, x, rows, cols)
    }

    /// Rows `start..start + len`: `[r, c] → [len, c]`.
    fn rows(&mut self, x: &Self::Var, start: usize, len: usize) -> Self::Var {
        shape::rows(self, x, start, len)
    }

    /// Columns `start..start + len`: `[r, c] → [r, len]`.
    fn cols(&mut self, x: &Self::Var, start: usize, len: usize) -> Self::Var {
        shape::cols(self, x, start, len)
    }

    /// Stacks parts with equal column counts vertically: `[r₁, c], [r₂, c], … → [Σr, c]`.
    fn concat_rows(&mut self, parts: &[&Self::Var]) -> Self::Var {
        shape::concat_rows(self, parts)
    }

    /// Places parts with equal row counts side by side: `[r, c₁], [r, c₂], … → [r, Σc]`.
    fn concat_cols(&mut self, parts: &[&Self::Var]) -> Self::Var {
        shape::concat_cols(self, parts)
    }

    /// `Y[l, :] = X[idx[l], :]`: `[r, c] → [idx.len(), c]`; indices may repeat.
    fn gather_rows(&mut self, x: &Self::Var, idx: &[u32]) -> Self::Var {
        shape::gather(self, x, idx, 1)
    }

    /// Adjoint of [`Graph::gather_rows`]: `Y[i, :] = Σ_{l: idx[l] = i} X[l, :]`,
    /// `[idx.len(), c] → [n_rows, c]`.
    fn scatter_add_rows(&mut self, x: &Self::Var, idx: &[u32], n_rows: usize) -> Self::Var {
        shape::scatter_add(self, x, idx, n_rows, 1)
    }

    /// Gathers points, keeping xyz triples: `[3V, N] → [3·idx.len(), N]`, point `l` of the
    /// result is point `idx[l]` of `X`.
    fn gather_vec3(&mut self, x: &Self::Var, idx: &[u32]) -> Self::Var {
        shape::gather(self, x, idx, 3)
    }

    /// Adjoint of [`Graph::gather_vec3`]: `[3·idx.len(), N] → [3·n_points, N]`, adding
    /// point `l` into point `idx[l]`.
    fn scatter_add_vec3(&mut self, x: &Self::Var, idx: &[u32], n_points: usize) -> Self::Var {
        shape::scatter_add(self, x, idx, n_points, 3)
    }

    // ---- geometry on [3M, N] points ----------------------------------------------

    /// Per-point cross product `a × b`: `[3M, N] × [3M, N] → [3M, N]`.
    fn cross3(&mut self, a: &Self::Var, b: &Self::Var) -> Self::Var {
        geometry::cross3(self, a, b)
    }

    /// Per-point dot product `a·b`: `[3M, N] × [3M, N] → [M, N]`.
    fn dot3(&mut self, a: &Self::Var, b: &Self::Var) -> Self::Var {
        geometry::dot3(self, a, b)
    }

    /// Per-point squared norm `‖a‖²`: `[3M, N] → [M, N]`.
    fn norm_sq3(&mut self, a: &Self::Var) -> Self::Var {
        geometry::norm_sq3(self, a)
    }

    /// Per-point `a / √(‖a‖² + eps)`: `[3M, N] → [3M, N]`.
    fn normalize3(&mut self, a: &Self::Var, eps: f64) -> Self::Var {
        geometry::normalize3(self, a, eps)
    }

    /// Per-point scaling `s_p · x_p`: `[3M, N] × [M, N] → [3M, N]`.
    fn scale_points(&mut self, x: &Self::Var, s: &Self::Var) -> Self::Var {
        geometry::scale_points(self, x, s)
    }

    /// Adds column `j`'s offset `t[:, j]` to every point of column `j`:
    /// `[3V, N] + [3, N] → [3V, N]`.
    fn add_translation(&mut self, x: &Self::Var, t: &Self::Var) -> Self::Var {
        geometry::add_translation(self, x, t)
    }

    // ---- rotations, chains, skinning (see crate::ops::rigid for conventions) ------

    /// Rotation matrices from Euler angles, `R = Rx(a)·Ry(b)·Rz(c)` on column vectors,
    /// radians: `[3J, N] → [9J, N]` (each 3×3 row-major).
    fn euler_to_rotation(&mut self, angles: &Self::Var) -> Self::Var {
        rigid::euler_to_rotation(self, angles)
    }

    /// Global rigid transforms of a joint tree: local rotations `[9J, N]` about rest joint
    /// positions `[3J, N]`, `L_j = [R_j | t_j − R_j t_j]`, composed `G_j = G_parent ∘ L_j`
    /// → `[12J, N]` (`[R | t]` per joint). `parents[j]` must come before `j`.
    fn rigid_chain(
        &mut self,
        rotations: &Self::Var,
        joints: &Self::Var,
        parents: &[Option<usize>],
    ) -> Self::Var {
        rigid::rigid_chain(self, rotations, joints, parents)
    }

    /// Linear blend skinning `y_v = Σ_j w_vj (R_j x_v + t_j)`: transforms `[12J, N]`,
    /// rest points `[3V, N]`, constant weights `W: [V, J]` → `[3V, N]`.
    fn skin(
        &mut self,
        transforms: &Self::Var,
        rest: &Self::Var,
        weights: &SparseMatrix,
    ) -> Self::Var {
        rigid::skin(self, transforms, rest, weights, None)
    }

    /// Skinning plus a per-column offset in one pass: `y_v = Σ_j w_vj (R_j x_v + t_j) + τ`
    /// for offsets `τ: [3, N]` (as [`Graph::skin`] followed by
    /// [`Graph::add_translation`]).
    fn skin_translate(
        &mut self,
        transforms: &Self::Var,
        rest: &Self::Var,
        weights: &SparseMatrix,
        translation: &Self::Var,
    ) -> Self::Var {
        rigid::skin(self, transforms, rest, weights, Some(translation))
    }
}

/// Converts a faer CSR matrix for use with [`Graph::sparse_matmul`] (see
/// [`SparseMatrix::from_faer`]).
impl From<SparseRowMatRef<'_, usize, f64>> for SparseMatrix {
    fn from(m: SparseRowMatRef<'_, usize, f64>) -> Self {
        SparseMatrix::from_faer(m)
    }
}
