//! Wavefront OBJ reading and writing that keeps the global vertex order.
//!
//! The vertex order of a file is the identity of each vertex (vertex `i` of every registered
//! scan is the same point of the face), so this reader never splits the file per material
//! or re-indexes vertices, as general-purpose loaders do. It reads:
//!
//! - `v x y z [w | r g b]`: a position; anything after the third number is ignored.
//! - `vt u [v [w]]`: a texture coordinate; `v` defaults to 0, `w` is ignored.
//! - `f` with corners `v`, `v/vt`, `v//vn` or `v/vt/vn`; 1-based indices, negative indices
//!   count back from the last element read so far (`-1` is the latest `v`). Polygons of any
//!   size ≥ 3 are kept as they are (quads stay quads). Either every corner of the file
//!   has a `vt` index or none has; `vn` indices are ignored.
//! - `usemtl name`: starts a [`MaterialGroup`] at the next face; consecutive runs of one
//!   name form one group and groups without faces are dropped.
//! - `mtllib name`: the first one is kept in [`Topology::mtllib`].
//! - Comments, `vn`, `o`, `g`, `s`, `l`, `p` and any other statement are skipped. Line
//!   continuations (`\` at line end) are not supported. A UTF-8 byte-order mark at the
//!   start is skipped.
//!
//! A file without vertices is refused, naming what it is instead where that is clear:
//! empty, binary data (not a text OBJ file), a PLY file (first line `ply`) or text with no
//! OBJ statement at all. Unknown statements in a file that has vertices are skipped.
//!
//! Numbers are parsed straight from the bytes: every token is checked to end at white
//! space and is converted with a correctly rounded parser, so the value equals Rust's
//! `str::parse::<f64>` of the token. NaN and infinite coordinates are rejected with the line
//! number. The writer prints every `f64` in its shortest form that parses back to the same
//! bits, so a write → read round trip is exact (positions, UVs, faces, groups, `mtllib`).

use std::io::{self, Write};
use std::path::Path;

use crate::{MaterialGroup, Mesh, MeshError, Topology};

/// Reads an OBJ file; see the [module documentation](self) for what is understood.
///
/// # Errors
/// [`MeshError::Io`] when the file cannot be read, [`MeshError::Parse`] (file and 1-based
/// line) for malformed statements, non-finite numbers and out-of-range indices.
pub fn read_obj(path: impl AsRef<Path>) -> Result<Mesh, MeshError> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|source| MeshError::Io {
        path: path.to_path_buf(),
        error: source,
    })?;
    parse_obj(&bytes, path)
}

/// Parses OBJ text held in memory; `path` only names the source in errors.
///
/// # Errors
/// [`MeshError::Parse`] naming `path` and the 1-based line, as [`read_obj`].
pub fn parse_obj(bytes: &[u8], path: &Path) -> Result<Mesh, MeshError> {
    ObjParser::new(path).parse(bytes)
}

/// Writes `mesh` as OBJ text: `mtllib`, `v`, `vt`, then faces (`f v` or `f v/vt`, 1-based)
/// with a `usemtl` line where each material group starts.
///
/// Groups must be sorted by `first_face`, must not overlap and must lie within the faces;
/// faces after the end of one group and before the next join the earlier group when read
/// back (OBJ has no way to end a material run), as do groups without faces.
///
/// # Errors
/// The writer's I/O errors; `InvalidInput` for a non-finite coordinate, a face index out of
/// range or inconsistent groups/UV indices, detected before anything is written.
pub fn write_obj<W: Write>(out: &mut W, mesh: &Mesh) -> io::Result<()> {
    let topo = &mesh.topology;
    validate_for_write(mesh)?;
    let mut float_buf = zmij::Buffer::new();
    let mut int_buf = itoa::Buffer::new();
    out.write_all(b"# written by facefit-mesh\n")?;
    if let Some(lib) = &topo.mtllib {
        writeln!(out, "mtllib {lib}")?;
    }
    for p in &mesh.positions {
        out.write_all(b"v")?;
        for &x in p {
            out.write_all(b" ")?;
            out.write_all(float_buf.format_finite(x).as_bytes())?;
        }
        out.write_all(b"\n")?;
    }
    for uv in &topo.uvs {
        out.write_all(b"vt")?;
        for &x in uv {
            out.write_all(b" ")?;
            out.write_all(float_buf.format_finite(x).as_bytes())?;
        }
        out.write_all(b"\n")?;
    }
    let has_uvs = !topo.face_uvs.is_empty();
    let mut groups = topo.groups.iter().peekable();
    for f in 0..topo.n_faces() {
        while let Some(g) = groups.next_if(|g| g.first_face == f) {
            writeln!(out, "usemtl {}", g.name)?;
        }
        out.write_all(b"f")?;
        for c in topo.face_offsets[f]..topo.face_offsets[f + 1] {
            out.write_all(b" ")?;
            out.write_all(
                int_buf
                    .format(u64::from(topo.face_vertices[c]) + 1)
                    .as_bytes(),
            )?;
            if has_uvs {
                out.write_all(b"/")?;
                out.write_all(int_buf.format(u64::from(topo.face_uvs[c]) + 1).as_bytes())?;
            }
        }
        out.write_all(b"\n")?;
    }
    // Groups that start at the very end hold no faces; they are written so that nothing is
    // silently dropped, and the reader drops them.
    for g in groups {
        writeln!(out, "usemtl {}", g.name)?;
    }
    Ok(())
}

/// Checks what [`write_obj`] and the PLY writer need before the first byte is written.
pub(crate) fn validate_for_write(mesh: &Mesh) -> io::Result<()> {
    let invalid = |msg: String| io::Error::new(io::ErrorKind::InvalidInput, msg);
    let topo = &mesh.topology;
    if let Err(e) = mesh.check_finite() {
        return Err(invalid(e.to_string()));
    }
    if let Some(i) = topo
        .uvs
        .iter()
        .position(|uv| !uv.iter().all(|x| x.is_finite()))
    {
        return Err(invalid(format!(
            "UV {i} has a non-finite coordinate {:?}",
            topo.uvs[i]
        )));
    }
    let n_corners = topo.face_vertices.len();
    let offsets_ok = topo.face_offsets.is_empty() && n_corners == 0
        || topo.face_offsets.first() == Some(&0)
            && topo.face_offsets.last() == Some(&n_corners)
            && topo.face_offsets.windows(2).all(|w| w[0] <= w[1]);
    if !offsets_ok {
        return Err(invalid(
            "face_offsets is not a valid CSR offset array".into(),
        ));
    }
    let n_vertices = mesh.positions.len();
    if let Some(c) = topo
        .face_vertices
        .iter()
        .position(|&v| v as usize >= n_vertices)
    {
        return Err(invalid(format!(
            "corner {c} refers to vertex {} but the mesh has {n_vertices} vertices",
            topo.face_vertices[c]
        )));
    }
    if !topo.face_uvs.is_empty() {
        if topo.face_uvs.len() != n_corners {
            return Err(invalid(format!(
                "face_uvs has {} entries, expected one per corner ({n_corners})",
                topo.face_uvs.len()
            )));
        }
        if let Some(c) = topo
            .face_uvs
            .iter()
            .position(|&t| t as usize >= topo.uvs.len())
        {
            return Err(invalid(format!(
                "corner {c} refers to UV {} but the mesh has {} UVs",
                topo.face_uvs[c],
                topo.uvs.len()
            )));
        }
    }
    let mut end = 0;
    for (k, g) in topo.groups.iter().enumerate() {
        if g.first_face < end || g.first_face + g.n_faces > topo.n_faces() {
            return Err(invalid(format!(
                "material group {k} ({}) covers faces {}..{}, which overlaps the previous \
                 group or runs past the {} faces",
                g.name,
                g.first_face,
                g.first_face + g.n_faces,
                topo.n_faces()
            )));
        }
        if g.name.contains(['\n', '\r']) {
            return Err(invalid(format!(
                "material group {k} has a line break in its name"
            )));
        }
        end = g.first_face + g.n_faces;
    }
    if topo
        .mtllib
        .as_deref()
        .is_some_and(|m| m.contains(['\n', '\r']))
    {
        return Err(invalid("mtllib name has a line break".into()));
    }
    Ok(())
}

/// Whether `b` separates tokens within a line.
#[inline]
fn is_space(b: u8) -> bool {
    b == b' ' || b == b'\t' || b == b'\r' || b == 0x0b || b == 0x0c
}

/// A cursor over the bytes of one line (without its `\n`).
struct Line<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl<'a> Line<'a> {
    #[inline]
    fn skip_space(&mut self) {
        while self.pos < self.bytes.len() && is_space(self.bytes[self.pos]) {
            self.pos += 1;
        }
    }

    /// The next white-space separated token, or `None` at the end of the line.
    #[inline]
    fn token(&mut self) -> Option<&'a [u8]> {
        self.skip_space();
        let start = self.pos;
        while self.pos < self.bytes.len() && !is_space(self.bytes[self.pos]) {
            self.pos += 1;
        }
        (self.pos > start).then(|| &self.bytes[start..self.pos])
    }

    /// The rest of the line with surrounding white space removed.
    fn rest(&mut self) -> &'a [u8] {
        self.skip_space();
        let mut end = self.bytes.len();
        while end > self.pos && is_space(self.bytes[end - 1]) {
            end -= 1;
        }
        let rest = &self.bytes[self.pos..end];
        self.pos = self.bytes.len();
        rest
    }
}

/// Index of the first `\n` at or after `start`, or `bytes.len()`.
///
/// Looks at eight bytes per step: `x = w ^ 0x0a…0a` has a zero byte where `w` has a
/// line feed, and `(x − 0x01…01) & !x & 0x80…80` marks the lowest zero byte exactly
/// (bits above it may be false positives, which `trailing_zeros` never looks at).
#[inline]
fn find_newline(bytes: &[u8], start: usize) -> usize {
    const ONES: u64 = 0x0101_0101_0101_0101;
    const HIGHS: u64 = 0x8080_8080_8080_8080;
    const LFS: u64 = 0x0a0a_0a0a_0a0a_0a0a;
    let mut i = start;
    while let Some(chunk) = bytes.get(i..i + 8) {
        let mut word = [0u8; 8];
        word.copy_from_slice(chunk);
        let x = u64::from_le_bytes(word) ^ LFS;
        let hits = x.wrapping_sub(ONES) & !x & HIGHS;
        if hits != 0 {
            return i + (hits.trailing_zeros() / 8) as usize;
        }
        i += 8;
    }
    bytes[i.min(bytes.len())..]
        .iter()
        .position(|&b| b == b'\n')
        .map_or(bytes.len(), |k| i + k)
}

/// Parses one float token; `None` when it is not exactly one decimal number.
#[inline]
fn parse_f64(token: &[u8]) -> Option<f64> {
    fast_float2::parse::<f64, _>(token).ok()
}

/// Whether `keyword` starts a statement of the OBJ format other than those parsed (or a
/// comment).
fn is_obj_keyword(keyword: &[u8]) -> bool {
    keyword.starts_with(b"#")
        || matches!(
            keyword,
            b"vn"
                | b"vp"
                | b"o"
                | b"g"
                | b"s"
                | b"l"
                | b"p"
                | b"mg"
                | b"cstype"
                | b"deg"
                | b"bmat"
                | b"step"
                | b"curv"
                | b"curv2"
                | b"surf"
                | b"parm"
                | b"trim"
                | b"hole"
                | b"scrv"
                | b"sp"
                | b"end"
                | b"con"
                | b"bevel"
                | b"c_interp"
                | b"d_interp"
                | b"lod"
                | b"maplib"
                | b"usemap"
                | b"shadow_obj"
                | b"trace_obj"
                | b"ctech"
                | b"stech"
        )
}

/// Splits a face corner `v[/[vt][/vn]]` at its slashes.
#[inline]
fn split_corner(token: &[u8]) -> (&[u8], Option<&[u8]>, Option<&[u8]>) {
    let Some(a) = token.iter().position(|&b| b == b'/') else {
        return (token, None, None);
    };
    let rest = &token[a + 1..];
    match rest.iter().position(|&b| b == b'/') {
        Some(b) => (&token[..a], Some(&rest[..b]), Some(&rest[b + 1..])),
        None => (&token[..a], Some(rest), None),
    }
}

/// Parses a signed decimal integer that fills `token` (`None` on overflow or bad syntax).
#[inline]
fn parse_i64(token: &[u8]) -> Option<i64> {
    let (neg, digits) = match token.first() {
        Some(b'-') => (true, &token[1..]),
        Some(b'+') => (false, &token[1..]),
        _ => (false, token),
    };
    if digits.is_empty() || digits.len() > 18 {
        return None;
    }
    let mut value: i64 = 0;
    for &d in digits {
        if !d.is_ascii_digit() {
            return None;
        }
        value = value * 10 + i64::from(d - b'0');
    }
    Some(if neg { -value } else { value })
}

/// State of one OBJ parse.
struct ObjParser<'p> {
    path: &'p Path,
    line_no: usize,
    positions: Vec<[f64; 3]>,
    uvs: Vec<[f64; 2]>,
    face_offsets: Vec<usize>,
    face_vertices: Vec<u32>,
    face_uvs: Vec<u32>,
    groups: Vec<MaterialGroup>,
    mtllib: Option<String>,
    /// Whether faces carry `vt` indices; fixed by the first face.
    faces_have_uvs: Option<bool>,
    /// Largest 0-based vertex index met in a face and its line (positive indices may point
    /// at vertices defined later, so they are checked at the end).
    max_vertex: Option<(u32, usize)>,
    /// The same for texture indices.
    max_uv: Option<(u32, usize)>,
    /// Whether a skipped line was an OBJ statement or comment (for the message about a
    /// file without vertices).
    any_statement: bool,
    /// Whether a skipped line held anything but white space.
    any_text: bool,
}

impl<'p> ObjParser<'p> {
    fn new(path: &'p Path) -> Self {
        ObjParser {
            path,
            line_no: 0,
            positions: Vec::new(),
            uvs: Vec::new(),
            face_offsets: vec![0],
            face_vertices: Vec::new(),
            face_uvs: Vec::new(),
            groups: Vec::new(),
            mtllib: None,
            faces_have_uvs: None,
            max_vertex: None,
            max_uv: None,
            any_statement: false,
            any_text: false,
        }
    }

    fn error(&self, message: impl Into<String>) -> MeshError {
        MeshError::Parse {
            path: self.path.to_path_buf(),
            line: self.line_no,
            message: message.into(),
        }
    }

    fn error_at(&self, line: usize, message: impl Into<String>) -> MeshError {
        MeshError::Parse {
            path: self.path.to_path_buf(),
            line,
            message: message.into(),
        }
    }

    fn parse(mut self, bytes: &[u8]) -> Result<Mesh, MeshError> {
        let bytes = bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(bytes);
        self.check_text(bytes)?;
        // A rough guess from the ICT files (about 30 bytes per line) saves most regrowth.
        self.positions.reserve(bytes.len() / 100);
        let mut start = 0;
        while start < bytes.len() {
            let end = find_newline(bytes, start);
            self.line_no += 1;
            self.statement(&bytes[start..end])?;
            start = end + 1;
        }
        self.finish()
    }

    /// Refuses content that is plainly not OBJ text before it is parsed as such (where it
    /// would be read as unknown statements): a PLY file or binary data, judged from the
    /// first 8 KiB.
    fn check_text(&self, bytes: &[u8]) -> Result<(), MeshError> {
        let not_obj = |message: String| self.error_at(0, message);
        let first_line = &bytes[..find_newline(bytes, 0)];
        if first_line.strip_suffix(b"\r").unwrap_or(first_line) == b"ply" {
            return Err(not_obj(
                "looks like a PLY file (its first line is 'ply'), not OBJ text; name it .ply"
                    .into(),
            ));
        }
        let head = &bytes[..bytes.len().min(8192)];
        // Text has no NUL bytes and hardly any other control characters (an old file may
        // end in one Ctrl-Z); random bytes have about one in ten.
        let control = |b: u8| (b < 0x20 && !is_space(b) && b != b'\n') || b == 0x7f;
        let nul = head.iter().position(|&b| b == 0);
        let n_control = head.iter().filter(|&&b| control(b)).count();
        if nul.is_some() || n_control > 8 + head.len() / 100 {
            let at = nul.unwrap_or_else(|| head.iter().position(|&b| control(b)).unwrap_or(0));
            return Err(not_obj(format!(
                "not a text OBJ file: it holds binary data (byte 0x{:02x} at offset {at})",
                head[at]
            )));
        }
        Ok(())
    }

    fn statement(&mut self, line: &[u8]) -> Result<(), MeshError> {
        let mut line = Line {
            bytes: line,
            pos: 0,
        };
        let Some(keyword) = line.token() else {
            return Ok(());
        };
        match keyword {
            b"v" => self.vertex(&mut line),
            b"vt" => self.texcoord(&mut line),
            b"f" => self.face(&mut line),
            b"usemtl" => self.usemtl(&mut line),
            b"mtllib" => {
                let name = self.text(line.rest())?;
                if self.mtllib.is_none() {
                    self.mtllib = Some(name);
                }
                Ok(())
            }
            other => {
                self.any_text = true;
                if !self.any_statement && is_obj_keyword(other) {
                    self.any_statement = true;
                }
                Ok(())
            }
        }
    }

    fn text(&self, bytes: &[u8]) -> Result<String, MeshError> {
        String::from_utf8(bytes.to_vec()).map_err(|_| self.error("name is not valid UTF-8"))
    }

    /// Parses the next coordinate of `line`; `what` names it in errors and is only called
    /// on error, so that the hot path formats nothing.
    ///
    /// The number is read in place (longest decimal prefix) and must end at white space or
    /// the end of the line, which makes it exactly `str::parse` of the token.
    #[inline]
    fn number(&self, line: &mut Line<'_>, what: impl Fn() -> String) -> Result<f64, MeshError> {
        line.skip_space();
        let rest = &line.bytes[line.pos..];
        if rest.is_empty() {
            return Err(self.error(format!("expected {}, found end of line", what())));
        }
        if let Ok((value, n)) = fast_float2::parse_partial::<f64, _>(rest)
            && rest.get(n).is_none_or(|&b| is_space(b))
        {
            if value.is_finite() {
                line.pos += n;
                return Ok(value);
            }
            return Err(self.error(format!(
                "{} is not finite ('{}')",
                what(),
                String::from_utf8_lossy(&rest[..n])
            )));
        }
        let token = line.token().unwrap_or_default();
        match parse_f64(token) {
            Some(_) => Err(self.error(format!(
                "{} is not finite ('{}')",
                what(),
                String::from_utf8_lossy(token)
            ))),
            None => Err(self.error(format!(
                "expected {}, found '{}'",
                what(),
                String::from_utf8_lossy(token)
            ))),
        }
    }

    fn vertex(&mut self, line: &mut Line<'_>) -> Result<(), MeshError> {
        // Counted from 1, as the file's faces count them.
        let idx = self.positions.len() + 1;
        let what = |axis: &'static str| move || format!("coordinate {axis} of vertex {idx}");
        let x = self.number(line, what("x"))?;
        let y = self.number(line, what("y"))?;
        let z = self.number(line, what("z"))?;
        self.positions.push([x, y, z]);
        Ok(())
    }

    fn texcoord(&mut self, line: &mut Line<'_>) -> Result<(), MeshError> {
        let idx = self.uvs.len() + 1;
        let what = |axis: &'static str| move || format!("coordinate {axis} of UV {idx}");
        let u = self.number(line, what("u"))?;
        line.skip_space();
        let v = if line.pos < line.bytes.len() {
            self.number(line, what("v"))?
        } else {
            0.0
        };
        self.uvs.push([u, v]);
        Ok(())
    }

    /// Turns a 1-based or negative OBJ index into a 0-based one; `count` is the number of
    /// elements read so far (negative indices are relative to it).
    fn resolve(&self, raw: i64, count: usize, what: &str) -> Result<u32, MeshError> {
        let idx = if raw > 0 {
            raw - 1
        } else if raw < 0 {
            let idx = count as i64 + raw;
            if idx < 0 {
                return Err(self.error(format!(
                    "relative {what} index {raw} points before the first {what} ({count} read \
                     so far)"
                )));
            }
            idx
        } else {
            return Err(self.error(format!(
                "{what} index 0 is invalid (OBJ indices start at 1)"
            )));
        };
        u32::try_from(idx)
            .map_err(|_| self.error(format!("{what} index {raw} exceeds the supported 2^32")))
    }

    fn face(&mut self, line: &mut Line<'_>) -> Result<(), MeshError> {
        let first_corner = self.face_vertices.len();
        while let Some(token) = line.token() {
            let (v_part, vt_part, vn_part) = split_corner(token);
            let (path, line_no) = (self.path, self.line_no);
            let bad = || MeshError::Parse {
                path: path.to_path_buf(),
                line: line_no,
                message: format!(
                    "bad face corner '{}' (expected v, v/vt, v//vn or v/vt/vn)",
                    String::from_utf8_lossy(token)
                ),
            };
            // Digits too many for i64 are an index too large, not a malformed corner.
            let too_large = |part: &[u8], what: &str| {
                let digits = part.strip_prefix(b"-").unwrap_or(part);
                (!digits.is_empty() && digits.iter().all(u8::is_ascii_digit)).then(|| {
                    MeshError::Parse {
                        path: path.to_path_buf(),
                        line: line_no,
                        message: format!(
                            "{what} index {} exceeds the supported 2^32",
                            String::from_utf8_lossy(part)
                        ),
                    }
                })
            };
            let v_raw =
                parse_i64(v_part).ok_or_else(|| too_large(v_part, "vertex").unwrap_or_else(bad))?;
            let v = self.resolve(v_raw, self.positions.len(), "vertex")?;
            if v_raw > 0 && self.max_vertex.is_none_or(|(m, _)| v > m) {
                self.max_vertex = Some((v, self.line_no));
            }
            let vt = match vt_part {
                Some(p) if !p.is_empty() => {
                    let raw =
                        parse_i64(p).ok_or_else(|| too_large(p, "texture").unwrap_or_else(bad))?;
                    let vt = self.resolve(raw, self.uvs.len(), "texture")?;
                    if raw > 0 && self.max_uv.is_none_or(|(m, _)| vt > m) {
                        self.max_uv = Some((vt, self.line_no));
                    }
                    Some(vt)
                }
                _ => None,
            };
            if let Some(vn) = vn_part
                && !vn.is_empty()
                && parse_i64(vn).is_none()
            {
                return Err(bad());
            }
            let has_uv = vt.is_some();
            match self.faces_have_uvs {
                None => self.faces_have_uvs = Some(has_uv),
                Some(expected) if expected != has_uv => {
                    return Err(self.error(if expected {
                        "face corner lacks a texture index but earlier corners have one"
                    } else {
                        "face corner has a texture index but earlier corners have none"
                    }));
                }
                Some(_) => {}
            }
            self.face_vertices.push(v);
            if let Some(vt) = vt {
                self.face_uvs.push(vt);
            }
        }
        let n = self.face_vertices.len() - first_corner;
        if n < 3 {
            return Err(self.error(format!("face has {n} corners, expected at least 3")));
        }
        self.face_offsets.push(self.face_vertices.len());
        Ok(())
    }

    fn usemtl(&mut self, line: &mut Line<'_>) -> Result<(), MeshError> {
        let name = self.text(line.rest())?;
        let n_faces = self.face_offsets.len() - 1;
        // A run with no faces yet is replaced by the new one.
        if self.groups.last().is_some_and(|g| g.first_face == n_faces) {
            self.groups.pop();
        }
        if self.groups.last().is_none_or(|g| g.name != name) {
            self.groups.push(MaterialGroup {
                name,
                first_face: n_faces,
                n_faces: 0,
            });
        }
        Ok(())
    }

    fn finish(mut self) -> Result<Mesh, MeshError> {
        let n_faces = self.face_offsets.len() - 1;
        if self.positions.is_empty() {
            let any = self.any_statement
                || n_faces > 0
                || !self.uvs.is_empty()
                || self.mtllib.is_some()
                || !self.groups.is_empty();
            return Err(self.error_at(
                0,
                if !any && !self.any_text {
                    "empty file; expected OBJ text with 'v x y z' and 'f' lines".to_string()
                } else if any {
                    "no vertices ('v x y z' lines); a mesh needs at least one".to_string()
                } else {
                    let lines = match self.line_no {
                        1 => "its one line is not".to_string(),
                        n => format!("none of its {n} lines is"),
                    };
                    format!(
                        "not an OBJ file: {lines} an OBJ statement (expected lines such as \
                         'v x y z' and 'f 1 2 3')"
                    )
                },
            ));
        }
        if let Some((max, line)) = self.max_vertex
            && max as usize >= self.positions.len()
        {
            return Err(self.error_at(
                line,
                format!(
                    "face refers to vertex {} but the file has {} vertices",
                    u64::from(max) + 1,
                    self.positions.len()
                ),
            ));
        }
        if let Some((max, line)) = self.max_uv
            && max as usize >= self.uvs.len()
        {
            return Err(self.error_at(
                line,
                format!(
                    "face refers to texture coordinate {} but the file has {} (vt)",
                    u64::from(max) + 1,
                    self.uvs.len()
                ),
            ));
        }
        if self.groups.last().is_some_and(|g| g.first_face == n_faces) {
            self.groups.pop();
        }
        let starts: Vec<usize> = self.groups.iter().map(|g| g.first_face).collect();
        for (k, g) in self.groups.iter_mut().enumerate() {
            let end = starts.get(k + 1).copied().unwrap_or(n_faces);
            g.n_faces = end - g.first_face;
        }
        // `vt` lines are kept even when no face refers to them, so that a round trip is exact.
        let face_uvs = if self.faces_have_uvs == Some(true) {
            self.face_uvs
        } else {
            Vec::new()
        };
        Ok(Mesh {
            positions: self.positions,
            topology: Topology {
                face_offsets: self.face_offsets,
                face_vertices: self.face_vertices,
                uvs: self.uvs,
                face_uvs,
                groups: self.groups,
                mtllib: self.mtllib,
            },
        })
    }
}
