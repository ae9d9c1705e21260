//! OBJ reading and writing on the real ICT data and on hand-made files.

mod fixtures;

use std::path::Path;

use facefit_mesh::{MeshError, Topology, check_topology, parse_obj, read_obj, write_obj};
use fixtures::*;

fn parse_str(text: &str) -> Result<facefit_mesh::Mesh, MeshError> {
    parse_obj(text.as_bytes(), Path::new("test.obj"))
}

/// Asserts a parse error naming `test.obj` and `line`, with `needle` in the message.
fn assert_parse_error(text: &str, line: usize, needle: &str) {
    let err = parse_str(text).expect_err("must fail");
    let shown = err.to_string();
    assert!(
        matches!(err, MeshError::Parse { line: l, .. } if l == line),
        "expected line {line}: {shown}"
    );
    assert!(shown.starts_with(&format!("test.obj:{line}: ")), "{shown}");
    assert!(shown.contains(needle), "'{needle}' not in: {shown}");
}

#[test]
fn ict_neutral_has_the_documented_counts() {
    let mesh = read_obj(ict_neutral_path()).unwrap();
    let topo = &mesh.topology;
    assert_eq!(mesh.n_vertices(), 26_719);
    assert_eq!(topo.n_faces(), 26_384);
    let quads = topo.faces().filter(|f| f.len() == 4).count();
    let tris = topo.faces().filter(|f| f.len() == 3).count();
    assert_eq!((quads, tris), (25_836, 548));
    assert_eq!(topo.uvs.len(), 28_911);
    assert_eq!(topo.face_uvs.len(), topo.n_corners());
    assert_eq!(topo.groups.len(), 12);
    assert_eq!(topo.groups[0].name, "M_Face");
    assert_eq!(topo.groups[11].name, "M_EyeLashes");
    assert_eq!(topo.groups.iter().map(|g| g.n_faces).sum::<usize>(), 26_384);
    assert_eq!(topo.mtllib.as_deref(), Some("ICTFaceModelMaterial.mtl"));
    // First face of the file: `f 874/1 12/2 871/3 873/4`.
    assert_eq!(topo.face(0), &[873, 11, 870, 872]);
    assert_eq!(&topo.face_uvs[..4], &[0, 1, 2, 3]);
    // First vertex: `v 0 -2.48251 11.8387`, exactly as `str::parse` reads it.
    assert_eq!(
        mesh.positions[0],
        [0.0, "-2.48251".parse().unwrap(), "11.8387".parse().unwrap()]
    );
}

#[test]
fn ict_neutral_round_trips_exactly() {
    let mesh = read_obj(ict_neutral_path()).unwrap();
    let mut bytes = Vec::new();
    write_obj(&mut bytes, &mesh).unwrap();
    let back = parse_obj(&bytes, Path::new("memory.obj")).unwrap();
    assert_exact(&mesh, &back);
}

#[test]
fn every_ict_obj_shares_the_neutral_face_list() {
    let neutral = read_obj(ict_neutral_path()).unwrap();
    let paths = ict_obj_paths();
    // The neutral, 100 identity modes and 57 expressions.
    assert_eq!(paths.len(), 158);
    for path in &paths {
        let mesh = read_obj(path).unwrap();
        check_topology(&mesh, &neutral.topology, path).unwrap();
        assert_eq!(mesh.topology, neutral.topology, "{}", path.display());
    }
}

#[test]
fn float_parsing_equals_std_parse() {
    // Tokens with every syntax the grammar allows, and hard rounding cases.
    let tokens = [
        "0",
        "-0",
        "+0",
        "1",
        "-1",
        "1.",
        ".5",
        "-.5",
        "1e5",
        "1E5",
        "1e+5",
        "1e-5",
        "-2.36702e-08",
        "11.8387",
        "0.1",
        "0.30000000000000004",
        "1.7976931348623157e308",
        "4.9e-324",
        "2.2250738585072011e-308",
        "2.2250738585072014e-308",
        "9007199254740993",
        "123456789012345678901234567890",
        "0.000000000000000000000000000001",
        "1e-400",
        "7.2057594037927933e16",
        "2.47032822920623272e-324",
        "00001.5000",
    ];
    for t in tokens {
        let text = format!("v {t} 0 0\n");
        let expected: f64 = t.parse().unwrap();
        let mesh = parse_str(&text).unwrap_or_else(|e| panic!("{t}: {e}"));
        assert_eq!(mesh.positions[0][0].to_bits(), expected.to_bits(), "{t}");
    }
    // Random bit patterns in both notations Rust prints, and truncated digit strings.
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    for _ in 0..20_000 {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        let x = f64::from_bits(state);
        if !x.is_finite() {
            continue;
        }
        for t in [
            format!("{x}"),
            format!("{x:e}"),
            format!("{:.7e}", x),
            format!("{:.3}", x),
        ] {
            let mesh = parse_str(&format!("v {t} 1 2")).unwrap();
            let expected: f64 = t.parse().unwrap();
            assert_eq!(mesh.positions[0][0].to_bits(), expected.to_bits(), "{t}");
        }
    }
    // What `str::parse` rejects is rejected too.
    for t in ["1e", "e5", ".", "-", "1.2.3", "0x10", "1,5", "1e5x", "--1"] {
        assert!(t.parse::<f64>().is_err());
        assert_parse_error(&format!("v {t} 0 0\n"), 1, "coordinate x of vertex 1");
    }
}

#[test]
fn reads_all_face_forms_negative_indices_and_ignores_the_rest() {
    let text = "\
# comment
mtllib a.mtl
o object
g group
s 1
v 0 0 0 1.0
v 1 0 0 0.5 0.5 0.5
v 1 1 0
v 0 1 0
vt 0 0
vt 1 0 0
vt 1
vn 0 0 1
usemtl A
f 1 2 3 4
usemtl A
f -4 -3 -2
l 1 2
usemtl B
usemtl C
f 1//1 2//1 3//1\r
vp 0.5
";
    let mesh = parse_str(text).unwrap();
    let topo = &mesh.topology;
    assert_eq!(mesh.n_vertices(), 4);
    assert_eq!(topo.face(0), &[0, 1, 2, 3]);
    assert_eq!(topo.face(1), &[0, 1, 2]);
    assert_eq!(topo.face(2), &[0, 1, 2]);
    assert!(topo.face_uvs.is_empty());
    assert_eq!(topo.uvs, vec![[0.0, 0.0], [1.0, 0.0], [1.0, 0.0]]);
    let groups: Vec<_> = topo
        .groups
        .iter()
        .map(|g| (g.name.as_str(), g.first_face, g.n_faces))
        .collect();
    // The repeated `usemtl A` continues the run; the empty run of B is dropped.
    assert_eq!(groups, vec![("A", 0, 2), ("C", 2, 1)]);
    assert_eq!(topo.mtllib.as_deref(), Some("a.mtl"));

    let with_uvs =
        parse_str("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nf 1/1/1 2/2/1 3/-1/1\n").unwrap();
    assert_eq!(with_uvs.topology.face_uvs, vec![0, 1, 1]);
}

#[test]
fn malformed_vertex_line_names_file_and_line() {
    assert_parse_error("v 0 0 0\nv 1 2\n", 2, "coordinate z of vertex 2");
    assert_parse_error("v 0 0 0\n\nv 1 abc 3\n", 3, "found 'abc'");
}

#[test]
fn non_finite_coordinates_are_rejected_with_the_line() {
    assert_parse_error("v 0 0 0\nv nan 0 0\n", 2, "not finite");
    assert_parse_error(
        "# x\nv 0 inf 0\n",
        2,
        "coordinate y of vertex 1 is not finite",
    );
    assert_parse_error("v 0 0 -infinity\n", 1, "not finite");
    assert_parse_error("v 0 0 1e400\n", 1, "not finite");
    assert_parse_error("v 0 0 0\nvt NaN 0\n", 2, "coordinate u of UV 1 is not");
}

#[test]
fn face_index_out_of_range_names_the_line() {
    assert_parse_error(
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 2 4\n",
        5,
        "vertex 4 but the file has 3",
    );
    assert_parse_error(
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 -4\n",
        4,
        "relative vertex index -4",
    );
    assert_parse_error(
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n",
        4,
        "index 0 is invalid",
    );
    assert_parse_error(
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3/2\n",
        5,
        "texture coordinate 2",
    );
    assert_parse_error("v 0 0 0\nv 1 0 0\nf 1 2\n", 3, "2 corners");
    assert_parse_error(
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 x\n",
        4,
        "bad face corner 'x'",
    );
    assert_parse_error(
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3\n",
        5,
        "lacks a texture index",
    );
    // Indices of more digits than 64 bits hold are too large, not malformed.
    assert_parse_error(
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 99999999999999999999\n",
        4,
        "vertex index 99999999999999999999 exceeds the supported 2^32",
    );
    assert_parse_error(
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3/-99999999999999999999\n",
        5,
        "texture index -99999999999999999999 exceeds the supported 2^32",
    );
}

#[test]
fn forward_references_are_resolved_at_the_end() {
    let mesh = parse_str("f 1 2 3\nv 0 0 0\nv 1 0 0\nv 0 1 0\n").unwrap();
    assert_eq!(mesh.topology.face(0), &[0, 1, 2]);
}

#[test]
fn textured_mesh_round_trips_exactly() {
    let mesh = textured_mesh();
    let mut bytes = Vec::new();
    write_obj(&mut bytes, &mesh).unwrap();
    let back = parse_obj(&bytes, Path::new("memory.obj")).unwrap();
    assert_exact(&mesh, &back);
}

#[test]
fn writer_refuses_inconsistent_meshes_before_writing() {
    let mut mesh = textured_mesh();
    mesh.positions[2][1] = f64::NAN;
    let mut bytes = Vec::new();
    let err = write_obj(&mut bytes, &mesh).unwrap_err();
    assert!(err.to_string().contains("vertex 2"), "{err}");
    assert!(bytes.is_empty());

    let mut mesh = textured_mesh();
    mesh.topology.face_vertices[0] = 99;
    assert!(write_obj(&mut Vec::new(), &mesh).is_err());

    let mut mesh = textured_mesh();
    mesh.topology.groups[1].first_face = 0;
    assert!(write_obj(&mut Vec::new(), &mesh).is_err());
}

/// Asserts an error naming `test.obj` without a line, with every needle in the message.
fn assert_refused(bytes: &[u8], needles: &[&str]) {
    let err = parse_obj(bytes, Path::new("test.obj")).expect_err("must be refused");
    let shown = err.to_string();
    assert!(matches!(err, MeshError::Parse { line: 0, .. }), "{shown}");
    assert!(shown.starts_with("test.obj: "), "{shown}");
    for n in needles {
        assert!(shown.contains(n), "'{n}' not in: {shown}");
    }
}

#[test]
fn content_that_is_not_obj_is_refused_not_read_as_an_empty_mesh() {
    assert_refused(b"", &["empty file"]);
    assert_refused(b"\n  \n\t\n", &["empty file"]);
    // A PLY file given an .obj name, in either line-break convention.
    let mut ply = Vec::new();
    facefit_mesh::write_ply(&mut ply, &cube(), facefit_mesh::PlyEncoding::Ascii).unwrap();
    assert_refused(&ply, &["looks like a PLY file"]);
    assert_refused(b"ply\r\nformat ascii 1.0\r\n", &["looks like a PLY file"]);
    // Binary data: random bytes (NULs included), and control characters without a NUL.
    let garbage = facefit_testdata::garbage_bytes(0x2545_f491_4f6c_dd1du64, 2500);
    assert_refused(&garbage, &["not a text OBJ file", "binary data"]);
    let controls: Vec<u8> = (0..400u32)
        .map(|i| [b'a', 0x01, 0x02, b' '][i as usize % 4])
        .collect();
    assert_refused(&controls, &["not a text OBJ file", "byte 0x01 at offset 1"]);
    // Text with no OBJ statement at all, and OBJ statements without vertices.
    assert_refused(
        b"hello\nthis is a letter\n",
        &["not an OBJ file", "none of its 2 lines"],
    );
    assert_refused(b"# only a comment\ng head\n", &["no vertices"]);
    assert_refused(b"vt 0 0\nf 1/1 2/1 3/1\n", &["no vertices"]);
}

#[test]
fn real_obj_statements_and_unknown_ones_are_skipped_in_a_file_with_vertices() {
    let text = "# exported\nmtllib m.mtl\no head\ng skin\ns 1\nv 0 0 0\nv 1 0 0\nv 0 1 0\n\
        vn 0 0 1\nvt 0 0\nusemtl skin\nf 1//1 2//1 3//1\nl 1 2\np 3\nfoo bar\n\x1a";
    let mesh = parse_str(text).unwrap();
    assert_eq!(mesh.n_vertices(), 3);
    assert_eq!(mesh.topology.face(0), &[0, 1, 2]);
    assert_eq!(mesh.topology.groups[0].name, "skin");
    assert_eq!(mesh.topology.mtllib.as_deref(), Some("m.mtl"));
}

#[test]
fn a_byte_order_mark_does_not_hide_the_first_vertex() {
    let mesh = parse_obj(
        b"\xEF\xBB\xBFv 1 2 3\nv 0 0 0\nv 0 1 0\nf 1 2 3\n",
        Path::new("bom.obj"),
    )
    .unwrap();
    assert_eq!(mesh.n_vertices(), 3);
    assert_eq!(mesh.positions[0], [1.0, 2.0, 3.0]);
    assert_eq!(Topology::default().n_faces(), 0);
}
