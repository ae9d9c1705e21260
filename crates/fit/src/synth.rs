//! Synthetic registered scans with known ground truth, drawn from a model:
//! `V = F(θ, Φ) + ε` with `α ~ N(0, I)` over all `K` modes, a few expression weights
//! `β_j ~ U(0, intensity)` (the rest zero), joint angles uniform inside a box clipped to the
//! limits, a uniform translation and Gaussian noise `ε ~ N(0, σ²)` per coordinate (σ given
//! in mm, the model is in cm). Scan `i` draws from its own ChaCha8 stream
//! `(seed, stream = i)`, so a scan does not depend on how many others are drawn or on the
//! thread count.

use facefit_model::forward::Theta;
use facefit_model::skeleton::{EYE_L, EYE_R, JAW, JOINT_NAMES, N_JOINTS, NECK};
use facefit_model::{Evaluator, FaceModel, PoseParams};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use std::collections::BTreeMap;

/// How scans are drawn.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SynthOptions {
    /// Base seed.
    pub seed: u64,
    /// Noise standard deviation per coordinate (mm).
    pub noise_mm: f64,
    /// Upper bound of each active expression weight.
    pub expression_intensity: f64,
    /// Number of active expressions per scan.
    pub active_expressions: usize,
    /// Neck angles uniform in `±neck_deg` per axis (degrees).
    pub neck_deg: f64,
    /// Jaw opening uniform in `[0, jaw_deg]` (degrees).
    pub jaw_deg: f64,
    /// Eye pitch and yaw uniform in `±eye_deg` (degrees).
    pub eye_deg: f64,
    /// Translation uniform in `±translation_cm` per axis.
    pub translation_cm: f64,
    /// No pose, expression, translation or noise (held-out identities).
    pub neutral: bool,
}

impl Default for SynthOptions {
    fn default() -> Self {
        SynthOptions {
            seed: 0,
            noise_mm: 0.5,
            expression_intensity: 0.3,
            active_expressions: 3,
            neck_deg: 10.0,
            jaw_deg: 3.0,
            eye_deg: 5.0,
            translation_cm: 1.0,
            neutral: false,
        }
    }
}

/// One synthetic scan: its ground-truth parameters and vertex positions (cm).
#[derive(Clone, Debug, PartialEq)]
pub struct SynthScan {
    /// Ground truth `θ`.
    pub params: PoseParams,
    /// `[V]` positions including noise.
    pub positions: Vec<[f64; 3]>,
}

/// Draws scan `index` (see the module docs).
pub fn synth_scan(
    model: &FaceModel,
    ev: &Evaluator<f64>,
    opts: &SynthOptions,
    index: u64,
) -> SynthScan {
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    rng.set_stream(index);
    let (k, e) = (model.n_identity(), model.n_expressions());
    let mut theta = Theta::<f64>::zeros(k, e);
    for a in theta.identity.iter_mut() {
        *a = rng.sample(StandardNormal);
    }
    if !opts.neutral {
        for _ in 0..opts.active_expressions.min(e) {
            let j = rng.random_range(0..e);
            theta.expression[j] = rng.random_range(0.0..=opts.expression_intensity.max(0.0));
        }
        let lim = &model.skeleton.limits;
        let mut draw =
            |rng: &mut ChaCha8Rng, joint: usize, axis: usize, lo_deg: f64, hi_deg: f64| {
                let [lo, hi] = lim[joint][axis];
                let x: f64 = if hi_deg > lo_deg {
                    rng.random_range(lo_deg.to_radians()..hi_deg.to_radians())
                } else {
                    lo_deg.to_radians()
                };
                theta.pose[joint][axis] = x.clamp(lo, hi);
            };
        for a in 0..3 {
            draw(&mut rng, NECK, a, -opts.neck_deg, opts.neck_deg);
        }
        draw(&mut rng, JAW, 0, 0.0, opts.jaw_deg);
        for eye in [EYE_L, EYE_R] {
            draw(&mut rng, eye, 0, -opts.eye_deg, opts.eye_deg);
            draw(&mut rng, eye, 1, -opts.eye_deg, opts.eye_deg);
        }
        let t = opts.translation_cm.max(0.0);
        for c in 0..3 {
            theta.translation[c] = if t > 0.0 {
                rng.random_range(-t..t)
            } else {
                0.0
            };
        }
    }
    let x = ev.pose(&theta);
    let sigma = if opts.neutral {
        0.0
    } else {
        opts.noise_mm / 10.0
    };
    let positions = x
        .chunks_exact(3)
        .map(|p| {
            std::array::from_fn(|c| {
                let n: f64 = if sigma > 0.0 {
                    rng.sample::<f64, _>(StandardNormal) * sigma
                } else {
                    0.0
                };
                p[c] + n
            })
        })
        .collect();
    let expression: BTreeMap<String, f64> = theta
        .expression
        .iter()
        .enumerate()
        .filter(|(_, w)| **w != 0.0)
        .map(|(j, &w)| (model.expression_names[j].clone(), w))
        .collect();
    let pose: BTreeMap<String, [f64; 3]> = (0..N_JOINTS)
        .map(|j| (JOINT_NAMES[j].to_string(), theta.pose[j]))
        .collect();
    SynthScan {
        params: PoseParams {
            identity: theta.identity,
            expression,
            pose,
            translation: theta.translation,
        },
        positions,
    }
}
