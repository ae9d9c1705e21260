//! Unique undirected edges of a polygon mesh, with the number of faces on each edge.
//!
//! Face `(v_0, …, v_{n-1})` has the edges `{v_k, v_{(k+1) mod n}}`. Each edge is stored once
//! as `[a, b]` with `a < b`, and the list is sorted lexicographically, so an edge can be
//! found by binary search. An edge with one face is a boundary edge; with two it is an
//! interior manifold edge; more than two faces make it non-manifold. Corners that repeat
//! a vertex consecutively (`a == b`) make no edge.

use crate::Topology;

/// The edges of a topology and their face counts.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Edges {
    /// `[E]` of `[a, b]`, `a < b`, sorted lexicographically, no duplicates.
    pub edges: Vec<[u32; 2]>,
    /// `[E]`: number of face sides on each edge (1 = boundary, 2 = interior).
    pub n_adjacent_faces: Vec<u32>,
}

impl Edges {
    /// Collects the edges of every face of `topology`.
    pub fn new(topology: &Topology) -> Self {
        let mut keys: Vec<u64> = Vec::with_capacity(topology.n_corners());
        for face in topology.faces() {
            let n = face.len();
            for k in 0..n {
                let (a, b) = (face[k], face[(k + 1) % n]);
                if a != b {
                    let (lo, hi) = if a < b { (a, b) } else { (b, a) };
                    keys.push((u64::from(lo) << 32) | u64::from(hi));
                }
            }
        }
        keys.sort_unstable();
        let mut edges: Vec<[u32; 2]> = Vec::with_capacity(keys.len() / 2 + 1);
        let mut n_adjacent_faces: Vec<u32> = Vec::with_capacity(keys.len() / 2 + 1);
        for chunk in keys.chunk_by(|a, b| a == b) {
            let k = chunk[0];
            edges.push([(k >> 32) as u32, k as u32]);
            n_adjacent_faces.push(chunk.len() as u32);
        }
        Edges {
            edges,
            n_adjacent_faces,
        }
    }

    /// Number of unique edges `E`.
    pub fn len(&self) -> usize {
        self.edges.len()
    }

    /// True when there are no edges.
    pub fn is_empty(&self) -> bool {
        self.edges.is_empty()
    }

    /// Index of edge `{a, b}` (either order) in [`Edges::edges`], if it exists.
    pub fn find(&self, a: u32, b: u32) -> Option<usize> {
        let key = if a < b { [a, b] } else { [b, a] };
        self.edges.binary_search(&key).ok()
    }

    /// Edges with exactly one adjacent face, sorted.
    pub fn boundary_edges(&self) -> Vec<[u32; 2]> {
        self.edges
            .iter()
            .zip(&self.n_adjacent_faces)
            .filter(|&(_, &n)| n == 1)
            .map(|(e, _)| *e)
            .collect()
    }

    /// Vertices on at least one boundary edge, sorted, without duplicates.
    pub fn boundary_vertices(&self) -> Vec<u32> {
        let mut v: Vec<u32> = self.boundary_edges().into_iter().flatten().collect();
        v.sort_unstable();
        v.dedup();
        v
    }

    /// Edges with more than two adjacent faces, sorted.
    pub fn non_manifold_edges(&self) -> Vec<[u32; 2]> {
        self.edges
            .iter()
            .zip(&self.n_adjacent_faces)
            .filter(|&(_, &n)| n > 2)
            .map(|(e, _)| *e)
            .collect()
    }
}
