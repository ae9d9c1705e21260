//! `facefit info`: what a model file holds, or a mesh's counts and extent (so that a scan
//! can be checked against a model's vertex count and units before a fit).

use anyhow::Result;
use facefit_model::skeleton::JOINT_NAMES;
use std::path::PathBuf;

/// Arguments of `facefit info`.
#[derive(clap::Args, Debug)]
#[command(after_help = "Examples:\n  facefit info base.npz\n  facefit info scans/scan_0000.ply")]
pub struct Args {
    /// Model file (.npz), or a mesh (.obj, .ply) for its counts and extent.
    pub model: PathBuf,
}

/// Prints the summary.
pub fn run(args: Args) -> Result<()> {
    if facefit_mesh::MeshFormat::from_path(&args.model).is_ok() {
        return mesh_info(&args.model);
    }
    if args.model.is_dir() {
        anyhow::bail!(
            "{}: a directory, not a model file (.npz) or a mesh (.obj, .ply)",
            args.model.display()
        );
    }
    let m = facefit_model::file::load(&args.model)?;
    let t = &m.topology;
    let (quads, tris, other) = t.face_kinds();
    let ev = facefit_model::Evaluator::<f64>::new(&m);
    let mut s = format!(
        "{}\n  vertices V = {}, faces {} ({} quads, {} triangles, {} other), {} UVs, {} material groups\n  identity components K = {}, expressions E = {}, landmarks {}, units cm\n  joints (Euler R = Rx(a)·Ry(b)·Rz(c), radians):\n",
        args.model.display(),
        m.n_vertices(),
        t.n_faces(),
        quads,
        tris,
        other,
        t.uvs.len(),
        t.groups.len(),
        m.n_identity(),
        m.n_expressions(),
        m.landmarks.len()
    );
    for (j, name) in JOINT_NAMES.iter().enumerate() {
        let l = m.skeleton.limits[j].map(|a| a.map(f64::to_degrees));
        s += &format!(
            "    {:6} at {:7.3?} cm, regressor over {:4} vertices, limits (deg) x {:.0?} y {:.0?} z {:.0?}\n",
            name,
            ev.joint_template[j],
            m.skeleton.regressor[j].len(),
            l[0],
            l[1],
            l[2]
        );
    }
    s += &format!("  expressions: {}\n", m.expression_names.join(", "));
    s += &format!(
        "  regions: {}\n",
        m.regions
            .iter()
            .map(|r| r.name.as_str())
            .collect::<Vec<_>>()
            .join(", ")
    );
    for n in &m.notes {
        s += &format!("  note: {n}\n");
    }
    crate::say(s.trim_end());
    Ok(())
}

/// A mesh's vertex and face counts, UVs, material groups and extent (in its own units;
/// a scan for an ICT model is in centimetres).
fn mesh_info(path: &std::path::Path) -> Result<()> {
    let mesh = facefit_mesh::read_mesh(path)?;
    let t = &mesh.topology;
    let (quads, tris, other) = t.face_kinds();
    let (c, rms) = facefit_mesh::centroid_and_rms_radius(&mesh.positions);
    let (lo, hi) = facefit_mesh::bounding_box(mesh.positions.iter().copied());
    let mut s = format!(
        "{} (mesh)\n  vertices {}, faces {} ({} quads, {} triangles, {} other), {} UVs, {} material groups",
        path.display(),
        mesh.n_vertices(),
        t.n_faces(),
        quads,
        tris,
        other,
        t.uvs.len(),
        t.groups.len()
    );
    if mesh.n_vertices() > 0 {
        s += &format!(
            "\n  extent x [{:.3}, {:.3}] y [{:.3}, {:.3}] z [{:.3}, {:.3}], centroid {:.3?}, RMS \
             distance from it {rms:.3} (the file's units)",
            lo[0], hi[0], lo[1], hi[1], lo[2], hi[2], c
        );
    }
    crate::say(&s);
    Ok(())
}
