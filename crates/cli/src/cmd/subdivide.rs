//! `facefit subdivide`: Catmull-Clark refinement of a mesh (OpenSubdiv rules, smooth
//! boundaries, linear UVs: the surface Blender's Subdivision Surface modifier gives with
//! boundary smooth "All" and UV smooth "None").

use anyhow::{Context, Result};
use std::path::{Path, PathBuf};

/// Arguments of `facefit subdivide`.
#[derive(clap::Args, Debug)]
#[command(
    after_help = "Examples:\n  facefit subdivide --levels 3 posed.obj posed_smooth.ply\n  \
    facefit subdivide --levels 3 posed.obj --out posed_smooth.ply\n\n\
    Each level multiplies the vertex count by about 4 and needs about 1 KB of memory per\n\
    output vertex (the 26,719-vertex ICT mesh: level 3 1.7 M vertices, 1.4 GB, 4 s; level 4\n\
    6.7 M vertices, 5.9 GB, 11 s). Levels whose estimate exceeds the memory available are\n\
    refused before any work, with the estimate."
)]
pub struct Args {
    /// Number of subdivision levels (each multiplies the face count by about 4).
    #[arg(long, default_value_t = 1)]
    pub levels: usize,
    /// Input mesh (.obj or .ply): at least one face, each of distinct vertices.
    pub input: PathBuf,
    /// Output mesh (.obj or .ply), written atomically; not the input.
    #[arg(required_unless_present = "out", conflicts_with = "out")]
    pub output: Option<PathBuf>,
    /// The output mesh as the other commands name it: the same as OUTPUT.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

impl Args {
    /// The output path and how the user named it (for errors).
    fn output(&self) -> Result<(&Path, &'static str)> {
        match (&self.output, &self.out) {
            (Some(p), None) => Ok((p, "OUTPUT")),
            (None, Some(p)) => Ok((p, "--out")),
            // clap refuses both and neither; this keeps `run` total for callers that build
            // `Args` themselves.
            _ => anyhow::bail!("give the output mesh once: as OUTPUT or as --out"),
        }
    }
}

/// Peak memory per refined vertex, measured on the ICT mesh (with UVs) at levels 2 to 4:
/// 0.87, 0.81 and 0.88 KB.
const BYTES_PER_VERTEX: f64 = 1000.0;

/// More levels than this would not fit in memory for any mesh.
const MAX_LEVELS: usize = 12;

/// Used when the available memory is unknown (not Linux).
const DEFAULT_LIMIT_BYTES: f64 = 16e9;

/// Vertex and face counts after `levels` Catmull-Clark levels, from the counts of the
/// control mesh: a level turns V vertices, E edges, F faces and C corners into V + E + F
/// vertices, 2E + C edges, C quads and 4C corners. In f64, which holds any count exactly
/// far beyond what fits in memory.
fn refined_counts(mesh: &facefit_mesh::Mesh, levels: usize) -> (f64, f64) {
    let mut v = mesh.n_vertices() as f64;
    let mut e = facefit_mesh::Edges::new(&mesh.topology).edges.len() as f64;
    let mut f = mesh.topology.n_faces() as f64;
    let mut c = mesh.topology.n_corners() as f64;
    for _ in 0..levels {
        (v, e, f, c) = (v + e + f, 2.0 * e + c, c, 4.0 * c);
    }
    (v, f)
}

/// The memory available now (Linux `MemAvailable`), if known.
fn available_bytes() -> Option<f64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024.0)
}

/// Refines and writes the mesh.
pub fn run(args: Args) -> Result<()> {
    if args.levels > MAX_LEVELS {
        anyhow::bail!(
            "--levels {}: at most {MAX_LEVELS} (each level multiplies the vertex count by \
             about 4: {MAX_LEVELS} levels turn a single quad into 16.8 M vertices)",
            args.levels
        );
    }
    let (output, flag) = args.output()?;
    crate::check_mesh_output(output, flag)?;
    if crate::same_file(output, &args.input) {
        // The refined mesh would replace its control mesh, which cannot be recovered.
        anyhow::bail!(
            "{flag} {}: the same file as the input; expected a new path for the refined mesh \
             (writing it would replace the control mesh)",
            output.display()
        );
    }
    let mesh = facefit_mesh::read_mesh(&args.input)?;
    if mesh.topology.n_faces() == 0 {
        // Subdivision refines faces: vertices alone would be written back unchanged.
        anyhow::bail!(
            "{}: {} vertices and no faces; subdivision refines faces, expected a mesh with \
             at least one ('f' lines in OBJ, a 'face' element in PLY)",
            args.input.display(),
            mesh.n_vertices()
        );
    }
    if let Some((f, v)) = mesh.topology.repeated_corner() {
        // Refused by `Subdivider::new` too; here with the file and lines counted from 1.
        let corners: Vec<String> = mesh
            .topology
            .face(f)
            .iter()
            .map(|&c| (u64::from(c) + 1).to_string())
            .collect();
        anyhow::bail!(
            "{}: face {} of {} (counting from 1) has vertex {} at more than one corner \
             (its vertices, counting from 1: {}); expected distinct vertices, as a polygon \
             has (a triangle written as a quad, 'f 1 2 3 3', is 'f 1 2 3')",
            args.input.display(),
            f + 1,
            mesh.topology.n_faces(),
            u64::from(v) + 1,
            corners.join(" ")
        );
    }
    let (limit, limit_says) = match available_bytes() {
        Some(b) => (b, "available"),
        None => (DEFAULT_LIMIT_BYTES, "allowed"),
    };
    let (n_vertices, _) = refined_counts(&mesh, args.levels);
    let needed = n_vertices * BYTES_PER_VERTEX;
    if needed > limit {
        let fits = (0..args.levels)
            .rev()
            .find(|&l| refined_counts(&mesh, l).0 * BYTES_PER_VERTEX <= limit)
            .unwrap_or(0);
        anyhow::bail!(
            "--levels {}: {} has {} vertices, which {} level(s) turn into about {} vertices, \
             needing about {} of memory, more than the {} {limit_says}; at most \
             --levels {fits} fits",
            args.levels,
            args.input.display(),
            mesh.n_vertices(),
            args.levels,
            count(n_vertices),
            gigabytes(needed),
            gigabytes(limit),
        );
    }
    let t0 = std::time::Instant::now();
    let out = facefit_mesh::subdivide(&mesh, args.levels)
        .with_context(|| format!("subdividing {}", args.input.display()))?;
    facefit_mesh::write_mesh(output, &out)?;
    crate::say(&format!(
        "{} → {}: {} → {} vertices, {} → {} faces, {} level(s) in {:.2} s",
        args.input.display(),
        output.display(),
        mesh.n_vertices(),
        out.n_vertices(),
        mesh.topology.n_faces(),
        out.topology.n_faces(),
        args.levels,
        t0.elapsed().as_secs_f64()
    ));
    Ok(())
}

/// `27.0 M`, `106.1 k`, `950`.
fn count(n: f64) -> String {
    if n >= 1e9 {
        format!("{:.1} G", n / 1e9)
    } else if n >= 1e6 {
        format!("{:.1} M", n / 1e6)
    } else if n >= 1e3 {
        format!("{:.1} k", n / 1e3)
    } else {
        format!("{n}")
    }
}

/// `24.2 GB`, `1.5e3 GB` beyond a thousand.
fn gigabytes(bytes: f64) -> String {
    let gb = bytes / 1e9;
    if gb < 1000.0 {
        format!("{gb:.1} GB")
    } else {
        format!("{gb:.1e} GB")
    }
}

#[cfg(test)]
mod tests {
    use super::refined_counts;

    #[test]
    fn refined_counts_match_the_subdivided_mesh() {
        // Two quads and a triangle sharing edges, with a boundary.
        let topology = facefit_mesh::Topology::from_polygons(&[
            vec![0u32, 1, 4, 3],
            vec![1, 2, 5, 4],
            vec![3, 4, 6],
        ]);
        let mesh = facefit_mesh::Mesh {
            positions: (0..7)
                .map(|i| [f64::from(i), 0.5 * f64::from(i % 3), 0.0])
                .collect(),
            topology,
        };
        for levels in 0..4 {
            let out = facefit_mesh::subdivide(&mesh, levels).unwrap();
            assert_eq!(
                refined_counts(&mesh, levels),
                (out.n_vertices() as f64, out.topology.n_faces() as f64),
                "level {levels}"
            );
        }
    }
}
