//! Small pictures for people: an orthographic software rasteriser (z-buffer, Lambert
//! shading) that paints per-vertex colours on a mesh, seen from the front (+Z) and from
//! the side (+X), side by side in one PNG. Used for the skin-weight picture of
//! `import-ict`, `pose --picture` and the error heatmaps of training reports (whose titles and
//! colour bar come from [`crate::plot`]).

use facefit_mesh::Topology;
use image::{Rgb, RgbImage};

/// A view direction: the camera looks along −`axis` at the mesh.
#[derive(Clone, Copy, Debug)]
pub enum View {
    /// Camera on +Z facing the face: image right = model +X (the model's left, as in a
    /// photograph of a person), image up = +Y.
    Front,
    /// Camera on +X (the model's left side): image right = −Z, so the face looks left.
    Side,
}

/// Renders `views` of the mesh side by side, each `size × size` pixels, on a white
/// background. `colours` are linear RGB in [0, 1] per vertex.
pub fn render(
    positions: &[[f64; 3]],
    topology: &Topology,
    colours: &[[f64; 3]],
    views: &[View],
    size: u32,
) -> RgbImage {
    let mut img = RgbImage::from_pixel(size * views.len() as u32, size, Rgb([255, 255, 255]));
    for (k, view) in views.iter().enumerate() {
        draw(
            &mut img,
            k as u32 * size,
            positions,
            topology,
            colours,
            *view,
            size,
        );
    }
    img
}

fn project(p: [f64; 3], view: View) -> [f64; 3] {
    // Returns (image x, image y up, depth towards the camera).
    match view {
        View::Front => [p[0], p[1], p[2]],
        View::Side => [-p[2], p[1], p[0]],
    }
}

fn draw(
    img: &mut RgbImage,
    x0: u32,
    positions: &[[f64; 3]],
    t: &Topology,
    colours: &[[f64; 3]],
    view: View,
    size: u32,
) {
    let q: Vec<[f64; 3]> = positions.iter().map(|&p| project(p, view)).collect();
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in &q {
        for c in 0..2 {
            lo[c] = lo[c].min(p[c]);
            hi[c] = hi[c].max(p[c]);
        }
    }
    let extent = (hi[0] - lo[0]).max(hi[1] - lo[1]).max(1e-9);
    let scale = 0.92 * size as f64 / extent;
    let centre = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
    let to_px = |p: [f64; 3]| {
        [
            size as f64 / 2.0 + (p[0] - centre[0]) * scale,
            size as f64 / 2.0 - (p[1] - centre[1]) * scale,
            p[2],
        ]
    };
    let s = size as usize;
    let mut zbuf = vec![f64::NEG_INFINITY; s * s];
    let light = normalise([0.3, 0.4, 1.0]);
    for f in t.faces() {
        for k in 1..f.len() - 1 {
            let tri = [f[0] as usize, f[k] as usize, f[k + 1] as usize];
            let [a, b, c] = tri.map(|i| to_px(q[i]));
            let n = normalise(cross(sub(q[tri[1]], q[tri[0]]), sub(q[tri[2]], q[tri[0]])));
            // Two-sided Lambert shading with an ambient floor.
            let shade = 0.35 + 0.65 * dot(n, light).abs();
            let area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
            if area.abs() < 1e-12 {
                continue;
            }
            let xmin = a[0].min(b[0]).min(c[0]).floor().max(0.0) as usize;
            let xmax = (a[0].max(b[0]).max(c[0]).ceil() as usize).min(s - 1);
            let ymin = a[1].min(b[1]).min(c[1]).floor().max(0.0) as usize;
            let ymax = (a[1].max(b[1]).max(c[1]).ceil() as usize).min(s - 1);
            for y in ymin..=ymax {
                for x in xmin..=xmax {
                    let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
                    let w0 = ((b[0] - px) * (c[1] - py) - (b[1] - py) * (c[0] - px)) / area;
                    let w1 = ((c[0] - px) * (a[1] - py) - (c[1] - py) * (a[0] - px)) / area;
                    let w2 = 1.0 - w0 - w1;
                    if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                        continue;
                    }
                    let z = w0 * a[2] + w1 * b[2] + w2 * c[2];
                    if z <= zbuf[y * s + x] {
                        continue;
                    }
                    zbuf[y * s + x] = z;
                    let col: [f64; 3] = std::array::from_fn(|ch| {
                        w0 * colours[tri[0]][ch]
                            + w1 * colours[tri[1]][ch]
                            + w2 * colours[tri[2]][ch]
                    });
                    img.put_pixel(x0 + x as u32, y as u32, to_srgb8(col.map(|c| c * shade)));
                }
            }
        }
    }
}

/// Encodes a linear RGB colour (components in [0, 1], clamped) as 8-bit display values with
/// gamma 1/2.2, as the mesh views are written; colour bars use it too, so that their colours
/// match the unshaded colours of the mesh.
pub fn to_srgb8(linear: [f64; 3]) -> Rgb<u8> {
    Rgb(linear.map(|c| (255.0 * c.clamp(0.0, 1.0).powf(1.0 / 2.2)) as u8))
}

/// A perceptual heat colour map (dark blue → cyan → yellow → red) for `t` in [0, 1].
pub fn heat(t: f64) -> [f64; 3] {
    let t = t.clamp(0.0, 1.0);
    let stops = [
        [0.05, 0.05, 0.4],
        [0.0, 0.6, 0.9],
        [0.95, 0.9, 0.1],
        [0.85, 0.05, 0.05],
    ];
    let x = t * 3.0;
    let i = (x.floor() as usize).min(2);
    let f = x - i as f64;
    std::array::from_fn(|c| stops[i][c] * (1.0 - f) + stops[i + 1][c] * f)
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn normalise(a: [f64; 3]) -> [f64; 3] {
    let n = dot(a, a).sqrt().max(1e-300);
    a.map(|x| x / n)
}

/// `Ok` if `path` names a PNG file (`.png`, any letter case), which is what
/// [`save_png`] writes, in a folder that exists, and is not itself a folder
/// ([`crate::check_output`]); `flag` names the argument in the error. Every command that
/// writes a picture checks it so before the work whose picture it is.
pub fn check_png_path(path: &std::path::Path, flag: &str) -> anyhow::Result<()> {
    let png = path
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("png"));
    if !png {
        anyhow::bail!(
            "{flag} {}: pictures are written as PNG; name the file .png",
            path.display()
        );
    }
    crate::check_output(path, flag)
}

/// Writes a PNG atomically (temporary file in the same folder, then rename).
pub fn save_png(img: &RgbImage, path: &std::path::Path) -> anyhow::Result<()> {
    facefit_mesh::write_atomic(path, |w| {
        img.write_to(w, image::ImageFormat::Png)
            .map_err(std::io::Error::other)
    })?;
    Ok(())
}

/// Encodes a PNG into a temporary file beside `path` ([`facefit_mesh::stage`]), in place
/// once committed: for a picture that must not replace an older one unless the command's
/// other outputs are written too.
pub fn stage_png(img: &RgbImage, path: &std::path::Path) -> anyhow::Result<facefit_mesh::Staged> {
    Ok(facefit_mesh::stage(path, |w| {
        img.write_to(w, image::ImageFormat::Png)
            .map_err(std::io::Error::other)
    })?)
}
