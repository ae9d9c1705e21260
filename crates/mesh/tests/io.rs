//! File-name dispatch, atomic writes and the topology / finiteness checks.

mod fixtures;

use std::io::Write;

use facefit_mesh::{
    MeshError, check_destination, check_mesh_destination, check_topology, read_mesh, read_obj,
    stage, write_atomic, write_mesh,
};
use fixtures::*;

#[test]
fn write_and_read_dispatch_on_the_extension() {
    let dir = tempfile::tempdir().unwrap();
    let mesh = textured_mesh();
    for name in ["a.obj", "b.OBJ", "c.ply", "d.Ply"] {
        let path = dir.path().join(name);
        write_mesh(&path, &mesh).unwrap();
        let back = read_mesh(&path).unwrap();
        assert_positions_bit_exact(&mesh, &back);
        assert_corner_uvs_bit_exact(&mesh, &back);
        assert_eq!(back.topology.groups, mesh.topology.groups);
    }
    // Binary PLY by default.
    let bytes = std::fs::read(dir.path().join("c.ply")).unwrap();
    assert!(bytes.starts_with(b"ply\nformat binary_little_endian 1.0\n"));
    // Nothing but the written files is left behind.
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 4);
}

#[test]
fn unknown_extension_is_named() {
    for name in ["mesh.stl", "mesh", "mesh.obj.bak"] {
        let err = read_mesh(name).unwrap_err();
        assert!(matches!(err, MeshError::UnknownFormat { .. }), "{err}");
        assert!(err.to_string().starts_with(name), "{err}");
        let err = write_mesh(name, &cube()).unwrap_err();
        assert!(matches!(err, MeshError::UnknownFormat { .. }), "{err}");
    }
}

#[test]
fn missing_file_is_an_io_error_naming_it() {
    let err = read_mesh("/nonexistent/dir/x.ply").unwrap_err();
    assert!(matches!(err, MeshError::Io { .. }));
    assert!(
        err.to_string().starts_with("/nonexistent/dir/x.ply: "),
        "{err}"
    );
}

#[test]
fn atomic_write_leaves_an_existing_file_untouched_when_the_closure_fails() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("out.obj");
    std::fs::write(&path, b"old content").unwrap();
    let err = write_atomic(&path, |w| {
        w.write_all(b"partial new content")?;
        Err(std::io::Error::other("simulated failure"))
    })
    .unwrap_err();
    assert!(err.to_string().contains("simulated failure"), "{err}");
    assert!(err.to_string().contains("out.obj"), "{err}");
    assert_eq!(std::fs::read(&path).unwrap(), b"old content");
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        1,
        "temp file removed"
    );

    // A panicking closure also leaves no temporary file.
    let result = std::panic::catch_unwind(|| {
        let _ = write_atomic(dir.path().join("out.obj"), |_| panic!("boom"));
    });
    assert!(result.is_err());
    assert_eq!(std::fs::read(&path).unwrap(), b"old content");
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);

    write_atomic(&path, |w| w.write_all(b"new")).unwrap();
    assert_eq!(std::fs::read(&path).unwrap(), b"new");
}

#[test]
fn non_finite_mesh_is_not_written() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.ply");
    let mut mesh = cube();
    mesh.positions[5][2] = f64::INFINITY;
    let err = mesh.check_finite().unwrap_err();
    assert!(
        matches!(err, MeshError::NonFinite { vertex_idx: 5, .. }),
        "{err}"
    );
    assert!(err.to_string().contains("vertex 5"), "{err}");
    assert!(write_mesh(&path, &mesh).is_err());
    assert!(!path.exists());
    assert!(cube().check_finite().is_ok());
}

#[test]
fn wrong_vertex_count_against_the_template_is_named() {
    let template = read_obj(ict_neutral_path()).unwrap();
    let mut mesh = template.clone();
    mesh.positions.pop();
    let path = std::path::Path::new("scan_007.obj");
    let err = check_topology(&mesh, &template.topology, path).unwrap_err();
    assert!(matches!(err, MeshError::Mismatch { .. }));
    assert_eq!(
        err.to_string(),
        "scan_007.obj: mesh has 26718 vertices, the template has 26719"
    );
}

#[test]
fn different_face_list_names_the_first_differing_face() {
    let template = read_obj(ict_neutral_path()).unwrap();
    let mut mesh = template.clone();
    let c = mesh.topology.face_offsets[1000];
    mesh.topology.face_vertices.swap(c, c + 1);
    let err = check_topology(&mesh, &template.topology, "scan.ply".as_ref()).unwrap_err();
    let shown = err.to_string();
    assert!(shown.starts_with("scan.ply: face 1000 is "), "{shown}");

    let mut fewer = template.clone();
    fewer.topology.face_offsets.pop();
    let n = *fewer.topology.face_offsets.last().unwrap();
    fewer.topology.face_vertices.truncate(n);
    let err = check_topology(&fewer, &template.topology, "scan.ply".as_ref()).unwrap_err();
    assert!(
        err.to_string()
            .contains("26383 faces, the template has 26384"),
        "{err}"
    );
}

#[test]
fn destinations_are_checked_before_any_work() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::create_dir(d.join("pic.png")).unwrap();
    std::fs::write(d.join("file"), b"x").unwrap();
    let refused = |path: std::path::PathBuf, needle: &str| {
        let err = check_destination(&path).unwrap_err();
        assert!(matches!(err, MeshError::Destination { .. }), "{err}");
        let shown = err.to_string();
        assert!(
            shown.starts_with(&format!("{}: ", path.display())) && shown.contains(needle),
            "'{needle}' not in: {shown}"
        );
    };
    refused(d.join("missing/out.png"), "does not exist");
    refused(d.join("file/out.png"), "is a file, not a folder");
    refused(d.join("pic.png"), "is a folder");
    refused(d.join(".."), "names no file");
    check_destination(d.join("new.png")).unwrap();
    check_destination("relative.png").unwrap();
    std::fs::write(d.join("old.obj"), b"keep").unwrap();
    check_destination(d.join("old.obj")).unwrap();
    // Mesh destinations: the format first, then the place.
    assert!(matches!(
        check_mesh_destination(d.join("x.stl")),
        Err(MeshError::UnknownFormat { .. })
    ));
    assert!(matches!(
        check_mesh_destination(d.join("missing/x.obj")),
        Err(MeshError::Destination { .. })
    ));
    assert_eq!(
        check_mesh_destination(d.join("x.PLY")).unwrap(),
        facefit_mesh::MeshFormat::Ply
    );
    // Nothing was created by the checks.
    assert_eq!(std::fs::read_dir(d).unwrap().count(), 3);
}

#[test]
fn a_staged_file_replaces_its_destination_only_when_committed() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("pic.png");
    std::fs::write(&path, b"old").unwrap();
    let staged = stage(&path, |w| w.write_all(b"new")).unwrap();
    assert_eq!(staged.path(), path);
    assert_eq!(std::fs::read(&path).unwrap(), b"old");
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 2);
    // Dropped: the temporary file goes, the old file stays.
    drop(staged);
    assert_eq!(std::fs::read(&path).unwrap(), b"old");
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    stage(&path, |w| w.write_all(b"new"))
        .unwrap()
        .commit()
        .unwrap();
    assert_eq!(std::fs::read(&path).unwrap(), b"new");
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    // A failing closure stages nothing.
    assert!(stage(&path, |_| Err(std::io::Error::other("no"))).is_err());
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
}
