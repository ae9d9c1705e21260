//! The product kernel for the training step's tall, thin shapes: `C (+)= A·B` with
//! `A: [r, k]` and `C: [r, n]` column-major blocks of rows of tall matrices and `B: [k, n]`
//! small (`k`, `n` ≈ 50–100: `Φα`, `Ψβ` and `∂S·αᵀ`).
//!
//! faer's GEMM packs each block of `A` into its own layout before multiplying, in
//! blocks sized for square products; with an inner dimension of only 53 that copy is a
//! large part of its work. Here a micro-tile of 8 rows × 6 columns of `C` keeps twelve
//! 4-lane accumulators in registers (AVX2; the AVX-512 build takes 16 rows × 6 in twelve
//! 8-lane registers, [`Kernel`]) and broadcasts `B`'s values from a copy packed tile
//! by tile ([`PackedB`], made once per product). `A` is copied a chunk of 32 panels (256
//! rows) at a time into a small buffer, each panel's column one cache line (the chunk's
//! micro-tiles prefetch the next chunk's rows, a few lines each), and each tile of `C`
//! is then swept down the chunk:
//! the micro-tile's loads of `A` come from one place in L2 instead of from `k` pages
//! `lda` apart (more pages than the L1 TLB holds), and a tile's six columns of `C` are
//! written in order. The rows of `C` a tile adds into next are prefetched too, which
//! matters where `C` is in memory (the backward's `∂Φ`).
//!
//! On one Zen 3 core, over all 80,157 rows by blocks, with `A` read in place (before the
//! chunked copy): `D + Φα` (`k` = 53, `n` = 101, blocks of 2,048 rows in a scratch copy)
//! at 33–35 GFLOP/s against faer's 30–31, and `∂Φ += ∂S·αᵀ` (`k` = 101, `n` = 53, blocks
//! of 1,024 rows, `∂Φ` in memory) at 37–38 GFLOP/s against faer's 19. The chunked copy
//! then took the training step's `S = V̄0 + Φα`, `X = S + Ψβ` from 54.4–54.6 to 47.2–48.7
//! ms at one thread.
//!
//! Every element is `c + Σ_p a_ip·b_pj`: the sum over `p` in order by fused multiply-adds
//! from zero, then added to `c` (or stored, replacing it). The portable build does the
//! same operations in the same order, so the three builds give the same bits. On Zen 5
//! (2 threads) the AVX-512 build took the training step from 58.2–58.3 to 50.5–51.7 ms.

use faer::{Accum, MatMut, MatRef};

use super::with_scratch;

/// Rows of a micro-tile (two 4-lane registers).
const MR: usize = 8;
/// Columns of a micro-tile.
const NR: usize = 6;
/// Panels of `A` packed at a time (256 rows).
const CHUNK: usize = 32;

/// Eight values on one cache line: one column of a panel of `A` (eight rows), and the
/// unit of the row-block tasks' line-aligned scratch (`ops::dense`).
#[derive(Clone, Copy)]
#[repr(C, align(64))]
pub(crate) struct Line(pub(crate) [f64; MR]);

/// `B: [k, n]` packed for [`add_product`]: tile `t` (columns `6t..6t + 6`) is `k` rows
/// of six values, `[t][p][6]`, the columns past `n` zero.
pub(crate) struct PackedB {
    k: usize,
    n: usize,
    tiles: Vec<f64>,
}

impl PackedB {
    /// Packs `b` (any strides).
    pub(crate) fn new(b: MatRef<'_, f64>) -> Self {
        let (k, n) = (b.nrows(), b.ncols());
        let mut tiles = vec![0.0; n.div_ceil(NR) * k * NR];
        for j in 0..n {
            let (t, jj) = (j / NR, j % NR);
            for p in 0..k {
                tiles[(t * k + p) * NR + jj] = b[(p, j)];
            }
        }
        Self { k, n, tiles }
    }

    /// Packs the rows `rows` of `b` (any strides), in that order: `B[rows, :]`.
    ///
    /// # Panics
    /// If a row is outside `b`.
    pub(crate) fn from_rows(b: MatRef<'_, f64>, rows: &[usize]) -> Self {
        let (k, n) = (rows.len(), b.ncols());
        let mut tiles = vec![0.0; n.div_ceil(NR) * k * NR];
        for j in 0..n {
            let (t, jj) = (j / NR, j % NR);
            for (p, &row) in rows.iter().enumerate() {
                tiles[(t * k + p) * NR + jj] = b[(row, j)];
            }
        }
        Self { k, n, tiles }
    }

    /// `B[p, j]`.
    fn get(&self, p: usize, j: usize) -> f64 {
        self.tiles[((j / NR) * self.k + p) * NR + j % NR]
    }
}

/// What [`add_product`] adds the product to.
#[derive(Clone, Copy, Debug)]
pub(crate) enum Base<'a> {
    /// Nothing: `C = A·B`.
    Zero,
    /// `C` itself: `C += A·B`.
    Output,
    /// A column added to every column, one value per row of `C`: `C = d·1ᵀ + A·B`, with
    /// `C`'s values not read (so `C` may hold anything before).
    Column(&'a [f64]),
}

impl From<Accum> for Base<'_> {
    fn from(accum: Accum) -> Self {
        match accum {
            Accum::Replace => Base::Zero,
            Accum::Add => Base::Output,
        }
    }
}

impl Base<'_> {
    /// The base of rows `r0..` (a column base's values from `r0` on).
    fn past_rows(self, r0: usize) -> Self {
        match self {
            Base::Column(d) => Base::Column(&d[r0..]),
            other => other,
        }
    }
}

/// `C = base + A·B` on the calling thread ([`Base`]).
///
/// # Panics
/// If the shapes do not match (a column base must have `C`'s rows), or `A` or `C` is not
/// column-major (row stride 1).
pub(crate) fn add_product(c: MatMut<'_, f64>, base: Base<'_>, a: MatRef<'_, f64>, b: &PackedB) {
    add_product_on(Kernel::detected(), c, base, a, b);
}

/// [`add_product`] on the build `kernel`, which the CPU must run (a narrower one than
/// [`Kernel::detected`] is always fine).
fn add_product_on(
    kernel: Kernel,
    c: MatMut<'_, f64>,
    base: Base<'_>,
    a: MatRef<'_, f64>,
    b: &PackedB,
) {
    let (r, k, n) = (a.nrows(), b.k, b.n);
    assert_eq!(
        (a.ncols(), c.nrows(), c.ncols()),
        (k, r, n),
        "tall product: [{r}, {}]·[{k}, {n}] into [{}, {}]",
        a.ncols(),
        c.nrows(),
        c.ncols()
    );
    if let Base::Column(d) = base {
        assert_eq!(
            d.len(),
            r,
            "tall product: a base column of {} for {r} rows",
            d.len()
        );
    }
    if r == 0 || n == 0 {
        return;
    }
    assert!(
        a.row_stride() == 1 && c.row_stride() == 1,
        "tall product: A and C must be column-major"
    );
    let (lda, ldc) = (stride(a.col_stride(), k), stride(c.col_stride(), n));
    let (ap, cp) = (a.as_ptr(), c.as_ptr_mut());
    #[cfg(not(target_arch = "x86_64"))]
    let _ = kernel;
    #[cfg(target_arch = "x86_64")]
    if kernel != Kernel::Portable && k > 0 {
        let len = CHUNK.min(r / MR) * k;
        #[allow(unsafe_code, reason = "pointers and strides checked above")]
        let done = with_scratch(&CHUNK_SCRATCH, len, Line([0.0; MR]), |pa| {
            let (c, a, shape) = ((cp, ldc), (ap, lda), (r, k, n));
            // SAFETY: the kernel's features were detected (`Kernel::detected`, or the
            // caller's test); `A` is `[r, k]` and `C` `[r, n]` with row stride 1 and
            // column strides `lda`, `ldc`, so every row `< r` of every column is in
            // bounds; `b` holds `n.div_ceil(6)` tiles of `k` rows of six; a column base
            // has `r` values; `pa` has `min(32, r / 8)·k` lines.
            unsafe {
                match kernel {
                    Kernel::Avx512 => panels_avx512(c, a, &b.tiles, shape, base, pa),
                    _ => panels_avx2(c, a, &b.tiles, shape, base, pa),
                }
            }
        });
        rows_portable(
            c.subrows_mut(done, r - done),
            a.subrows(done, r - done),
            b,
            base.past_rows(done),
        );
        return;
    }
    rows_portable(c, a, b, base);
}

/// Which build of the micro-kernel [`add_product`] runs: all three give the same bits.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(
    not(target_arch = "x86_64"),
    allow(dead_code, reason = "only x86_64 has the SIMD builds")
)]
pub(crate) enum Kernel {
    /// Plain scalar loops ([`rows_portable`]).
    Portable,
    /// 8 rows × 6 columns in twelve 4-lane registers (AVX2 and FMA).
    Avx2,
    /// 16 rows × 6 columns in twelve 8-lane registers (AVX-512F): each `A` line one
    /// register, two panels per micro-tile, twice the flops per instruction of AVX2.
    Avx512,
}

impl Kernel {
    /// The widest build this CPU runs (detected once, then cached).
    pub(crate) fn detected() -> Self {
        static DETECTED: std::sync::OnceLock<Kernel> = std::sync::OnceLock::new();
        *DETECTED.get_or_init(|| {
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx512f") {
                return Kernel::Avx512;
            }
            if super::avx2_fma_detected() {
                Kernel::Avx2
            } else {
                Kernel::Portable
            }
        })
    }

    /// This build and the narrower ones: what a test can run here.
    #[cfg(test)]
    fn available() -> Vec<Self> {
        let all = [Kernel::Portable, Kernel::Avx2, Kernel::Avx512];
        let n = match Self::detected() {
            Kernel::Portable => 1,
            Kernel::Avx2 => 2,
            Kernel::Avx512 => 3,
        };
        all[..n].to_vec()
    }
}

thread_local! {
    /// Each thread's buffer for a chunk of `A`, reused from one product to the next.
    static CHUNK_SCRATCH: std::cell::RefCell<Vec<Line>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// A column stride as `usize` (a single column may report any stride).
fn stride(s: isize, cols: usize) -> usize {
    if cols <= 1 {
        0
    } else {
        usize::try_from(s).expect("tall product: a negative column stride")
    }
}

/// The rows of `C` one by one, each element's sum over `p` in order by `mul_add` from
/// zero, then added to its base: the same operations as the AVX2 lanes.
fn rows_portable(mut c: MatMut<'_, f64>, a: MatRef<'_, f64>, b: &PackedB, base: Base<'_>) {
    for j in 0..b.n {
        for i in 0..a.nrows() {
            let mut s = 0.0f64;
            for p in 0..b.k {
                s = a[(i, p)].mul_add(b.get(p, j), s);
            }
            let o = &mut c[(i, j)];
            *o = match base {
                Base::Zero => s,
                Base::Output => *o + s,
                Base::Column(d) => d[i] + s,
            };
        }
    }
}

/// The whole 8-row panels of `C`, returning the rows done (`r` rounded down to 8).
///
/// # Safety
/// AVX2 and FMA; `a` valid for rows `0..r` of `k` columns `lda` apart, `c` for rows
/// `0..r` of `n` columns `ldc` apart; `tiles` `n.div_ceil(6)·k·6` values; a column base
/// `r` values; `pa` at least `min(32, r / 8)·k` lines.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(
    unsafe_code,
    reason = "raw loads and stores within the caller's bounds"
)]
unsafe fn panels_avx2(
    (c, ldc): (*mut f64, usize),
    (a, lda): (*const f64, usize),
    tiles: &[f64],
    (r, k, n): (usize, usize, usize),
    base: Base<'_>,
    pa: &mut [Line],
) -> usize {
    use std::arch::x86_64::{
        _MM_HINT_T0, _mm_prefetch, _mm256_add_pd, _mm256_broadcast_sd, _mm256_fmadd_pd,
        _mm256_load_pd, _mm256_loadu_pd, _mm256_setzero_pd, _mm256_store_pd, _mm256_storeu_pd,
    };
    let panels = r / MR;
    let nt = n.div_ceil(NR);
    debug_assert!(tiles.len() >= nt * k * NR);
    // `pa` takes a chunk of panels' rows of `A`, panel by panel, one cache line per
    // column: the tiles then read `A` from one place (in L2) instead of from `k` pages
    // `lda` apart, and each tile's columns of `C` are swept down the chunk.
    debug_assert!(pa.len() >= CHUNK.min(panels) * k);
    for c0 in (0..panels).step_by(CHUNK) {
        let np = CHUNK.min(panels - c0);
        for p in 0..k {
            for q in 0..np {
                let i = (c0 + q) * MR;
                // SAFETY: row `i + 7 < r` of column `p < k` (the caller's bound).
                unsafe {
                    let ap = a.add(p * lda + i);
                    let dst = pa[q * k + p].0.as_mut_ptr();
                    _mm256_store_pd(dst, _mm256_loadu_pd(ap));
                    _mm256_store_pd(dst.add(4), _mm256_loadu_pd(ap.add(4)));
                }
            }
        }
        // The next chunk's rows of `A`, a few lines per micro-tile, so that its copy
        // finds them in cache. Prefetched all at once during the copy, they left the copy
        // waiting on memory for 11% of the kernel's time on Zen 3; spread out, 6%.
        let next = NextChunk::new(c0 + np, CHUNK.min(panels - c0 - np), k, nt * np);
        let mut fetch = (0, 0);
        for t in 0..nt {
            for q in 0..np {
                let i = (c0 + q) * MR;
                next.prefetch(&mut fetch, (a, lda), k);
                // The next panel's rows of this tile of `C`, so that they are in cache when
                // that tile adds into them (a hint: it may point past the end).
                for jj in 0..NR.min(n - t * NR) {
                    let next = c.wrapping_add((t * NR + jj) * ldc + i + MR);
                    _mm_prefetch::<_MM_HINT_T0>(next.cast_const().cast());
                    _mm_prefetch::<_MM_HINT_T0>(next.wrapping_add(MR - 1).cast_const().cast());
                }
                let mut acc = [[_mm256_setzero_pd(); NR]; 2];
                let bt = &tiles[t * k * NR..(t + 1) * k * NR];
                for (p, line) in pa[q * k..(q + 1) * k].iter().enumerate() {
                    // SAFETY: a line is 64-byte aligned and holds eight values.
                    let (a0, a1) = unsafe {
                        let ap = line.0.as_ptr();
                        (_mm256_load_pd(ap), _mm256_load_pd(ap.add(4)))
                    };
                    let bp = &bt[p * NR..(p + 1) * NR];
                    for jj in 0..NR {
                        let b = _mm256_broadcast_sd(&bp[jj]);
                        acc[0][jj] = _mm256_fmadd_pd(a0, b, acc[0][jj]);
                        acc[1][jj] = _mm256_fmadd_pd(a1, b, acc[1][jj]);
                    }
                }
                let [lo, hi] = acc;
                for (jj, (s0, s1)) in lo.into_iter().zip(hi).enumerate().take(n - t * NR) {
                    // SAFETY: rows `i..i + 8 ≤ r` of column `6t + jj < n`, and of a column
                    // base.
                    unsafe {
                        let cp = c.add((t * NR + jj) * ldc + i);
                        let (c0, c1) = match base {
                            Base::Zero => (s0, s1),
                            Base::Output => (
                                _mm256_add_pd(_mm256_loadu_pd(cp), s0),
                                _mm256_add_pd(_mm256_loadu_pd(cp.add(4)), s1),
                            ),
                            Base::Column(d) => (
                                _mm256_add_pd(_mm256_loadu_pd(d.as_ptr().add(i)), s0),
                                _mm256_add_pd(_mm256_loadu_pd(d.as_ptr().add(i + 4)), s1),
                            ),
                        };
                        _mm256_storeu_pd(cp, c0);
                        _mm256_storeu_pd(cp.add(4), c1);
                    }
                }
            }
        }
    }
    panels * MR
}

/// [`panels_avx2`] with 8-lane registers: each micro-tile is two panels (16 rows) × 6
/// columns of `C` in twelve registers, one `A` line per register (a chunk's odd last
/// panel alone, in six). The same chunked copy and prefetches, the same sums in the same
/// order.
///
/// # Safety
/// As [`panels_avx2`], on a CPU with AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(
    unsafe_code,
    reason = "raw loads and stores within the caller's bounds"
)]
unsafe fn panels_avx512(
    (c, ldc): (*mut f64, usize),
    (a, lda): (*const f64, usize),
    tiles: &[f64],
    (r, k, n): (usize, usize, usize),
    base: Base<'_>,
    pa: &mut [Line],
) -> usize {
    use std::arch::x86_64::{_mm512_loadu_pd, _mm512_store_pd};
    let panels = r / MR;
    let nt = n.div_ceil(NR);
    debug_assert!(tiles.len() >= nt * k * NR);
    debug_assert!(pa.len() >= CHUNK.min(panels) * k);
    for c0 in (0..panels).step_by(CHUNK) {
        let np = CHUNK.min(panels - c0);
        for p in 0..k {
            for q in 0..np {
                // SAFETY: rows `i..i + 8 ≤ r` of column `p < k` (the caller's bound).
                unsafe {
                    let ap = a.add(p * lda + (c0 + q) * MR);
                    _mm512_store_pd(pa[q * k + p].0.as_mut_ptr(), _mm512_loadu_pd(ap));
                }
            }
        }
        let pairs = np.div_ceil(2);
        let next = NextChunk::new(c0 + np, CHUNK.min(panels - c0 - np), k, nt * pairs);
        let mut fetch = (0, 0);
        for t in 0..nt {
            let cols = NR.min(n - t * NR);
            let bt = &tiles[t * k * NR..(t + 1) * k * NR];
            for q in (0..np).step_by(2) {
                let i = (c0 + q) * MR;
                next.prefetch(&mut fetch, (a, lda), k);
                let tile = (c.wrapping_add(t * NR * ldc), ldc, i, cols);
                // SAFETY: panels `q` (and `q + 1` for a pair) are in the chunk: rows
                // `i..i + 8·R ≤ r` of the caller's `C` and base.
                unsafe {
                    if q + 1 < np {
                        micro_tile_avx512::<2>(tile, &pa[q * k..(q + 2) * k], k, bt, base);
                    } else {
                        micro_tile_avx512::<1>(tile, &pa[q * k..(q + 1) * k], k, bt, base);
                    }
                }
            }
        }
    }
    panels * MR
}

/// One micro-tile of [`panels_avx512`]: rows `i..i + 8·R` × columns `6t..6t + cols` of
/// `C` from `R` panels of the chunk (`lines`: `R·k`, panel by panel) and tile `bt` of `B`.
///
/// # Safety
/// AVX-512F; rows `i..i + 8·R` of columns `6t..6t + cols` of `C` (and of a column base)
/// in bounds, `c` already offset to column `6t`; `lines` holds `R·k` lines, `bt` `k·6`
/// values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
#[allow(
    unsafe_code,
    reason = "raw loads and stores within the caller's bounds"
)]
unsafe fn micro_tile_avx512<const R: usize>(
    (c, ldc, i, cols): (*mut f64, usize, usize, usize),
    lines: &[Line],
    k: usize,
    bt: &[f64],
    base: Base<'_>,
) {
    use std::arch::x86_64::{
        _MM_HINT_T0, _mm_prefetch, _mm512_add_pd, _mm512_fmadd_pd, _mm512_load_pd, _mm512_loadu_pd,
        _mm512_set1_pd, _mm512_setzero_pd, _mm512_storeu_pd,
    };
    debug_assert!(lines.len() == R * k && bt.len() >= k * NR);
    // The next micro-tile's rows of these columns of `C`, as in `panels_avx2`.
    for jj in 0..cols {
        let next = c.wrapping_add(jj * ldc + i + R * MR);
        for l in 0..R {
            _mm_prefetch::<_MM_HINT_T0>(next.wrapping_add(l * MR).cast_const().cast());
        }
    }
    let mut acc = [[_mm512_setzero_pd(); NR]; R];
    for p in 0..k {
        let bp = &bt[p * NR..(p + 1) * NR];
        let mut av = [_mm512_setzero_pd(); R];
        for (l, v) in av.iter_mut().enumerate() {
            // SAFETY: a line is 64-byte aligned and holds eight values.
            *v = unsafe { _mm512_load_pd(lines[l * k + p].0.as_ptr()) };
        }
        for jj in 0..NR {
            let b = _mm512_set1_pd(bp[jj]);
            for l in 0..R {
                acc[l][jj] = _mm512_fmadd_pd(av[l], b, acc[l][jj]);
            }
        }
    }
    for jj in 0..cols {
        for (l, row) in acc.iter().enumerate() {
            let s = row[jj];
            let at = i + l * MR;
            // SAFETY: rows `at..at + 8` of column `jj < cols` of `C` and of a column base.
            unsafe {
                let cp = c.add(jj * ldc + at);
                let v = match base {
                    Base::Zero => s,
                    Base::Output => _mm512_add_pd(_mm512_loadu_pd(cp), s),
                    Base::Column(d) => _mm512_add_pd(_mm512_loadu_pd(d.as_ptr().add(at)), s),
                };
                _mm512_storeu_pd(cp, v);
            }
        }
    }
}

/// The panels of the chunk after the current one, and how many of its lines (one per
/// panel and column of `A`) each of the current chunk's micro-tiles prefetches.
#[derive(Clone, Copy)]
struct NextChunk {
    /// Its first panel.
    first: usize,
    /// Its panels (0 past the last chunk).
    panels: usize,
    /// Lines per micro-tile: all `panels · k` of them spread over `tiles`.
    per_tile: usize,
}

impl NextChunk {
    /// Prefetches this micro-tile's share of the lines (`per_tile`), from `fetch` (the
    /// next line's column and panel), which it advances; past the last line, nothing.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    fn prefetch(&self, fetch: &mut (usize, usize), (a, lda): (*const f64, usize), k: usize) {
        use std::arch::x86_64::{_MM_HINT_T0, _mm_prefetch};
        for _ in 0..self.per_tile {
            let (p, qq) = *fetch;
            if p < k {
                let ap = a.wrapping_add(p * lda + (self.first + qq) * MR);
                // SAFETY: a prefetch is a hint; it reads nothing and may point anywhere.
                #[allow(unsafe_code, reason = "a prefetch hint")]
                unsafe {
                    _mm_prefetch::<_MM_HINT_T0>(ap.cast())
                };
                *fetch = if qq + 1 < self.panels {
                    (p, qq + 1)
                } else {
                    (p + 1, 0)
                };
            }
        }
    }

    fn new(first: usize, panels: usize, k: usize, tiles: usize) -> Self {
        let per_tile = if panels == 0 {
            0
        } else {
            (panels * k).div_ceil(tiles.max(1))
        };
        Self {
            first,
            panels,
            per_tile,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Tensor;
    use crate::gradcheck::random_tensor;

    /// `base + A·B` by the formula, each sum in order of `p` by `mul_add` from zero
    /// (`c0`: `C` before, read for [`Base::Output`]).
    fn formula(c0: &Tensor, a: &Tensor, b: &Tensor, base: Base<'_>) -> Vec<f64> {
        let (r, k, n) = (a.rows(), a.cols(), b.cols());
        let mut out = c0.as_slice().to_vec();
        for j in 0..n {
            for i in 0..r {
                let mut s = 0.0f64;
                for p in 0..k {
                    s = a.get(i, p).mul_add(b.get(p, j), s);
                }
                let o = &mut out[j * r + i];
                *o = match base {
                    Base::Zero => s,
                    Base::Output => *o + s,
                    Base::Column(d) => d[i] + s,
                };
            }
        }
        out
    }

    /// Shapes with and without whole panels, tiles and chunks (a chunk with an odd last
    /// panel among them), `k` from 1, a `C` that is a block of rows of a taller matrix
    /// (column stride past its rows) and every base: each build this CPU runs (portable,
    /// AVX2, AVX-512) gives the formula's bits exactly, and leaves the rows outside the
    /// block as they were.
    #[test]
    fn kernel_and_portable_rows_give_the_formulas_bits() {
        for (r, k, n, seed) in [
            (37, 5, 13, 1),
            (8, 1, 6, 2),
            (64, 53, 101, 3),
            (5, 3, 2, 4),
            (611, 7, 8, 5),
            (8 * 45 + 3, 11, 19, 6),
        ] {
            let a_tall = random_tensor(r + 9, k, seed);
            let b = random_tensor(k, n, seed + 10);
            let d = random_tensor(r, 1, seed + 30);
            let packed = PackedB::new(b.as_mat());
            let a = a_tall.as_mat().subrows(4, r);
            let a_own = Tensor::from_fn(r, k, |i, p| a_tall.get(i + 4, p));
            for base in [Base::Zero, Base::Output, Base::Column(d.as_slice())] {
                let c_tall = random_tensor(r + 3, n, seed + 20);
                let c_own = Tensor::from_fn(r, n, |i, j| c_tall.get(i + 1, j));
                let want = formula(&c_own, &a_own, &b, base);
                for kernel in Kernel::available() {
                    let mut got = c_tall.clone();
                    add_product_on(kernel, got.as_mat_mut().subrows_mut(1, r), base, a, &packed);
                    for j in 0..n {
                        for i in 0..r + 3 {
                            let w = if (1..=r).contains(&i) {
                                want[j * r + i - 1]
                            } else {
                                c_tall.get(i, j)
                            };
                            let at = format!("({i}, {j}) of [{r}, {k}, {n}], {base:?}");
                            assert_eq!(got.get(i, j).to_bits(), w.to_bits(), "{kernel:?} {at}");
                        }
                    }
                }
            }
        }
    }

    /// And the formula is the product: against faer's within rounding.
    #[test]
    fn kernel_matches_faer() {
        let (r, k, n) = (203, 53, 101);
        let (a, b) = (random_tensor(r, k, 7), random_tensor(k, n, 8));
        let mut got = Tensor::zeros(r, n);
        add_product(
            got.as_mat_mut(),
            Base::Zero,
            a.as_mat(),
            &PackedB::new(b.as_mat()),
        );
        let want = a.as_mat() * b.as_mat();
        for j in 0..n {
            for i in 0..r {
                let (g, w) = (got.get(i, j), want[(i, j)]);
                assert!(
                    (g - w).abs() <= 1e-12 * (1.0 + w.abs()),
                    "({i}, {j}): {g} vs {w}"
                );
            }
        }
    }
}
