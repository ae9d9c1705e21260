//! The value type: a dense `f64` matrix, column-major, `[rows, cols]`.
//!
//! Element `(i, j)` lives at `data[i + rows * j]`, so one column is one contiguous slice
//! (in this project a column is usually one scan). Storage is shared and copy-on-write:
//! cloning a [`Tensor`] or reshaping it costs no copy, and the first write to a shared
//! buffer copies it. Large arrays are filled, copied and added on all threads. Views for
//! faer's kernels come from [`Tensor::as_mat`] and [`Tensor::as_mat_mut`] without copying.

use std::sync::Arc;

use faer::{Mat, MatMut, MatRef};
use rayon::prelude::*;

use crate::ops::{CHUNK, PAR_MIN};

/// A vector of `len` copies of `value`, written in parallel for large `len` (each
/// thread's first touch of its pages, and no separate zeroing pass by the allocator).
fn filled(len: usize, value: f64) -> Vec<f64> {
    if len < PAR_MIN {
        return vec![value; len];
    }
    let mut v = Vec::with_capacity(len);
    v.par_extend(rayon::iter::repeat_n(value, len).with_min_len(CHUNK));
    v
}

/// A copy of `src`, written in parallel for large slices.
pub(crate) fn par_copy(src: &[f64]) -> Vec<f64> {
    if src.len() < PAR_MIN {
        return src.to_vec();
    }
    let mut v = Vec::with_capacity(src.len());
    v.par_extend(src.par_iter().with_min_len(CHUNK).copied());
    v
}

/// `n` copies of the column `col` side by side (`[col.len(), n]` column-major), each
/// column written in parallel when large.
pub(crate) fn par_repeat_col(col: &[f64], n: usize) -> Vec<f64> {
    let mut v = Vec::with_capacity(col.len() * n);
    for _ in 0..n {
        if col.len() < PAR_MIN {
            v.extend_from_slice(col);
        } else {
            v.par_extend(col.par_iter().with_min_len(CHUNK).copied());
        }
    }
    v
}

/// A dense column-major `f64` matrix of shape `[rows, cols]` with shared, copy-on-write
/// storage of `rows * cols` elements.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    rows: usize,
    cols: usize,
    data: Arc<Vec<f64>>,
}

impl Tensor {
    /// A `[rows, cols]` matrix of zeros.
    pub fn zeros(rows: usize, cols: usize) -> Self {
        Self::from_vec(rows, cols, filled(rows * cols, 0.0))
    }

    /// A `[rows, cols]` matrix with every element equal to `value`.
    pub fn full(rows: usize, cols: usize, value: f64) -> Self {
        Self::from_vec(rows, cols, filled(rows * cols, value))
    }

    /// A `[1, 1]` matrix holding `value`.
    pub fn scalar(value: f64) -> Self {
        Self::from_vec(1, 1, vec![value])
    }

    /// Wraps `data` (column-major, `rows * cols` elements) without copying.
    ///
    /// # Panics
    /// If `data.len() != rows * cols`.
    pub fn from_vec(rows: usize, cols: usize, data: Vec<f64>) -> Self {
        assert_eq!(
            data.len(),
            rows * cols,
            "Tensor::from_vec: {} elements cannot form [{rows}, {cols}]",
            data.len()
        );
        Self {
            rows,
            cols,
            data: Arc::new(data),
        }
    }

    /// A `[rows, cols]` matrix with element `(i, j)` equal to `f(i, j)`.
    pub fn from_fn(rows: usize, cols: usize, mut f: impl FnMut(usize, usize) -> f64) -> Self {
        let mut data = Vec::with_capacity(rows * cols);
        for j in 0..cols {
            for i in 0..rows {
                data.push(f(i, j));
            }
        }
        Self::from_vec(rows, cols, data)
    }

    /// Copies any faer matrix view (of any strides) into a new tensor.
    pub fn from_mat(m: MatRef<'_, f64>) -> Self {
        Self::from_fn(m.nrows(), m.ncols(), |i, j| m[(i, j)])
    }

    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Number of columns.
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// `(rows, cols)`.
    pub fn shape(&self) -> (usize, usize) {
        (self.rows, self.cols)
    }

    /// Number of elements, `rows * cols`.
    pub fn len(&self) -> usize {
        self.data.len()
    }

    /// Whether the tensor has no elements.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// All elements, column-major.
    pub fn as_slice(&self) -> &[f64] {
        &self.data
    }

    /// All elements, column-major, for writing; copies first if the storage is shared.
    pub fn as_mut_slice(&mut self) -> &mut [f64] {
        if Arc::get_mut(&mut self.data).is_none() {
            self.data = Arc::new(par_copy(&self.data));
        }
        Arc::get_mut(&mut self.data)
            .expect("the storage was just made unique")
            .as_mut_slice()
    }

    /// Column `j` as a contiguous slice of `rows` elements.
    pub fn col(&self, j: usize) -> &[f64] {
        &self.data[j * self.rows..(j + 1) * self.rows]
    }

    /// Element `(i, j)`.
    pub fn get(&self, i: usize, j: usize) -> f64 {
        assert!(
            i < self.rows && j < self.cols,
            "Tensor::get: ({i}, {j}) outside {:?}",
            self.shape()
        );
        self.data[i + self.rows * j]
    }

    /// The single element of a `[1, 1]` tensor.
    ///
    /// # Panics
    /// If the tensor is not `[1, 1]`.
    pub fn item(&self) -> f64 {
        assert_eq!(self.shape(), (1, 1), "Tensor::item on a non-scalar");
        self.data[0]
    }

    /// The elements, column-major; copies only if the storage is shared.
    pub fn into_vec(self) -> Vec<f64> {
        Arc::try_unwrap(self.data).unwrap_or_else(|shared| (*shared).clone())
    }

    /// A faer view of shape `[rows, cols]` (no copy).
    pub fn as_mat(&self) -> MatRef<'_, f64> {
        MatRef::from_column_major_slice(self.as_slice(), self.rows, self.cols)
    }

    /// A mutable faer view (copies first if the storage is shared).
    pub fn as_mat_mut(&mut self) -> MatMut<'_, f64> {
        let (rows, cols) = self.shape();
        MatMut::from_column_major_slice_mut(self.as_mut_slice(), rows, cols)
    }

    /// An owned faer matrix with the same contents.
    pub fn to_mat(&self) -> Mat<f64> {
        Mat::from_fn(self.rows, self.cols, |i, j| self.data[i + self.rows * j])
    }

    /// The same storage seen as `[rows, cols]` (no copy).
    ///
    /// # Panics
    /// If `rows * cols` differs from the number of elements.
    pub fn reshaped(&self, rows: usize, cols: usize) -> Self {
        assert_eq!(
            rows * cols,
            self.len(),
            "Tensor::reshaped: {:?} cannot become [{rows}, {cols}]",
            self.shape()
        );
        Self {
            rows,
            cols,
            data: Arc::clone(&self.data),
        }
    }

    /// Adds `other` element-wise into `self` (same shape).
    pub fn add_assign(&mut self, other: &Tensor) {
        assert_eq!(
            self.shape(),
            other.shape(),
            "Tensor::add_assign: shape mismatch"
        );
        let (a, b) = (self.as_mut_slice(), other.as_slice());
        if a.len() < PAR_MIN {
            a.iter_mut().zip(b).for_each(|(a, b)| *a += b);
        } else {
            a.par_chunks_mut(CHUNK)
                .zip(b.par_chunks(CHUNK))
                .for_each(|(a, b)| a.iter_mut().zip(b).for_each(|(a, b)| *a += b));
        }
    }

    /// Largest absolute element (0 for an empty tensor).
    pub fn max_abs(&self) -> f64 {
        self.data.iter().fold(0.0, |m, x| m.max(x.abs()))
    }
}

impl From<Mat<f64>> for Tensor {
    fn from(m: Mat<f64>) -> Self {
        Self::from_mat(m.as_ref())
    }
}
