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

    /// A `[rows, cols]` matrix whose column `j` is the `rows` values of `f(j)`, columns
    /// computed in parallel and written straight into the new storage (no zero fill
    /// first: for a fresh 65 MB gradient that is a whole pass over memory saved).
    ///
    /// # Panics
    /// If `f(j)` yields fewer than `rows` values (extra values are ignored).
    #[allow(
        unsafe_code,
        reason = "the length is set only after every slot has been written, which each column checks"
    )]
    pub fn from_par_columns<I>(rows: usize, cols: usize, f: impl Fn(usize) -> I + Sync) -> Self
    where
        I: Iterator<Item = f64>,
    {
        let len = rows * cols;
        let mut v: Vec<f64> = Vec::with_capacity(len);
        if rows > 0 {
            v.spare_capacity_mut()[..len]
                .par_chunks_mut(rows)
                .enumerate()
                .for_each(|(j, col)| {
                    let mut written = 0;
                    for (slot, x) in col.iter_mut().zip(f(j)) {
                        slot.write(x);
                        written += 1;
                    }
                    assert_eq!(
                        written, rows,
                        "Tensor::from_par_columns: column {j} has {written} of {rows} values"
                    );
                });
        }
        // SAFETY: each of the `cols` columns wrote all of its `rows` slots (checked above;
        // a panic there propagates before this line), so the first `len` are initialised.
        unsafe { v.set_len(len) };
        Self::from_vec(rows, cols, v)
    }

    /// A `[rows, cols]` matrix whose column `j` is written by `f(j, writer)` pushing its
    /// values in order ([`ColumnWriter`]), columns in parallel, straight into the new
    /// storage (no zero fill first).
    ///
    /// # Panics
    /// If some `f(j, ..)` pushes fewer or more than `rows` values.
    pub fn from_par_columns_push(
        rows: usize,
        cols: usize,
        f: impl Fn(usize, &mut ColumnWriter<'_>) + Sync,
    ) -> Self {
        Self::from_par_columns_push_with(rows, vec![(); cols], |j, (), w| f(j, w))
    }

    /// [`Tensor::from_par_columns_push`] with one item of `items` handed to each column's
    /// call, `f(j, items[j], writer)` (for example the column's slices of other outputs);
    /// the matrix has `items.len()` columns.
    ///
    /// # Panics
    /// If some `f(j, ..)` pushes fewer or more than `rows` values.
    pub fn from_par_columns_push_with<T: Send>(
        rows: usize,
        items: Vec<T>,
        f: impl Fn(usize, T, &mut ColumnWriter<'_>) + Sync,
    ) -> Self {
        let cols = items.len();
        Self::from_par_column_groups_push(rows, cols, 1, items, |j, item, w| {
            f(j, item, &mut w[0]);
        })
    }

    /// A `[rows, cols]` matrix written by groups of `group` consecutive columns in
    /// parallel: `f(k, items[k], writers)` pushes the values of columns
    /// `k·group..(k + 1)·group` (fewer in the last group) through `writers`, one
    /// [`ColumnWriter`] per column, straight into the new storage. `f` runs for every
    /// group even when `rows` is zero.
    ///
    /// # Panics
    /// If `items` does not hold one item per group, or some column is not pushed in
    /// full.
    #[allow(
        unsafe_code,
        reason = "the length is set only after every column has pushed all of its slots, which each group checks"
    )]
    pub fn from_par_column_groups_push<T: Send>(
        rows: usize,
        cols: usize,
        group: usize,
        items: Vec<T>,
        f: impl Fn(usize, T, &mut [ColumnWriter<'_>]) + Sync,
    ) -> Self {
        assert!(
            group > 0,
            "Tensor::from_par_column_groups_push: empty groups"
        );
        assert_eq!(
            items.len(),
            cols.div_ceil(group),
            "Tensor::from_par_column_groups_push: one item per group of {group} of {cols} columns"
        );
        let len = rows * cols;
        let mut v: Vec<f64> = Vec::with_capacity(len);
        if rows == 0 {
            // No storage, but `f` still runs for every group (with empty writers).
            items.into_par_iter().enumerate().for_each(|(k, item)| {
                let mut writers: Vec<ColumnWriter<'_>> = (k * group..cols.min((k + 1) * group))
                    .map(|_| ColumnWriter {
                        slots: &mut [],
                        len: 0,
                    })
                    .collect();
                f(k, item, &mut writers);
            });
        } else {
            v.spare_capacity_mut()[..len]
                .par_chunks_mut(rows * group)
                .zip(items)
                .enumerate()
                .for_each(|(k, (block, item))| {
                    let mut writers: Vec<ColumnWriter<'_>> = block
                        .chunks_mut(rows)
                        .map(|slots| ColumnWriter { slots, len: 0 })
                        .collect();
                    f(k, item, &mut writers);
                    for (i, w) in writers.iter().enumerate() {
                        assert_eq!(
                            w.len,
                            rows,
                            "Tensor::from_par_columns_push: column {} has {} of {rows} values",
                            k * group + i,
                            w.len
                        );
                    }
                });
        }
        // SAFETY: each of the `cols` columns pushed all of its `rows` slots (checked
        // above; a panic there propagates before this line), so the first `len` are
        // initialised.
        unsafe { v.set_len(len) };
        Self::from_vec(rows, cols, v)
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

    /// `k·self`, in place when the storage is not shared; nothing to do when `k = 1`
    /// (the adjoint an op that computed its gradient in forward usually gets).
    pub fn scaled(mut self, k: f64) -> Self {
        if k != 1.0 {
            let a = self.as_mut_slice();
            if a.len() < PAR_MIN {
                a.iter_mut().for_each(|x| *x *= k);
            } else {
                a.par_chunks_mut(CHUNK)
                    .for_each(|a| a.iter_mut().for_each(|x| *x *= k));
            }
        }
        self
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

/// Writes one fresh column of [`Tensor::from_par_columns_push`] front to back.
pub struct ColumnWriter<'a> {
    slots: &'a mut [std::mem::MaybeUninit<f64>],
    len: usize,
}

impl ColumnWriter<'_> {
    /// Appends `x`.
    ///
    /// # Panics
    /// If the column is already full.
    #[inline(always)]
    pub fn push(&mut self, x: f64) {
        self.slots[self.len].write(x);
        self.len += 1;
    }

    /// Appends the three values of a point.
    ///
    /// # Panics
    /// If fewer than three slots are left.
    #[inline(always)]
    pub fn push3(&mut self, p: [f64; 3]) {
        let s = &mut self.slots[self.len..self.len + 3];
        s[0].write(p[0]);
        s[1].write(p[1]);
        s[2].write(p[2]);
        self.len += 3;
    }

    /// Appends the twelve values of four points.
    ///
    /// # Panics
    /// If fewer than twelve slots are left.
    #[inline(always)]
    pub fn push12(&mut self, p: [f64; 12]) {
        let s = &mut self.slots[self.len..self.len + 12];
        for (s, p) in s.iter_mut().zip(p) {
            s.write(p);
        }
        self.len += 12;
    }

    /// Number of values pushed so far.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether nothing has been pushed yet.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn column_builders_match_from_fn() {
        // Large enough for several rayon tasks, with a ragged column count.
        let (rows, cols) = (70_001, 7);
        let value = |i: usize, j: usize| (i as f64).sin() + 10.0 * j as f64;
        let want = Tensor::from_fn(rows, cols, value);
        let got = Tensor::from_par_columns(rows, cols, |j| (0..rows).map(move |i| value(i, j)));
        assert_eq!(got, want);
        let got = Tensor::from_par_columns_push(rows, cols, |j, w| {
            // Points first, then single values, as a kernel would push them.
            for i in 0..rows / 3 {
                w.push3([value(3 * i, j), value(3 * i + 1, j), value(3 * i + 2, j)]);
            }
            (3 * (rows / 3)..rows).for_each(|i| w.push(value(i, j)));
        });
        assert_eq!(got, want);
        let mut sums = vec![0.0; cols];
        let items: Vec<&mut f64> = sums.iter_mut().collect();
        let got = Tensor::from_par_columns_push_with(rows, items, |j, sum, w| {
            assert!(w.is_empty());
            for i in 0..rows {
                w.push(value(i, j));
                *sum += value(i, j);
            }
            assert_eq!(w.len(), rows);
        });
        assert_eq!(got, want);
        for (j, s) in sums.iter().enumerate() {
            assert_eq!(*s, want.col(j).iter().sum::<f64>());
        }
        // Groups of three columns (the last one of one).
        let items: Vec<usize> = (0..3).collect();
        let got = Tensor::from_par_column_groups_push(rows, cols, 3, items, |k, item, ws| {
            assert_eq!(k, item);
            assert_eq!(ws.len(), if k == 2 { 1 } else { 3 });
            for (i, w) in ws.iter_mut().enumerate() {
                (0..rows).for_each(|r| w.push(value(r, 3 * k + i)));
            }
        });
        assert_eq!(got, want);
        // With no rows, every group still runs.
        let mut ran = vec![false; 3];
        let items: Vec<&mut bool> = ran.iter_mut().collect();
        let empty = Tensor::from_par_column_groups_push(0, 7, 3, items, |_, r, ws| {
            assert!(ws.iter().all(ColumnWriter::is_empty));
            *r = true;
        });
        assert_eq!(empty.shape(), (0, 7));
        assert_eq!(ran, [true; 3]);
        assert_eq!(
            Tensor::from_par_columns(0, 3, |_| std::iter::empty()).shape(),
            (0, 3)
        );
    }

    #[test]
    #[should_panic(expected = "column 1 has 2 of 3 values")]
    fn a_short_column_panics_instead_of_leaving_memory_unwritten() {
        let _ = Tensor::from_par_columns(3, 2, |j| (0..3 - j).map(|i| i as f64));
    }

    #[test]
    #[should_panic(expected = "column 1 has 2 of 3 values")]
    fn a_short_pushed_column_panics_instead_of_leaving_memory_unwritten() {
        let _ =
            Tensor::from_par_columns_push(3, 2, |j, w| (0..3 - j).for_each(|i| w.push(i as f64)));
    }

    #[test]
    #[should_panic]
    fn pushing_past_the_column_panics() {
        let _ = Tensor::from_par_columns_push(3, 1, |_, w| (0..4).for_each(|i| w.push(i as f64)));
    }
}
