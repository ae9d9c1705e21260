//! Face vector areas and area-weighted vertex normals.
//!
//! The vector area of a polygon with corners `p_0 … p_{n-1}` is
//! `a = ½ Σ_{k=1}^{n-2} (p_k − p_0) × (p_{k+1} − p_0)`: for a planar polygon it is normal to
//! the plane, points along the right-hand rule of the corner order (counter-clockwise seen
//! from the front) and its length is the area (in squared units of the positions). For a
//! non-planar polygon it equals Newell's normal, independent of which corner starts the fan.
//! The normal of vertex `i` is `n_i = Σ_{f ∋ i} a_f / ‖Σ_{f ∋ i} a_f‖`, so larger faces
//! weigh more. A vertex whose summed vector area is zero (no faces, only degenerate faces,
//! or faces that cancel) gets `[0, 0, 0]`.

use rayon::prelude::*;

use crate::{Mesh, Topology};

/// Below this many faces the work is too small for threads to pay off.
const PARALLEL_MIN_FACES: usize = 16_384;

/// Vector area of one polygon (see the [module documentation](self)).
pub fn polygon_vector_area(positions: &[[f64; 3]], face: &[u32]) -> [f64; 3] {
    let mut a = [0.0; 3];
    let Some(&first) = face.first() else {
        return a;
    };
    let p0 = positions[first as usize];
    for w in face[1..].windows(2) {
        let u = sub(positions[w[0] as usize], p0);
        let v = sub(positions[w[1] as usize], p0);
        let c = cross(u, v);
        a = [a[0] + c[0], a[1] + c[1], a[2] + c[2]];
    }
    a.map(|x| 0.5 * x)
}

/// Vector area of every face, `[F]` of `[x, y, z]`, in squared position units.
///
/// # Panics
/// When a face refers to a vertex outside `positions` (readers reject such files).
pub fn face_vector_areas(positions: &[[f64; 3]], topology: &Topology) -> Vec<[f64; 3]> {
    let n_faces = topology.n_faces();
    let area = |f: usize| polygon_vector_area(positions, topology.face(f));
    if n_faces >= PARALLEL_MIN_FACES {
        (0..n_faces).into_par_iter().map(area).collect()
    } else {
        (0..n_faces).map(area).collect()
    }
}

/// Area-weighted unit vertex normals, `[V]` of `[x, y, z]` with `V = positions.len()`;
/// `[0, 0, 0]` where the summed vector area vanishes.
///
/// # Panics
/// When a face refers to a vertex outside `positions` (readers reject such files).
pub fn vertex_normals(positions: &[[f64; 3]], topology: &Topology) -> Vec<[f64; 3]> {
    let areas = face_vector_areas(positions, topology);
    // Scattering to the corners is a single cheap pass; it stays sequential so that the
    // sums (and thus the normals) do not depend on thread scheduling.
    let mut sums = vec![[0.0f64; 3]; positions.len()];
    for (f, a) in areas.iter().enumerate() {
        for &v in topology.face(f) {
            let s = &mut sums[v as usize];
            *s = [s[0] + a[0], s[1] + a[1], s[2] + a[2]];
        }
    }
    let normalise = |s: &mut [f64; 3]| {
        let len = (s[0] * s[0] + s[1] * s[1] + s[2] * s[2]).sqrt();
        *s = if len > f64::MIN_POSITIVE && len.is_finite() {
            s.map(|x| x / len)
        } else {
            [0.0; 3]
        };
    };
    if topology.n_faces() >= PARALLEL_MIN_FACES {
        sums.par_iter_mut().for_each(normalise);
    } else {
        sums.iter_mut().for_each(normalise);
    }
    sums
}

impl Mesh {
    /// Area-weighted unit vertex normals of this mesh; see [`vertex_normals`].
    pub fn vertex_normals(&self) -> Vec<[f64; 3]> {
        vertex_normals(&self.positions, &self.topology)
    }
}

#[inline]
fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline]
fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
