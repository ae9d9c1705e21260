//! Properties over random inputs: exact round trips, Laplacian identities.

mod fixtures;

use std::path::Path;

use approx::assert_abs_diff_eq;
use facefit_mesh::{
    MaterialGroup, Mesh, PlyEncoding, Topology, apply_laplacian, cotangent_laplacian, parse_obj,
    parse_ply, uniform_laplacian, write_obj, write_ply,
};
use fixtures::*;
use proptest::prelude::*;

/// Any finite f64, including −0.0, subnormals and extremes.
fn finite_f64() -> impl Strategy<Value = f64> {
    prop_oneof![
        any::<f64>().prop_filter("finite", |x| x.is_finite()),
        -1e3..1e3f64,
        Just(-0.0),
        Just(f64::MIN_POSITIVE / 4.0),
        Just(f64::MAX),
    ]
}

/// Random meshes: 3..20 vertices, 1..12 faces of 3..6 corners, optional UVs, groups and
/// material library.
fn mesh_strategy() -> impl Strategy<Value = Mesh> {
    (3usize..20, 1usize..12, any::<bool>(), any::<bool>()).prop_flat_map(
        |(n_vertices, n_faces, with_uvs, with_groups)| {
            let positions =
                prop::collection::vec([finite_f64(), finite_f64(), finite_f64()], n_vertices);
            let faces =
                prop::collection::vec(prop::collection::vec(0..n_vertices as u32, 3..7), n_faces);
            let uvs = prop::collection::vec([finite_f64(), finite_f64()], 1..10);
            let corner_uv_seeds = prop::collection::vec(any::<u32>(), n_faces * 6);
            let split = 0..=n_faces;
            (positions, faces, uvs, corner_uv_seeds, split).prop_map(
                move |(positions, faces, uvs, seeds, split)| {
                    let mut topology = Topology::from_polygons(&faces);
                    if with_uvs {
                        topology.face_uvs = (0..topology.n_corners())
                            .map(|c| seeds[c] % uvs.len() as u32)
                            .collect();
                        topology.uvs = uvs;
                    }
                    if with_groups {
                        // Groups cover a suffix of the faces: [split, n) as "A", or two runs.
                        if split < n_faces {
                            topology.groups.push(MaterialGroup {
                                name: "mat A".into(),
                                first_face: split,
                                n_faces: n_faces - split,
                            });
                        }
                        if split > 0 {
                            topology.groups.insert(
                                0,
                                MaterialGroup {
                                    name: "M_B".into(),
                                    first_face: 0,
                                    n_faces: split,
                                },
                            );
                        }
                        topology.mtllib = Some("lib.mtl".into());
                    }
                    Mesh {
                        positions,
                        topology,
                    }
                },
            )
        },
    )
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    #[test]
    fn obj_round_trip_is_exact(mesh in mesh_strategy()) {
        let mut bytes = Vec::new();
        write_obj(&mut bytes, &mesh).unwrap();
        let back = parse_obj(&bytes, Path::new("p.obj")).unwrap();
        assert_exact(&mesh, &back);
    }

    #[test]
    fn ply_round_trips_are_exact(mesh in mesh_strategy()) {
        for encoding in [PlyEncoding::Ascii, PlyEncoding::BinaryLittleEndian, PlyEncoding::BinaryBigEndian] {
            let mut bytes = Vec::new();
            write_ply(&mut bytes, &mesh, encoding).unwrap();
            let back = parse_ply(&bytes, Path::new("p.ply")).unwrap();
            assert_positions_bit_exact(&mesh, &back);
            prop_assert_eq!(&back.topology.face_offsets, &mesh.topology.face_offsets);
            prop_assert_eq!(&back.topology.face_vertices, &mesh.topology.face_vertices);
            assert_corner_uvs_bit_exact(&mesh, &back);
            prop_assert_eq!(&back.topology.groups, &mesh.topology.groups);
            prop_assert_eq!(&back.topology.mtllib, &mesh.topology.mtllib);
        }
    }

    #[test]
    fn laplacian_rows_sum_to_zero_and_kill_constants(
        mesh in mesh_strategy(),
        c in [-10.0..10.0f64, -10.0..10.0f64, -10.0..10.0f64],
        coords in prop::collection::vec([-10.0..10.0f64, -10.0..10.0f64, -10.0..10.0f64], 20),
    ) {
        let positions: Vec<[f64; 3]> = coords[..mesh.n_vertices()].to_vec();
        let constant = vec![c; mesh.n_vertices()];
        let laplacians = [
            uniform_laplacian(mesh.n_vertices(), &mesh.topology),
            cotangent_laplacian(&positions, &mesh.topology),
        ];
        for l in laplacians {
            for r in 0..l.nrows() {
                let row = l.val_of_row(r);
                let scale = row.iter().map(|x| x.abs()).sum::<f64>().max(1.0);
                assert_abs_diff_eq!(row.iter().sum::<f64>(), 0.0, epsilon = 1e-12 * scale);
            }
            for (r, y) in apply_laplacian(&l, &constant).iter().enumerate() {
                let scale = l.val_of_row(r).iter().map(|x| x.abs()).sum::<f64>().max(1.0) * 10.0;
                for &x in y {
                    assert_abs_diff_eq!(x, 0.0, epsilon = 1e-12 * scale);
                }
            }
        }
    }

    /// On a planar grid with jittered quads, in a random plane, the cotangent
    /// Laplacian of any affine function vanishes at interior vertices. A jitter of ±0.2 per
    /// axis moves a corner at most 0.57 towards the opposite diagonal (0.71 away), so every
    /// quad stays convex and its fan triangles keep their orientation.
    #[test]
    fn cotangent_laplacian_of_affine_functions_vanishes_inside_planar_meshes(
        jitter in prop::collection::vec([-0.2..0.2f64, -0.2..0.2f64], 30),
        a in [-5.0..5.0f64, -5.0..5.0f64, -5.0..5.0f64, -5.0..5.0f64],
        angle in 0.0..std::f64::consts::TAU,
    ) {
        let (nx, ny) = (5, 4);
        let grid = grid(nx, ny);
        let (s, c) = angle.sin_cos();
        let positions: Vec<[f64; 3]> = grid.positions.iter().enumerate().map(|(i, p)| {
            let (x, y) = (p[0] + jitter[i][0], p[1] + jitter[i][1]);
            // The plane spanned by (c, 0, s) and (0, 1, 0).
            [c * x, y, s * x]
        }).collect();
        let f: Vec<[f64; 3]> = positions.iter().map(|p| {
            let v = a[0] * p[0] + a[1] * p[1] + a[2] * p[2] + a[3];
            [v, p[0], p[2]]
        }).collect();
        let l = cotangent_laplacian(&positions, &grid.topology);
        let y = apply_laplacian(&l, &f);
        for v in grid_interior(nx, ny) {
            for x in y[v] {
                assert_abs_diff_eq!(x, 0.0, epsilon = 1e-9);
            }
        }
    }
}
