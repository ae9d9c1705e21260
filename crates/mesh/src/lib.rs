//! Polygon meshes with a fixed topology, as registered face scans and face models use them.
//!
//! A [`Mesh`] holds vertex positions (`[V, 3]`, the unit of the file, centimetres for the
//! ICT data), a polygon face list of mixed quads and triangles ([`Topology`]), optional
//! per-corner texture coordinates and material groups. The vertex order is the identity of
//! a vertex: every reader and writer here keeps it exactly.

pub mod edges;
mod error;
mod io;
pub mod laplacian;
pub mod normals;
pub mod obj;
pub mod ply;
mod subdiv;
mod topology;

pub use edges::Edges;
pub use error::MeshError;
pub use io::{
    Durability, MeshFormat, Staged, check_destination, check_mesh_destination, check_topology,
    read_mesh, stage, stage_with, write_atomic, write_atomic_with, write_mesh,
};
pub use laplacian::{apply_laplacian, cotangent_laplacian, uniform_laplacian};
pub use normals::{face_vector_areas, vertex_normals};
pub use obj::{parse_obj, read_obj, write_obj};
pub use ply::{PlyEncoding, parse_ply, read_ply, write_ply};
pub use subdiv::{SubdivFeatures, Subdivider, subdivide};
pub use topology::{MaterialGroup, Topology};

/// Whether `p` lies inside the closed polygon `poly` (even-odd rule, any orientation);
/// false for fewer than 3 corners.
pub fn point_in_polygon(poly: &[[f64; 2]], p: [f64; 2]) -> bool {
    if poly.len() < 3 {
        return false;
    }
    let mut c = false;
    let mut j = poly.len() - 1;
    for i in 0..poly.len() {
        let (a, b) = (poly[i], poly[j]);
        if (a[1] > p[1]) != (b[1] > p[1])
            && p[0] < (b[0] - a[0]) * (p[1] - a[1]) / (b[1] - a[1]) + a[0]
        {
            c = !c;
        }
        j = i;
    }
    c
}

/// The centroid of `points` and their RMS distance from it (the points' units); the origin
/// and 0 for no points. A translation-free measure of a mesh's size.
pub fn centroid_and_rms_radius(points: &[[f64; 3]]) -> ([f64; 3], f64) {
    let n = points.len().max(1) as f64;
    let mut c = [0.0; 3];
    for p in points {
        for a in 0..3 {
            c[a] += p[a] / n;
        }
    }
    let ss: f64 = points
        .iter()
        .map(|p| (0..3).map(|a| (p[a] - c[a]).powi(2)).sum::<f64>())
        .sum();
    (c, (ss / n).sqrt())
}

/// The axis-aligned bounding box `(lo, hi)` of `points`; `lo` all +∞ and `hi` all −∞ for
/// no points.
pub fn bounding_box(points: impl IntoIterator<Item = [f64; 3]>) -> ([f64; 3], [f64; 3]) {
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for p in points {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    (lo, hi)
}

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
