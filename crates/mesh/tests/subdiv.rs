//! Catmull-Clark stencils: hand-checked small meshes, the ICT counts, and the algebraic
//! properties every stencil must have (linear, affine, translation-equivariant).

use approx::assert_abs_diff_eq;
use facefit_mesh::{Mesh, Subdivider, Topology, subdivide};
use proptest::prelude::*;

/// Unit cube [0,1]³ with outward-facing quads.
fn cube() -> Mesh {
    let positions = (0..8)
        .map(|i| [(i & 1) as f64, ((i >> 1) & 1) as f64, ((i >> 2) & 1) as f64])
        .collect();
    let faces: [[u32; 4]; 6] = [
        [0, 2, 3, 1], // z = 0
        [4, 5, 7, 6], // z = 1
        [0, 1, 5, 4], // y = 0
        [2, 6, 7, 3], // y = 1
        [0, 4, 6, 2], // x = 0
        [1, 3, 7, 5], // x = 1
    ];
    Mesh {
        positions,
        topology: Topology::from_polygons(&faces),
    }
}

fn assert_point(actual: [f64; 3], expected: [f64; 3]) {
    for d in 0..3 {
        assert_abs_diff_eq!(actual[d], expected[d], epsilon = 1e-12);
    }
}

#[test]
fn cube_refined_once_has_26_vertices_24_quads_and_textbook_positions() {
    let m = subdivide(&cube(), 1).unwrap();
    // V + E + F = 8 + 12 + 6 vertices; one quad per corner, 6 × 4.
    assert_eq!(m.n_vertices(), 26);
    assert_eq!(m.topology.n_faces(), 24);
    assert!(m.topology.faces().all(|f| f.len() == 4));
    // Centre the cube at the origin to read the numbers: corners at ±1/2.
    // Corner (valence 3): Q = mean of 3 face centres = (1/6, 1/6, 1/6)·(sign), i.e. each face
    // centre has one coordinate ±1/2 and two 0, so Q = ±1/6 per axis; R = mean of 3 edge
    // midpoints, each with two coordinates ±1/2 and one 0, so R = ±1/3 per axis; S = ±1/2.
    // (Q + 2R + 0·S)/3 = (1/6 + 2/3)/3 = 5/18 per axis, so the new corner is at ±5/18,
    // that is 5/9 of the old half-size (the textbook 5/9 shrink of a cube's corner).
    // Edge point (v1 + v2 + f1 + f2)/4 of the edge along x at y = z = −1/2: ends
    // (±1/2, −1/2, −1/2), face centres (0, −1/2, 0) and (0, 0, −1/2), so
    // (0, −3/2, −3/2)/4 = (0, −3/8, −3/8).
    // Face point: the face centre, e.g. (0, 0, −1/2).
    let c = |p: [f64; 3]| [p[0] - 0.5, p[1] - 0.5, p[2] - 0.5];
    for v in 0..8 {
        let s = cube().positions[v].map(|x| if x > 0.5 { 1.0 } else { -1.0 });
        assert_point(c(m.positions[v]), s.map(|x| x * 5.0 / 18.0));
    }
    // Edge points come next (12), each with one zero coordinate and two ±3/8.
    for e in 8..20 {
        let p = c(m.positions[e]);
        let mut a: Vec<f64> = p.iter().map(|x| x.abs()).collect();
        a.sort_by(f64::total_cmp);
        assert_point([a[0], a[1], a[2]], [0.0, 0.375, 0.375]);
    }
    // Face points last (6), in face order: face 0 is z = 0.
    assert_point(c(m.positions[20]), [0.0, 0.0, -0.5]);
    assert_point(c(m.positions[21]), [0.0, 0.0, 0.5]);
    // Child quad 0 of face 0 = [vertex 0, edge(0,2), face 0, edge(1,0)].
    let f0 = m.topology.face(0);
    assert_eq!(f0[0], 0);
    assert_eq!(f0[2], 20);
    assert_point(c(m.positions[f0[1] as usize]), [-0.375, 0.0, -0.375]);
    assert_point(c(m.positions[f0[3] as usize]), [0.0, -0.375, -0.375]);
}

#[test]
fn single_open_quad_uses_the_boundary_rules() {
    // Unit square, one face: every edge is a boundary edge and every vertex a corner of one
    // face. Boundary edges are creases, so edge points are midpoints; with smooth boundaries
    // (EDGE_ONLY) a valence-2 corner takes the crease rule (6v + e1 + e2)/8, it does not stay
    // put. Corner (0,0) with neighbours (1,0), (0,1): (6·0 + 1, 6·0 + 1)/8 = (1/8, 1/8).
    let quad = Mesh {
        positions: vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 1.0, 0.0],
            [0.0, 1.0, 0.0],
        ],
        topology: Topology::from_polygons(&[[0u32, 1, 2, 3]]),
    };
    let m = subdivide(&quad, 1).unwrap();
    assert_eq!(m.n_vertices(), 9);
    assert_eq!(m.topology.n_faces(), 4);
    assert_point(m.positions[0], [0.125, 0.125, 0.0]);
    assert_point(m.positions[1], [0.875, 0.125, 0.0]);
    assert_point(m.positions[2], [0.875, 0.875, 0.0]);
    assert_point(m.positions[3], [0.125, 0.875, 0.0]);
    // Edges in corner order: (0,1), (1,2), (2,3), (3,0): midpoints.
    assert_point(m.positions[4], [0.5, 0.0, 0.0]);
    assert_point(m.positions[5], [1.0, 0.5, 0.0]);
    assert_point(m.positions[6], [0.5, 1.0, 0.0]);
    assert_point(m.positions[7], [0.0, 0.5, 0.0]);
    assert_point(m.positions[8], [0.5, 0.5, 0.0]);
    assert_eq!(m.topology.face(1), &[1, 5, 8, 4]);
}

#[test]
fn single_open_triangle_uses_the_boundary_rules() {
    // Triangle (0,0), (3,0), (0,3): face point = centroid (1,1); edge points = midpoints;
    // vertex (0,0) with boundary neighbours (3,0), (0,3): (3/8, 3/8); vertex (3,0) with
    // (0,0), (0,3): ((18 + 0 + 0)/8, 3/8) = (9/4, 3/8).
    let tri = Mesh {
        positions: vec![[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 3.0, 0.0]],
        topology: Topology::from_polygons(&[[0u32, 1, 2]]),
    };
    let m = subdivide(&tri, 1).unwrap();
    assert_eq!(m.n_vertices(), 7);
    assert_eq!(m.topology.n_faces(), 3);
    assert!(m.topology.faces().all(|f| f.len() == 4));
    assert_point(m.positions[0], [0.375, 0.375, 0.0]);
    assert_point(m.positions[1], [2.25, 0.375, 0.0]);
    assert_point(m.positions[2], [0.375, 2.25, 0.0]);
    assert_point(m.positions[3], [1.5, 0.0, 0.0]);
    assert_point(m.positions[4], [1.5, 1.5, 0.0]);
    assert_point(m.positions[5], [0.0, 1.5, 0.0]);
    assert_point(m.positions[6], [1.0, 1.0, 0.0]);
}

#[test]
fn interior_vertex_of_a_quad_grid_uses_the_smooth_rule() {
    // 2×2 quads on a 3×3 grid, centre vertex lifted to z = 1. Its vertex point:
    // (n−2)/n·v + Σe/n² + Σf/n² with n = 4: z = 1/2 + 0 + 4·(1/4)/16 = 9/16.
    let mut positions = Vec::new();
    for y in 0..3 {
        for x in 0..3 {
            positions.push([x as f64, y as f64, if x == 1 && y == 1 { 1.0 } else { 0.0 }]);
        }
    }
    let faces: Vec<[u32; 4]> = (0..2)
        .flat_map(|y| (0..2).map(move |x| (3 * y + x) as u32))
        .map(|v| [v, v + 1, v + 4, v + 3])
        .collect();
    let m = subdivide(
        &Mesh {
            positions,
            topology: Topology::from_polygons(&faces),
        },
        1,
    )
    .unwrap();
    assert_point(m.positions[4], [1.0, 1.0, 9.0 / 16.0]);
    // Interior edge (4, 5): (v1 + v2 + f1 + f2)/4 with face centres at z = 1/4:
    // z = (1 + 0 + 1/4 + 1/4)/4 = 3/8, at (3/2, 1).
    let e = m
        .positions
        .iter()
        .find(|p| (p[0] - 1.5).abs() < 1e-12 && (p[1] - 1.0).abs() < 1e-12)
        .unwrap();
    assert_point(*e, [1.5, 1.0, 0.375]);
}

#[test]
fn uvs_are_refined_linearly_per_corner() {
    let mut quad = Topology::from_polygons(&[[0u32, 1, 2, 3]]);
    quad.uvs = vec![[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]];
    quad.face_uvs = vec![0, 1, 2, 3];
    let s = Subdivider::new(&quad, 2, 4).unwrap();
    let t = s.refined_topology();
    assert_eq!(t.face_uvs.len(), t.face_vertices.len());
    // Linear UVs on a unit square: the level-2 UVs are the 5×5 grid of multiples of 1/4.
    assert_eq!(t.uvs.len(), 25);
    for uv in &t.uvs {
        for x in uv {
            assert_abs_diff_eq!((x * 4.0).round(), x * 4.0, epsilon = 1e-12);
        }
    }
}

/// Faces of under three corners, out-of-range vertices and repeated corners are errors.
#[test]
fn invalid_topology_is_an_error_not_a_panic() {
    let t = Topology::from_polygons(&[[0u32, 1, 7]]);
    let err = Subdivider::new(&t, 1, 3).unwrap_err().to_string();
    assert!(err.contains("vertex 7"), "{err}");
    let t = Topology::from_polygons(&[[0u32, 1]]);
    assert!(Subdivider::new(&t, 1, 3).is_err());
    // A vertex at two corners of one face (a triangle written as a quad), after a good face.
    let t = Topology::from_polygons(&[vec![0u32, 1, 2], vec![1, 3, 2, 2]]);
    assert_eq!(t.repeated_corner(), Some((1, 2)));
    let err = Subdivider::new(&t, 1, 4).unwrap_err().to_string();
    assert!(
        err.contains("face 1 names vertex 2 at more than one corner ([1, 3, 2, 2])"),
        "{err}"
    );
    let t = Topology::from_polygons(&[vec![0u32, 1, 2], vec![1, 3, 2]]);
    assert_eq!(t.repeated_corner(), None);
    assert!(Subdivider::new(&t, 1, 4).is_ok());
}

/// Minimal OBJ reader (v, vt and f lines) for the ICT template.
fn read_ict_neutral() -> Mesh {
    let path = facefit_testdata::ict_dir().join("generic_neutral_mesh.obj");
    let text = std::fs::read_to_string(&path).expect("read ICT neutral");
    let (mut positions, mut polygons) = (Vec::new(), Vec::<Vec<u32>>::new());
    for line in text.lines() {
        let mut it = line.split_whitespace();
        match it.next() {
            Some("v") => {
                let p: Vec<f64> = it.take(3).map(|x| x.parse().expect("float")).collect();
                positions.push([p[0], p[1], p[2]]);
            }
            Some("f") => polygons.push(
                it.map(|c| c.split('/').next().unwrap().parse::<u32>().unwrap() - 1)
                    .collect(),
            ),
            _ => {}
        }
    }
    Mesh {
        positions,
        topology: Topology::from_polygons(&polygons),
    }
}

#[test]
fn ict_levels_1_to_3_have_the_expected_counts() {
    let mesh = read_ict_neutral();
    let expected = [
        (106_117, 104_988),
        (422_121, 419_952),
        (1_684_057, 1_679_808),
    ];
    for (level, (n_v, n_f)) in (1..=3).zip(expected) {
        let s = Subdivider::new(&mesh.topology, level, mesh.n_vertices()).unwrap();
        assert_eq!(s.n_refined_vertices(), n_v, "level {level}");
        let t = s.refined_topology();
        assert_eq!(t.n_faces(), n_f, "level {level}");
        assert!(t.faces().all(|f| f.len() == 4));
        let f = s.features();
        assert_eq!(f.boundary_edges, 1040);
        assert_eq!(f.non_manifold_edges, 0);
        assert_eq!(f.non_manifold_vertices, 0);
        if level == 3 {
            row_sums_are_one(&s);
        }
    }
}

fn row_sums_are_one(s: &Subdivider) {
    let m = s.stencil();
    let ptr = m.symbolic().row_ptr();
    for i in 0..m.nrows() {
        let sum: f64 = m.val()[ptr[i]..ptr[i + 1]].iter().sum();
        assert_abs_diff_eq!(sum, 1.0, epsilon = 1e-12);
    }
}

/// A small mixed mesh with boundary, a triangle fan and an extraordinary vertex: an open
/// pentagon-ish fan of 5 triangles around vertex 0 next to a strip of quads.
fn mixed() -> Topology {
    Topology::from_polygons(&[
        vec![0u32, 1, 2],
        vec![0, 2, 3],
        vec![0, 3, 4],
        vec![0, 4, 5],
        vec![0, 5, 1],
        vec![1, 6, 7, 2],
        vec![2, 7, 8, 3],
        vec![3, 8, 9, 4],
    ])
}

const MIXED_V: usize = 10;

fn points(n: usize) -> impl Strategy<Value = Vec<[f64; 3]>> {
    prop::collection::vec(prop::array::uniform3(-10.0f64..10.0), n)
}

proptest! {
    #[test]
    fn stencil_is_linear(a in points(MIXED_V), b in points(MIXED_V), c in -5.0f64..5.0) {
        let s = Subdivider::new(&mixed(), 2, MIXED_V).unwrap();
        let sum: Vec<[f64; 3]> = a.iter().zip(&b).map(|(p, q)| [p[0] + q[0], p[1] + q[1], p[2] + q[2]]).collect();
        let scaled: Vec<[f64; 3]> = a.iter().map(|p| p.map(|x| c * x)).collect();
        let (sa, sb, ssum, sscaled) = (s.apply(&a), s.apply(&b), s.apply(&sum), s.apply(&scaled));
        for i in 0..sa.len() {
            for d in 0..3 {
                prop_assert!((ssum[i][d] - sa[i][d] - sb[i][d]).abs() < 1e-10);
                prop_assert!((sscaled[i][d] - c * sa[i][d]).abs() < 1e-10);
            }
        }
    }

    #[test]
    fn translated_copy_gives_translated_result(a in points(MIXED_V), t in prop::array::uniform3(-50.0f64..50.0)) {
        let s = Subdivider::new(&mixed(), 3, MIXED_V).unwrap();
        let moved: Vec<[f64; 3]> = a.iter().map(|p| [p[0] + t[0], p[1] + t[1], p[2] + t[2]]).collect();
        let (sa, sm) = (s.apply(&a), s.apply(&moved));
        for i in 0..sa.len() {
            for d in 0..3 {
                prop_assert!((sm[i][d] - sa[i][d] - t[d]).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn batch_product_equals_per_mesh_products(meshes in prop::collection::vec(points(MIXED_V), 1..9)) {
        let s = Subdivider::new(&mixed(), 2, MIXED_V).unwrap();
        let n = meshes.len();
        // [V, 3N] row-major: vertex j holds (x, y, z) of mesh 0, then mesh 1, ...
        let mut batch = vec![0.0; MIXED_V * 3 * n];
        for (k, m) in meshes.iter().enumerate() {
            for (j, p) in m.iter().enumerate() {
                batch[j * 3 * n + 3 * k..][..3].copy_from_slice(p);
            }
        }
        let out = s.apply_rows(&batch, 3 * n);
        for (k, m) in meshes.iter().enumerate() {
            let single = s.apply(m);
            for (i, p) in single.iter().enumerate() {
                for d in 0..3 {
                    prop_assert!((out[i * 3 * n + 3 * k + d] - p[d]).abs() < 1e-12);
                }
            }
        }
    }
}

#[test]
fn mixed_mesh_rows_sum_to_one_at_every_level() {
    for level in 0..=3 {
        row_sums_are_one(&Subdivider::new(&mixed(), level, MIXED_V).unwrap());
    }
}

#[test]
fn non_manifold_edge_is_reported_and_kept_sharp() {
    // Three quads sharing the edge (0, 1): a "fin". OpenSubdiv makes that edge infinitely
    // sharp, so its edge point is the midpoint.
    let t = Topology::from_polygons(&[[0u32, 1, 2, 3], [1, 0, 4, 5], [0, 1, 6, 7]]);
    let positions: Vec<[f64; 3]> = vec![
        [0.0, 0.0, 0.0],
        [2.0, 0.0, 0.0],
        [2.0, 1.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, -1.0, 0.0],
        [2.0, -1.0, 0.0],
        [2.0, 0.0, 1.0],
        [0.0, 0.0, 1.0],
    ];
    let s = Subdivider::new(&t, 1, 8).unwrap();
    assert_eq!(s.features().non_manifold_edges, 1);
    let m = s.apply(&positions);
    assert_point(m[8], [1.0, 0.0, 0.0]);
}
