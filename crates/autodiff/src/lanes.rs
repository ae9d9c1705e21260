//! Points of [`LANES`] columns side by side, for kernels that apply the same stencil or
//! mesh formula to every column of a `[3P, N]` point array.
//!
//! A column-major point array keeps one column's points together (`x, y, z` of point `p`
//! at rows `3p..3p + 3`), so a per-column kernel works one scalar at a time. Interleaving
//! a group of four columns gives each point a `[coordinate][lane]` block ([`Lanes3`],
//! 96 bytes): one gather then fetches the point in all four columns, and each arithmetic
//! step is one 4-wide vector operation. Kernels interleave their inputs once per group
//! ([`interleave`]), compute on [`Lanes3`] with the helpers here, and add their gradients
//! back into the columns ([`add_deinterleaved`]).

use std::ops::Range;

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::__m256d;

/// Columns per group: one AVX2 register of `f64`.
pub const LANES: usize = 4;

/// One value in each of the group's columns.
pub type Lane = [f64; LANES];

/// One point in each of the group's columns: `[coordinate][lane]`, 96 bytes aligned to
/// 32 so that no 4-wide load of a coordinate splits a cache line (at the 16-byte
/// alignment large blocks get from the system allocator, half of them did). It derefs
/// to its `[Lane; 3]`.
#[derive(Clone, Copy, Debug, PartialEq)]
#[repr(C, align(32))]
pub struct Lanes3(pub [Lane; 3]);

impl std::ops::Deref for Lanes3 {
    type Target = [Lane; 3];
    #[inline(always)]
    fn deref(&self) -> &[Lane; 3] {
        &self.0
    }
}

impl std::ops::DerefMut for Lanes3 {
    #[inline(always)]
    fn deref_mut(&mut self) -> &mut [Lane; 3] {
        &mut self.0
    }
}

/// The zero point.
pub const ZERO3: Lanes3 = Lanes3([[0.0; LANES]; 3]);

/// Points `span` of the point columns `xs` (at most [`LANES`], each `[3P]`), interleaved:
/// entry `p − span.start` holds point `p` of every column, and lanes past `xs.len()` are
/// zero.
///
/// # Panics
/// If more than [`LANES`] columns are given or a column is shorter than `3·span.end`.
pub fn interleave(xs: &[&[f64]], span: Range<usize>) -> Vec<Lanes3> {
    let mut out = vec![ZERO3; span.len()];
    interleave_into(xs, span.start, &mut out);
    out
}

/// [`interleave`] into `out`: entry `i` is point `first + i` of every column of `xs`
/// (lanes past `xs.len()` zero), for the `out.len()` points from `first`. With four
/// columns on a CPU with AVX2, four points at a time by shuffles and 4 × 4 transposes
/// (the same values).
///
/// # Panics
/// If more than [`LANES`] columns are given or a column is too short.
pub fn interleave_into(xs: &[&[f64]], first: usize, out: &mut [Lanes3]) {
    assert!(xs.len() <= LANES, "interleave: {} columns", xs.len());
    let cols: Vec<&[f64]> = xs
        .iter()
        .map(|x| &x[3 * first..3 * (first + out.len())])
        .collect();
    let mut done = 0;
    #[cfg(target_arch = "x86_64")]
    if cols.len() == LANES && crate::ops::avx2_fma_detected() {
        #[allow(unsafe_code, reason = "AVX2 was detected")]
        // SAFETY: AVX2 was detected; the columns hold `3·out.len()` values each.
        {
            done = unsafe { interleave_quads_avx2([cols[0], cols[1], cols[2], cols[3]], out) };
        }
    }
    // The points left (or every point): one pass, reading every column's point together.
    for (i, p) in out.iter_mut().enumerate().skip(done) {
        let mut q = ZERO3;
        for (lane, x) in cols.iter().enumerate() {
            let x = &x[3 * i..3 * i + 3];
            q[0][lane] = x[0];
            q[1][lane] = x[1];
            q[2][lane] = x[2];
        }
        *p = q;
    }
}

/// The 4 × 4 transpose of four vectors (`out[j][i] = r[i][j]`).
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
fn transpose4(r: [__m256d; 4]) -> [__m256d; 4] {
    use std::arch::x86_64::{_mm256_permute2f128_pd, _mm256_unpackhi_pd, _mm256_unpacklo_pd};
    let t0 = _mm256_unpacklo_pd(r[0], r[1]); // r0[0] r1[0] r0[2] r1[2]
    let t1 = _mm256_unpackhi_pd(r[0], r[1]); // r0[1] r1[1] r0[3] r1[3]
    let t2 = _mm256_unpacklo_pd(r[2], r[3]);
    let t3 = _mm256_unpackhi_pd(r[2], r[3]);
    [
        _mm256_permute2f128_pd(t0, t2, 0x20),
        _mm256_permute2f128_pd(t1, t3, 0x20),
        _mm256_permute2f128_pd(t0, t2, 0x31),
        _mm256_permute2f128_pd(t1, t3, 0x31),
    ]
}

/// The whole quads of points of [`interleave_into`] for four columns (each `[3·out.len()]`
/// values from the first point): each column's four points split into x, y and z
/// ([`crate::ops::rigid::deinterleave4_avx2`]), then each coordinate's four columns
/// transposed into the four points' lanes. Returns how many points it wrote.
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(
    unsafe_code,
    reason = "AVX2 shuffles and aligned stores into the points"
)]
unsafe fn interleave_quads_avx2(cols: [&[f64]; 4], out: &mut [Lanes3]) -> usize {
    use crate::ops::rigid::deinterleave4_avx2;
    use std::arch::x86_64::_mm256_store_pd;
    let quads = out.len() / 4;
    for (q, o) in out.chunks_exact_mut(4).enumerate() {
        let at = 12 * q;
        // SAFETY: each column holds `3·out.len() ≥ at + 12` values.
        let c: [[__m256d; 3]; 4] =
            std::array::from_fn(|l| unsafe { deinterleave4_avx2(&cols[l][at..at + 12]) });
        for d in 0..3 {
            let t = transpose4([c[0][d], c[1][d], c[2][d], c[3][d]]);
            for (p, t) in o.iter_mut().zip(t) {
                // SAFETY: a coordinate's lanes are four values, 32-byte aligned (`Lanes3`).
                unsafe { _mm256_store_pd(p[d].as_mut_ptr(), t) };
            }
        }
    }
    4 * quads
}

/// `outs[l][3p + d] += p_{p − first}[d][l]` for every lane `l < outs.len()`: interleaved
/// points (entry `i` is point `first + i`) added back into their columns. With four
/// columns on a CPU with AVX2, four points at a time by 4 × 4 transposes and shuffles
/// (the same sums).
///
/// # Panics
/// If more than [`LANES`] columns are given or a column is too short.
pub fn add_deinterleaved(points: &[Lanes3], first: usize, outs: &mut [&mut [f64]]) {
    assert!(
        outs.len() <= LANES,
        "add_deinterleaved: {} columns",
        outs.len()
    );
    let mut cols: Vec<&mut [f64]> = outs
        .iter_mut()
        .map(|o| &mut o[3 * first..3 * (first + points.len())])
        .collect();
    let mut done = 0;
    #[cfg(target_arch = "x86_64")]
    if cols.len() == LANES && crate::ops::avx2_fma_detected() {
        let [a, b, c, d] = &mut cols[..] else {
            unreachable!("four columns")
        };
        #[allow(unsafe_code, reason = "AVX2 was detected")]
        // SAFETY: AVX2 was detected; the columns hold `3·points.len()` values each.
        {
            done = unsafe { add_deinterleaved_quads_avx2(points, [a, b, c, d]) };
        }
    }
    // The points left (or every point), each added into every column.
    for (i, p) in points.iter().enumerate().skip(done) {
        for (lane, o) in cols.iter_mut().enumerate() {
            let o = &mut o[3 * i..3 * i + 3];
            o[0] += p[0][lane];
            o[1] += p[1][lane];
            o[2] += p[2][lane];
        }
    }
}

/// The whole quads of points of [`add_deinterleaved`] for four columns: each
/// coordinate's four points transposed into the four columns' lanes, each column's four
/// points interleaved ([`crate::ops::rigid::interleave4_avx2`]) and added in. Returns
/// how many points it added.
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(unsafe_code, reason = "AVX2 shuffles, aligned loads of the points")]
unsafe fn add_deinterleaved_quads_avx2(points: &[Lanes3], mut cols: [&mut &mut [f64]; 4]) -> usize {
    use crate::ops::rigid::interleave4_avx2;
    use std::arch::x86_64::_mm256_load_pd;
    let quads = points.len() / 4;
    for (q, p) in points.chunks_exact(4).enumerate() {
        // SAFETY: a coordinate's lanes are four values, 32-byte aligned (`Lanes3`).
        let t: [[__m256d; 4]; 3] = std::array::from_fn(|d| {
            transpose4(std::array::from_fn(|i| unsafe {
                _mm256_load_pd(p[i][d].as_ptr())
            }))
        });
        let at = 12 * q;
        for (l, col) in cols.iter_mut().enumerate() {
            // SAFETY: AVX2 (the caller's contract).
            let v = unsafe { interleave4_avx2([t[0][l], t[1][l], t[2][l]]) };
            let o = &mut col[at..at + 12];
            for (o, v) in o.iter_mut().zip(v) {
                *o += v;
            }
        }
    }
    4 * quads
}

/// `Σ_k w_k x[i_k]` over `terms = (i_k, w_k)`: a weighted gather of interleaved points
/// (a stencil row). The running sum is kept in vector registers: written with plain
/// arrays, the optimiser kept its twelve entries as scalars and repacked them into
/// vectors on every term.
#[inline(always)]
pub fn weighted_gather(x: &[Lanes3], terms: impl Iterator<Item = (usize, f64)>) -> Lanes3 {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{
            __m128d, _mm_add_pd, _mm_cvtsd_f64, _mm_mul_pd, _mm_set_pd, _mm_set1_pd,
            _mm_setzero_pd, _mm_unpackhi_pd,
        };
        #[allow(unsafe_code, reason = "SSE2 intrinsics on values only")]
        // SAFETY: SSE2 is part of the x86_64 baseline, so these intrinsics are available
        // on every CPU this code runs on; they read and write no memory themselves.
        unsafe {
            let mut acc: [__m128d; 6] = [_mm_setzero_pd(); 6];
            for (i, w) in terms {
                let p = x[i].as_flattened();
                let w = _mm_set1_pd(w);
                for (k, a) in acc.iter_mut().enumerate() {
                    *a = _mm_add_pd(*a, _mm_mul_pd(w, _mm_set_pd(p[2 * k + 1], p[2 * k])));
                }
            }
            let mut out = ZERO3;
            for (o, a) in out.as_flattened_mut().chunks_exact_mut(2).zip(acc) {
                o[0] = _mm_cvtsd_f64(a);
                o[1] = _mm_cvtsd_f64(_mm_unpackhi_pd(a, a));
            }
            out
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let mut acc = [0.0; 3 * LANES];
        for (i, w) in terms {
            for (a, q) in acc.iter_mut().zip(x[i].as_flattened()) {
                *a += w * q;
            }
        }
        let mut out = ZERO3;
        out.as_flattened_mut().copy_from_slice(&acc);
        out
    }
}

/// [`weighted_gather`] in AVX2 vectors, the sum's three coordinates left in registers:
/// one 4-wide multiply and add per coordinate and term, the same operations in the same
/// order, so the same bits.
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
#[allow(unsafe_code, reason = "AVX2 loads of aligned points")]
pub unsafe fn weighted_gather_avx2(
    x: &[Lanes3],
    terms: impl Iterator<Item = (usize, f64)>,
) -> [std::arch::x86_64::__m256d; 3] {
    use std::arch::x86_64::{
        _mm256_add_pd, _mm256_load_pd, _mm256_mul_pd, _mm256_set1_pd, _mm256_setzero_pd,
    };
    let (mut a0, mut a1, mut a2) = (
        _mm256_setzero_pd(),
        _mm256_setzero_pd(),
        _mm256_setzero_pd(),
    );
    for (i, w) in terms {
        let p = &x[i];
        let w = _mm256_set1_pd(w);
        // SAFETY: a coordinate's lanes are four values, 32-byte aligned (`Lanes3`).
        unsafe {
            a0 = _mm256_add_pd(a0, _mm256_mul_pd(w, _mm256_load_pd(p[0].as_ptr())));
            a1 = _mm256_add_pd(a1, _mm256_mul_pd(w, _mm256_load_pd(p[1].as_ptr())));
            a2 = _mm256_add_pd(a2, _mm256_mul_pd(w, _mm256_load_pd(p[2].as_ptr())));
        }
    }
    [a0, a1, a2]
}

/// `f` applied lane by lane.
#[inline(always)]
pub fn map(a: Lane, f: impl Fn(f64) -> f64) -> Lane {
    [f(a[0]), f(a[1]), f(a[2]), f(a[3])]
}

/// `a + b`, lane by lane.
#[inline(always)]
pub fn add(a: Lane, b: Lane) -> Lane {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2], a[3] + b[3]]
}

/// `a · b`, lane by lane.
#[inline(always)]
pub fn mul(a: Lane, b: Lane) -> Lane {
    [a[0] * b[0], a[1] * b[1], a[2] * b[2], a[3] * b[3]]
}

/// `a − b`, lane by lane.
#[inline(always)]
pub fn sub(a: Lane, b: Lane) -> Lane {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2], a[3] - b[3]]
}

/// `a + b` for points.
#[inline(always)]
pub fn add3(a: &Lanes3, b: &Lanes3) -> Lanes3 {
    Lanes3([add(a[0], b[0]), add(a[1], b[1]), add(a[2], b[2])])
}

/// `a − b` for points.
#[inline(always)]
pub fn sub3(a: &Lanes3, b: &Lanes3) -> Lanes3 {
    Lanes3([sub(a[0], b[0]), sub(a[1], b[1]), sub(a[2], b[2])])
}

/// `k·a` for points, `k` per lane.
#[inline(always)]
pub fn scale3(a: &Lanes3, k: Lane) -> Lanes3 {
    Lanes3([mul(a[0], k), mul(a[1], k), mul(a[2], k)])
}

/// `a += b` for points.
#[inline(always)]
pub fn add_assign3(a: &mut Lanes3, b: &Lanes3) {
    *a = add3(a, b);
}

/// `a −= b` for points.
#[inline(always)]
pub fn sub_assign3(a: &mut Lanes3, b: &Lanes3) {
    *a = sub3(a, b);
}

/// `a · b` for points, per lane.
#[inline(always)]
pub fn dot3(a: &Lanes3, b: &Lanes3) -> Lane {
    add(add(mul(a[0], b[0]), mul(a[1], b[1])), mul(a[2], b[2]))
}

/// `a × b` for points, per lane.
#[inline(always)]
pub fn cross3(a: &Lanes3, b: &Lanes3) -> Lanes3 {
    Lanes3([
        sub(mul(a[1], b[2]), mul(a[2], b[1])),
        sub(mul(a[2], b[0]), mul(a[0], b[2])),
        sub(mul(a[0], b[1]), mul(a[1], b[0])),
    ])
}

/// The sum of the first `lanes` lanes (the group's real columns), in lane order.
#[inline(always)]
pub fn sum_lanes(a: Lane, lanes: usize) -> f64 {
    a[..lanes].iter().sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interleave_then_add_back_is_the_identity_on_the_span() {
        let cols: Vec<Vec<f64>> = (0..3)
            .map(|c| (0..30).map(|i| (100 * c + i) as f64).collect())
            .collect();
        let xs: Vec<&[f64]> = cols.iter().map(Vec::as_slice).collect();
        let t = interleave(&xs, 2..7);
        assert_eq!(t.len(), 5);
        assert_eq!(t[1][2], [11.0, 111.0, 211.0, 0.0], "point 3, z");
        let mut outs: Vec<Vec<f64>> = vec![vec![0.0; 30]; 3];
        let mut refs: Vec<&mut [f64]> = outs.iter_mut().map(Vec::as_mut_slice).collect();
        add_deinterleaved(&t, 2, &mut refs);
        for (o, x) in outs.iter().zip(&cols) {
            for (i, (o, x)) in o.iter().zip(x).enumerate() {
                let want = if (6..21).contains(&i) { *x } else { 0.0 };
                assert_eq!(*o, want, "row {i}");
            }
        }
    }

    /// Both directions against point-by-point copies, with four columns (the quads'
    /// path where the CPU has AVX2) and fewer, over spans with points left after the
    /// last quad.
    #[test]
    fn interleaving_moves_every_value_to_its_lane() {
        for (ncols, first, len) in [(4, 0, 13), (4, 3, 8), (4, 1, 2), (3, 2, 9), (1, 0, 5)] {
            let total = first + len + 2;
            let cols: Vec<Vec<f64>> = (0..ncols)
                .map(|c| {
                    (0..3 * total)
                        .map(|i| (1000 * c + i) as f64 + 0.5)
                        .collect()
                })
                .collect();
            let xs: Vec<&[f64]> = cols.iter().map(Vec::as_slice).collect();
            let mut t = vec![Lanes3([[7.0; LANES]; 3]); len];
            interleave_into(&xs, first, &mut t);
            assert_eq!(t, interleave(&xs, first..first + len));
            for (i, p) in t.iter().enumerate() {
                for d in 0..3 {
                    for l in 0..LANES {
                        let want = if l < ncols {
                            cols[l][3 * (first + i) + d]
                        } else {
                            0.0
                        };
                        assert_eq!(p[d][l], want, "point {i}, coordinate {d}, lane {l}");
                    }
                }
            }
            let mut outs: Vec<Vec<f64>> = vec![vec![1.0; 3 * total]; ncols];
            let mut refs: Vec<&mut [f64]> = outs.iter_mut().map(Vec::as_mut_slice).collect();
            add_deinterleaved(&t, first, &mut refs);
            for (o, x) in outs.iter().zip(&cols) {
                for (r, (o, x)) in o.iter().zip(x).enumerate() {
                    let inside = (3 * first..3 * (first + len)).contains(&r);
                    assert_eq!(*o, if inside { 1.0 + x } else { 1.0 }, "row {r}");
                }
            }
        }
    }

    #[test]
    fn lane_arithmetic_matches_scalar_vectors() {
        let a = Lanes3([
            [1.0, 2.0, 0.0, -1.0],
            [0.5, 0.0, 3.0, 2.0],
            [2.0, 1.0, 1.0, 0.0],
        ]);
        let b = Lanes3([
            [0.0, 1.0, 2.0, 1.0],
            [1.0, -1.0, 0.5, 3.0],
            [4.0, 2.0, -2.0, 1.0],
        ]);
        let c = cross3(&a, &b);
        let d = dot3(&a, &b);
        for l in 0..LANES {
            let (p, q) = ([a[0][l], a[1][l], a[2][l]], [b[0][l], b[1][l], b[2][l]]);
            let want = [
                p[1] * q[2] - p[2] * q[1],
                p[2] * q[0] - p[0] * q[2],
                p[0] * q[1] - p[1] * q[0],
            ];
            assert_eq!([c[0][l], c[1][l], c[2][l]], want);
            assert_eq!(d[l], p[0] * q[0] + p[1] * q[1] + p[2] * q[2]);
        }
        assert_eq!(sum_lanes([1.0, 2.0, 4.0, 8.0], 3), 7.0);
    }
}
