//! The Gram pass of [`super::sparse_energy_and_l2_loss`] on interleaved groups of columns.
//!
//! For points `x: [3c, n]` and the Gram matrix `G = SᵀS` (`[c, c]`), the pass forms
//! `a = (G ⊗ I₃)·x_j` for every column, the gradient `α a + β x_j` and the sums
//! `Σ x_j·a` (the energy `Σ‖(S ⊗ I₃)·x_j‖²`) and `Σ‖x_j‖²`. It takes the columns four
//! at a time, interleaved ([`crate::lanes`]) into a buffer of 32-byte aligned points
//! ([`Lanes3`], each point's x, y and z in all four columns, 96 bytes): each stencil term
//! is then three aligned loads and three multiply-adds. Read in place, each term took
//! four unaligned loads, one per column, each with a wasted lane, and three of every
//! eight of them split a cache line. The group's gradient is written back column by
//! column as the rows are formed.

use super::Csr;
use crate::Tensor;
use crate::lanes::{LANES, Lanes3, ZERO3};
use crate::ops::with_scratch;
use crate::tensor::ColumnWriter;

thread_local! {
    /// Each thread's buffer for a group's interleaved points, reused from one group to
    /// the next.
    static GROUP_SCRATCH: std::cell::RefCell<Vec<Lanes3>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// `[Σ_j x_j·(G ⊗ I₃)·x_j, Σ‖x‖²]` and the gradient `α (G ⊗ I₃)·x + β x` (fresh,
/// `[3c, n]`) for `gram` (`[c, c]`) and `x` (`[3c, n]`), with `[α, β] = ab`, group by
/// group of four columns in parallel and the groups' sums added in group order (the
/// same for any thread count). `avx2` picks the kernel (true only where
/// [`crate::ops::avx2_fma_detected`] found the features); both give the same bits.
pub(super) fn energy_gram_pass(
    gram: &Csr,
    xv: &Tensor,
    ab: [f64; 2],
    avx2: bool,
) -> ([f64; 2], Tensor) {
    let (rows, n) = xv.shape();
    let c = gram.nrows;
    assert_eq!(
        rows,
        3 * c,
        "energy_gram_pass: [{c}, {c}] Gram matrix against {rows} rows"
    );
    let mut sums = vec![[0.0f64; 2]; n.div_ceil(LANES)];
    let items = sums.iter_mut().collect();
    let dx = Tensor::from_par_column_groups_push(rows, n, LANES, items, |k, sum, ws| {
        let cols: Vec<&[f64]> = (LANES * k..n.min(LANES * (k + 1)))
            .map(|j| xv.col(j))
            .collect();
        with_scratch(&GROUP_SCRATCH, c, ZERO3, |p| {
            crate::lanes::interleave_into(&cols, 0, p);
            let [xa, xx] = gram_rows(gram, p, ab, ws, avx2);
            *sum = [xa[..cols.len()].iter().sum(), xx[..cols.len()].iter().sum()];
        });
    });
    let total = |i: usize| sums.iter().map(|s| s[i]).sum();
    ([total(0), total(1)], dx)
}

/// Every row of `(G ⊗ I₃)` on the group's points `p`: the gradient `α a_u + β x_u`
/// pushed into the group's columns `ws`, and the sums `[x_u·a_u, ‖x_u‖²]` per lane.
fn gram_rows(
    gram: &Csr,
    p: &[Lanes3],
    ab: [f64; 2],
    ws: &mut [ColumnWriter<'_>],
    avx2: bool,
) -> [[f64; 4]; 2] {
    assert!(
        p.len() == gram.nrows && gram.ncols == gram.nrows && ws.len() <= LANES,
        "gram_rows: {} points against a [{}, {}] matrix, {} columns",
        p.len(),
        gram.nrows,
        gram.ncols,
        ws.len()
    );
    #[cfg(target_arch = "x86_64")]
    if avx2 {
        #[allow(
            unsafe_code,
            reason = "`avx2` is true only where the CPU's AVX2 and FMA support was detected"
        )]
        // SAFETY: the features were detected; every stored column of `gram` is `< c`,
        // the number of points (checked above).
        return unsafe { gram_rows_avx2(gram, p, ab, ws) };
    }
    let _ = avx2;
    gram_rows_portable(gram, p, ab, ws)
}

/// [`gram_rows`] in plain Rust: per lane, each sum by `mul_add` in the AVX2 build's
/// order, so the two builds give the same bits.
fn gram_rows_portable(
    gram: &Csr,
    p: &[Lanes3],
    [alpha, beta]: [f64; 2],
    ws: &mut [ColumnWriter<'_>],
) -> [[f64; 4]; 2] {
    let mut sums = [[0.0; LANES]; 2];
    for (u, x) in p.iter().enumerate() {
        let mut a = [[0.0; LANES]; 3];
        for k in gram.row_ptr[u]..gram.row_ptr[u + 1] {
            let (q, w) = (&p[gram.col_idx[k]], gram.val[k]);
            for d in 0..3 {
                for l in 0..LANES {
                    a[d][l] = w.mul_add(q[d][l], a[d][l]);
                }
            }
        }
        let mut g = [[0.0; LANES]; 3];
        for d in 0..3 {
            for l in 0..LANES {
                let x = x[d][l];
                sums[0][l] = x.mul_add(a[d][l], sums[0][l]);
                sums[1][l] = x.mul_add(x, sums[1][l]);
                g[d][l] = alpha.mul_add(a[d][l], beta * x);
            }
        }
        for (l, w) in ws.iter_mut().enumerate() {
            w.push3([g[0][l], g[1][l], g[2][l]]);
        }
    }
    sums
}

/// [`gram_rows`] with AVX2 and FMA: a row's sums in three registers (x, y, z of the
/// four lanes), each term a broadcast weight, three aligned loads and three
/// multiply-adds.
///
/// # Safety
/// The CPU must have AVX2 and FMA; every stored column of `gram` must be `< p.len()`,
/// and `gram` must have `p.len()` rows.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(unsafe_code, reason = "aligned loads of in-bounds points")]
unsafe fn gram_rows_avx2(
    gram: &Csr,
    p: &[Lanes3],
    [alpha, beta]: [f64; 2],
    ws: &mut [ColumnWriter<'_>],
) -> [[f64; 4]; 2] {
    use std::arch::x86_64::{
        _mm256_fmadd_pd, _mm256_load_pd, _mm256_mul_pd, _mm256_set1_pd, _mm256_setzero_pd,
        _mm256_storeu_pd,
    };
    let (va, vb) = (_mm256_set1_pd(alpha), _mm256_set1_pd(beta));
    let (mut s0, mut s1) = (_mm256_setzero_pd(), _mm256_setzero_pd());
    let base = p.as_ptr().cast::<f64>();
    for u in 0..p.len() {
        let terms = gram.row_ptr[u]..gram.row_ptr[u + 1];
        let (cols, vals) = (&gram.col_idx[terms.clone()], &gram.val[terms]);
        let mut a = [_mm256_setzero_pd(); 3];
        for (&c, &w) in cols.iter().zip(vals) {
            let w = _mm256_set1_pd(w);
            // SAFETY: `c < p.len()` (the caller's contract), and a `Lanes3` is twelve
            // values, 32-byte aligned.
            unsafe {
                let q = base.add(12 * c);
                a[0] = _mm256_fmadd_pd(w, _mm256_load_pd(q), a[0]);
                a[1] = _mm256_fmadd_pd(w, _mm256_load_pd(q.add(4)), a[1]);
                a[2] = _mm256_fmadd_pd(w, _mm256_load_pd(q.add(8)), a[2]);
            }
        }
        let mut g = [[0.0; LANES]; 3];
        for (d, (a, g)) in a.iter().zip(&mut g).enumerate() {
            // SAFETY: `u < p.len()`; `g` is four values, the width of the store.
            unsafe {
                let x = _mm256_load_pd(base.add(12 * u + 4 * d));
                s0 = _mm256_fmadd_pd(x, *a, s0);
                s1 = _mm256_fmadd_pd(x, x, s1);
                _mm256_storeu_pd(
                    g.as_mut_ptr(),
                    _mm256_fmadd_pd(va, *a, _mm256_mul_pd(vb, x)),
                );
            }
        }
        for (l, w) in ws.iter_mut().enumerate() {
            w.push3([g[0][l], g[1][l], g[2][l]]);
        }
    }
    let mut sums = [[0.0; LANES]; 2];
    // SAFETY: each is four values, the width of the store.
    unsafe {
        _mm256_storeu_pd(sums[0].as_mut_ptr(), s0);
        _mm256_storeu_pd(sums[1].as_mut_ptr(), s1);
    }
    sums
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gradcheck::random_tensor;

    /// The pass against the Gram matrix applied entry by entry, with whole and partial
    /// groups of columns, in both builds; and the two builds give the same bits.
    #[test]
    fn the_pass_is_the_gram_product_and_its_sums_in_both_builds() {
        for (c, n, seed) in [(5, 1, 1), (40, 7, 2), (23, 8, 3), (61, 13, 4)] {
            let s = super::super::tests::random_sparse(c + 3, c, seed);
            let gram = s.inner.gram();
            let x = random_tensor(3 * c, n, seed + 10);
            let ab = [0.7, -1.3];
            let builds: Vec<bool> = if crate::ops::avx2_fma_detected() {
                vec![false, true]
            } else {
                vec![false]
            };
            let runs: Vec<([f64; 2], Tensor)> = builds
                .iter()
                .map(|&avx2| energy_gram_pass(gram, &x, ab, avx2))
                .collect();
            let (sums, dx) = &runs[0];
            let mut want = [0.0; 2];
            for j in 0..n {
                for u in 0..c {
                    for d in 0..3 {
                        let mut a = 0.0;
                        for k in gram.row_ptr[u]..gram.row_ptr[u + 1] {
                            a += gram.val[k] * x.get(3 * gram.col_idx[k] + d, j);
                        }
                        let q = x.get(3 * u + d, j);
                        want[0] += q * a;
                        want[1] += q * q;
                        let g = ab[0] * a + ab[1] * q;
                        let got = dx.get(3 * u + d, j);
                        assert!(
                            (got - g).abs() <= 1e-12 * (1.0 + g.abs()),
                            "c {c}, n {n}: ({u}, {d}, {j}) {got} against {g}"
                        );
                    }
                }
            }
            for i in 0..2 {
                assert!(
                    (sums[i] - want[i]).abs() <= 1e-11 * (1.0 + want[i].abs()),
                    "c {c}, n {n}: sum {i} {} against {}",
                    sums[i],
                    want[i]
                );
            }
            for (s2, dx2) in &runs[1..] {
                assert_eq!(s2.map(f64::to_bits), sums.map(f64::to_bits), "c {c}, n {n}");
                let same = dx2.as_slice().iter().zip(dx.as_slice());
                assert!(same.into_iter().all(|(a, b)| a.to_bits() == b.to_bits()));
            }
        }
    }
}
