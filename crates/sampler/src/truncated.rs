//! Exact sampling from a normal distribution truncated to an interval, by inversion:
//! x = μ + σ Φ⁻¹(Φ(a) + U (Φ(b) − Φ(a))) with a = (lo − μ)/σ, b = (hi − μ)/σ and
//! U ~ U(0, 1). One uniform per draw, so a scene's random stream does not depend on how
//! often a rejection sampler would have retried. The result is clamped to [lo, hi] to
//! absorb rounding, so a draw never leaves the limits.
//!
//! Φ is computed from `erfc` (libm) and Φ⁻¹ by Acklam's rational approximation refined
//! by one Halley step, accurate to ≈ 1e-15 relative.

use rand::{Rng, RngExt};
use serde::{Deserialize, Serialize};

use crate::error::{Result, SamplerError};

/// Standard normal CDF Φ(x).
pub fn normal_cdf(x: f64) -> f64 {
    0.5 * libm::erfc(-x / std::f64::consts::SQRT_2)
}

/// Inverse standard normal CDF Φ⁻¹(p) for p ∈ (0, 1); ±∞ at 0 and 1.
pub fn normal_quantile(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969_683_028_665_376e1,
        2.209_460_984_245_205e2,
        -2.759_285_104_469_687e2,
        1.383_577_518_672_69e2,
        -3.066_479_806_614_716e1,
        2.506_628_277_459_239,
    ];
    const B: [f64; 5] = [
        -5.447_609_879_822_406e1,
        1.615_858_368_580_409e2,
        -1.556_989_798_598_866e2,
        6.680_131_188_771_972e1,
        -1.328_068_155_288_572e1,
    ];
    const C: [f64; 6] = [
        -7.784_894_002_430_293e-3,
        -3.223_964_580_411_365e-1,
        -2.400_758_277_161_838,
        -2.549_732_539_343_734,
        4.374_664_141_464_968,
        2.938_163_982_698_783,
    ];
    const D: [f64; 4] = [
        7.784_695_709_041_462e-3,
        3.224_671_290_700_398e-1,
        2.445_134_137_142_996,
        3.754_408_661_907_416,
    ];
    const P_LOW: f64 = 0.024_25;
    if p <= 0.0 {
        return f64::NEG_INFINITY;
    }
    if p >= 1.0 {
        return f64::INFINITY;
    }
    let tail = |q: f64| {
        let q = (-2.0 * q.ln()).sqrt();
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    };
    let x = if p < P_LOW {
        tail(p)
    } else if p > 1.0 - P_LOW {
        -tail(1.0 - p)
    } else {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    };
    // One Halley step on Φ(x) − p = 0.
    let e = normal_cdf(x) - p;
    let u = e * (2.0 * std::f64::consts::PI).sqrt() * (0.5 * x * x).exp();
    x - u / (1.0 + 0.5 * x * u)
}

/// A normal distribution N(mean, std²) truncated to [lower, upper], in any unit (the
/// pose uses radians).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TruncatedNormal {
    /// Mean μ of the untruncated normal; must lie in [lower, upper].
    pub mean: f64,
    /// Standard deviation σ ≥ 0 of the untruncated normal; 0 always gives `mean`.
    pub std: f64,
    /// Lower limit.
    pub lower: f64,
    /// Upper limit (≥ lower).
    pub upper: f64,
}

impl TruncatedNormal {
    /// A distribution, checked (see [`TruncatedNormal::validate`]).
    pub fn new(mean: f64, std: f64, lower: f64, upper: f64) -> Result<Self> {
        let d = Self {
            mean,
            std,
            lower,
            upper,
        };
        d.validate("")?;
        Ok(d)
    }

    /// Checks lower ≤ mean ≤ upper, std ≥ 0, all finite; errors name `field`. Requiring
    /// the mean inside the limits keeps Φ(b) − Φ(a) ≥ Φ(0) − Φ(a) well away from 0, so
    /// inversion is always well conditioned.
    pub fn validate(&self, field: &str) -> Result<()> {
        let all = [self.mean, self.std, self.lower, self.upper];
        if all.iter().any(|v| !v.is_finite()) {
            return Err(SamplerError::invalid(
                field,
                "mean, std and limits must be finite",
            ));
        }
        if self.std < 0.0 {
            return Err(SamplerError::invalid(
                format!("{field}.std"),
                format!("{} is negative", self.std),
            ));
        }
        if !(self.lower <= self.mean && self.mean <= self.upper) {
            return Err(SamplerError::invalid(
                field,
                format!(
                    "mean {} must lie within the limits [{}, {}]",
                    self.mean, self.lower, self.upper
                ),
            ));
        }
        Ok(())
    }

    /// One draw; consumes exactly one uniform from `rng`.
    pub fn sample<R: Rng + ?Sized>(&self, rng: &mut R) -> f64 {
        let u: f64 = rng.random();
        if self.std == 0.0 || self.lower == self.upper {
            return self.mean.clamp(self.lower, self.upper);
        }
        let a = (self.lower - self.mean) / self.std;
        let b = (self.upper - self.mean) / self.std;
        let (pa, pb) = (normal_cdf(a), normal_cdf(b));
        let z = normal_quantile(pa + u * (pb - pa)).clamp(a, b);
        (self.mean + self.std * z).clamp(self.lower, self.upper)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// Φ⁻¹ inverts Φ over 10⁻¹² … 1 − 10⁻¹², and Φ matches tabulated values.
    #[test]
    fn quantile_inverts_cdf() {
        approx::assert_abs_diff_eq!(normal_cdf(0.0), 0.5, epsilon = 1e-16);
        approx::assert_abs_diff_eq!(normal_cdf(1.959_963_984_540_054), 0.975, epsilon = 1e-15);
        approx::assert_abs_diff_eq!(
            normal_cdf(-3.0),
            1.349_898_031_630_094_6e-3,
            epsilon = 1e-17
        );
        for k in 1..1000 {
            let p = k as f64 / 1000.0;
            approx::assert_relative_eq!(normal_cdf(normal_quantile(p)), p, max_relative = 1e-13);
        }
        for e in 3..=12 {
            let p = 10f64.powi(-e);
            approx::assert_relative_eq!(normal_cdf(normal_quantile(p)), p, max_relative = 1e-12);
        }
    }

    /// Truncating N(μ, σ²) to [μ, μ + 10σ] gives (to 1e-23) the half-normal, whose mean is
    /// μ + σ√(2/π) and variance σ²(1 − 2/π): the sample mean agrees within 5 standard
    /// errors.
    #[test]
    fn truncated_moments() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let n = 200_000;
        let d = TruncatedNormal::new(1.0, 2.0, 1.0, 21.0).unwrap();
        let m = (0..n).map(|_| d.sample(&mut rng)).sum::<f64>() / n as f64;
        let half_normal_mean = 1.0 + 2.0 * (2.0 / std::f64::consts::PI).sqrt();
        let se = (4.0 * (1.0 - 2.0 / std::f64::consts::PI) / n as f64).sqrt();
        assert!((m - half_normal_mean).abs() < 5.0 * se, "mean {m}");
    }

    #[test]
    fn bad_distributions_are_rejected() {
        assert!(TruncatedNormal::new(2.0, 1.0, -1.0, 1.0).is_err());
        assert!(TruncatedNormal::new(0.0, -1.0, -1.0, 1.0).is_err());
        assert!(TruncatedNormal::new(0.0, f64::NAN, -1.0, 1.0).is_err());
    }
}
