//! `facefit info`: what a model file holds.

use anyhow::Result;
use facefit_model::skeleton::JOINT_NAMES;
use std::path::PathBuf;

/// Arguments of `facefit info`.
#[derive(clap::Args, Debug)]
#[command(after_help = "Example:\n  facefit info base.npz")]
pub struct Args {
    /// Model file (.npz).
    pub model: PathBuf,
}

/// Prints the summary.
pub fn run(args: Args) -> Result<()> {
    let m = facefit_model::file::load(&args.model)?;
    let t = &m.topology;
    let quads = t.faces().filter(|f| f.len() == 4).count();
    let tris = t.faces().filter(|f| f.len() == 3).count();
    let ev = facefit_model::Evaluator::<f64>::new(&m);
    let mut s = format!(
        "{}\n  vertices V = {}, faces {} ({} quads, {} triangles, {} other), {} UVs, {} material groups\n  identity components K = {}, expressions E = {}, landmarks {}, units cm\n  joints (Euler R = Rx(a)·Ry(b)·Rz(c), radians):\n",
        args.model.display(),
        m.n_vertices(),
        t.n_faces(),
        quads,
        tris,
        t.n_faces() - quads - tris,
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
