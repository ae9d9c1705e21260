//! A constant matrix `E: [m, k]` kept by blocks of rows, each block holding only the
//! columns in which some entry exceeds a floor ([`BlockRows`]), and its products with a
//! dense factor: `Y += E·F` block by block on the tall kernel (`ops/tall.rs`), and
//! `∂F = Eᵀ·∂Y` as one part per block of [`BACKWARD_ROWS`] rows, summed in block order.
//!
//! An expression basis is the case it serves: a blendshape moves few vertices, and a
//! block of 85 vertices is moved by about half of ICT's 53 expressions by more than 1 µm,
//! while 64% of its entries are exactly zero and the rest spread thinly over the face
//! (36% non-zero, 26% above 1 µm). With a floor of zero the blocks keep every column with
//! a non-zero entry and the products are exact (the zero columns only add zeros); with a
//! floor `τ > 0` the columns whose entries in a block are all at most `τ` in magnitude
//! are dropped there, so every dropped entry is at most `τ` and `E·F` moves by at most
//! `τ·Σ_e |f_e|` per row.

use std::ops::Range;

use faer::linalg::matmul::matmul as gemm;
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

use super::tall::{Base, PackedB, add_product};
use crate::Tensor;

/// Rows per block of a [`BlockRows`]: 256 rows are 85⅓ points of three coordinates, and
/// a multiple of eight (the tall kernel's panel), dividing the pair's 2,048-row tasks.
pub const BLOCK: usize = 256;

/// Rows per task of the backward product: the parts of `∂F`, one per task, are summed in
/// task order, so the bits do not depend on the thread count.
pub const BACKWARD_ROWS: usize = 2048;

/// One block: rows `rows` of the columns `cols` of `E`, column-major
/// `[rows.len(), cols.len()]`.
#[derive(Clone, Debug)]
struct Block {
    rows: Range<usize>,
    cols: Vec<usize>,
    values: Vec<f64>,
}

impl Block {
    fn values(&self) -> MatRef<'_, f64> {
        MatRef::from_column_major_slice(&self.values, self.rows.len(), self.cols.len())
    }
}

/// A constant `[m, k]` matrix by blocks of [`BLOCK`] rows, each block with the columns
/// that hold an entry above the floor (see the [module documentation](self)). Blocks
/// with no such column are left out.
#[derive(Clone, Debug)]
pub struct BlockRows {
    m: usize,
    k: usize,
    floor: f64,
    blocks: Vec<Block>,
}

impl BlockRows {
    /// `e` by blocks of [`BLOCK`] rows, keeping in each block the columns with an entry
    /// of magnitude above `floor` (`≥ 0`; zero keeps every non-zero entry).
    ///
    /// # Panics
    /// If `floor` is negative or not finite.
    pub fn new(e: &Tensor, floor: f64) -> Self {
        assert!(
            floor.is_finite() && floor >= 0.0,
            "BlockRows: the floor must be finite and ≥ 0, not {floor}"
        );
        let (m, k) = e.shape();
        let starts: Vec<usize> = (0..m).step_by(BLOCK).collect();
        let blocks = starts
            .into_par_iter()
            .filter_map(|r0| {
                let rows = r0..(r0 + BLOCK).min(m);
                let cols: Vec<usize> = (0..k)
                    .filter(|&j| e.col(j)[rows.clone()].iter().any(|x| x.abs() > floor))
                    .collect();
                if cols.is_empty() {
                    return None;
                }
                let mut values = Vec::with_capacity(rows.len() * cols.len());
                for &j in &cols {
                    values.extend_from_slice(&e.col(j)[rows.clone()]);
                }
                Some(Block { rows, cols, values })
            })
            .collect();
        Self {
            m,
            k,
            floor,
            blocks,
        }
    }

    /// `[m, k]`.
    pub fn shape(&self) -> (usize, usize) {
        (self.m, self.k)
    }

    /// The floor the blocks were cut with.
    pub fn floor(&self) -> f64 {
        self.floor
    }

    /// The fraction of `E`'s `m·k` entries that the blocks keep: the products' work
    /// against the dense ones'.
    pub fn kept(&self) -> f64 {
        let kept: usize = self.blocks.iter().map(|b| b.values.len()).sum();
        kept as f64 / (self.m * self.k).max(1) as f64
    }

    /// The matrix the blocks hold, `[m, k]`, with the dropped entries zero.
    pub fn to_tensor(&self) -> Tensor {
        let mut out = vec![0.0; self.m * self.k];
        for b in &self.blocks {
            for (i, &j) in b.cols.iter().enumerate() {
                let col = &b.values[i * b.rows.len()..(i + 1) * b.rows.len()];
                out[j * self.m + b.rows.start..j * self.m + b.rows.end].copy_from_slice(col);
            }
        }
        Tensor::from_vec(self.m, self.k, out)
    }

    /// The row ranges of the blocks: sorted, disjoint, each inside one block of
    /// [`BLOCK`] rows.
    pub(crate) fn row_ranges(&self) -> Vec<Range<usize>> {
        self.blocks.iter().map(|b| b.rows.clone()).collect()
    }

    /// The block whose rows hold `r` (a range inside one block's rows).
    fn block_of(&self, r: &Range<usize>) -> &Block {
        let i = self.blocks.partition_point(|b| b.rows.end <= r.start);
        let b = &self.blocks[i];
        assert!(
            b.rows.start <= r.start && r.end <= b.rows.end,
            "BlockRows: rows {r:?} are not inside one block"
        );
        b
    }

    /// `out += E[r, :]·F` for the rows `r` (inside one block; `out` is `[r.len(), n]`,
    /// column-major), on the calling thread, with `F: [k, n]`: the block's columns of
    /// `E` against their rows of `F`, packed for the tall kernel.
    pub(crate) fn add_rows_product(
        &self,
        out: MatMut<'_, f64>,
        r: Range<usize>,
        f: MatRef<'_, f64>,
    ) {
        let b = self.block_of(&r);
        let packed = PackedB::from_rows(f, &b.cols);
        let a = b.values().subrows(r.start - b.rows.start, r.len());
        add_product(out, Base::Output, a, &packed);
    }

    /// `Y + E·F` for `Y: [m, n]` and `F: [k, n]`, fresh (the small-problem path; the
    /// training step's pair computes the product inside its row-block pass instead).
    pub(crate) fn add_product_to(&self, y: &Tensor, f: MatRef<'_, f64>) -> Tensor {
        let mut out = y.clone();
        let n = out.cols();
        let mut view = out.as_mat_mut();
        for b in &self.blocks {
            let rows = view.as_mut().subrows_mut(b.rows.start, b.rows.len());
            debug_assert_eq!(rows.ncols(), n);
            self.add_rows_product(rows, b.rows.clone(), f);
        }
        out
    }

    /// `∂F = Eᵀ·∂Y` (`[k, n]`, column-major) for `∂Y: [m, n]`: one part per task of
    /// [`BACKWARD_ROWS`] rows (each block's `E_bᵀ·∂Y_b` on faer, added into the part's
    /// rows of the block's columns), the parts summed in task order.
    pub(crate) fn transpose_product(&self, dy: &Tensor) -> Vec<f64> {
        assert_eq!(
            dy.rows(),
            self.m,
            "BlockRows: ∂Y has {} rows, E has {}",
            dy.rows(),
            self.m
        );
        let (k, n) = (self.k, dy.cols());
        let dy = dy.as_mat();
        let tasks: Vec<&[Block]> = self
            .blocks
            .chunk_by(|a, b| a.rows.start / BACKWARD_ROWS == b.rows.start / BACKWARD_ROWS)
            .collect();
        let parts: Vec<Vec<f64>> = tasks
            .into_par_iter()
            .map(|blocks| {
                let mut part = vec![0.0; k * n];
                let mut tmp = Vec::new();
                for b in blocks {
                    let c = b.cols.len();
                    tmp.clear();
                    tmp.resize(c * n, 0.0);
                    gemm(
                        MatMut::from_column_major_slice_mut(&mut tmp, c, n),
                        Accum::Replace,
                        b.values().transpose(),
                        dy.subrows(b.rows.start, b.rows.len()),
                        1.0,
                        Par::Seq,
                    );
                    for j in 0..n {
                        let (dst, src) = (&mut part[j * k..(j + 1) * k], &tmp[j * c..(j + 1) * c]);
                        for (&col, &v) in b.cols.iter().zip(src) {
                            dst[col] += v;
                        }
                    }
                }
                part
            })
            .collect();
        let mut parts = parts.into_iter();
        let mut sum = parts.next().unwrap_or_else(|| vec![0.0; k * n]);
        for p in parts {
            sum.iter_mut().zip(&p).for_each(|(s, q)| *s += q);
        }
        sum
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gradcheck::random_tensor;

    /// A `[m, k]` matrix with runs of zero rows, zero columns per block and entries of
    /// every size, so that each floor drops a different set.
    fn sparse_like(m: usize, k: usize, seed: u64) -> Tensor {
        let r = random_tensor(m, k, seed);
        Tensor::from_fn(m, k, |i, j| {
            let x = r.get(i, j);
            match (i / BLOCK + j) % 5 {
                0 => 0.0,
                1 => x * 1e-5,
                2 if i % 7 == 0 => x * 1e-3,
                2 => 0.0,
                _ => x,
            }
        })
    }

    #[test]
    fn blocks_keep_what_the_floor_says_and_nothing_else() {
        let e = sparse_like(1000, 9, 1);
        for floor in [0.0, 1e-4, 0.5] {
            let b = BlockRows::new(&e, floor);
            let kept = b.to_tensor();
            for j in 0..9 {
                for i in 0..1000 {
                    let (x, y) = (e.get(i, j), kept.get(i, j));
                    // Kept entries are exact; a dropped one is at most the floor, and
                    // so is every entry of its block's column.
                    if y != x {
                        assert_eq!(y, 0.0);
                        assert!(x.abs() <= floor, "({i}, {j}): {x} dropped at {floor}");
                        let r0 = i / BLOCK * BLOCK;
                        let col = &e.col(j)[r0..(r0 + BLOCK).min(1000)];
                        assert!(col.iter().all(|v| v.abs() <= floor));
                    }
                }
            }
        }
        // Zero drops only zeros, and a larger floor keeps less.
        assert_eq!(BlockRows::new(&e, 0.0).to_tensor(), e);
        let kept: Vec<f64> = [0.0, 1e-4, 0.5]
            .map(|f| BlockRows::new(&e, f).kept())
            .into();
        assert!(kept[0] > kept[1] && kept[1] > kept[2], "{kept:?}");
    }

    #[test]
    fn products_equal_the_dense_ones_on_the_kept_matrix() {
        for (m, k, n, floor, seed) in [
            (1000, 9, 7, 1e-4, 2),
            (5000, 13, 11, 0.0, 3),
            (77, 3, 2, 0.3, 4),
        ] {
            let e = sparse_like(m, k, seed);
            let blocks = BlockRows::new(&e, floor);
            let dense = blocks.to_tensor();
            let (f, y, dy) = (
                random_tensor(k, n, seed + 10),
                random_tensor(m, n, seed + 20),
                random_tensor(m, n, seed + 30),
            );
            let got = blocks.add_product_to(&y, f.as_mat());
            let mut want = y.as_mat().to_owned();
            want += dense.as_mat() * f.as_mat();
            let df = blocks.transpose_product(&dy);
            let want_df = dense.as_mat().transpose() * dy.as_mat();
            for j in 0..n {
                for i in 0..m {
                    let (a, b) = (got.get(i, j), want[(i, j)]);
                    assert!(
                        (a - b).abs() <= 1e-12 * (1.0 + b.abs()),
                        "Y ({i}, {j}): {a} against {b}"
                    );
                }
                for i in 0..k {
                    let (a, b) = (df[j * k + i], want_df[(i, j)]);
                    assert!(
                        (a - b).abs() <= 1e-11 * (1.0 + b.abs()),
                        "∂F ({i}, {j}): {a} against {b}"
                    );
                }
            }
        }
    }
}
