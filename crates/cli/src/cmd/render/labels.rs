//! Ground truth that depends only on the model and the scene spec: per-face segmentation
//! classes and shaders, the 68 landmarks and 2 pupil centres on the rendered (subdivided)
//! surface, and their projection with the scene's pinhole camera.
//!
//! Landmarks on the subdivided surface: Blender renders L levels of Catmull-Clark of the
//! posed control mesh `x`, `[V_0, 3]`. Refined vertex `i < V_0` of level L descends from
//! control vertex `i`, and its position is row `i` of `S·x` (`S` the level-L stencil of
//! `facefit_mesh::Subdivider`, which matches Blender's modifier to 1e-5 cm). A landmark at
//! control vertex `v` is therefore the point `(S·x)[v]`, which lies on the rendered surface;
//! that point is what gets projected.
//!
//! Pupils: ICT's pupil is an aperture, a hole through the iris disc (2.8 mm across) whose
//! rim curls from the iris front to its back; the ray through its centre meets nothing
//! until the inside of the eyeball, about 2.6 cm behind. The aperture is not centred on the
//! iris sphere's rest axis +z: it sits 1.4 mm temporal of it (5.5° off). A pupil centre is
//! the mean of `(S·x)[v]` over the rim vertices `v` (see [`Pupil`]), the centre of the
//! aperture, so it turns with the eye joint; it lies on no surface, so its visibility is
//! judged as that of an opening ([`PointKind::Aperture`]).
//!
//! Projection (OpenCV): `x_cam = R·x + t` (cm), `u = f·x_cam/z_cam + c_x`,
//! `v = f·y_cam/z_cam + c_y` with `f = focal_mm / sensor_width_mm · width_px` and
//! `(c_x, c_y) = (width/2, height/2)`: pixel coordinates have pixel (0, 0)'s top-left
//! corner at the origin, x right, y down, so the centre of pixel (i, j) is (i + 0.5, j + 0.5).

use std::collections::BTreeMap;

use facefit_mesh::Subdivider;
use facefit_model::FaceModel;
use facefit_model::skeleton::{EYE_L, EYE_R};
use serde::Serialize;

/// Segmentation class ids (the values of the segmentation PNG).
pub const CLASSES: [(u8, &str); 13] = [
    (0, "background"),
    (1, "skin"),
    (2, "nose"),
    (3, "right_eye"),
    (4, "left_eye"),
    (5, "brows"),
    (6, "ears"),
    (7, "mouth_interior"),
    (8, "lips"),
    (9, "neck"),
    (10, "hair"),
    (11, "beard"),
    (12, "eyelashes"),
];
const SKIN: u8 = 1;
const NOSE: u8 = 2;
const RIGHT_EYE: u8 = 3;
const LEFT_EYE: u8 = 4;
/// Class of the brow skin and of eyebrow strands.
pub const BROWS: u8 = 5;
const EARS: u8 = 6;
const MOUTH: u8 = 7;
const LIPS: u8 = 8;
const NECK: u8 = 9;
/// Class of scalp-hair strands.
pub const HAIR: u8 = 10;
/// Class of beard strands.
pub const BEARD: u8 = 11;
/// Class of the eyelash geometry and of eyelash strands.
pub const EYELASHES: u8 = 12;

/// Half-angle of the cornea cap on the sclera sphere, about the rest gaze axis (degrees):
/// ICT's sclera mesh bulges out (radius 1.6 cm against 1.43 cm) inside this cone.
pub const CORNEA_HALF_ANGLE_DEG: f64 = 33.0;
/// Half-angle of the iris disc on the iris sphere (degrees; ≈ 11 mm iris diameter).
pub const IRIS_HALF_ANGLE_DEG: f64 = 22.0;
/// Half-angle of the pupil shader's cone on the iris sphere, about the rest gaze axis +z
/// (degrees; ≈ 3.5 mm). ICT's pupil aperture is 5.5° off this axis (see [`Pupil`]), so the
/// cone covers the aperture's nasal rim and a crescent of iris beside it; the pupil labels
/// follow the aperture itself.
pub const PUPIL_HALF_ANGLE_DEG: f64 = 7.0;
/// Where a model's pupil aperture is found ([`pupil`]), the pupil shader covers the iris
/// faces within this angle of the aperture's own axis, seen from the eye joint (degrees):
/// on ICT the aperture's rim (1.35–1.45 mm from the axis, about 1.1 cm from the joint) lies
/// within 7.5°, the iris disc's front beyond 1.5 mm from the axis outside 8°.
pub const PUPIL_APERTURE_HALF_ANGLE_DEG: f64 = 8.0;
/// Where the aperture is found, the sclera faces farther than this from its axis, seen from
/// the eye joint (degrees), are the eye's dark interior, shaded as the pupil: what the camera
/// sees through the aperture (a ray entering it at θ off the axis meets the eyeball's back at
/// 180° − 2θ, so up to 40° off the axis), never seen from outside (the socket hides them).
pub const EYE_INTERIOR_MIN_ANGLE_DEG: f64 = 100.0;
/// A face of the iris disc belongs to the pupil aperture's rim where its normal is within
/// 40° of perpendicular to the rest gaze axis (|cos| below this): on ICT the rim's wall
/// faces have |cos| ≤ 0.55, the disc's front and back and the lips where the rim meets
/// them ≥ 0.78.
pub const PUPIL_RIM_MAX_COSINE: f64 = 0.65;

/// The shader of a face; each (shader, class) pair is one Blender material.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Shader {
    /// Skin (Principled BSDF with random-walk skin subsurface).
    Skin,
    /// Mouth socket, gums and tongue.
    Mouth,
    /// Teeth.
    Teeth,
    /// White of the eye (and the hidden back of the iris sphere).
    Sclera,
    /// Transparent refractive cornea, n = 1.376.
    Cornea,
    /// Coloured iris disc.
    Iris,
    /// Pupil.
    Pupil,
    /// Eyelash cards.
    Eyelashes,
}

/// Per-face shading and class, fixed per model (computed on the template).
pub struct FaceLabels {
    /// Per face: index into `materials`, or −1 for helper layers left out of the render
    /// (lacrimal fluid, eye blend, eye occlusion: ICT's shading aids, not surfaces).
    pub face_material: Vec<i32>,
    /// The distinct (shader, class) pairs, in first-use order by shader then class.
    pub materials: Vec<(Shader, u8)>,
}

fn region_of(model: &FaceModel, v: u32) -> &str {
    // Most specific first: sub-regions overlap their parents.
    const ORDER: [&str; 20] = [
        "sclera_l",
        "sclera_r",
        "iris_l",
        "iris_r",
        "lacrimal_fluid_l",
        "lacrimal_fluid_r",
        "eye_blend_l",
        "eye_blend_r",
        "eye_occlusion_l",
        "eye_occlusion_r",
        "eyelashes_l",
        "eyelashes_r",
        "eye_socket_l",
        "eye_socket_r",
        "mouth_socket",
        "gums_and_tongue",
        "teeth",
        "head_and_neck",
        "narrow_face",
        "face",
    ];
    for name in ORDER {
        if let Some(r) = model.regions.iter().find(|r| r.name == name)
            && (r.first..=r.last).contains(&v)
        {
            return &r.name;
        }
    }
    ""
}

fn region_vertices(model: &FaceModel, name: &str) -> Vec<u32> {
    model
        .regions
        .iter()
        .find(|r| r.name == name)
        .map(|r| (r.first..=r.last).collect())
        .unwrap_or_default()
}

/// Centre of an eye sphere: the middle of the iris region's bounding box (template).
fn eye_centre(model: &FaceModel, iris: &str) -> Option<[f64; 3]> {
    let vs = region_vertices(model, iris);
    if vs.is_empty() {
        return None;
    }
    let (lo, hi) = facefit_mesh::bounding_box(vs.iter().map(|&v| model.template[v as usize]));
    Some([0, 1, 2].map(|k| 0.5 * (lo[k] + hi[k])))
}

/// Angle (degrees) between `p − centre` and the rest gaze axis +z.
fn gaze_angle(p: [f64; 3], centre: [f64; 3]) -> f64 {
    let d = [p[0] - centre[0], p[1] - centre[1], p[2] - centre[2]];
    let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    (d[2] / n).clamp(-1.0, 1.0).acos().to_degrees()
}

/// Unit normal of a polygon (Newell's method), zero for a degenerate one.
fn polygon_normal(p: &[[f64; 3]]) -> [f64; 3] {
    let mut n = [0.0; 3];
    for (i, a) in p.iter().enumerate() {
        let b = p[(i + 1) % p.len()];
        n[0] += (a[1] - b[1]) * (a[2] + b[2]);
        n[1] += (a[2] - b[2]) * (a[0] + b[0]);
        n[2] += (a[0] - b[0]) * (a[1] + b[1]);
    }
    let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
    if len > 0.0 { n.map(|x| x / len) } else { n }
}

/// The pupil of one eye, on the template: the aperture through the iris disc.
#[derive(Clone, Debug)]
pub struct Pupil {
    /// Control vertices of the aperture's rim: the vertices of the iris faces inside the
    /// iris cone ([`IRIS_HALF_ANGLE_DEG`] about +z) whose normal is within 40° of
    /// perpendicular to +z ([`PUPIL_RIM_MAX_COSINE`]). On ICT: 80 vertices, 1.35–1.45 mm
    /// from the pupil's axis and within ±0.27 mm of the centre along it.
    pub rim: Vec<u32>,
    /// The rim's mean: the centre of the aperture, cm.
    pub centre: [f64; 3],
    /// The eye joint (the centre of the eye's rotation, the sclera sphere's centre): its
    /// row of the joint regressor, `(control vertex, weight)`, weights summing to 1.
    pub eye_joint: Vec<(usize, f64)>,
    /// Unit rest gaze axis of the pupil: from the eye joint through `centre`.
    pub axis: [f64; 3],
}

/// The pupil of the eye whose iris region is `iris` (`iris_r` or `iris_l`).
pub fn pupil(model: &FaceModel, iris: &str) -> Result<Pupil, String> {
    let centre = eye_centre(model, iris).ok_or(format!("model has no region {iris}"))?;
    let joint = if iris.ends_with("_l") { EYE_L } else { EYE_R };
    let topo = &model.topology;
    let mut rim: Vec<u32> = Vec::new();
    for f in 0..topo.n_faces() {
        let face = topo.face(f);
        if region_of(model, face[0]) != iris {
            continue;
        }
        let p: Vec<[f64; 3]> = face.iter().map(|&v| model.template[v as usize]).collect();
        let c = [0, 1, 2].map(|k| p.iter().map(|q| q[k]).sum::<f64>() / p.len() as f64);
        if gaze_angle(c, centre) < IRIS_HALF_ANGLE_DEG
            && polygon_normal(&p)[2].abs() < PUPIL_RIM_MAX_COSINE
        {
            rim.extend_from_slice(face);
        }
    }
    rim.sort_unstable();
    rim.dedup();
    if rim.len() < 8 {
        return Err(format!(
            "{iris}: found {} pupil rim vertices, expected an aperture through the iris",
            rim.len()
        ));
    }
    let n = rim.len() as f64;
    let centre = [0, 1, 2].map(|k| {
        rim.iter()
            .map(|&v| model.template[v as usize][k])
            .sum::<f64>()
            / n
    });
    let eye_joint: Vec<(usize, f64)> = model.skeleton.regressor[joint]
        .iter()
        .map(|&(v, w)| (v as usize, w))
        .collect();
    let eye = apply(&eye_joint, &model.template);
    let d = [0, 1, 2].map(|k| centre[k] - eye[k]);
    let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    if !len.is_normal() {
        return Err(format!("{iris}: the pupil sits at the eye joint"));
    }
    Ok(Pupil {
        rim,
        centre,
        eye_joint,
        axis: d.map(|x| x / len),
    })
}

/// `Σ w·x[v]` over a sparse row `(v, w)`.
pub fn apply(row: &[(usize, f64)], x: &[[f64; 3]]) -> [f64; 3] {
    let mut p = [0.0; 3];
    for &(j, w) in row {
        for k in 0..3 {
            p[k] += w * x[j][k];
        }
    }
    p
}

/// Classes and shaders of every face, from the template and its landmarks.
///
/// Skin sub-classes are decided on the face centroid `c` of the template (model axes,
/// frontal view = the x-y plane), with `L_i` the template landmarks (Multi-PIE order):
/// - lips: inside the outer lip contour `L48..L59`, and `c.z > L48.z − 1.5 cm`;
/// - nose: inside the polygon `L27 ± 0.8 cm` in x, `L35 + 0.7`, `L33 − 0.4 cm` in y,
///   `L31 − 0.7`, and `c.z > L31.z − 1 cm`;
/// - brows: inside the band from 0.5 cm above to 0.6 cm below each brow's landmarks
///   `L17..L21`, `L22..L26`, and `c.z > L17.z − 1.5 cm`;
/// - ears: `|c.x| > |L0.x| + 0.4 cm`, `L0.y − 3.5 < c.y < L0.y + 3 cm`,
///   `L0.z − 4 < c.z < L0.z + 2.5 cm`;
/// - neck: `c.y < L8.y − 0.5 cm`; otherwise skin.
///
/// Other regions: mouth socket, gums, tongue and teeth are mouth interior; the eyeball,
/// eye socket of each side its eye (ICT `_l` is the subject's left, +x); eyelashes their own.
/// Eye shaders by angle from the rest gaze axis: the sclera inside the cornea cone is
/// the cornea; the iris sphere inside the pupil / iris cones is pupil / iris. Where the
/// model's pupil is an aperture ([`pupil`]), the pupil shader covers the aperture's rim
/// instead ([`PUPIL_APERTURE_HALF_ANGLE_DEG`]) and the eyeball's back, the dark interior
/// seen through it ([`EYE_INTERIOR_MIN_ANGLE_DEG`]).
pub fn face_labels(model: &FaceModel) -> FaceLabels {
    let topo = &model.topology;
    let lm: Vec<[f64; 3]> = model
        .landmarks
        .iter()
        .map(|&v| model.template[v as usize])
        .collect();
    let xy = |i: usize| [lm[i][0], lm[i][1]];
    let lips: Vec<[f64; 2]> = (48..60).map(xy).collect();
    let nose = vec![
        [lm[27][0] - 0.8, lm[27][1]],
        [lm[27][0] + 0.8, lm[27][1]],
        [lm[35][0] + 0.7, lm[35][1]],
        [lm[33][0], lm[33][1] - 0.4],
        [lm[31][0] - 0.7, lm[31][1]],
    ];
    let brow = |r: std::ops::Range<usize>| -> Vec<[f64; 2]> {
        let mut p: Vec<[f64; 2]> = r.clone().map(|i| [lm[i][0], lm[i][1] + 0.5]).collect();
        p.extend(r.rev().map(|i| [lm[i][0], lm[i][1] - 0.6]));
        p
    };
    let (brow_r, brow_l) = (brow(17..22), brow(22..27));
    let eye_l = eye_centre(model, "iris_l").unwrap_or_default();
    let eye_r = eye_centre(model, "iris_r").unwrap_or_default();
    // The apertures with the eye joints they turn about, where the model has them.
    let aperture = |iris: &str| {
        pupil(model, iris)
            .ok()
            .map(|p| (apply(&p.eye_joint, &model.template), p.axis))
    };
    let (aperture_l, aperture_r) = (aperture("iris_l"), aperture("iris_r"));
    // The angle (degrees) at the eye joint between the aperture's axis and the face centre.
    let off_axis = |c: [f64; 3], (joint, axis): ([f64; 3], [f64; 3])| {
        let d = [c[0] - joint[0], c[1] - joint[1], c[2] - joint[2]];
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        ((d[0] * axis[0] + d[1] * axis[1] + d[2] * axis[2]) / n)
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees()
    };

    let skin_class = |c: [f64; 3]| -> u8 {
        let p = [c[0], c[1]];
        if facefit_mesh::point_in_polygon(&lips, p) && c[2] > lm[48][2] - 1.5 {
            LIPS
        } else if facefit_mesh::point_in_polygon(&nose, p) && c[2] > lm[31][2] - 1.0 {
            NOSE
        } else if (facefit_mesh::point_in_polygon(&brow_r, p)
            || facefit_mesh::point_in_polygon(&brow_l, p))
            && c[2] > lm[17][2] - 1.5
        {
            BROWS
        } else if c[0].abs() > lm[0][0].abs() + 0.4
            && c[1] > lm[0][1] - 3.5
            && c[1] < lm[0][1] + 3.0
            && c[2] > lm[0][2] - 4.0
            && c[2] < lm[0][2] + 2.5
        {
            EARS
        } else if c[1] < lm[8][1] - 0.5 {
            NECK
        } else {
            SKIN
        }
    };

    let mut pairs: Vec<Option<(Shader, u8)>> = Vec::with_capacity(topo.n_faces());
    for f in 0..topo.n_faces() {
        let face = topo.face(f);
        let mut c = [0.0; 3];
        for &v in face {
            let p = model.template[v as usize];
            for k in 0..3 {
                c[k] += p[k] / face.len() as f64;
            }
        }
        let region = region_of(model, face[0]);
        let side = |name: &str| {
            if name.ends_with("_l") {
                LEFT_EYE
            } else {
                RIGHT_EYE
            }
        };
        let pair = match region {
            "face" | "narrow_face" | "head_and_neck" => Some((Shader::Skin, skin_class(c))),
            "mouth_socket" | "gums_and_tongue" => Some((Shader::Mouth, MOUTH)),
            "teeth" => Some((Shader::Teeth, MOUTH)),
            "eye_socket_l" | "eye_socket_r" => Some((Shader::Skin, side(region))),
            "sclera_l" | "sclera_r" => {
                let centre = if region.ends_with("_l") { eye_l } else { eye_r };
                let ap = if region.ends_with("_l") {
                    aperture_l
                } else {
                    aperture_r
                };
                let shader = if ap.is_some_and(|a| off_axis(c, a) > EYE_INTERIOR_MIN_ANGLE_DEG) {
                    Shader::Pupil
                } else if gaze_angle(c, centre) < CORNEA_HALF_ANGLE_DEG {
                    Shader::Cornea
                } else {
                    Shader::Sclera
                };
                Some((shader, side(region)))
            }
            "iris_l" | "iris_r" => {
                let centre = if region.ends_with("_l") { eye_l } else { eye_r };
                let ap = if region.ends_with("_l") {
                    aperture_l
                } else {
                    aperture_r
                };
                let a = gaze_angle(c, centre);
                let in_pupil = match ap {
                    Some(ap) => off_axis(c, ap) < PUPIL_APERTURE_HALF_ANGLE_DEG,
                    None => a < PUPIL_HALF_ANGLE_DEG,
                };
                let shader = if in_pupil {
                    Shader::Pupil
                } else if a < IRIS_HALF_ANGLE_DEG {
                    Shader::Iris
                } else {
                    Shader::Sclera
                };
                Some((shader, side(region)))
            }
            "eyelashes_l" | "eyelashes_r" => Some((Shader::Eyelashes, EYELASHES)),
            _ if region.starts_with("lacrimal")
                || region.starts_with("eye_blend")
                || region.starts_with("eye_occlusion") =>
            {
                None
            }
            _ => Some((Shader::Skin, SKIN)),
        };
        pairs.push(pair);
    }
    let mut materials: Vec<(Shader, u8)> = pairs.iter().flatten().copied().collect();
    materials.sort_unstable();
    materials.dedup();
    let index: BTreeMap<(Shader, u8), i32> = materials
        .iter()
        .enumerate()
        .map(|(i, p)| (*p, i as i32))
        .collect();
    FaceLabels {
        face_material: pairs.iter().map(|p| p.map_or(-1, |p| index[&p])).collect(),
        materials,
    }
}

/// How a labelled point's visibility is judged (see `render::label_visible`).
#[derive(Clone, Debug, PartialEq)]
pub enum PointKind {
    /// A point of the rendered surface (a landmark): visible where the first opaque
    /// surface along its camera ray is that point and faces the camera.
    Surface,
    /// The centre of a pupil aperture, on no surface: visible where no opaque surface lies
    /// in front of it along its camera ray and the pupil faces the camera, the pupil's
    /// axis running from the eye joint (`eye_joint`, its regressor row on the control
    /// vertices) through the point.
    Aperture {
        /// `(control vertex, weight)` of the eye joint.
        eye_joint: Vec<(usize, f64)>,
    },
}

/// One labelled point: a control vertex (landmark) or a mean of several (pupil).
#[derive(Clone, Debug)]
pub struct PointDef {
    /// Label name (`"lm00"` … `"lm67"`, `"pupil_r"`, `"pupil_l"`).
    pub name: String,
    /// Control vertices averaged (one for a landmark, the aperture's rim for a pupil).
    pub vertices: Vec<u32>,
    /// Sparse row of the level-L stencil, `(control vertex, weight)`, of the point.
    pub stencil: Vec<(usize, f64)>,
    /// How its visibility is judged.
    pub kind: PointKind,
}

impl PointDef {
    /// The unit axis a pupil faces along on the posed control mesh `x`, given the point's
    /// position `p` on it; `None` for a surface point (its surface's normal decides).
    pub fn pupil_axis(&self, p: [f64; 3], x: &[[f64; 3]]) -> Option<[f64; 3]> {
        let PointKind::Aperture { eye_joint } = &self.kind else {
            return None;
        };
        let e = apply(eye_joint, x);
        let d = [p[0] - e[0], p[1] - e[1], p[2] - e[2]];
        let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        (len > 0.0).then(|| d.map(|v| v / len))
    }
}

/// The 70 labelled points with their stencil rows at `levels` levels of subdivision.
pub fn point_defs(model: &FaceModel, levels: usize) -> Result<Vec<PointDef>, String> {
    let mut defs: Vec<(String, Vec<u32>, PointKind)> = model
        .landmarks
        .iter()
        .enumerate()
        .map(|(i, &v)| (format!("lm{i:02}"), vec![v], PointKind::Surface))
        .collect();
    for (name, iris) in [("pupil_r", "iris_r"), ("pupil_l", "iris_l")] {
        let p = pupil(model, iris)?;
        defs.push((
            name.into(),
            p.rim,
            PointKind::Aperture {
                eye_joint: p.eye_joint,
            },
        ));
    }
    let sub = Subdivider::new(&model.topology, levels, model.n_vertices())
        .map_err(|e| format!("subdivision stencil: {e}"))?;
    let s = sub.stencil();
    let (row_ptr, cols, vals) = (s.symbolic().row_ptr(), s.symbolic().col_idx(), s.val());
    Ok(defs
        .into_iter()
        .map(|(name, vertices, kind)| {
            let mut acc: BTreeMap<usize, f64> = BTreeMap::new();
            let w = 1.0 / vertices.len() as f64;
            for &v in &vertices {
                let r = v as usize;
                for k in row_ptr[r]..row_ptr[r + 1] {
                    *acc.entry(cols[k]).or_default() += w * vals[k];
                }
            }
            PointDef {
                name,
                vertices,
                stencil: acc.into_iter().collect(),
                kind,
            }
        })
        .collect())
}

/// A pinhole camera in pixels, OpenCV convention.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct PinholeCamera {
    /// K, pixels.
    pub intrinsics_px: [[f64; 3]; 3],
    /// World → camera, `[R t; 0 1]`, model units (cm).
    pub world_to_camera_cm: [[f64; 4]; 4],
    /// [width, height], pixels.
    pub resolution: [u32; 2],
}

impl PinholeCamera {
    /// Camera-frame point and pixel of a world point.
    pub fn project(&self, p: [f64; 3]) -> ([f64; 3], [f64; 2]) {
        let m = &self.world_to_camera_cm;
        let c = [0, 1, 2].map(|r| m[r][0] * p[0] + m[r][1] * p[1] + m[r][2] * p[2] + m[r][3]);
        let k = &self.intrinsics_px;
        (
            c,
            [
                k[0][0] * c[0] / c[2] + k[0][2],
                k[1][1] * c[1] / c[2] + k[1][2],
            ],
        )
    }
}

/// A labelled point of one image.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Landmark {
    /// Label name.
    pub name: String,
    /// Control vertices it is defined on.
    pub vertices: Vec<u32>,
    /// Position on the rendered surface (a pupil: the centre of its aperture), model
    /// coordinates, cm.
    pub position_cm: [f64; 3],
    /// Pixel coordinates (x right, y down; pixel centres at +0.5).
    pub pixel: [f64; 2],
    /// Depth along the camera axis, cm.
    pub depth_cm: f64,
    /// Inside the image and not occluded (see the annotation schema).
    pub visible: bool,
}

/// Positions of the points on the surface refined from control positions `x`.
pub fn evaluate(defs: &[PointDef], x: &[[f64; 3]]) -> Vec<[f64; 3]> {
    defs.iter().map(|d| apply(&d.stencil, x)).collect()
}
