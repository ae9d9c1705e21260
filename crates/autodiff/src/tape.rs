//! The recording graph: an append-only tape of nodes addressed by index, and its
//! inference twin [`NoTape`].
//!
//! Every op pushes one node holding its value and, when some input needs a gradient, a
//! backward closure. Push order is a topological order, so [`Tape::backward`] is a single
//! reverse sweep: node `i` receives its full output gradient `∂L/∂y_i` before it runs,
//! and adds `(∂y_i/∂x)ᵀ ∂L/∂y_i` into each input `x`. Gradients of intermediate nodes are
//! dropped as soon as they are consumed; only those of [`Graph::param`] leaves are kept.
//!
//! A tape made with [`Tape::profiled`] also times every node, forward (the time since
//! the node before it was pushed, which is when its value was computed) and backward,
//! and names it by the op that recorded it ([`NodeTime`]): where a step's time goes, op
//! by op.

use std::time::Instant;

use faer::Accum;

use crate::{Graph, Tensor};

/// A handle to one node of a [`Tape`]: its index and shape `[rows, cols]`.
///
/// A `Var` is only meaningful on the tape that made it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Var {
    index: usize,
    rows: usize,
    cols: usize,
}

impl Var {
    /// Position of the node on its tape.
    pub fn index(&self) -> usize {
        self.index
    }

    /// `(rows, cols)` of the node's value.
    pub fn shape(&self) -> (usize, usize) {
        (self.rows, self.cols)
    }
}

/// The backward rule of one node: reads the output gradient from the context and adds
/// the input gradients into it.
pub type BackwardFn = Box<dyn Fn(&mut BackwardCtx<'_>) + Send + Sync>;

enum NodeKind {
    Param,
    Constant,
    /// `None` when no input needs a gradient: nothing to propagate.
    Op(Option<BackwardFn>),
}

struct Node {
    value: Tensor,
    kind: NodeKind,
    requires_grad: bool,
    /// The type name of the closure that made the backward rule (see [`op_name`]);
    /// `"param"` or `"constant"` for leaves.
    op: &'static str,
}

/// A reverse-mode tape. Create leaves with [`Graph::param`] / [`Graph::constant`], apply
/// ops through the [`Graph`] trait, then call [`Tape::backward`].
#[derive(Default)]
pub struct Tape {
    nodes: Vec<Node>,
    /// For a profiled tape: when the last node was pushed, and each node's forward
    /// time (ms).
    clock: Option<(Instant, Vec<f64>)>,
}

/// One node's share of a profiled forward and backward ([`Tape::backward_profiled`]).
#[derive(Clone, Debug, PartialEq)]
pub struct NodeTime {
    /// The op that recorded the node, as `module::function` (for example
    /// `dense::record_affine`), or `param` / `constant`.
    pub op: String,
    /// The node's `[rows, cols]`.
    pub shape: (usize, usize),
    /// Time from the previous node's push to this one's (ms): the computation of its
    /// value, and whatever the caller did in between; for the first node, the time since
    /// the tape was made.
    pub forward_ms: f64,
    /// Time of its backward rule (ms); zero when it had none or received no gradient.
    pub backward_ms: f64,
}

/// `module::function` of the op whose closure has type name `full`: the crate path, the
/// generic arguments and the trailing `{{closure}}`s dropped, for example
/// `facefit_autodiff::ops::dense::record_affine<facefit_autodiff::tape::Tape>::{{closure}}`
/// becomes `dense::record_affine`.
fn op_name(full: &str) -> String {
    let mut plain = String::with_capacity(full.len());
    let mut depth = 0usize;
    for ch in full.chars() {
        match ch {
            '<' => depth += 1,
            '>' => depth = depth.saturating_sub(1),
            c if depth == 0 => plain.push(c),
            _ => {}
        }
    }
    let parts: Vec<&str> = plain
        .split("::")
        .filter(|p| !p.is_empty() && *p != "{{closure}}")
        .collect();
    parts[parts.len().saturating_sub(2)..].join("::")
}

impl Tape {
    /// An empty tape.
    pub fn new() -> Self {
        Self::default()
    }

    /// An empty tape that times every node: read the times with
    /// [`Tape::backward_profiled`]. The clock starts now, so the first node's forward
    /// time is that of making its value.
    pub fn profiled() -> Self {
        Tape {
            nodes: Vec::new(),
            clock: Some((Instant::now(), Vec::new())),
        }
    }

    /// Number of nodes recorded.
    pub fn len(&self) -> usize {
        self.nodes.len()
    }

    /// Whether nothing has been recorded.
    pub fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }

    /// Gradients of the scalar `loss` (`[1, 1]`) with respect to every param it depends on.
    ///
    /// # Panics
    /// If `loss` is not `[1, 1]`.
    pub fn backward(&self, loss: Var) -> Grads {
        assert_eq!(
            loss.shape(),
            (1, 1),
            "Tape::backward: the loss must be [1, 1]"
        );
        self.backward_with(loss, Tensor::scalar(1.0))
    }

    /// Vector-Jacobian product: gradients of `⟨seed, out⟩` with respect to every param,
    /// for a `seed` of the same shape as `out`.
    ///
    /// # Panics
    /// If `seed`'s shape differs from `out`'s.
    pub fn backward_with(&self, out: Var, seed: Tensor) -> Grads {
        self.sweep(out, seed, None)
    }

    /// [`Tape::backward`] that also returns every node's op, shape and forward and
    /// backward times, in node order. Forward times are zero unless the tape was made
    /// with [`Tape::profiled`].
    ///
    /// # Panics
    /// If `loss` is not `[1, 1]`.
    pub fn backward_profiled(&self, loss: Var) -> (Grads, Vec<NodeTime>) {
        assert_eq!(
            loss.shape(),
            (1, 1),
            "Tape::backward_profiled: the loss must be [1, 1]"
        );
        let mut backward_ms = vec![0.0; self.nodes.len()];
        let grads = self.sweep(loss, Tensor::scalar(1.0), Some(&mut backward_ms));
        let forward = self.clock.as_ref().map(|(_, f)| f.as_slice());
        let times = self
            .nodes
            .iter()
            .zip(backward_ms)
            .enumerate()
            .map(|(i, (n, backward_ms))| NodeTime {
                op: op_name(n.op),
                shape: n.value.shape(),
                forward_ms: forward.and_then(|f| f.get(i)).copied().unwrap_or(0.0),
                backward_ms,
            })
            .collect();
        (grads, times)
    }

    /// The reverse sweep from `out` with output gradient `seed`, timing each backward
    /// rule into `times` when given.
    fn sweep(&self, out: Var, seed: Tensor, mut times: Option<&mut Vec<f64>>) -> Grads {
        assert_eq!(
            seed.shape(),
            out.shape(),
            "Tape::backward_with: seed shape differs from the output's"
        );
        let mut grads: Vec<Option<Tensor>> = vec![None; out.index + 1];
        grads[out.index] = Some(seed);
        for i in (0..=out.index).rev() {
            let Some(grad) = grads[i].take() else {
                continue;
            };
            match &self.nodes[i].kind {
                NodeKind::Param => grads[i] = Some(grad),
                NodeKind::Constant | NodeKind::Op(None) => {}
                NodeKind::Op(Some(backward)) => {
                    let mut ctx = BackwardCtx {
                        nodes: &self.nodes,
                        out: i,
                        grad_out: &grad,
                        grads: &mut grads,
                    };
                    let t0 = times.is_some().then(Instant::now);
                    backward(&mut ctx);
                    if let (Some(times), Some(t0)) = (times.as_deref_mut(), t0) {
                        times[i] = t0.elapsed().as_secs_f64() * 1e3;
                    }
                }
            }
        }
        Grads { grads }
    }

    fn push(
        &mut self,
        value: Tensor,
        kind: NodeKind,
        requires_grad: bool,
        op: &'static str,
    ) -> Var {
        if let Some((last, forward)) = &mut self.clock {
            let now = Instant::now();
            forward.push((now - *last).as_secs_f64() * 1e3);
            *last = now;
        }
        let (rows, cols) = value.shape();
        let index = self.nodes.len();
        self.nodes.push(Node {
            value,
            kind,
            requires_grad,
            op,
        });
        Var { index, rows, cols }
    }
}

impl Graph for Tape {
    type Var = Var;

    fn param(&mut self, value: Tensor) -> Var {
        self.push(value, NodeKind::Param, true, "param")
    }

    fn constant(&mut self, value: Tensor) -> Var {
        self.push(value, NodeKind::Constant, false, "constant")
    }

    fn value<'a>(&'a self, v: &'a Var) -> &'a Tensor {
        &self.nodes[v.index].value
    }

    fn wants_grad(&self, v: &Var) -> bool {
        self.nodes[v.index].requires_grad
    }

    fn record<F>(&mut self, value: Tensor, inputs: &[&Var], backward: F) -> Var
    where
        F: FnOnce(&[Var]) -> BackwardFn,
    {
        let requires_grad = inputs.iter().any(|v| self.nodes[v.index].requires_grad);
        let backward = if requires_grad {
            let vars: Vec<Var> = inputs.iter().map(|v| **v).collect();
            Some(backward(&vars))
        } else {
            None
        };
        self.push(
            value,
            NodeKind::Op(backward),
            requires_grad,
            std::any::type_name::<F>(),
        )
    }
}

/// What a backward closure sees: values of all earlier nodes, its own output and output
/// gradient, and the gradient buffers of its inputs.
pub struct BackwardCtx<'a> {
    nodes: &'a [Node],
    out: usize,
    grad_out: &'a Tensor,
    grads: &'a mut [Option<Tensor>],
}

impl<'a> BackwardCtx<'a> {
    /// Value of an input node.
    pub fn value(&self, v: Var) -> &'a Tensor {
        &self.nodes[v.index].value
    }

    /// Value of the node being differentiated.
    pub fn output(&self) -> &'a Tensor {
        &self.nodes[self.out].value
    }

    /// `∂L/∂y` for this node's output `y` (same shape as `y`).
    pub fn grad_output(&self) -> &'a Tensor {
        self.grad_out
    }

    /// Whether `v` leads to a param, i.e. whether its gradient is worth computing.
    pub fn wants(&self, v: Var) -> bool {
        self.nodes[v.index].requires_grad
    }

    /// Whether `v` has received a gradient yet in this sweep.
    pub fn has_grad(&self, v: Var) -> bool {
        self.grads[v.index].is_some()
    }

    /// The gradient buffer of `v`, allocated as zeros on first use, with the accumulation
    /// mode a kernel may use: [`Accum::Replace`] for a fresh buffer, [`Accum::Add`] after.
    pub fn grad_mut(&mut self, v: Var) -> (&mut Tensor, Accum) {
        debug_assert!(v.index < self.out, "gradient flows only to earlier nodes");
        let slot = &mut self.grads[v.index];
        let accum = if slot.is_some() {
            Accum::Add
        } else {
            Accum::Replace
        };
        let grad = slot.get_or_insert_with(|| Tensor::zeros(v.rows, v.cols));
        (grad, accum)
    }

    /// Adds `g` into `v`'s gradient; the first contribution is moved in without a copy.
    pub fn accumulate(&mut self, v: Var, g: Tensor) {
        debug_assert!(v.index < self.out, "gradient flows only to earlier nodes");
        assert_eq!(
            g.shape(),
            v.shape(),
            "backward produced a gradient of the wrong shape"
        );
        match &mut self.grads[v.index] {
            Some(existing) => existing.add_assign(&g),
            slot @ None => *slot = Some(g),
        }
    }
}

/// Gradients from one backward sweep, read with [`Grads::wrt`].
pub struct Grads {
    grads: Vec<Option<Tensor>>,
}

impl Grads {
    /// `∂L/∂x` for a param `x` (same shape as `x`), or `None` when the loss does not
    /// depend on `x`.
    pub fn wrt(&self, x: Var) -> Option<&Tensor> {
        self.grads.get(x.index).and_then(Option::as_ref)
    }

    /// Moves `∂L/∂x` out (see [`Grads::wrt`]).
    pub fn take(&mut self, x: Var) -> Option<Tensor> {
        self.grads.get_mut(x.index).and_then(Option::take)
    }
}

/// The inference graph: ops compute values and record nothing. Its `Var` is the value
/// itself, so intermediates are freed as soon as the caller drops them.
#[derive(Clone, Copy, Debug, Default)]
pub struct NoTape;

impl Graph for NoTape {
    type Var = Tensor;

    fn param(&mut self, value: Tensor) -> Tensor {
        value
    }

    fn constant(&mut self, value: Tensor) -> Tensor {
        value
    }

    fn value<'a>(&'a self, v: &'a Tensor) -> &'a Tensor {
        v
    }

    fn wants_grad(&self, _: &Tensor) -> bool {
        false
    }

    fn record<F>(&mut self, value: Tensor, _inputs: &[&Tensor], _backward: F) -> Tensor
    where
        F: FnOnce(&[Var]) -> BackwardFn,
    {
        value
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn op_names_drop_the_crate_path_generics_and_closures() {
        let full = "facefit_autodiff::ops::dense::record_affine<facefit_autodiff::tape::Tape>\
                    ::{{closure}}::{{closure}}";
        assert_eq!(op_name(full), "dense::record_affine");
        assert_eq!(op_name("a::b<c::d<e>>::f::{{closure}}"), "b::f");
        assert_eq!(op_name("param"), "param");
    }

    /// A profiled tape names each node's op and charges the time spent before a push to
    /// that node, and a backward rule's time to its node; its gradients are those of
    /// [`Tape::backward`].
    #[test]
    fn a_profiled_tape_times_each_node_forward_and_backward() {
        const PAUSE: Duration = Duration::from_millis(60);
        let mut t = Tape::profiled();
        let a = t.param(Tensor::from_vec(2, 1, vec![1.0, 2.0]));
        std::thread::sleep(PAUSE);
        let b = t.square(&a);
        let slow = |x: f64| {
            std::thread::sleep(PAUSE);
            3.0 * x
        };
        let c = t.map(&b, |x| 3.0 * x, move |x| slow(x) / x);
        let l = t.sum(&c);
        let (grads, times) = t.backward_profiled(l);
        let ops: Vec<&str> = times.iter().map(|n| n.op.as_str()).collect();
        assert_eq!(
            ops,
            [
                "param",
                "elementwise::square",
                "elementwise::map_with",
                "reduce::sum"
            ]
        );
        assert_eq!(times[1].shape, (2, 1));
        let pause = PAUSE.as_secs_f64() * 1e3;
        assert!(times[1].forward_ms >= pause, "{:?}", times[1]);
        assert!(times[3].forward_ms < pause, "{:?}", times[3]);
        // The map's derivative sleeps once per entry.
        assert!(times[2].backward_ms >= 2.0 * pause, "{:?}", times[2]);
        assert!(times[1].backward_ms < pause, "{:?}", times[1]);
        assert_eq!(times[0].backward_ms, 0.0, "a param has no backward rule");
        let plain = t.backward(l);
        assert_eq!(grads.wrt(a), plain.wrt(a));
        assert_eq!(grads.wrt(a).unwrap().as_slice(), &[6.0, 12.0]);
    }

    #[test]
    fn an_unprofiled_tape_reports_no_forward_time() {
        let mut t = Tape::new();
        let a = t.param(Tensor::from_vec(1, 1, vec![2.0]));
        let l = t.sum_squares(&a);
        let (_, times) = t.backward_profiled(l);
        assert!(times.iter().all(|n| n.forward_ms == 0.0), "{times:?}");
        assert_eq!(times.len(), 2);
    }
}
