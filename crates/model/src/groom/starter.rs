//! The procedural starter grooms: short hair, medium-length hair, a beard, eyebrows and
//! eyelashes, grown on the ICT-FaceKit topology (its `face` and `head_and_neck` regions,
//! its eyelash cards and its 68 landmarks `L_i`), deterministic from a seed.
//!
//! Roots: faces are selected on the template by their centroid `c` (model axes, cm: x to
//! the subject's left, y up, z forward), then roots are drawn uniformly by area over them.
//! - scalp: above the hairline `y_h(z)` (piecewise linear through `(z, y)` =
//!   `(L27.z − 4, L19.y + 3.1)` at the front, `(L0.z − 1, L0.y + 3.2)` above the ears,
//!   `(L0.z − 4.5, L0.y − 2.2)` behind the ears, `(L0.z − 8, L0.y − 3.2)` at the nape), off
//!   the ears' box (`|c.x| > |L0.x| + 0.2`, `L0.z − 4.5 < c.z < L0.z + 2.5`,
//!   `c.y < L0.y + 3.2`);
//! - beard: below the line from `L33.y − 0.3` on the midline to `L0.y − 1.5` at the jaw
//!   corners (quadratic in `|x|`), above `L8.y − 2.5`, in front of `L0.z − 0.5`, outside the
//!   lips (`L48..L59` grown by 0.15 cm) and inside the jaw width;
//! - eyebrows: within 0.45 cm above and below the brow landmarks `L17..L26` (linear
//!   between them), from 0.3 cm medial of the inner to 0.5 cm lateral of the outer end.
//!
//! Strands: a polyline marched from the root in `P − 1` equal steps. The direction starts
//! at `lift` above the tangent plane along a comb direction (scalp: away from a crown
//! point; beard: down; eyebrows: lateral, medial strands upward) and is pulled towards
//! gravity (−y) and back towards the surface. Scalp strands stay on or outside an
//! ellipsoid shell through their root (the head's bounding ellipsoid of the scalp region),
//! growing outward by `volume` along the strand, so they lie over the head and fall down.
//!
//! Eyelashes follow ICT's eyelash cards (regions `eyelashes_l`, `eyelashes_r`: per eye
//! three overlapping cards on the upper lid and three on the lower, each a quad strip
//! whose texture space is an axis-aligned rectangle, U along the lid, V from root to tip).
//! The cards are meant for an alpha texture (one drawn opaque reads as a dark band);
//! strands along them give lashes of the cards' shape and curl. A card's root edge is its
//! V extreme nearest the eyeball centre (lashes grow away from the eye). A strand picks a
//! card (weighted by its root-edge length, lower-lid cards by half), a position `s` along
//! it, a length fraction (0.7–1 of the card, shorter towards the card's ends) and a small
//! sideways splay, and takes its `P` points at equal steps of V on the card surface; its
//! root is on the card's root-row face, so the strands move with the lids.

use facefit_mesh::Topology;

use super::{GROOM_VERSION, Groom, GroomRegion, cross, dot, frame, normalise, scale, sub};
use crate::FaceModel;

/// The starter grooms.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StarterGroom {
    /// Short scalp hair (≈ 2.5 cm).
    ShortHair,
    /// Medium-length scalp hair combed back (≈ 12 cm), falling below the ears.
    MediumHair,
    /// A short full beard with moustache (≈ 0.7 cm).
    Beard,
    /// Eyebrows (≈ 0.8 cm).
    Eyebrows,
    /// Eyelashes along ICT's eyelash cards (≈ 0.8 cm upper, 0.5 cm lower).
    Eyelashes,
}

impl StarterGroom {
    /// Every starter groom.
    pub const ALL: [StarterGroom; 5] = [
        StarterGroom::ShortHair,
        StarterGroom::MediumHair,
        StarterGroom::Beard,
        StarterGroom::Eyebrows,
        StarterGroom::Eyelashes,
    ];

    /// File-name id (`short_hair`, …).
    pub fn id(self) -> &'static str {
        match self {
            StarterGroom::ShortHair => "short_hair",
            StarterGroom::MediumHair => "medium_hair",
            StarterGroom::Beard => "beard",
            StarterGroom::Eyebrows => "eyebrows",
            StarterGroom::Eyelashes => "eyelashes",
        }
    }

    /// The region it grows on.
    pub fn region(self) -> GroomRegion {
        match self {
            StarterGroom::ShortHair | StarterGroom::MediumHair => GroomRegion::Scalp,
            StarterGroom::Beard => GroomRegion::Beard,
            StarterGroom::Eyebrows => GroomRegion::Eyebrows,
            StarterGroom::Eyelashes => GroomRegion::Eyelashes,
        }
    }

    /// Default strand count: tens of thousands, not the ~100k of a real scalp, so CPU
    /// renders stay quick; the starter radii (0.1–0.36 mm diameter, thicker than real hair)
    /// make up the coverage. Scalp and beard counts were doubled from 20k/12k/8k: at
    /// 256², 64 spp that gave ≈ 55% more beard and 20% more hair pixels for ≈ 10% more CPU
    /// time, where 1.5× thicker roots gave 20% more beard (docs/rendering.md).
    pub fn default_strands(self) -> usize {
        match self {
            StarterGroom::ShortHair => 40_000,
            StarterGroom::MediumHair => 24_000,
            StarterGroom::Beard => 16_000,
            StarterGroom::Eyebrows => 1_500,
            StarterGroom::Eyelashes => 480,
        }
    }
}

/// Shape parameters of one groom (see the module docs).
struct Style {
    points: usize,
    length_cm: (f64, f64),
    lift_deg: f64,
    gravity_per_cm: f64,
    hug_per_cm: f64,
    volume_cm: f64,
    shell: bool,
    radius_cm: (f64, f64),
}

fn style(kind: StarterGroom) -> Style {
    match kind {
        StarterGroom::ShortHair => Style {
            points: 6,
            length_cm: (1.8, 3.2),
            lift_deg: 20.0,
            gravity_per_cm: 0.15,
            hug_per_cm: 0.0,
            volume_cm: 0.45,
            shell: true,
            radius_cm: (0.018, 0.008),
        },
        StarterGroom::MediumHair => Style {
            points: 16,
            length_cm: (9.0, 14.0),
            lift_deg: 15.0,
            gravity_per_cm: 0.25,
            hug_per_cm: 0.0,
            volume_cm: 0.8,
            shell: true,
            radius_cm: (0.015, 0.006),
        },
        StarterGroom::Beard => Style {
            points: 5,
            length_cm: (0.4, 1.0),
            lift_deg: 35.0,
            gravity_per_cm: 0.8,
            hug_per_cm: 1.2,
            volume_cm: 0.0,
            shell: false,
            radius_cm: (0.012, 0.006),
        },
        StarterGroom::Eyebrows => Style {
            points: 5,
            length_cm: (0.5, 0.9),
            lift_deg: 20.0,
            gravity_per_cm: 0.0,
            hug_per_cm: 2.0,
            volume_cm: 0.0,
            shell: false,
            radius_cm: (0.008, 0.004),
        },
        // Only `points` and `radius_cm` apply: the cards give the shape.
        StarterGroom::Eyelashes => Style {
            points: 7,
            length_cm: (0.0, 0.0),
            lift_deg: 0.0,
            gravity_per_cm: 0.0,
            hug_per_cm: 0.0,
            volume_cm: 0.0,
            shell: false,
            radius_cm: (0.0075, 0.002),
        },
    }
}

/// SplitMix64: a small, fixed, dependency-free generator (the stream is part of the
/// format's reproducibility: same seed, same groom).
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    fn range(&mut self, (lo, hi): (f64, f64)) -> f64 {
        lo + (hi - lo) * self.uniform()
    }
}

fn region<'a>(model: &'a FaceModel, name: &str) -> Result<&'a crate::Region, String> {
    model
        .regions
        .iter()
        .find(|r| r.name == name)
        .ok_or_else(|| {
            format!(
                "the model has no region '{name}' (the starter grooms need ICT-FaceKit's regions)"
            )
        })
}

fn centroid(x: &[[f64; 3]], face: &[u32]) -> [f64; 3] {
    let mut c = [0.0; 3];
    for &v in face {
        for k in 0..3 {
            c[k] += x[v as usize][k] / face.len() as f64;
        }
    }
    c
}

/// Piecewise-linear interpolation through `(x, y)` knots sorted by x, constant outside.
fn interp(knots: &[(f64, f64)], x: f64) -> f64 {
    if x <= knots[0].0 {
        return knots[0].1;
    }
    for w in knots.windows(2) {
        let ((x0, y0), (x1, y1)) = (w[0], w[1]);
        if x <= x1 {
            return y0 + (y1 - y0) * (x - x0) / (x1 - x0);
        }
    }
    knots[knots.len() - 1].1
}

/// Faces the groom may grow on (see the module docs).
fn root_faces(model: &FaceModel, kind: StarterGroom) -> Result<Vec<usize>, String> {
    if model.landmarks.len() != 68 {
        return Err(format!(
            "the model has {} landmarks, the starter grooms need 68",
            model.landmarks.len()
        ));
    }
    let skin = [region(model, "face")?, region(model, "head_and_neck")?];
    let x = &model.template;
    let l: Vec<[f64; 3]> = model.landmarks.iter().map(|&v| x[v as usize]).collect();
    let topo = &model.topology;
    let hairline = [
        (l[0][2] - 8.0, l[0][1] - 3.2),
        (l[0][2] - 4.5, l[0][1] - 2.2),
        (l[0][2] - 1.0, l[0][1] + 3.2),
        (l[27][2] - 4.0, l[19][1] + 3.1),
    ];
    let ear = |c: [f64; 3]| {
        c[0].abs() > l[0][0].abs() + 0.2
            && c[2] > l[0][2] - 4.5
            && c[2] < l[0][2] + 2.5
            && c[1] < l[0][1] + 3.2
    };
    // Lip contour grown by 0.15 cm about its centre.
    let lc = [0.5 * (l[48][0] + l[54][0]), 0.5 * (l[51][1] + l[57][1])];
    let lips: Vec<[f64; 2]> = (48..60)
        .map(|i| {
            let d = [l[i][0] - lc[0], l[i][1] - lc[1]];
            let n = (d[0] * d[0] + d[1] * d[1]).sqrt().max(1e-9);
            [l[i][0] + 0.15 * d[0] / n, l[i][1] + 0.15 * d[1] / n]
        })
        .collect();
    let brow_y = |xq: f64| {
        let side: Vec<(f64, f64)> = if xq < 0.0 {
            (17..22).map(|i| (l[i][0], l[i][1])).collect()
        } else {
            (22..27).map(|i| (l[i][0], l[i][1])).collect()
        };
        let mut s = side;
        s.sort_by(|a, b| a.0.total_cmp(&b.0));
        interp(&s, xq)
    };
    let brow_x = |xq: f64| {
        let (inner, outer) = if xq < 0.0 {
            (l[21][0], l[17][0])
        } else {
            (l[22][0], l[26][0])
        };
        let a = xq.abs();
        a > inner.abs() - 0.3 && a < outer.abs() + 0.5
    };
    let jaw_half = l[0][0].abs();
    let mut faces = Vec::new();
    for f in 0..topo.n_faces() {
        let face = topo.face(f);
        let v0 = face[0];
        if !skin.iter().any(|r| (r.first..=r.last).contains(&v0)) {
            continue;
        }
        let c = centroid(x, face);
        let keep = match kind {
            StarterGroom::ShortHair | StarterGroom::MediumHair => {
                c[1] > interp(&hairline, c[2]) && !ear(c)
            }
            StarterGroom::Beard => {
                let t = (c[0].abs() / jaw_half).min(1.0);
                let top = (l[33][1] - 0.3) + t * t * ((l[0][1] - 1.5) - (l[33][1] - 0.3));
                c[1] < top
                    && c[1] > l[8][1] - 2.5
                    && c[2] > l[0][2] - 0.5
                    && c[0].abs() < jaw_half + 0.3
                    && !facefit_mesh::point_in_polygon(&lips, [c[0], c[1]])
                    && !ear(c)
            }
            StarterGroom::Eyebrows => {
                brow_x(c[0]) && (c[1] - brow_y(c[0])).abs() < 0.45 && c[2] > l[17][2] - 1.5
            }
            StarterGroom::Eyelashes => unreachable!("eyelashes follow the cards"),
        };
        if keep {
            faces.push(f);
        }
    }
    if faces.is_empty() {
        return Err(format!("no faces selected for the {} groom", kind.id()));
    }
    Ok(faces)
}

/// A starter groom of `n_strands` strands for `model` (ICT-FaceKit topology), from `seed`.
/// Errors when the model lacks the regions or landmarks the selection needs.
pub fn starter_groom(
    model: &FaceModel,
    kind: StarterGroom,
    n_strands: usize,
    seed: u64,
) -> Result<Groom, String> {
    if kind == StarterGroom::Eyelashes {
        return eyelashes(model, n_strands, seed);
    }
    let faces = root_faces(model, kind)?;
    let x = &model.template;
    let topo: &Topology = &model.topology;
    let normals = facefit_mesh::normals::vertex_normals(x, topo);
    let areas: Vec<f64> = faces
        .iter()
        .map(|&f| {
            let a = facefit_mesh::normals::polygon_vector_area(x, topo.face(f));
            dot(a, a).sqrt()
        })
        .collect();
    let mut cumulative = Vec::with_capacity(areas.len());
    let mut total = 0.0;
    for a in &areas {
        total += a;
        cumulative.push(total);
    }
    // The scalp shell: the bounding ellipsoid of the scalp faces' vertices, centred at ear
    // height.
    let l0 = x[model.landmarks[0] as usize];
    let (lo, hi) = facefit_mesh::bounding_box(
        faces
            .iter()
            .flat_map(|&f| topo.face(f))
            .map(|&v| x[v as usize]),
    );
    let centre = [0.0, l0[1], 0.5 * (lo[2] + hi[2])];
    let axes = [
        hi[0].abs().max(lo[0].abs()),
        (hi[1] - l0[1]).max(1.0),
        0.5 * (hi[2] - lo[2]),
    ];
    let shell = |p: [f64; 3]| {
        let q = [0, 1, 2].map(|k| (p[k] - centre[k]) / axes[k]);
        dot(q, q).sqrt()
    };
    let crown = [0.0, hi[1] - 1.0, centre[2] - 2.0];
    let front = [0.0, hi[1] - 3.0, hi[2] + 4.0];
    let l = |i: usize| x[model.landmarks[i] as usize];
    let inner_brow = l(21)[0].abs();

    let st = style(kind);
    let mut rng = Rng(seed ^ 0x005E_ED0F_6A00_u64.wrapping_mul(kind as u64 + 1));
    let mut root_face = Vec::with_capacity(n_strands);
    let mut root_uv = Vec::with_capacity(n_strands);
    let mut points = Vec::with_capacity(n_strands * st.points);
    for _ in 0..n_strands {
        let r = rng.uniform() * total;
        let k = cumulative.partition_point(|&c| c < r).min(faces.len() - 1);
        let f = faces[k];
        let (mut u, mut v) = (rng.uniform(), rng.uniform());
        if topo.face(f).len() == 3 && u + v > 1.0 {
            (u, v) = (1.0 - u, 1.0 - v);
        }
        let fr = frame(x, &normals, topo, f, [u, v]);
        let comb = match kind {
            StarterGroom::ShortHair => sub(fr.root, crown),
            StarterGroom::MediumHair => sub(fr.root, front),
            StarterGroom::Beard => [0.0, -1.0, 0.25],
            StarterGroom::Eyebrows => {
                let side = fr.root[0].signum();
                if fr.root[0].abs() < inner_brow + 0.4 {
                    [0.5 * side, 1.0, 0.0]
                } else {
                    [side, 0.3, 0.0]
                }
            }
            StarterGroom::Eyelashes => unreachable!("eyelashes follow the cards"),
        };
        // Comb direction in the tangent plane, turned by up to ±12° at random.
        let d = normalise(sub(comb, scale(fr.n, dot(comb, fr.n))));
        let side = cross(fr.n, d);
        let a = (rng.uniform() - 0.5) * 24f64.to_radians();
        let d = normalise([0, 1, 2].map(|k| a.cos() * d[k] + a.sin() * side[k]));
        let lift = st.lift_deg.to_radians() * rng.range((0.7, 1.3));
        let mut dir = normalise([0, 1, 2].map(|k| lift.cos() * d[k] + lift.sin() * fr.n[k]));
        let length = rng.range(st.length_cm);
        let step = length / (st.points - 1) as f64;
        // Roots start 0.02 cm under the skin so no gap shows where they leave it.
        let mut p = sub(fr.root, scale(fr.n, 0.02));
        let s_root = shell(fr.root);
        root_face.push(f as u32);
        root_uv.push([u as f32, v as f32]);
        points.push(quantise(fr.to_local(p)));
        for i in 1..st.points {
            let prev = p;
            p = [0, 1, 2].map(|k| p[k] + step * dir[k]);
            if st.shell {
                let s_min =
                    s_root * (1.0 + st.volume_cm * i as f64 / (st.points - 1) as f64 / axes[1]);
                let s = shell(p);
                if s < s_min {
                    p = [0, 1, 2].map(|k| centre[k] + (p[k] - centre[k]) * s_min / s);
                }
            }
            dir = normalise(sub(p, prev));
            // Pull towards gravity, and back towards the skin (the root's tangent plane).
            let g = st.gravity_per_cm * step;
            let h = st.hug_per_cm * step * dot(dir, fr.n).max(0.0);
            dir = normalise([0, 1, 2].map(|k| dir[k] + g * [0.0, -1.0, 0.0][k] - h * fr.n[k]));
            points.push(quantise(fr.to_local(p)));
        }
    }
    Ok(Groom {
        version: GROOM_VERSION,
        name: kind.id().into(),
        region: kind.region(),
        n_vertices: model.n_vertices(),
        n_faces: topo.n_faces(),
        points_per_strand: st.points,
        root_radius_cm: st.radius_cm.0,
        tip_radius_cm: st.radius_cm.1,
        root_face,
        root_uv,
        points,
    })
}

/// A card face and its corners' texture coordinates, in corner order.
type CardFace = (usize, [[f64; 2]; 4]);

/// One eyelash card: a quad strip, an axis-aligned rectangle in texture space.
struct Card {
    /// Its faces, with their corners' texture coordinates in corner order.
    faces: Vec<CardFace>,
    u: (f64, f64),
    /// V of the root edge and of the tip edge.
    v_root: f64,
    v_tip: f64,
    /// Pick weight: root-edge length (cm), halved on the lower lid.
    weight: f64,
}

/// `(u, v)` with `Σ w_i(u, v)·c_i = p` for the bilinear weights of a quad with corners `c`
/// (Newton's method), or `None` when `p` is outside the quad.
fn inverse_bilinear(c: &[[f64; 2]; 4], p: [f64; 2]) -> Option<[f64; 2]> {
    let (mut u, mut v) = (0.5, 0.5);
    for _ in 0..20 {
        let w = [(1.0 - u) * (1.0 - v), u * (1.0 - v), u * v, (1.0 - u) * v];
        let du = [-(1.0 - v), 1.0 - v, v, -v];
        let dv = [-(1.0 - u), -u, u, 1.0 - u];
        let mut q = [0.0; 2];
        let mut j = [[0.0; 2]; 2];
        for i in 0..4 {
            for k in 0..2 {
                q[k] += w[i] * c[i][k];
                j[k][0] += du[i] * c[i][k];
                j[k][1] += dv[i] * c[i][k];
            }
        }
        let r = [p[0] - q[0], p[1] - q[1]];
        let det = j[0][0] * j[1][1] - j[0][1] * j[1][0];
        if det.abs() < 1e-300 {
            return None;
        }
        u += (r[0] * j[1][1] - r[1] * j[0][1]) / det;
        v += (j[0][0] * r[1] - j[1][0] * r[0]) / det;
    }
    let tol = 1e-6;
    ((-tol..=1.0 + tol).contains(&u) && (-tol..=1.0 + tol).contains(&v))
        .then(|| [u.clamp(0.0, 1.0), v.clamp(0.0, 1.0)])
}

fn bilinear(x: &[[f64; 3]], face: &[u32], [u, v]: [f64; 2]) -> [f64; 3] {
    let w = [(1.0 - u) * (1.0 - v), u * (1.0 - v), u * v, (1.0 - u) * v];
    let mut p = [0.0; 3];
    for (&vi, wi) in face.iter().zip(w) {
        for k in 0..3 {
            p[k] += wi * x[vi as usize][k];
        }
    }
    p
}

impl Card {
    /// The face and its `(u, v)` at texture point `uv`, and the template point there.
    fn at(
        &self,
        x: &[[f64; 3]],
        topo: &Topology,
        uv: [f64; 2],
    ) -> Option<(usize, [f64; 2], [f64; 3])> {
        self.faces.iter().find_map(|(f, c)| {
            let fuv = inverse_bilinear(c, uv)?;
            Some((*f, fuv, bilinear(x, topo.face(*f), fuv)))
        })
    }
}

/// The eyelash cards of the model (see the module docs).
fn eyelash_cards(model: &FaceModel) -> Result<Vec<Card>, String> {
    let topo = &model.topology;
    let x = &model.template;
    if topo.face_uvs.len() != topo.n_corners() {
        return Err("the model has no texture coordinates: the eyelash groom follows ICT's eyelash cards in texture space".into());
    }
    let mut cards = Vec::new();
    for (lashes, eyeball) in [("eyelashes_l", "eyeball_l"), ("eyelashes_r", "eyeball_r")] {
        let (r, e) = (region(model, lashes)?, region(model, eyeball)?);
        let mut centre = [0.0; 3];
        for v in e.first..=e.last {
            for k in 0..3 {
                centre[k] += x[v as usize][k] / f64::from(e.last - e.first + 1);
            }
        }
        let faces: Vec<usize> = (0..topo.n_faces())
            .filter(|&f| {
                let c = topo.face(f);
                c.len() == 4 && (r.first..=r.last).contains(&c[0])
            })
            .collect();
        // Cards = connected components (union-find over vertices).
        let mut parent: Vec<u32> = (r.first..=r.last).collect();
        fn root(parent: &mut [u32], base: u32, v: u32) -> u32 {
            let mut i = v;
            while parent[(i - base) as usize] != i {
                let p = parent[(i - base) as usize];
                parent[(i - base) as usize] = parent[(p - base) as usize];
                i = p;
            }
            i
        }
        for &f in &faces {
            let c = topo.face(f);
            if c.iter().any(|v| !(r.first..=r.last).contains(v)) {
                return Err(format!("{lashes}: face {f} leaves the region"));
            }
            let a = root(&mut parent, r.first, c[0]);
            for &v in &c[1..] {
                let b = root(&mut parent, r.first, v);
                parent[(b - r.first) as usize] = a;
            }
        }
        let mut by_root: std::collections::BTreeMap<u32, Vec<CardFace>> = Default::default();
        for &f in &faces {
            let o = topo.face_offsets[f];
            let uv = [0, 1, 2, 3].map(|k| topo.uvs[topo.face_uvs[o + k] as usize]);
            let key = root(&mut parent, r.first, topo.face(f)[0]);
            by_root.entry(key).or_default().push((f, uv));
        }
        for faces in by_root.into_values() {
            let all = || faces.iter().flat_map(|(_, c)| c.iter());
            let u = all().fold((f64::INFINITY, f64::NEG_INFINITY), |a, c| {
                (a.0.min(c[0]), a.1.max(c[0]))
            });
            let v = all().fold((f64::INFINITY, f64::NEG_INFINITY), |a, c| {
                (a.0.min(c[1]), a.1.max(c[1]))
            });
            let tol = 1e-3 * (v.1 - v.0);
            // The rows at each V extreme: (U, point) pairs, and their mean distance to the
            // eyeball centre.
            let row = |vv: f64| {
                let mut pts: Vec<(f64, [f64; 3])> = Vec::new();
                for (f, c) in &faces {
                    for (k, uv) in c.iter().enumerate() {
                        if (uv[1] - vv).abs() < tol {
                            pts.push((uv[0], x[topo.face(*f)[k] as usize]));
                        }
                    }
                }
                pts.sort_by(|a, b| a.0.total_cmp(&b.0));
                pts.dedup_by(|a, b| (a.0 - b.0).abs() < 1e-9);
                let d = pts
                    .iter()
                    .map(|(_, p)| dot(sub(*p, centre), sub(*p, centre)).sqrt())
                    .sum::<f64>()
                    / pts.len().max(1) as f64;
                (pts, d)
            };
            let ((lo_row, d_lo), (hi_row, d_hi)) = (row(v.0), row(v.1));
            let (root_row, v_root, v_tip) = if d_lo <= d_hi {
                (lo_row, v.0, v.1)
            } else {
                (hi_row, v.1, v.0)
            };
            let length: f64 = root_row
                .windows(2)
                .map(|w| dot(sub(w[1].1, w[0].1), sub(w[1].1, w[0].1)).sqrt())
                .sum();
            let mean_y =
                root_row.iter().map(|(_, p)| p[1]).sum::<f64>() / root_row.len().max(1) as f64;
            let upper = mean_y > centre[1];
            cards.push(Card {
                faces,
                u,
                v_root,
                v_tip,
                weight: if upper { length } else { 0.5 * length },
            });
        }
    }
    if cards.is_empty() || cards.iter().all(|c| c.weight <= 0.0) {
        return Err("no eyelash cards found".into());
    }
    Ok(cards)
}

/// The eyelash groom (see the module docs).
fn eyelashes(model: &FaceModel, n_strands: usize, seed: u64) -> Result<Groom, String> {
    let kind = StarterGroom::Eyelashes;
    let cards = eyelash_cards(model)?;
    let x = &model.template;
    let topo: &Topology = &model.topology;
    let normals = facefit_mesh::normals::vertex_normals(x, topo);
    let mut cumulative = Vec::with_capacity(cards.len());
    let mut total = 0.0;
    for c in &cards {
        total += c.weight;
        cumulative.push(total);
    }
    let st = style(kind);
    let mut rng = Rng(seed ^ 0x005E_ED0F_6A00_u64.wrapping_mul(kind as u64 + 1));
    let mut root_face = Vec::with_capacity(n_strands);
    let mut root_uv = Vec::with_capacity(n_strands);
    let mut points = Vec::with_capacity(n_strands * st.points);
    let mut tries = 0usize;
    while root_face.len() < n_strands {
        tries += 1;
        if tries > 100 * n_strands.max(1) {
            return Err("eyelash cards: strand points fall outside the cards".into());
        }
        let r = rng.uniform() * total;
        let card = &cards[cumulative.partition_point(|&c| c < r).min(cards.len() - 1)];
        let s = 0.02 + 0.96 * rng.uniform();
        let edge = (2.0 * s - 1.0).powi(2);
        let length = rng.range((0.7, 1.0)) * (1.0 - 0.3 * edge);
        let width = card.u.1 - card.u.0;
        let splay = width * rng.range((-0.012, 0.012));
        let u0 = card.u.0 + width * s;
        let at = |t: f64| {
            let u = (u0 + splay * t * t).clamp(card.u.0, card.u.1);
            card.at(
                x,
                topo,
                [u, card.v_root + (card.v_tip - card.v_root) * length * t],
            )
        };
        let Some((f, uv, _)) = at(0.0) else { continue };
        let fr = frame(x, &normals, topo, f, uv);
        let strand: Option<Vec<[f32; 3]>> = (0..st.points)
            .map(|i| {
                at(i as f64 / (st.points - 1) as f64).map(|(_, _, p)| quantise(fr.to_local(p)))
            })
            .collect();
        let Some(strand) = strand else { continue };
        root_face.push(f as u32);
        root_uv.push([uv[0] as f32, uv[1] as f32]);
        points.extend(strand);
    }
    Ok(Groom {
        version: GROOM_VERSION,
        name: kind.id().into(),
        region: kind.region(),
        n_vertices: model.n_vertices(),
        n_faces: topo.n_faces(),
        points_per_strand: st.points,
        root_radius_cm: st.radius_cm.0,
        tip_radius_cm: st.radius_cm.1,
        root_face,
        root_uv,
        points,
    })
}

/// Rounds to 1e-4 cm so files stay small (1 µm, far below a render's resolution).
fn quantise(p: [f64; 3]) -> [f32; 3] {
    p.map(|c| ((c * 1e4).round() / 1e4) as f32)
}
