//! Reductions: `Σ x` and `Σ x²` over all elements (→ `[1, 1]`), `Σᵢⱼ wᵢ xᵢⱼ²` with one
//! weight per row, the inner product `⟨a, b⟩ = Σ aᵢⱼ bᵢⱼ`, and sums along one axis:
//! `row_sums: [r, c] → [r, 1]`, `col_sums: [r, c] → [1, c]`.
//!
//! Backward broadcasts the reduced gradient back over the summed axis, times the
//! derivative of the summand (`1`, `2x`, `2wᵢx`, the other factor).

use rayon::prelude::*;

use super::{for_each_col, zip_for_each};
use crate::{Graph, Tensor};

pub(crate) fn par_sum(x: &[f64], f: impl Fn(usize, f64) -> f64 + Sync) -> f64 {
    const CHUNK: usize = 1 << 14;
    x.par_chunks(CHUNK)
        .enumerate()
        .map(|(c, xs)| {
            xs.iter()
                .enumerate()
                .map(|(i, &a)| f(c * CHUNK + i, a))
                .sum::<f64>()
        })
        .sum()
}

pub(crate) fn sum<G: Graph + ?Sized>(g: &mut G, x: &G::Var) -> G::Var {
    let out = Tensor::scalar(par_sum(g.value(x).as_slice(), |_, a| a));
    g.record(out, &[x], |v| {
        let x = v[0];
        Box::new(move |ctx| {
            let s = ctx.grad_output().item();
            let (dx, _) = ctx.grad_mut(x);
            dx.as_mut_slice().par_iter_mut().for_each(|d| *d += s);
        })
    })
}

pub(crate) fn sum_squares<G: Graph + ?Sized>(g: &mut G, x: &G::Var) -> G::Var {
    let out = Tensor::scalar(par_sum(g.value(x).as_slice(), |_, a| a * a));
    g.record(out, &[x], |v| {
        let x = v[0];
        Box::new(move |ctx| {
            let s = ctx.grad_output().item();
            let xv = ctx.value(x);
            let (dx, _) = ctx.grad_mut(x);
            zip_for_each(dx.as_mut_slice(), xv.as_slice(), |d, a| *d += 2.0 * s * a);
        })
    })
}

pub(crate) fn weighted_sum_squares<G: Graph + ?Sized>(
    g: &mut G,
    x: &G::Var,
    row_weights: &[f64],
) -> G::Var {
    let xv = g.value(x);
    assert_eq!(
        row_weights.len(),
        xv.rows(),
        "weighted_sum_squares: {} weights for {} rows",
        row_weights.len(),
        xv.rows()
    );
    let rows = xv.rows();
    let out = Tensor::scalar(par_sum(xv.as_slice(), |i, a| row_weights[i % rows] * a * a));
    g.record(out, &[x], |v| {
        let x = v[0];
        let w = row_weights.to_vec();
        Box::new(move |ctx| {
            let s = ctx.grad_output().item();
            let xv = ctx.value(x);
            let (dx, _) = ctx.grad_mut(x);
            for_each_col(dx.as_mut_slice(), rows, |j, d| {
                for ((d, a), w) in d.iter_mut().zip(xv.col(j)).zip(&w) {
                    *d += 2.0 * s * w * a;
                }
            });
        })
    })
}

pub(crate) fn inner<G: Graph + ?Sized>(g: &mut G, a: &G::Var, b: &G::Var) -> G::Var {
    let (av, bv) = (g.value(a), g.value(b));
    assert_eq!(
        av.shape(),
        bv.shape(),
        "inner: shapes differ, {:?} vs {:?}",
        av.shape(),
        bv.shape()
    );
    let bs = bv.as_slice();
    let out = Tensor::scalar(par_sum(av.as_slice(), |i, x| x * bs[i]));
    g.record(out, &[a, b], |v| {
        let (a, b) = (v[0], v[1]);
        Box::new(move |ctx| {
            let s = ctx.grad_output().item();
            for (x, other) in [(a, b), (b, a)] {
                if ctx.wants(x) {
                    let o = ctx.value(other);
                    let (dx, _) = ctx.grad_mut(x);
                    zip_for_each(dx.as_mut_slice(), o.as_slice(), |d, y| *d += s * y);
                }
            }
        })
    })
}

pub(crate) fn row_sums<G: Graph + ?Sized>(g: &mut G, x: &G::Var) -> G::Var {
    let xv = g.value(x);
    let mut out = vec![0.0; xv.rows()];
    for j in 0..xv.cols() {
        out.iter_mut().zip(xv.col(j)).for_each(|(o, a)| *o += a);
    }
    let out = Tensor::from_vec(xv.rows(), 1, out);
    g.record(out, &[x], |v| {
        let x = v[0];
        Box::new(move |ctx| {
            let dc = ctx.grad_output();
            let (dx, _) = ctx.grad_mut(x);
            let rows = dx.rows();
            for_each_col(dx.as_mut_slice(), rows, |_, d| {
                d.iter_mut().zip(dc.as_slice()).for_each(|(d, g)| *d += g);
            });
        })
    })
}

pub(crate) fn col_sums<G: Graph + ?Sized>(g: &mut G, x: &G::Var) -> G::Var {
    let xv = g.value(x);
    let out: Vec<f64> = (0..xv.cols()).map(|j| xv.col(j).iter().sum()).collect();
    let out = Tensor::from_vec(1, xv.cols(), out);
    g.record(out, &[x], |v| {
        let x = v[0];
        Box::new(move |ctx| {
            let dc = ctx.grad_output();
            let (dx, _) = ctx.grad_mut(x);
            let rows = dx.rows();
            for_each_col(dx.as_mut_slice(), rows, |j, d| {
                let s = dc.as_slice()[j];
                d.iter_mut().for_each(|d| *d += s);
            });
        })
    })
}
