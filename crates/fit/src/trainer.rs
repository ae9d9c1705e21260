//! The optimisation loop: one full-batch tape per iteration (forward, backward), Adam per
//! parameter group with the scheduled learning rate, stopping on the iteration limit or
//! when the loss's relative decrease over `patience` iterations falls below `tolerance`.
//! The whole state (parameters, Adam moments, iteration, loss history) round-trips
//! through [`Trainer::checkpoint`] / [`Trainer::restore`], so a resumed run ends where an
//! uninterrupted one would; the checkpoint also holds the recipe the run was trained with
//! ([`checkpoint_config`]), for the resumed run to take up again, and what it was trained
//! on ([`TrainingData`], [`checkpoint_data`]), for the resumed run to check its scans
//! against.

use crate::adam::AdamState;
use crate::problem::{Basis, GROUP_NAMES, Params, Problem, Vars, loss};
use crate::{FitError, TrainConfig};
use facefit_autodiff::{Graph, NoTape, Tape, Tensor};
use rayon::prelude::*;
use std::time::Instant;

/// What one iteration measured.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StepReport {
    /// Iteration index (0-based) of the step just taken.
    pub iteration: usize,
    /// Total loss before the update.
    pub loss: f64,
    /// Each weighted term before the update.
    pub terms: Vec<(String, f64)>,
    /// Learning-rate factor of the schedule.
    pub lr_factor: f64,
    /// Wall-clock seconds of the step.
    pub seconds: f64,
}

/// What a run was trained on, recorded in its checkpoint: a resumed run must have the
/// same scans in the same order (each scan's parameters are columns of the state), and
/// takes the vertex term's region from here unless its caller names another.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainingData {
    /// Each scan's file name, in training order (one per column).
    pub scans: Vec<String>,
    /// Each scan's [`scan_fingerprint`], as 16 hex digits.
    pub fingerprints: Vec<String>,
    /// The vertex term's region; `None` for every vertex.
    pub data_region: Option<String>,
    /// [`model_fingerprint`] of the base model, as 16 hex digits (absent in checkpoints
    /// written before it was recorded).
    #[serde(default)]
    pub model: Option<String>,
}

impl TrainingData {
    /// The record of scans `points` (`[N][V]`, cm) read from files `names`, fitted with
    /// base model `model`.
    pub fn new(
        names: Vec<String>,
        points: &[Vec<[f64; 3]>],
        data_region: Option<String>,
        model: &facefit_model::FaceModel,
    ) -> Self {
        TrainingData {
            scans: names,
            fingerprints: points
                .iter()
                .map(|p| format!("{:016x}", scan_fingerprint(p)))
                .collect(),
            data_region,
            model: Some(format!("{:016x}", model_fingerprint(model))),
        }
    }

    /// `Ok` if `other` was made with the same base model as `self` (or either does not
    /// record one); otherwise what differs, for an error message.
    pub fn same_model(&self, other: &TrainingData) -> Result<(), String> {
        match (&self.model, &other.model) {
            (Some(a), Some(b)) if a != b => Err(format!(
                "the base model's template, expressions or skin weights differ from those the run was trained with (fingerprint {b}, the run's {a})"
            )),
            _ => Ok(()),
        }
    }

    /// `Ok` if `other` holds the same scans in the same order as `self`; otherwise what
    /// differs first (the count, a name, or a scan's coordinates), for an error message.
    /// The regions are not compared: a caller may choose another.
    pub fn same_scans(&self, other: &TrainingData) -> Result<(), String> {
        if self.scans.len() != other.scans.len() {
            return Err(format!(
                "{} scans, where the run was trained on {}",
                other.scans.len(),
                self.scans.len()
            ));
        }
        for (i, (a, b)) in self.scans.iter().zip(&other.scans).enumerate() {
            if a != b {
                return Err(format!("scan {i} is {b}, where the run was trained on {a}"));
            }
        }
        for (i, (a, b)) in self
            .fingerprints
            .iter()
            .zip(&other.fingerprints)
            .enumerate()
        {
            if a != b {
                return Err(format!(
                    "{}'s coordinates differ from those the run was trained on",
                    other.scans[i]
                ));
            }
        }
        Ok(())
    }
}

/// A 64-bit fingerprint of a scan's coordinates: FNV-1a over the bits of its `f64`
/// values, taken a word at a time in point order. Equal coordinates give equal
/// fingerprints whatever file format held them.
pub fn scan_fingerprint(points: &[[f64; 3]]) -> u64 {
    points.iter().flatten().fold(0xcbf2_9ce4_8422_2325, |h, x| {
        (h ^ x.to_bits()).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// A 64-bit fingerprint of what the trainer takes from a base model and does not learn:
/// its template, expression basis and skin weights (FNV-1a over their `f64` bits, as
/// [`scan_fingerprint`]).
pub fn model_fingerprint(model: &facefit_model::FaceModel) -> u64 {
    let step = |h: u64, x: f64| (h ^ x.to_bits()).wrapping_mul(0x0000_0100_0000_01b3);
    let mut h = model
        .template
        .iter()
        .flatten()
        .fold(0xcbf2_9ce4_8422_2325, |h, x| step(h, *x));
    let psi = &model.expression_basis;
    for j in 0..psi.ncols() {
        for i in 0..psi.nrows() {
            h = step(h, psi[(i, j)]);
        }
    }
    model
        .skin_weights
        .iter()
        .flatten()
        .fold(h, |h, x| step(h, *x))
}

/// Trainer state: problem, recipe, parameters and optimiser moments.
pub struct Trainer {
    /// The constants.
    pub problem: Problem,
    /// The recipe.
    pub config: TrainConfig,
    /// Current parameters.
    pub params: Params,
    /// Adam moments per group.
    pub adam: Vec<AdamState>,
    /// Number of iterations taken.
    pub iteration: usize,
    /// Loss per iteration taken.
    pub history: Vec<f64>,
    /// Whether `Φ` is learned.
    pub basis: Basis,
    /// What the run is trained on, written into its checkpoints where known.
    pub data: Option<TrainingData>,
}

impl Trainer {
    /// A trainer starting at `params`; the problem's dense products follow
    /// `config.products` and `config.expression_floor`.
    pub fn new(mut problem: Problem, config: TrainConfig, params: Params, basis: Basis) -> Self {
        problem.products = config.products;
        problem.set_expression_floor(config.expression_floor);
        let adam = params
            .groups()
            .iter()
            .map(|t| AdamState::new(t.rows(), t.cols()))
            .collect();
        Trainer {
            problem,
            config,
            params,
            adam,
            iteration: 0,
            history: Vec::new(),
            basis,
            data: None,
        }
    }

    /// Whether the run is over (iteration limit or converged).
    pub fn done(&self) -> bool {
        if self.iteration >= self.config.max_iters {
            return true;
        }
        let p = self.config.patience;
        if p > 0 && self.history.len() > p {
            let (old, new) = (
                self.history[self.history.len() - 1 - p],
                self.history[self.history.len() - 1],
            );
            return (old - new) / old.abs().max(1e-300) < self.config.tolerance;
        }
        false
    }

    /// Evaluates every term at the current parameters, without gradients.
    pub fn evaluate(&self) -> Vec<(String, f64)> {
        let mut g = NoTape;
        let v = Vars::on(&mut g, &self.params, self.basis);
        let l = loss(&mut g, &self.problem, &v, &self.config.weights, self.basis);
        let mut out: Vec<(String, f64)> = l
            .terms
            .iter()
            .map(|(n, x)| (n.to_string(), x.item()))
            .collect();
        out.push(("total".into(), l.total.item()));
        out
    }

    /// Posed meshes `F(θ, Φ)` at the current parameters, `[3V, N]`.
    pub fn posed(&self) -> Tensor {
        let mut g = NoTape;
        let v = Vars::on(&mut g, &self.params, self.basis);
        crate::problem::forward(&mut g, &self.problem, &v).posed
    }

    /// One iteration. A non-finite loss leaves the parameters untouched and returns
    /// [`FitError::NonFinite`].
    pub fn step(&mut self) -> Result<StepReport, FitError> {
        let start = Instant::now();
        let mut tape = Tape::new();
        let v = Vars::on(&mut tape, &self.params, self.basis);
        let l = loss(
            &mut tape,
            &self.problem,
            &v,
            &self.config.weights,
            self.basis,
        );
        let terms: Vec<(String, f64)> = l
            .terms
            .iter()
            .map(|(n, x)| (n.to_string(), tape.value(x).item()))
            .collect();
        let total = tape.value(&l.total).item();
        if !total.is_finite() {
            let term = terms
                .iter()
                .find(|t| !t.1.is_finite())
                .map_or("total".to_string(), |t| t.0.clone());
            return Err(FitError::NonFinite {
                iteration: self.iteration,
                term,
            });
        }
        let grads = tape.backward(l.total);
        // The tape shares Φ's storage: dropping it first lets Adam update Φ in place
        // instead of copying it on the first write.
        drop(l);
        drop(tape);
        let handles = v.groups();
        let lrs = &self.config.learning_rates;
        let base = [
            lrs.basis,
            lrs.identity,
            lrs.expression,
            lrs.pose,
            lrs.translation,
        ];
        let factor = self.config.lr_factor(self.iteration);
        let cfg = self.config.adam;
        // Every gradient is checked before any group moves, so a non-finite one leaves
        // the parameters untouched.
        if handles
            .iter()
            .filter_map(|h| grads.wrt(**h))
            .any(|g| !all_finite(g.as_slice()))
        {
            return Err(FitError::NonFinite {
                iteration: self.iteration,
                term: "gradient".into(),
            });
        }
        for (((x, h), state), lr) in self
            .params
            .groups_mut()
            .into_iter()
            .zip(handles)
            .zip(&mut self.adam)
            .zip(base)
        {
            if let Some(g) = grads.wrt(*h) {
                state.step(&cfg, lr * factor, x, g);
            }
        }
        drop(grads);
        let report = StepReport {
            iteration: self.iteration,
            loss: total,
            terms,
            lr_factor: factor,
            seconds: start.elapsed().as_secs_f64(),
        };
        self.iteration += 1;
        self.history.push(total);
        Ok(report)
    }

    /// The full state as bytes: a JSON header line then little-endian `f64` arrays.
    pub fn checkpoint(&self) -> Vec<u8> {
        let mut out = Vec::new();
        self.write_checkpoint(&mut out)
            .expect("writing into memory cannot fail");
        out
    }

    /// Writes [`Trainer::checkpoint`]'s bytes to `w` as it goes, without holding them (the
    /// basis and its moments are about 100 MB for ICT's 101-scan problem).
    pub fn write_checkpoint(&self, w: &mut impl std::io::Write) -> std::io::Result<()> {
        let mut arrays: Vec<(String, &Tensor)> = Vec::new();
        for (name, t) in GROUP_NAMES.iter().zip(self.params.groups()) {
            arrays.push((name.to_string(), t));
        }
        for (name, s) in GROUP_NAMES.iter().zip(&self.adam) {
            arrays.push((format!("{name}.m"), &s.m));
            arrays.push((format!("{name}.v"), &s.v));
        }
        let mut header = serde_json::json!({
            "format": "facefit-checkpoint",
            "version": 1,
            "config": self.config,
            "iteration": self.iteration,
            "history": self.history,
            "adam_t": self.adam.iter().map(|s| s.t).collect::<Vec<_>>(),
            "arrays": arrays.iter().map(|(n, t)| (n.clone(), [t.rows(), t.cols()])).collect::<Vec<_>>(),
        });
        if let Some(d) = &self.data {
            header["data"] = serde_json::to_value(d).expect("training data serialises");
        }
        serde_json::to_writer(&mut *w, &header)?;
        w.write_all(b"\n")?;
        let mut chunk = Vec::with_capacity(8 << 10);
        for (_, t) in &arrays {
            for xs in t.as_slice().chunks(1 << 10) {
                chunk.clear();
                for x in xs {
                    chunk.extend_from_slice(&x.to_le_bytes());
                }
                w.write_all(&chunk)?;
            }
        }
        Ok(())
    }

    /// Restores a [`Trainer::checkpoint`]; `path` names it in errors. The file is checked
    /// whole first ([`check_checkpoint`]'s checks), then against the problem's shapes. The
    /// recipe is the trainer's own: [`checkpoint_config`] reads the one the checkpoint was
    /// written with.
    pub fn restore(&mut self, bytes: &[u8], path: &std::path::Path) -> Result<(), FitError> {
        let layout = read_layout(bytes, path)?;
        for (i, x) in self.params.groups().iter().enumerate() {
            let (name, [r, c], _) = &layout.arrays[i];
            if x.shape() != (*r, *c) {
                return Err(FitError::Checkpoint {
                    path: path.into(),
                    message: format!(
                        "{name}: shape [{r}, {c}], the problem needs [{}, {}]",
                        x.rows(),
                        x.cols()
                    ),
                });
            }
        }
        let mut it = layout.arrays.iter().map(|(_, [r, c], range)| {
            let data = bytes[range.clone()]
                .chunks_exact(8)
                .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")))
                .collect();
            Tensor::from_vec(*r, *c, data)
        });
        for x in self.params.groups_mut() {
            *x = it.next().expect("15 arrays");
        }
        for (s, t) in self.adam.iter_mut().zip(&layout.adam_t) {
            s.m = it.next().expect("15 arrays");
            s.v = it.next().expect("15 arrays");
            s.t = *t;
        }
        self.iteration = layout.iteration;
        self.history = layout.history;
        Ok(())
    }
}

/// The checkpoint format's version this reader reads (`data_schema/checkpoint.md`).
pub const CHECKPOINT_VERSION: u64 = 1;

/// A checkpoint's header and where each array lies, checked against each other.
struct Layout {
    header: serde_json::Value,
    iteration: usize,
    history: Vec<f64>,
    adam_t: Vec<u64>,
    /// Each array's name, shape and byte range in the file, in the order of
    /// [`array_names`].
    arrays: Vec<(String, [usize; 2], std::ops::Range<usize>)>,
}

/// The 15 arrays of a checkpoint in file order: the five groups, then each group's Adam
/// moments.
fn array_names() -> Vec<String> {
    let mut names: Vec<String> = GROUP_NAMES.iter().map(|n| n.to_string()).collect();
    for n in GROUP_NAMES {
        names.push(format!("{n}.m"));
        names.push(format!("{n}.v"));
    }
    names
}

/// One header field as `T`; the error names the field and what was expected.
fn header_field<T: serde::de::DeserializeOwned>(
    header: &serde_json::Value,
    key: &str,
    what: &str,
) -> Result<T, String> {
    match header.get(key) {
        None => Err(format!("{key}: missing (expected {what})")),
        Some(v) => {
            serde_json::from_value(v.clone()).map_err(|e| format!("{key}: expected {what} ({e})"))
        }
    }
}

/// Reads a checkpoint's header and checks the whole file against it: the format and
/// version, `iteration` against the `history` (one loss per iteration taken), `adam_t`
/// (one step count per group, none past the iteration), the 15 arrays by name and shape
/// (the groups agreeing in `K` and `N`, each moment the shape of its group), the file's
/// length (no byte missing, none after the last array), and every array value finite,
/// second moments `≥ 0`. Each error names the field.
fn read_layout(bytes: &[u8], path: &std::path::Path) -> Result<Layout, FitError> {
    let bad = |message: String| FitError::Checkpoint {
        path: path.into(),
        message,
    };
    let nl = bytes
        .iter()
        .position(|&b| b == b'\n')
        .ok_or_else(|| bad("no header line (a facefit checkpoint starts with one)".into()))?;
    let header: serde_json::Value =
        serde_json::from_slice(&bytes[..nl]).map_err(|e| bad(format!("header: {e}")))?;
    if header["format"] != "facefit-checkpoint" {
        return Err(bad(format!(
            "format {}: not a facefit checkpoint (expected \"facefit-checkpoint\")",
            header["format"]
        )));
    }
    if header["version"].as_u64() != Some(CHECKPOINT_VERSION) {
        return Err(bad(format!(
            "version {}: this reader reads version {CHECKPOINT_VERSION}",
            header["version"]
        )));
    }
    let iteration: usize =
        header_field(&header, "iteration", "the number of iterations taken").map_err(bad)?;
    let history: Vec<f64> =
        header_field(&header, "history", "a list of losses, one per iteration").map_err(bad)?;
    if history.len() != iteration {
        return Err(bad(format!(
            "history: {} losses for iteration {iteration} (one per iteration taken)",
            history.len()
        )));
    }
    let adam_t: Vec<u64> =
        header_field(&header, "adam_t", "a list of Adam step counts").map_err(bad)?;
    if adam_t.len() != GROUP_NAMES.len() {
        return Err(bad(format!(
            "adam_t: {} entries, expected {} (one per parameter group: {})",
            adam_t.len(),
            GROUP_NAMES.len(),
            GROUP_NAMES.join(", ")
        )));
    }
    if let Some((g, t)) = adam_t
        .iter()
        .enumerate()
        .find(|(_, t)| **t > iteration as u64)
    {
        return Err(bad(format!(
            "adam_t: {} has taken {t} steps, past iteration {iteration}",
            GROUP_NAMES[g]
        )));
    }
    let shapes: Vec<(String, [usize; 2])> =
        header_field(&header, "arrays", "a list of [name, [rows, cols]]").map_err(bad)?;
    let names = array_names();
    if shapes.len() != names.len() {
        return Err(bad(format!(
            "arrays: {} entries, expected {} ({})",
            shapes.len(),
            names.len(),
            names.join(", ")
        )));
    }
    for (i, ((name, _), want)) in shapes.iter().zip(&names).enumerate() {
        if name != want {
            return Err(bad(format!("arrays[{i}]: {name}, expected {want}")));
        }
    }
    // The groups' shapes: basis [3V, K], identity [K, N], expression [E, N], pose [12, N],
    // translation [3, N]; each moment the shape of its group.
    let [basis, identity, expression, pose, translation]: [[usize; 2]; 5] =
        std::array::from_fn(|g| shapes[g].1);
    let n = identity[1];
    let agree = [
        (0, basis[0] % 3 == 0, "3V rows (x, y, z per vertex)"),
        (1, identity[0] == basis[1], "K rows, as basis has columns"),
        (2, expression[1] == n, "N columns, as identity has"),
        (3, pose == [crate::problem::N_POSE, n], "[12, N]"),
        (4, translation == [3, n], "[3, N]"),
    ];
    if let Some((g, _, want)) = agree.iter().find(|a| !a.1) {
        let [r, c] = shapes[*g].1;
        return Err(bad(format!(
            "arrays: {} has shape [{r}, {c}], expected {want}",
            GROUP_NAMES[*g]
        )));
    }
    for (g, group) in GROUP_NAMES.iter().enumerate() {
        for m in 0..2 {
            let (name, [r, c]) = &shapes[GROUP_NAMES.len() + 2 * g + m];
            let [gr, gc] = shapes[g].1;
            if [*r, *c] != [gr, gc] {
                return Err(bad(format!(
                    "arrays: {name} has shape [{r}, {c}], {group} has [{gr}, {gc}]"
                )));
            }
        }
    }
    let mut off = nl + 1;
    let mut arrays = Vec::with_capacity(shapes.len());
    for (name, [r, c]) in shapes {
        let len = r
            .checked_mul(c)
            .and_then(|x| x.checked_mul(8))
            .ok_or_else(|| bad(format!("{name}: shape [{r}, {c}] is too large")))?;
        let end = off
            .checked_add(len)
            .filter(|e| *e <= bytes.len())
            .ok_or_else(|| {
                bad(format!(
                    "{name}: truncated ({len} bytes from offset {off}, the file has {})",
                    bytes.len()
                ))
            })?;
        arrays.push((name, [r, c], off..end));
        off = end;
    }
    if off != bytes.len() {
        return Err(bad(format!(
            "{} bytes after the last array ({}), expected none",
            bytes.len() - off,
            arrays.last().map_or("", |a| a.0.as_str())
        )));
    }
    for (name, [r, _], range) in &arrays {
        let second = name.ends_with(".v");
        let found = bytes[range.clone()]
            .chunks_exact(8)
            .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")))
            .enumerate()
            .find(|(_, x)| !x.is_finite() || (second && *x < 0.0));
        if let Some((i, x)) = found {
            let rows = (*r).max(1);
            let at = format!("row {}, column {}", i % rows, i / rows);
            return Err(bad(if x.is_finite() {
                format!("{name}: {x} at {at}; second moments are ≥ 0")
            } else {
                format!("{name}: {x} at {at}; a checkpoint holds finite values only")
            }));
        }
    }
    Ok(Layout {
        header,
        iteration,
        history,
        adam_t,
        arrays,
    })
}

/// Checks a [`Trainer::checkpoint`] whole, as [`Trainer::restore`] does before it reads
/// it but without a problem to match it against: for a caller to refuse a bad checkpoint
/// before other work. Returns the iteration it holds; `path` names it in errors.
pub fn check_checkpoint(bytes: &[u8], path: &std::path::Path) -> Result<usize, FitError> {
    read_layout(bytes, path).map(|l| l.iteration)
}

/// The recipe a [`Trainer::checkpoint`] was written with (after any override of the
/// caller's, such as `max_iters`), or `None` for a checkpoint that does not record it;
/// `path` names the checkpoint in errors.
pub fn checkpoint_config(
    bytes: &[u8],
    path: &std::path::Path,
) -> Result<Option<TrainConfig>, FitError> {
    let header = read_layout(bytes, path)?.header;
    let bad = |message: String| FitError::Checkpoint {
        path: path.into(),
        message: format!("config: {message}"),
    };
    match header.get("config") {
        None => Ok(None),
        Some(c) => {
            let config: TrainConfig =
                serde_json::from_value(c.clone()).map_err(|e| bad(e.to_string()))?;
            config.validate().map_err(bad)?;
            Ok(Some(config))
        }
    }
}

/// What a [`Trainer::checkpoint`] records its run was trained on ([`Trainer::data`]), or
/// `None` for a checkpoint that does not record it; `path` names the checkpoint in errors.
pub fn checkpoint_data(
    bytes: &[u8],
    path: &std::path::Path,
) -> Result<Option<TrainingData>, FitError> {
    let header = read_layout(bytes, path)?.header;
    match header.get("data") {
        None => Ok(None),
        Some(d) => {
            let data: TrainingData =
                serde_json::from_value(d.clone()).map_err(|e| FitError::Checkpoint {
                    path: path.into(),
                    message: format!("data: {e}"),
                })?;
            if data.fingerprints.len() != data.scans.len() {
                return Err(FitError::Checkpoint {
                    path: path.into(),
                    message: format!(
                        "data: {} fingerprints for {} scans",
                        data.fingerprints.len(),
                        data.scans.len()
                    ),
                });
            }
            Ok(Some(data))
        }
    }
}

/// The value of a graph handle on the tape (for callers that keep their own tapes).
pub fn value_of<G: Graph>(g: &G, v: &G::Var) -> f64 {
    g.value(v).item()
}

/// Whether every element of `x` is finite. Per chunk, `Σ x·0` is zero unless some `x` is
/// infinite or NaN; summed in eight lanes it runs at the rate memory gives, where a test
/// per element with an early exit (`any`) ran at a third of it.
fn all_finite(x: &[f64]) -> bool {
    x.par_chunks(1 << 14).all(|c| {
        let mut acc = [0.0f64; 8];
        let mut parts = c.chunks_exact(8);
        for p in &mut parts {
            for (a, v) in acc.iter_mut().zip(p) {
                *a += v * 0.0;
            }
        }
        let tail: f64 = parts.remainder().iter().map(|v| v * 0.0).sum();
        acc.iter().sum::<f64>() + tail == 0.0
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Finite values of every size pass; one infinity or NaN anywhere (in a chunk's
    /// eight-lane body or its tail, in the first chunk or a later one) fails.
    #[test]
    fn all_finite_finds_any_non_finite_value() {
        let n = 3 * (1 << 14) + 13;
        let x: Vec<f64> = (0..n)
            .map(|i| match i % 4 {
                0 => f64::MAX,
                1 => -f64::MIN_POSITIVE / 8.0,
                2 => (i as f64).sin(),
                _ => 0.0,
            })
            .collect();
        assert!(all_finite(&x));
        assert!(all_finite(&[]));
        for at in [0, 7, 8, (1 << 14) - 1, 1 << 14, 2 * (1 << 14) + 5, n - 1] {
            for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
                let mut y = x.clone();
                y[at] = bad;
                assert!(!all_finite(&y), "{bad} at {at}");
            }
        }
    }
}
