//! Polygon meshes with a fixed topology, as registered face scans and face models use them.
//!
//! A [`Mesh`] holds vertex positions (`[V, 3]`, the unit of the file, centimetres for the
//! ICT data), a polygon face list of mixed quads and triangles ([`Topology`]), optional
//! per-corner texture coordinates and material groups. The vertex order is the identity of
//! a vertex: every reader and writer here keeps it exactly.

mod error;
mod subdiv;
mod topology;

pub use error::MeshError;
pub use subdiv::{SubdivFeatures, Subdivider, subdivide};
pub use topology::{MaterialGroup, Topology};

/// A polygon mesh: positions plus a shared [`Topology`].
#[derive(Clone, Debug, PartialEq)]
pub struct Mesh {
    /// Vertex positions, `[V]` of `[x, y, z]`, in the unit of the source (centimetres for ICT).
    pub positions: Vec<[f64; 3]>,
    /// Faces, UVs and material groups.
    pub topology: Topology,
}

impl Mesh {
    /// Number of vertices `V`.
    pub fn n_vertices(&self) -> usize {
        self.positions.len()
    }
}
