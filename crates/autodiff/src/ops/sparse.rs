//! Products with a constant sparse matrix `S: [r, c]` (CSR, `f64`).
//!
//! - `sparse_matmul(S, X)`: `Y = S·X` for `X: [c, m]`, `Y: [r, m]`.
//! - `sparse_matmul_vec3(S, X)`: `Y = (S ⊗ I₃)·X` for points in the `[3c, m]` layout
//!   (row `3u + d` holds coordinate `d` of point `u`), `Y: [3r, m]`: the same stencil
//!   applied to x, y and z without expanding `S` to three times its entries.
//!
//! - `sparse_sum_squares_vec3(S, X, c)`: `Σ_j ‖(S ⊗ I₃)·x_j − c‖²` → `[1, 1]` (a
//!   smoothness energy such as `Σ‖L φ‖²`, or a curvature misfit against a template's
//!   `c = L x̄`) in one op, keeping the residuals `Y` for backward.
//!
//! Backward: `∂L/∂X += Sᵀ·∂L/∂Y` (for the energy, `2 (Sᵀ ⊗ I₃)·Y` times the output
//! gradient), with `Sᵀ` built once (also CSR) when the matrix is made.
//! Rows are independent, so products run in parallel over columns and row blocks.

use std::sync::Arc;

use faer::sparse::SparseRowMatRef;
use rayon::prelude::*;

use crate::lanes::{LANES, Lanes3, ZERO3, interleave};
use crate::{Graph, Tensor};

/// Why a sparse matrix could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SparseError {
    /// An entry lies outside the stated shape.
    #[error("entry {entry} at ({row}, {col}) lies outside a [{nrows}, {ncols}] matrix")]
    OutOfBounds {
        /// Position of the entry in the input list.
        entry: usize,
        /// Its row.
        row: usize,
        /// Its column.
        col: usize,
        /// Rows of the matrix.
        nrows: usize,
        /// Columns of the matrix.
        ncols: usize,
    },
    /// An entry is NaN or infinite.
    #[error("entry {entry} at ({row}, {col}) is not finite")]
    NotFinite {
        /// Position of the entry in the input list.
        entry: usize,
        /// Its row.
        row: usize,
        /// Its column.
        col: usize,
    },
}

#[derive(Debug)]
struct Csr {
    nrows: usize,
    ncols: usize,
    row_ptr: Vec<usize>,
    col_idx: Vec<usize>,
    val: Vec<f64>,
}

impl Csr {
    /// Builds from in-range triplets; duplicates are summed, columns sorted per row.
    fn from_sorted_triplets(nrows: usize, ncols: usize, mut t: Vec<(usize, usize, f64)>) -> Self {
        t.sort_by_key(|&(r, c, _)| (r, c));
        let mut row_ptr = vec![0; nrows + 1];
        let mut col_idx = Vec::with_capacity(t.len());
        let mut val: Vec<f64> = Vec::with_capacity(t.len());
        let mut last = None;
        for (r, c, v) in t {
            if last == Some((r, c)) {
                *val.last_mut().expect("a previous entry exists") += v;
            } else {
                col_idx.push(c);
                val.push(v);
                row_ptr[r + 1] += 1;
                last = Some((r, c));
            }
        }
        for i in 0..nrows {
            row_ptr[i + 1] += row_ptr[i];
        }
        Self {
            nrows,
            ncols,
            row_ptr,
            col_idx,
            val,
        }
    }

    fn transpose(&self) -> Self {
        let mut t = Vec::with_capacity(self.val.len());
        for i in 0..self.nrows {
            for k in self.row_ptr[i]..self.row_ptr[i + 1] {
                t.push((self.col_idx[k], i, self.val[k]));
            }
        }
        Self::from_sorted_triplets(self.ncols, self.nrows, t)
    }

    /// `out += α (S ⊗ I_block)·x` for one column (`x: [block·ncols]`, `out: [block·nrows]`).
    fn apply_col(&self, block: usize, alpha: f64, x: &[f64], out: &mut [f64], first_row: usize) {
        if block == 3 {
            // Points: a fixed-size inner loop (3× faster than the general one).
            for (l, o) in out.chunks_exact_mut(3).enumerate() {
                let i = first_row + l;
                let r = self.row_ptr[i]..self.row_ptr[i + 1];
                if r.is_empty() {
                    continue;
                }
                let (mut a, mut b, mut c) = (0.0, 0.0, 0.0);
                for (&col, &w) in self.col_idx[r.clone()].iter().zip(&self.val[r]) {
                    let p = &x[3 * col..3 * col + 3];
                    a += w * p[0];
                    b += w * p[1];
                    c += w * p[2];
                }
                o[0] += alpha * a;
                o[1] += alpha * b;
                o[2] += alpha * c;
            }
            return;
        }
        for (l, o) in out.chunks_mut(block).enumerate() {
            let i = first_row + l;
            for k in self.row_ptr[i]..self.row_ptr[i + 1] {
                let (c, w) = (self.col_idx[k], alpha * self.val[k]);
                o.iter_mut()
                    .zip(&x[block * c..block * (c + 1)])
                    .for_each(|(o, x)| *o += w * x);
            }
        }
    }

    /// `out += α (S ⊗ I₃)·X` for the point columns `xs` into `outs` (one pass over the
    /// matrix for all of them: its entries are read once per group of columns).
    fn apply_points_cols(&self, alpha: f64, xs: &[&[f64]], outs: &mut [&mut [f64]]) {
        const MAX: usize = 4;
        debug_assert!(xs.len() == outs.len() && xs.len() <= MAX);
        let nc = xs.len();
        for i in 0..self.nrows {
            let r = self.row_ptr[i]..self.row_ptr[i + 1];
            if r.is_empty() {
                // Empty rows (most of a joint regressor's transpose) leave `out` untouched.
                continue;
            }
            let mut acc = [[0.0; 3]; MAX];
            for (&col, &w) in self.col_idx[r.clone()].iter().zip(&self.val[r]) {
                for (a, x) in acc.iter_mut().zip(xs) {
                    let p = &x[3 * col..3 * col + 3];
                    a[0] += w * p[0];
                    a[1] += w * p[1];
                    a[2] += w * p[2];
                }
            }
            for (o, a) in outs.iter_mut().zip(&acc[..nc]) {
                let o = &mut o[3 * i..3 * i + 3];
                o[0] += alpha * a[0];
                o[1] += alpha * a[1];
                o[2] += alpha * a[2];
            }
        }
    }

    /// `out += α (S ⊗ I_block)·X` for every column of `X` (`out` column-major). Points
    /// (`block = 3`) over many columns go four columns per task, one matrix pass each;
    /// otherwise each column's rows are split into tasks.
    fn apply(&self, block: usize, alpha: f64, x: &Tensor, out: &mut [f64]) {
        const ROWS_PER_TASK: usize = 4096;
        const COLS_PER_TASK: usize = 4;
        let out_rows = block * self.nrows;
        if out_rows == 0 {
            return;
        }
        if block == 3 && x.cols() >= 2 * COLS_PER_TASK * rayon::current_num_threads() {
            out.par_chunks_mut(COLS_PER_TASK * out_rows)
                .enumerate()
                .for_each(|(g, o)| {
                    let mut outs: Vec<&mut [f64]> = o.chunks_mut(out_rows).collect();
                    let xs: Vec<&[f64]> = (0..outs.len())
                        .map(|c| x.col(g * COLS_PER_TASK + c))
                        .collect();
                    self.apply_points_cols(alpha, &xs, &mut outs);
                });
            return;
        }
        out.par_chunks_mut(out_rows).enumerate().for_each(|(j, o)| {
            let xc = x.col(j);
            o.par_chunks_mut(block * ROWS_PER_TASK)
                .enumerate()
                .for_each(|(t, o)| self.apply_col(block, alpha, xc, o, t * ROWS_PER_TASK));
        });
    }
}

/// A constant sparse matrix `[nrows, ncols]` in CSR form, with its transpose kept for
/// backward. Cloning shares the storage.
#[derive(Clone, Debug)]
pub struct SparseMatrix {
    inner: Arc<(Csr, Csr)>,
}

impl SparseMatrix {
    /// Builds `[nrows, ncols]` from `(row, col, value)` entries; duplicates are summed.
    ///
    /// # Errors
    /// [`SparseError`] when an entry lies outside the shape or is not finite.
    pub fn from_triplets(
        nrows: usize,
        ncols: usize,
        triplets: &[(usize, usize, f64)],
    ) -> Result<Self, SparseError> {
        for (entry, &(row, col, v)) in triplets.iter().enumerate() {
            if row >= nrows || col >= ncols {
                return Err(SparseError::OutOfBounds {
                    entry,
                    row,
                    col,
                    nrows,
                    ncols,
                });
            }
            if !v.is_finite() {
                return Err(SparseError::NotFinite { entry, row, col });
            }
        }
        let fwd = Csr::from_sorted_triplets(nrows, ncols, triplets.to_vec());
        let tr = fwd.transpose();
        Ok(Self {
            inner: Arc::new((fwd, tr)),
        })
    }

    /// Copies a faer CSR matrix (its explicit entries; duplicates are summed).
    pub fn from_faer(m: SparseRowMatRef<'_, usize, f64>) -> Self {
        let mut t = Vec::new();
        for i in 0..m.nrows() {
            for (c, &v) in m.col_idx_of_row(i).zip(m.val_of_row(i)) {
                t.push((i, c, v));
            }
        }
        let fwd = Csr::from_sorted_triplets(m.nrows(), m.ncols(), t);
        let tr = fwd.transpose();
        Self {
            inner: Arc::new((fwd, tr)),
        }
    }

    /// Number of rows.
    pub fn nrows(&self) -> usize {
        self.inner.0.nrows
    }

    /// Number of columns.
    pub fn ncols(&self) -> usize {
        self.inner.0.ncols
    }

    /// Number of stored entries.
    pub fn nnz(&self) -> usize {
        self.inner.0.val.len()
    }

    /// Row `i` as (column indices ascending, values).
    pub fn row(&self, i: usize) -> (&[usize], &[f64]) {
        let s = &self.inner.0;
        let r = s.row_ptr[i]..s.row_ptr[i + 1];
        (&s.col_idx[r.clone()], &s.val[r])
    }

    /// `(S ⊗ I_block)·X` as a new tensor.
    pub(crate) fn apply(&self, block: usize, x: &Tensor) -> Tensor {
        let mut out = Tensor::zeros(block * self.nrows(), x.cols());
        self.inner.0.apply(block, 1.0, x, out.as_mut_slice());
        out
    }

    /// `out += α (Sᵀ ⊗ I_block)·Y`.
    pub(crate) fn apply_transpose_into(
        &self,
        block: usize,
        alpha: f64,
        y: &Tensor,
        out: &mut Tensor,
    ) {
        self.inner.1.apply(block, alpha, y, out.as_mut_slice());
    }
}

pub(crate) fn sparse_matmul<G: Graph + ?Sized>(
    g: &mut G,
    s: &SparseMatrix,
    x: &G::Var,
    block: usize,
) -> G::Var {
    let xv = g.value(x);
    assert_eq!(
        xv.rows(),
        block * s.ncols(),
        "sparse_matmul: [{}, {}] sparse (blocks of {block}) against {:?}",
        s.nrows(),
        s.ncols(),
        xv.shape()
    );
    let out = s.apply(block, xv);
    g.record(out, &[x], |v| {
        let x = v[0];
        let s = s.clone();
        Box::new(move |ctx| {
            let dy = ctx.grad_output();
            let (dx, _) = ctx.grad_mut(x);
            s.apply_transpose_into(block, 1.0, dy, dx);
        })
    })
}

impl Csr {
    /// The columns `[lo, hi)` that hold every entry (`0..0` when there are none).
    fn col_span(&self) -> std::ops::Range<usize> {
        match (self.col_idx.iter().min(), self.col_idx.iter().max()) {
            (Some(&lo), Some(&hi)) => lo..hi + 1,
            _ => 0..0,
        }
    }

    /// The rows that hold entries, `[first, last]` (`0..0` when there are none).
    fn row_span(&self) -> std::ops::Range<usize> {
        let first = (0..self.nrows).find(|&i| self.row_ptr[i + 1] > self.row_ptr[i]);
        let last = (0..self.nrows).rfind(|&i| self.row_ptr[i + 1] > self.row_ptr[i]);
        match (first, last) {
            (Some(a), Some(b)) => a..b + 1,
            _ => 0..0,
        }
    }

    /// `(S ⊗ I₃)` applied to interleaved points `x` (entry `u − x_first` is point `u`)
    /// for output row `i`.
    #[inline(always)]
    fn gather_lanes(&self, i: usize, x: &[Lanes3], x_first: usize) -> Lanes3 {
        let r = self.row_ptr[i]..self.row_ptr[i + 1];
        let terms = self.col_idx[r.clone()].iter().zip(&self.val[r]);
        crate::lanes::weighted_gather(x, terms.map(|(&c, &w)| (c - x_first, w)))
    }
}

/// `Σ x²` with eight running sums (two vector registers), not one chain of dependent
/// additions.
fn sum_squares_wide(x: &[f64]) -> f64 {
    let mut acc = [0.0; 8];
    let chunks = x.chunks_exact(8);
    let tail: f64 = chunks.remainder().iter().map(|v| v * v).sum();
    for c in chunks {
        for i in 0..8 {
            acc[i] += c[i] * c[i];
        }
    }
    acc.iter().sum::<f64>() + tail
}

/// `Σ_j ‖(S ⊗ I₃)·x_j − c‖²`, columns in groups of [`LANES`] with each group's points
/// interleaved by lane, so that each of the stencil's gathers and multiply-adds serves
/// all the group's columns at once. The residuals stay interleaved for backward, which
/// gathers them through `Sᵀ` the same way. With `with_l2` the value is `[2, 1]`, the
/// energy and `Σ‖x‖²` (summed as the points are interleaved), and backward adds both
/// gradients in its one pass.
pub(crate) fn sparse_sum_squares_vec3<G: Graph + ?Sized>(
    g: &mut G,
    s: &SparseMatrix,
    x: &G::Var,
    offset: Option<&[f64]>,
    with_l2: bool,
) -> G::Var {
    let xv = g.value(x);
    assert_eq!(
        xv.rows(),
        3 * s.ncols(),
        "sparse_sum_squares_vec3: [{}, {}] sparse (points) against {:?}",
        s.nrows(),
        s.ncols(),
        xv.shape()
    );
    if let Some(c) = offset {
        assert_eq!(
            c.len(),
            3 * s.nrows(),
            "sparse_sum_squares_vec3: offset of {} for {} output rows",
            c.len(),
            3 * s.nrows()
        );
    }
    let (fwd, tr) = (&s.inner.0, &s.inner.1);
    let span = fwd.col_span();
    let n = xv.cols();
    // Per group of columns: its residuals `Y` (interleaved, every row of S), Σ‖Y‖² and
    // Σ‖x‖².
    let groups: Vec<(Vec<Lanes3>, f64, f64)> = (0..n.div_ceil(LANES))
        .into_par_iter()
        .map(|grp| {
            let cols = grp * LANES..(grp * LANES + LANES).min(n);
            let lanes = cols.len();
            let xs: Vec<&[f64]> = cols.map(|j| xv.col(j)).collect();
            let t = interleave(&xs, span.clone());
            let l2 = if !with_l2 {
                0.0
            } else if span == (0..s.ncols()) {
                // Every point is interleaved (lanes past the group's columns are zero):
                // sum the squares there, in cache, with twelve running sums.
                let mut acc = ZERO3;
                for p in &t {
                    for (a, q) in acc.as_flattened_mut().iter_mut().zip(p.as_flattened()) {
                        *a += q * q;
                    }
                }
                acc.as_flattened().iter().sum()
            } else {
                xs.iter().map(|x| sum_squares_wide(x)).sum()
            };
            // One running sum per coordinate and lane (twelve independent chains).
            let mut sum = ZERO3;
            let y: Vec<Lanes3> = (0..fwd.nrows)
                .map(|i| {
                    let mut y = fwd.gather_lanes(i, &t, span.start);
                    for d in 0..3 {
                        let c = offset.map_or(0.0, |c| c[3 * i + d]);
                        for (l, y) in y[d].iter_mut().enumerate() {
                            *y = if l < lanes { *y - c } else { 0.0 };
                            sum[d][l] += *y * *y;
                        }
                    }
                    y
                })
                .collect();
            (y, sum.iter().flatten().sum(), l2)
        })
        .collect();
    let energy: f64 = groups.iter().map(|(_, s, _)| s).sum();
    let value = if with_l2 {
        let l2: f64 = groups.iter().map(|(_, _, l)| l).sum();
        Tensor::from_vec(2, 1, vec![energy, l2])
    } else {
        Tensor::scalar(energy)
    };
    let (out_rows, tr_span) = (xv.rows(), tr.row_span());
    g.record(value, &[x], |v| {
        let x = v[0];
        let s = s.clone();
        Box::new(move |ctx| {
            let gbar = ctx.grad_output();
            let alpha = 2.0 * gbar.get(0, 0);
            let beta = if with_l2 { 2.0 * gbar.get(1, 0) } else { 0.0 };
            let xv = ctx.value(x);
            let tr = &s.inner.1;
            // ∂/∂x_j = 2ḡ (Sᵀ ⊗ I₃)·y_j (+ 2ḡ_l2 x_j): rows of Sᵀ (points) gather the
            // residuals.
            let point_grad = |grp: usize, u: usize, y: &[Lanes3]| {
                let acc = if tr_span.contains(&u) && tr.row_ptr[u] < tr.row_ptr[u + 1] {
                    tr.gather_lanes(u, y, 0)
                } else {
                    ZERO3
                };
                move |l: usize| {
                    let mut d = [alpha * acc[0][l], alpha * acc[1][l], alpha * acc[2][l]];
                    if with_l2 {
                        let p = &xv.col(grp * LANES + l)[3 * u..3 * u + 3];
                        d = [d[0] + beta * p[0], d[1] + beta * p[1], d[2] + beta * p[2]];
                    }
                    d
                }
            };
            if !ctx.has_grad(x) {
                // The first gradient of `x`: written in one pass, without a zero fill.
                let items: Vec<&Vec<Lanes3>> = groups.iter().map(|(y, _, _)| y).collect();
                let dx = Tensor::from_par_column_groups_push(
                    out_rows,
                    xv.cols(),
                    LANES,
                    items,
                    |grp, y, ws| {
                        for u in 0..out_rows / 3 {
                            let d = point_grad(grp, u, y);
                            for (l, w) in ws.iter_mut().enumerate() {
                                w.push3(d(l));
                            }
                        }
                    },
                );
                ctx.accumulate(x, dx);
                return;
            }
            let (dx, _) = ctx.grad_mut(x);
            dx.as_mut_slice()
                .par_chunks_mut(LANES * out_rows)
                .zip(&groups)
                .enumerate()
                .for_each(|(grp, (o, (y, _, _)))| {
                    let mut outs: Vec<&mut [f64]> = o.chunks_mut(out_rows).collect();
                    let rows = if with_l2 {
                        0..out_rows / 3
                    } else {
                        tr_span.clone()
                    };
                    for u in rows {
                        let d = point_grad(grp, u, y);
                        for (l, o) in outs.iter_mut().enumerate() {
                            let (o, d) = (&mut o[3 * u..3 * u + 3], d(l));
                            o[0] += d[0];
                            o[1] += d[1];
                            o[2] += d[2];
                        }
                    }
                });
        })
    })
}
