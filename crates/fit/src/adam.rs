//! Adam (Kingma & Ba 2015) with bias correction, its configuration kept apart from its
//! state: `m ← β₁m + (1−β₁)g`, `v ← β₂v + (1−β₂)g²`,
//! `x ← x − lr · m̂ / (√v̂ + ε)` with `m̂ = m/(1−β₁ᵗ)`, `v̂ = v/(1−β₂ᵗ)`.

use facefit_autodiff::Tensor;
use rayon::prelude::*;

/// Adam's hyper-parameters (the learning rate is given per step and group).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdamConfig {
    /// Decay of the first moment (default 0.9).
    pub beta1: f64,
    /// Decay of the second moment (default 0.999).
    pub beta2: f64,
    /// Added to `√v̂` (default 1e-8).
    pub eps: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

/// Moments of one parameter tensor.
#[derive(Clone, Debug, PartialEq)]
pub struct AdamState {
    /// First moment, same shape as the parameter.
    pub m: Tensor,
    /// Second moment, same shape as the parameter.
    pub v: Tensor,
    /// Number of steps taken.
    pub t: u64,
}

impl AdamState {
    /// Zero moments for a parameter of this shape.
    pub fn new(rows: usize, cols: usize) -> Self {
        Self {
            m: Tensor::zeros(rows, cols),
            v: Tensor::zeros(rows, cols),
            t: 0,
        }
    }

    /// One Adam update of `x` with gradient `g` and learning rate `lr`.
    pub fn step(&mut self, cfg: &AdamConfig, lr: f64, x: &mut Tensor, g: &Tensor) {
        assert_eq!(x.shape(), g.shape(), "Adam: gradient shape");
        self.t += 1;
        let (b1, b2) = (cfg.beta1, cfg.beta2);
        let c1 = 1.0 - b1.powi(self.t as i32);
        let c2 = 1.0 - b2.powi(self.t as i32);
        let eps = cfg.eps;
        // x −= lr·(m/c1)/(√(v/c2) + ε), as x −= (lr/c1)·m/(√v·(1/√c2) + ε): one square
        // root and one division per element.
        let (step, root) = (lr / c1, 1.0 / c2.sqrt());
        let xs = x.as_mut_slice();
        let ms = self.m.as_mut_slice();
        let vs = self.v.as_mut_slice();
        const CHUNK: usize = 1 << 14;
        let k = Coefficients {
            b1,
            b2,
            step,
            root,
            eps,
        };
        xs.par_chunks_mut(CHUNK)
            .zip(ms.par_chunks_mut(CHUNK))
            .zip(vs.par_chunks_mut(CHUNK))
            .zip(g.as_slice().par_chunks(CHUNK))
            .for_each(|(((x, m), v), g)| update_dispatch(&k, x, m, v, g));
    }
}

/// The per-step constants of the update.
struct Coefficients {
    b1: f64,
    b2: f64,
    step: f64,
    root: f64,
    eps: f64,
}

/// The update of one chunk (same arithmetic on every path: no fused multiply-adds).
#[inline(always)]
fn update(k: &Coefficients, x: &mut [f64], m: &mut [f64], v: &mut [f64], g: &[f64]) {
    for (((x, m), v), &g) in x.iter_mut().zip(m).zip(v).zip(g) {
        *m = k.b1 * *m + (1.0 - k.b1) * g;
        *v = k.b2 * *v + (1.0 - k.b2) * g * g;
        *x -= k.step * *m / (v.sqrt() * k.root + k.eps);
    }
}

/// [`update`] compiled for AVX2: four lanes per square root and division instead of two
/// (on AVX2-only machines Adam on Φ's 4.2 M entries is bound by them; on Zen 5 it waits
/// on memory, and an AVX-512 build was no faster).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn update_avx2(k: &Coefficients, x: &mut [f64], m: &mut [f64], v: &mut [f64], g: &[f64]) {
    update(k, x, m, v, g);
}

/// [`update_avx2`] where the CPU has AVX2, else [`update`]; both give the same bits.
fn update_dispatch(k: &Coefficients, x: &mut [f64], m: &mut [f64], v: &mut [f64], g: &[f64]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        #[allow(
            unsafe_code,
            reason = "the CPU's AVX2 support is checked on the line above"
        )]
        // SAFETY: the CPU has AVX2, the only feature `update_avx2` is compiled for.
        unsafe {
            update_avx2(k, x, m, v, g);
        }
        return;
    }
    update(k, x, m, v, g);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_vectorised_update_gives_the_same_bits() {
        let n = 1003;
        let vals = |seed: f64| -> Vec<f64> {
            (0..n)
                .map(|i| ((i as f64 + seed) * 0.731).sin() * 3.0)
                .collect()
        };
        let k = Coefficients {
            b1: 0.9,
            b2: 0.999,
            step: 0.01,
            root: 1.3,
            eps: 1e-8,
        };
        let (g, x0, m0) = (vals(1.0), vals(2.0), vals(3.0));
        let v0: Vec<f64> = vals(4.0).iter().map(|v| v * v).collect();
        let (mut xa, mut ma, mut va) = (x0.clone(), m0.clone(), v0.clone());
        update(&k, &mut xa, &mut ma, &mut va, &g);
        let (mut xb, mut mb, mut vb) = (x0, m0, v0);
        update_dispatch(&k, &mut xb, &mut mb, &mut vb, &g);
        for (a, b) in [(&xa, &xb), (&ma, &mb), (&va, &vb)] {
            assert!(a.iter().zip(b).all(|(a, b)| a.to_bits() == b.to_bits()));
        }
    }

    #[test]
    fn adam_minimises_a_quadratic() {
        // f(x) = Σ c_i (x_i − a_i)², minimum at a; Adam's step is scale-free, so the
        // badly conditioned c does not matter.
        let a = [1.0, -2.0, 3.0, 0.5];
        let c = [1.0, 100.0, 0.01, 10.0];
        let mut x = Tensor::zeros(4, 1);
        let mut s = AdamState::new(4, 1);
        let cfg = AdamConfig::default();
        for t in 0..3000 {
            let g = Tensor::from_fn(4, 1, |i, _| 2.0 * c[i] * (x.get(i, 0) - a[i]));
            let lr = 0.05 * (1.0 - t as f64 / 3000.0) + 1e-4;
            s.step(&cfg, lr, &mut x, &g);
        }
        for (i, ai) in a.iter().enumerate() {
            assert!((x.get(i, 0) - ai).abs() < 1e-3, "x[{i}] = {}", x.get(i, 0));
        }
    }
}
