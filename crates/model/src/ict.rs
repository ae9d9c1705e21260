//! Import of the original ICT-FaceKit `FaceXModel/` folder (MIT licence, USC ICT) as a
//! [`FaceModel`], with a rig derived from the data (ICT ships none).
//!
//! Template = `generic_neutral_mesh.obj`; identity basis = `identityNNN.obj − neutral`
//! (ICT's own PCA modes, scale built in: coefficients ~ N(0, 1)); expression basis = the 53
//! shapes listed under `expressions` in `vertex_indices.json`, minus the neutral. The four
//! extra expression files (`cheekRaiser_L/R`, `PupilDilate_L/R`) are not in that list and
//! are left out, so that the expression set is ICT's documented (ARKit) one. Of
//! `vertex_indices.json`'s other lists only `idx_to_landmark_verts` (the 68 landmarks) is
//! read; the fitting, rigid and Laplacian vertex lists serve ICT's own landmark fitter and
//! the model does not carry them.
//!
//! The rig, derived as follows (figures are returned in [`RigReport`]):
//! * **Eyes**: each eye joint sits at the least-squares sphere centre of that eyeball's
//!   sclera vertices; the eyeball (sclera + iris) is skinned to it with weight 1.
//! * **Jaw**: a rigid motion is fitted (Kabsch) to the lower teeth's `jawOpen`
//!   displacement; its rotation axis and the axis point on the mid-sagittal plane give the
//!   hinge. Each vertex's jaw weight is the least-squares scale of the fitted rotation's
//!   displacement that best explains its `jawOpen` displacement, clamped to [0, 1], then
//!   smoothed over the mesh; this is how much a vertex follows the jaw.
//! * **Neck**: a pivot on the mid-sagittal plane at 45% of the way from the bottom of the
//!   neck to the eye centres (about the top of the cervical spine), at the depth of the
//!   skin ring around it; neck weight 1 above the pivot, falling smoothly (smoothstep) to 0
//!   one centimetre above the bottom of the neck, the rest bound to the static base.
//! * **Regressor**: each joint is the minimum-norm affine combination of nearby vertices
//!   (eyeball sclera; teeth and skin near the hinge; the skin ring at the neck pivot) that
//!   reproduces it exactly on the template.

use crate::rig::{self, Hinge, Sphere};
use crate::skeleton::{EYE_L, EYE_R, JAW, N_INFLUENCES, NECK, Skeleton};
use crate::{FaceModel, ModelError, Region};
use facefit_mesh::{Mesh, MeshError, read_mesh};
use faer::Mat;
use rayon::prelude::*;
use std::path::Path;

/// Number of identity modes ICT-FaceKit ships (`identity000.obj` to `identity099.obj`).
pub const IDENTITY_MODES: usize = 100;

/// ICT vertex regions (inclusive ranges, from the ICT-FaceKit README).
pub const REGIONS: &[(&str, u32, u32)] = &[
    ("face", 0, 9408),
    ("narrow_face", 0, 6705),
    ("head_and_neck", 9409, 11247),
    ("mouth_socket", 11248, 13293),
    ("eye_socket_l", 13294, 13677),
    ("eye_socket_r", 13678, 14061),
    ("gums_and_tongue", 14062, 17038),
    ("teeth", 17039, 21450),
    ("eyeball_l", 21451, 23020),
    ("eyeball_r", 23021, 24590),
    ("sclera_l", 21451, 22220),
    ("iris_l", 22221, 23020),
    ("sclera_r", 23021, 23790),
    ("iris_r", 23791, 24590),
    ("lacrimal_fluid_l", 24591, 24794),
    ("lacrimal_fluid_r", 24795, 24998),
    ("eye_blend_l", 24999, 25022),
    ("eye_blend_r", 25023, 25046),
    ("eye_occlusion_l", 25047, 25198),
    ("eye_occlusion_r", 25199, 25350),
    ("eyelashes_l", 25351, 26034),
    ("eyelashes_r", 26035, 26718),
];

/// The derived rig's figures, for the import report.
#[derive(Clone, Debug, serde::Serialize)]
pub struct RigReport {
    /// Sphere fits of the left and right sclera.
    pub eye_spheres: [SphereReport; 2],
    /// The jaw hinge fitted to `jawOpen`.
    pub jaw_axis: [f64; 3],
    /// `jawOpen`'s jaw angle (degrees) about `jaw_axis`.
    pub jaw_angle_deg: f64,
    /// Jaw pivot (cm).
    pub jaw_pivot: [f64; 3],
    /// `jawOpen` as Euler angles of the jaw joint (radians).
    pub jaw_open_euler: [f64; 3],
    /// RMS residual of the rigid fit on the lower teeth (mm).
    pub lower_teeth_rigid_rms_mm: f64,
    /// Number of vertices `jawOpen` moves by more than 0.5 mm (the "lower face" measured).
    pub jaw_measured_vertices: usize,
    /// RMS error (mm) over those vertices of reproducing `jawOpen` by the jaw rotation and
    /// the derived weights.
    pub jaw_rms_mm: f64,
    /// RMS of `jawOpen`'s own displacement over the same vertices (mm), for scale.
    pub jaw_displacement_rms_mm: f64,
    /// The same error per region: `(region, vertices, rms error mm, displacement rms mm)`.
    /// Rigid parts (teeth, gums) follow the jaw to a fraction of a millimetre; the lips and
    /// cheeks deform in ways one rotation cannot give (the error there is the displacement
    /// component perpendicular to the rotation's, which no skin weight can remove).
    pub jaw_by_region: Vec<(String, usize, f64, f64)>,
    /// Neck pivot (cm).
    pub neck_pivot: [f64; 3],
}

/// A sphere fit, as reported.
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct SphereReport {
    /// Centre (cm).
    pub centre: [f64; 3],
    /// Radius (cm).
    pub radius: f64,
    /// RMS residual (mm).
    pub rms_residual_mm: f64,
}

impl From<Sphere> for SphereReport {
    fn from(s: Sphere) -> Self {
        SphereReport {
            centre: s.centre,
            radius: s.radius,
            rms_residual_mm: 10.0 * s.rms_residual,
        }
    }
}

#[derive(serde::Deserialize)]
struct VertexIndices {
    expressions: Vec<String>,
    idx_to_landmark_verts: Vec<u32>,
}

fn region(name: &str) -> std::ops::RangeInclusive<usize> {
    let r = REGIONS.iter().find(|r| r.0 == name).expect("known region");
    r.1 as usize..=r.2 as usize
}

/// Imports the ICT `FaceXModel/` folder, keeping the first `n_identity` identity modes.
///
/// Every input is checked before the model is built: the folder, `vertex_indices.json`
/// (expression names that are file names in the folder, landmarks that are vertices of the
/// neutral), every OBJ (present; the neutral's vertex count and face list; coordinates
/// within [`MAX_COORDINATE`] cm) and `jawOpen` (a rigid rotation of the lower teeth).
/// Errors name the file and, where it applies, the line, field or vertex.
pub fn import(dir: &Path, n_identity: usize) -> Result<(FaceModel, RigReport), ModelError> {
    let expected =
        "expected ICT-FaceKit's FaceXModel folder (vertex_indices.json and the OBJ files)";
    if !dir.is_dir() {
        let (kind, what) = if dir.exists() {
            (std::io::ErrorKind::NotADirectory, "not a folder")
        } else {
            (std::io::ErrorKind::NotFound, "no such folder")
        };
        return Err(ModelError::io(
            dir,
            std::io::Error::new(kind, format!("{what}; {expected}")),
        ));
    }
    if n_identity > IDENTITY_MODES {
        return Err(ModelError::invalid(
            dir,
            "identity_components",
            format!("{n_identity} requested, ICT has {IDENTITY_MODES} identity modes"),
        ));
    }
    let json_path = dir.join("vertex_indices.json");
    let text = std::fs::read_to_string(&json_path).map_err(|e| {
        let error = match e.kind() {
            std::io::ErrorKind::NotFound => {
                std::io::Error::new(e.kind(), format!("no such file; {expected}"))
            }
            _ => e,
        };
        ModelError::io(&json_path, error)
    })?;
    let idx: VertexIndices =
        crate::json_from_str(&text).map_err(|e| ModelError::json(&json_path, e))?;
    for (i, n) in idx.expressions.iter().enumerate() {
        if n.is_empty() || n == "." || n == ".." || n.contains(['/', '\\']) {
            return Err(ModelError::invalid(
                &json_path,
                format!("expressions[{i}]"),
                format!(
                    "{n:?} is not a file name; expected a shape name such as \"jawOpen\" \
                     (file jawOpen.obj in the folder)"
                ),
            ));
        }
    }
    let jaw_col = idx
        .expressions
        .iter()
        .position(|n| n == "jawOpen")
        .ok_or_else(|| {
            ModelError::invalid(
                &json_path,
                "expressions",
                "no jawOpen, which the jaw rig is fitted to",
            )
        })?;
    let neutral_path = dir.join("generic_neutral_mesh.obj");
    if !neutral_path.is_file() {
        let what = if neutral_path.exists() {
            "not a file"
        } else {
            "no such file"
        };
        return Err(ModelError::io(
            &neutral_path,
            std::io::Error::new(
                std::io::ErrorKind::NotFound,
                format!("{what}; the neutral mesh is the model's template and topology"),
            ),
        ));
    }
    let neutral = read_mesh(&neutral_path)?;
    check_extent(&neutral, &neutral_path)?;
    let v = neutral.n_vertices();
    let needed = REGIONS.iter().map(|r| r.2 as usize + 1).max().unwrap_or(0);
    if v < needed {
        return Err(ModelError::invalid(
            &neutral_path,
            "vertices",
            format!("{v} vertices, ICT's regions need at least {needed}"),
        ));
    }
    // Every shape is compared with the neutral's faces, so those must cover its vertices
    // (a file cut short in its face list would otherwise fail on the first shape instead).
    let referenced = neutral.topology.n_referenced_vertices();
    if referenced != v {
        let found = match referenced {
            0 => "no faces".to_string(),
            r => format!(
                "{} faces over vertices 0 to {} only",
                neutral.topology.n_faces(),
                r - 1
            ),
        };
        return Err(ModelError::invalid(
            &neutral_path,
            "faces",
            format!("{found} of {v}; expected faces over every vertex (is the file cut short?)"),
        ));
    }
    if let Some(&bad) = idx.idx_to_landmark_verts.iter().find(|&&i| i as usize >= v) {
        return Err(ModelError::invalid(
            &json_path,
            "idx_to_landmark_verts",
            format!("vertex {bad} ≥ {v}"),
        ));
    }
    let read_delta = |path: std::path::PathBuf| -> Result<Vec<f64>, ModelError> {
        let m: Mesh = read_mesh(&path)?;
        facefit_mesh::check_topology(&m, &neutral.topology, &path).map_err(|e| match e {
            MeshError::Mismatch { path, message } => MeshError::Mismatch {
                path,
                message: format!("{message} (the template is generic_neutral_mesh.obj)"),
            },
            e => e,
        })?;
        check_extent(&m, &path)?;
        if m.n_vertices() != v {
            return Err(ModelError::invalid(
                &path,
                "vertices",
                format!("{} vertices, expected {v}", m.n_vertices()),
            ));
        }
        Ok(m.positions
            .iter()
            .zip(&neutral.positions)
            .flat_map(|(a, b)| [a[0] - b[0], a[1] - b[1], a[2] - b[2]])
            .collect())
    };
    let id_paths: Vec<_> = (0..n_identity)
        .map(|i| dir.join(format!("identity{i:03}.obj")))
        .collect();
    let ex_paths: Vec<_> = idx
        .expressions
        .iter()
        .map(|n| dir.join(format!("{n}.obj")))
        .collect();
    // Missing files are named with the reason they are needed, before any is parsed.
    let needed_by = |i: usize| {
        if i < id_paths.len() {
            format!(
                "{n_identity} identity modes requested, which need identity000.obj to \
                 identity{:03}.obj",
                n_identity - 1
            )
        } else {
            "listed under expressions in vertex_indices.json".to_string()
        }
    };
    if let Some((i, p)) = id_paths
        .iter()
        .chain(&ex_paths)
        .enumerate()
        .find(|(_, p)| !p.is_file())
    {
        let what = if p.exists() {
            "not a file"
        } else {
            "no such file"
        };
        return Err(ModelError::io(
            p,
            std::io::Error::new(
                std::io::ErrorKind::NotFound,
                format!("{what}; {}", needed_by(i)),
            ),
        ));
    }
    let load_basis = |paths: &[std::path::PathBuf]| -> Result<Mat<f64>, ModelError> {
        let cols: Vec<Vec<f64>> = paths
            .par_iter()
            .map(|p| read_delta(p.clone()))
            .collect::<Result<_, _>>()?;
        Ok(Mat::from_fn(3 * v, cols.len(), |r, c| cols[c][r]))
    };
    let identity_basis = load_basis(&id_paths)?;
    let expression_basis = load_basis(&ex_paths)?;
    let jaw_open: Vec<[f64; 3]> = (0..v)
        .map(|i| std::array::from_fn(|c| expression_basis[(3 * i + c, jaw_col)]))
        .collect();
    let (skeleton, skin_weights, report) =
        derive_rig(&neutral, &jaw_open).map_err(|e| match e {
            RigFailure::Neutral(m) => ModelError::invalid(&neutral_path, "rig", m),
            RigFailure::JawOpen(m) => ModelError::invalid(&ex_paths[jaw_col], "rig", m),
        })?;
    let regions = REGIONS
        .iter()
        .map(|&(n, a, b)| Region {
            name: n.into(),
            first: a,
            last: b,
        })
        .collect();
    let model = FaceModel {
        topology: neutral.topology.clone(),
        template: neutral.positions.clone(),
        identity_basis,
        expression_basis,
        expression_names: idx.expressions.clone(),
        skeleton,
        skin_weights,
        landmarks: idx.idx_to_landmark_verts.clone(),
        regions,
        notes: vec![
            "Derived from ICT-FaceKit (USC Institute for Creative Technologies), MIT licence; the licence travels with this file's source data.".into(),
            format!("Identity basis: ICT's first {n_identity} PCA modes. Expressions: the 53 listed in vertex_indices.json (cheekRaiser_L/R and PupilDilate_L/R left out)."),
            "Rig derived by facefit import-ict: eye joints at sclera sphere centres; jaw hinge fitted to jawOpen; neck pivot with smoothstep falloff down the neck.".into(),
        ],
    };
    model.validate().map_err(|e| match e.field.as_str() {
        // These two come from vertex_indices.json as they are.
        "landmarks" => ModelError::invalid(&json_path, "idx_to_landmark_verts", e.message),
        "expression_names" => ModelError::invalid(&json_path, "expressions", e.message),
        _ => ModelError::invalid(dir, format!("derived model: {}", e.field), e.message),
    })?;
    Ok((model, report))
}

/// Coordinates beyond this (cm, ten metres) are no head in centimetres: refused on import.
pub const MAX_COORDINATE: f64 = 1000.0;

/// Refuses a mesh with a coordinate beyond [`MAX_COORDINATE`] (naming the 0-based vertex,
/// as the OBJ reader does).
fn check_extent(m: &Mesh, path: &Path) -> Result<(), ModelError> {
    match m
        .positions
        .iter()
        .position(|p| p.iter().any(|x| x.abs() > MAX_COORDINATE))
    {
        Some(i) => Err(ModelError::invalid(
            path,
            format!("vertex {i}"),
            format!(
                "{:?} lies beyond ±{MAX_COORDINATE} cm; expected a head in centimetres",
                m.positions[i]
            ),
        )),
        None => Ok(()),
    }
}

type Rig = (Skeleton, Vec<[f64; N_INFLUENCES]>, RigReport);

/// Why no rig could be derived, by the input at fault.
enum RigFailure {
    /// The neutral mesh's shape (eyes, neck).
    Neutral(String),
    /// The `jawOpen` shape.
    JawOpen(String),
}

fn derive_rig(neutral: &Mesh, jaw_open: &[[f64; 3]]) -> Result<Rig, RigFailure> {
    let on_neutral = |m: &str| RigFailure::Neutral(m.into());
    let x = &neutral.positions;
    let v = x.len();
    let pts = |r: std::ops::RangeInclusive<usize>| x[r].to_vec();
    let mut regressor: [Vec<(u32, f64)>; 4] = Default::default();
    let mut weights = vec![[1.0, 0.0, 0.0, 0.0, 0.0]; v];

    // Eyes.
    let mut spheres = Vec::new();
    for (joint, sclera, eyeball) in [
        (EYE_L, "sclera_l", "eyeball_l"),
        (EYE_R, "sclera_r", "eyeball_r"),
    ] {
        let s = rig::fit_sphere(&pts(region(sclera))).ok_or_else(|| {
            let r = region(sclera);
            RigFailure::Neutral(format!(
                "eye sphere fit is degenerate: {sclera} (vertices {} to {}) is no sphere; \
                 expected ICT's eyeball there",
                r.start(),
                r.end()
            ))
        })?;
        let range = region(sclera);
        let w = rig::regressor_weights(&pts(range.clone()), s.centre)
            .ok_or_else(|| on_neutral("eye regressor is degenerate"))?;
        regressor[joint] = range.zip(w).map(|(i, w)| (i as u32, w)).collect();
        for i in region(eyeball) {
            weights[i] = [0.0; N_INFLUENCES];
            weights[i][joint + 1] = 1.0;
        }
        spheres.push(s);
    }

    // Jaw: rigid fit on the lower teeth (the teeth that jawOpen moves).
    let moved = |i: usize, tol: f64| jaw_open[i].iter().map(|d| d * d).sum::<f64>() > tol * tol;
    let lower_teeth: Vec<usize> = region("teeth").filter(|&i| moved(i, 0.1)).collect();
    if lower_teeth.len() < 10 {
        return Err(RigFailure::JawOpen(format!(
            "jawOpen moves only {} teeth vertices by more than 1 mm: cannot fit the jaw \
             (expected the lower teeth to open with the jaw)",
            lower_teeth.len()
        )));
    }
    let p: Vec<[f64; 3]> = lower_teeth.iter().map(|&i| x[i]).collect();
    let q: Vec<[f64; 3]> = lower_teeth
        .iter()
        .map(|&i| add(x[i], jaw_open[i]))
        .collect();
    let fit = rig::fit_rigid(&p, &q);
    let hinge: Hinge = rig::hinge_of(&fit);
    // A hinge needs a rotation, and the lower teeth must move rigidly for one to explain
    // them (ICT's jawOpen: 25° with 0.1 mm residual over a 31 mm displacement).
    let disp_rms = (lower_teeth
        .iter()
        .map(|&i| dot(jaw_open[i], jaw_open[i]))
        .sum::<f64>()
        / lower_teeth.len() as f64)
        .sqrt();
    if fit.rms_residual > 0.1 * disp_rms {
        return Err(RigFailure::JawOpen(format!(
            "the lower teeth do not move rigidly: a rigid motion leaves {:.2} mm rms of their \
             {:.2} mm rms displacement (expected under 10%)",
            10.0 * fit.rms_residual,
            10.0 * disp_rms
        )));
    }
    if hinge.angle.to_degrees() < 1.0 {
        return Err(RigFailure::JawOpen(format!(
            "the lower teeth turn by {:.2}° only: cannot fit the jaw hinge (expected an \
             opening rotation of at least 1°)",
            hinge.angle.to_degrees()
        )));
    }
    let r_open = rig::axis_angle(hinge.axis, hinge.angle);
    let rotate = |pnt: [f64; 3]| -> [f64; 3] {
        let d = sub(pnt, hinge.pivot);
        add(
            hinge.pivot,
            std::array::from_fn(|i| (0..3).map(|j| r_open[i][j] * d[j]).sum()),
        )
    };
    // Per-vertex jaw weight: least-squares scale of the rotation's displacement r_v that best
    // explains d_v, for vertices of the skin, mouth, gums, tongue and teeth.
    let jaw_regions = [
        "face",
        "head_and_neck",
        "mouth_socket",
        "gums_and_tongue",
        "teeth",
    ];
    let mut w_jaw = vec![0.0; v];
    let in_jaw_region: Vec<bool> = (0..v)
        .map(|i| jaw_regions.iter().any(|r| region(r).contains(&i)))
        .collect();
    for i in 0..v {
        if in_jaw_region[i] && moved(i, 0.005) {
            let r = sub(rotate(x[i]), x[i]);
            let rr = dot(r, r);
            w_jaw[i] = if rr > 1e-12 {
                (dot(jaw_open[i], r) / rr).clamp(0.0, 1.0)
            } else {
                0.0
            };
        }
    }
    for &i in &lower_teeth {
        w_jaw[i] = 1.0;
    }
    let w_jaw = smooth(&neutral.topology, &w_jaw, &in_jaw_region, 2);

    // Jaw regressor: teeth and skin near the hinge.
    let near_hinge = nearest(x, hinge.pivot, 400, |i| in_jaw_region[i]);
    let w = rig::regressor_weights(
        &near_hinge.iter().map(|&i| x[i]).collect::<Vec<_>>(),
        hinge.pivot,
    )
    .ok_or_else(|| on_neutral("jaw regressor is degenerate"))?;
    regressor[JAW] = near_hinge
        .iter()
        .zip(w)
        .map(|(&i, w)| (i as u32, w))
        .collect();

    // Neck.
    let skin: Vec<usize> = region("face").chain(region("head_and_neck")).collect();
    let y_min = skin.iter().map(|&i| x[i][1]).fold(f64::INFINITY, f64::min);
    let y_eye = 0.5 * (spheres[0].centre[1] + spheres[1].centre[1]);
    let y_pivot = y_min + 0.45 * (y_eye - y_min);
    let ring: Vec<usize> = skin
        .iter()
        .copied()
        .filter(|&i| (x[i][1] - y_pivot).abs() < 0.5)
        .collect();
    if ring.len() < 10 {
        return Err(on_neutral("no skin ring at the neck pivot"));
    }
    let z_mid = ring.iter().map(|&i| x[i][2]).sum::<f64>() / ring.len() as f64;
    let neck_pivot = [0.0, y_pivot, z_mid];
    let w = rig::regressor_weights(&ring.iter().map(|&i| x[i]).collect::<Vec<_>>(), neck_pivot)
        .ok_or_else(|| on_neutral("neck regressor is degenerate"))?;
    regressor[NECK] = ring.iter().zip(w).map(|(&i, w)| (i as u32, w)).collect();
    let y_lo = y_min + 1.0;
    for i in 0..v {
        if weights[i][EYE_L + 1] == 1.0 || weights[i][EYE_R + 1] == 1.0 {
            continue;
        }
        let s = ((x[i][1] - y_lo) / (y_pivot - y_lo)).clamp(0.0, 1.0);
        let w_neck = s * s * (3.0 - 2.0 * s);
        weights[i] = [
            1.0 - w_neck,
            w_neck * (1.0 - w_jaw[i]),
            w_neck * w_jaw[i],
            0.0,
            0.0,
        ];
    }

    // Measure: jawOpen reproduced by the jaw rotation with these weights.
    let measured: Vec<usize> = (0..v).filter(|&i| moved(i, 0.05)).collect();
    let err = |i: usize| {
        let pred = sub(rotate(x[i]), x[i]).map(|c| c * weights[i][JAW + 1]);
        (
            dot(sub(pred, jaw_open[i]), sub(pred, jaw_open[i])),
            dot(jaw_open[i], jaw_open[i]),
        )
    };
    let rms = |idx: &[usize]| {
        let (se, sd) = idx
            .iter()
            .map(|&i| err(i))
            .fold((0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1));
        let n = idx.len().max(1) as f64;
        (10.0 * (se / n).sqrt(), 10.0 * (sd / n).sqrt())
    };
    let jaw_by_region = [
        "face",
        "head_and_neck",
        "mouth_socket",
        "gums_and_tongue",
        "teeth",
    ]
    .iter()
    .map(|name| {
        let idx: Vec<usize> = measured
            .iter()
            .copied()
            .filter(|i| region(name).contains(i))
            .collect();
        let (e, d) = rms(&idx);
        (name.to_string(), idx.len(), e, d)
    })
    .collect();
    let (jaw_rms_mm, jaw_displacement_rms_mm) = rms(&measured);
    let report = RigReport {
        eye_spheres: [spheres[0].into(), spheres[1].into()],
        jaw_axis: hinge.axis,
        jaw_angle_deg: hinge.angle.to_degrees(),
        jaw_pivot: hinge.pivot,
        jaw_open_euler: rig::matrix_to_euler(&r_open),
        lower_teeth_rigid_rms_mm: 10.0 * fit.rms_residual,
        jaw_measured_vertices: measured.len(),
        jaw_rms_mm,
        jaw_displacement_rms_mm,
        jaw_by_region,
        neck_pivot,
    };
    for row in &mut regressor {
        row.sort_by_key(|p| p.0);
    }
    let skeleton = Skeleton {
        limits: Skeleton::default_limits(),
        regressor,
    };
    Ok((skeleton, weights, report))
}

/// `iterations` of neighbour averaging of `w` over mesh edges, only at `mask` vertices,
/// keeping exact 0 (unaffected) and 1 (rigid) values where all neighbours agree.
fn smooth(t: &facefit_mesh::Topology, w: &[f64], mask: &[bool], iterations: usize) -> Vec<f64> {
    let v = w.len();
    let mut nbrs: Vec<Vec<u32>> = vec![Vec::new(); v];
    for f in t.faces() {
        for k in 0..f.len() {
            let (a, b) = (f[k], f[(k + 1) % f.len()]);
            nbrs[a as usize].push(b);
            nbrs[b as usize].push(a);
        }
    }
    let mut cur = w.to_vec();
    for _ in 0..iterations {
        cur = (0..v)
            .map(|i| {
                if !mask[i] || nbrs[i].is_empty() {
                    return cur[i];
                }
                let s: f64 = nbrs[i].iter().map(|&j| cur[j as usize]).sum();
                0.5 * cur[i] + 0.5 * s / nbrs[i].len() as f64
            })
            .collect();
    }
    cur
}

fn nearest(x: &[[f64; 3]], c: [f64; 3], n: usize, keep: impl Fn(usize) -> bool) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..x.len()).filter(|&i| keep(i)).collect();
    idx.sort_by(|&a, &b| {
        dot(sub(x[a], c), sub(x[a], c)).total_cmp(&dot(sub(x[b], c), sub(x[b], c)))
    });
    idx.truncate(n);
    idx
}

fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
