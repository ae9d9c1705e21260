//! Reverse-mode automatic differentiation over whole dense and sparse arrays.
//!
//! A [`Tape`] records one node per array op (a GEMM, a sparse product, a batched 3×3
//! rotation), so a model's loss is dozens of nodes, not millions. Nodes are addressed by
//! index and pushed in topological order, so [`Tape::backward`] is one reverse sweep;
//! gradients are read with [`Grads::wrt`]. The same ops run on [`NoTape`], which records
//! nothing, through the [`Graph`] trait.
//!
//! Values are [`Tensor`]s: `f64`, column-major `[rows, cols]`. Points use the layout
//! `[3M, N]` (point `p`'s xyz at rows `3p..3p + 3`, one column per sample). Rotations,
//! transforms and the Euler convention are stated once, in [`ops::rigid`].
//!
//! ```
//! use facefit_autodiff::{Graph, Tape, Tensor};
//!
//! let mut tape = Tape::new();
//! let a = tape.param(Tensor::from_vec(2, 1, vec![1.0, 2.0]));
//! let loss = tape.sum_squares(&a); // 1² + 2²
//! let grads = tape.backward(loss);
//! assert_eq!(grads.wrt(a).unwrap().as_slice(), &[2.0, 4.0]);
//! ```
//!
//! This crate knows nothing of faces or meshes.

pub mod alloc;
pub mod gradcheck;
mod graph;
pub mod lanes;
pub mod ops;
mod tape;
mod tensor;

pub use graph::Graph;
pub use ops::block_rows::BlockRows;
pub use ops::sparse::{SparseError, SparseMatrix};
pub use tape::{BackwardCtx, BackwardFn, Grads, NoTape, NodeTime, Tape, Var};
pub use tensor::{ColumnWriter, Tensor};
