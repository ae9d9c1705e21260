//! PLY reading and writing: round trips in all encodings, foreign layouts, hostile input.

mod fixtures;

use std::path::Path;
use std::time::{Duration, Instant};

use facefit_mesh::{MeshError, PlyEncoding, parse_ply, read_obj, write_ply};
use fixtures::*;

const ENCODINGS: [PlyEncoding; 3] = [
    PlyEncoding::Ascii,
    PlyEncoding::BinaryLittleEndian,
    PlyEncoding::BinaryBigEndian,
];

fn to_ply(mesh: &facefit_mesh::Mesh, encoding: PlyEncoding) -> Vec<u8> {
    let mut bytes = Vec::new();
    write_ply(&mut bytes, mesh, encoding).unwrap();
    bytes
}

fn parse(bytes: &[u8]) -> Result<facefit_mesh::Mesh, MeshError> {
    parse_ply(bytes, Path::new("test.ply"))
}

/// Asserts a parse error naming `test.ply` with every needle in the message.
fn assert_error(bytes: &[u8], needles: &[&str]) {
    let err = parse(bytes).expect_err("must fail");
    let shown = err.to_string();
    assert!(matches!(err, MeshError::Parse { .. }), "{shown}");
    assert!(shown.starts_with("test.ply:"), "{shown}");
    // A line is shown only where it is known, so never as line 0.
    assert!(!shown.starts_with("test.ply:0:"), "{shown}");
    for n in needles {
        assert!(shown.contains(n), "'{n}' not in: {shown}");
    }
}

#[test]
fn ict_neutral_round_trips_in_every_encoding() {
    let mesh = read_obj(ict_neutral_path()).unwrap();
    for encoding in ENCODINGS {
        let back = parse(&to_ply(&mesh, encoding)).unwrap();
        assert_positions_bit_exact(&mesh, &back);
        assert_eq!(back.topology.face_offsets, mesh.topology.face_offsets);
        assert_eq!(back.topology.face_vertices, mesh.topology.face_vertices);
        // UVs are written per corner, so only the values per corner survive.
        assert_corner_uvs_bit_exact(&mesh, &back);
        assert_eq!(back.topology.groups, mesh.topology.groups);
        assert_eq!(back.topology.mtllib, mesh.topology.mtllib);
    }
}

#[test]
fn mesh_without_uvs_round_trips_exactly() {
    let mesh = cube();
    for encoding in ENCODINGS {
        let back = parse(&to_ply(&mesh, encoding)).unwrap();
        assert_exact(&mesh, &back);
    }
}

#[test]
fn reads_float_vertices_int_indices_and_vertex_uvs() {
    let text = "ply\nformat ascii 1.0\ncomment made by hand\nelement vertex 3\n\
        property float x\nproperty float y\nproperty float z\nproperty float s\nproperty float t\n\
        property uchar red\nelement face 1\nproperty list uchar int vertex_index\n\
        element edge 1\nproperty int vertex1\nproperty int vertex2\nend_header\n\
        0 0 0 0 0 255\n1.5 0 0 1 0 0\n0 0.1 0 0 1 7\n3 0 1 2\n0 1\n";
    let mesh = parse(text.as_bytes()).unwrap();
    assert_eq!(mesh.positions[1], [1.5, 0.0, 0.0]);
    // A float widens exactly: 0.1f32 as f64, not 0.1.
    assert_eq!(mesh.positions[2][1], f64::from(0.1f32));
    assert_eq!(mesh.topology.face(0), &[0, 1, 2]);
    assert_eq!(mesh.topology.uvs, vec![[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]);
    assert_eq!(mesh.topology.face_uvs, vec![0, 1, 2]);
}

#[test]
fn ascii_without_a_final_line_break_is_read() {
    let text = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n\
        property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n\
        0 0 0\n1 0 0\n0 1 0\n3 0 1 2";
    let mesh = parse(text.as_bytes()).unwrap();
    assert_eq!(mesh.topology.face(0), &[0, 1, 2]);
}

#[test]
fn reads_binary_big_endian_written_by_hand() {
    let mut bytes = b"ply\nformat binary_big_endian 1.0\nelement vertex 3\nproperty double x\n\
        property double y\nproperty double z\nelement face 1\n\
        property list uchar uint vertex_indices\nend_header\n"
        .to_vec();
    for p in [[0.0f64, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.25]] {
        for x in p {
            bytes.extend_from_slice(&x.to_be_bytes());
        }
    }
    bytes.push(3);
    for v in [0u32, 1, 2] {
        bytes.extend_from_slice(&v.to_be_bytes());
    }
    let mesh = parse(&bytes).unwrap();
    assert_eq!(mesh.positions[2], [0.0, 1.0, 0.25]);
    assert_eq!(mesh.topology.face(0), &[0, 1, 2]);
}

#[test]
fn truncated_binary_names_the_element_and_index() {
    let mesh = read_obj(ict_neutral_path()).unwrap();
    let bytes = to_ply(&mesh, PlyEncoding::BinaryLittleEndian);
    // Cut inside the face data: the guard passes (each face needs ≥ 1 byte), the reader
    // runs out of data.
    let cut = &bytes[..bytes.len() - 1000];
    assert_error(
        cut,
        &["element 'face' ", "of 26384", "unexpected end of data"],
    );
    // Cut inside the vertices: the fixed vertex size already exceeds the data left.
    let header_len = bytes
        .windows(11)
        .position(|w| w == b"end_header\n")
        .unwrap()
        + 11;
    let cut = &bytes[..header_len + 24 * 100 + 5];
    assert_error(cut, &["element 'vertex' claims 26719 items"]);
}

#[test]
fn truncated_ascii_names_the_element_and_line() {
    let bytes = to_ply(&cube(), PlyEncoding::Ascii);
    let text = String::from_utf8(bytes).unwrap();
    let header_lines = text.lines().position(|l| l == "end_header").unwrap() + 1;
    // Keep the 8 vertex lines and 3 of the 6 face lines: enough bytes for the size guard
    // (2 per property), so the reader itself meets the end of the file at face 3.
    let keep: Vec<&str> = text.lines().take(header_lines + 8 + 3).collect();
    let cut = format!("{}\n", keep.join("\n"));
    let line = header_lines + 8 + 4;
    assert_error(
        cut.as_bytes(),
        &[
            &format!(":{line}:"),
            "the file ends after 3 of the 6 faces the header declares",
        ],
    );
}

#[test]
fn hostile_vertex_count_fails_fast_without_allocating() {
    let mut bytes = b"ply\nformat binary_little_endian 1.0\nelement vertex 1000000000000\n\
        property double x\nproperty double y\nproperty double z\nend_header\n"
        .to_vec();
    bytes.extend_from_slice(&[0u8; 48]);
    let start = Instant::now();
    let err = parse(&bytes).unwrap_err();
    assert!(
        start.elapsed() < Duration::from_millis(100),
        "{:?}",
        start.elapsed()
    );
    let shown = err.to_string();
    assert!(matches!(err, MeshError::Parse { line: 3, .. }), "{shown}");
    assert!(
        shown.contains("element 'vertex' claims 1000000000000 items"),
        "{shown}"
    );
    // Same in ASCII, and for a count that does not fit 64 bits.
    let ascii = b"ply\nformat ascii 1.0\nelement vertex 1000000000000\nproperty float x\n\
        property float y\nproperty float z\nend_header\n0 0 0\n";
    assert_error(ascii, &["claims 1000000000000 items"]);
    let huge = b"ply\nformat ascii 1.0\nelement vertex 99999999999999999999999\nend_header\n";
    assert_error(huge, &["no valid count"]);
    // Elements without properties cannot be used to loop forever either.
    let empty = b"ply\nformat binary_little_endian 1.0\nelement junk 1000000000000\nend_header\n";
    assert_error(empty, &["element 'junk' claims"]);
}

#[test]
fn bad_headers_and_data_are_rejected() {
    assert_error(b"plx\n", &["not a PLY file"]);
    assert_error(
        b"ply\nformat ascii 1.0\nelement vertex 1\n",
        &["no 'end_header'"],
    );
    assert_error(
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\nend_header\n0\n",
        &["unknown property type"],
    );
    let inf = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n\
        property float z\nend_header\n0 1e999 0\n";
    assert_error(inf, &[":8:", "vertex 0: non-finite"]);
    let mut nan = b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty double x\n\
        property double y\nproperty double z\nend_header\n"
        .to_vec();
    for x in [0.0, 0.0, 0.0, 1.0, f64::NAN, 0.0] {
        nan.extend_from_slice(&f64::to_le_bytes(x));
    }
    assert_error(
        &nan,
        &["element 'vertex' 1 of 2: non-finite coordinate [1, NaN, 0]"],
    );
    let out_of_range = b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n\
        property float y\nproperty float z\nelement face 2\nproperty list uchar int vertex_indices\n\
        end_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n3 0 1 3\n";
    assert_error(
        out_of_range,
        &[":14:", "face 1: vertex index 3 out of range"],
    );
    let negative = b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n\
        property float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\n\
        end_header\n0 0 0\n1 0 0\n0 1 0\n3 0 -1 2\n";
    assert_error(
        negative,
        &[
            ":13:",
            "vertex index -1 out of range (the header declares 3 vertices; expected 0 to 2",
        ],
    );
    let float_indices = b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n\
        property float y\nproperty float z\nelement face 1\nproperty list uchar float vertex_indices\n\
        end_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n";
    assert_error(float_indices, &["integer list"]);
    let no_z = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n\
        end_header\n0 0\n";
    assert_error(no_z, &[":3:", "vertex element has no property z"]);
}

/// An ASCII cube with `n_vertices` declared in the header and `vertex_lines` vertex lines
/// (of its 8), then its 6 quads: the header is 9 lines, vertex `i` is on line 10 + i.
fn ascii_cube(n_vertices: usize, vertex_lines: usize) -> String {
    let mut text = format!(
        "ply\nformat ascii 1.0\nelement vertex {n_vertices}\nproperty float x\n\
         property float y\nproperty float z\nelement face 6\n\
         property list uchar int vertex_indices\nend_header\n"
    );
    let mesh = cube();
    for p in mesh.positions.iter().take(vertex_lines) {
        text += &format!("{} {} {}\n", p[0], p[1], p[2]);
    }
    for f in mesh.topology.faces() {
        let corners: Vec<String> = f.iter().map(u32::to_string).collect();
        text += &format!("{} {}\n", f.len(), corners.join(" "));
    }
    text
}

#[test]
fn ascii_errors_name_line_element_and_expected_layout_in_plain_words() {
    let good = ascii_cube(8, 8);
    assert_eq!(parse(good.as_bytes()).unwrap().n_vertices(), 8);
    let internals = [
        "Couldn't parse",
        "String:",
        "Error:",
        "expected one of",
        "Some(",
    ];
    let check = |text: &str, needles: &[&str]| {
        assert_error(text.as_bytes(), needles);
        let shown = parse(text.as_bytes()).unwrap_err().to_string();
        for i in internals {
            assert!(!shown.contains(i), "'{i}' in: {shown}");
        }
    };
    // A word that is not a number.
    let bad_number = good.replacen("\n0 0 0\n", "\nx 0 0\n", 1);
    check(
        &bad_number,
        &["test.ply:10: vertex 0: 'x' is not a number; expected 3 numbers x y z"],
    );
    // Too few vertex lines for the count: the first face line is read as vertex 8.
    let first_face = good.lines().nth(9 + 8).unwrap();
    check(
        &ascii_cube(10, 8),
        &[
            "test.ply:18: vertex 8: 5 values",
            first_face,
            "expected 3 numbers x y z",
            "looks like a face: the header declares 10 vertices; does the file hold fewer?",
        ],
    );
    // More vertex lines than the count: vertex 6 is read as face 0.
    check(
        &ascii_cube(6, 8),
        &[
            "test.ply:16: face 0: 3 values",
            "expected a corner count n, then n vertex indices",
            "looks like a vertex: the header declares 6 vertices; does the file hold more?",
        ],
    );
    // Whole numbers, their ranges and counts that do not match the values.
    check(
        &good.replacen("4 0 2 3 1", "4 0 2 3 1.5", 1),
        &["'1.5' is not a whole number (property vertex_indices, of type int)"],
    );
    let faces_at = good.find("\n4 ").unwrap() + 1;
    let mut over = good.clone();
    over.replace_range(faces_at..faces_at + 1, "300");
    check(
        &over,
        &["300 does not fit property vertex_indices, of type uchar"],
    );
    let mut short = good.clone();
    short.replace_range(faces_at..faces_at + 1, "5");
    check(&short, &["face 0: 5 values", "for a list of 5"]);
    // Lines after everything the header declares.
    check(
        &format!("{good}3 0 1 2\n"),
        &[
            "test.ply:24: '3 0 1 2' follows all the data the header declares",
            "looks like one more face",
        ],
    );
    assert!(parse(format!("{good}\n  \n").as_bytes()).is_ok());
    // The format line.
    check(
        &good.replace("format ascii", "format binary_middle_endian"),
        &[
            "test.ply:2: unknown PLY format 'binary_middle_endian' (expected ascii, \
             binary_little_endian or binary_big_endian)",
        ],
    );
    check(
        &good.replace("format ascii 1.0", "format"),
        &["names no format"],
    );
}

#[test]
fn files_without_vertices_or_not_ply_are_refused() {
    let empty = "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n\
        property float z\nend_header\n";
    assert_error(empty.as_bytes(), &["declares 0 vertices"]);
    let none = "ply\nformat ascii 1.0\nelement junk 1\nproperty float a\nend_header\n1\n";
    assert_error(none.as_bytes(), &["no 'vertex' element"]);
    let mut obj = Vec::new();
    facefit_mesh::write_obj(&mut obj, &cube()).unwrap();
    assert_error(&obj, &["not a PLY file", "looks like an OBJ file"]);
}

/// A file cut inside its header is called truncated, with the line it ends in, rather than
/// read as a header line with an unknown keyword (`end_he`) or a bad count (`element fac`).
#[test]
fn a_header_cut_short_is_called_truncated() {
    let bytes = to_ply(&cube(), PlyEncoding::BinaryLittleEndian);
    let header_len = bytes
        .windows(11)
        .position(|w| w == b"end_header\n")
        .unwrap();
    let text = std::str::from_utf8(&bytes[..header_len]).unwrap();
    let face_at = text.find("element face").unwrap();
    for (cut, inside) in [
        (header_len + 6, "'end_he'"),
        (face_at + 11, "'element fac'"),
    ] {
        let line = std::str::from_utf8(&bytes[..cut]).unwrap().lines().count();
        assert_error(
            &bytes[..cut],
            &[
                &format!("test.ply:{line}:"),
                "truncated: the file ends inside the PLY header",
                inside,
                "no 'end_header' line",
            ],
        );
    }
    // A complete last header line without its line break is still read.
    let no_break = b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nend_header";
    assert_error(no_break, &["declares 0 vertices"]);
}

/// Binary data past the elements the header counts (a face count written too low) is
/// refused, saying how many more elements the bytes hold, instead of dropping them; a
/// trailing line break is still accepted.
#[test]
fn binary_data_beyond_the_declared_counts_is_refused() {
    for encoding in [
        PlyEncoding::BinaryLittleEndian,
        PlyEncoding::BinaryBigEndian,
    ] {
        let bytes = to_ply(&cube(), encoding);
        let at = bytes
            .windows(15)
            .position(|w| w == b"element face 6\n")
            .unwrap();
        let mut low = bytes.clone();
        low[at + 13] = b'4';
        assert_error(
            &low,
            &[
                "bytes follow all the data the header declares (8 vertices, 4 faces)",
                "they hold exactly 2 faces more",
                "is the header's count of 4 faces right?",
            ],
        );
        let mut junk = bytes.clone();
        junk.extend_from_slice(b"\x01\x02junk");
        assert_error(&junk, &["6 bytes follow all the data the header declares"]);
        let mut newline = bytes.clone();
        newline.extend_from_slice(b"\n");
        assert_eq!(parse(&newline).unwrap().topology.n_faces(), 6);
    }
}
