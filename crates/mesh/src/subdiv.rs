//! Catmull-Clark subdivision as reusable sparse stencils, matching OpenSubdiv's `CATMARK`
//! scheme with smooth boundaries (`VTX_BOUNDARY_EDGE_ONLY`), which is Blender's Subdivision
//! Surface modifier with `boundary_smooth = 'ALL'`, no creases and `use_limit_surface = False`.
//!
//! One level turns a mesh of V vertices, E edges and F faces (any mix of n-gons) into
//! V + E + F vertices and one quad per face corner. The new points are affine combinations of
//! the old ones, so a level is a sparse matrix `S_l` with rows summing to 1, and L levels are
//! the product `S = S_L ⋯ S_1` (`[V_L, V_0]`), built once per topology:
//! - face point: the centroid of the face's corners (triangles included: OpenSubdiv's default
//!   `TRI_SUB_CATMARK`, not the "smooth triangle" variant);
//! - edge point of a smooth edge (two faces): `(v1 + v2 + f1 + f2) / 4`, `f` the face points;
//! - edge point of a sharp edge: the midpoint `(v1 + v2) / 2`. Sharp edges are the boundary
//!   edges (one face) and the non-manifold edges (more than two faces, or two faces that run
//!   along it in the same direction), as OpenSubdiv's topology factory makes them;
//! - vertex point of a smooth vertex of valence n (n faces, n edges; zero or one sharp edge):
//!   `(Q + 2R + (n − 3)v) / n` with Q the mean of the face points and R the mean of the edge
//!   midpoints, i.e. `(n − 2)/n · v + Σ e_i / n² + Σ f_i / n²` over the far ends `e_i`;
//! - vertex point with exactly two sharp edges (every manifold boundary vertex, including a
//!   corner of one face: smooth boundaries keep corners on the boundary rule):
//!   `(6v + e1 + e2) / 8`, `e1, e2` the far ends of the two sharp edges;
//! - vertex point with three or more sharp edges, a non-manifold vertex (faces that do not
//!   form one fan, or touching a non-manifold edge, except an interior non-manifold crease),
//!   or a vertex in no face: the vertex itself.
//!
//! Order of the refined vertices at each level (recursively, so level L orders its vertices
//! by the level-(L−1) entities they come from): first the V vertex points in control-vertex
//! order (refined vertex `i < V_0` descends from control vertex `i` at every level), then the
//! E edge points in order of each edge's first appearance when walking the faces' corners
//! (edge `k` of face `f` joins corners `k` and `k + 1`), then the F face points in face
//! order. Refined faces: control face `f` with n corners becomes the n quads
//! `face_offsets[f]..face_offsets[f + 1]`, quad `k` being
//! `[vertex(v_k), edge(v_k, v_k+1), face(f), edge(v_k−1, v_k)]`, which keeps the orientation.
//!
//! Per-corner UVs are refined linearly (Blender's `uv_smooth = 'NONE'`, OpenSubdiv's
//! `FVAR_LINEAR_ALL`): the same split on the UV-index topology with face point = centroid,
//! edge point = midpoint, vertex point = itself. UV seams therefore need no special rule.
//!
//! The stencil is kept as faer's `SparseRowMat<usize, f64>` so other crates can use it with
//! faer directly (for example on blendshape bases); products here use a row-parallel rayon
//! kernel over its raw CSR arrays, which handles a block of `width` contiguous values per
//! vertex: `width = 3` for one mesh `[V, 3]`, `width = 3N` for a batch laid out `[V, 3N]` or
//! `[3V, N]` row-major (both keep each vertex's `3N` values contiguous).

use std::path::PathBuf;

use faer::sparse::{SparseRowMat, SymbolicSparseRowMat};
use rayon::prelude::*;

use crate::{MaterialGroup, Mesh, MeshError, Topology};

/// Rows per rayon task when building and applying stencils.
const ROWS_PER_TASK: usize = 2048;

/// Counts of the control mesh's special features, as the subdivision rules see them.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SubdivFeatures {
    /// Edges with one face (treated as infinitely sharp creases).
    pub boundary_edges: usize,
    /// Edges with more than two faces, or two faces traversing it in the same direction
    /// (treated as infinitely sharp creases, as OpenSubdiv does).
    pub non_manifold_edges: usize,
    /// Vertices whose faces do not form a single fan or that touch a non-manifold edge.
    pub non_manifold_vertices: usize,
    /// Vertices that keep their position (three or more sharp edges, non-manifold, or in no
    /// face).
    pub corner_vertices: usize,
}

/// Catmull-Clark refinement of one topology to a fixed level, as one sparse stencil.
///
/// Build once per topology and level with [`Subdivider::new`]; then every mesh of that
/// topology refines with one sparse product ([`Subdivider::apply`],
/// [`Subdivider::apply_rows`]).
#[derive(Clone, Debug)]
pub struct Subdivider {
    levels: usize,
    n_control: usize,
    stencil: SparseRowMat<usize, f64>,
    uv_stencil: Option<SparseRowMat<usize, f64>>,
    refined: Topology,
    features: SubdivFeatures,
}

impl Subdivider {
    /// Builds the stencil of `levels` Catmull-Clark levels for `topology` over `n_vertices`
    /// control vertices. `levels = 0` gives the identity.
    ///
    /// When the topology has UVs, they are refined linearly and stored in the refined
    /// topology; its material groups are carried over to the child faces.
    ///
    /// Errors: a face with fewer than 3 corners, a vertex index `>= n_vertices`, a face that
    /// names one vertex at two corners ([`Topology::repeated_corner`]), or UV indices that
    /// do not match the corners or the UV list.
    pub fn new(topology: &Topology, levels: usize, n_vertices: usize) -> Result<Self, MeshError> {
        validate(topology, n_vertices)?;
        let mut level = LevelTopology {
            n_vertices,
            face_offsets: topology.face_offsets.clone(),
            face_vertices: topology.face_vertices.clone(),
        };
        let has_uvs = !topology.face_uvs.is_empty();
        let mut uv_level = LevelTopology {
            n_vertices: topology.uvs.len(),
            face_offsets: topology.face_offsets.clone(),
            face_vertices: topology.face_uvs.clone(),
        };
        let mut groups = topology.groups.clone();
        let mut stencil = Csr::identity(n_vertices);
        let mut uv_stencil = Csr::identity(topology.uvs.len());
        let mut features = SubdivFeatures::default();
        for l in 0..levels {
            let edges = Edges::new(&level);
            let (step, level_features) = catmark_level(&level, &edges);
            if l == 0 {
                features = level_features;
            }
            stencil = step.compose(&stencil);
            let next = level.refine(&edges);
            if has_uvs {
                let uv_edges = Edges::new(&uv_level);
                let uv_step = linear_level(&uv_level, &uv_edges);
                uv_stencil = uv_step.compose(&uv_stencil);
                uv_level = uv_level.refine(&uv_edges);
            }
            for g in &mut groups {
                let first = level.face_offsets[g.first_face];
                let end = level.face_offsets[g.first_face + g.n_faces];
                *g = MaterialGroup {
                    name: std::mem::take(&mut g.name),
                    first_face: first,
                    n_faces: end - first,
                };
            }
            level = next;
        }
        if levels == 0 {
            features = catmark_level(&level, &Edges::new(&level)).1;
        }
        let uvs = if has_uvs {
            let flat: Vec<f64> = topology.uvs.iter().flatten().copied().collect();
            let refined = uv_stencil.apply_rows(&flat, 2);
            refined.chunks_exact(2).map(|c| [c[0], c[1]]).collect()
        } else {
            Vec::new()
        };
        // Start from a clone so that any other per-topology data (material library, ...)
        // carries over unchanged.
        let mut refined = topology.clone();
        refined.face_offsets = level.face_offsets;
        refined.face_vertices = level.face_vertices;
        refined.face_uvs = if has_uvs {
            uv_level.face_vertices
        } else {
            Vec::new()
        };
        refined.uvs = uvs;
        refined.groups = groups;
        Ok(Subdivider {
            levels,
            n_control: n_vertices,
            stencil: stencil.into_faer(),
            uv_stencil: has_uvs.then(|| uv_stencil.into_faer()),
            refined,
            features,
        })
    }

    /// Number of subdivision levels L.
    pub fn levels(&self) -> usize {
        self.levels
    }

    /// Number of control vertices `V_0` (columns of the stencil).
    pub fn n_control_vertices(&self) -> usize {
        self.n_control
    }

    /// Number of refined vertices `V_L` (rows of the stencil).
    pub fn n_refined_vertices(&self) -> usize {
        self.stencil.nrows()
    }

    /// The stencil `S`, `[V_L, V_0]`: refined positions = `S · control positions`. Rows
    /// have sorted column indices and sum to 1.
    pub fn stencil(&self) -> &SparseRowMat<usize, f64> {
        &self.stencil
    }

    /// The UV stencil, `[T_L, T_0]` over UV indices (linear refinement), when the control
    /// topology has UVs.
    pub fn uv_stencil(&self) -> Option<&SparseRowMat<usize, f64>> {
        self.uv_stencil.as_ref()
    }

    /// The refined topology: all quads, refined UVs and material groups (see the module
    /// documentation for the face and vertex order).
    pub fn refined_topology(&self) -> &Topology {
        &self.refined
    }

    /// Boundary and non-manifold features of the control mesh.
    pub fn features(&self) -> SubdivFeatures {
        self.features
    }

    /// Refines one mesh's positions, `[V_0]` → `[V_L]`.
    ///
    /// # Panics
    /// When `positions.len()` is not the number of control vertices.
    pub fn apply(&self, positions: &[[f64; 3]]) -> Vec<[f64; 3]> {
        assert_eq!(
            positions.len(),
            self.n_control,
            "Subdivider::apply: expected {} control positions",
            self.n_control
        );
        let mut out = vec![[0.0; 3]; self.n_refined_vertices()];
        let csr = CsrRef::of(&self.stencil);
        out.par_chunks_mut(ROWS_PER_TASK)
            .enumerate()
            .for_each(|(task, chunk)| {
                let row0 = task * ROWS_PER_TASK;
                for (r, y) in chunk.iter_mut().enumerate() {
                    let i = row0 + r;
                    let range = csr.row_ptr[i]..csr.row_ptr[i + 1];
                    let mut acc = [0.0; 3];
                    for (&j, &w) in csr.cols[range.clone()].iter().zip(&csr.vals[range]) {
                        let x = positions[j];
                        acc[0] += w * x[0];
                        acc[1] += w * x[1];
                        acc[2] += w * x[2];
                    }
                    *y = acc;
                }
            });
        out
    }

    /// Refines a block of `width` values per vertex: `input` is row-major `[V_0, width]`,
    /// the result row-major `[V_L, width]`. A batch of N meshes is `width = 3N`, laid out
    /// `[V, 3N]` (scan-major within a vertex) or `[3V, N]` row-major: both keep the values of
    /// one vertex contiguous, and the stencil does not care how they are ordered inside.
    ///
    /// # Panics
    /// When `input.len() != V_0 · width`.
    pub fn apply_rows(&self, input: &[f64], width: usize) -> Vec<f64> {
        let mut out = vec![0.0; self.n_refined_vertices() * width];
        self.apply_rows_into(input, width, &mut out);
        out
    }

    /// [`Subdivider::apply_rows`] into a caller-owned `[V_L, width]` buffer.
    ///
    /// # Panics
    /// When `input.len() != V_0 · width` or `out.len() != V_L · width`.
    pub fn apply_rows_into(&self, input: &[f64], width: usize, out: &mut [f64]) {
        CsrRef::of(&self.stencil).apply_rows_into(input, width, out);
    }

    /// Refines per-UV-index values `[T_0, width]` row-major with the UV stencil (for
    /// example the UVs of another mesh of this topology); `None` without UVs.
    pub fn apply_uv_rows(&self, input: &[f64], width: usize) -> Option<Vec<f64>> {
        let uv = self.uv_stencil.as_ref()?;
        let csr = CsrRef::of(uv);
        let mut out = vec![0.0; uv.nrows() * width];
        csr.apply_rows_into(input, width, &mut out);
        Some(out)
    }

    /// The refined mesh of `positions` with the refined topology.
    pub fn refine_mesh(&self, positions: &[[f64; 3]]) -> Mesh {
        Mesh {
            positions: self.apply(positions),
            topology: self.refined.clone(),
        }
    }
}

/// Subdivides `mesh` `levels` times (positions, UVs and groups); see [`Subdivider`] to
/// refine many meshes of one topology.
pub fn subdivide(mesh: &Mesh, levels: usize) -> Result<Mesh, MeshError> {
    let s = Subdivider::new(&mesh.topology, levels, mesh.n_vertices())?;
    Ok(s.refine_mesh(&mesh.positions))
}

fn invalid(message: String) -> MeshError {
    MeshError::Mismatch {
        path: PathBuf::from("<subdivision control topology>"),
        message,
    }
}

fn validate(t: &Topology, n_vertices: usize) -> Result<(), MeshError> {
    if t.face_offsets.first().copied().unwrap_or(0) != 0
        || t.face_offsets.last().copied().unwrap_or(0) != t.face_vertices.len()
    {
        return Err(invalid("face_offsets do not span face_vertices".into()));
    }
    for f in 0..t.n_faces() {
        let (s, e) = (t.face_offsets[f], t.face_offsets[f + 1]);
        if e < s + 3 {
            return Err(invalid(format!(
                "face {f} has {} corners, expected at least 3",
                e.saturating_sub(s)
            )));
        }
    }
    if let Some((c, &v)) = t
        .face_vertices
        .iter()
        .enumerate()
        .find(|&(_, &v)| v as usize >= n_vertices)
    {
        return Err(invalid(format!(
            "corner {c} names vertex {v}, but there are {n_vertices} vertices"
        )));
    }
    if let Some((f, v)) = t.repeated_corner() {
        return Err(invalid(format!(
            "face {f} names vertex {v} at more than one corner ({:?}); expected distinct \
             vertices, as a polygon has",
            t.face(f)
        )));
    }
    if !t.face_uvs.is_empty() {
        if t.face_uvs.len() != t.face_vertices.len() {
            return Err(invalid(format!(
                "{} UV corners for {} vertex corners",
                t.face_uvs.len(),
                t.face_vertices.len()
            )));
        }
        if let Some((c, &u)) = t
            .face_uvs
            .iter()
            .enumerate()
            .find(|&(_, &u)| u as usize >= t.uvs.len())
        {
            return Err(invalid(format!(
                "corner {c} names UV {u}, but there are {} UVs",
                t.uvs.len()
            )));
        }
    }
    Ok(())
}

/// Faces of one level in CSR form over `n_vertices` points (vertex or UV indices).
struct LevelTopology {
    n_vertices: usize,
    face_offsets: Vec<usize>,
    face_vertices: Vec<u32>,
}

impl LevelTopology {
    fn n_faces(&self) -> usize {
        self.face_offsets.len() - 1
    }

    /// Corner after `c` within its face `f`.
    fn next(&self, f: usize, c: usize) -> usize {
        if c + 1 == self.face_offsets[f + 1] {
            self.face_offsets[f]
        } else {
            c + 1
        }
    }

    /// Corner before `c` within its face `f`.
    fn prev(&self, f: usize, c: usize) -> usize {
        if c == self.face_offsets[f] {
            self.face_offsets[f + 1] - 1
        } else {
            c - 1
        }
    }

    /// The next level's faces: n quads per n-gon (order in the module documentation).
    fn refine(&self, edges: &Edges) -> LevelTopology {
        let n_v = self.n_vertices;
        let n_e = edges.vertices.len();
        let n_corners = self.face_vertices.len();
        let mut face_vertices = Vec::with_capacity(4 * n_corners);
        for f in 0..self.n_faces() {
            for c in self.face_offsets[f]..self.face_offsets[f + 1] {
                let p = self.prev(f, c);
                face_vertices.extend_from_slice(&[
                    self.face_vertices[c],
                    (n_v + edges.corner_edge[c] as usize) as u32,
                    (n_v + n_e + f) as u32,
                    (n_v + edges.corner_edge[p] as usize) as u32,
                ]);
            }
        }
        LevelTopology {
            n_vertices: n_v + n_e + self.n_faces(),
            face_offsets: (0..=n_corners).map(|q| 4 * q).collect(),
            face_vertices,
        }
    }
}

/// Edges of one level, numbered by first appearance along the corners.
struct Edges {
    /// `[E]`: endpoints, in the direction of the first corner that runs along the edge.
    vertices: Vec<[u32; 2]>,
    /// `[C]`: edge from corner `c` to the next corner of its face.
    corner_edge: Vec<u32>,
    /// `[E + 1]`: edge `e`'s incident corners are `edge_corners[edge_ptr[e]..edge_ptr[e+1]]`.
    edge_ptr: Vec<usize>,
    /// Corners whose outgoing edge is `e`, in corner order.
    edge_corners: Vec<u32>,
    /// `[E]`: more than two faces, or two faces running along it the same way, or a face
    /// using it twice.
    non_manifold: Vec<bool>,
}

impl Edges {
    fn new(t: &LevelTopology) -> Edges {
        let n_corners = t.face_vertices.len();
        // Bucket every corner's edge by its lower endpoint, in corner order.
        let mut bucket_ptr = vec![0usize; t.n_vertices + 1];
        let mut corner_next = vec![0u32; n_corners];
        for f in 0..t.n_faces() {
            let (s, e) = (t.face_offsets[f], t.face_offsets[f + 1]);
            for (c, next) in (s..e).zip(&mut corner_next[s..e]) {
                *next = t.face_vertices[t.next(f, c)];
                let lo = t.face_vertices[c].min(*next) as usize;
                bucket_ptr[lo + 1] += 1;
            }
        }
        for i in 0..t.n_vertices {
            bucket_ptr[i + 1] += bucket_ptr[i];
        }
        let mut fill = bucket_ptr.clone();
        let mut bucket = vec![(0u32, 0u32); n_corners];
        for (c, (&a, &b)) in t.face_vertices.iter().zip(&corner_next).enumerate() {
            let lo = a.min(b) as usize;
            bucket[fill[lo]] = (a.max(b), c as u32);
            fill[lo] += 1;
        }
        // The first corner in a bucket with the same far end names the edge; edges are
        // numbered when their first corner is met.
        let mut corner_edge = vec![u32::MAX; n_corners];
        let mut vertices = Vec::with_capacity(n_corners / 2 + 1);
        for (c, (&a, &b)) in t.face_vertices.iter().zip(&corner_next).enumerate() {
            let (lo, hi) = (a.min(b) as usize, a.max(b));
            let first = bucket[bucket_ptr[lo]..bucket_ptr[lo + 1]]
                .iter()
                .find(|&&(h, _)| h == hi)
                .map(|&(_, c0)| c0 as usize)
                .expect("corner is in its own bucket");
            if first == c {
                corner_edge[c] = vertices.len() as u32;
                vertices.push([a, b]);
            } else {
                corner_edge[c] = corner_edge[first];
            }
        }
        let n_edges = vertices.len();
        let mut edge_ptr = vec![0usize; n_edges + 1];
        for &e in &corner_edge {
            edge_ptr[e as usize + 1] += 1;
        }
        for e in 0..n_edges {
            edge_ptr[e + 1] += edge_ptr[e];
        }
        let mut fill = edge_ptr.clone();
        let mut edge_corners = vec![0u32; n_corners];
        for (c, &e) in corner_edge.iter().enumerate() {
            edge_corners[fill[e as usize]] = c as u32;
            fill[e as usize] += 1;
        }
        let corner_face = corner_faces(t);
        let non_manifold = (0..n_edges)
            .map(|e| {
                let cs = &edge_corners[edge_ptr[e]..edge_ptr[e + 1]];
                match cs {
                    [_] => false,
                    [c0, c1] => {
                        let (c0, c1) = (*c0 as usize, *c1 as usize);
                        corner_face[c0] == corner_face[c1]
                            || t.face_vertices[c0] == t.face_vertices[c1]
                    }
                    _ => true,
                }
            })
            .collect();
        Edges {
            vertices,
            corner_edge,
            edge_ptr,
            edge_corners,
            non_manifold,
        }
    }

    fn n_faces(&self, e: usize) -> usize {
        self.edge_ptr[e + 1] - self.edge_ptr[e]
    }

    fn is_sharp(&self, e: usize) -> bool {
        self.n_faces(e) < 2 || self.non_manifold[e]
    }

    fn other_end(&self, e: usize, v: u32) -> u32 {
        let [a, b] = self.vertices[e];
        if a == v { b } else { a }
    }
}

fn corner_faces(t: &LevelTopology) -> Vec<u32> {
    let mut out = vec![0u32; t.face_vertices.len()];
    for f in 0..t.n_faces() {
        out[t.face_offsets[f]..t.face_offsets[f + 1]].fill(f as u32);
    }
    out
}

/// How a vertex point is computed.
#[derive(Clone, Copy, PartialEq, Eq)]
enum VertexRule {
    Smooth,
    Crease([u32; 2]),
    Corner,
}

/// Vertex → incident corners, in corner order.
fn vertex_corners(t: &LevelTopology) -> (Vec<usize>, Vec<u32>) {
    let mut ptr = vec![0usize; t.n_vertices + 1];
    for &v in &t.face_vertices {
        ptr[v as usize + 1] += 1;
    }
    for i in 0..t.n_vertices {
        ptr[i + 1] += ptr[i];
    }
    let mut fill = ptr.clone();
    let mut corners = vec![0u32; t.face_vertices.len()];
    for (c, &v) in t.face_vertices.iter().enumerate() {
        corners[fill[v as usize]] = c as u32;
        fill[v as usize] += 1;
    }
    (ptr, corners)
}

/// Classifies vertex `v` from its incident corners, following OpenSubdiv's tags.
fn vertex_rule(
    v: u32,
    corners: &[u32],
    t: &LevelTopology,
    corner_face: &[u32],
    edges: &Edges,
    vertex_edges: &mut Vec<u32>,
    features: &mut SubdivFeatures,
) -> VertexRule {
    if corners.is_empty() {
        features.corner_vertices += 1;
        return VertexRule::Corner;
    }
    // Edges at v: each corner's outgoing and incoming edge.
    vertex_edges.clear();
    for &c in corners {
        let c = c as usize;
        let f = corner_face[c] as usize;
        vertex_edges.push(edges.corner_edge[c]);
        vertex_edges.push(edges.corner_edge[t.prev(f, c)]);
    }
    vertex_edges.sort_unstable();
    vertex_edges.dedup();
    let n_edges = vertex_edges.len();
    let n_faces = corners.len();
    let (mut boundary, mut non_manifold_edges) = (0, 0);
    let mut sharp = [0u32; 2];
    let mut n_sharp = 0;
    for &e in vertex_edges.iter() {
        let e = e as usize;
        boundary += usize::from(edges.n_faces(e) < 2);
        non_manifold_edges += usize::from(edges.non_manifold[e]);
        if edges.is_sharp(e) {
            if n_sharp < 2 {
                sharp[n_sharp] = edges.other_end(e, v);
            }
            n_sharp += 1;
        }
    }
    let non_manifold = non_manifold_edges > 0 || fan_count(corners, t, corner_face, edges) > 1;
    if non_manifold {
        features.non_manifold_vertices += 1;
    }
    // OpenSubdiv leaves an interior non-manifold crease (two opposite non-manifold edges
    // with extra fins, no boundary) unsharpened; every other non-manifold vertex is a corner.
    let interior_crease = non_manifold_edges == 2 && boundary == 0 && n_faces > n_edges;
    let rule = if non_manifold && !interior_crease {
        VertexRule::Corner
    } else {
        match n_sharp {
            0 | 1 if n_faces == n_edges => VertexRule::Smooth,
            2 => VertexRule::Crease(sharp),
            _ => VertexRule::Corner,
        }
    };
    if rule == VertexRule::Corner {
        features.corner_vertices += 1;
    }
    rule
}

/// Number of edge-connected fans of faces around a vertex (1 for a manifold vertex).
fn fan_count(corners: &[u32], t: &LevelTopology, corner_face: &[u32], edges: &Edges) -> usize {
    let k = corners.len();
    let mut parent: Vec<usize> = (0..k).collect();
    fn root(parent: &mut [usize], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }
    let incident = |c: u32| {
        let c = c as usize;
        let f = corner_face[c] as usize;
        [edges.corner_edge[c], edges.corner_edge[t.prev(f, c)]]
    };
    for (i, &ci) in corners.iter().enumerate() {
        let ei = incident(ci);
        for (j, &cj) in corners.iter().enumerate().skip(i + 1) {
            let ej = incident(cj);
            if ei.iter().any(|e| ej.contains(e)) {
                let (ri, rj) = (root(&mut parent, i), root(&mut parent, j));
                parent[ri] = rj;
            }
        }
    }
    (0..k).filter(|&i| root(&mut parent, i) == i).count()
}

/// One Catmull-Clark level as a stencil `[V + E + F, V]`, plus the feature counts.
fn catmark_level(t: &LevelTopology, edges: &Edges) -> (Csr, SubdivFeatures) {
    let n_v = t.n_vertices;
    let n_e = edges.vertices.len();
    let n_f = t.n_faces();
    let corner_face = corner_faces(t);
    let (vc_ptr, vc) = vertex_corners(t);
    let mut features = SubdivFeatures {
        boundary_edges: (0..n_e).filter(|&e| edges.n_faces(e) < 2).count(),
        non_manifold_edges: edges.non_manifold.iter().filter(|&&b| b).count(),
        ..Default::default()
    };
    // Vertex rules are classified serially (cheap) so the feature counts stay simple.
    let mut scratch_edges = Vec::new();
    let rules: Vec<VertexRule> = (0..n_v)
        .map(|v| {
            vertex_rule(
                v as u32,
                &vc[vc_ptr[v]..vc_ptr[v + 1]],
                t,
                &corner_face,
                edges,
                &mut scratch_edges,
                &mut features,
            )
        })
        .collect();
    let face = |f: usize| &t.face_vertices[t.face_offsets[f]..t.face_offsets[f + 1]];
    let push_centroid = |f: usize, w: f64, row: &mut Vec<(u32, f64)>| {
        let fv = face(f);
        let wf = w / fv.len() as f64;
        row.extend(fv.iter().map(|&u| (u, wf)));
    };
    let csr = Csr::build(n_v + n_e + n_f, n_v, |i, row, _| {
        if i < n_v {
            let v = i as u32;
            match rules[i] {
                VertexRule::Corner => row.push((v, 1.0)),
                VertexRule::Crease([a, b]) => {
                    row.extend_from_slice(&[(v, 0.75), (a, 0.125), (b, 0.125)]);
                }
                VertexRule::Smooth => {
                    let cs = &vc[vc_ptr[i]..vc_ptr[i + 1]];
                    let n = cs.len() as f64;
                    let w = 1.0 / (n * n);
                    row.push((v, (n - 2.0) / n));
                    for &c in cs {
                        let c = c as usize;
                        // Each interior edge at v is the outgoing edge of exactly one corner.
                        row.push((t.face_vertices[t.next(corner_face[c] as usize, c)], w));
                        push_centroid(corner_face[c] as usize, w, row);
                    }
                }
            }
        } else if i < n_v + n_e {
            let e = i - n_v;
            let [a, b] = edges.vertices[e];
            if edges.is_sharp(e) {
                row.extend_from_slice(&[(a, 0.5), (b, 0.5)]);
            } else {
                row.extend_from_slice(&[(a, 0.25), (b, 0.25)]);
                for &c in &edges.edge_corners[edges.edge_ptr[e]..edges.edge_ptr[e + 1]] {
                    push_centroid(corner_face[c as usize] as usize, 0.25, row);
                }
            }
        } else {
            push_centroid(i - n_v - n_e, 1.0, row);
        }
    });
    (csr, features)
}

/// One linear (bilinear) level as a stencil `[V + E + F, V]`: vertex = itself, edge =
/// midpoint, face = centroid.
fn linear_level(t: &LevelTopology, edges: &Edges) -> Csr {
    let n_v = t.n_vertices;
    let n_e = edges.vertices.len();
    Csr::build(n_v + n_e + t.n_faces(), n_v, |i, row, _| {
        if i < n_v {
            row.push((i as u32, 1.0));
        } else if i < n_v + n_e {
            let [a, b] = edges.vertices[i - n_v];
            row.extend_from_slice(&[(a, 0.5), (b, 0.5)]);
        } else {
            let f = i - n_v - n_e;
            let fv = &t.face_vertices[t.face_offsets[f]..t.face_offsets[f + 1]];
            let w = 1.0 / fv.len() as f64;
            row.extend(fv.iter().map(|&u| (u, w)));
        }
    })
}

/// A compact CSR matrix used while building (u32 columns).
struct Csr {
    n_cols: usize,
    row_ptr: Vec<usize>,
    cols: Vec<u32>,
    vals: Vec<f64>,
}

impl Csr {
    fn identity(n: usize) -> Csr {
        Csr {
            n_cols: n,
            row_ptr: (0..=n).collect(),
            cols: (0..n as u32).collect(),
            vals: vec![1.0; n],
        }
    }

    /// Builds rows in parallel: `fill(i, row, scratch)` pushes `(column, weight)` pairs for
    /// row `i` in any order, with repeats; they are sorted and summed here. `scratch` is a
    /// per-task buffer the closure may use (empty at first, left as the closure leaves it).
    fn build<F>(n_rows: usize, n_cols: usize, fill: F) -> Csr
    where
        F: Fn(usize, &mut Vec<(u32, f64)>, &mut Vec<f64>) + Sync,
    {
        let chunks: Vec<(Vec<usize>, Vec<u32>, Vec<f64>)> = (0..n_rows.div_ceil(ROWS_PER_TASK))
            .into_par_iter()
            .map(|task| {
                let rows = task * ROWS_PER_TASK..((task + 1) * ROWS_PER_TASK).min(n_rows);
                let mut lens = Vec::with_capacity(rows.len());
                let mut cols = Vec::new();
                let mut vals = Vec::new();
                let mut row = Vec::new();
                let mut scratch = Vec::new();
                for i in rows {
                    row.clear();
                    fill(i, &mut row, &mut scratch);
                    row.sort_unstable_by_key(|&(c, _)| c);
                    let start = cols.len();
                    for &(c, w) in &row {
                        if cols.len() > start && *cols.last().expect("nonempty") == c {
                            *vals.last_mut().expect("nonempty") += w;
                        } else {
                            cols.push(c);
                            vals.push(w);
                        }
                    }
                    lens.push(cols.len() - start);
                }
                (lens, cols, vals)
            })
            .collect();
        let nnz = chunks.iter().map(|c| c.1.len()).sum();
        let mut row_ptr = Vec::with_capacity(n_rows + 1);
        row_ptr.push(0);
        let mut cols = Vec::with_capacity(nnz);
        let mut vals = Vec::with_capacity(nnz);
        for (lens, c, v) in chunks {
            for len in lens {
                row_ptr.push(row_ptr.last().expect("nonempty") + len);
            }
            cols.extend_from_slice(&c);
            vals.extend_from_slice(&v);
        }
        Csr {
            n_cols,
            row_ptr,
            cols,
            vals,
        }
    }

    fn n_rows(&self) -> usize {
        self.row_ptr.len() - 1
    }

    /// `self · rhs`. Each row sums its products in a dense per-task accumulator (all
    /// weights are positive, so a zero marks an untouched column), which keeps the sort down
    /// to the row's distinct columns.
    fn compose(&self, rhs: &Csr) -> Csr {
        Csr::build(self.n_rows(), rhs.n_cols, |i, row, dense| {
            if dense.is_empty() {
                dense.resize(rhs.n_cols, 0.0);
            }
            let mut touched = Vec::with_capacity(64);
            for k in self.row_ptr[i]..self.row_ptr[i + 1] {
                let (j, w) = (self.cols[k] as usize, self.vals[k]);
                let r = rhs.row_ptr[j]..rhs.row_ptr[j + 1];
                for (&c, &v) in rhs.cols[r.clone()].iter().zip(&rhs.vals[r]) {
                    let slot = &mut dense[c as usize];
                    if *slot == 0.0 {
                        touched.push(c);
                    }
                    *slot += w * v;
                }
            }
            row.extend(touched.iter().map(|&c| {
                let v = std::mem::take(&mut dense[c as usize]);
                (c, v)
            }));
        })
    }

    fn apply_rows(&self, input: &[f64], width: usize) -> Vec<f64> {
        let cols: Vec<usize> = self.cols.iter().map(|&c| c as usize).collect();
        let csr = CsrRef {
            n_cols: self.n_cols,
            row_ptr: &self.row_ptr,
            cols: &cols,
            vals: &self.vals,
        };
        let mut out = vec![0.0; self.n_rows() * width];
        csr.apply_rows_into(input, width, &mut out);
        out
    }

    fn into_faer(self) -> SparseRowMat<usize, f64> {
        let n_rows = self.n_rows();
        let cols = self.cols.into_iter().map(|c| c as usize).collect();
        let symbolic =
            SymbolicSparseRowMat::new_checked(n_rows, self.n_cols, self.row_ptr, None, cols);
        SparseRowMat::new(symbolic, self.vals)
    }
}

/// Borrowed CSR arrays of a stencil.
struct CsrRef<'a> {
    n_cols: usize,
    row_ptr: &'a [usize],
    cols: &'a [usize],
    vals: &'a [f64],
}

impl<'a> CsrRef<'a> {
    fn of(m: &'a SparseRowMat<usize, f64>) -> CsrRef<'a> {
        CsrRef {
            n_cols: m.ncols(),
            row_ptr: m.symbolic().row_ptr(),
            cols: m.symbolic().col_idx(),
            vals: m.val(),
        }
    }

    /// `out[i, :] = Σ_j S[i, j] · input[j, :]`, rows of `width` contiguous values.
    fn apply_rows_into(&self, input: &[f64], width: usize, out: &mut [f64]) {
        let n_rows = self.row_ptr.len() - 1;
        assert_eq!(
            input.len(),
            self.n_cols * width,
            "stencil input must be [{}, {width}] row-major",
            self.n_cols
        );
        assert_eq!(
            out.len(),
            n_rows * width,
            "stencil output must be [{n_rows}, {width}] row-major"
        );
        match width {
            0 => {}
            1 => self.apply_fixed::<1>(input, out),
            2 => self.apply_fixed::<2>(input, out),
            3 => self.apply_fixed::<3>(input, out),
            _ => self.apply_blocked(input, width, out),
        }
    }

    /// Narrow rows: the whole output row lives in registers.
    fn apply_fixed<const W: usize>(&self, input: &[f64], out: &mut [f64]) {
        out.par_chunks_mut(ROWS_PER_TASK * W)
            .enumerate()
            .for_each(|(task, chunk)| {
                let row0 = task * ROWS_PER_TASK;
                for (r, y) in chunk.chunks_exact_mut(W).enumerate() {
                    let i = row0 + r;
                    let range = self.row_ptr[i]..self.row_ptr[i + 1];
                    let mut acc = [0.0; W];
                    for (&j, &w) in self.cols[range.clone()].iter().zip(&self.vals[range]) {
                        let x: &[f64; W] = input[j * W..(j + 1) * W].try_into().expect("W");
                        for d in 0..W {
                            acc[d] += w * x[d];
                        }
                    }
                    y.copy_from_slice(&acc);
                }
            });
    }

    /// Wide rows (batches): blocks of `LANES` columns are accumulated in registers over the
    /// row's stencil entries, so each output value is stored once and each gathered input
    /// value loaded once.
    fn apply_blocked(&self, input: &[f64], width: usize, out: &mut [f64]) {
        const LANES: usize = 16;
        let rows_per_task = (ROWS_PER_TASK * 3 / width).max(16);
        out.par_chunks_mut(rows_per_task * width)
            .enumerate()
            .for_each(|(task, chunk)| {
                let row0 = task * rows_per_task;
                for (r, y) in chunk.chunks_exact_mut(width).enumerate() {
                    let i = row0 + r;
                    let range = self.row_ptr[i]..self.row_ptr[i + 1];
                    let (cols, vals) = (&self.cols[range.clone()], &self.vals[range]);
                    let mut start = 0;
                    while start + LANES <= width {
                        let mut acc = [0.0; LANES];
                        for (&j, &w) in cols.iter().zip(vals) {
                            let o = j * width + start;
                            let x: &[f64; LANES] = input[o..o + LANES].try_into().expect("LANES");
                            for l in 0..LANES {
                                acc[l] += w * x[l];
                            }
                        }
                        y[start..start + LANES].copy_from_slice(&acc);
                        start += LANES;
                    }
                    if start < width {
                        let tail = &mut y[start..];
                        tail.fill(0.0);
                        for (&j, &w) in cols.iter().zip(vals) {
                            let x = &input[j * width + start..(j + 1) * width];
                            for (yv, xv) in tail.iter_mut().zip(x) {
                                *yv += w * xv;
                            }
                        }
                    }
                }
            });
    }
}
