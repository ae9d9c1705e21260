//! Stanford PLY reading and writing (ASCII, binary little- and big-endian) on top of
//! `ply-rs-bw`, with a guard against hostile headers.
//!
//! Read:
//! - `vertex` elements with properties `x`, `y`, `z` of any scalar type (converted to
//!   `f64`; `double` values are kept bit-exact, `float` values widen exactly). Optional
//!   per-vertex texture coordinates `u`/`v`, `s`/`t` or `texture_u`/`texture_v` become
//!   per-vertex UVs (`uvs[i]` for vertex `i`, `face_uvs == face_vertices`).
//! - `face` elements with a list property `vertex_indices` (or `vertex_index`) of any
//!   integer type, polygons of any size ≥ 3. An optional face list property `texcoord`
//!   (`2·n` numbers `u0 v0 u1 v1 …` for a face of `n` corners, as MeshLab writes it) gives
//!   per-corner UVs: each corner gets its own entry in `uvs` (`face_uvs[c] == c`), so UVs
//!   shared between corners in an OBJ are not shared after a PLY round trip, though every
//!   corner keeps its exact value. `texcoord` takes precedence over per-vertex UVs.
//! - Other elements and properties are read and skipped.
//! - Material groups and the material library travel in header comments of this crate's
//!   own convention, `comment facefit-group <first_face> <n_faces> <name>` and
//!   `comment facefit-mtllib <name>`; other programs ignore them.
//!
//! Before `ply-rs-bw` sees the file, the header is parsed here and every element count is
//! checked against the bytes that follow the header: each element needs at least its
//! fixed binary size (or one byte when it has no fixed part), or two bytes per property in
//! ASCII. A header claiming 10^12 vertices in a small file is rejected at once, without
//! allocating for them. A file that ends inside its header is called truncated. Binary
//! payloads are decoded by `ply-rs-bw`; ASCII lines are read here, each holding exactly the
//! declared properties (integers for integer types). In either encoding nothing but white
//! space may follow the last declared element (more data means a count written too low,
//! whose elements would otherwise be dropped). Payload errors name the element and its
//! index, for ASCII the line, what the line should hold and, when it fits another element
//! instead, that the header's count for it looks wrong. A file without vertices is refused.
//!
//! Write ([`write_ply`]): `vertex` with `double x, y, z`, `face` with
//! `list uchar uint vertex_indices` (`uint` counts for faces of more than 255 corners), and,
//! when the mesh has UVs, `list uchar double texcoord` per face (per corner, as above).
//! Doubles make binary round trips exact; ASCII writes each double in Rust's shortest
//! round-trip form, so ASCII round trips are exact too.

use std::io::{self, Write};
use std::path::Path;

use ply_rs_bw::parser::{Parser, Reader};
use ply_rs_bw::ply::{
    ElementDef, Encoding, Header, Property, PropertyAccess, PropertyAccessResult, PropertyDef,
    PropertyType, ScalarType,
};
use ply_rs_bw::writer::Writer;

use crate::{MaterialGroup, Mesh, MeshError, Topology};

/// How a PLY payload is encoded.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum PlyEncoding {
    /// Text, one element per line.
    Ascii,
    /// Binary, little-endian (what [`crate::write_mesh`] writes).
    #[default]
    BinaryLittleEndian,
    /// Binary, big-endian.
    BinaryBigEndian,
}

const GROUP_COMMENT: &str = "facefit-group";
const MTLLIB_COMMENT: &str = "facefit-mtllib";

/// Reads a PLY file; see the [module documentation](self) for what is understood.
///
/// # Errors
/// [`MeshError::Io`] when the file cannot be read; [`MeshError::Parse`] for a malformed or
/// hostile header (with its line), truncated or malformed data (naming the element and its
/// index), non-finite coordinates and out-of-range face indices.
pub fn read_ply(path: impl AsRef<Path>) -> Result<Mesh, MeshError> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|source| MeshError::Io {
        path: path.to_path_buf(),
        error: source,
    })?;
    parse_ply(&bytes, path)
}

/// Parses PLY data held in memory; `path` only names the source in errors.
///
/// # Errors
/// As [`read_ply`], without the I/O errors.
pub fn parse_ply(bytes: &[u8], path: &Path) -> Result<Mesh, MeshError> {
    let err = |line: usize, message: String| MeshError::Parse {
        path: path.to_path_buf(),
        line,
        message,
    };
    let guard = guard_header(bytes).map_err(|(line, m)| err(line, m))?;

    let parser = Parser::<PlyRecord>::new();
    let mut reader = Reader::new(bytes);
    let header = parser
        .read_header(&mut reader)
        .map_err(|e| err(e.line().unwrap_or(0), format!("bad PLY header: {e}")))?;
    let mut payload: &[u8] = reader.into_inner();
    let mut line_no = guard.n_header_lines;
    check_properties(&header, &guard).map_err(|(line, m)| err(line, m))?;

    let mut positions: Vec<[f64; 3]> = Vec::new();
    let mut vertex_uvs: Vec<[f64; 2]> = Vec::new();
    let mut has_vertex_uvs = false;
    let mut face_offsets = vec![0usize];
    let mut face_vertices: Vec<u32> = Vec::new();
    let mut corner_uvs: Vec<[f64; 2]> = Vec::new();
    let mut has_texcoord = false;
    let mut n_vertex_elements = 0;

    for def in header.elements.values() {
        let kind = match def.name.as_str() {
            "vertex" => {
                n_vertex_elements += 1;
                positions.reserve(def.count);
                has_vertex_uvs = ["u", "s", "texture_u"]
                    .iter()
                    .any(|n| def.properties.contains_key(*n))
                    && ["v", "t", "texture_v"]
                        .iter()
                        .any(|n| def.properties.contains_key(*n));
                if has_vertex_uvs {
                    vertex_uvs.reserve(def.count);
                }
                ElementKind::Vertex
            }
            "face" => {
                face_offsets.reserve(def.count);
                has_texcoord = def.properties.contains_key("texcoord");
                ElementKind::Face
            }
            _ => ElementKind::Other,
        };
        if n_vertex_elements > 1 {
            return Err(err(0, "more than one 'vertex' element".into()));
        }
        for i in 0..def.count {
            let where_ = |line_no: usize| match header.encoding {
                Encoding::Ascii if line_no > 0 => format!("{} {i}", label(&def.name)),
                _ => format!("element '{}' {i} of {}", def.name, def.count),
            };
            // The line's words, for the hint of what an ASCII line looks like.
            let mut words: Vec<&str> = Vec::new();
            let record = match header.encoding {
                Encoding::Ascii => {
                    line_no += 1;
                    if payload.is_empty() {
                        return Err(err(
                            line_no,
                            format!(
                                "the file ends after {i} of the {} the header declares",
                                plural(&def.name, def.count)
                            ),
                        ));
                    }
                    let end = payload
                        .iter()
                        .position(|&b| b == b'\n')
                        .map_or(payload.len(), |k| k + 1);
                    let (text, rest) = payload.split_at(end);
                    payload = rest;
                    let text = std::str::from_utf8(text).map_err(|_| {
                        err(
                            line_no,
                            format!("{}: not valid UTF-8 text", where_(line_no)),
                        )
                    })?;
                    words = text.split_ascii_whitespace().collect();
                    read_ascii(&words, def).map_err(|problem| {
                        err(
                            line_no,
                            format!(
                                "{}: {problem}; expected {}{}",
                                where_(line_no),
                                layout(def),
                                looks_like(&words, def, &header)
                            ),
                        )
                    })?
                }
                Encoding::BinaryLittleEndian => parser
                    .read_little_endian_element(&mut payload, def)
                    .map_err(|e| err(0, binary_error(&where_(0), &e)))?,
                Encoding::BinaryBigEndian => parser
                    .read_big_endian_element(&mut payload, def)
                    .map_err(|e| err(0, binary_error(&where_(0), &e)))?,
            };
            let line = if header.encoding == Encoding::Ascii {
                line_no
            } else {
                0
            };
            if let Some(bad) = record.bad {
                return Err(err(line, format!("{}: {bad}", where_(line_no))));
            }
            match kind {
                ElementKind::Vertex => {
                    let [Some(x), Some(y), Some(z)] = record.xyz else {
                        // The header check makes this unreachable for a vertex element.
                        return Err(err(
                            line,
                            format!("{}: missing property x, y or z", where_(line_no)),
                        ));
                    };
                    if ![x, y, z].iter().all(|c| c.is_finite()) {
                        return Err(err(
                            line,
                            format!("{}: non-finite coordinate [{x}, {y}, {z}]", where_(line_no)),
                        ));
                    }
                    positions.push([x, y, z]);
                    if has_vertex_uvs {
                        let [Some(u), Some(v)] = record.uv else {
                            return Err(err(
                                line,
                                format!("{}: missing texture coordinate", where_(line_no)),
                            ));
                        };
                        vertex_uvs.push([u, v]);
                    }
                }
                ElementKind::Face => {
                    let Some(indices) = record.indices else {
                        return Err(err(
                            line,
                            format!("{}: missing list property vertex_indices", where_(line_no)),
                        ));
                    };
                    if indices.len() < 3 {
                        return Err(err(
                            line,
                            format!(
                                "{}: {} corner(s), expected at least 3{}",
                                where_(line_no),
                                indices.len(),
                                looks_like(&words, def, &header)
                            ),
                        ));
                    }
                    for &v in &indices {
                        // Range against the vertex count is checked once all are read.
                        let v = u32::try_from(v).map_err(|_| {
                            let n = header.elements.get("vertex").map_or(0, |d| d.count);
                            err(
                                line,
                                format!(
                                    "{}: vertex index {v} out of range (the header declares \
                                     {}; expected 0 to {}, 0-based)",
                                    where_(line_no),
                                    plural("vertex", n),
                                    n.saturating_sub(1)
                                ),
                            )
                        })?;
                        face_vertices.push(v);
                    }
                    face_offsets.push(face_vertices.len());
                    if has_texcoord {
                        let tc = record.texcoord.unwrap_or_default();
                        if tc.len() != 2 * indices.len() {
                            return Err(err(
                                line,
                                format!(
                                    "{}: texcoord has {} numbers, expected 2 per corner ({})",
                                    where_(line_no),
                                    tc.len(),
                                    2 * indices.len()
                                ),
                            ));
                        }
                        corner_uvs.extend(tc.chunks_exact(2).map(|c| [c[0], c[1]]));
                    }
                }
                ElementKind::Other => {}
            }
        }
    }
    // What the header declares, for the messages about data beyond it.
    let declared = || -> Vec<String> {
        header
            .elements
            .values()
            .map(|d| plural(&d.name, d.count))
            .collect()
    };
    if header.encoding == Encoding::Ascii {
        let extra = payload
            .split(|&b| b == b'\n')
            .enumerate()
            .find(|(_, l)| !l.iter().all(u8::is_ascii_whitespace));
        if let Some((k, text)) = extra {
            let text = String::from_utf8_lossy(text);
            let words: Vec<&str> = text.split_ascii_whitespace().collect();
            let hint = header
                .elements
                .values()
                .find(|d| read_ascii(&words, d).is_ok())
                .map_or(String::new(), |d| {
                    format!(
                        "; the line looks like one more {}: is the header's count of {} right?",
                        label(&d.name),
                        plural(&d.name, d.count)
                    )
                });
            return Err(err(
                line_no + k + 1,
                format!(
                    "'{}' follows all the data the header declares ({}){hint}",
                    shorten(&text),
                    declared().join(", ")
                ),
            ));
        }
    } else if !payload.iter().all(u8::is_ascii_whitespace) {
        // Bytes after the last declared element are elements the header does not count
        // (a count written too low), which would be dropped without a word.
        let hint = header
            .elements
            .values()
            .last()
            .and_then(|last| {
                let mut rest = payload;
                let mut n = 0usize;
                while !rest.is_empty() {
                    let before = rest.len();
                    let read = match header.encoding {
                        Encoding::BinaryBigEndian => {
                            parser.read_big_endian_element(&mut rest, last)
                        }
                        _ => parser.read_little_endian_element(&mut rest, last),
                    };
                    read.ok()?;
                    if rest.len() == before {
                        return None; // an element of no bytes: no count to suggest
                    }
                    n += 1;
                }
                Some(format!(
                    "; they hold exactly {} more: is the header's count of {} right?",
                    plural(&last.name, n),
                    plural(&last.name, last.count)
                ))
            })
            .unwrap_or_default();
        return Err(err(
            0,
            format!(
                "{} bytes follow all the data the header declares ({}); expected the file \
                 to end there{hint}",
                payload.len(),
                declared().join(", ")
            ),
        ));
    }
    let n_vertices = positions.len();
    if n_vertices == 0 {
        return Err(err(
            0,
            match header.elements.get("vertex") {
                Some(_) => "the header declares 0 vertices; a mesh needs at least one".into(),
                None => "the header declares no 'vertex' element; a mesh needs vertices".into(),
            },
        ));
    }
    if let Some(c) = face_vertices.iter().position(|&v| v as usize >= n_vertices) {
        let f = face_offsets.partition_point(|&o| o <= c) - 1;
        let line = if header.encoding == Encoding::Ascii {
            // Faces follow the vertices when the file is laid out as usual.
            guard.face_line(f).unwrap_or(0)
        } else {
            0
        };
        return Err(err(
            line,
            format!(
                "face {f}: vertex index {} out of range (the file has {n_vertices} vertices)",
                face_vertices[c]
            ),
        ));
    }

    let (uvs, face_uvs) = if has_texcoord {
        let n = u32::try_from(corner_uvs.len())
            .map_err(|_| err(0, "more than 2^32 texture coordinates".into()))?;
        (corner_uvs, (0..n).collect())
    } else if has_vertex_uvs {
        (vertex_uvs, face_vertices.clone())
    } else {
        (Vec::new(), Vec::new())
    };

    let n_faces = face_offsets.len() - 1;
    let mut groups = Vec::new();
    let mut mtllib = None;
    for comment in &header.comments {
        let comment = comment.trim();
        if let Some(rest) = comment.strip_prefix(GROUP_COMMENT) {
            let mut parts = rest.trim_start().splitn(3, ' ');
            let first = parts.next().and_then(|s| s.parse::<usize>().ok());
            let count = parts.next().and_then(|s| s.parse::<usize>().ok());
            let name = parts.next();
            match (first, count, name) {
                (Some(first_face), Some(n), Some(name))
                    if first_face.checked_add(n).is_some_and(|e| e <= n_faces) =>
                {
                    groups.push(MaterialGroup {
                        name: name.to_string(),
                        first_face,
                        n_faces: n,
                    });
                }
                _ => {
                    return Err(err(
                        0,
                        format!(
                            "bad '{GROUP_COMMENT}' header comment '{comment}' (expected \
                             <first_face> <n_faces> <name> within the {n_faces} faces)"
                        ),
                    ));
                }
            }
        } else if let Some(rest) = comment.strip_prefix(MTLLIB_COMMENT) {
            mtllib = Some(rest.trim().to_string());
        }
    }

    Ok(Mesh {
        positions,
        topology: Topology {
            face_offsets,
            face_vertices,
            uvs,
            face_uvs,
            groups,
            mtllib,
        },
    })
}

/// How an element is named in messages: `vertex 3`, `face 0`, `element 'edge' 1`.
fn label(name: &str) -> String {
    match name {
        "vertex" | "face" => name.to_string(),
        _ => format!("element '{name}'"),
    }
}

/// `10 vertices`, `1 face`, `2 'edge' elements`.
fn plural(name: &str, count: usize) -> String {
    match (name, count) {
        ("vertex", 1) | ("face", 1) => format!("1 {name}"),
        ("vertex", _) => format!("{count} vertices"),
        ("face", _) => format!("{count} faces"),
        (_, 1) => format!("1 '{name}' element"),
        _ => format!("{count} '{name}' elements"),
    }
}

/// The PLY name of a scalar type.
fn type_name(t: &ScalarType) -> &'static str {
    match t {
        ScalarType::Char => "char",
        ScalarType::UChar => "uchar",
        ScalarType::Short => "short",
        ScalarType::UShort => "ushort",
        ScalarType::Int => "int",
        ScalarType::UInt => "uint",
        ScalarType::Float => "float",
        ScalarType::Double => "double",
    }
}

/// What one ASCII line of `def` holds, for messages: `3 numbers x y z`, `a corner count n,
/// then n vertex indices`.
fn layout(def: &ElementDef) -> String {
    let mut parts: Vec<String> = Vec::new();
    let mut scalars: Vec<&str> = Vec::new();
    let flush = |scalars: &mut Vec<&str>, parts: &mut Vec<String>| {
        if !scalars.is_empty() {
            let n = scalars.len();
            let noun = if n == 1 { "number" } else { "numbers" };
            parts.push(format!("{n} {noun} {}", scalars.join(" ")));
            scalars.clear();
        }
    };
    for (name, p) in &def.properties {
        match p.data_type {
            PropertyType::Scalar(_) => scalars.push(name),
            PropertyType::List(..) => {
                flush(&mut scalars, &mut parts);
                parts.push(match name.as_str() {
                    "vertex_indices" | "vertex_index" => {
                        "a corner count n, then n vertex indices".to_string()
                    }
                    _ => format!("a count n, then n values of {name}"),
                });
            }
        }
    }
    flush(&mut scalars, &mut parts);
    if parts.is_empty() {
        "an empty line (the element has no properties)".into()
    } else {
        parts.join(", then ")
    }
}

/// `text` cut to a length that reads well inside a message.
fn shorten(text: &str) -> String {
    let text = text.trim();
    match text.char_indices().nth(60) {
        Some((k, _)) => format!("{}…", &text[..k]),
        None => text.to_string(),
    }
}

/// Parses one ASCII value of type `t`; the error says why it is not one.
fn ascii_scalar(token: &str, t: &ScalarType, name: &str) -> Result<Property, String> {
    fn int<T: TryFrom<i64>>(token: &str, t: &ScalarType, name: &str) -> Result<T, String> {
        match token.parse::<i64>() {
            Ok(v) => T::try_from(v).map_err(|_| {
                format!(
                    "{token} does not fit property {name}, of type {}",
                    type_name(t)
                )
            }),
            Err(_) if token.parse::<f64>().is_ok() => Err(format!(
                "'{token}' is not a whole number (property {name}, of type {})",
                type_name(t)
            )),
            Err(_) => Err(format!("'{}' is not a number", shorten(token))),
        }
    }
    let float = |token: &str| {
        token
            .parse::<f64>()
            .map_err(|_| format!("'{}' is not a number", shorten(token)))
    };
    Ok(match t {
        ScalarType::Char => Property::Char(int(token, t, name)?),
        ScalarType::UChar => Property::UChar(int(token, t, name)?),
        ScalarType::Short => Property::Short(int(token, t, name)?),
        ScalarType::UShort => Property::UShort(int(token, t, name)?),
        ScalarType::Int => Property::Int(int(token, t, name)?),
        ScalarType::UInt => Property::UInt(int(token, t, name)?),
        // Parsed as f32 directly (not rounded twice through f64), as a binary float would be
        // stored.
        ScalarType::Float => Property::Float(
            token
                .parse::<f32>()
                .map_err(|_| format!("'{}' is not a number", shorten(token)))?,
        ),
        ScalarType::Double => Property::Double(float(token)?),
    })
}

/// A list of ASCII values of type `t`.
fn ascii_list(tokens: &[&str], t: &ScalarType, name: &str) -> Result<Property, String> {
    let values = tokens
        .iter()
        .map(|w| ascii_scalar(w, t, name))
        .collect::<Result<Vec<_>, _>>()?;
    macro_rules! collect {
        ($variant:ident, $list:ident) => {
            Property::$list(
                values
                    .into_iter()
                    .map(|p| match p {
                        Property::$variant(v) => v,
                        _ => unreachable!("ascii_scalar gives the requested type"),
                    })
                    .collect(),
            )
        };
    }
    Ok(match t {
        ScalarType::Char => collect!(Char, ListChar),
        ScalarType::UChar => collect!(UChar, ListUChar),
        ScalarType::Short => collect!(Short, ListShort),
        ScalarType::UShort => collect!(UShort, ListUShort),
        ScalarType::Int => collect!(Int, ListInt),
        ScalarType::UInt => collect!(UInt, ListUInt),
        ScalarType::Float => collect!(Float, ListFloat),
        ScalarType::Double => collect!(Double, ListDouble),
    })
}

/// Reads the words of one ASCII line as element `def`: every property in header order,
/// nothing left over. The error says what does not fit, without the expected layout.
fn read_ascii(words: &[&str], def: &ElementDef) -> Result<PlyRecord, String> {
    let found = || match words.len() {
        0 => "an empty line".to_string(),
        1 => format!("1 value '{}'", shorten(words[0])),
        n => format!("{n} values '{}'", shorten(&words.join(" "))),
    };
    let mut record = PlyRecord::default();
    let mut k = 0;
    for (name, p) in &def.properties {
        let Some(&word) = words.get(k) else {
            return Err(found());
        };
        k += 1;
        let property = match &p.data_type {
            PropertyType::Scalar(t) => ascii_scalar(word, t, name)?,
            PropertyType::List(count_type, t) => {
                let count = match ascii_scalar(word, count_type, name)? {
                    Property::Char(n) => i64::from(n),
                    Property::UChar(n) => i64::from(n),
                    Property::Short(n) => i64::from(n),
                    Property::UShort(n) => i64::from(n),
                    Property::Int(n) => i64::from(n),
                    Property::UInt(n) => i64::from(n),
                    _ => {
                        return Err(format!(
                            "the count of list {name} has a non-integer type {}",
                            type_name(count_type)
                        ));
                    }
                };
                let n = usize::try_from(count)
                    .map_err(|_| format!("list {name} has the negative count {count}"))?;
                let Some(items) = words.get(k..k + n) else {
                    return Err(format!("{} for a list of {n}", found()));
                };
                k += n;
                ascii_list(items, t, name)?
            }
        };
        record.set_property(name, property);
    }
    if k < words.len() {
        return Err(format!(
            "{}, {} more than expected",
            found(),
            words.len() - k
        ));
    }
    Ok(record)
}

/// `. The line looks like a face: …` when an ASCII line that does not fit `def` fits
/// another element of the header, which points at a wrong count in the header; empty
/// otherwise.
fn looks_like(words: &[&str], def: &ElementDef, header: &Header) -> String {
    let names: Vec<&String> = header.elements.keys().collect();
    let here = names.iter().position(|n| **n == def.name).unwrap_or(0);
    for (k, other) in header.elements.values().enumerate() {
        if other.name == def.name || read_ascii(words, other).is_err() {
            continue;
        }
        let what = label(&other.name);
        let article = if what.starts_with(['a', 'e', 'i', 'o', 'u']) {
            "an"
        } else {
            "a"
        };
        return if k > here {
            format!(
                ". The line looks like {article} {what}: the header declares {}; does the \
                 file hold fewer?",
                plural(&def.name, def.count)
            )
        } else {
            format!(
                ". The line looks like {article} {what}: the header declares {}; does the \
                 file hold more?",
                plural(&other.name, other.count)
            )
        };
    }
    String::new()
}

/// A `ply-rs-bw` message on one line (it spreads its messages over indented lines).
fn one_line(e: &ply_rs_bw::parser::ParseError) -> String {
    e.to_string()
        .split(['\n', '\t'])
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .collect::<Vec<_>>()
        .join("; ")
}

fn binary_error(where_: &str, e: &ply_rs_bw::parser::ParseError) -> String {
    if e.kind() == io::ErrorKind::UnexpectedEof {
        format!("{where_}: unexpected end of data (file truncated?)")
    } else {
        format!("{where_}: {}", one_line(e))
    }
}

/// Writes `mesh` as PLY in `encoding`; see the [module documentation](self) for the layout.
///
/// # Errors
/// The writer's I/O errors; `InvalidInput` for a non-finite coordinate, an index out of
/// range, inconsistent groups or UV indices, detected before anything is written.
pub fn write_ply<W: Write>(out: &mut W, mesh: &Mesh, encoding: PlyEncoding) -> io::Result<()> {
    crate::obj::validate_for_write(mesh)?;
    let topo = &mesh.topology;
    let has_uvs = !topo.face_uvs.is_empty();
    let max_corners = topo
        .face_offsets
        .windows(2)
        .map(|w| w[1] - w[0])
        .max()
        .unwrap_or(0);
    let index_count_type = if max_corners <= 255 {
        ScalarType::UChar
    } else {
        ScalarType::UInt
    };
    let uv_count_type = if 2 * max_corners <= 255 {
        ScalarType::UChar
    } else {
        ScalarType::UInt
    };

    let mut header = Header::new();
    header.encoding = match encoding {
        PlyEncoding::Ascii => Encoding::Ascii,
        PlyEncoding::BinaryLittleEndian => Encoding::BinaryLittleEndian,
        PlyEncoding::BinaryBigEndian => Encoding::BinaryBigEndian,
    };
    header.comments.push("written by facefit-mesh".into());
    if let Some(lib) = &topo.mtllib {
        header.comments.push(format!("{MTLLIB_COMMENT} {lib}"));
    }
    for g in &topo.groups {
        header.comments.push(format!(
            "{GROUP_COMMENT} {} {} {}",
            g.first_face, g.n_faces, g.name
        ));
    }
    let mut vertex = ElementDef::new("vertex".into());
    vertex.count = mesh.positions.len();
    for name in ["x", "y", "z"] {
        vertex.properties.insert(
            name.into(),
            PropertyDef::new(name.into(), PropertyType::Scalar(ScalarType::Double)),
        );
    }
    let mut face = ElementDef::new("face".into());
    face.count = topo.n_faces();
    face.properties.insert(
        "vertex_indices".into(),
        PropertyDef::new(
            "vertex_indices".into(),
            PropertyType::List(index_count_type, ScalarType::UInt),
        ),
    );
    if has_uvs {
        face.properties.insert(
            "texcoord".into(),
            PropertyDef::new(
                "texcoord".into(),
                PropertyType::List(uv_count_type, ScalarType::Double),
            ),
        );
    }
    header.elements.insert("vertex".into(), vertex);
    header.elements.insert("face".into(), face);

    Writer::<PlyRecord>::new().write_header(out, &header)?;
    let mut record = PlyRecord::default();
    let vertex_def = &header.elements["vertex"];
    for p in &mesh.positions {
        record.xyz = p.map(Some);
        write_element(out, &record, vertex_def, encoding)?;
    }
    let face_def = &header.elements["face"];
    let mut texcoord: Vec<f64> = Vec::new();
    for f in 0..topo.n_faces() {
        let corners = topo.face_offsets[f]..topo.face_offsets[f + 1];
        if has_uvs {
            texcoord.clear();
            texcoord.extend(
                topo.face_uvs[corners.clone()]
                    .iter()
                    .flat_map(|&t| topo.uvs[t as usize]),
            );
        }
        let face = FaceOut {
            indices: &topo.face_vertices[corners],
            texcoord: &texcoord,
        };
        write_element(out, &face, face_def, encoding)?;
    }
    out.flush()
}

/// Writes one element in `encoding`.
fn write_element<W: Write, E: PropertyAccess>(
    out: &mut W,
    element: &E,
    def: &ElementDef,
    encoding: PlyEncoding,
) -> io::Result<()> {
    let writer = Writer::<E>::new();
    match encoding {
        PlyEncoding::Ascii => writer.write_ascii_element(out, element, def),
        PlyEncoding::BinaryLittleEndian => writer.write_little_endian_element(out, element, def),
        PlyEncoding::BinaryBigEndian => writer.write_big_endian_element(out, element, def),
    }
    .map(|_| ())
}

/// What the header guard learned.
struct GuardInfo {
    /// Lines up to and including `end_header`.
    n_header_lines: usize,
    /// Element names, counts and header lines in order, for line numbers of ASCII faces
    /// and of header errors.
    elements: Vec<(String, usize, usize)>,
}

impl GuardInfo {
    /// The 1-based line of ASCII face `f`, when every element before it is one line each.
    fn face_line(&self, f: usize) -> Option<usize> {
        let mut line = self.n_header_lines;
        for (name, count, _) in &self.elements {
            if name == "face" {
                return Some(line + f + 1);
            }
            line += count;
        }
        None
    }
}

/// Checks that a `vertex` element has the properties `x`, `y` and `z` and that a `face`
/// element has a vertex index list, when they hold any items; errors name the element's
/// header line.
fn check_properties(header: &Header, guard: &GuardInfo) -> Result<(), (usize, String)> {
    for def in header.elements.values() {
        let line = guard
            .elements
            .iter()
            .find(|e| e.0 == def.name)
            .map_or(0, |e| e.2);
        if def.count == 0 {
            continue;
        }
        match def.name.as_str() {
            "vertex" => {
                let missing: Vec<&str> = ["x", "y", "z"]
                    .into_iter()
                    .filter(|n| !def.properties.contains_key(*n))
                    .collect();
                if !missing.is_empty() {
                    return Err((
                        line,
                        format!(
                            "the vertex element has no property {}; expected properties x, \
                             y and z",
                            missing.join(", ")
                        ),
                    ));
                }
            }
            "face"
                if !["vertex_indices", "vertex_index"]
                    .iter()
                    .any(|n| def.properties.contains_key(*n)) =>
            {
                return Err((
                    line,
                    "the face element has no list property vertex_indices".into(),
                ));
            }
            _ => {}
        }
    }
    Ok(())
}

/// Parses the header on its own and checks every element count against the bytes after
/// it, so that no count can make a reader allocate or loop beyond the file's size.
/// Errors are `(1-based line, message)`.
fn guard_header(bytes: &[u8]) -> Result<GuardInfo, (usize, String)> {
    /// Headers longer than this are not plausible (ply-rs-bw would read them line by line).
    const MAX_HEADER: usize = 1 << 20;
    let mut pos = 0;
    let mut line_no = 0;
    let mut binary = None;
    // (name, count, line, fixed bytes per element, number of properties)
    let mut elements: Vec<(String, u64, usize, u64, u64)> = Vec::new();
    loop {
        if pos >= bytes.len() || pos > MAX_HEADER {
            return Err((line_no, "PLY header has no 'end_header' line".into()));
        }
        let end = bytes[pos..]
            .iter()
            .position(|&b| b == b'\n')
            .map_or(bytes.len(), |k| pos + k);
        line_no += 1;
        let line = std::str::from_utf8(&bytes[pos..end])
            .map_err(|_| (line_no, "PLY header line is not valid text".to_string()))?
            .trim_end_matches('\r');
        // A last line without its line break is where a file cut short ends: read as a
        // header line it would be a keyword cut off ('end_he') or a count cut off.
        if end == bytes.len() && line_no > 1 && line.trim() != "end_header" {
            return Err((
                line_no,
                format!(
                    "truncated: the file ends inside the PLY header, in '{}' ({} bytes, no \
                     'end_header' line); expected the header to end with 'end_header' and \
                     the data to follow",
                    shorten(line),
                    bytes.len()
                ),
            ));
        }
        pos = end + 1;
        let mut words = line.split_ascii_whitespace();
        let first = words.next();
        if line_no == 1 {
            if line.trim() != "ply" {
                let obj = bytes.split(|&b| b == b'\n').take(50).any(|l| {
                    [&b"v "[..], b"vt ", b"f ", b"mtllib ", b"usemtl "]
                        .iter()
                        .any(|k| l.starts_with(k))
                });
                let hint = if obj {
                    "; it looks like an OBJ file, name it .obj"
                } else {
                    ""
                };
                return Err((1, format!("not a PLY file (first line is not 'ply'){hint}")));
            }
            continue;
        }
        match first {
            Some("format") => {
                binary = Some(match words.next() {
                    Some("ascii") => false,
                    Some("binary_little_endian" | "binary_big_endian") => true,
                    other => {
                        let found = match other {
                            Some(f) => format!("unknown PLY format '{f}'"),
                            None => "the format line names no format".to_string(),
                        };
                        return Err((
                            line_no,
                            format!(
                                "{found} (expected ascii, binary_little_endian or \
                                 binary_big_endian)"
                            ),
                        ));
                    }
                });
            }
            Some("element") => {
                let name = words.next().unwrap_or_default().to_string();
                let count = words
                    .next()
                    .and_then(|c| c.parse::<u64>().ok())
                    .ok_or_else(|| (line_no, format!("element '{name}' has no valid count")))?;
                elements.push((name, count, line_no, 0, 0));
            }
            Some("property") => {
                let Some(element) = elements.last_mut() else {
                    return Err((line_no, "property before any element".into()));
                };
                let ty = words.next();
                let size = if ty == Some("list") {
                    scalar_size(words.next())
                } else {
                    scalar_size(ty)
                }
                .ok_or_else(|| (line_no, format!("unknown property type in '{line}'")))?;
                element.3 += size;
                element.4 += 1;
            }
            Some("end_header") => break,
            Some("comment" | "obj_info") | None => {}
            Some(other) => {
                return Err((line_no, format!("unknown PLY header keyword '{other}'")));
            }
        }
    }
    let Some(binary) = binary else {
        return Err((line_no, "PLY header has no 'format' line".into()));
    };
    let remaining = (bytes.len().saturating_sub(pos)) as u128;
    let mut needed: u128 = 0;
    for (name, count, line, fixed, n_props) in &elements {
        // ASCII: at least one digit and one separator per property, and a line break.
        let per_element = if binary { *fixed } else { 2 * n_props }.max(1);
        needed += u128::from(*count) * u128::from(per_element);
        // The last ASCII line may lack its line break.
        let slack = u128::from(!binary);
        if needed > remaining + slack || usize::try_from(*count).is_err() {
            return Err((
                *line,
                format!(
                    "element '{name}' claims {count} items needing at least {} bytes, but only \
                     {remaining} bytes follow the header",
                    u128::from(*count) * u128::from(per_element)
                ),
            ));
        }
    }
    Ok(GuardInfo {
        n_header_lines: line_no,
        elements: elements
            .into_iter()
            .map(|(name, count, line, ..)| (name, count as usize, line))
            .collect(),
    })
}

/// Size in bytes of a PLY scalar type name.
fn scalar_size(name: Option<&str>) -> Option<u64> {
    Some(match name? {
        "char" | "uchar" | "int8" | "uint8" => 1,
        "short" | "ushort" | "int16" | "uint16" => 2,
        "int" | "uint" | "float" | "int32" | "uint32" | "float32" => 4,
        "double" | "float64" => 8,
        _ => return None,
    })
}

#[derive(Clone, Copy)]
enum ElementKind {
    Vertex,
    Face,
    Other,
}

/// One PLY element as this crate reads it (any of vertex or face) and writes a vertex.
#[derive(Default)]
struct PlyRecord {
    xyz: [Option<f64>; 3],
    uv: [Option<f64>; 2],
    indices: Option<Vec<i64>>,
    texcoord: Option<Vec<f64>>,
    /// A property with a name we use but a type we cannot (e.g. float vertex indices).
    bad: Option<String>,
}

fn scalar_f64(p: &Property) -> Option<f64> {
    Some(match *p {
        Property::Char(v) => f64::from(v),
        Property::UChar(v) => f64::from(v),
        Property::Short(v) => f64::from(v),
        Property::UShort(v) => f64::from(v),
        Property::Int(v) => f64::from(v),
        Property::UInt(v) => f64::from(v),
        Property::Float(v) => f64::from(v),
        Property::Double(v) => v,
        _ => return None,
    })
}

fn int_list(p: Property) -> Option<Vec<i64>> {
    Some(match p {
        Property::ListChar(v) => v.into_iter().map(i64::from).collect(),
        Property::ListUChar(v) => v.into_iter().map(i64::from).collect(),
        Property::ListShort(v) => v.into_iter().map(i64::from).collect(),
        Property::ListUShort(v) => v.into_iter().map(i64::from).collect(),
        Property::ListInt(v) => v.into_iter().map(i64::from).collect(),
        Property::ListUInt(v) => v.into_iter().map(i64::from).collect(),
        _ => return None,
    })
}

fn float_list(p: Property) -> Option<Vec<f64>> {
    Some(match p {
        Property::ListFloat(v) => v.into_iter().map(f64::from).collect(),
        Property::ListDouble(v) => v,
        _ => return None,
    })
}

impl PropertyAccess for PlyRecord {
    fn new() -> Self {
        Self::default()
    }

    fn set_property(&mut self, name: &str, property: Property) -> PropertyAccessResult {
        let slot = match name {
            "x" => Some(&mut self.xyz[0]),
            "y" => Some(&mut self.xyz[1]),
            "z" => Some(&mut self.xyz[2]),
            "u" | "s" | "texture_u" => Some(&mut self.uv[0]),
            "v" | "t" | "texture_v" => Some(&mut self.uv[1]),
            _ => None,
        };
        if let Some(slot) = slot {
            match scalar_f64(&property) {
                Some(v) => *slot = Some(v),
                None => self.bad = Some(format!("property '{name}' must be a scalar")),
            }
            return PropertyAccessResult::Set;
        }
        match name {
            "vertex_indices" | "vertex_index" => {
                match int_list(property) {
                    Some(v) => self.indices = Some(v),
                    None => self.bad = Some(format!("property '{name}' must be an integer list")),
                }
                PropertyAccessResult::Set
            }
            "texcoord" => {
                match float_list(property) {
                    Some(v) => self.texcoord = Some(v),
                    None => self.bad = Some("property 'texcoord' must be a float list".into()),
                }
                PropertyAccessResult::Set
            }
            _ => PropertyAccessResult::Ignored,
        }
    }

    fn get_double(&self, name: &str) -> Option<f64> {
        match name {
            "x" => self.xyz[0],
            "y" => self.xyz[1],
            "z" => self.xyz[2],
            _ => None,
        }
    }
}

/// A face as written: borrowed corner indices and per-corner UVs.
struct FaceOut<'a> {
    indices: &'a [u32],
    texcoord: &'a [f64],
}

impl PropertyAccess for FaceOut<'_> {
    fn new() -> Self {
        FaceOut {
            indices: &[],
            texcoord: &[],
        }
    }

    fn get_list_uint(&self, name: &str) -> Option<&[u32]> {
        (name == "vertex_indices").then_some(self.indices)
    }

    fn get_list_double(&self, name: &str) -> Option<&[f64]> {
        (name == "texcoord").then_some(self.texcoord)
    }
}
