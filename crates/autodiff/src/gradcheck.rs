//! Finite-difference checks of backward rules, for this crate's tests and for ops and
//! losses built on it elsewhere.
//!
//! For `y = f(x₁, …, x_n)` the check draws a fixed random projection `R` of `y`'s shape,
//! takes the analytic gradient of `ℓ = ⟨R, y⟩` from one [`Tape::backward_with`] sweep,
//! and compares every entry with the central difference
//! `(ℓ(x + h eₖ) − ℓ(x − h eₖ)) / 2h`, `h = step · max(1, |xₖ|)`. An entry passes when
//! `|analytic − numeric| ≤ rtol · max(|numeric|, 10⁻² · max|numeric|, 10⁻⁸)`: relative to
//! the entry, with a floor relative to that input's largest gradient so that entries near
//! zero are judged against the rounding noise of the differences.

use std::fmt;

use crate::{Graph, Tape, Tensor, Var};

/// Settings of [`check_gradients_with`].
#[derive(Clone, Copy, Debug)]
pub struct GradCheck {
    /// Relative finite-difference step (default `1e-5`: truncation `O(h²)` and rounding
    /// `O(ε/h)` errors both near `1e-10`).
    pub step: f64,
    /// Relative tolerance (default `1e-6`).
    pub rtol: f64,
    /// Seed of the random projection (default 0x5eed).
    pub seed: u64,
}

impl Default for GradCheck {
    fn default() -> Self {
        Self {
            step: 1e-5,
            rtol: 1e-6,
            seed: 0x5eed,
        }
    }
}

/// The first gradient entry that failed a check.
#[derive(Clone, Debug, PartialEq)]
pub struct GradientMismatch {
    /// Which input (position in the `inputs` slice).
    pub input: usize,
    /// `(row, col)` of the entry.
    pub entry: (usize, usize),
    /// From the backward sweep.
    pub analytic: f64,
    /// From central differences.
    pub numeric: f64,
    /// The allowed absolute difference.
    pub tolerance: f64,
}

impl fmt::Display for GradientMismatch {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "input {} entry {:?}: analytic {:.12e} vs numeric {:.12e} (|diff| {:.3e} > {:.3e})",
            self.input,
            self.entry,
            self.analytic,
            self.numeric,
            (self.analytic - self.numeric).abs(),
            self.tolerance
        )
    }
}

impl std::error::Error for GradientMismatch {}

/// Checks `f`'s backward rules at `inputs` with default [`GradCheck`] settings.
///
/// `f` receives a fresh tape and one param per input (same order) and returns the output.
///
/// # Errors
/// The first entry whose analytic and numeric gradients disagree.
pub fn check_gradients<F>(f: F, inputs: &[Tensor]) -> Result<(), GradientMismatch>
where
    F: Fn(&mut Tape, &[Var]) -> Var,
{
    check_gradients_with(f, inputs, GradCheck::default())
}

/// [`check_gradients`] with explicit settings.
///
/// # Errors
/// The first entry whose analytic and numeric gradients disagree.
pub fn check_gradients_with<F>(
    f: F,
    inputs: &[Tensor],
    cfg: GradCheck,
) -> Result<(), GradientMismatch>
where
    F: Fn(&mut Tape, &[Var]) -> Var,
{
    let mut tape = Tape::new();
    let vars: Vec<Var> = inputs.iter().map(|x| tape.param(x.clone())).collect();
    let out = f(&mut tape, &vars);
    let (rows, cols) = out.shape();
    let projection = random_tensor(rows, cols, cfg.seed);
    let grads = tape.backward_with(out, projection.clone());

    let projected = |xs: &[Tensor]| -> f64 {
        let mut tape = Tape::new();
        let vars: Vec<Var> = xs.iter().map(|x| tape.constant(x.clone())).collect();
        let out = f(&mut tape, &vars);
        let y = tape.value(&out);
        y.as_slice()
            .iter()
            .zip(projection.as_slice())
            .map(|(y, r)| y * r)
            .sum()
    };

    for (k, x) in inputs.iter().enumerate() {
        let analytic = grads
            .wrt(vars[k])
            .cloned()
            .unwrap_or_else(|| Tensor::zeros(x.rows(), x.cols()));
        let mut numeric = vec![0.0; x.len()];
        let mut xs = inputs.to_vec();
        for (e, num) in numeric.iter_mut().enumerate() {
            let x0 = x.as_slice()[e];
            let h = cfg.step * x0.abs().max(1.0);
            xs[k].as_mut_slice()[e] = x0 + h;
            let plus = projected(&xs);
            xs[k].as_mut_slice()[e] = x0 - h;
            let minus = projected(&xs);
            xs[k].as_mut_slice()[e] = x0;
            *num = (plus - minus) / (2.0 * h);
        }
        let largest = numeric.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
        for (e, (&a, &n)) in analytic.as_slice().iter().zip(&numeric).enumerate() {
            let tolerance = cfg.rtol * n.abs().max(1e-2 * largest).max(1e-8);
            if (a - n).abs() > tolerance || !a.is_finite() {
                return Err(GradientMismatch {
                    input: k,
                    entry: (e % x.rows().max(1), e / x.rows().max(1)),
                    analytic: a,
                    numeric: n,
                    tolerance,
                });
            }
        }
    }
    Ok(())
}

/// A `[rows, cols]` tensor of uniform values in `[-1, 1)`, reproducible from `seed`
/// (SplitMix64), for tests and benchmarks.
pub fn random_tensor(rows: usize, cols: usize, seed: u64) -> Tensor {
    let mut state = seed;
    Tensor::from_fn(rows, cols, |_, _| {
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    })
}

/// A cheaper check for large inputs: compares the directional derivative along one
/// random direction `d` (all inputs at once), `⟨∇ℓ, d⟩`, with the central difference
/// `(ℓ(x + h d) − ℓ(x − h d)) / 2h`, `ℓ = ⟨R, f(x)⟩`. Two forward passes whatever the
/// size, so it reaches the parallel code paths that small inputs do not.
///
/// # Errors
/// A [`GradientMismatch`] with `input` = `inputs.len()` and entry `(0, 0)` when
/// `|analytic − numeric| > rtol · max(|numeric|, 10⁻⁸)`.
pub fn check_directional_derivative<F>(
    f: F,
    inputs: &[Tensor],
    cfg: GradCheck,
) -> Result<(), GradientMismatch>
where
    F: Fn(&mut Tape, &[Var]) -> Var,
{
    let mut tape = Tape::new();
    let vars: Vec<Var> = inputs.iter().map(|x| tape.param(x.clone())).collect();
    let out = f(&mut tape, &vars);
    let (rows, cols) = out.shape();
    let projection = random_tensor(rows, cols, cfg.seed);
    let grads = tape.backward_with(out, projection.clone());
    let directions: Vec<Tensor> = inputs
        .iter()
        .enumerate()
        .map(|(k, x)| {
            random_tensor(
                x.rows(),
                x.cols(),
                cfg.seed ^ (k as u64 + 1).wrapping_mul(0x9E37),
            )
        })
        .collect();
    let analytic: f64 = vars
        .iter()
        .zip(&directions)
        .filter_map(|(v, d)| grads.wrt(*v).map(|g| dot(g, d)))
        .sum();
    let projected = |sign: f64| -> f64 {
        let mut tape = Tape::new();
        let vars: Vec<Var> = inputs
            .iter()
            .zip(&directions)
            .map(|(x, d)| {
                let moved: Vec<f64> = x
                    .as_slice()
                    .iter()
                    .zip(d.as_slice())
                    .map(|(x, d)| x + sign * cfg.step * d)
                    .collect();
                tape.constant(Tensor::from_vec(x.rows(), x.cols(), moved))
            })
            .collect();
        let out = f(&mut tape, &vars);
        dot(tape.value(&out), &projection)
    };
    let numeric = (projected(1.0) - projected(-1.0)) / (2.0 * cfg.step);
    let tolerance = cfg.rtol * numeric.abs().max(1e-8);
    if (analytic - numeric).abs() > tolerance || !analytic.is_finite() {
        return Err(GradientMismatch {
            input: inputs.len(),
            entry: (0, 0),
            analytic,
            numeric,
            tolerance,
        });
    }
    Ok(())
}

fn dot(a: &Tensor, b: &Tensor) -> f64 {
    a.as_slice()
        .iter()
        .zip(b.as_slice())
        .map(|(a, b)| a * b)
        .sum()
}
