//! Groom files: strand hair attached to the model surface, so that it follows every
//! identity, expression and pose of the mesh (format: `data_schema/groom.md`).
//!
//! A strand is a polyline of `P` points. Its root sits on control-mesh face `f` at
//! coordinates `(u, v)`: on a quad with corners `c0..c3`,
//! `r = (1−u)(1−v)·c0 + u(1−v)·c1 + uv·c2 + (1−u)v·c3` (bilinear); on a triangle,
//! `r = (1−u−v)·c0 + u·c1 + v·c2` (barycentric, `u + v ≤ 1`). Its points are stored in the
//! root's local frame `(t, b, n)`, centimetres:
//! - `n`, the normal: the same interpolation of the mesh's area-weighted vertex normals,
//!   normalised;
//! - `t`, the tangent: `∂r/∂u` made orthogonal to `n` and normalised;
//! - `b = n × t`, the bitangent;
//!
//! so point `k` of a strand with local coordinates `(x, y, z)` is `r + x·t + y·b + z·n` on
//! any mesh with the model's topology ([`Groom::place`]).
//!
//! Mirroring (a groom used "mirrored along x", as the sampler may choose): the groom is
//! placed on the mirror image of the mesh relabelled by the template's vertex symmetry `σ`
//! (`x'_v = M·x_σ(v)`, `M = diag(−1, 1, 1)`, see [`mirror_map`]) and the result mirrored
//! back with `M`. `M·x'` is the same surface as `x`, so the mirrored strands sit on the
//! mesh, at the mirror-image places, with the mirror-image shapes.

pub mod starter;

use std::path::Path;

use facefit_mesh::Topology;
use serde::{Deserialize, Serialize};

use crate::ModelError;

/// Groom file format version.
pub const GROOM_VERSION: u32 = 1;

/// Where on the face a groom grows; decides its segmentation class.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GroomRegion {
    /// Scalp hair.
    Scalp,
    /// Eyebrows.
    Eyebrows,
    /// Beard and moustache.
    Beard,
    /// Eyelashes.
    Eyelashes,
}

/// A groom: strands attached to the control mesh of one model topology.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Groom {
    /// File format version; [`GROOM_VERSION`].
    pub version: u32,
    /// Name (for logs).
    pub name: String,
    /// Where it grows.
    pub region: GroomRegion,
    /// Vertex count of the model topology the roots refer to.
    pub n_vertices: usize,
    /// Face count of the model topology the roots refer to.
    pub n_faces: usize,
    /// `P ≥ 2`, points per strand (the first is the root).
    pub points_per_strand: usize,
    /// Strand radius at the root, cm.
    pub root_radius_cm: f64,
    /// Strand radius at the tip, cm (the radius is linear along the strand).
    pub tip_radius_cm: f64,
    /// `[N]` control-mesh face of each root.
    pub root_face: Vec<u32>,
    /// `[N]` of `[u, v]`: root coordinates in its face (see the module docs).
    pub root_uv: Vec<[f32; 2]>,
    /// `[N·P]` of `[x, y, z]`: strand points in their root's frame `(t, b, n)`, cm, strand
    /// by strand.
    pub points: Vec<[f32; 3]>,
}

fn invalid(path: &Path, field: impl Into<String>, message: impl Into<String>) -> ModelError {
    ModelError::Invalid {
        path: path.to_path_buf(),
        field: field.into(),
        message: message.into(),
    }
}

impl Groom {
    /// Number of strands `N`.
    pub fn n_strands(&self) -> usize {
        self.root_face.len()
    }

    /// The mean length of the strands along their points, cm (0 for a groom without
    /// strands): with the strand count, what a network can be told of a groom's shape.
    pub fn mean_strand_length_cm(&self) -> f64 {
        let (n, p) = (self.n_strands(), self.points_per_strand);
        if n == 0 || p < 2 {
            return 0.0;
        }
        let total: f64 = self
            .points
            .chunks_exact(p)
            .map(|s| {
                s.windows(2)
                    .map(|w| {
                        let d = [0, 1, 2].map(|k| f64::from(w[1][k]) - f64::from(w[0][k]));
                        (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
                    })
                    .sum::<f64>()
            })
            .sum();
        total / n as f64
    }

    /// Reads a groom file and checks it ([`Groom::validate`]); errors name the file and
    /// the field (or the line and column of a JSON syntax error).
    pub fn read(path: &Path) -> Result<Self, ModelError> {
        let text = std::fs::read_to_string(path).map_err(|e| ModelError::io(path, e))?;
        // A field's error names the field; one of the document itself (another kind of
        // file, a field missing) says what file was expected.
        let groom: Groom = crate::json_from_str(&text).map_err(|e| {
            if e.field.is_empty() {
                invalid(
                    path,
                    "not a groom file (data_schema/groom.md)",
                    e.to_string(),
                )
            } else {
                ModelError::json(path, e)
            }
        })?;
        groom.validate(path)?;
        Ok(groom)
    }

    /// Writes the groom as compact JSON (atomically).
    pub fn write(&self, path: &Path) -> Result<(), ModelError> {
        let text = serde_json::to_vec(self)
            .map_err(|e| invalid(path, "groom", format!("cannot serialise: {e}")))?;
        facefit_mesh::write_atomic(path, |f| std::io::Write::write_all(f, &text))?;
        Ok(())
    }

    /// Checks the version, the array lengths, finiteness, radii and root coordinates;
    /// errors name `path` and the field (`root_uv[12]`).
    pub fn validate(&self, path: &Path) -> Result<(), ModelError> {
        if self.version != GROOM_VERSION {
            return Err(invalid(
                path,
                "version",
                format!(
                    "unsupported version {}, expected {GROOM_VERSION}",
                    self.version
                ),
            ));
        }
        if self.points_per_strand < 2 {
            return Err(invalid(path, "points_per_strand", "must be at least 2"));
        }
        for (r, field) in [
            (self.root_radius_cm, "root_radius_cm"),
            (self.tip_radius_cm, "tip_radius_cm"),
        ] {
            if !(r.is_finite() && r > 0.0 && r < 1.0) {
                return Err(invalid(
                    path,
                    field,
                    format!("{r}: expected 0 < radius < 1 cm"),
                ));
            }
        }
        let n = self.n_strands();
        if self.root_uv.len() != n {
            return Err(invalid(
                path,
                "root_uv",
                format!("{} entries, root_face has {n}", self.root_uv.len()),
            ));
        }
        if self.points.len() != n * self.points_per_strand {
            return Err(invalid(
                path,
                "points",
                format!(
                    "{} points, expected N·P = {n}·{} = {}",
                    self.points.len(),
                    self.points_per_strand,
                    n * self.points_per_strand
                ),
            ));
        }
        for (i, &f) in self.root_face.iter().enumerate() {
            if f as usize >= self.n_faces {
                return Err(invalid(
                    path,
                    format!("root_face[{i}]"),
                    format!("face {f} out of range (n_faces = {})", self.n_faces),
                ));
            }
        }
        for (i, uv) in self.root_uv.iter().enumerate() {
            if !uv.iter().all(|c| c.is_finite() && (0.0..=1.0).contains(c)) {
                return Err(invalid(
                    path,
                    format!("root_uv[{i}]"),
                    format!("{uv:?}: coordinates must lie in [0, 1]"),
                ));
            }
        }
        if let Some(i) = self
            .points
            .iter()
            .position(|p| !p.iter().all(|c| c.is_finite()))
        {
            return Err(invalid(path, format!("points[{i}]"), "not finite"));
        }
        Ok(())
    }

    /// Checks that the groom fits `topology` (`n_vertices`, `n_faces`, triangle roots with
    /// `u + v ≤ 1`, faces of 3 or 4 corners); errors name `path` and the field.
    pub fn check_topology(
        &self,
        topology: &Topology,
        n_vertices: usize,
        path: &Path,
    ) -> Result<(), ModelError> {
        if self.n_vertices != n_vertices || self.n_faces != topology.n_faces() {
            return Err(invalid(
                path,
                "n_vertices",
                format!(
                    "groom made for {} vertices and {} faces, the model has {n_vertices} and {}",
                    self.n_vertices,
                    self.n_faces,
                    topology.n_faces()
                ),
            ));
        }
        for (i, (&f, uv)) in self.root_face.iter().zip(&self.root_uv).enumerate() {
            match topology.face(f as usize).len() {
                4 => {}
                3 if uv[0] + uv[1] <= 1.0 + 1e-6 => {}
                3 => {
                    return Err(invalid(
                        path,
                        format!("root_uv[{i}]"),
                        format!("{uv:?}: on triangle {f}, u + v must be at most 1"),
                    ));
                }
                k => {
                    return Err(invalid(
                        path,
                        format!("root_face[{i}]"),
                        format!("face {f} has {k} corners; roots need triangles or quads"),
                    ));
                }
            }
        }
        Ok(())
    }

    /// World positions (cm) of every strand point on the mesh `positions` (`[V]`, the
    /// groom's topology, already checked with [`Groom::check_topology`]), `[N·P]`, strand
    /// by strand. `mirror`: the template's vertex symmetry ([`mirror_map`]) to place the
    /// groom mirrored along x.
    pub fn place(
        &self,
        positions: &[[f64; 3]],
        topology: &Topology,
        mirror: Option<&[u32]>,
    ) -> Vec<[f64; 3]> {
        let flip = |p: [f64; 3]| [-p[0], p[1], p[2]];
        let mirrored: Vec<[f64; 3]>;
        let x = match mirror {
            Some(sigma) => {
                mirrored = sigma.iter().map(|&s| flip(positions[s as usize])).collect();
                &mirrored
            }
            None => positions,
        };
        let normals = facefit_mesh::normals::vertex_normals(x, topology);
        let p = self.points_per_strand;
        let mut out = Vec::with_capacity(self.points.len());
        for (s, (&f, uv)) in self.root_face.iter().zip(&self.root_uv).enumerate() {
            let fr = frame(
                x,
                &normals,
                topology,
                f as usize,
                [uv[0].into(), uv[1].into()],
            );
            for q in &self.points[s * p..(s + 1) * p] {
                let w = fr.to_world([q[0].into(), q[1].into(), q[2].into()]);
                out.push(if mirror.is_some() { flip(w) } else { w });
            }
        }
        out
    }
}

/// The local frame of a root (see the module docs).
#[derive(Clone, Copy, Debug)]
pub struct Frame {
    /// Root position, cm.
    pub root: [f64; 3],
    /// Unit tangent.
    pub t: [f64; 3],
    /// Unit bitangent `n × t`.
    pub b: [f64; 3],
    /// Unit normal.
    pub n: [f64; 3],
}

impl Frame {
    /// `root + x·t + y·b + z·n`.
    pub fn to_world(&self, q: [f64; 3]) -> [f64; 3] {
        [0, 1, 2].map(|k| self.root[k] + q[0] * self.t[k] + q[1] * self.b[k] + q[2] * self.n[k])
    }

    /// Local coordinates `((p − root)·t, (p − root)·b, (p − root)·n)`.
    pub fn to_local(&self, p: [f64; 3]) -> [f64; 3] {
        let d = sub(p, self.root);
        [dot(d, self.t), dot(d, self.b), dot(d, self.n)]
    }
}

/// The frame at `(u, v)` of face `f` of the mesh `x` with vertex normals `normals`.
pub fn frame(
    x: &[[f64; 3]],
    normals: &[[f64; 3]],
    topology: &Topology,
    f: usize,
    [u, v]: [f64; 2],
) -> Frame {
    let c = topology.face(f);
    let (weights, du): (Vec<f64>, Vec<f64>) = if c.len() == 4 {
        (
            vec![(1.0 - u) * (1.0 - v), u * (1.0 - v), u * v, (1.0 - u) * v],
            vec![-(1.0 - v), 1.0 - v, v, -v],
        )
    } else {
        (vec![1.0 - u - v, u, v], vec![-1.0, 1.0, 0.0])
    };
    let mut root = [0.0; 3];
    let mut n = [0.0; 3];
    let mut e = [0.0; 3];
    for ((&vi, &w), &d) in c.iter().zip(&weights).zip(&du) {
        for k in 0..3 {
            root[k] += w * x[vi as usize][k];
            n[k] += w * normals[vi as usize][k];
            e[k] += d * x[vi as usize][k];
        }
    }
    let n = normalise(n);
    let t = normalise(sub(e, scale(n, dot(e, n))));
    let b = cross(n, t);
    Frame { root, t, b, n }
}

/// The template's vertex symmetry `σ`: `σ(v)` is the vertex nearest to the mirror image
/// `(−x, y, z)` of vertex `v` (a uniform grid of 1 cm cells; a point found within one cell
/// of the query is the nearest, since the 3×3×3 cells searched cover that ball; otherwise a
/// full scan).
pub fn mirror_map(template: &[[f64; 3]]) -> Vec<u32> {
    use std::collections::HashMap;
    const CELL: f64 = 1.0;
    let key = |p: [f64; 3]| p.map(|c| (c / CELL).floor() as i64);
    let mut grid: HashMap<[i64; 3], Vec<u32>> = HashMap::new();
    for (i, &p) in template.iter().enumerate() {
        grid.entry(key(p)).or_default().push(i as u32);
    }
    let d2 = |j: u32, q: [f64; 3]| {
        let d = sub(template[j as usize], q);
        dot(d, d)
    };
    template
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let q = [-p[0], p[1], p[2]];
            let k = key(q);
            let mut best = (f64::INFINITY, i as u32);
            for dx in -1..=1 {
                for dy in -1..=1 {
                    for dz in -1..=1 {
                        let cell = grid.get(&[k[0] + dx, k[1] + dy, k[2] + dz]);
                        for &j in cell.into_iter().flatten() {
                            let d = d2(j, q);
                            if d < best.0 {
                                best = (d, j);
                            }
                        }
                    }
                }
            }
            if best.0 > CELL * CELL {
                for j in 0..template.len() as u32 {
                    let d = d2(j, q);
                    if d < best.0 {
                        best = (d, j);
                    }
                }
            }
            best.1
        })
        .collect()
}

pub(crate) fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
pub(crate) fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
pub(crate) fn scale(a: [f64; 3], s: f64) -> [f64; 3] {
    a.map(|x| x * s)
}
pub(crate) fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
pub(crate) fn normalise(a: [f64; 3]) -> [f64; 3] {
    let l = dot(a, a).sqrt();
    if l > 0.0 {
        scale(a, 1.0 / l)
    } else {
        [0.0, 0.0, 1.0]
    }
}
