//! The recording graph: an append-only tape of nodes addressed by index, and its
//! inference twin [`NoTape`].
//!
//! Every op pushes one node holding its value and, when some input needs a gradient, a
//! backward closure. Push order is a topological order, so [`Tape::backward`] is a single
//! reverse sweep: node `i` receives its full output gradient `∂L/∂y_i` before it runs,
//! and adds `(∂y_i/∂x)ᵀ ∂L/∂y_i` into each input `x`. Gradients of intermediate nodes are
//! dropped as soon as they are consumed; only those of [`Graph::param`] leaves are kept.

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
}

/// A reverse-mode tape. Create leaves with [`Graph::param`] / [`Graph::constant`], apply
/// ops through the [`Graph`] trait, then call [`Tape::backward`].
#[derive(Default)]
pub struct Tape {
    nodes: Vec<Node>,
}

impl Tape {
    /// An empty tape.
    pub fn new() -> Self {
        Self::default()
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
                    backward(&mut ctx);
                }
            }
        }
        Grads { grads }
    }

    fn push(&mut self, value: Tensor, kind: NodeKind, requires_grad: bool) -> Var {
        let (rows, cols) = value.shape();
        let index = self.nodes.len();
        self.nodes.push(Node {
            value,
            kind,
            requires_grad,
        });
        Var { index, rows, cols }
    }
}

impl Graph for Tape {
    type Var = Var;

    fn param(&mut self, value: Tensor) -> Var {
        self.push(value, NodeKind::Param, true)
    }

    fn constant(&mut self, value: Tensor) -> Var {
        self.push(value, NodeKind::Constant, false)
    }

    fn value<'a>(&'a self, v: &'a Var) -> &'a Tensor {
        &self.nodes[v.index].value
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
        self.push(value, NodeKind::Op(backward), requires_grad)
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

    fn record<F>(&mut self, value: Tensor, _inputs: &[&Tensor], _backward: F) -> Tensor
    where
        F: FnOnce(&[Var]) -> BackwardFn,
    {
        value
    }
}
