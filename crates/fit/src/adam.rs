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
        xs.par_chunks_mut(CHUNK)
            .zip(ms.par_chunks_mut(CHUNK))
            .zip(vs.par_chunks_mut(CHUNK))
            .zip(g.as_slice().par_chunks(CHUNK))
            .for_each(|(((x, m), v), g)| {
                for (((x, m), v), &g) in x.iter_mut().zip(m).zip(v).zip(g) {
                    *m = b1 * *m + (1.0 - b1) * g;
                    *v = b2 * *v + (1.0 - b2) * g * g;
                    *x -= step * *m / (v.sqrt() * root + eps);
                }
            });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
