//! The stencils against the oracle they follow: Blender 5.0.1's Subdivision Surface
//! modifier (OpenSubdiv; boundary_smooth='ALL', use_limit_surface=False, uv_smooth='NONE')
//! on the full ICT neutral at level 3, run through `scripts/blender_subdiv.py`.
//!
//! Blender numbers its refined vertices differently (coarse vertices, then per-edge runs,
//! then per-face grids), so the comparison is order-independent: each Blender vertex is
//! matched to the nearest unused facefit vertex through a hash grid, every match must lie
//! within 1e-4 cm, and the matched faces (and their corner UVs) must be the same set.
//!
//! Needs `.venv/bin/python` with bpy (run `scripts/setup-render.sh`) or `$FACEFIT_PYTHON`;
//! without it the test fails, unless `FACEFIT_SKIP_BLENDER=1`.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use facefit_mesh::{Subdivider, Topology};

const LEVELS: usize = 3;
const TOL_CM: f64 = 1e-4;
/// Blender stores UVs as float32 and ICT's u reaches 7 (UDIM tiles), where one float32 ulp
/// is 4.8e-7: allow a few ulps.
const TOL_UV: f64 = 4e-6;

fn python() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("FACEFIT_PYTHON") {
        return Some(PathBuf::from(p));
    }
    let p = facefit_testdata::workspace_root().join(".venv/bin/python");
    p.exists().then_some(p)
}

/// Minimal OBJ reader (v, vt and f lines) for the ICT template.
fn read_obj(path: &Path) -> (Vec<[f64; 3]>, Topology) {
    let text = std::fs::read_to_string(path).expect("read OBJ");
    let (mut positions, mut uvs) = (Vec::new(), Vec::new());
    let (mut polygons, mut face_uvs) = (Vec::<Vec<u32>>::new(), Vec::new());
    for line in text.lines() {
        let mut it = line.split_whitespace();
        match it.next() {
            Some("v") => {
                let p: Vec<f64> = it.take(3).map(|x| x.parse().expect("float")).collect();
                positions.push([p[0], p[1], p[2]]);
            }
            Some("vt") => {
                let p: Vec<f64> = it.take(2).map(|x| x.parse().expect("float")).collect();
                uvs.push([p[0], p[1]]);
            }
            Some("f") => {
                let mut face = Vec::new();
                for c in it {
                    let mut idx = c.split('/');
                    face.push(idx.next().unwrap().parse::<u32>().unwrap() - 1);
                    face_uvs.push(idx.next().unwrap().parse::<u32>().unwrap() - 1);
                }
                polygons.push(face);
            }
            _ => {}
        }
    }
    let mut t = Topology::from_polygons(&polygons);
    t.uvs = uvs;
    t.face_uvs = face_uvs;
    (positions, t)
}

fn read_npy<T: npyz::Deserialize>(path: &Path) -> Vec<T> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    npyz::NpyFile::new(&bytes[..]).unwrap().into_vec().unwrap()
}

type Cell = (i64, i64, i64);

fn cell(p: [f64; 3], h: f64) -> Cell {
    (
        (p[0] / h).floor() as i64,
        (p[1] / h).floor() as i64,
        (p[2] / h).floor() as i64,
    )
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// A face as a key independent of its starting corner (orientation kept).
fn face_key(f: &[u32]) -> Vec<u32> {
    let k = (0..f.len()).min_by_key(|&i| f[i]).unwrap();
    (0..f.len()).map(|i| f[(k + i) % f.len()]).collect()
}

#[test]
fn ict_level_3_matches_blender_subdivision_surface() {
    let Some(python) = python() else {
        if std::env::var_os("FACEFIT_SKIP_BLENDER").is_some_and(|v| v == "1") {
            return;
        }
        panic!(
            "Blender oracle missing: run scripts/setup-render.sh (creates .venv with bpy 5.0.1), \
             set FACEFIT_PYTHON, or set FACEFIT_SKIP_BLENDER=1 to skip"
        );
    };
    let obj = facefit_testdata::ict_dir().join("generic_neutral_mesh.obj");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("blender.npy");
    let run = Command::new(&python)
        .arg(facefit_testdata::workspace_root().join("scripts/blender_subdiv.py"))
        .args(["--", "--levels", &LEVELS.to_string()])
        .arg(&obj)
        .arg(&out)
        .output()
        .expect("run the Blender oracle");
    assert!(
        run.status.success(),
        "blender_subdiv.py failed: {}\n{}",
        String::from_utf8_lossy(&run.stdout),
        String::from_utf8_lossy(&run.stderr)
    );

    let blender: Vec<[f64; 3]> = read_npy::<f64>(&out)
        .chunks_exact(3)
        .map(|c| [c[0], c[1], c[2]])
        .collect();
    let sizes: Vec<i64> = read_npy(&dir.path().join("blender.face_sizes.npy"));
    let corners: Vec<i64> = read_npy(&dir.path().join("blender.corners.npy"));
    let b_uvs: Vec<f64> = read_npy(&dir.path().join("blender.uvs.npy"));

    let (control, topology) = read_obj(&obj);
    let s = Subdivider::new(&topology, LEVELS, control.len()).unwrap();
    let ours = s.apply(&control);
    let t = s.refined_topology();
    assert_eq!(blender.len(), ours.len(), "vertex count");
    assert_eq!(sizes.len(), t.n_faces(), "face count");
    assert!(sizes.iter().all(|&n| n == 4));

    // Match every Blender vertex to the nearest unused one of ours.
    let h = 1e-3;
    let mut grid: HashMap<Cell, Vec<u32>> = HashMap::with_capacity(ours.len());
    for (i, &p) in ours.iter().enumerate() {
        grid.entry(cell(p, h)).or_default().push(i as u32);
    }
    let mut used = vec![false; ours.len()];
    let mut to_ours = vec![0u32; blender.len()];
    let (mut max_dev, mut same_index) = (0.0f64, 0usize);
    for (b, &p) in blender.iter().enumerate() {
        let c = cell(p, h);
        let mut best: Option<(f64, u32)> = None;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    for &i in grid
                        .get(&(c.0 + dx, c.1 + dy, c.2 + dz))
                        .into_iter()
                        .flatten()
                    {
                        let d = dist(p, ours[i as usize]);
                        if !used[i as usize] && best.is_none_or(|(bd, _)| d < bd) {
                            best = Some((d, i));
                        }
                    }
                }
            }
        }
        let (d, i) = best.unwrap_or_else(|| panic!("Blender vertex {b} at {p:?} has no match"));
        assert!(d <= TOL_CM, "Blender vertex {b} is {d:e} cm from ours");
        used[i as usize] = true;
        to_ours[b] = i;
        max_dev = max_dev.max(d);
        same_index += usize::from(i as usize == b);
    }

    // Same faces (through the matching), and the same UV at each corner. The ICT mesh has
    // coincident vertices (468 control vertices in 123 groups, e.g. eyelashes), which the
    // position match cannot tell apart; for a face that does not map, accept a face of ours
    // with the same corner positions in the same cyclic order.
    let mut our_faces: HashMap<Vec<u32>, usize> = HashMap::with_capacity(t.n_faces());
    let mut centroids: HashMap<Cell, Vec<u32>> = HashMap::with_capacity(t.n_faces());
    let centroid = |f: &[[f64; 3]]| {
        let n = f.len() as f64;
        [0, 1, 2].map(|d| f.iter().map(|p| p[d]).sum::<f64>() / n)
    };
    for (f, face) in t.faces().enumerate() {
        our_faces.insert(face_key(face), f);
        let ps: Vec<[f64; 3]> = face.iter().map(|&v| ours[v as usize]).collect();
        centroids
            .entry(cell(centroid(&ps), h))
            .or_default()
            .push(f as u32);
    }
    let (mut max_uv, mut by_position) = (0.0f64, 0usize);
    for (f, quad) in corners.chunks_exact(4).enumerate() {
        let mapped: Vec<u32> = quad.iter().map(|&v| to_ours[v as usize]).collect();
        // (our face, rotation: Blender corner k is our corner (k + rot) % 4)
        let found = our_faces.get(&face_key(&mapped)).map(|&g| {
            let rot = t.face(g).iter().position(|&u| u == mapped[0]).unwrap();
            (g, rot)
        });
        let (g, rot) = found.unwrap_or_else(|| {
            by_position += 1;
            let bp: Vec<[f64; 3]> = quad.iter().map(|&v| blender[v as usize]).collect();
            let c = cell(centroid(&bp), h);
            let mut hit = None;
            for dx in -1..=1 {
                for dy in -1..=1 {
                    for dz in -1..=1 {
                        for &g in centroids
                            .get(&(c.0 + dx, c.1 + dy, c.2 + dz))
                            .into_iter()
                            .flatten()
                        {
                            let face = t.face(g as usize);
                            for rot in 0..4 {
                                if (0..4).all(|k| {
                                    dist(bp[k], ours[face[(k + rot) % 4] as usize]) <= TOL_CM
                                }) {
                                    hit = Some((g as usize, rot));
                                }
                            }
                        }
                    }
                }
            }
            hit.unwrap_or_else(|| panic!("Blender face {f} {mapped:?} is not one of ours"))
        });
        for k in 0..4 {
            let uv = t.uvs[t.face_uvs[t.face_offsets[g] + (k + rot) % 4] as usize];
            let c = 4 * f + k;
            max_uv = max_uv
                .max((uv[0] - b_uvs[2 * c]).abs())
                .max((uv[1] - b_uvs[2 * c + 1]).abs());
        }
    }
    assert!(max_uv <= TOL_UV, "UV deviation {max_uv:e}");
    #[allow(
        clippy::print_stderr,
        reason = "the measured deviation is the test's report"
    )]
    {
        eprintln!(
            "Blender level {LEVELS}: {} vertices, max deviation {max_dev:.3e} cm, max UV deviation \
             {max_uv:.3e}, {same_index} vertices at the same index, {by_position} faces matched \
             by position; {}",
            ours.len(),
            String::from_utf8_lossy(&run.stdout).trim()
        );
    }
}
