//! Face connectivity shared by every mesh of one topology: polygon faces in CSR layout
//! (`face_offsets`, `face_vertices`), optional per-corner UV indices, and material groups.

/// A run of consecutive faces that share one material (`usemtl` in OBJ).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct MaterialGroup {
    /// Material name as written in the file.
    pub name: String,
    /// First face index of the run.
    pub first_face: usize,
    /// Number of faces in the run.
    pub n_faces: usize,
}

/// Polygon connectivity of a mesh with mixed face sizes (quads and triangles for ICT).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Topology {
    /// `[F + 1]`: face `f` has corners `face_offsets[f]..face_offsets[f + 1]`.
    pub face_offsets: Vec<usize>,
    /// `[C]`: 0-based vertex index of each corner (C = total corners).
    pub face_vertices: Vec<u32>,
    /// `[T]` of `[u, v]`: texture coordinates; empty when the mesh has none.
    pub uvs: Vec<[f64; 2]>,
    /// `[C]`: 0-based UV index of each corner; empty when the mesh has no UVs.
    pub face_uvs: Vec<u32>,
    /// Material groups in face order; empty when the mesh has none.
    pub groups: Vec<MaterialGroup>,
    /// Material library named by the file (`mtllib` in OBJ), kept so that a written file
    /// points at the same `.mtl`; `None` when the file named none.
    pub mtllib: Option<String>,
}

impl Topology {
    /// Number of faces `F`.
    pub fn n_faces(&self) -> usize {
        self.face_offsets.len().saturating_sub(1)
    }

    /// Number of corners `C` (the sum of all face sizes).
    pub fn n_corners(&self) -> usize {
        self.face_vertices.len()
    }

    /// The smallest vertex count these faces fit: the largest referenced vertex index + 1
    /// (0 without faces).
    pub fn n_referenced_vertices(&self) -> usize {
        self.face_vertices
            .iter()
            .max()
            .map_or(0, |&v| v as usize + 1)
    }

    /// Corner vertex indices of face `f`.
    pub fn face(&self, f: usize) -> &[u32] {
        &self.face_vertices[self.face_offsets[f]..self.face_offsets[f + 1]]
    }

    /// The numbers of quads, triangles and other faces.
    pub fn face_kinds(&self) -> (usize, usize, usize) {
        let quads = self.faces().filter(|f| f.len() == 4).count();
        let tris = self.faces().filter(|f| f.len() == 3).count();
        (quads, tris, self.n_faces() - quads - tris)
    }

    /// The first face that names one vertex at more than one of its corners, with that
    /// vertex (0-based). Catmull-Clark's rules, as Blender and OpenSubdiv apply them, take
    /// a face's corners as distinct vertices: one named twice makes an edge from a vertex
    /// to itself.
    pub fn repeated_corner(&self) -> Option<(usize, u32)> {
        let mut face = Vec::new();
        (0..self.n_faces()).find_map(|f| {
            face.clear();
            face.extend_from_slice(self.face(f));
            face.sort_unstable();
            face.windows(2).find(|w| w[0] == w[1]).map(|w| (f, w[0]))
        })
    }

    /// Iterator over all faces as slices of vertex indices.
    pub fn faces(&self) -> impl Iterator<Item = &[u32]> + '_ {
        self.face_offsets
            .windows(2)
            .map(move |w| &self.face_vertices[w[0]..w[1]])
    }

    /// Builds a topology from a list of polygons (no UVs, no groups).
    pub fn from_polygons<P: AsRef<[u32]>>(polygons: &[P]) -> Self {
        let mut face_offsets = Vec::with_capacity(polygons.len() + 1);
        let mut face_vertices = Vec::new();
        face_offsets.push(0);
        for p in polygons {
            face_vertices.extend_from_slice(p.as_ref());
            face_offsets.push(face_vertices.len());
        }
        Topology {
            face_offsets,
            face_vertices,
            ..Default::default()
        }
    }

    /// True when both have the same faces (same vertex indices in the same order).
    pub fn same_faces(&self, other: &Topology) -> bool {
        self.face_offsets == other.face_offsets && self.face_vertices == other.face_vertices
    }
}
