//! Ground truth that depends only on the model and the scene spec: per-face segmentation
//! classes and shaders, the 68 landmarks and 2 pupil centres on the rendered (subdivided)
//! surface, and their projection with the scene's pinhole camera.
//!
//! Landmarks on the subdivided surface: Blender renders L levels of Catmull-Clark of the
//! posed control mesh `x`, `[V_0, 3]`. Refined vertex `i < V_0` of level L descends from
//! control vertex `i`, and its position is row `i` of `S·x` (`S` the level-L stencil of
//! `facefit_mesh::Subdivider`, which matches Blender's modifier to 1e-5 cm). A landmark at
//! control vertex `v` is therefore the point `(S·x)[v]`, which lies on the rendered surface;
//! that point is what gets projected. A pupil centre is the mean of `(S·x)[v]` over the
//! iris-region vertices `v` within [`PUPIL_HALF_ANGLE_DEG`] of the eye's rest gaze axis
//! (the pupil disc of ICT's iris sphere), so it turns with the eye joint.
//!
//! Projection (OpenCV): `x_cam = R·x + t` (cm), `u = f·x_cam/z_cam + c_x`,
//! `v = f·y_cam/z_cam + c_y` with `f = focal_mm / sensor_width_mm · width_px` and
//! `(c_x, c_y) = (width/2, height/2)`: pixel coordinates have pixel (0, 0)'s top-left
//! corner at the origin, x right, y down, so the centre of pixel (i, j) is (i + 0.5, j + 0.5).

use std::collections::BTreeMap;

use facefit_mesh::Subdivider;
use facefit_model::FaceModel;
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
/// Half-angle of the pupil on the iris sphere (degrees; ≈ 3.5 mm pupil).
pub const PUPIL_HALF_ANGLE_DEG: f64 = 7.0;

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
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for &v in &vs {
        let p = model.template[v as usize];
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    Some([0, 1, 2].map(|k| 0.5 * (lo[k] + hi[k])))
}

/// Angle (degrees) between `p − centre` and the rest gaze axis +z.
fn gaze_angle(p: [f64; 3], centre: [f64; 3]) -> f64 {
    let d = [p[0] - centre[0], p[1] - centre[1], p[2] - centre[2]];
    let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    (d[2] / n).clamp(-1.0, 1.0).acos().to_degrees()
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
/// the cornea; the iris sphere inside the pupil / iris cones is pupil / iris.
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
                let shader = if gaze_angle(c, centre) < CORNEA_HALF_ANGLE_DEG {
                    Shader::Cornea
                } else {
                    Shader::Sclera
                };
                Some((shader, side(region)))
            }
            "iris_l" | "iris_r" => {
                let centre = if region.ends_with("_l") { eye_l } else { eye_r };
                let a = gaze_angle(c, centre);
                let shader = if a < PUPIL_HALF_ANGLE_DEG {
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

/// One labelled point: a control vertex (landmark) or a mean of several (pupil).
#[derive(Clone, Debug)]
pub struct PointDef {
    /// Label name (`"lm00"` … `"lm67"`, `"pupil_r"`, `"pupil_l"`).
    pub name: String,
    /// Control vertices averaged (one for a landmark).
    pub vertices: Vec<u32>,
    /// Sparse row of the level-L stencil, `(control vertex, weight)`, of the point.
    pub stencil: Vec<(usize, f64)>,
}

/// The 70 labelled points with their stencil rows at `levels` levels of subdivision.
pub fn point_defs(model: &FaceModel, levels: usize) -> Result<Vec<PointDef>, String> {
    let mut defs: Vec<(String, Vec<u32>)> = model
        .landmarks
        .iter()
        .enumerate()
        .map(|(i, &v)| (format!("lm{i:02}"), vec![v]))
        .collect();
    for (name, iris) in [("pupil_r", "iris_r"), ("pupil_l", "iris_l")] {
        let centre = eye_centre(model, iris).ok_or(format!("model has no region {iris}"))?;
        let vs: Vec<u32> = region_vertices(model, iris)
            .into_iter()
            .filter(|&v| gaze_angle(model.template[v as usize], centre) < PUPIL_HALF_ANGLE_DEG)
            .collect();
        if vs.is_empty() {
            return Err(format!("no {iris} vertices inside the pupil cone"));
        }
        defs.push((name.into(), vs));
    }
    let sub = Subdivider::new(&model.topology, levels, model.n_vertices())
        .map_err(|e| format!("subdivision stencil: {e}"))?;
    let s = sub.stencil();
    let (row_ptr, cols, vals) = (s.symbolic().row_ptr(), s.symbolic().col_idx(), s.val());
    Ok(defs
        .into_iter()
        .map(|(name, vertices)| {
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
    /// Position on the rendered surface, model coordinates, cm.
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
    defs.iter()
        .map(|d| {
            let mut p = [0.0; 3];
            for &(j, w) in &d.stencil {
                for k in 0..3 {
                    p[k] += w * x[j][k];
                }
            }
            p
        })
        .collect()
}
