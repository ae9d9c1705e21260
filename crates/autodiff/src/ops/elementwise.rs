//! Element-wise ops on equal shapes `[r, c]` (and broadcasts of a column, a row or a
//! scalar): `a + b`, `a − b`, `a ⊙ b`, `c·x`, `s·x` for a scalar node `s`, `x²`,
//! `√(x + ε)`, `f(x)` for a given `f` and `f′`, and the quartic barrier
//! `(lo − x)₊⁴ + (x − hi)₊⁴`.
//!
//! Backward follows the chain rule element by element: `∂L/∂x = f′(x) ⊙ ∂L/∂y`. Sums
//! over broadcast axes give the gradients of broadcast inputs.

use std::sync::Arc;

use super::{map, zip_for_each, zip_map, zip3_for_each};
use crate::{Graph, Tensor};

fn same_shape(op: &str, a: &Tensor, b: &Tensor) {
    assert_eq!(
        a.shape(),
        b.shape(),
        "{op}: shapes differ, {:?} vs {:?}",
        a.shape(),
        b.shape()
    );
}

pub(crate) fn add<G: Graph + ?Sized>(g: &mut G, a: &G::Var, b: &G::Var) -> G::Var {
    same_shape("add", g.value(a), g.value(b));
    let out = zip_map(g.value(a), g.value(b), |x, y| x + y);
    g.record(out, &[a, b], |v| {
        let (a, b) = (v[0], v[1]);
        Box::new(move |ctx| {
            let dc = ctx.grad_output();
            for x in [a, b] {
                if ctx.wants(x) {
                    ctx.accumulate(x, dc.clone());
                }
            }
        })
    })
}

pub(crate) fn sub<G: Graph + ?Sized>(g: &mut G, a: &G::Var, b: &G::Var) -> G::Var {
    same_shape("sub", g.value(a), g.value(b));
    let out = zip_map(g.value(a), g.value(b), |x, y| x - y);
    g.record(out, &[a, b], |v| {
        let (a, b) = (v[0], v[1]);
        Box::new(move |ctx| {
            let dc = ctx.grad_output();
            if ctx.wants(a) {
                ctx.accumulate(a, dc.clone());
            }
            if ctx.wants(b) {
                let (db, _) = ctx.grad_mut(b);
                zip_for_each(db.as_mut_slice(), dc.as_slice(), |d, g| *d -= g);
            }
        })
    })
}

pub(crate) fn mul<G: Graph + ?Sized>(g: &mut G, a: &G::Var, b: &G::Var) -> G::Var {
    same_shape("mul", g.value(a), g.value(b));
    let out = zip_map(g.value(a), g.value(b), |x, y| x * y);
    g.record(out, &[a, b], |v| {
        let (a, b) = (v[0], v[1]);
        Box::new(move |ctx| {
            let dc = ctx.grad_output();
            for (x, other) in [(a, b), (b, a)] {
                if ctx.wants(x) {
                    let o = ctx.value(other);
                    let (dx, _) = ctx.grad_mut(x);
                    zip3_for_each(dx.as_mut_slice(), dc.as_slice(), o.as_slice(), |d, g, y| {
                        *d += g * y
                    });
                }
            }
        })
    })
}

pub(crate) fn scale<G: Graph + ?Sized>(g: &mut G, x: &G::Var, c: f64) -> G::Var {
    let out = map(g.value(x), |a| c * a);
    g.record(out, &[x], |v| {
        let x = v[0];
        Box::new(move |ctx| {
            let dc = ctx.grad_output();
            let (dx, _) = ctx.grad_mut(x);
            zip_for_each(dx.as_mut_slice(), dc.as_slice(), |d, g| *d += c * g);
        })
    })
}

pub(crate) fn scale_by<G: Graph + ?Sized>(g: &mut G, x: &G::Var, s: &G::Var) -> G::Var {
    assert_eq!(
        g.value(s).shape(),
        (1, 1),
        "scale_by: the scale must be [1, 1]"
    );
    let sv = g.value(s).item();
    let out = map(g.value(x), |a| sv * a);
    g.record(out, &[x, s], |v| {
        let (x, s) = (v[0], v[1]);
        Box::new(move |ctx| {
            let dc = ctx.grad_output();
            let xv = ctx.value(x);
            if ctx.wants(s) {
                let ds: f64 = dc
                    .as_slice()
                    .iter()
                    .zip(xv.as_slice())
                    .map(|(g, a)| g * a)
                    .sum();
                ctx.accumulate(s, Tensor::scalar(ds));
            }
            if ctx.wants(x) {
                let sv = ctx.value(s).item();
                let (dx, _) = ctx.grad_mut(x);
                zip_for_each(dx.as_mut_slice(), dc.as_slice(), |d, g| *d += sv * g);
            }
        })
    })
}

pub(crate) fn add_col<G: Graph + ?Sized>(g: &mut G, x: &G::Var, c: &G::Var) -> G::Var {
    let (xv, cv) = (g.value(x), g.value(c));
    assert_eq!(
        cv.shape(),
        (xv.rows(), 1),
        "add_col: column {:?} does not fit {:?}",
        cv.shape(),
        xv.shape()
    );
    let mut out = xv.clone();
    let col = cv.as_slice();
    super::for_each_col(out.as_mut_slice(), xv.rows(), |_, o| {
        o.iter_mut().zip(col).for_each(|(o, c)| *o += c);
    });
    g.record(out, &[x, c], |v| {
        let (x, c) = (v[0], v[1]);
        Box::new(move |ctx| {
            let dc = ctx.grad_output();
            if ctx.wants(c) {
                let mut dcol = vec![0.0; dc.rows()];
                for j in 0..dc.cols() {
                    dcol.iter_mut().zip(dc.col(j)).for_each(|(d, g)| *d += g);
                }
                ctx.accumulate(c, Tensor::from_vec(dc.rows(), 1, dcol));
            }
            if ctx.wants(x) {
                ctx.accumulate(x, dc.clone());
            }
        })
    })
}

pub(crate) fn square<G: Graph + ?Sized>(g: &mut G, x: &G::Var) -> G::Var {
    let out = map(g.value(x), |a| a * a);
    g.record(out, &[x], |v| {
        let x = v[0];
        Box::new(move |ctx| {
            let (dc, xv) = (ctx.grad_output(), ctx.value(x));
            let (dx, _) = ctx.grad_mut(x);
            zip3_for_each(
                dx.as_mut_slice(),
                dc.as_slice(),
                xv.as_slice(),
                |d, g, a| *d += 2.0 * a * g,
            );
        })
    })
}

pub(crate) fn sqrt_eps<G: Graph + ?Sized>(g: &mut G, x: &G::Var, eps: f64) -> G::Var {
    let out = map(g.value(x), |a| (a + eps).sqrt());
    g.record(out, &[x], |v| {
        let x = v[0];
        Box::new(move |ctx| {
            let (dc, y) = (ctx.grad_output(), ctx.output());
            let (dx, _) = ctx.grad_mut(x);
            zip3_for_each(dx.as_mut_slice(), dc.as_slice(), y.as_slice(), |d, g, y| {
                *d += g / (2.0 * y)
            });
        })
    })
}

pub(crate) fn map_with<G, F, DF>(g: &mut G, x: &G::Var, f: F, df: DF) -> G::Var
where
    G: Graph + ?Sized,
    F: Fn(f64) -> f64 + Sync,
    DF: Fn(f64) -> f64 + Send + Sync + 'static,
{
    let out = map(g.value(x), f);
    g.record(out, &[x], |v| {
        let x = v[0];
        let df = Arc::new(df);
        Box::new(move |ctx| {
            let (dc, xv) = (ctx.grad_output(), ctx.value(x));
            let (dx, _) = ctx.grad_mut(x);
            zip3_for_each(
                dx.as_mut_slice(),
                dc.as_slice(),
                xv.as_slice(),
                |d, g, a| *d += g * df(a),
            );
        })
    })
}

/// `(lo − x)₊⁴ + (x − hi)₊⁴`: zero inside `[lo, hi]`, quartic outside, twice
/// continuously differentiable everywhere.
pub(crate) fn barrier4<G: Graph + ?Sized>(g: &mut G, x: &G::Var, lo: f64, hi: f64) -> G::Var {
    assert!(lo <= hi, "barrier4: empty interval [{lo}, {hi}]");
    let f = move |a: f64| (lo - a).max(0.0).powi(4) + (a - hi).max(0.0).powi(4);
    let df = move |a: f64| -4.0 * (lo - a).max(0.0).powi(3) + 4.0 * (a - hi).max(0.0).powi(3);
    map_with(g, x, f, df)
}
