//! Batched 3-vector geometry in the point layout `[3M, N]`: column `j` holds `M` points,
//! point `p`'s xyz at rows `3p..3p + 3`. Because columns are contiguous the whole buffer
//! is one run of xyz triples, and per-point values (`[M, N]`) follow the same order.
//!
//! - `cross3(a, b) = a × b` (`[3M, N]`); backward `∂a = b × g`, `∂b = g × a`.
//! - `dot3(a, b) = a·b` (`[M, N]`); backward `∂a = g b`, `∂b = g a`.
//! - `norm_sq3(a) = ‖a‖²` (`[M, N]`); backward `∂a = 2 g a`.
//! - `normalize3(a, ε) = a / r`, `r = √(‖a‖² + ε)`; backward `∂a = (g − y (y·g)) / r`.
//! - `scale_points(a, s) = s_p a_p` for `s: [M, N]`.
//! - `add_translation(X, t) = X_p + t_j` for `t: [3, N]` (one offset per column).

use rayon::prelude::*;

use crate::{Graph, Tensor};

/// Triples per rayon task.
const POINTS_PER_TASK: usize = 4096;

fn points_layout(op: &str, x: &Tensor) -> usize {
    assert_eq!(
        x.rows() % 3,
        0,
        "{op}: {} rows are not xyz triples",
        x.rows()
    );
    x.rows() / 3
}

fn cross(a: &[f64], b: &[f64]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Runs `f(out_item, a_point, b_point)` over every point; `out` has `width` values per
/// point (1 or 3).
fn for_each_point(
    out: &mut [f64],
    width: usize,
    a: &[f64],
    b: &[f64],
    f: impl Fn(&mut [f64], &[f64], &[f64]) + Sync,
) {
    out.par_chunks_mut(width * POINTS_PER_TASK)
        .zip(a.par_chunks(3 * POINTS_PER_TASK))
        .zip(b.par_chunks(3 * POINTS_PER_TASK))
        .for_each(|((o, a), b)| {
            for ((o, a), b) in o.chunks_mut(width).zip(a.chunks(3)).zip(b.chunks(3)) {
                f(o, a, b);
            }
        });
}

pub(crate) fn cross3<G: Graph + ?Sized>(g: &mut G, a: &G::Var, b: &G::Var) -> G::Var {
    let (av, bv) = (g.value(a), g.value(b));
    assert_eq!(
        av.shape(),
        bv.shape(),
        "cross3: shapes differ, {:?} vs {:?}",
        av.shape(),
        bv.shape()
    );
    points_layout("cross3", av);
    let mut out = vec![0.0; av.len()];
    for_each_point(&mut out, 3, av.as_slice(), bv.as_slice(), |o, a, b| {
        o.copy_from_slice(&cross(a, b))
    });
    let out = Tensor::from_vec(av.rows(), av.cols(), out);
    g.record(out, &[a, b], |v| {
        let (a, b) = (v[0], v[1]);
        Box::new(move |ctx| {
            let gy = ctx.grad_output();
            // ∂⟨g, a × b⟩/∂a = b × g and ∂/∂b = g × a.
            if ctx.wants(a) {
                let bv = ctx.value(b);
                let (da, _) = ctx.grad_mut(a);
                for_each_point(
                    da.as_mut_slice(),
                    3,
                    bv.as_slice(),
                    gy.as_slice(),
                    |d, b, g| {
                        d.iter_mut().zip(cross(b, g)).for_each(|(d, c)| *d += c);
                    },
                );
            }
            if ctx.wants(b) {
                let av = ctx.value(a);
                let (db, _) = ctx.grad_mut(b);
                for_each_point(
                    db.as_mut_slice(),
                    3,
                    gy.as_slice(),
                    av.as_slice(),
                    |d, g, a| {
                        d.iter_mut().zip(cross(g, a)).for_each(|(d, c)| *d += c);
                    },
                );
            }
        })
    })
}

/// `∂x += s_p · w_p` for every point, `s` one value per point.
fn add_scaled_points(dx: &mut [f64], s: &[f64], w: &[f64], f: impl Fn(f64) -> f64 + Sync) {
    dx.par_chunks_mut(3 * POINTS_PER_TASK)
        .zip(s.par_chunks(POINTS_PER_TASK))
        .zip(w.par_chunks(3 * POINTS_PER_TASK))
        .for_each(|((d, s), w)| {
            for ((d, &s), w) in d.chunks_mut(3).zip(s).zip(w.chunks(3)) {
                let s = f(s);
                d.iter_mut().zip(w).for_each(|(d, w)| *d += s * w);
            }
        });
}

pub(crate) fn dot3<G: Graph + ?Sized>(g: &mut G, a: &G::Var, b: &G::Var) -> G::Var {
    let (av, bv) = (g.value(a), g.value(b));
    assert_eq!(
        av.shape(),
        bv.shape(),
        "dot3: shapes differ, {:?} vs {:?}",
        av.shape(),
        bv.shape()
    );
    let m = points_layout("dot3", av);
    let mut out = vec![0.0; m * av.cols()];
    for_each_point(&mut out, 1, av.as_slice(), bv.as_slice(), |o, a, b| {
        o[0] = dot(a, b)
    });
    let out = Tensor::from_vec(m, av.cols(), out);
    g.record(out, &[a, b], |v| {
        let (a, b) = (v[0], v[1]);
        Box::new(move |ctx| {
            let gy = ctx.grad_output();
            for (x, other) in [(a, b), (b, a)] {
                if ctx.wants(x) {
                    let o = ctx.value(other);
                    let (dx, _) = ctx.grad_mut(x);
                    add_scaled_points(dx.as_mut_slice(), gy.as_slice(), o.as_slice(), |s| s);
                }
            }
        })
    })
}

pub(crate) fn norm_sq3<G: Graph + ?Sized>(g: &mut G, a: &G::Var) -> G::Var {
    let av = g.value(a);
    let m = points_layout("norm_sq3", av);
    let mut out = vec![0.0; m * av.cols()];
    for_each_point(&mut out, 1, av.as_slice(), av.as_slice(), |o, a, _| {
        o[0] = dot(a, a)
    });
    let out = Tensor::from_vec(m, av.cols(), out);
    g.record(out, &[a], |v| {
        let a = v[0];
        Box::new(move |ctx| {
            let (gy, av) = (ctx.grad_output(), ctx.value(a));
            let (da, _) = ctx.grad_mut(a);
            add_scaled_points(da.as_mut_slice(), gy.as_slice(), av.as_slice(), |s| 2.0 * s);
        })
    })
}

pub(crate) fn normalize3<G: Graph + ?Sized>(g: &mut G, a: &G::Var, eps: f64) -> G::Var {
    let av = g.value(a);
    points_layout("normalize3", av);
    let mut out = vec![0.0; av.len()];
    for_each_point(&mut out, 3, av.as_slice(), av.as_slice(), |o, a, _| {
        let r = (dot(a, a) + eps).sqrt();
        o.iter_mut().zip(a).for_each(|(o, a)| *o = a / r);
    });
    let out = Tensor::from_vec(av.rows(), av.cols(), out);
    g.record(out, &[a], |v| {
        let a = v[0];
        Box::new(move |ctx| {
            let (gy, y, av) = (ctx.grad_output(), ctx.output(), ctx.value(a));
            let (da, _) = ctx.grad_mut(a);
            da.as_mut_slice()
                .par_chunks_mut(3 * POINTS_PER_TASK)
                .zip(gy.as_slice().par_chunks(3 * POINTS_PER_TASK))
                .zip(y.as_slice().par_chunks(3 * POINTS_PER_TASK))
                .zip(av.as_slice().par_chunks(3 * POINTS_PER_TASK))
                .for_each(|(((d, g), y), a)| {
                    for (((d, g), y), a) in d
                        .chunks_mut(3)
                        .zip(g.chunks(3))
                        .zip(y.chunks(3))
                        .zip(a.chunks(3))
                    {
                        let r = (dot(a, a) + eps).sqrt();
                        let yg = dot(y, g);
                        for k in 0..3 {
                            d[k] += (g[k] - y[k] * yg) / r;
                        }
                    }
                });
        })
    })
}

pub(crate) fn scale_points<G: Graph + ?Sized>(g: &mut G, x: &G::Var, s: &G::Var) -> G::Var {
    let (xv, sv) = (g.value(x), g.value(s));
    let m = points_layout("scale_points", xv);
    assert_eq!(
        sv.shape(),
        (m, xv.cols()),
        "scale_points: scales {:?} do not fit points {:?}",
        sv.shape(),
        xv.shape()
    );
    let mut out = Tensor::zeros(xv.rows(), xv.cols());
    add_scaled_points(out.as_mut_slice(), sv.as_slice(), xv.as_slice(), |s| s);
    g.record(out, &[x, s], |v| {
        let (x, s) = (v[0], v[1]);
        Box::new(move |ctx| {
            let gy = ctx.grad_output();
            if ctx.wants(x) {
                let sv = ctx.value(s);
                let (dx, _) = ctx.grad_mut(x);
                add_scaled_points(dx.as_mut_slice(), sv.as_slice(), gy.as_slice(), |s| s);
            }
            if ctx.wants(s) {
                let xv = ctx.value(x);
                let (ds, _) = ctx.grad_mut(s);
                for_each_point(
                    ds.as_mut_slice(),
                    1,
                    xv.as_slice(),
                    gy.as_slice(),
                    |d, x, g| d[0] += dot(x, g),
                );
            }
        })
    })
}

pub(crate) fn add_translation<G: Graph + ?Sized>(g: &mut G, x: &G::Var, t: &G::Var) -> G::Var {
    let (xv, tv) = (g.value(x), g.value(t));
    points_layout("add_translation", xv);
    assert_eq!(
        tv.shape(),
        (3, xv.cols()),
        "add_translation: offsets {:?} do not fit points {:?}",
        tv.shape(),
        xv.shape()
    );
    let mut out = xv.clone();
    super::for_each_col(out.as_mut_slice(), xv.rows(), |j, o| {
        let t = tv.col(j);
        o.chunks_mut(3)
            .for_each(|p| p.iter_mut().zip(t).for_each(|(p, t)| *p += t));
    });
    g.record(out, &[x, t], |v| {
        let (x, t) = (v[0], v[1]);
        Box::new(move |ctx| {
            let gy = ctx.grad_output();
            if ctx.wants(t) {
                let cols: Vec<f64> = (0..gy.cols())
                    .flat_map(|j| {
                        let mut s = [0.0; 3];
                        gy.col(j)
                            .chunks(3)
                            .for_each(|p| s.iter_mut().zip(p).for_each(|(s, p)| *s += p));
                        s
                    })
                    .collect();
                ctx.accumulate(t, Tensor::from_vec(3, gy.cols(), cols));
            }
            if ctx.wants(x) {
                ctx.accumulate(x, gy.clone());
            }
        })
    })
}
