//! Layout ops: reshape (no copy), row and column slices, concatenation, and gathers by
//! index with their adjoint scatter-adds.
//!
//! Gathers act on blocks of `b` consecutive rows: `b = 1` for plain rows, `b = 3` for the
//! `[3V, N]` point layout (vertex `v`'s xyz at rows `3v..3v + 3` of each column), so
//! `gather(X, idx)[b·l + d, j] = X[b·idx[l] + d, j]`. The adjoint of a gather is the
//! scatter-add `scatter(Y, idx, n)[b·i + d, j] = Σ_{l: idx[l] = i} Y[b·l + d, j]`, and
//! each is the other's backward.

use super::for_each_col;
use crate::{Graph, Tensor};

pub(crate) fn reshape<G: Graph + ?Sized>(
    g: &mut G,
    x: &G::Var,
    rows: usize,
    cols: usize,
) -> G::Var {
    let xv = g.value(x);
    assert_eq!(
        rows * cols,
        xv.len(),
        "reshape: {:?} cannot become [{rows}, {cols}]",
        xv.shape()
    );
    let out = xv.reshaped(rows, cols);
    g.record(out, &[x], |v| {
        let x = v[0];
        Box::new(move |ctx| {
            let (r, c) = x.shape();
            ctx.accumulate(x, ctx.grad_output().reshaped(r, c));
        })
    })
}

pub(crate) fn rows<G: Graph + ?Sized>(g: &mut G, x: &G::Var, start: usize, len: usize) -> G::Var {
    let xv = g.value(x);
    assert!(
        start + len <= xv.rows(),
        "rows: [{start}, {}) outside {} rows",
        start + len,
        xv.rows()
    );
    let mut out = vec![0.0; len * xv.cols()];
    for_each_col(&mut out, len, |j, o| {
        o.copy_from_slice(&xv.col(j)[start..start + len])
    });
    let out = Tensor::from_vec(len, xv.cols(), out);
    g.record(out, &[x], |v| {
        let x = v[0];
        Box::new(move |ctx| {
            let dc = ctx.grad_output();
            let (dx, _) = ctx.grad_mut(x);
            let r = dx.rows();
            for_each_col(dx.as_mut_slice(), r, |j, d| {
                d[start..start + len]
                    .iter_mut()
                    .zip(dc.col(j))
                    .for_each(|(d, g)| *d += g);
            });
        })
    })
}

pub(crate) fn cols<G: Graph + ?Sized>(g: &mut G, x: &G::Var, start: usize, len: usize) -> G::Var {
    let xv = g.value(x);
    assert!(
        start + len <= xv.cols(),
        "cols: [{start}, {}) outside {} columns",
        start + len,
        xv.cols()
    );
    let r = xv.rows();
    let out = Tensor::from_vec(r, len, xv.as_slice()[start * r..(start + len) * r].to_vec());
    g.record(out, &[x], |v| {
        let x = v[0];
        Box::new(move |ctx| {
            let dc = ctx.grad_output();
            let (dx, _) = ctx.grad_mut(x);
            dx.as_mut_slice()[start * r..(start + len) * r]
                .iter_mut()
                .zip(dc.as_slice())
                .for_each(|(d, g)| *d += g);
        })
    })
}

pub(crate) fn concat_rows<G: Graph + ?Sized>(g: &mut G, parts: &[&G::Var]) -> G::Var {
    assert!(!parts.is_empty(), "concat_rows: nothing to concatenate");
    let values: Vec<&Tensor> = parts.iter().map(|p| g.value(p)).collect();
    let cols = values[0].cols();
    assert!(
        values.iter().all(|v| v.cols() == cols),
        "concat_rows: parts have different column counts"
    );
    let offsets: Vec<usize> = values
        .iter()
        .scan(0, |acc, v| {
            let o = *acc;
            *acc += v.rows();
            Some(o)
        })
        .collect();
    let total: usize = values.iter().map(|v| v.rows()).sum();
    let mut out = vec![0.0; total * cols];
    for_each_col(&mut out, total, |j, o| {
        for (v, &off) in values.iter().zip(&offsets) {
            o[off..off + v.rows()].copy_from_slice(v.col(j));
        }
    });
    let out = Tensor::from_vec(total, cols, out);
    g.record(out, parts, |v| {
        let vars = v.to_vec();
        Box::new(move |ctx| {
            let dc = ctx.grad_output();
            for (&x, &off) in vars.iter().zip(&offsets) {
                if ctx.wants(x) {
                    let r = x.shape().0;
                    let (dx, _) = ctx.grad_mut(x);
                    for_each_col(dx.as_mut_slice(), r, |j, d| {
                        d.iter_mut()
                            .zip(&dc.col(j)[off..off + r])
                            .for_each(|(d, g)| *d += g);
                    });
                }
            }
        })
    })
}

pub(crate) fn concat_cols<G: Graph + ?Sized>(g: &mut G, parts: &[&G::Var]) -> G::Var {
    assert!(!parts.is_empty(), "concat_cols: nothing to concatenate");
    let values: Vec<&Tensor> = parts.iter().map(|p| g.value(p)).collect();
    let rows = values[0].rows();
    assert!(
        values.iter().all(|v| v.rows() == rows),
        "concat_cols: parts have different row counts"
    );
    let mut out = Vec::with_capacity(values.iter().map(|v| v.len()).sum());
    for v in &values {
        out.extend_from_slice(v.as_slice());
    }
    let out = Tensor::from_vec(rows, out.len() / rows.max(1), out);
    g.record(out, parts, |v| {
        let vars = v.to_vec();
        Box::new(move |ctx| {
            let dc = ctx.grad_output();
            let mut off = 0;
            for &x in &vars {
                let n = x.shape().0 * x.shape().1;
                if ctx.wants(x) {
                    let part = dc.as_slice()[off..off + n].to_vec();
                    ctx.accumulate(x, Tensor::from_vec(x.shape().0, x.shape().1, part));
                }
                off += n;
            }
        })
    })
}

/// Forward gather of `block`-row blocks (see the module docs).
fn gather_blocks(x: &Tensor, idx: &[u32], block: usize) -> Tensor {
    let n_blocks = x.rows() / block;
    assert!(
        idx.iter().all(|&i| (i as usize) < n_blocks),
        "gather: an index is out of range for {n_blocks} blocks"
    );
    let rows = block * idx.len();
    let mut out = vec![0.0; rows * x.cols()];
    for_each_col(&mut out, rows, |j, o| {
        let xc = x.col(j);
        for (l, &i) in idx.iter().enumerate() {
            let i = i as usize;
            o[block * l..block * (l + 1)].copy_from_slice(&xc[block * i..block * (i + 1)]);
        }
    });
    Tensor::from_vec(rows, x.cols(), out)
}

/// Adds `y`'s blocks into `out` at the indexed blocks (see the module docs).
fn scatter_blocks_into(out: &mut Tensor, y: &Tensor, idx: &[u32], block: usize) {
    let rows = out.rows();
    assert!(
        idx.iter().all(|&i| (i as usize) < rows / block),
        "scatter_add: an index is out of range for {} blocks",
        rows / block
    );
    for_each_col(out.as_mut_slice(), rows, |j, o| {
        let yc = y.col(j);
        for (l, &i) in idx.iter().enumerate() {
            let i = i as usize;
            o[block * i..block * (i + 1)]
                .iter_mut()
                .zip(&yc[block * l..block * (l + 1)])
                .for_each(|(o, y)| *o += y);
        }
    });
}

pub(crate) fn gather<G: Graph + ?Sized>(
    g: &mut G,
    x: &G::Var,
    idx: &[u32],
    block: usize,
) -> G::Var {
    let xv = g.value(x);
    assert_eq!(
        xv.rows() % block,
        0,
        "gather: {} rows are not blocks of {block}",
        xv.rows()
    );
    let out = gather_blocks(xv, idx, block);
    g.record(out, &[x], |v| {
        let x = v[0];
        let idx = idx.to_vec();
        Box::new(move |ctx| {
            let dc = ctx.grad_output();
            let (dx, _) = ctx.grad_mut(x);
            scatter_blocks_into(dx, dc, &idx, block);
        })
    })
}

pub(crate) fn scatter_add<G: Graph + ?Sized>(
    g: &mut G,
    y: &G::Var,
    idx: &[u32],
    n_blocks: usize,
    block: usize,
) -> G::Var {
    let yv = g.value(y);
    assert_eq!(
        yv.rows(),
        block * idx.len(),
        "scatter_add: {} rows for {} indices of {block} rows",
        yv.rows(),
        idx.len()
    );
    let mut out = Tensor::zeros(block * n_blocks, yv.cols());
    scatter_blocks_into(&mut out, yv, idx, block);
    g.record(out, &[y], |v| {
        let y = v[0];
        let idx = idx.to_vec();
        Box::new(move |ctx| {
            let gy = gather_blocks(ctx.grad_output(), &idx, block);
            ctx.accumulate(y, gy);
        })
    })
}
