//! Dense matrix product `C = A·B`, `A: [m, k]`, `B: [k, n]`, `C: [m, n]`, on faer's GEMM.
//!
//! Backward: `∂L/∂A += ∂L/∂C · Bᵀ` and `∂L/∂B += Aᵀ · ∂L/∂C`, each one GEMM on faer's
//! transposed views (no transposed copies), written straight into the gradient buffer;
//! the product for an input that leads to no param is skipped.

use faer::Accum;
use faer::linalg::matmul::matmul as gemm;

use super::gemm_par;
use crate::{Graph, Tensor};

pub(crate) fn matmul<G: Graph + ?Sized>(g: &mut G, a: &G::Var, b: &G::Var) -> G::Var {
    let (av, bv) = (g.value(a), g.value(b));
    assert_eq!(
        av.cols(),
        bv.rows(),
        "matmul: inner dimensions differ, {:?} x {:?}",
        av.shape(),
        bv.shape()
    );
    let (m, k, n) = (av.rows(), av.cols(), bv.cols());
    let mut out = Tensor::zeros(m, n);
    gemm(
        out.as_mat_mut(),
        Accum::Replace,
        av.as_mat(),
        bv.as_mat(),
        1.0,
        gemm_par(m * k * n),
    );
    g.record(out, &[a, b], |v| {
        let (a, b) = (v[0], v[1]);
        Box::new(move |ctx| {
            let dc = ctx.grad_output();
            let par = gemm_par(m * k * n);
            if ctx.wants(a) {
                let bv = ctx.value(b);
                let (da, accum) = ctx.grad_mut(a);
                gemm(
                    da.as_mat_mut(),
                    accum,
                    dc.as_mat(),
                    bv.as_mat().transpose(),
                    1.0,
                    par,
                );
            }
            if ctx.wants(b) {
                let av = ctx.value(a);
                let (db, accum) = ctx.grad_mut(b);
                gemm(
                    db.as_mat_mut(),
                    accum,
                    av.as_mat().transpose(),
                    dc.as_mat(),
                    1.0,
                    par,
                );
            }
        })
    })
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
