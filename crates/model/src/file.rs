//! The model file: one `.npz` archive that `numpy.load` opens, holding every array of a
//! [`FaceModel`] plus a `metadata_json` byte array (UTF-8 JSON: format, version, units,
//! Euler convention, names). Documented in `data_schema/model.md`.
//!
//! Arrays (written in C order, read in C or Fortran order): `template [V,3] f8`,
//! `identity_basis [K,V,3]`, `expression_basis [E,V,3]`, `joint_regressor [J,V]`,
//! `joint_limits [J,3,2]` (radians), `skin_weights [V,5]` (`f8`, or `f4` on read),
//! `landmarks [68] i8`, `face_offsets [F+1] i8`, `face_vertices [C] i4`, `uvs [T,2] f8`,
//! `face_uvs [C] i4`. Files are written to a temporary file in the target folder and
//! renamed into place.
//!
//! An `.npz` is a zip archive of `.npy` files named after their arrays; numpy writes its
//! entries stored or deflated, and those are the two methods read here. Each entry is read
//! to its end, so that its CRC-32 is checked, and its header's shape and dtype are checked
//! against its size before its data is decoded. [`load`] then checks the metadata's
//! conventions and [`FaceModel::validate`] the rest (limits, ranges, indices, names).

use crate::skeleton::{JOINT_NAMES, JOINT_PARENTS, N_INFLUENCES, N_JOINTS, Skeleton};
use crate::{FaceModel, ModelError, Region};
use facefit_mesh::{MaterialGroup, Topology};
use faer::Mat;
use npyz::WriterBuilder;
use std::io::{Read, Seek, Write};
use std::path::Path;

/// The archive being written: the `.npy` entries go in one by one.
type NpzWriter<W> = zip::ZipWriter<W>;
/// The archive being read.
type NpzArchive<R> = zip::ZipArchive<R>;

/// Format name stored in the metadata.
pub const FORMAT: &str = "facefit-model";
/// Format version stored in the metadata.
pub const VERSION: u32 = 1;
/// The Euler convention, stated as stored in every model file.
pub const EULER_CONVENTION: &str =
    "R = Rx(a) * Ry(b) * Rz(c), radians, column vectors, right-handed, model axes";

#[derive(serde::Serialize, serde::Deserialize)]
struct Metadata {
    format: String,
    version: u32,
    units: String,
    euler_convention: String,
    joint_names: Vec<String>,
    joint_parents: Vec<Option<usize>>,
    skin_influences: Vec<String>,
    expression_names: Vec<String>,
    regions: Vec<Region>,
    material_groups: Vec<(String, usize, usize)>,
    #[serde(default)]
    mtllib: Option<String>,
    notes: Vec<String>,
}

fn influence_names() -> Vec<String> {
    std::iter::once("base")
        .chain(JOINT_NAMES)
        .map(String::from)
        .collect()
}

/// Storage precision of the float arrays in a model file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Precision {
    /// `f8`: exact (the default).
    F64,
    /// `f4`: half the size, about 7 significant digits (1e-6 cm on a face).
    F32,
}

/// Writes `model` to `path` atomically, in `f8`.
pub fn save(model: &FaceModel, path: &Path) -> Result<(), ModelError> {
    save_as(model, path, Precision::F64)
}

/// Writes `model` to `path` atomically with float arrays in `precision`.
pub fn save_as(model: &FaceModel, path: &Path, precision: Precision) -> Result<(), ModelError> {
    facefit_mesh::write_atomic(path, |w| {
        let mut npz = NpzWriter::new(w);
        write_all(model, &mut npz, precision)?;
        npz.finish()?;
        Ok(())
    })?;
    Ok(())
}

fn array<W: Write + Seek, T: npyz::AutoSerialize>(
    npz: &mut NpzWriter<W>,
    name: &str,
    shape: &[usize],
    data: impl IntoIterator<Item = T>,
) -> std::io::Result<()> {
    // The .npy bytes are built in memory and handed to the compressor in one write:
    // element by element, the compressor's per-call cost made a model file take 10 s.
    // Level 1: 0.6 s for ICT's model, a file 5% larger than at the default level (2.7 s).
    let shape: Vec<u64> = shape.iter().map(|&s| s as u64).collect();
    let mut bytes = Vec::new();
    let mut w = npyz::WriteOptions::new()
        .default_dtype()
        .shape(&shape)
        .writer(&mut bytes)
        .begin_nd()?;
    w.extend(data)?;
    w.finish()?;
    let opts = zip::write::FileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated)
        .compression_level(Some(1));
    npz.start_file(format!("{name}.npy"), opts)?;
    npz.write_all(&bytes)
}

fn floats<W: Write + Seek>(
    npz: &mut NpzWriter<W>,
    name: &str,
    shape: &[usize],
    data: impl IntoIterator<Item = f64>,
    precision: Precision,
) -> std::io::Result<()> {
    match precision {
        Precision::F64 => array(npz, name, shape, data),
        Precision::F32 => array(npz, name, shape, data.into_iter().map(|x| x as f32)),
    }
}

fn write_all<W: Write + Seek>(
    m: &FaceModel,
    npz: &mut NpzWriter<W>,
    precision: Precision,
) -> std::io::Result<()> {
    let v = m.n_vertices();
    let t = &m.topology;
    let template = m.template.iter().flatten().copied();
    floats(npz, "template", &[v, 3], template, precision)?;
    for (name, basis) in [
        ("identity_basis", &m.identity_basis),
        ("expression_basis", &m.expression_basis),
    ] {
        let k = basis.ncols();
        let data = (0..k).flat_map(|c| basis.col(c).iter().copied().collect::<Vec<_>>());
        floats(npz, name, &[k, v, 3], data, precision)?;
    }
    let mut reg = vec![0.0; N_JOINTS * v];
    for (j, row) in m.skeleton.regressor.iter().enumerate() {
        for &(i, w) in row {
            reg[j * v + i as usize] = w;
        }
    }
    array(npz, "joint_regressor", &[N_JOINTS, v], reg)?;
    array(
        npz,
        "joint_limits",
        &[N_JOINTS, 3, 2],
        m.skeleton.limits.iter().flatten().flatten().copied(),
    )?;
    array(
        npz,
        "skin_weights",
        &[v, N_INFLUENCES],
        m.skin_weights.iter().flatten().copied(),
    )?;
    array(
        npz,
        "landmarks",
        &[m.landmarks.len()],
        m.landmarks.iter().map(|&i| i as i64),
    )?;
    array(
        npz,
        "face_offsets",
        &[t.face_offsets.len()],
        t.face_offsets.iter().map(|&i| i as i64),
    )?;
    array(
        npz,
        "face_vertices",
        &[t.face_vertices.len()],
        t.face_vertices.iter().map(|&i| i as i32),
    )?;
    array(
        npz,
        "uvs",
        &[t.uvs.len(), 2],
        t.uvs.iter().flatten().copied(),
    )?;
    array(
        npz,
        "face_uvs",
        &[t.face_uvs.len()],
        t.face_uvs.iter().map(|&i| i as i32),
    )?;
    let meta = Metadata {
        format: FORMAT.into(),
        version: VERSION,
        units: "cm".into(),
        euler_convention: EULER_CONVENTION.into(),
        joint_names: JOINT_NAMES.iter().map(|s| s.to_string()).collect(),
        joint_parents: JOINT_PARENTS.to_vec(),
        skin_influences: influence_names(),
        expression_names: m.expression_names.clone(),
        regions: m.regions.clone(),
        material_groups: t
            .groups
            .iter()
            .map(|g| (g.name.clone(), g.first_face, g.n_faces))
            .collect(),
        mtllib: t.mtllib.clone(),
        notes: m.notes.clone(),
    };
    let json = serde_json::to_vec_pretty(&meta).map_err(std::io::Error::other)?;
    array(npz, "metadata_json", &[json.len()], json)
}

struct Reader<'p, R: Read + Seek> {
    npz: NpzArchive<R>,
    path: &'p Path,
}

/// numpy's name of a scalar type, for messages.
fn numpy_name<T>() -> &'static str {
    match std::any::type_name::<T>() {
        "f64" => "f8",
        "f32" => "f4",
        "i64" => "i8",
        "i32" => "i4",
        "u8" => "u1",
        other => other,
    }
}

impl<R: Read + Seek> Reader<'_, R> {
    fn bad(&self, field: &str, message: impl Into<String>) -> ModelError {
        ModelError::invalid(self.path, field, message)
    }

    /// Reads array `name` as `T` (or from `A` storage, converted, when the file used it)
    /// in C order, whichever order the file stores it in, and checks its shape.
    ///
    /// The entry is streamed: its `.npy` header first, then exactly the bytes its shape
    /// and dtype need (one more is asked for, to catch extra data), so a header that
    /// claims more than the entry holds, or an entry that inflates to more than its header
    /// says, is refused without reading or allocating beyond what the entry holds and the
    /// header accounts for. Reading on to the entry's end checks the archive's CRC-32.
    fn read<T: npyz::Deserialize + Copy, A: npyz::Deserialize + Into<T>>(
        &mut self,
        name: &str,
        shape: &[Option<usize>],
    ) -> Result<(Vec<T>, Vec<usize>), ModelError> {
        let path = self.path;
        let bad = |message: String| ModelError::invalid(path, name, message);
        let mut file = self.entry(name)?;
        let header = npy_header(&mut file).map_err(|e| {
            if is_checksum(&e) {
                entry_error(path, name, &e)
            } else if e.kind() == std::io::ErrorKind::FileTooLarge {
                bad(format!("{e} (the file is corrupt)"))
            } else {
                bad(format!("not a .npy array: {e}"))
            }
        })?;
        let got: Vec<usize> = header.shape().iter().map(|&s| s as usize).collect();
        let ok = got.len() == shape.len()
            && got
                .iter()
                .zip(shape)
                .all(|(g, s)| s.is_none_or(|s| s == *g));
        if !ok {
            return Err(bad(format!(
                "shape {got:?}, expected {shape:?} (None = any)"
            )));
        }
        let dtype = header.dtype();
        // The element count and byte size from the header, checked before anything is
        // allocated for them.
        let size = header
            .shape()
            .iter()
            .try_fold(1u64, |n, &s| n.checked_mul(s))
            .zip(dtype.num_bytes())
            .and_then(|(n, b)| n.checked_mul(b as u64));
        let Some(size) = size else {
            return Err(bad(format!(
                "shape {got:?} of {} needs more bytes than can be counted (the file is \
                 corrupt)",
                dtype.descr()
            )));
        };
        let needs = |held: String| {
            bad(format!(
                "{held} bytes of data, but shape {got:?} of {} needs {size} (the file is \
                 truncated or corrupt)",
                dtype.descr(),
            ))
        };
        // The archive's own size for the entry is only a hint: a corrupt one may claim any.
        let mut body = Vec::with_capacity(size.min(file.size()).min(1 << 28) as usize);
        let taken = (&mut file)
            .take(size + 1)
            .read_to_end(&mut body)
            .and_then(|_| {
                // At the entry's end, the reader checks the archive's CRC-32.
                let mut rest = [0u8; 1];
                if body.len() as u64 == size {
                    file.read(&mut rest)
                } else {
                    Ok(0)
                }
            });
        if let Err(e) = taken {
            return Err(entry_error(path, name, &e));
        }
        if body.len() as u64 != size {
            let held = if body.len() as u64 > size {
                format!("more than {size}")
            } else {
                body.len().to_string()
            };
            return Err(needs(held));
        }
        drop(file);
        let order = header.order();
        let file = npyz::NpyFile::with_header(header, &body[..]);
        let data: std::io::Result<Vec<T>> = match file.try_data::<T>() {
            Ok(r) => r.collect(),
            Err(file) => match file.try_data::<A>() {
                Ok(r) => r.map(|x| x.map(Into::into)).collect(),
                Err(_) => {
                    let (t, a) = (numpy_name::<T>(), numpy_name::<A>());
                    let want = if t == a {
                        t.to_string()
                    } else {
                        format!("{t} or {a}")
                    };
                    return Err(bad(format!("dtype {}, expected {want}", dtype.descr())));
                }
            },
        };
        let data = data.map_err(|e| bad(format!("unreadable data: {e}")))?;
        let data = match order {
            npyz::Order::C => data,
            npyz::Order::Fortran => fortran_to_c(&data, &got),
        };
        Ok((data, got))
    }

    /// The archive's entry `name.npy`, open for reading.
    fn entry(&mut self, name: &str) -> Result<zip::read::ZipFile<'_>, ModelError> {
        let path = self.path;
        match self.npz.by_name(&format!("{name}.npy")) {
            Ok(f) => Ok(f),
            Err(zip::result::ZipError::FileNotFound) => Err(ModelError::invalid(
                path,
                name,
                "array missing from the model file",
            )),
            Err(e) => Err(ModelError::invalid(path, name, e.to_string())),
        }
    }
}

/// Whether `e` is zip's report of a CRC-32 mismatch at an entry's end (in these words).
/// The largest `.npy` header [`npy_header`] reads, bytes (numpy itself refuses headers
/// over 10,000 bytes by default).
pub const MAX_NPY_HEADER_BYTES: usize = 1 << 16;

/// Reads a `.npy` header from `r`, leaving `r` at the first byte of the data.
///
/// Unlike [`npyz::NpyHeader::from_reader`], a header whose shape holds more elements than
/// 64 bits count is an error (kind [`std::io::ErrorKind::FileTooLarge`], its message
/// naming the shape) rather than an arithmetic overflow inside npyz (a panic in builds
/// with overflow checks), and a header longer than [`MAX_NPY_HEADER_BYTES`] is refused
/// before it is read. Other malformed headers give npyz's own errors.
pub fn npy_header(r: &mut impl Read) -> std::io::Result<npyz::NpyHeader> {
    let invalid = |m: String| std::io::Error::new(std::io::ErrorKind::InvalidData, m);
    // Magic (6 bytes), major and minor version, then the header length: 2 bytes in
    // version 1, 4 in versions 2 and 3.
    let mut bytes = vec![0u8; 8];
    r.read_exact(&mut bytes)?;
    let len_bytes = match (&bytes[..6], bytes[6]) {
        (b"\x93NUMPY", 1) => 2,
        (b"\x93NUMPY", 2 | 3) => 4,
        // npyz says what is wrong with the magic or the version.
        _ => return npyz::NpyHeader::from_reader(&mut bytes.as_slice().chain(r)),
    };
    let mut len = [0u8; 4];
    r.read_exact(&mut len[..len_bytes])?;
    bytes.extend_from_slice(&len[..len_bytes]);
    let n = u32::from_le_bytes(len) as usize;
    if n > MAX_NPY_HEADER_BYTES {
        return Err(invalid(format!(
            "a .npy header of {n} bytes, expected at most {MAX_NPY_HEADER_BYTES}"
        )));
    }
    let start = bytes.len();
    bytes.resize(start + n, 0);
    r.read_exact(&mut bytes[start..])?;
    if let Some(shape) = npy_shape(&String::from_utf8_lossy(&bytes[start..]))
        && shape
            .iter()
            .try_fold(1u64, |p, &d| p.checked_mul(d))
            .is_none()
    {
        return Err(std::io::Error::new(
            std::io::ErrorKind::FileTooLarge,
            format!("shape {shape:?} holds more elements than 64 bits count"),
        ));
    }
    npyz::NpyHeader::from_reader(&mut bytes.as_slice())
}

/// The `shape` tuple of a `.npy` header's dictionary, where it reads as non-negative
/// integers (otherwise `None`, and npyz's parser says what is wrong).
fn npy_shape(dict: &str) -> Option<Vec<u64>> {
    let at = dict.find("'shape'").or_else(|| dict.find("\"shape\""))?;
    let rest = &dict[at..];
    let open = rest.find('(')?;
    let close = open + rest[open..].find(')')?;
    rest[open + 1..close]
        .split(',')
        .map(str::trim)
        .filter(|d| !d.is_empty())
        .map(|d| d.trim_end_matches('L').parse().ok())
        .collect()
}

fn is_checksum(e: &std::io::Error) -> bool {
    e.to_string() == "Invalid checksum"
}

/// The error for an entry of the archive that cannot be read to its end.
fn entry_error(path: &Path, name: &str, e: &std::io::Error) -> ModelError {
    let field = format!("array {name}");
    if is_checksum(e) {
        ModelError::invalid(
            path,
            field,
            "the archive's checksum does not match (the file is corrupt)",
        )
    } else {
        ModelError::invalid(
            path,
            field,
            format!("the archive's entry cannot be read (the file is corrupt): {e}"),
        )
    }
}

/// Reorders `data`, an array of `shape` stored in Fortran order (first index fastest),
/// into C order (last index fastest).
fn fortran_to_c<T: Copy>(data: &[T], shape: &[usize]) -> Vec<T> {
    if shape.len() < 2 {
        return data.to_vec();
    }
    // Offset in `data` of C index `idx`: Σ idx[k] · stride[k], stride[k] = Π shape[..k].
    let mut stride = Vec::with_capacity(shape.len());
    let mut s = 1;
    for &n in shape {
        stride.push(s);
        s *= n;
    }
    let mut idx = vec![0; shape.len()];
    let mut offset = 0;
    let mut out = Vec::with_capacity(data.len());
    for _ in 0..data.len() {
        out.push(data[offset]);
        for k in (0..shape.len()).rev() {
            idx[k] += 1;
            offset += stride[k];
            if idx[k] < shape[k] {
                break;
            }
            offset -= stride[k] * shape[k];
            idx[k] = 0;
        }
    }
    out
}

/// The field name of an [`Inconsistency`](crate::Inconsistency) as the file has it: the
/// names, regions and material groups live in `metadata_json`.
fn file_field(field: &str) -> String {
    let in_metadata = ["expression_names", "regions", "material_groups", "mtllib"]
        .iter()
        .any(|m| {
            field
                .strip_prefix(m)
                .is_some_and(|rest| !rest.starts_with('_'))
        });
    if in_metadata {
        format!("metadata_json.{field}")
    } else {
        field.to_string()
    }
}

/// Reads a model file written by [`save`] (or by numpy following `data_schema/model.md`).
pub fn load(path: &Path) -> Result<FaceModel, ModelError> {
    let file = std::fs::File::open(path).map_err(|e| ModelError::io(path, e))?;
    if file.metadata().is_ok_and(|m| m.is_dir()) {
        return Err(ModelError::io(
            path,
            std::io::Error::new(
                std::io::ErrorKind::IsADirectory,
                "a directory, not a model file (.npz)",
            ),
        ));
    }
    if file.metadata().is_ok_and(|m| m.len() == 0) {
        return Err(ModelError::io(
            path,
            std::io::Error::new(
                std::io::ErrorKind::InvalidData,
                "an empty file, expected a model file (.npz)",
            ),
        ));
    }
    let npz = NpzArchive::new(std::io::BufReader::new(file)).map_err(|e| match e {
        zip::result::ZipError::Io(e) => ModelError::io(path, e),
        e => ModelError::io(
            path,
            std::io::Error::new(
                std::io::ErrorKind::InvalidData,
                format!("not a model file (.npz, a zip archive: {e})"),
            ),
        ),
    })?;
    let mut r = Reader { npz, path };
    if !r.npz.file_names().any(|n| n == "metadata_json.npy") {
        // Any other archive (a NumPy `savez`, a zip of something else): say what it holds.
        let mut held: Vec<&str> = r.npz.file_names().collect();
        held.sort_unstable();
        let shown = match held.len() {
            0 => "nothing".to_string(),
            n if n <= 8 => held.join(", "),
            n => format!("{}, … ({n} entries)", held[..8].join(", ")),
        };
        return Err(r.bad(
            "metadata_json",
            format!(
                "array missing from the model file: an archive of {shown}, not a facefit \
                 model (data_schema/model.md; `facefit import-ict` writes one)"
            ),
        ));
    }
    let (meta_bytes, _) = r.read::<u8, u8>("metadata_json", &[None])?;
    let meta: Metadata =
        serde_json::from_slice(&meta_bytes).map_err(|e| r.bad("metadata_json", e.to_string()))?;
    if meta.format != FORMAT || meta.version != VERSION {
        return Err(r.bad(
            "metadata_json",
            format!(
                "format {} v{}, expected {FORMAT} v{VERSION}",
                meta.format, meta.version
            ),
        ));
    }
    check_metadata(&meta)
        .map_err(|(field, message)| r.bad(&format!("metadata_json.{field}"), message))?;
    let (template, s) = r.read::<f64, f32>("template", &[None, Some(3)])?;
    let v = s[0];
    let mut basis = |name: &str| -> Result<Mat<f64>, ModelError> {
        let (d, s) = r.read::<f64, f32>(name, &[None, Some(v), Some(3)])?;
        Ok(Mat::from_fn(3 * v, s[0], |row, col| d[col * 3 * v + row]))
    };
    let identity_basis = basis("identity_basis")?;
    let expression_basis = basis("expression_basis")?;
    let (reg, _) = r.read::<f64, f32>("joint_regressor", &[Some(N_JOINTS), Some(v)])?;
    let regressor = std::array::from_fn(|j| {
        (0..v)
            .filter(|&i| reg[j * v + i] != 0.0)
            .map(|i| (i as u32, reg[j * v + i]))
            .collect()
    });
    let (lim, _) = r.read::<f64, f32>("joint_limits", &[Some(N_JOINTS), Some(3), Some(2)])?;
    let limits = std::array::from_fn(|j| {
        std::array::from_fn(|a| [lim[j * 6 + a * 2], lim[j * 6 + a * 2 + 1]])
    });
    let (sw, _) = r.read::<f64, f32>("skin_weights", &[Some(v), Some(N_INFLUENCES)])?;
    let (landmarks, _) = r.read::<i64, i32>("landmarks", &[None])?;
    let (face_offsets, _) = r.read::<i64, i32>("face_offsets", &[None])?;
    let (face_vertices, _) = r.read::<i32, i32>("face_vertices", &[None])?;
    let (uvs, _) = r.read::<f64, f32>("uvs", &[None, Some(2)])?;
    let (face_uvs, _) = r.read::<i32, i32>("face_uvs", &[None])?;
    let to_u32 = |name: &str, x: Vec<i64>| -> Result<Vec<u32>, ModelError> {
        x.into_iter()
            .map(|i| {
                u32::try_from(i)
                    .map_err(|_| ModelError::invalid(path, name, format!("index {i} out of range")))
            })
            .collect()
    };
    let face_offsets: Vec<usize> = to_u32("face_offsets", face_offsets)?
        .into_iter()
        .map(|i| i as usize)
        .collect();
    let corners = face_vertices.len();
    if face_offsets.first() != Some(&0)
        || face_offsets.last() != Some(&corners)
        || face_offsets.windows(2).any(|w| w[1] < w[0] + 3)
    {
        return Err(ModelError::invalid(
            path,
            "face_offsets",
            "must start at 0, end at len(face_vertices), and give faces of ≥ 3 corners",
        ));
    }
    if !face_uvs.is_empty() && face_uvs.len() != corners {
        return Err(ModelError::invalid(
            path,
            "face_uvs",
            format!(
                "{} entries, expected {corners} (one per corner) or 0",
                face_uvs.len()
            ),
        ));
    }
    let n_uv = uvs.len() / 2;
    let face_uvs = to_u32("face_uvs", face_uvs.into_iter().map(i64::from).collect())?;
    if face_uvs.iter().any(|&i| i as usize >= n_uv) {
        return Err(ModelError::invalid(
            path,
            "face_uvs",
            format!("index ≥ number of uvs ({n_uv})"),
        ));
    }
    let topology = Topology {
        face_offsets,
        face_vertices: to_u32(
            "face_vertices",
            face_vertices.into_iter().map(i64::from).collect(),
        )?,
        uvs: uvs.chunks_exact(2).map(|p| [p[0], p[1]]).collect(),
        face_uvs,
        groups: meta
            .material_groups
            .iter()
            .map(|(name, first_face, n_faces)| MaterialGroup {
                name: name.clone(),
                first_face: *first_face,
                n_faces: *n_faces,
            })
            .collect(),
        mtllib: meta.mtllib.clone(),
    };
    let model = FaceModel {
        topology,
        template: template
            .chunks_exact(3)
            .map(|p| [p[0], p[1], p[2]])
            .collect(),
        identity_basis,
        expression_basis,
        expression_names: meta.expression_names,
        skeleton: Skeleton { limits, regressor },
        skin_weights: sw
            .chunks_exact(N_INFLUENCES)
            .map(|w| std::array::from_fn(|i| w[i]))
            .collect(),
        landmarks: to_u32("landmarks", landmarks)?,
        regions: meta.regions,
        notes: meta.notes,
    };
    model
        .validate()
        .map_err(|e| ModelError::invalid(path, file_field(&e.field), e.message))?;
    Ok(model)
}

/// Checks the metadata fields that state conventions of the format (units, Euler angles,
/// the skeleton): the reader does not convert, so a file that states others is refused.
/// The error is `(field, message)`.
fn check_metadata(meta: &Metadata) -> Result<(), (&'static str, String)> {
    if meta.units != "cm" {
        return Err((
            "units",
            format!(
                "{:?}, expected \"cm\" (the only unit models are stored in)",
                meta.units
            ),
        ));
    }
    if meta.euler_convention != EULER_CONVENTION {
        return Err((
            "euler_convention",
            format!("{:?}, expected {EULER_CONVENTION:?}", meta.euler_convention),
        ));
    }
    if meta.joint_names != JOINT_NAMES {
        return Err((
            "joint_names",
            format!("{:?}, expected {JOINT_NAMES:?}", meta.joint_names),
        ));
    }
    if meta.joint_parents != JOINT_PARENTS {
        let show = |p: &[Option<usize>]| {
            let items: Vec<String> = p
                .iter()
                .map(|p| p.map_or("null".into(), |p| p.to_string()))
                .collect();
            format!("[{}]", items.join(", "))
        };
        return Err((
            "joint_parents",
            format!(
                "{}, expected {} (the skeleton is fixed: neck the root, the others its \
                 children)",
                show(&meta.joint_parents),
                show(&JOINT_PARENTS)
            ),
        ));
    }
    if meta.skin_influences != influence_names() {
        return Err((
            "skin_influences",
            format!(
                "{:?}, expected {:?}",
                meta.skin_influences,
                influence_names()
            ),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::fortran_to_c;

    #[test]
    fn fortran_order_becomes_c_order() {
        // A [2, 3, 2] array with element (i, j, k) = 100 i + 10 j + k, laid out with the
        // first index fastest, comes back with the last index fastest.
        let shape = [2, 3, 2];
        let mut fortran = vec![0; 12];
        for i in 0..2 {
            for j in 0..3 {
                for k in 0..2 {
                    fortran[i + 2 * j + 6 * k] = 100 * i + 10 * j + k;
                }
            }
        }
        let c = fortran_to_c(&fortran, &shape);
        let want: Vec<usize> = (0..2)
            .flat_map(|i| (0..3).flat_map(move |j| (0..2).map(move |k| 100 * i + 10 * j + k)))
            .collect();
        assert_eq!(c, want);
        assert_eq!(fortran_to_c(&[1, 2, 3], &[3]), [1, 2, 3]);
        assert!(fortran_to_c::<u8>(&[], &[0, 3]).is_empty());
    }
}
