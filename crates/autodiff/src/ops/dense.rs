//! Dense matrix product `C = A·B`, `A: [m, k]`, `B: [k, n]`, `C: [m, n]`, on faer's GEMM,
//! and the affine product `Y = D + A·B` (`D: [m, n]`, or a column `[m, 1]` added to every
//! column), whose product accumulates into a copy of `D`: one pass over the output
//! instead of a product, a sum and a temporary.
//!
//! Backward: `∂L/∂A += ∂L/∂C · Bᵀ` and `∂L/∂B += Aᵀ · ∂L/∂C`, each one GEMM on faer's
//! transposed views (no transposed copies), written straight into the gradient buffer;
//! the product for an input that leads to no param is skipped. `∂L/∂D` is `∂L/∂Y` itself
//! (shared, not copied), or its row sums for a broadcast column.
//!
//! Parallelism ([`product`]): faer's own threading runs at 22–24 GFLOP/s on this project's
//! tall-skinny shapes (`[80157, 53]·[53, 101]` on 2 cores); splitting the tall dimension
//! into independent blocks, each a sequential faer product on one rayon thread, runs the
//! same products 1.3–1.7× faster. Tall outputs are split by rows; a small output with a
//! tall inner dimension (`Aᵀ·B`) is split along the inner dimension into one partial
//! product per thread, added in a fixed order. The affine ops' backward runs its two
//! products, `∂A = ∂Y·Bᵀ` and `∂B = Aᵀ·∂Y`, in one pass over blocks of 2,048 rows
//! instead: each block of `∂Y` is read from memory once for both, and each block's part
//! of `∂B` is kept and the parts summed in block order, so the bits do not depend on the
//! thread count.
//!
//! In `f64` the row blocks' tall, thin products with a small right factor — the affine
//! forward's `A_r·B` and the backward's `∂Y_r·Bᵀ` — run on this crate's own kernel
//! (`ops/tall.rs`), which copies `A` in small chunks instead of packing whole blocks;
//! `Aᵀ·∂Y` stays on faer. The pair's second product may instead take a constant `E`
//! kept by blocks of rows, each with the columns above a floor ([`BlockRows`],
//! `ops/block_rows.rs`), and multiply block by block.
//!
//! `f32` products ([`Graph::matmul_add_f32`]) run one part of rows per task: the task
//! rounds its rows of `A` (or of `∂L/∂Y`) to `f32` while they are in cache, multiplies,
//! and adds the result into its rows of the `f64` output, so `∂L/∂Y` is never rounded
//! whole. Forward keeps its rounded rows of `A` for backward's `Aᵀ·∂L/∂Y` (half the
//! bytes of `A`, read instead of `A` itself).

use std::ops::Range;
use std::sync::Arc;

use faer::linalg::matmul::matmul as gemm;
use faer::{Accum, Mat, MatMut, MatRef, Par};
use rayon::prelude::*;

use super::block_rows::BlockRows;
use super::tall::{Base, Line, PackedB, add_product};
use super::{gemm_par, with_scratch};
use crate::{Graph, Tensor};

/// Rows per block of a row-split product.
const ROW_BLOCK: usize = 2048;

/// `out = A·B` ([`Accum::Replace`]) or `out += A·B` ([`Accum::Add`]), parallel as the
/// module docs describe; small products run sequentially.
pub fn product<T: Scalar>(
    mut out: MatMut<'_, T>,
    accum: Accum,
    a: MatRef<'_, T>,
    b: MatRef<'_, T>,
) {
    let one = T::from_f64(1.0);
    let (m, k, n) = (a.nrows(), a.ncols(), b.ncols());
    let threads = rayon::current_num_threads();
    if m * k * n < 1 << 18 || threads == 1 {
        gemm(out, accum, a, b, one, Par::Seq);
    } else if m >= 2 * ROW_BLOCK {
        let mut blocks = Vec::with_capacity(m.div_ceil(ROW_BLOCK));
        let mut rest = out;
        let mut r0 = 0;
        while rest.nrows() > 0 {
            let len = rest.nrows().min(ROW_BLOCK);
            let (head, tail) = rest.split_at_row_mut(len);
            blocks.push((r0, head));
            r0 += len;
            rest = tail;
        }
        blocks.into_par_iter().for_each(|(r0, o)| {
            let len = o.nrows();
            gemm(o, accum, a.subrows(r0, len), b, one, Par::Seq);
        });
    } else if k >= 2 * ROW_BLOCK {
        let step = k.div_ceil(threads);
        let partials: Vec<Mat<T>> = (0..k.div_ceil(step))
            .into_par_iter()
            .map(|t| {
                let (c0, len) = (t * step, step.min(k - t * step));
                let mut p = Mat::<T>::zeros(m, n);
                gemm(
                    p.as_mut(),
                    Accum::Replace,
                    a.subcols(c0, len),
                    b.subrows(c0, len),
                    one,
                    Par::Seq,
                );
                p
            })
            .collect();
        if accum == Accum::Replace {
            out.fill(T::from_f64(0.0));
        }
        for p in &partials {
            for j in 0..n {
                for i in 0..m {
                    out[(i, j)] += p[(i, j)];
                }
            }
        }
    } else {
        gemm(out, accum, a, b, one, gemm_par(m * k * n));
    }
}

/// The element types [`product`] runs on: `f64`, and `f32` for [`Graph::matmul_add_f32`].
pub trait Scalar:
    faer::traits::ComplexField + Copy + Send + Sync + std::ops::AddAssign + 'static
{
    /// `x` in this type (rounded for `f32`).
    fn from_f64(x: f64) -> Self;
}

impl Scalar for f64 {
    fn from_f64(x: f64) -> Self {
        x
    }
}

impl Scalar for f32 {
    fn from_f64(x: f64) -> Self {
        x as f32
    }
}

pub(crate) fn matmul<G: Graph + ?Sized>(g: &mut G, a: &G::Var, b: &G::Var) -> G::Var {
    let (av, bv) = (g.value(a), g.value(b));
    assert_eq!(
        av.cols(),
        bv.rows(),
        "matmul: inner dimensions differ, {:?} x {:?}",
        av.shape(),
        bv.shape()
    );
    let (m, n) = (av.rows(), bv.cols());
    let mut out = Tensor::zeros(m, n);
    product(out.as_mat_mut(), Accum::Replace, av.as_mat(), bv.as_mat());
    g.record(out, &[a, b], |v| {
        let (a, b) = (v[0], v[1]);
        Box::new(move |ctx| product_backward(ctx, a, b))
    })
}

/// The backward products of `A·B` for the output gradient `dc`.
fn product_backward(ctx: &mut crate::BackwardCtx<'_>, a: crate::Var, b: crate::Var) {
    let dc = ctx.grad_output();
    if ctx.wants(a) {
        let bv = ctx.value(b);
        let (da, accum) = ctx.grad_mut(a);
        product(da.as_mat_mut(), accum, dc.as_mat(), bv.as_mat().transpose());
    }
    if ctx.wants(b) {
        let av = ctx.value(a);
        let (db, accum) = ctx.grad_mut(b);
        product(db.as_mat_mut(), accum, av.as_mat().transpose(), dc.as_mat());
    }
}

/// `∂L/∂D` of `Y = D + A·B`: the output gradient itself (shared), or its row sums when
/// `D` is a column broadcast over the columns of `Y`.
fn addend_backward(ctx: &mut crate::BackwardCtx<'_>, d: crate::Var, broadcast: bool) {
    if !ctx.wants(d) {
        return;
    }
    let dy = ctx.grad_output();
    if broadcast {
        let mut dcol = vec![0.0; dy.rows()];
        for j in 0..dy.cols() {
            dcol.iter_mut().zip(dy.col(j)).for_each(|(s, g)| *s += g);
        }
        ctx.accumulate(d, Tensor::from_vec(dy.rows(), 1, dcol));
    } else {
        ctx.accumulate(d, dy.clone());
    }
}

/// `(m, k, n, broadcast)` of `D + A·B` for `A: [m, k]`, `B: [k, n]` and `D: [m, n]` or a
/// broadcast column `[m, 1]`.
///
/// # Panics
/// If the shapes do not fit, naming `op`.
fn affine_shapes(op: &str, a: &Tensor, b: &Tensor, d: &Tensor) -> (usize, usize, usize, bool) {
    assert_eq!(
        a.cols(),
        b.rows(),
        "{op}: inner dimensions differ, {:?} x {:?}",
        a.shape(),
        b.shape()
    );
    let (m, k, n) = (a.rows(), a.cols(), b.cols());
    let broadcast = d.shape() == (m, 1) && n != 1;
    assert!(
        d.shape() == (m, n) || broadcast,
        "{op}: addend {:?} fits neither [{m}, {n}] nor [{m}, 1]",
        d.shape()
    );
    (m, k, n, broadcast)
}

pub(crate) fn matmul_add<G: Graph + ?Sized>(
    g: &mut G,
    a: &G::Var,
    b: &G::Var,
    d: &G::Var,
) -> G::Var {
    let m = g.value(a).rows();
    matmul_add_rows(g, a, b, d, std::slice::from_ref(&(0..m)))
}

/// Checks that `rows` are sorted, disjoint, non-empty ranges inside `0..m`.
///
/// # Panics
/// Otherwise, naming the offending range.
fn check_row_ranges(rows: &[Range<usize>], m: usize) {
    let mut end = 0;
    for r in rows {
        assert!(
            r.start >= end && r.start < r.end && r.end <= m,
            "matmul_add_rows: row range {r:?} is empty, overlaps the one before or leaves 0..{m}"
        );
        end = r.end;
    }
}

pub(crate) fn matmul_add_rows<G: Graph + ?Sized>(
    g: &mut G,
    a: &G::Var,
    b: &G::Var,
    d: &G::Var,
    rows: &[Range<usize>],
) -> G::Var {
    let (av, bv, dv) = (g.value(a), g.value(b), g.value(d));
    let (m, k, n, broadcast) = affine_shapes("matmul_add", av, bv, dv);
    check_row_ranges(rows, m);
    let rows: Arc<[Range<usize>]> = rows.into();
    let out = if m >= 2 * ROW_BLOCK && m * k * n >= 1 << 18 {
        affine_by_row_blocks(av.as_mat(), bv.as_mat(), dv, broadcast, &rows)
    } else {
        let mut out = Tensor::from_vec(
            m,
            n,
            if broadcast {
                crate::tensor::par_repeat_col(dv.as_slice(), n)
            } else {
                crate::tensor::par_copy(dv.as_slice())
            },
        );
        for r in rows.iter() {
            let o = out.as_mat_mut().subrows_mut(r.start, r.len());
            product(
                o,
                Accum::Add,
                av.as_mat().subrows(r.start, r.len()),
                bv.as_mat(),
            );
        }
        out
    };
    record_affine(g, out, [a, b, d], broadcast, rows)
}

/// Records `Y = D + A·B` (rows of `A` outside `rows` zero) with its value `out`.
fn record_affine<G: Graph + ?Sized>(
    g: &mut G,
    out: Tensor,
    [a, b, d]: [&G::Var; 3],
    broadcast: bool,
    rows: Arc<[Range<usize>]>,
) -> G::Var {
    g.record(out, &[a, b, d], |v| {
        let (a, b, d) = (v[0], v[1], v[2]);
        Box::new(move |ctx| {
            rows_product_backward(ctx, a, b, &rows);
            addend_backward(ctx, d, broadcast);
        })
    })
}

/// The second product of [`Graph::matmul_add_pair`] (or [`Graph::matmul_add_pair_f32`],
/// [`Graph::matmul_add_pair_blocks`]), computed with the first and recorded later by
/// [`Graph::record_pending`].
pub struct PendingAffine<V> {
    value: Tensor,
    f: V,
    y1: V,
    e: SecondFactor<V>,
}

/// The left factor `E` of a pending product.
enum SecondFactor<V> {
    /// `E` on the tape.
    Dense {
        e: V,
        /// The rows of `E` that take part (in `f32`: cut into parts).
        rows: Arc<[Range<usize>]>,
        /// `F` rounded and the parts' rows of `E` rounded, when the products are in
        /// `f32`.
        f32: Option<RoundedFactors>,
    },
    /// A constant `E` by blocks of rows.
    Blocks(Arc<BlockRows>),
}

/// A pending `f32` product's factors as forward rounded them: `F`, and `E` by parts.
type RoundedFactors = (Arc<[f32]>, Arc<[Rounded]>);

impl<V: Clone> PendingAffine<V> {
    /// `Y2 = Y1 + E·F` with its value, inputs `[E, F, Y1]`, the rows of `E` and, in
    /// `f32`, `F` rounded.
    fn new(
        value: Tensor,
        [e, f, y1]: [&V; 3],
        rows: Arc<[Range<usize>]>,
        f32: Option<RoundedFactors>,
    ) -> Self {
        Self {
            value,
            f: f.clone(),
            y1: y1.clone(),
            e: SecondFactor::Dense {
                e: e.clone(),
                rows,
                f32,
            },
        }
    }
}

/// Checks that `E·F` adds to `[m, n]`.
///
/// # Panics
/// Otherwise, naming `op`.
fn pair_shapes(op: &str, (m, n): (usize, usize), e: &Tensor, f: &Tensor) {
    assert_eq!(
        (e.rows(), f.cols()),
        (m, n),
        "{op}: [{}, {}]·[{}, {}] does not add to [{m}, {n}]",
        e.rows(),
        e.cols(),
        f.rows(),
        f.cols()
    );
    assert_eq!(
        e.cols(),
        f.rows(),
        "{op}: inner dimensions differ, {:?} x {:?}",
        e.shape(),
        f.shape()
    );
}

pub(crate) fn matmul_add_pair<G: Graph + ?Sized>(
    g: &mut G,
    [a, b, d]: [&G::Var; 3],
    [e, f]: [&G::Var; 2],
    rows: &[Range<usize>],
) -> (G::Var, PendingAffine<G::Var>) {
    let (av, bv, dv) = (g.value(a), g.value(b), g.value(d));
    let (m, k, n, broadcast) = affine_shapes("matmul_add_pair", av, bv, dv);
    let (ev, fv) = (g.value(e).clone(), g.value(f).clone());
    pair_shapes("matmul_add_pair", (m, n), &ev, &fv);
    check_row_ranges(rows, m);
    let rows: Arc<[Range<usize>]> = rows.into();
    let all: Arc<[Range<usize>]> = std::slice::from_ref(&(0..m)).into();
    let (y1, value) = if m >= 2 * ROW_BLOCK && m * k * n >= 1 << 18 {
        let (e, f) = (ev.as_mat(), PackedB::new(fv.as_mat()));
        let (y1, y2) =
            affine_pair_by_row_blocks([av.as_mat(), bv.as_mat()], dv, broadcast, &rows, |y2, r| {
                add_product(y2, Base::Output, e.subrows(r.start, r.len()), &f)
            });
        (record_affine(g, y1, [a, b, d], broadcast, all), y2)
    } else {
        // Small: the two products one after the other.
        let y1 = matmul_add_rows(g, a, b, d, &all);
        let y1v = g.value(&y1).clone();
        let y2 = matmul_add_rows(&mut crate::NoTape, &ev, &fv, &y1v, &rows);
        (y1, y2)
    };
    let pending = PendingAffine::new(value, [e, f, &y1], rows, None);
    (y1, pending)
}

pub(crate) fn record_pending<G: Graph + ?Sized>(g: &mut G, p: PendingAffine<G::Var>) -> G::Var {
    match p.e {
        SecondFactor::Dense { e, rows, f32 } => {
            let inputs = [&e, &p.f, &p.y1];
            match f32 {
                None => record_affine(g, p.value, inputs, false, rows),
                Some((f32s, e32)) => record_affine_f32(g, p.value, inputs, false, rows, f32s, e32),
            }
        }
        SecondFactor::Blocks(blocks) => record_blocks(g, p.value, &blocks, [&p.f, &p.y1]),
    }
}

pub(crate) fn matmul_add_pair_blocks<G: Graph + ?Sized>(
    g: &mut G,
    [a, b, d]: [&G::Var; 3],
    e: &Arc<BlockRows>,
    f: &G::Var,
) -> (G::Var, PendingAffine<G::Var>) {
    let (av, bv, dv) = (g.value(a), g.value(b), g.value(d));
    let (m, k, n, broadcast) = affine_shapes("matmul_add_pair_blocks", av, bv, dv);
    let fv = g.value(f).clone();
    let (em, ek) = e.shape();
    assert_eq!(
        (em, ek, fv.cols()),
        (m, fv.rows(), n),
        "matmul_add_pair_blocks: [{em}, {ek}]·{:?} does not add to [{m}, {n}]",
        fv.shape()
    );
    let all: Arc<[Range<usize>]> = std::slice::from_ref(&(0..m)).into();
    let (y1, value) = if m >= 2 * ROW_BLOCK && m * k * n >= 1 << 18 {
        let fm = fv.as_mat();
        let (y1, y2) = affine_pair_by_row_blocks(
            [av.as_mat(), bv.as_mat()],
            dv,
            broadcast,
            &e.row_ranges(),
            |y2, r| e.add_rows_product(y2, r, fm),
        );
        (record_affine(g, y1, [a, b, d], broadcast, all), y2)
    } else {
        let y1 = matmul_add_rows(g, a, b, d, &all);
        let y2 = e.add_product_to(g.value(&y1), fv.as_mat());
        (y1, y2)
    };
    let pending = PendingAffine {
        value,
        f: f.clone(),
        y1: y1.clone(),
        e: SecondFactor::Blocks(Arc::clone(e)),
    };
    (y1, pending)
}

/// Records `Y2 = Y1 + E·F` for a constant `E` by blocks of rows, with its value:
/// backward adds `Eᵀ·∂Y2` into `∂F` and passes `∂Y2` on to `Y1`.
fn record_blocks<G: Graph + ?Sized>(
    g: &mut G,
    value: Tensor,
    e: &Arc<BlockRows>,
    [f, y1]: [&G::Var; 2],
) -> G::Var {
    let e = Arc::clone(e);
    g.record(value, &[f, y1], |v| {
        let (f, y1) = (v[0], v[1]);
        Box::new(move |ctx| {
            if ctx.wants(f) {
                let df = e.transpose_product(ctx.grad_output());
                let (rows, cols) = f.shape();
                ctx.accumulate(f, Tensor::from_vec(rows, cols, df));
            }
            addend_backward(ctx, y1, false);
        })
    })
}

/// The backward products of `A·B` with `A`'s rows outside `rows` taken as zero:
/// `∂A = ∂C·Bᵀ` on those rows only, `∂B = Σ_r A_rᵀ·∂C_r`. Where `∂B` is wanted and `A`
/// is tall, both come from one pass over row blocks ([`by_row_blocks_backward`]).
fn rows_product_backward(
    ctx: &mut crate::BackwardCtx<'_>,
    a: crate::Var,
    b: crate::Var,
    rows: &[Range<usize>],
) {
    let dc = ctx.grad_output();
    let (m, k, n) = (dc.rows(), ctx.value(a).cols(), dc.cols());
    if ctx.wants(b) && m >= 2 * ROW_BLOCK && m * k * n >= 1 << 18 {
        let (av, bv) = (ctx.value(a), ctx.value(b));
        let da = if ctx.wants(a) {
            let (da, accum) = ctx.grad_mut(a);
            Some((da.as_mat_mut(), accum))
        } else {
            None
        };
        let partials = by_row_blocks_backward(da, av.as_mat(), bv.as_mat(), dc, rows);
        let (db, accum) = ctx.grad_mut(b);
        let db = db.as_mut_slice();
        let mut parts = partials.iter();
        if accum == Accum::Replace {
            match parts.next() {
                Some(p) => db.copy_from_slice(p),
                None => db.fill(0.0),
            }
        }
        for p in parts {
            db.iter_mut().zip(p).for_each(|(d, &q)| *d += q);
        }
        return;
    }
    if ctx.wants(a) {
        let bv = ctx.value(b);
        let (da, accum) = ctx.grad_mut(a);
        for r in rows {
            let o = da.as_mat_mut().subrows_mut(r.start, r.len());
            let dcr = dc.as_mat().subrows(r.start, r.len());
            product(o, accum, dcr, bv.as_mat().transpose());
        }
    }
    if ctx.wants(b) {
        let av = ctx.value(a);
        let (db, mut accum) = ctx.grad_mut(b);
        for r in rows {
            let ar = av.as_mat().subrows(r.start, r.len());
            let dcr = dc.as_mat().subrows(r.start, r.len());
            product(db.as_mat_mut(), accum, ar.transpose(), dcr);
            accum = Accum::Add;
        }
    }
}

/// Rows per block of [`by_row_blocks_backward`]: its block of `∂C` (`[rows, n]`) is read by
/// both products, so it should stay in cache (L3 at this size) between them. On Zen 3,
/// 2,048 rows ran the training step's backward products 1–1.5 ms faster than 1,024 (the
/// block's `Aᵀ·∂C` on faer has a longer inner dimension, and there are half as many parts
/// of `∂B` to add), and 512 or 256 rows 3–10 ms slower.
const BACKWARD_BLOCK: usize = 2048;

/// The backward products of `A·B` in one pass over blocks of [`BACKWARD_BLOCK`] rows, one
/// task per block: `∂A_r (accum)= ∂C_r·Bᵀ` into `da`'s rows when `da` is given, and the
/// block's part of `∂B`, `Σ_{r in block} A_rᵀ·∂C_r` (`[k, n]`, column-major), returned
/// in block order for the caller to sum in that order, so that the bits do not depend
/// on the thread count. Each block of `∂C` is read from memory once, for both products.
/// Rows outside `rows` are skipped (`da`'s stay as they are).
fn by_row_blocks_backward(
    da: Option<(MatMut<'_, f64>, Accum)>,
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    dc: &Tensor,
    rows: &[Range<usize>],
) -> Vec<Vec<f64>> {
    let (m, k, n) = (a.nrows(), a.ncols(), b.ncols());
    let dc = dc.as_mat();
    let mut blocks: Vec<(usize, Option<MatMut<'_, f64>>)> =
        Vec::with_capacity(m.div_ceil(BACKWARD_BLOCK));
    let (mut rest, accum) = match da {
        Some((da, accum)) => (Some(da), accum),
        None => (None, Accum::Add),
    };
    let bt = PackedB::new(b.transpose());
    let mut r0 = 0;
    while r0 < m {
        let len = (m - r0).min(BACKWARD_BLOCK);
        let head = rest.take().map(|o| {
            let (head, tail) = o.split_at_row_mut(len);
            rest = Some(tail);
            head
        });
        blocks.push((r0, head));
        r0 += len;
    }
    blocks
        .into_par_iter()
        .map(|(r0, mut o)| {
            // Zeros, so that every part of `rows` in the block adds into it.
            let mut part = vec![0.0; k * n];
            let end = (r0 + BACKWARD_BLOCK).min(m);
            for r in rows {
                let (lo, hi) = (r.start.max(r0), r.end.min(end));
                if lo >= hi {
                    continue;
                }
                let dcr = dc.subrows(lo, hi - lo);
                if let Some(o) = o.as_mut() {
                    add_product(
                        o.as_mut().subrows_mut(lo - r0, hi - lo),
                        accum.into(),
                        dcr,
                        &bt,
                    );
                }
                gemm(
                    MatMut::from_column_major_slice_mut(&mut part, k, n),
                    Accum::Add,
                    a.subrows(lo, hi - lo).transpose(),
                    dcr,
                    1.0,
                    Par::Seq,
                );
            }
            part
        })
        .collect()
}

/// A pointer that may cross to rayon's threads: each task writes only its own rows.
#[derive(Clone, Copy)]
struct RowsPtr(*mut f64);
// SAFETY: the tasks given a `RowsPtr` write disjoint row blocks of the buffer it points
// to, and the buffer outlives them (they finish before `fresh_by_row_blocks` returns).
#[allow(unsafe_code, reason = "see the SAFETY comment")]
unsafe impl Send for RowsPtr {}
// SAFETY: as for `Send`.
#[allow(unsafe_code, reason = "see the SAFETY comment")]
unsafe impl Sync for RowsPtr {}

impl RowsPtr {
    /// The element `i` places past the start (a method, so that closures capture the
    /// whole `RowsPtr`, which is `Send`, rather than its raw pointer field).
    fn at(self, i: usize) -> *mut f64 {
        self.0.wrapping_add(i)
    }
}

/// `D + A·B` into fresh storage, one block of [`ROW_BLOCK`] rows per task: the task
/// copies its rows of `D` (or of the broadcast column) and then runs its product on
/// them, so the copy is still in cache when the product reads and updates it (one pass
/// over memory fewer than copying `D` whole first).
fn affine_by_row_blocks(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    d: &Tensor,
    broadcast: bool,
    rows: &[Range<usize>],
) -> Tensor {
    let n = b.ncols();
    let b = PackedB::new(b);
    fill_by_row_blocks(a.nrows(), n, d, broadcast, rows, |out, r| {
        add_product(out, Base::Output, a.subrows(r.start, r.len()), &b);
    })
}

/// A fresh `[m, n]` matrix filled from `D` (or the broadcast column) one block of
/// [`ROW_BLOCK`] rows per task, each task then calling `add(view, r)` for every part `r`
/// of `rows` inside its block, `view` the block's rows `r` in the task's scratch copy (in
/// cache), which is then streamed into the output.
fn fill_by_row_blocks(
    m: usize,
    n: usize,
    d: &Tensor,
    broadcast: bool,
    rows: &[Range<usize>],
    add: impl Fn(MatMut<'_, f64>, Range<usize>) + Sync,
) -> Tensor {
    #[allow(unsafe_code, reason = "see the SAFETY comment")]
    // SAFETY: the task streams its block into the one output.
    let [y] = unsafe {
        fresh_by_row_blocks((m, n), |[out], blk| {
            with_block(blk.len() * n, |block| {
                copy_addend(block, d, broadcast, &blk);
                add_parts(block_view(block, &blk, n), blk.start, rows, &add);
                out.streamed_from(block);
            });
        })
    };
    y
}

/// Copies a task's rows `r` of every column of `D` (or of its broadcast column) into
/// `block` (`[r.len(), n]`, column-major): the block its products then update in cache.
fn copy_addend(block: &mut [f64], d: &Tensor, broadcast: bool, r: &Range<usize>) {
    for (j, col) in block.chunks_exact_mut(r.len()).enumerate() {
        col.copy_from_slice(addend_rows(d, broadcast, j, r));
    }
}

thread_local! {
    /// Each thread's scratch block for the row-block tasks, in cache lines ([`Line`]), so
    /// that the block starts on a line (and so does each of its columns when the block's
    /// rows are a multiple of eight, as [`ROW_BLOCK`] is): the tall kernel's 4-wide loads
    /// and stores of `C` then never split a line.
    static BLOCK_SCRATCH: std::cell::RefCell<Vec<Line>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// `task(block)` on `len` values of the thread's scratch block ([`with_scratch`]),
/// line-aligned.
#[allow(
    unsafe_code,
    reason = "a slice of lines of eight f64 viewed as the f64 it holds"
)]
fn with_block<R>(len: usize, task: impl FnOnce(&mut [f64]) -> R) -> R {
    with_scratch(&BLOCK_SCRATCH, len.div_ceil(8), Line([0.0; 8]), |lines| {
        // SAFETY: `Line` is `repr(C)` eight `f64` with no padding, so the lines are
        // `8·lines.len() ≥ len` contiguous, initialised `f64`, borrowed mutably here.
        let values = unsafe {
            std::slice::from_raw_parts_mut(lines.as_mut_ptr().cast::<f64>(), 8 * lines.len())
        };
        task(&mut values[..len])
    })
}

/// A task's block of rows `r` (`[r.len(), n]`, column-major) as a matrix view.
fn block_view<'a>(block: &'a mut [f64], r: &Range<usize>, n: usize) -> MatMut<'a, f64> {
    MatMut::from_column_major_slice_mut(block, r.len(), n)
}

/// Rows `r` of column `j` of `D`, or of its only column when it is broadcast.
fn addend_rows<'a>(d: &'a Tensor, broadcast: bool, j: usize, r: &Range<usize>) -> &'a [f64] {
    &d.col(if broadcast { 0 } else { j })[r.clone()]
}

/// `add(view, r)` for every part `r` of `rows` inside the block of rows starting at `r0`
/// that `block` views.
fn add_parts(
    mut block: MatMut<'_, f64>,
    r0: usize,
    rows: &[Range<usize>],
    add: &impl Fn(MatMut<'_, f64>, Range<usize>),
) {
    for r in rows {
        let (lo, hi) = (r.start.max(r0), r.end.min(r0 + block.nrows()));
        if lo < hi {
            add(block.as_mut().subrows_mut(lo - r0, hi - lo), lo..hi);
        }
    }
}

/// One of [`fresh_by_row_blocks`]' output buffers, `[m, n]` column-major, as one task
/// sees it: its block of rows `rows`, the only ones it may write.
#[derive(Clone)]
struct FreshRows {
    ptr: RowsPtr,
    m: usize,
    n: usize,
    rows: Range<usize>,
}

impl FreshRows {
    /// Writes the task's rows of every column from `block` (`[rows.len(), n]`,
    /// column-major) with non-temporal stores where the target allows them: the lines
    /// are written without being read for ownership first, which for a fresh `[3V, N]`
    /// output saves a read of its 65 MB. A fence then orders the stores before the task
    /// ends.
    ///
    /// # Panics
    /// If `block` is not `rows.len()·n` values.
    #[allow(
        unsafe_code,
        reason = "the rows belong to this task alone and lie inside the allocation"
    )]
    fn streamed_from(self, block: &[f64]) {
        let Self { ptr, m, n, rows } = self;
        let h = rows.len();
        assert_eq!(block.len(), h * n, "a block of the wrong size");
        for j in 0..n {
            let src = &block[j * h..(j + 1) * h];
            // SAFETY: rows `rows` of column `j` lie inside the `m·n` allocation
            // ([`fresh_by_row_blocks`] made them so) and belong to this task alone.
            unsafe { stream_copy(ptr.at(j * m + rows.start), src) };
        }
        #[cfg(target_arch = "x86_64")]
        // SAFETY: SSE2, part of the x86_64 baseline; a fence has no operands.
        unsafe {
            std::arch::x86_64::_mm_sfence()
        };
    }
}

/// Copies `src` to `dst` (`src.len()` values) with non-temporal stores: of whole
/// 64-byte lines where the CPU has AVX-512, of 16-byte aligned pairs otherwise (SSE2 on
/// x86_64), plain copies on other targets.
///
/// # Safety
/// `dst` must be valid for `src.len()` writes and not overlap `src`.
#[allow(unsafe_code, reason = "raw stores into the caller's buffer")]
unsafe fn stream_copy(dst: *mut f64, src: &[f64]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the caller's bound; AVX-512F was detected.
        return unsafe { stream_copy_avx512(dst, src) };
    }
    // SAFETY: the caller's bound.
    unsafe { stream_copy_pairs(dst, src) }
}

/// [`stream_copy`] with one 64-byte store per line: the values up to the first line
/// boundary of `dst` and those past the last one are copied plainly.
///
/// # Safety
/// As [`stream_copy`], on a CPU with AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(unsafe_code, reason = "raw stores into the caller's buffer")]
unsafe fn stream_copy_avx512(dst: *mut f64, src: &[f64]) {
    use std::arch::x86_64::{_mm512_loadu_pd, _mm512_stream_pd};
    let head = ((8 - (dst as usize / 8) % 8) % 8).min(src.len());
    // SAFETY: every store is at `dst + i` for `i < src.len()` (the caller's bound), the
    // streamed ones at 64-byte aligned addresses; every load is inside `src`.
    unsafe {
        std::ptr::copy_nonoverlapping(src.as_ptr(), dst, head);
        let mut i = head;
        while i + 8 <= src.len() {
            _mm512_stream_pd(dst.add(i), _mm512_loadu_pd(src.as_ptr().add(i)));
            i += 8;
        }
        std::ptr::copy_nonoverlapping(src.as_ptr().add(i), dst.add(i), src.len() - i);
    }
}

/// [`stream_copy`] by 16-byte pairs (SSE2).
///
/// # Safety
/// As [`stream_copy`].
#[allow(unsafe_code, reason = "raw stores into the caller's buffer")]
unsafe fn stream_copy_pairs(dst: *mut f64, src: &[f64]) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_loadu_pd, _mm_stream_pd};
        // The first value goes alone when `dst` is not 16-byte aligned.
        let head = ((dst as usize / 8) % 2).min(src.len());
        // SAFETY: every store is at `dst + i` for `i < src.len()` (the caller's bound),
        // the streamed ones at 16-byte aligned addresses; every load is inside `src`.
        unsafe {
            if head == 1 {
                *dst = src[0];
            }
            let mut i = head;
            while i + 2 <= src.len() {
                _mm_stream_pd(dst.add(i), _mm_loadu_pd(src.as_ptr().add(i)));
                i += 2;
            }
            if i < src.len() {
                *dst.add(i) = src[i];
            }
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    // SAFETY: the caller's bound.
    unsafe {
        std::ptr::copy_nonoverlapping(src.as_ptr(), dst, src.len())
    };
}

/// `K` fresh `[m, n]` matrices written one block of [`ROW_BLOCK`] rows per task:
/// `task(outputs, rows)` gets each output's block of rows.
///
/// # Safety
/// `task` must call [`FreshRows::streamed_from`] on every output it is given (the
/// outputs are uninitialised until then).
#[allow(
    unsafe_code,
    reason = "the caller writes every block of every output, and the lengths are set after all of them"
)]
unsafe fn fresh_by_row_blocks<const K: usize>(
    (m, n): (usize, usize),
    task: impl Fn([FreshRows; K], Range<usize>) + Sync,
) -> [Tensor; K] {
    let mut bufs: [Vec<f64>; K] = std::array::from_fn(|_| Vec::with_capacity(m * n));
    let ptrs: [RowsPtr; K] = std::array::from_fn(|i| RowsPtr(bufs[i].as_mut_ptr()));
    (0..m.div_ceil(ROW_BLOCK)).into_par_iter().for_each(|blk| {
        let rows = blk * ROW_BLOCK..m.min((blk + 1) * ROW_BLOCK);
        let outs = ptrs.map(|ptr| FreshRows {
            ptr,
            m,
            n,
            rows: rows.clone(),
        });
        task(outs, rows);
    });
    bufs.map(|mut v| {
        // SAFETY: the blocks cover rows `0..m`, and the caller wrote every block of
        // every output in full.
        unsafe { v.set_len(m * n) };
        Tensor::from_vec(m, n, v)
    })
}

/// `Y1 = D + A·B` and `Y2 = Y1 + P2` into fresh storage, as [`pair_by_row_blocks`] with
/// the first product in `f64` on the tall kernel and `add2(view, r)` adding `P2`'s rows
/// `r` for every part `r` of `rows`.
fn affine_pair_by_row_blocks(
    [a, b]: [MatRef<'_, f64>; 2],
    d: &Tensor,
    broadcast: bool,
    rows: &[Range<usize>],
    add2: impl Fn(MatMut<'_, f64>, Range<usize>) + Sync,
) -> (Tensor, Tensor) {
    let n = b.ncols();
    let b = PackedB::new(b);
    pair_by_row_blocks(
        (a.nrows(), n),
        rows,
        |block, r| {
            let ar = a.subrows(r.start, r.len());
            if broadcast {
                // `D`'s column is added as the product is stored: no copy of it first.
                let d = &d.col(0)[r.clone()];
                add_product(block_view(block, &r, n), Base::Column(d), ar, &b);
            } else {
                copy_addend(block, d, false, &r);
                add_product(block_view(block, &r, n), Base::Output, ar, &b);
            }
        },
        add2,
    )
}

/// Two fresh `[m, n]` matrices `Y1` and `Y2 = Y1 + P2`, one block of [`ROW_BLOCK`] rows
/// per task: the task has `first(block, its rows)` write its rows of `Y1` into a scratch
/// block (`[rows, n]`, column-major, holding anything before) and streams it into `Y1`,
/// then calls `add2(view, r)` on the same block for every part `r` of `rows` inside it
/// and streams it into `Y2`. The block stays in cache throughout, and neither output is
/// read from memory before it is written.
fn pair_by_row_blocks(
    (m, n): (usize, usize),
    rows: &[Range<usize>],
    first: impl Fn(&mut [f64], Range<usize>) + Sync,
    add2: impl Fn(MatMut<'_, f64>, Range<usize>) + Sync,
) -> (Tensor, Tensor) {
    #[allow(unsafe_code, reason = "see the SAFETY comment")]
    // SAFETY: the task streams its block into `Y1` and then into `Y2`.
    let [y1, y2] = unsafe {
        fresh_by_row_blocks((m, n), |[o1, o2], blk| {
            with_block(blk.len() * n, |block| {
                first(block, blk.clone());
                o1.streamed_from(block);
                add_parts(block_view(block, &blk, n), blk.start, rows, &add2);
                o2.streamed_from(block);
            });
        })
    };
    (y1, y2)
}

/// `x` rounded to `f32`.
fn to_f32(x: &[f64]) -> Vec<f32> {
    x.iter().map(|&a| a as f32).collect()
}

/// Rows of a matrix rounded to `f32`, column-major: what [`rows_f32`] makes.
struct Rounded {
    data: Vec<f32>,
    rows: usize,
    cols: usize,
}

impl Rounded {
    fn as_ref(&self) -> MatRef<'_, f32> {
        MatRef::from_column_major_slice(&self.data, self.rows, self.cols)
    }
}

/// Rows `r` of every column of `x`, rounded to `f32`: a column-major `[|r|, cols]`
/// matrix, written once (no zero fill first).
fn rows_f32(x: MatRef<'_, f64>, r: &Range<usize>) -> Rounded {
    let mut data = Vec::with_capacity(r.len() * x.ncols());
    for j in 0..x.ncols() {
        round_extend(&mut data, &contiguous(x.col(j))[r.clone()]);
    }
    Rounded {
        data,
        rows: r.len(),
        cols: x.ncols(),
    }
}

crate::with_avx2_build! {
    /// Appends `src` rounded to `f32` to `dst` ([`round_extend_body`]).
    fn round_extend, round_extend_avx2(dst: &mut Vec<f32>, src: &[f64]) -> () = round_extend_body
}

/// The body of [`round_extend`].
#[inline(always)]
fn round_extend_body(dst: &mut Vec<f32>, src: &[f64]) {
    dst.extend(src.iter().map(|&a| a as f32));
}

/// `out += c` for an `f32` matrix `c` of the same shape.
fn add_f32(mut out: MatMut<'_, f64>, c: MatRef<'_, f32>) {
    for j in 0..out.ncols() {
        let dst = out.as_mut().col_mut(j).try_as_col_major_mut();
        let dst = dst.expect("column-major output").as_slice_mut();
        add_widened(dst, contiguous(c.col(j)));
    }
}

crate::with_avx2_build! {
    /// `dst += src`, `src` widened to `f64` ([`add_widened_body`]).
    fn add_widened, add_widened_avx2(dst: &mut [f64], src: &[f32]) -> () = add_widened_body
}

/// The body of [`add_widened`].
#[inline(always)]
fn add_widened_body(dst: &mut [f64], src: &[f32]) {
    for (d, s) in dst.iter_mut().zip(src) {
        *d += f64::from(*s);
    }
}

/// A column of a column-major matrix as a slice.
fn contiguous<T>(c: faer::ColRef<'_, T>) -> &[T] {
    c.try_as_col_major().expect("column-major").as_slice()
}

/// One slot per part of rows, for the rows of `A` that forward rounds and backward uses
/// again for `∂L/∂B = Aᵀ·∂L/∂Y` (half the bytes of reading and rounding `A` a second
/// time).
fn rounded_slots(parts: &[Range<usize>]) -> Vec<std::sync::OnceLock<Rounded>> {
    parts.iter().map(|_| std::sync::OnceLock::new()).collect()
}

/// Rounds rows `r` of `a`, adds `A_r·B` into `out` and keeps the rounded rows in the
/// slot of the part `r` (one of `parts`).
fn add_product_keeping(
    out: MatMut<'_, f64>,
    a: MatRef<'_, f64>,
    b32: MatRef<'_, f32>,
    r: Range<usize>,
    (parts, slots): (&[Range<usize>], &[std::sync::OnceLock<Rounded>]),
) {
    let i = parts.partition_point(|p| p.start < r.start);
    assert_eq!(
        parts.get(i),
        Some(&r),
        "a product outside the parts of rows"
    );
    let a32 = rows_f32(a, &r);
    add_product_f32(out, a32.as_ref(), b32);
    assert!(slots[i].set(a32).is_ok(), "a part rounded twice");
}

/// The kept parts, every one of them filled.
fn kept(slots: Vec<std::sync::OnceLock<Rounded>>) -> Arc<[Rounded]> {
    slots
        .into_iter()
        .map(|s| s.into_inner().expect("every part is rounded in forward"))
        .collect()
}

/// The `f32` product `A·B` (sequential: the callers run one per part of rows).
fn product_f32(a: MatRef<'_, f32>, b: MatRef<'_, f32>) -> Mat<f32> {
    let mut c = Mat::<f32>::zeros(a.nrows(), b.ncols());
    gemm(c.as_mut(), Accum::Replace, a, b, 1.0, Par::Seq);
    c
}

thread_local! {
    /// Each thread's scratch for the `f32` products [`add_product_f32`] widens: reused,
    /// so that it is neither allocated nor zeroed per product.
    static PRODUCT_SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// `out += A·B` with the product in `f32` (sequential), through the thread's scratch.
fn add_product_f32(out: MatMut<'_, f64>, a: MatRef<'_, f32>, b: MatRef<'_, f32>) {
    let (m, n) = (a.nrows(), b.ncols());
    PRODUCT_SCRATCH.with_borrow_mut(|scratch| {
        if scratch.len() < m * n {
            scratch.resize(m * n, 0.0);
        }
        // Every value of the view is written by the product (`Replace` reads none).
        let mut c = MatMut::from_column_major_slice_mut(&mut scratch[..m * n], m, n);
        gemm(c.as_mut(), Accum::Replace, a, b, 1.0, Par::Seq);
        add_f32(out, c.as_ref());
    });
}

/// The parts of `rows` cut at every multiple of [`ROW_BLOCK`]: the units of work of the
/// `f32` products, each small enough for its rounded copies to stay in cache.
fn row_parts(rows: &[Range<usize>]) -> Vec<Range<usize>> {
    let mut parts = Vec::new();
    for r in rows {
        let mut lo = r.start;
        while lo < r.end {
            let hi = r.end.min((lo / ROW_BLOCK + 1) * ROW_BLOCK);
            parts.push(lo..hi);
            lo = hi;
        }
    }
    parts
}

/// Views of the rows `parts` (sorted, disjoint) of `x`, one per part.
fn disjoint_rows<'a>(x: MatMut<'a, f64>, parts: &[Range<usize>]) -> Vec<MatMut<'a, f64>> {
    let mut views = Vec::with_capacity(parts.len());
    let (mut rest, mut at) = (x, 0);
    for r in parts {
        let (_, tail) = rest.split_at_row_mut(r.start - at);
        let (view, tail) = tail.split_at_row_mut(r.len());
        views.push(view);
        (rest, at) = (tail, r.end);
    }
    views
}

pub(crate) fn matmul_add_f32<G: Graph + ?Sized>(
    g: &mut G,
    a: &G::Var,
    b: &G::Var,
    d: &G::Var,
) -> G::Var {
    let m = g.value(a).rows();
    matmul_add_rows_f32(g, a, b, d, std::slice::from_ref(&(0..m)))
}

/// `D + A·B` with the products in `f32`, by parts of rows ([`row_parts`]): each task
/// rounds its rows of `A` (forward; kept for backward) or of `∂L/∂Y` (backward) to `f32`
/// while they are in cache, multiplies them, and adds the product into its rows of the
/// `f64` output or gradient; `∂L/∂B` sums the parts' products in `f64`, in part order
/// (the same for any thread count).
pub(crate) fn matmul_add_rows_f32<G: Graph + ?Sized>(
    g: &mut G,
    a: &G::Var,
    b: &G::Var,
    d: &G::Var,
    rows: &[Range<usize>],
) -> G::Var {
    let (av, bv, dv) = (g.value(a), g.value(b), g.value(d));
    let (m, k, n, broadcast) = affine_shapes("matmul_add_f32", av, bv, dv);
    check_row_ranges(rows, m);
    let parts: Arc<[Range<usize>]> = row_parts(rows).into();
    let b32: Arc<[f32]> = to_f32(bv.as_slice()).into();
    let b32m = MatRef::from_column_major_slice(&b32, k, n);
    let (out, a32) = affine_f32_value(av.as_mat(), b32m, dv, broadcast, &parts);
    record_affine_f32(g, out, [a, b, d], broadcast, parts, b32, a32)
}

/// `D + A·B` with `A`'s rows outside `rows` zero, as [`matmul_add_rows_f32`] computes it
/// (by `parts`, each inside one block of [`ROW_BLOCK`] rows), and the parts' rows of `A`
/// rounded.
fn affine_f32_value(
    a: MatRef<'_, f64>,
    b32: MatRef<'_, f32>,
    d: &Tensor,
    broadcast: bool,
    parts: &[Range<usize>],
) -> (Tensor, Arc<[Rounded]>) {
    let slots = rounded_slots(parts);
    let y = fill_by_row_blocks(a.nrows(), b32.ncols(), d, broadcast, parts, |out, r| {
        add_product_keeping(out, a, b32, r, (parts, &slots));
    });
    (y, kept(slots))
}

/// Records `Y = D + A·B` (products in `f32`, by `parts`; `B` rounded as `b32`, the
/// parts' rows of `A` as `a32`) with its value `out`.
fn record_affine_f32<G: Graph + ?Sized>(
    g: &mut G,
    out: Tensor,
    [a, b, d]: [&G::Var; 3],
    broadcast: bool,
    parts: Arc<[Range<usize>]>,
    b32: Arc<[f32]>,
    a32: Arc<[Rounded]>,
) -> G::Var {
    g.record(out, &[a, b, d], |v| {
        let (a, b, d) = (v[0], v[1], v[2]);
        Box::new(move |ctx| {
            let (want_a, want_b) = (ctx.wants(a), ctx.wants(b));
            if want_a || want_b {
                let dy = ctx.grad_output().as_mat();
                let av = ctx.value(a).as_mat();
                let b32 = MatRef::from_column_major_slice(&b32, av.ncols(), dy.ncols());
                // One task per part: `∂A` on its rows in place, its share of `∂B`
                // returned.
                let backward_part =
                    |(r, a32): (&Range<usize>, &Rounded), da: Option<MatMut<'_, f64>>| {
                        let dy32 = rows_f32(dy, r);
                        if let Some(da) = da {
                            add_product_f32(da, dy32.as_ref(), b32.transpose());
                        }
                        want_b.then(|| product_f32(a32.as_ref().transpose(), dy32.as_ref()))
                    };
                let shares: Vec<Option<Mat<f32>>> = if want_a {
                    let ga = ctx.grad_mut(a).0.as_mat_mut();
                    disjoint_rows(ga, &parts)
                        .into_par_iter()
                        .zip(parts.par_iter().zip(&a32[..]))
                        .map(|(da, part)| backward_part(part, Some(da)))
                        .collect()
                } else {
                    parts
                        .par_iter()
                        .zip(&a32[..])
                        .map(|part| backward_part(part, None))
                        .collect()
                };
                if want_b {
                    let (gb, _) = ctx.grad_mut(b);
                    for share in shares.iter().flatten() {
                        add_f32(gb.as_mat_mut(), share.as_ref());
                    }
                }
            }
            addend_backward(ctx, d, broadcast);
        })
    })
}

/// [`Graph::matmul_add_pair`] with the products in `f32`: `Y1 = D + A·B` and
/// `Y2 = Y1 + E·F` in one pass over row blocks, each task rounding its rows of `A` and
/// `E` in cache; both nodes' backward as [`matmul_add_rows_f32`]'s. Gives the same bits
/// as [`Graph::matmul_add_f32`] then [`Graph::matmul_add_rows_f32`].
pub(crate) fn matmul_add_pair_f32<G: Graph + ?Sized>(
    g: &mut G,
    [a, b, d]: [&G::Var; 3],
    [e, f]: [&G::Var; 2],
    rows: &[Range<usize>],
) -> (G::Var, PendingAffine<G::Var>) {
    let (av, bv, dv) = (g.value(a), g.value(b), g.value(d));
    let (m, k, n, broadcast) = affine_shapes("matmul_add_pair_f32", av, bv, dv);
    let (ev, fv) = (g.value(e), g.value(f));
    pair_shapes("matmul_add_pair_f32", (m, n), ev, fv);
    check_row_ranges(rows, m);
    let all: Arc<[Range<usize>]> = row_parts(std::slice::from_ref(&(0..m))).into();
    let parts: Arc<[Range<usize>]> = row_parts(rows).into();
    let (b32, f32s): (Arc<[f32]>, Arc<[f32]>) =
        (to_f32(bv.as_slice()).into(), to_f32(fv.as_slice()).into());
    let (a_slots, e_slots) = (rounded_slots(&all), rounded_slots(&parts));
    let (y1, y2) = {
        let (a, e) = (av.as_mat(), ev.as_mat());
        let b32 = MatRef::from_column_major_slice(&b32, k, n);
        let f32m = MatRef::from_column_major_slice(&f32s, ev.cols(), n);
        pair_by_row_blocks(
            (m, n),
            &parts,
            |block, r| {
                copy_addend(block, dv, broadcast, &r);
                let y1 = block_view(block, &r, n);
                add_product_keeping(y1, a, b32, r, (&all, &a_slots));
            },
            |y2, r| add_product_keeping(y2, e, f32m, r, (&parts, &e_slots)),
        )
    };
    let y1 = record_affine_f32(g, y1, [a, b, d], broadcast, all, b32, kept(a_slots));
    let pending = PendingAffine::new(y2, [e, f, &y1], parts, Some((f32s, kept(e_slots))));
    (y1, pending)
}

/// `Xᵀ`, `[r, c] -> [c, r]` (a copy; backward transposes the gradient back).
pub(crate) fn transpose<G: Graph + ?Sized>(g: &mut G, x: &G::Var) -> G::Var {
    let out = Tensor::from_mat(g.value(x).as_mat().transpose());
    g.record(out, &[x], |v| {
        let x = v[0];
        Box::new(move |ctx| {
            let gt = Tensor::from_mat(ctx.grad_output().as_mat().transpose());
            ctx.accumulate(x, gt);
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gradcheck::random_tensor;

    /// The streamed copy, as this CPU dispatches it and by pairs, writes exactly `src` at
    /// any alignment and length, and nothing past it.
    #[test]
    fn stream_copy_writes_exactly_the_source() {
        #[allow(unsafe_code, reason = "the copies under test")]
        type Copy = unsafe fn(*mut f64, &[f64]);
        let copies: [(&str, Copy); 2] = [("dispatched", stream_copy), ("pairs", stream_copy_pairs)];
        for (name, copy) in copies {
            for offset in 0..9 {
                for len in 0..40 {
                    let src: Vec<f64> = (0..len).map(|i| i as f64 + 0.5).collect();
                    let mut buf = vec![-1.0; len + 12];
                    #[allow(unsafe_code, reason = "the test's buffer holds offset + len values")]
                    // SAFETY: `buf` has `len + 12` values, so `offset + len` fit.
                    unsafe {
                        copy(buf.as_mut_ptr().add(offset), &src)
                    };
                    #[cfg(target_arch = "x86_64")]
                    #[allow(unsafe_code, reason = "a fence")]
                    // SAFETY: SSE2 is baseline on x86_64.
                    unsafe {
                        std::arch::x86_64::_mm_sfence()
                    };
                    let at = format!("{name}, offset {offset}, len {len}");
                    assert_eq!(&buf[offset..offset + len], &src[..], "{at}");
                    assert!(buf[..offset].iter().all(|&x| x == -1.0), "{at}");
                    assert!(buf[offset + len..].iter().all(|&x| x == -1.0), "{at}");
                }
            }
        }
    }

    /// The AVX2 builds of the `f32` rounding and widening give the portable bits, at
    /// lengths around the vector widths.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_avx2_conversions_give_the_portable_bits() {
        if !crate::ops::avx2_fma_detected() {
            return;
        }
        for len in [0, 1, 3, 4, 7, 8, 15, 16, 17, 100] {
            let x = random_tensor(len.max(1), 1, len as u64);
            let src = &x.as_slice()[..len];
            let (mut want, mut got) = (vec![0.5f32], vec![0.5f32]);
            round_extend_body(&mut want, src);
            #[allow(unsafe_code, reason = "the CPU's AVX2 support was detected")]
            // SAFETY: `avx2_fma_detected` found AVX2.
            unsafe {
                round_extend_avx2(&mut got, src)
            };
            assert_eq!(got, want, "rounding, length {len}");
            let narrow: Vec<f32> = src.iter().map(|&v| (v * 3.0) as f32).collect();
            let mut want: Vec<f64> = src.to_vec();
            let mut got = want.clone();
            add_widened_body(&mut want, &narrow);
            #[allow(unsafe_code, reason = "the CPU's AVX2 support was detected")]
            // SAFETY: `avx2_fma_detected` found AVX2.
            unsafe {
                add_widened_avx2(&mut got, &narrow)
            };
            assert_eq!(got, want, "widening, length {len}");
        }
    }

    /// The row-block affine product (tall outputs) equals the copy-then-accumulate one,
    /// for a full addend and a broadcast column, on 1 and 3 threads.
    #[test]
    fn row_block_affine_product_equals_copy_then_product() {
        let (m, k, n) = (2 * ROW_BLOCK + 1001, 7, 5);
        let (a, b) = (random_tensor(m, k, 1), random_tensor(k, n, 2));
        for (d, broadcast) in [
            (random_tensor(m, n, 3), false),
            (random_tensor(m, 1, 4), true),
        ] {
            let mut want = Tensor::from_fn(m, n, |i, j| d.get(i, if broadcast { 0 } else { j }));
            gemm(
                want.as_mat_mut(),
                Accum::Add,
                a.as_mat(),
                b.as_mat(),
                1.0,
                Par::Seq,
            );
            for threads in [1, 3] {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                let got = pool.install(|| {
                    affine_by_row_blocks(
                        a.as_mat(),
                        b.as_mat(),
                        &d,
                        broadcast,
                        std::slice::from_ref(&(0..m)),
                    )
                });
                assert_eq!(got.shape(), (m, n));
                for (x, y) in got.as_slice().iter().zip(want.as_slice()) {
                    assert!((x - y).abs() <= 1e-12, "{x} vs {y} ({threads} threads)");
                }
            }
        }
    }

    /// Every split of [`product`] (rows, inner dimension, none), replacing and
    /// accumulating, equals one sequential faer product, on 1 and 3 threads.
    #[test]
    fn split_products_equal_the_sequential_product() {
        let shapes = [(9000, 7, 5), (6, 9000, 4), (300, 40, 30), (5000, 3, 2)];
        for threads in [1, 3] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            for (i, &(m, k, n)) in shapes.iter().enumerate() {
                let a = random_tensor(m, k, i as u64);
                let b = random_tensor(k, n, 10 + i as u64);
                let c0 = random_tensor(m, n, 20 + i as u64);
                for accum in [Accum::Replace, Accum::Add] {
                    let mut want = c0.clone();
                    gemm(
                        want.as_mat_mut(),
                        accum,
                        a.as_mat(),
                        b.as_mat(),
                        1.0,
                        Par::Seq,
                    );
                    let mut got = c0.clone();
                    pool.install(|| product(got.as_mat_mut(), accum, a.as_mat(), b.as_mat()));
                    let err = got
                        .as_slice()
                        .iter()
                        .zip(want.as_slice())
                        .map(|(x, y)| (x - y).abs())
                        .fold(0.0, f64::max);
                    assert!(
                        err <= 1e-12 * (k as f64),
                        "[{m},{k}]x[{k},{n}] {accum:?} on {threads} threads: {err}"
                    );
                }
            }
        }
    }
}
