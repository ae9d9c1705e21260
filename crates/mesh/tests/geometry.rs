//! Normals, edges and Laplacians on hand-made meshes with known answers, and on ICT.

mod fixtures;

use approx::assert_abs_diff_eq;
use facefit_mesh::{
    Edges, Topology, apply_laplacian, cotangent_laplacian, face_vector_areas, read_obj,
    uniform_laplacian, vertex_normals,
};
use fixtures::*;

#[test]
fn cube_face_areas_and_normals_point_outward() {
    let cube = cube();
    let areas = face_vector_areas(&cube.positions, &cube.topology);
    let expected = [
        [0., 0., -1.],
        [0., 0., 1.],
        [0., -1., 0.],
        [0., 1., 0.],
        [-1., 0., 0.],
        [1., 0., 0.],
    ];
    for (a, e) in areas.iter().zip(expected) {
        for k in 0..3 {
            assert_abs_diff_eq!(a[k], e[k], epsilon = 1e-15);
        }
    }
    // Each corner touches three unit faces: the normal is the normalised corner direction.
    let centre = [0.5; 3];
    for (p, n) in cube.positions.iter().zip(cube.vertex_normals()) {
        let d: Vec<f64> = (0..3).map(|k| p[k] - centre[k]).collect();
        let len = d.iter().map(|x| x * x).sum::<f64>().sqrt();
        for k in 0..3 {
            assert_abs_diff_eq!(n[k], d[k] / len, epsilon = 1e-12);
        }
    }
}

#[test]
fn flat_grid_normals_are_plus_z_or_minus_z_when_flipped() {
    let grid = grid(5, 4);
    for n in grid.vertex_normals() {
        assert_abs_diff_eq!(n[0], 0.0, epsilon = 1e-15);
        assert_abs_diff_eq!(n[1], 0.0, epsilon = 1e-15);
        assert_abs_diff_eq!(n[2], 1.0, epsilon = 1e-15);
    }
    let flipped: Vec<Vec<u32>> = grid
        .topology
        .faces()
        .map(|f| f.iter().rev().copied().collect())
        .collect();
    let topo = Topology::from_polygons(&flipped);
    for n in vertex_normals(&grid.positions, &topo) {
        assert_abs_diff_eq!(n[2], -1.0, epsilon = 1e-15);
    }
}

#[test]
fn isolated_and_degenerate_vertices_get_zero_normals() {
    let positions = vec![
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [2.0, 0.0, 0.0],
        [5.0, 5.0, 5.0],
    ];
    // A collinear (zero-area) triangle; vertex 3 has no face.
    let topo = Topology::from_polygons(&[[0u32, 1, 2]]);
    for n in vertex_normals(&positions, &topo) {
        assert_eq!(n, [0.0; 3]);
    }
}

#[test]
fn ict_normals_are_unit_and_face_outward_at_the_nose() {
    let mesh = read_obj(ict_neutral_path()).unwrap();
    let normals = mesh.vertex_normals();
    let unit = normals.iter().filter(|n| {
        let l = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        (l - 1.0).abs() < 1e-12
    });
    assert_eq!(unit.count(), mesh.n_vertices());
    // The face looks along +z: the frontmost vertex (nose tip) has a normal close to +z.
    let tip = (0..mesh.n_vertices())
        .max_by(|&a, &b| mesh.positions[a][2].total_cmp(&mesh.positions[b][2]))
        .unwrap();
    assert!(normals[tip][2] > 0.9, "{:?}", normals[tip]);
}

#[test]
fn cube_edges_are_twelve_interior_edges() {
    let edges = Edges::new(&cube().topology);
    assert_eq!(edges.len(), 12);
    assert!(edges.n_adjacent_faces.iter().all(|&n| n == 2));
    assert!(edges.boundary_edges().is_empty());
    assert!(edges.edges.windows(2).all(|w| w[0] < w[1]));
    assert!(edges.edges.iter().all(|e| e[0] < e[1]));
    assert_eq!(edges.find(2, 0), Some(1));
}

#[test]
fn grid_boundary_is_its_border() {
    let (nx, ny) = (4, 3);
    let edges = Edges::new(&grid(nx, ny).topology);
    // Horizontal and vertical edges of a 4 × 3 grid.
    assert_eq!(edges.len(), (nx * (ny + 1) + ny * (nx + 1)) as usize);
    assert_eq!(edges.boundary_edges().len(), (2 * (nx + ny)) as usize);
    let boundary = edges.boundary_vertices();
    assert_eq!(boundary.len(), (2 * (nx + ny)) as usize);
    let interior = grid_interior(nx, ny);
    assert!(
        interior
            .iter()
            .all(|&v| boundary.binary_search(&(v as u32)).is_err())
    );
}

#[test]
fn ict_edges_satisfy_euler_counts() {
    let mesh = read_obj(ict_neutral_path()).unwrap();
    let edges = Edges::new(&mesh.topology);
    // Every face side lies on exactly one edge.
    let sides: u32 = edges.n_adjacent_faces.iter().sum();
    assert_eq!(sides as usize, mesh.topology.n_corners());
    assert!(edges.non_manifold_edges().is_empty());
    assert!(!edges.boundary_edges().is_empty());
}

#[test]
fn uniform_laplacian_of_a_grid() {
    let (nx, ny) = (5, 4);
    let grid = grid(nx, ny);
    let l = uniform_laplacian(grid.n_vertices(), &grid.topology);
    let ones = vec![[1.0; 3]; grid.n_vertices()];
    for y in apply_laplacian(&l, &ones) {
        assert_eq!(y, [0.0; 3]);
    }
    // Interior vertices have degree 4, and an affine function has zero Laplacian there.
    let affine: Vec<[f64; 3]> = grid
        .positions
        .iter()
        .map(|p| [2.0 * p[0] - 3.0 * p[1] + 1.0, p[0], p[1]])
        .collect();
    let y = apply_laplacian(&l, &affine);
    for v in grid_interior(nx, ny) {
        assert_eq!(l.val_of_row(v).len(), 5);
        for x in y[v] {
            assert_abs_diff_eq!(x, 0.0, epsilon = 1e-12);
        }
    }
    // At a corner the Laplacian of x is x_i − mean: (0 − 1) + (0 − 0) = −1 for vertex 0.
    assert_abs_diff_eq!(y[0][1], -1.0, epsilon = 1e-12);
}

#[test]
fn cotangent_weights_of_a_unit_square() {
    // Quad (0, 1, 3, 2) is fanned into (0, 1, 3) and (0, 3, 2) along the diagonal 0–3.
    let grid = grid(1, 1);
    let l = cotangent_laplacian(&grid.positions, &grid.topology);
    let entry = |r: usize, c: usize| {
        let k = l
            .symbolic()
            .col_idx_of_row_raw(r)
            .iter()
            .position(|&j| j == c);
        k.map_or(0.0, |k| l.val_of_row(r)[k])
    };
    // Sides 0–1 and 0–2 are each in one triangle, opposite a 45° angle: w = ½ cot 45° = ½.
    assert_abs_diff_eq!(entry(0, 1), -0.5, epsilon = 1e-12);
    assert_abs_diff_eq!(entry(0, 2), -0.5, epsilon = 1e-12);
    // The diagonal is opposite the right angles at 1 and 2: w = ½ (cot 90° + cot 90°) = 0.
    assert_abs_diff_eq!(entry(0, 3), 0.0, epsilon = 1e-12);
    assert_abs_diff_eq!(entry(0, 0), 1.0, epsilon = 1e-12);
}

#[test]
fn cotangent_laplacian_is_symmetric_on_ict_and_rows_sum_to_zero() {
    let mesh = read_obj(ict_neutral_path()).unwrap();
    let l = cotangent_laplacian(&mesh.positions, &mesh.topology);
    assert_eq!((l.nrows(), l.ncols()), (26_719, 26_719));
    for r in 0..l.nrows() {
        let sum: f64 = l.val_of_row(r).iter().sum();
        let scale: f64 = l
            .val_of_row(r)
            .iter()
            .map(|x| x.abs())
            .sum::<f64>()
            .max(1.0);
        assert_abs_diff_eq!(sum, 0.0, epsilon = 1e-12 * scale);
    }
    let t = l.to_col_major().unwrap();
    // Symmetric: the CSC of L has the same structure and values as the CSR of L.
    assert_eq!(t.symbolic().col_ptr(), l.symbolic().row_ptr());
    assert_eq!(t.symbolic().row_idx(), l.symbolic().col_idx());
    for (a, b) in t.val().iter().zip(l.val()) {
        assert_abs_diff_eq!(a, b, epsilon = 1e-12);
    }
}
