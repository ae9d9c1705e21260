//! Graph (uniform) and cotangent Laplacians as sparse `V × V` matrices.
//!
//! Convention: `L = D − W`, with symmetric non-negative edge weights `w_ij` and
//! `D = diag(Σ_j w_ij)`, so `(L x)_i = Σ_j w_ij (x_i − x_j)`. `L` is symmetric positive
//! semi-definite, every row sums to 0 and `L · 1 = 0`. Applied to positions, `−(L x)_i` points
//! from vertex `i` towards the weighted mean of its neighbours (the "umbrella" direction); for
//! the cotangent weights `L x` approximates `−2 A_i H_i n_i` (mean curvature `H`, vertex area
//! `A_i`), in position units (cm for ICT). Smoothness penalties use `‖L φ‖²`.
//!
//! - [`uniform_laplacian`]: `w_ij = 1` for every mesh edge (quads keep their four edges; no
//!   diagonals).
//! - [`cotangent_laplacian`]: `w_ij = ½ Σ cot θ` over the triangles that contain edge `ij`,
//!   `θ` the angle opposite the edge. Polygons are triangulated as a fan from their first
//!   corner, `(p_0, p_k, p_{k+1})`, so the diagonals of quads get weights too (and the weights
//!   depend on which corner is first for non-planar quads). Degenerate triangles (zero area)
//!   contribute nothing. Weights may be negative where angles are obtuse.
//!
//! Both reproduce the classic property that `L` applied to an affine function vanishes at
//! interior vertices: the uniform one on regular grids, the cotangent one on any planar
//! mesh whose fan triangles do not overlap.

use faer::sparse::{SparseRowMat, SymbolicSparseRowMat};
use rayon::prelude::*;

use crate::{Edges, Topology};

/// Rows per parallel task in [`apply_laplacian`]; smaller problems run on one thread.
const ROWS_PER_TASK: usize = 4096;

/// Graph Laplacian `L = D − A` of the mesh edges (`A` the 0/1 adjacency), `V × V` with
/// `V = n_vertices`.
///
/// # Panics
/// When a face refers to a vertex `≥ n_vertices` (readers reject such files).
pub fn uniform_laplacian(n_vertices: usize, topology: &Topology) -> SparseRowMat<usize, f64> {
    let edges = Edges::new(topology);
    let mut entries = Vec::with_capacity(4 * edges.len());
    for &[a, b] in &edges.edges {
        push_edge(&mut entries, a, b, 1.0);
    }
    assemble(n_vertices, entries)
}

/// Cotangent Laplacian `L = D − W` with `w_ij = ½ Σ cot θ` (fan triangulation of polygons,
/// see the [module documentation](self)), `V × V` with `V = positions.len()`.
///
/// # Panics
/// When a face refers to a vertex outside `positions` (readers reject such files).
pub fn cotangent_laplacian(
    positions: &[[f64; 3]],
    topology: &Topology,
) -> SparseRowMat<usize, f64> {
    let mut entries = Vec::with_capacity(12 * topology.n_corners());
    for face in topology.faces() {
        for w in face[1..].windows(2) {
            let tri = [face[0], w[0], w[1]];
            let p = tri.map(|v| positions[v as usize]);
            // Corner k is opposite the edge (k + 1, k + 2).
            for k in 0..3 {
                let (i, j) = ((k + 1) % 3, (k + 2) % 3);
                let u = sub(p[i], p[k]);
                let v = sub(p[j], p[k]);
                let c = cross(u, v);
                let sin_area = (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt();
                if sin_area <= f64::MIN_POSITIVE {
                    break;
                }
                let cot = (u[0] * v[0] + u[1] * v[1] + u[2] * v[2]) / sin_area;
                if tri[i] != tri[j] {
                    push_edge(&mut entries, tri[i], tri[j], 0.5 * cot);
                }
            }
        }
    }
    assemble(positions.len(), entries)
}

/// `y = L x` for `x` of shape `[V, 3]` (one column per coordinate), `V = L.nrows()`,
/// parallel over rows for large `V`.
///
/// # Panics
/// When `x.len()` differs from `L`'s column count.
pub fn apply_laplacian(l: &SparseRowMat<usize, f64>, x: &[[f64; 3]]) -> Vec<[f64; 3]> {
    assert_eq!(
        x.len(),
        l.ncols(),
        "apply_laplacian: x has {} rows, L has {} columns",
        x.len(),
        l.ncols()
    );
    let symbolic = l.symbolic();
    let col_idx = symbolic.col_idx();
    let val = l.val();
    let row = |i: usize| {
        let mut acc = [0.0; 3];
        for k in symbolic.row_range(i) {
            let xj = x[col_idx[k]];
            let w = val[k];
            acc = [acc[0] + w * xj[0], acc[1] + w * xj[1], acc[2] + w * xj[2]];
        }
        acc
    };
    let n = l.nrows();
    if n >= 2 * ROWS_PER_TASK {
        (0..n)
            .into_par_iter()
            .with_min_len(ROWS_PER_TASK)
            .map(row)
            .collect()
    } else {
        (0..n).map(row).collect()
    }
}

/// Adds the contribution of weight `w` on edge `{a, b}` to the triplets of `D − W`.
#[inline]
fn push_edge(entries: &mut Vec<(u64, f64)>, a: u32, b: u32, w: f64) {
    let key = |r: u32, c: u32| (u64::from(r) << 32) | u64::from(c);
    entries.push((key(a, b), -w));
    entries.push((key(b, a), -w));
    entries.push((key(a, a), w));
    entries.push((key(b, b), w));
}

/// Sums duplicate `(row << 32 | col, value)` triplets into a CSR matrix.
fn assemble(n: usize, mut entries: Vec<(u64, f64)>) -> SparseRowMat<usize, f64> {
    entries.sort_unstable_by_key(|e| e.0);
    let mut row_ptr = vec![0usize; n + 1];
    let mut col_idx = Vec::with_capacity(entries.len() / 2);
    let mut val = Vec::with_capacity(entries.len() / 2);
    for chunk in entries.chunk_by(|a, b| a.0 == b.0) {
        let r = (chunk[0].0 >> 32) as usize;
        let c = (chunk[0].0 & 0xffff_ffff) as usize;
        assert!(
            r < n && c < n,
            "vertex index {} out of range (V = {n})",
            r.max(c)
        );
        row_ptr[r + 1] += 1;
        col_idx.push(c);
        val.push(chunk.iter().map(|e| e.1).sum::<f64>());
    }
    for r in 0..n {
        row_ptr[r + 1] += row_ptr[r];
    }
    let symbolic = SymbolicSparseRowMat::new_checked(n, n, row_ptr, None, col_idx);
    SparseRowMat::new(symbolic, val)
}

#[inline]
fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline]
fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
