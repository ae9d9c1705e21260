//! The ops, one module per family. Each op is a forward kernel on [`Tensor`]s plus a
//! hand-written backward rule recorded through [`crate::Graph::record`]; the public entry
//! points are the provided methods of [`crate::Graph`].
//!
//! This module holds the element-wise loop drivers the families share: they go parallel
//! (rayon, fixed chunks) only for arrays large enough to repay the split.

pub mod block_rows;
pub mod dense;
pub mod elementwise;
pub mod geometry;
pub mod reduce;
pub mod rigid;
pub mod shape;
pub mod sparse;
pub(crate) mod tall;

use faer::Par;
use rayon::prelude::*;

use crate::Tensor;

/// Below this many elements a loop runs on the calling thread.
pub(crate) const PAR_MIN: usize = 1 << 16;
/// Elements per rayon task.
pub(crate) const CHUNK: usize = 1 << 14;

/// Whether the CPU has AVX2 and FMA, which the kernels' `#[target_feature]` builds need
/// (detected once, then cached by the standard library). Shared with the fused ops of
/// other crates that build their own kernels the same way.
pub fn avx2_fma_detected() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Defines the kernel `$name`, which runs `$body` in its AVX2 and FMA build `$avx2` (a
/// `#[target_feature]` copy of the same code: the same bits, four lanes per instruction
/// instead of two) where [`avx2_fma_detected`] finds the features, and as built
/// otherwise. `$body` should be `#[inline(always)]` and written as plain loops: closures
/// and iterator adapters it hands on may compile outside the AVX2 build. Written
/// `= $body::<AVX2>`, the body takes a `const AVX2: bool`, true in the AVX2 build (for
/// kernels that call intrinsics there).
#[macro_export]
macro_rules! with_avx2_build {
    ($(#[$doc:meta])* fn $name:ident, $avx2:ident ($($arg:ident: $ty:ty),*) -> $ret:ty = $body:ident::<AVX2>) => {
        $(#[$doc])*
        fn $name($($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            if $crate::ops::avx2_fma_detected() {
                #[allow(
                    unsafe_code,
                    reason = "`avx2_fma_detected` found the features the build needs"
                )]
                // SAFETY: `avx2_fma_detected` found AVX2 and FMA.
                return unsafe { $avx2($($arg),*) };
            }
            $body::<false>($($arg),*)
        }

        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2,fma")]
        fn $avx2($($arg: $ty),*) -> $ret {
            $body::<true>($($arg),*)
        }
    };
    ($(#[$doc:meta])* fn $name:ident, $avx2:ident ($($arg:ident: $ty:ty),*) -> $ret:ty = $body:ident) => {
        $(#[$doc])*
        fn $name($($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            if $crate::ops::avx2_fma_detected() {
                #[allow(
                    unsafe_code,
                    reason = "`avx2_fma_detected` found the features the build needs"
                )]
                // SAFETY: `avx2_fma_detected` found AVX2 and FMA.
                return unsafe { $avx2($($arg),*) };
            }
            $body($($arg),*)
        }

        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2,fma")]
        fn $avx2($($arg: $ty),*) -> $ret {
            $body($($arg),*)
        }
    };
}

/// A thread's scratch buffer: see [`with_scratch`].
pub(crate) type Scratch<T> = std::thread::LocalKey<std::cell::RefCell<Vec<T>>>;

/// `task(buffer)` on `len` values of the thread's `scratch`, reused from one call to the
/// next: neither allocated nor filled per call, it holds the last call's values (grown
/// with `fill`), so `task` must write before it reads. A fresh buffer if the thread's is
/// in use.
pub(crate) fn with_scratch<T: Clone, R>(
    scratch: &'static Scratch<T>,
    len: usize,
    fill: T,
    task: impl FnOnce(&mut [T]) -> R,
) -> R {
    scratch.with(|cell| match cell.try_borrow_mut() {
        Ok(mut buf) => {
            if buf.len() < len {
                buf.resize(len, fill);
            }
            task(&mut buf[..len])
        }
        Err(_) => task(&mut vec![fill; len]),
    })
}

/// faer's parallelism for a product of `flops` multiply-adds: threads only when worth it.
pub(crate) fn gemm_par(flops: usize) -> Par {
    if flops >= 1 << 18 {
        Par::rayon(0)
    } else {
        Par::Seq
    }
}

/// `out[i] = f(x[i])`.
pub(crate) fn map(x: &Tensor, f: impl Fn(f64) -> f64 + Sync) -> Tensor {
    let f = &f;
    let out: Vec<f64> = if x.len() < PAR_MIN {
        x.as_slice().iter().map(|&a| f(a)).collect()
    } else {
        let mut v = Vec::with_capacity(x.len());
        v.par_extend(
            x.as_slice()
                .par_iter()
                .with_min_len(CHUNK)
                .map(move |&a| f(a)),
        );
        v
    };
    Tensor::from_vec(x.rows(), x.cols(), out)
}

/// `out[i] = f(a[i], b[i])`.
pub(crate) fn zip_map(a: &Tensor, b: &Tensor, f: impl Fn(f64, f64) -> f64 + Sync) -> Tensor {
    let f = &f;
    debug_assert_eq!(a.shape(), b.shape());
    let (xa, xb) = (a.as_slice(), b.as_slice());
    let out: Vec<f64> = if a.len() < PAR_MIN {
        xa.iter().zip(xb).map(|(&x, &y)| f(x, y)).collect()
    } else {
        let mut v = Vec::with_capacity(a.len());
        v.par_extend(
            xa.par_iter()
                .zip(xb.par_iter())
                .with_min_len(CHUNK)
                .map(move |(&x, &y)| f(x, y)),
        );
        v
    };
    Tensor::from_vec(a.rows(), a.cols(), out)
}

/// `f(&mut out[i], a[i])` for every `i`.
pub(crate) fn zip_for_each(out: &mut [f64], a: &[f64], f: impl Fn(&mut f64, f64) + Sync) {
    debug_assert_eq!(out.len(), a.len());
    if out.len() < PAR_MIN {
        out.iter_mut().zip(a).for_each(|(o, &x)| f(o, x));
    } else {
        out.par_chunks_mut(CHUNK)
            .zip(a.par_chunks(CHUNK))
            .for_each(|(o, a)| o.iter_mut().zip(a).for_each(|(o, &x)| f(o, x)));
    }
}

/// `f(&mut out[i], a[i], b[i])` for every `i`.
pub(crate) fn zip3_for_each(
    out: &mut [f64],
    a: &[f64],
    b: &[f64],
    f: impl Fn(&mut f64, f64, f64) + Sync,
) {
    debug_assert!(out.len() == a.len() && a.len() == b.len());
    let run = |o: &mut [f64], a: &[f64], b: &[f64]| {
        for ((o, &x), &y) in o.iter_mut().zip(a).zip(b) {
            f(o, x, y);
        }
    };
    if out.len() < PAR_MIN {
        run(out, a, b);
    } else {
        out.par_chunks_mut(CHUNK)
            .zip(a.par_chunks(CHUNK))
            .zip(b.par_chunks(CHUNK))
            .for_each(|((o, a), b)| run(o, a, b));
    }
}

/// Runs `f(j, column_j)` over the columns of a column-major buffer with `rows` rows, in
/// parallel when the buffer is large.
pub(crate) fn for_each_col(out: &mut [f64], rows: usize, f: impl Fn(usize, &mut [f64]) + Sync) {
    if rows == 0 {
        return;
    }
    if out.len() < PAR_MIN {
        out.chunks_mut(rows).enumerate().for_each(|(j, c)| f(j, c));
    } else {
        out.par_chunks_mut(rows)
            .enumerate()
            .for_each(|(j, c)| f(j, c));
    }
}
