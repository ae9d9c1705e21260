//! The model file reader on files edited from `assets/ict-lite.npz`: arrays numpy stores in
//! Fortran order read as their C-order twins; a damaged archive, a wrong array size or
//! dtype, disordered joint limits and metadata that disagrees with the arrays are refused
//! with the file and the array or field named; a folder is said to be one.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use facefit_model::{FaceModel, file};
use serde_json::{Value, json};

fn lite_path() -> PathBuf {
    facefit_testdata::workspace_root().join("assets/ict-lite.npz")
}

/// The model as the reader gives it, for comparisons.
fn lite() -> &'static FaceModel {
    static M: OnceLock<FaceModel> = OnceLock::new();
    M.get_or_init(|| file::load(&lite_path()).unwrap())
}

/// The archive's entries, `(array name, .npy bytes)`, in archive order.
type Entries = Vec<(String, Vec<u8>)>;

fn entries() -> Entries {
    static E: OnceLock<Entries> = OnceLock::new();
    E.get_or_init(|| {
        let f = std::fs::File::open(lite_path()).unwrap();
        let mut z = zip::ZipArchive::new(f).unwrap();
        (0..z.len())
            .map(|i| {
                let mut e = z.by_index(i).unwrap();
                let name = e.name().strip_suffix(".npy").unwrap().to_string();
                let mut bytes = Vec::new();
                e.read_to_end(&mut bytes).unwrap();
                (name, bytes)
            })
            .collect()
    })
    .clone()
}

fn write_npz(path: &Path, entries: &Entries, method: zip::CompressionMethod) {
    let mut z = zip::ZipWriter::new(std::fs::File::create(path).unwrap());
    for (name, bytes) in entries {
        let opts = zip::write::FileOptions::default().compression_method(method);
        z.start_file(format!("{name}.npy"), opts).unwrap();
        z.write_all(bytes).unwrap();
    }
    z.finish().unwrap();
}

/// A `.npy` (version 1.0) header's dict text and the data after it.
fn split(npy: &[u8]) -> (String, &[u8]) {
    assert_eq!(&npy[..8], b"\x93NUMPY\x01\x00");
    let n = u16::from_le_bytes([npy[8], npy[9]]) as usize;
    let dict = std::str::from_utf8(&npy[10..10 + n]).unwrap();
    (dict.trim_end().to_string(), &npy[10 + n..])
}

/// A `.npy` (version 1.0) from a header dict and data, padded as numpy pads it.
fn join(dict: &str, body: &[u8]) -> Vec<u8> {
    let mut header = dict.to_string();
    while !(10 + header.len() + 1).is_multiple_of(64) {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend((header.len() as u16).to_le_bytes());
    out.extend(header.as_bytes());
    out.extend(body);
    out
}

fn entry<'a>(entries: &'a mut Entries, name: &str) -> &'a mut Vec<u8> {
    &mut entries.iter_mut().find(|e| e.0 == name).unwrap().1
}

fn shape(npy: &[u8]) -> Vec<usize> {
    let h = npyz::NpyHeader::from_reader(npy).unwrap();
    h.shape().iter().map(|&s| s as usize).collect()
}

/// The entries with `metadata_json` edited by `edit`.
fn with_metadata(edit: impl FnOnce(&mut Value)) -> Entries {
    let mut e = entries();
    let npy = entry(&mut e, "metadata_json");
    let (dict, body) = split(npy);
    assert!(dict.contains("'|u1'"), "{dict}");
    let mut meta: Value = serde_json::from_slice(body).unwrap();
    edit(&mut meta);
    let body = serde_json::to_vec(&meta).unwrap();
    let dict = format!(
        "{{'descr': '|u1', 'fortran_order': False, 'shape': ({},), }}",
        body.len()
    );
    *npy = join(&dict, &body);
    e
}

/// The entries with array `name` (of `f8` or `i8` elements) edited as `f64` / `i64`.
fn with_f8(name: &str, edit: impl FnOnce(&mut Vec<f64>)) -> Entries {
    let mut e = entries();
    let npy = entry(&mut e, name);
    let (dict, body) = split(npy);
    assert!(dict.contains("'<f8'"), "{dict}");
    let mut x: Vec<f64> = body
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
        .collect();
    edit(&mut x);
    let body: Vec<u8> = x.iter().flat_map(|v| v.to_le_bytes()).collect();
    *npy = join(&dict, &body);
    e
}

fn with_i8(name: &str, edit: impl FnOnce(&mut Vec<i64>)) -> Entries {
    let mut e = entries();
    let npy = entry(&mut e, name);
    let (dict, body) = split(npy);
    assert!(dict.contains("'<i8'"), "{dict}");
    let mut x: Vec<i64> = body
        .chunks_exact(8)
        .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
        .collect();
    edit(&mut x);
    let body: Vec<u8> = x.iter().flat_map(|v| v.to_le_bytes()).collect();
    let dict = format!(
        "{{'descr': '<i8', 'fortran_order': False, 'shape': ({},), }}",
        x.len()
    );
    *npy = join(&dict, &body);
    e
}

/// Writes `entries` (stored) and returns the reader's error, checking that it names the
/// file, every string of `expect`, and does not only say "model".
fn load_error(dir: &Path, entries: &Entries, expect: &[&str]) -> String {
    let path = dir.join("edited.npz");
    write_npz(&path, entries, zip::CompressionMethod::Stored);
    let err = match file::load(&path) {
        Ok(_) => panic!("accepted a model file that should fail with {expect:?}"),
        Err(e) => e.to_string(),
    };
    assert!(err.starts_with(&format!("{}: ", path.display())), "{err}");
    for e in expect {
        assert!(err.contains(e), "expected {e:?} in: {err}");
    }
    err
}

/// Every array of two or more dimensions rewritten with `fortran_order: True` (the data
/// permuted so that the first index runs fastest, as `np.save` writes a transposed view)
/// loads to the same model as the C-order file.
#[test]
fn fortran_order_arrays_read_as_their_c_order_twins() {
    let dir = tempfile::tempdir().unwrap();
    let mut e = entries();
    let mut rewritten = Vec::new();
    for (name, npy) in &mut e {
        let dims = shape(npy);
        if dims.len() < 2 {
            continue;
        }
        let (dict, body) = split(npy);
        assert!(dict.contains("'fortran_order': False"), "{dict}");
        let n: usize = dims.iter().product();
        let item = body.len() / n;
        let mut out = vec![0u8; body.len()];
        for c in 0..n {
            // C flat index → multi-index → Fortran offset.
            let (mut rest, mut f, mut stride) = (c, 0, 1);
            let mut idx = vec![0; dims.len()];
            for k in (0..dims.len()).rev() {
                idx[k] = rest % dims[k];
                rest /= dims[k];
            }
            for k in 0..dims.len() {
                f += idx[k] * stride;
                stride *= dims[k];
            }
            out[f * item..(f + 1) * item].copy_from_slice(&body[c * item..(c + 1) * item]);
        }
        // The permutation moves data, so a reader that ignored the order would differ.
        assert!(
            out != body,
            "{name}: the Fortran layout equals the C layout"
        );
        let dict = dict.replace("'fortran_order': False", "'fortran_order': True");
        *npy = join(&dict, &out);
        rewritten.push(name.clone());
    }
    assert_eq!(
        rewritten,
        [
            "template",
            "identity_basis",
            "expression_basis",
            "joint_regressor",
            "joint_limits",
            "skin_weights",
            "uvs"
        ]
    );
    let path = dir.path().join("fortran.npz");
    write_npz(&path, &e, zip::CompressionMethod::Deflated);
    let back = file::load(&path).unwrap();
    assert!(back.template == lite().template, "template differs");
    assert!(
        back.identity_basis == lite().identity_basis,
        "identity differs"
    );
    assert!(back.skeleton == lite().skeleton, "skeleton differs");
    assert!(back.topology == lite().topology, "topology differs");
    assert!(&back == lite());
}

/// Four bytes of `template[0].x` overwritten inside a stored archive: the entry's CRC-32
/// no longer matches and the reader says so (the unedited stored archive loads).
#[test]
fn a_corrupt_entry_fails_its_checksum() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("stored.npz");
    let e = entries();
    write_npz(&path, &e, zip::CompressionMethod::Stored);
    assert!(&file::load(&path).unwrap() == lite());
    let mut bytes = std::fs::read(&path).unwrap();
    let npy = &e.iter().find(|e| e.0 == "template").unwrap().1;
    let data_start = npy.len() - split(npy).1.len();
    let at = bytes
        .windows(data_start + 16)
        .position(|w| w == &npy[..data_start + 16])
        .expect("the stored template entry is in the archive")
        + data_start;
    bytes[at..at + 4].copy_from_slice(&[0x00, 0x00, 0x40, 0x44]);
    std::fs::write(&path, &bytes).unwrap();
    let err = file::load(&path).unwrap_err().to_string();
    assert_eq!(
        err,
        format!(
            "{}: array template: the archive's checksum does not match (the file is corrupt)",
            path.display()
        )
    );
}

/// A header whose shape claims more data than the entry holds is refused before anything
/// is allocated for it; an array in a dtype the format does not allow is named with it.
#[test]
fn array_sizes_and_dtypes_are_checked() {
    let dir = tempfile::tempdir().unwrap();
    let mut e = entries();
    let npy = entry(&mut e, "template");
    let (dict, body) = split(npy);
    let dict = dict.replace("(26719, 3, )", "(1000000000000, 3, )");
    *npy = join(&dict, body);
    load_error(
        dir.path(),
        &e,
        &[
            "template: 320628 bytes of data, but shape [1000000000000, 3] of '<f4' needs \
             12000000000000",
        ],
    );
    let mut e = entries();
    let npy = entry(&mut e, "landmarks");
    let (dict, body) = split(npy);
    *npy = join(&dict.replace("'<i8'", "'<f8'"), body);
    load_error(
        dir.path(),
        &e,
        &["landmarks: dtype '<f8', expected i8 or i4"],
    );
}

/// `joint_limits[j, axis] = (lo, hi)` with lo > hi, or a NaN, is refused naming the joint
/// and the axis (`synth` and `train` clamp angles into these limits).
#[test]
fn joint_limits_must_be_finite_and_ordered() {
    let dir = tempfile::tempdir().unwrap();
    // Joint 1 (jaw), axis 0: lo = 0.6 > hi = 0.1.
    let e = with_f8("joint_limits", |x| {
        x[6] = 0.6;
        x[7] = 0.1;
    });
    load_error(
        dir.path(),
        &e,
        &[
            "joint_limits[1][0]",
            "joint jaw, axis 0 (angle a, about X)",
            "lo = 0.6, hi = 0.1",
        ],
    );
    // Joint 3 (eye_r), axis 2: hi is NaN.
    let e = with_f8("joint_limits", |x| x[3 * 6 + 2 * 2 + 1] = f64::NAN);
    load_error(
        dir.path(),
        &e,
        &["joint_limits[3][2]", "joint eye_r, axis 2", "hi = NaN"],
    );
    // Equal limits (a locked axis) are allowed.
    let e = with_f8("joint_limits", |x| x[7] = x[6]);
    let path = dir.path().join("locked.npz");
    write_npz(&path, &e, zip::CompressionMethod::Stored);
    let m = file::load(&path).unwrap();
    assert_eq!(m.skeleton.limits[1][0][0], m.skeleton.limits[1][0][1]);
}

/// Landmarks: exactly the 68 of the schema, each a vertex of the model.
#[test]
fn landmarks_are_68_vertices() {
    let dir = tempfile::tempdir().unwrap();
    let e = with_i8("landmarks", |x| {
        x.pop();
    });
    load_error(
        dir.path(),
        &e,
        &["landmarks: 67 landmarks, expected the 68 Multi-PIE landmarks"],
    );
    let e = with_i8("landmarks", |x| x[5] = 26719);
    load_error(dir.path(), &e, &["landmarks[5]: vertex 26719 ≥ V = 26719"]);
    let e = with_i8("landmarks", |x| x[5] = -1);
    load_error(dir.path(), &e, &["landmarks: index -1 out of range"]);
}

/// Each metadata field that the arrays or the code index, or that states a convention, is
/// checked, and the error names it under `metadata_json`.
#[test]
fn metadata_is_checked_against_the_arrays() {
    let dir = tempfile::tempdir().unwrap();
    type Edit = Box<dyn FnOnce(&mut Value)>;
    let cases: Vec<(Edit, &[&str])> = vec![
        (
            Box::new(|m| m["regions"][0]["last"] = json!(1_000_000_000)),
            &[
                "metadata_json.regions[0] (face): vertex range 0..=1000000000",
                "V = 26719",
            ],
        ),
        (
            Box::new(|m| m["regions"][2]["first"] = json!(11248)),
            &["metadata_json.regions[2] (head_and_neck): vertex range 11248..=11247"],
        ),
        (
            Box::new(|m| m["regions"][1]["name"] = json!("face")),
            &["metadata_json.regions[1] (face): a second region of this name"],
        ),
        (
            Box::new(|m| m["joint_parents"] = json!([null, 5, 0, 0])),
            &["metadata_json.joint_parents: [null, 5, 0, 0], expected [null, 0, 0, 0]"],
        ),
        (
            Box::new(|m| m["joint_names"] = json!(["neck", "eye_l", "jaw", "eye_r"])),
            &["metadata_json.joint_names", "expected [\"neck\", \"jaw\""],
        ),
        (
            Box::new(|m| m["skin_influences"][0] = json!("body")),
            &["metadata_json.skin_influences", "expected [\"base\""],
        ),
        (
            Box::new(|m| m["expression_names"][1] = m["expression_names"][0].clone()),
            &["metadata_json.expression_names: \"browDown_L\" appears twice"],
        ),
        (
            Box::new(|m| {
                m["expression_names"].as_array_mut().unwrap().pop();
            }),
            &["metadata_json.expression_names: 52 names for 53 expression columns"],
        ),
        (
            Box::new(|m| m["material_groups"][11][2] = json!(1081)),
            &[
                "metadata_json.material_groups[11] (M_EyeLashes)",
                "run past the 26384 faces",
            ],
        ),
        (
            Box::new(|m| m["material_groups"][11][1] = json!(25000)),
            &["metadata_json.material_groups[11] (M_EyeLashes)", "overlap"],
        ),
        (
            Box::new(|m| m["material_groups"][0][2] = json!(u64::MAX)),
            &["metadata_json.material_groups[0] (M_Face)"],
        ),
        (
            Box::new(|m| m["mtllib"] = json!("a.mtl\nusemtl x")),
            &["metadata_json.mtllib: a line break"],
        ),
        (
            Box::new(|m| m["units"] = json!("mm")),
            &["metadata_json.units: \"mm\", expected \"cm\""],
        ),
        (
            Box::new(|m| m["euler_convention"] = json!("R = Rz * Ry * Rx")),
            &["metadata_json.euler_convention: \"R = Rz * Ry * Rx\", expected"],
        ),
        (
            Box::new(|m| m["version"] = json!(2)),
            &["metadata_json: format facefit-model v2"],
        ),
    ];
    for (edit, expect) in cases {
        load_error(dir.path(), &with_metadata(edit), expect);
    }
    // The unedited metadata, re-encoded compactly, loads.
    let path = dir.path().join("same.npz");
    write_npz(
        &path,
        &with_metadata(|_| {}),
        zip::CompressionMethod::Stored,
    );
    assert!(&file::load(&path).unwrap() == lite());
}

#[test]
fn a_folder_is_said_to_be_one() {
    let dir = tempfile::tempdir().unwrap();
    let folder = dir.path().join("dir.npz");
    std::fs::create_dir(&folder).unwrap();
    let err = file::load(&folder).unwrap_err().to_string();
    assert_eq!(
        err,
        format!("{}: a directory, not a model file (.npz)", folder.display())
    );
}

/// An archive without `metadata_json` (another program's `numpy.savez`) is refused as no
/// facefit model, saying what it holds; before, it named only the missing array.
#[test]
fn another_archive_is_said_to_be_no_model_and_what_it_holds() {
    let dir = tempfile::tempdir().unwrap();
    let mut e = entries();
    e.retain(|(name, _)| name != "metadata_json");
    let path = dir.path().join("arrays.npz");
    write_npz(&path, &e[..2].to_vec(), zip::CompressionMethod::Stored);
    let err = file::load(&path).unwrap_err().to_string();
    let mut held: Vec<String> = e[..2].iter().map(|(n, _)| format!("{n}.npy")).collect();
    held.sort();
    assert_eq!(
        err,
        format!(
            "{}: metadata_json: array missing from the model file: an archive of {}, not a \
             facefit model (data_schema/model.md; `facefit import-ict` writes one)",
            path.display(),
            held.join(", ")
        )
    );
    write_npz(&path, &e, zip::CompressionMethod::Stored);
    let err = file::load(&path).unwrap_err().to_string();
    assert!(err.contains(&format!("… ({} entries)", e.len())), "{err}");
}

/// An entry holding more data than its header's shape accounts for is refused (the reader
/// reads no further than one byte past the shape's size), and a header whose size cannot
/// be counted in 64 bits is refused before any data is read.
#[test]
fn data_beyond_the_shape_and_uncountable_shapes_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let mut e = entries();
    let npy = entry(&mut e, "template");
    npy.extend_from_slice(&[0u8; 12]);
    load_error(
        dir.path(),
        &e,
        &["template: more than 320628 bytes of data, but shape [26719, 3] of '<f4' needs 320628"],
    );
    let mut e = entries();
    let npy = entry(&mut e, "template");
    let (dict, body) = split(npy);
    let dict = dict.replace("(26719, 3, )", "(18446744073709551615, 3, )");
    *npy = join(&dict, body);
    load_error(
        dir.path(),
        &e,
        &["template: shape [18446744073709551615, 3] holds more elements than 64 bits count"],
    );
    // Elements that 64 bits count, bytes that they do not.
    let mut e = entries();
    let npy = entry(&mut e, "template");
    let (dict, body) = split(npy);
    let dict = dict.replace("(26719, 3, )", "(4611686018427387904, 3, )");
    *npy = join(&dict, body);
    load_error(
        dir.path(),
        &e,
        &["template: shape [4611686018427387904, 3] of '<f4' needs more bytes than can be counted"],
    );
}
