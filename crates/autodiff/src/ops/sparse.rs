//! Products with a constant sparse matrix `S: [r, c]` (CSR, `f64`).
//!
//! - `sparse_matmul(S, X)`: `Y = S·X` for `X: [c, m]`, `Y: [r, m]`.
//! - `sparse_matmul_vec3(S, X)`: `Y = (S ⊗ I₃)·X` for points in the `[3c, m]` layout
//!   (row `3u + d` holds coordinate `d` of point `u`), `Y: [3r, m]`: the same stencil
//!   applied to x, y and z without expanding `S` to three times its entries.
//!
//! - `sparse_sum_squares_vec3(S, X, c)`: `Σ_j ‖(S ⊗ I₃)·x_j − c‖²` → `[1, 1]` (a
//!   smoothness energy such as `Σ‖L φ‖²`, or a curvature misfit against a template's
//!   `c = L x̄`) in one op that keeps nothing but its input for backward.
//! - `sparse_energy_and_l2_loss(S, X, w)`: `w_s Σ_j ‖(S ⊗ I₃)·x_j‖² + w_l Σ‖X‖²` → `[1, 1]`
//!   as a loss takes these penalties, its gradient computed with its value in one pass.
//!
//! Backward: `∂L/∂X += Sᵀ·∂L/∂Y`, with `Sᵀ` built once (also CSR) when the matrix is
//! made; for the energy, `2 ((SᵀS ⊗ I₃)·x_j − (Sᵀ ⊗ I₃)·c)` times the output gradient,
//! with the Gram matrix `SᵀS` built once, on first use.
//! Rows are independent, so products run in parallel over columns and row blocks.

use std::sync::{Arc, OnceLock};

use faer::sparse::SparseRowMatRef;
use rayon::prelude::*;

use crate::tensor::ColumnWriter;
use crate::{Graph, Tensor};

mod gram_pass;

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
    /// The rows that hold an entry, in order (a joint regressor's transpose has 2,057 of
    /// ICT's 26,719, so its products visit only these).
    filled: Vec<usize>,
}

/// The rows of `row_ptr` that hold an entry.
fn filled_rows(row_ptr: &[usize]) -> Vec<usize> {
    (0..row_ptr.len().saturating_sub(1))
        .filter(|&i| row_ptr[i + 1] > row_ptr[i])
        .collect()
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
            filled: filled_rows(&row_ptr),
            row_ptr,
            col_idx,
            val,
        }
    }

    /// `SᵀS` (`[ncols, ncols]`) from `S` (`self`) and its transpose `tr`: row `u` sums
    /// `S[v, u]·S[v, :]` over the rows `v` that hold column `u`.
    fn gram(&self, tr: &Csr) -> Self {
        let c = self.ncols;
        let (mut acc, mut seen) = (vec![0.0; c], vec![usize::MAX; c]);
        let (mut row_ptr, mut col_idx, mut val) = (Vec::with_capacity(c + 1), vec![], vec![]);
        let mut cols: Vec<usize> = Vec::new();
        row_ptr.push(0);
        for u in 0..c {
            cols.clear();
            for k in tr.row_ptr[u]..tr.row_ptr[u + 1] {
                let (v, a) = (tr.col_idx[k], tr.val[k]);
                for m in self.row_ptr[v]..self.row_ptr[v + 1] {
                    let w = self.col_idx[m];
                    if seen[w] != u {
                        seen[w] = u;
                        acc[w] = 0.0;
                        cols.push(w);
                    }
                    acc[w] += a * self.val[m];
                }
            }
            cols.sort_unstable();
            col_idx.extend_from_slice(&cols);
            val.extend(cols.iter().map(|&w| acc[w]));
            row_ptr.push(col_idx.len());
        }
        Self {
            nrows: c,
            ncols: c,
            filled: filled_rows(&row_ptr),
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
        // Empty rows (most of a joint regressor's transpose) leave `out` untouched.
        for &i in &self.filled {
            let r = self.row_ptr[i]..self.row_ptr[i + 1];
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
    inner: Arc<Inner>,
}

/// The matrix, its transpose and, once an energy op has asked for it, `SᵀS`.
#[derive(Debug)]
struct Inner {
    fwd: Csr,
    tr: Csr,
    gram: OnceLock<Csr>,
}

impl Inner {
    fn new(fwd: Csr) -> Self {
        let tr = fwd.transpose();
        Self {
            fwd,
            tr,
            gram: OnceLock::new(),
        }
    }

    /// `SᵀS` (`[ncols, ncols]`), built on first use.
    fn gram(&self) -> &Csr {
        self.gram.get_or_init(|| self.fwd.gram(&self.tr))
    }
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
        Ok(Self {
            inner: Arc::new(Inner::new(fwd)),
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
        Self {
            inner: Arc::new(Inner::new(fwd)),
        }
    }

    /// Number of rows.
    pub fn nrows(&self) -> usize {
        self.inner.fwd.nrows
    }

    /// Number of columns.
    pub fn ncols(&self) -> usize {
        self.inner.fwd.ncols
    }

    /// Number of stored entries.
    pub fn nnz(&self) -> usize {
        self.inner.fwd.val.len()
    }

    /// The values of the rows `rows`, row after row (each row's in column order).
    #[inline]
    pub(crate) fn row_values(&self, rows: std::ops::Range<usize>) -> &[f64] {
        let s = &self.inner.fwd;
        &s.val[s.row_ptr[rows.start]..s.row_ptr[rows.end]]
    }

    /// Row `i` as (column indices ascending, values).
    #[inline]
    pub fn row(&self, i: usize) -> (&[usize], &[f64]) {
        let s = &self.inner.fwd;
        let r = s.row_ptr[i]..s.row_ptr[i + 1];
        (&s.col_idx[r.clone()], &s.val[r])
    }

    /// `(S ⊗ I_block)·X` as a new tensor.
    pub(crate) fn apply(&self, block: usize, x: &Tensor) -> Tensor {
        let mut out = Tensor::zeros(block * self.nrows(), x.cols());
        self.inner.fwd.apply(block, 1.0, x, out.as_mut_slice());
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
        self.inner.tr.apply(block, alpha, y, out.as_mut_slice());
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
    /// The rows that hold entries, `[first, last]` (`0..0` when there are none).
    fn row_span(&self) -> std::ops::Range<usize> {
        let first = (0..self.nrows).find(|&i| self.row_ptr[i + 1] > self.row_ptr[i]);
        let last = (0..self.nrows).rfind(|&i| self.row_ptr[i + 1] > self.row_ptr[i]);
        match (first, last) {
            (Some(a), Some(b)) => a..b + 1,
            _ => 0..0,
        }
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

/// Four point columns, each `[3c]` (point `u` at `3u..3u + 3`); a group of fewer
/// columns repeats its last one.
type Quad<'a> = [&'a [f64]; 4];

/// The columns `k·4..` of `t` as a [`Quad`] (`k·4 < t.cols()`).
fn quad(t: &Tensor, k: usize) -> Quad<'_> {
    let last = t.cols() - 1;
    std::array::from_fn(|l| t.col((4 * k + l).min(last)))
}

/// What [`for_rows4`] does with each row it computes. The kernels call it inside their
/// row loop, so implementations are `#[inline(always)]`: a closure there was compiled as
/// a call per row, with the four accumulators spilled around it.
trait RowSink {
    /// Row `i` of four columns: `p[l] = [x, y, z, _]` for column `l` (the fourth entry is
    /// not a value).
    fn row(&mut self, i: usize, p: &[[f64; 4]; 4]);
}

/// Rows `rows` of `(S ⊗ I₃)` applied to the four point columns `xs`, each handed to `f`.
#[inline(always)]
fn for_rows4(
    csr: &Csr,
    avx2: bool,
    rows: std::ops::Range<usize>,
    xs: Quad<'_>,
    f: &mut impl RowSink,
) {
    assert!(
        rows.end <= csr.nrows && xs.iter().all(|x| x.len() >= 3 * csr.ncols),
        "for_rows4: rows {rows:?} of a [{}, {}] matrix against columns of {}",
        csr.nrows,
        csr.ncols,
        xs[0].len()
    );
    #[cfg(target_arch = "x86_64")]
    if avx2 {
        #[allow(
            unsafe_code,
            reason = "`avx2` is true only where the CPU's AVX2 and FMA support was detected"
        )]
        // SAFETY: `avx2_fma_detected` found both features `for_rows4_avx2` is built for.
        unsafe {
            return for_rows4_avx2(csr, rows, xs, f);
        }
    }
    let _ = avx2;
    for_rows4_portable(csr, rows, xs, f);
}

/// [`for_rows4`] in plain Rust.
#[inline(always)]
fn for_rows4_portable(csr: &Csr, rows: std::ops::Range<usize>, xs: Quad<'_>, f: &mut impl RowSink) {
    for i in rows {
        let mut a = [[0.0; 4]; 4];
        for k in csr.row_ptr[i]..csr.row_ptr[i + 1] {
            let (c, w) = (csr.col_idx[k], csr.val[k]);
            for (a, x) in a.iter_mut().zip(xs) {
                let p = &x[3 * c..3 * c + 3];
                a[0] += w * p[0];
                a[1] += w * p[1];
                a[2] += w * p[2];
            }
        }
        f.row(i, &a);
    }
}

/// [`for_rows4`] with AVX2 and FMA: each stencil term is one four-wide load per column
/// (its fourth lane, the next point's x, unused; masked for the last point) and one
/// multiply-add.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn for_rows4_avx2(csr: &Csr, rows: std::ops::Range<usize>, xs: Quad<'_>, f: &mut impl RowSink) {
    use std::arch::x86_64::{
        _mm256_fmadd_pd, _mm256_loadu_pd, _mm256_maskload_pd, _mm256_set1_pd, _mm256_setr_epi64x,
        _mm256_setzero_pd, _mm256_storeu_pd,
    };
    let mask = _mm256_setr_epi64x(-1, -1, -1, 0);
    for i in rows {
        let mut a = [_mm256_setzero_pd(); 4];
        let r = csr.row_ptr[i]..csr.row_ptr[i + 1];
        let (cols, vals) = (&csr.col_idx[r.clone()], &csr.val[r]);
        // Columns are sorted, so the last is the row's largest: when it is not the last
        // point, every term may load four values.
        let inner = cols.last().is_some_and(|&c| c + 1 < csr.ncols);
        for (&c, &w) in cols.iter().zip(vals) {
            let w = _mm256_set1_pd(w);
            for (a, x) in a.iter_mut().zip(xs) {
                #[allow(unsafe_code, reason = "loads of in-bounds values")]
                // SAFETY: `c < ncols` (every stored column index is checked when the
                // matrix is built) and `for_rows4` checked `x.len() ≥ 3·ncols`, so
                // `x[3c..3c + 3]` is in bounds, and so is `x[3c + 3]` when `c + 1 <
                // ncols`; otherwise the mask keeps the fourth lane unread.
                let p = unsafe {
                    let q = x.as_ptr().add(3 * c);
                    if inner {
                        _mm256_loadu_pd(q)
                    } else {
                        _mm256_maskload_pd(q, mask)
                    }
                };
                *a = _mm256_fmadd_pd(w, p, *a);
            }
        }
        let mut out = [[0.0; 4]; 4];
        for (o, a) in out.iter_mut().zip(a) {
            #[allow(unsafe_code, reason = "a store into a local array of four")]
            // SAFETY: `o` is four `f64`s, the width of the store.
            unsafe {
                _mm256_storeu_pd(o.as_mut_ptr(), a)
            };
        }
        f.row(i, &out);
    }
}

/// The energy's forward sink: `Σ‖p − c_i‖²` per lane, over the group's `lanes` columns.
struct EnergySink<'a> {
    offset: Option<&'a [f64]>,
    lanes: usize,
    e: [[f64; 4]; 4],
}

impl RowSink for EnergySink<'_> {
    #[inline(always)]
    fn row(&mut self, i: usize, p: &[[f64; 4]; 4]) {
        let c = self
            .offset
            .map_or([0.0; 4], |c| [c[3 * i], c[3 * i + 1], c[3 * i + 2], 0.0]);
        // All four lanes and entries, four-wide (the sums take the values' entries of
        // the group's columns).
        for (p, e) in p.iter().zip(&mut self.e) {
            for d in 0..4 {
                let y = p[d] - c[d];
                e[d] += y * y;
            }
        }
    }
}

impl EnergySink<'_> {
    /// `Σ‖y‖²` over the group's columns.
    fn total(&self) -> f64 {
        self.e[..self.lanes]
            .iter()
            .map(|e| e[0] + e[1] + e[2])
            .sum()
    }
}

/// Where the energy's gradient goes: point `u` of lane `l` is `d`.
trait GradOut {
    fn put(&mut self, u: usize, l: usize, d: [f64; 3]);
}

/// Into a fresh gradient, pushed in order.
impl GradOut for &mut [ColumnWriter<'_>] {
    #[inline(always)]
    fn put(&mut self, _: usize, l: usize, d: [f64; 3]) {
        if let Some(w) = self.get_mut(l) {
            w.push3(d);
        }
    }
}

/// Added into an existing gradient's columns.
impl GradOut for Vec<&mut [f64]> {
    #[inline(always)]
    fn put(&mut self, u: usize, l: usize, d: [f64; 3]) {
        if let Some(o) = self.get_mut(l) {
            let o = &mut o[3 * u..3 * u + 3];
            o[0] += d[0];
            o[1] += d[1];
            o[2] += d[2];
        }
    }
}

/// The energy's backward sink, on rows of `SᵀS`: `α (a − b_u) (+ β x_l[u])` for every
/// lane, `b = (Sᵀ ⊗ I₃)·c`.
struct GradSink<'a, O> {
    xs: Quad<'a>,
    b: Option<&'a [f64]>,
    alpha: f64,
    beta: Option<f64>,
    out: O,
}

impl<'a, O: GradOut> GradSink<'a, O> {
    fn new(xs: Quad<'a>, b: Option<&'a [f64]>, alpha: f64, beta: Option<f64>, out: O) -> Self {
        Self {
            xs,
            b,
            alpha,
            beta,
            out,
        }
    }

    /// The gradient at the points `rows` (rows of `gram`, the Gram matrix `SᵀS`).
    fn run(mut self, gram: &Csr, avx2: bool, rows: std::ops::Range<usize>) {
        let xs = self.xs;
        for_rows4(gram, avx2, rows, xs, &mut self);
    }
}

impl<O: GradOut> RowSink for GradSink<'_, O> {
    #[inline(always)]
    fn row(&mut self, u: usize, a: &[[f64; 4]; 4]) {
        let b = self
            .b
            .map_or([0.0; 4], |b| [b[3 * u], b[3 * u + 1], b[3 * u + 2], 0.0]);
        for (l, (a, x)) in a.iter().zip(self.xs).enumerate() {
            // Four-wide, as the kernel's accumulators are (the fourth entry is dropped).
            let mut d = [0.0; 4];
            for k in 0..4 {
                d[k] = self.alpha * (a[k] - b[k]);
            }
            if let Some(beta) = self.beta {
                let q = &x[3 * u..3 * u + 3];
                let q = [q[0], q[1], q[2], 0.0];
                for k in 0..4 {
                    d[k] += beta * q[k];
                }
            }
            self.out.put(u, l, [d[0], d[1], d[2]]);
        }
    }
}

/// `Σ_j ‖(S ⊗ I₃)·x_j − c‖²`, four columns per task, straight on the column-major
/// points: each stencil term reads its point's three contiguous values in every column
/// of the group. The residuals are not kept: the gradient `2 (Sᵀ ⊗ I₃)(y_j)` is
/// `2 ((SᵀS ⊗ I₃)·x_j − (Sᵀ ⊗ I₃)·c)`, one pass over `x` with the Gram matrix (built once
/// per matrix), so forward only reads `x` and backward reads it and writes `∂L/∂x`. With
/// `with_l2` the value is `[2, 1]`, the energy and `Σ‖x‖²` (summed per group right after
/// its stencil pass, while the columns are in cache), and backward adds both gradients in
/// its one pass.
///
/// `avx2` picks the kernel (true only where [`crate::ops::avx2_fma_detected`] found the
/// features).
pub(crate) fn sparse_sum_squares_vec3<G: Graph + ?Sized>(
    g: &mut G,
    s: &SparseMatrix,
    x: &G::Var,
    offset: Option<&[f64]>,
    with_l2: bool,
    avx2: bool,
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
    let [energy, l2] = stencil_sums(s, xv, offset, with_l2, avx2);
    let value = if with_l2 {
        Tensor::from_vec(2, 1, vec![energy, l2])
    } else {
        Tensor::scalar(energy)
    };
    // `b = (Sᵀ ⊗ I₃)·c`, the offset's part of the gradient.
    let b = offset.map(|c| {
        let mut b = vec![0.0; 3 * s.ncols()];
        s.inner.tr.apply_col(3, 1.0, c, &mut b, 0);
        b
    });
    let (out_rows, tr_span) = (xv.rows(), s.inner.tr.row_span());
    g.record(value, &[x], |v| {
        let x = v[0];
        let s = s.clone();
        Box::new(move |ctx| {
            let gbar = ctx.grad_output();
            let alpha = 2.0 * gbar.get(0, 0);
            let beta = if with_l2 { 2.0 * gbar.get(1, 0) } else { 0.0 };
            let xv = ctx.value(x);
            let gram = s.inner.gram();
            let groups = xv.cols().div_ceil(4);
            let b = b.as_deref();
            let beta = with_l2.then_some(beta);
            if !ctx.has_grad(x) {
                // The first gradient of `x`: written in one pass, without a zero fill.
                let dx = Tensor::from_par_column_groups_push(
                    out_rows,
                    xv.cols(),
                    4,
                    vec![(); groups],
                    |k, (), ws| {
                        let sink = GradSink::new(quad(xv, k), b, alpha, beta, ws);
                        sink.run(gram, avx2, 0..out_rows / 3);
                    },
                );
                ctx.accumulate(x, dx);
                return;
            }
            let (dx, _) = ctx.grad_mut(x);
            dx.as_mut_slice()
                .par_chunks_mut(4 * out_rows)
                .enumerate()
                .for_each(|(k, o)| {
                    let outs: Vec<&mut [f64]> = o.chunks_mut(out_rows).collect();
                    // Points no row of S holds have no energy gradient.
                    let rows = if with_l2 {
                        0..out_rows / 3
                    } else {
                        tr_span.clone()
                    };
                    GradSink::new(quad(xv, k), b, alpha, beta, outs).run(gram, avx2, rows);
                });
        })
    })
}

/// `w_s Σ_j ‖(S ⊗ I₃)·x_j‖² + w_l Σ‖x‖²` (`[1, 1]`) and the two sums apart, for a loss
/// that takes these penalties with the weights `[w_s, w_l]` (a zero turns a penalty off
/// in the sum, not in the parts). The value of [`sparse_sum_squares_vec3`] with `with_l2`,
/// weighted; but where `x` wants a gradient, the gradient `2 w_s (SᵀS ⊗ I₃)·x + 2 w_l x`
/// is computed in forward, in the Gram pass that backward would run, and the energy is
/// read off the same pass as `Σ_u x_u·((SᵀS ⊗ I₃)·x)_u`: one pass over `x` instead of a
/// stencil pass forward and a Gram pass backward. Backward scales the stored gradient by
/// the adjoint (nothing to do when it is 1); a second backward over the same tape runs
/// the pass again. Without a gradient the value comes from the stencil pass.
pub(crate) fn sparse_energy_and_l2_loss<G: Graph + ?Sized>(
    g: &mut G,
    s: &SparseMatrix,
    x: &G::Var,
    weights: [f64; 2],
    avx2: bool,
) -> (G::Var, [f64; 2]) {
    let xv = g.value(x);
    assert_eq!(
        xv.rows(),
        3 * s.ncols(),
        "sparse_energy_and_l2_loss: [{}, {}] sparse (points) against {:?}",
        s.nrows(),
        s.ncols(),
        xv.shape()
    );
    let (parts, grad) = if g.wants_grad(x) {
        let (parts, dx) = energy_gram_pass(s, xv, weights, avx2);
        (parts, Some(dx))
    } else {
        (stencil_sums(s, xv, None, true, avx2), None)
    };
    let value = weights[0] * parts[0] + weights[1] * parts[1];
    let stored = std::sync::Mutex::new(grad);
    let var = g.record(Tensor::scalar(value), &[x], |v| {
        let x = v[0];
        let s = s.clone();
        Box::new(move |ctx| {
            let k = ctx.grad_output().item();
            let taken = stored
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner)
                .take();
            let dx = taken.unwrap_or_else(|| energy_gram_pass(&s, ctx.value(x), weights, avx2).1);
            ctx.accumulate(x, dx.scaled(k));
        })
    });
    (var, parts)
}

/// `[Σ_j ‖(S ⊗ I₃)·x_j − c‖², Σ‖x‖²]` from the stencil (the second zero unless
/// `with_l2`), four columns per task, summed in group order.
fn stencil_sums(
    s: &SparseMatrix,
    xv: &Tensor,
    offset: Option<&[f64]>,
    with_l2: bool,
    avx2: bool,
) -> [f64; 2] {
    let fwd = &s.inner.fwd;
    let n = xv.cols();
    let mut sums = vec![[0.0f64; 2]; n.div_ceil(4)];
    sums.par_iter_mut().enumerate().for_each(|(k, sum)| {
        let xs = quad(xv, k);
        let lanes = (n - 4 * k).min(4);
        let mut sink = EnergySink {
            offset,
            lanes,
            e: [[0.0; 4]; 4],
        };
        for_rows4(fwd, avx2, 0..fwd.nrows, xs, &mut sink);
        sum[0] = sink.total();
        if with_l2 {
            sum[1] = xs[..lanes].iter().map(|x| sum_squares_wide(x)).sum();
        }
    });
    [
        sums.iter().map(|s| s[0]).sum(),
        sums.iter().map(|s| s[1]).sum(),
    ]
}

/// `[Σ_j x_j·(SᵀS ⊗ I₃)·x_j, Σ‖x‖²]` and the gradient `2 w_s (SᵀS ⊗ I₃)·x + 2 w_l x`
/// (fresh, `[3c, m]`), in one pass over `x` with the Gram matrix, four columns per task
/// interleaved ([`gram_pass`]).
fn energy_gram_pass(
    s: &SparseMatrix,
    xv: &Tensor,
    weights: [f64; 2],
    avx2: bool,
) -> ([f64; 2], Tensor) {
    let ab = [2.0 * weights[0], 2.0 * weights[1]];
    gram_pass::energy_gram_pass(s.inner.gram(), xv, ab, avx2)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gradcheck::random_tensor;
    use crate::{NoTape, Tape};

    /// A random `[r, c]` matrix with about a third of its entries set, always including
    /// the last column (the point the AVX2 kernel loads masked).
    pub(super) fn random_sparse(r: usize, c: usize, seed: u64) -> SparseMatrix {
        let v = random_tensor(r, c, seed);
        let mut t = Vec::new();
        for i in 0..r {
            for j in 0..c {
                let x = v.get(i, j);
                if x.abs() < 0.35 || j == c - 1 {
                    t.push((i, j, 3.0 * x));
                }
            }
        }
        SparseMatrix::from_triplets(r, c, &t).expect("in range")
    }

    #[test]
    fn the_gram_matrix_is_s_transpose_s() {
        for (r, c, seed) in [(7, 5, 1), (3, 9, 2), (12, 12, 3)] {
            let s = random_sparse(r, c, seed);
            let g = s.inner.gram();
            let dense = |i: usize, j: usize| {
                let (cols, vals) = s.row(i);
                cols.iter().position(|&k| k == j).map_or(0.0, |k| vals[k])
            };
            for u in 0..c {
                let row = g.row_ptr[u]..g.row_ptr[u + 1];
                assert!(g.col_idx[row.clone()].is_sorted(), "row {u} sorted");
                for w in 0..c {
                    let want: f64 = (0..r).map(|i| dense(i, u) * dense(i, w)).sum();
                    let got = g.col_idx[row.clone()]
                        .iter()
                        .position(|&k| k == w)
                        .map_or(0.0, |k| g.val[g.row_ptr[u] + k]);
                    assert!(
                        (got - want).abs() <= 1e-12 * (1.0 + want.abs()),
                        "({u}, {w})"
                    );
                }
            }
        }
    }

    /// The weighted energy op against the `[energy, L2]` op it sums: value, parts,
    /// gradient (adjoint 1 as in a loss, and another), a second backward over the same
    /// tape, and the value without a tape (the stencil pass instead of the Gram pass).
    #[test]
    fn the_energy_loss_is_the_weighted_energy_and_l2() {
        for (r, c, m, seed) in [(9, 9, 7, 1), (5, 11, 4, 2), (13, 6, 9, 3)] {
            let s = random_sparse(r, c, seed);
            let x = random_tensor(3 * c, m, seed ^ 7);
            let w = [0.7, 1.3];
            let close = |a: f64, b: f64| (a - b).abs() <= 1e-12 * b.abs().max(1.0);
            let kernels = [false, crate::ops::avx2_fma_detected()];
            for (k, avx2) in [1.0, -0.6]
                .into_iter()
                .flat_map(|k| kernels.map(|a| (k, a)))
            {
                let mut t = Tape::new();
                let p = t.param(x.clone());
                let both = sparse_sum_squares_vec3(&mut t, &s, &p, None, true, avx2);
                let want = [t.value(&both).get(0, 0), t.value(&both).get(1, 0)];
                let seed = Tensor::from_vec(2, 1, vec![k * w[0], k * w[1]]);
                let grad_want = t.backward_with(both, seed).wrt(p).unwrap().clone();
                let (e, parts) = sparse_energy_and_l2_loss(&mut t, &s, &p, w, avx2);
                let case = format!("[{r}, {c}], m = {m}, adjoint {k}, avx2 {avx2}");
                assert!(
                    close(parts[0], want[0]) && close(parts[1], want[1]),
                    "{case}"
                );
                assert!(
                    close(t.value(&e).item(), w[0] * want[0] + w[1] * want[1]),
                    "{case}"
                );
                let (none, parts_none) = sparse_energy_and_l2_loss(&mut NoTape, &s, &x, w, avx2);
                assert!(close(parts_none[0], want[0]) && close(parts_none[1], want[1]));
                assert!(close(none.item(), t.value(&e).item()), "{case}");
                let e = t.scale(&e, k);
                let grad = t.backward(e).wrt(p).unwrap().clone();
                let scale = grad_want.max_abs();
                for (a, b) in grad.as_slice().iter().zip(grad_want.as_slice()) {
                    assert!((a - b).abs() <= 1e-12 * scale, "{case}: {a} vs {b}");
                }
                assert_eq!(
                    t.backward(e).wrt(p).unwrap(),
                    &grad,
                    "{case}: second backward"
                );
            }
        }
    }

    #[test]
    fn the_avx2_energy_kernels_agree_with_the_portable_ones() {
        if !crate::ops::avx2_fma_detected() {
            return;
        }
        // Column counts with whole and partial groups of four, square and not.
        for (r, c, m, seed) in [(9, 9, 7, 1), (5, 11, 4, 2), (13, 6, 9, 3)] {
            let s = random_sparse(r, c, seed);
            let x = random_tensor(3 * c, m, seed ^ 7);
            let offset = random_tensor(3 * r, 1, seed ^ 9).into_vec();
            for (with_offset, with_l2) in [(false, false), (true, false), (false, true)] {
                let run = |avx2: bool| {
                    let mut t = Tape::new();
                    let p = t.param(x.clone());
                    let c = with_offset.then_some(offset.as_slice());
                    let e = sparse_sum_squares_vec3(&mut t, &s, &p, c, with_l2, avx2);
                    let seed = Tensor::from_fn(t.value(&e).rows(), 1, |i, _| 1.0 + i as f64);
                    let value = t.value(&e).clone();
                    let grad = t.backward_with(e, seed).wrt(p).expect("grad").clone();
                    (value, grad)
                };
                let ((va, ga), (vb, gb)) = (run(true), run(false));
                let close = |a: &Tensor, b: &Tensor| {
                    let scale = 1.0 + b.max_abs();
                    a.as_slice()
                        .iter()
                        .zip(b.as_slice())
                        .all(|(a, b)| (a - b).abs() <= 1e-12 * scale)
                };
                let case = format!("[{r}, {c}], m = {m}, offset {with_offset}, l2 {with_l2}");
                assert!(close(&va, &vb), "value, {case}: {va:?} vs {vb:?}");
                assert!(close(&ga, &gb), "gradient, {case}");
            }
        }
    }
}
