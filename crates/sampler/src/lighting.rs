//! Illumination as a network can regress it: an HDR panorama, mapped onto the sky exactly
//! as the renderer's world shader maps it, projected onto the nine real spherical
//! harmonics of order `l ≤ 2` per RGB channel (27 numbers: what Lambertian shading sees of
//! it; for the eight shared skies the irradiance they give is within 0.6–5.3% RMS of the
//! exact one, worst 1.7–14% of the brightest, the studio's small lamps the hardest).
//!
//! Directions are unit vectors in the model frame (x towards the subject's left, y up,
//! z out of the face; Blender's `(x, −z, y)`) or in a frame given by a rotation from it,
//! such as the camera's. The panorama is equirectangular, rows top to bottom, linear
//! radiance. A scene's `rotation_rad` θ turns the lookup as Blender's Mapping node does
//! (`d' = R_z(θ)·d` in Blender axes), so the panorama turns by `−θ` about the vertical:
//! a model direction `m` reads the panorama at
//! `u = ½ − atan2(d'_y, d'_x)/2π` (left to right) and `v = ½ + asin(d'_z)/π` (bottom to
//! top), `d' = R_z(θ)·(m_x, −m_z, m_y)`, which renders of known panoramas confirm.
//!
//! The basis, over a frame's `(x, y, z)`: `Y₀₀ = ½√(1/π)`; `Y₁₋₁, Y₁₀, Y₁₁ = √(3/4π)·(y, z,
//! x)`; `Y₂₋₂ = ½√(15/π)·xy`, `Y₂₋₁ = ½√(15/π)·yz`, `Y₂₀ = ¼√(5/π)·(3z² − 1)`,
//! `Y₂₁ = ½√(15/π)·xz`, `Y₂₂ = ¼√(15/π)·(x² − y²)`; coefficients `L_lm = ∫ L(ω) Y_lm(ω) dω`
//! (radiance × steradians), in that order, of the panorama as a piecewise-constant sky
//! (each pixel constant over its patch of the sphere), integrated exactly at any
//! resolution ([`Panorama::project_sh2`]).

use crate::{Result, SamplerError};

/// An equirectangular panorama of linear RGB radiance, `[height][width]`, rows top to
/// bottom (the image's own order).
#[derive(Clone, Debug, PartialEq)]
pub struct Panorama {
    width: usize,
    height: usize,
    rgb: Vec<[f32; 3]>,
}

/// How negative a panorama's value may be, as a fraction of its brightest value, before
/// [`Panorama::new`] refuses it: lossy compression leaves real panoramas slightly negative
/// here and there (2e-6 of the brightest in the shared EXRs); more is not a sky.
pub const NEGATIVE_RADIANCE_TOLERANCE: f32 = 0.01;

/// Nine RGB coefficients of the order-2 real spherical harmonics, in the basis order of the
/// module's docs.
pub type Sh2 = [[f64; 3]; 9];

impl Panorama {
    /// A panorama of `width × height` pixels, `rgb` row by row from the top.
    ///
    /// # Errors
    /// [`SamplerError::Invalid`] (field `panorama`) for an empty image, a pixel count that
    /// is not `width · height`, a value that is infinite or NaN, or a negative value
    /// beyond [`NEGATIVE_RADIANCE_TOLERANCE`] of the brightest value (radiance is light,
    /// never negative; a sky of negative values would light a face with a negative
    /// amount of it). Slightly negative values, which real panoramas hold after lossy
    /// compression (down to −0.0022 in the shared EXRs, 2e-6 of their brightest pixels),
    /// are kept: the renderer uses them as they are.
    pub fn new(width: usize, height: usize, rgb: Vec<[f32; 3]>) -> Result<Self> {
        let bad = |m: String| SamplerError::invalid("panorama", m);
        if width == 0 || height == 0 {
            return Err(bad(format!("{width} × {height} pixels: empty")));
        }
        if rgb.len() != width * height {
            return Err(bad(format!("{} pixels for {width} × {height}", rgb.len())));
        }
        if let Some(k) = rgb.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
            return Err(bad(format!(
                "pixel {} of row {} is {:?}: radiance must be finite",
                k % width,
                k / width,
                rgb[k]
            )));
        }
        let brightest = rgb.iter().flatten().fold(0.0f32, |m, &c| m.max(c));
        let floor = -f64::from(NEGATIVE_RADIANCE_TOLERANCE) * f64::from(brightest);
        if let Some(k) = rgb
            .iter()
            .position(|p| p.iter().any(|&c| f64::from(c) < floor))
        {
            return Err(bad(format!(
                "pixel {} of row {} is {:?}: negative radiance; expected values ≥ 0 (slightly \
                 negative ones, down to {} of the brightest value, {brightest}, are kept as \
                 compression noise)",
                k % width,
                k / width,
                rgb[k],
                -NEGATIVE_RADIANCE_TOLERANCE,
            )));
        }
        Ok(Panorama { width, height, rgb })
    }

    /// Width in pixels (the full turn about the vertical).
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height in pixels (zenith to nadir).
    pub fn height(&self) -> usize {
        self.height
    }

    /// The panorama box-filtered by the largest whole factor that divides both its sides
    /// and leaves it at least `min_width` wide (itself if there is none but 1). Each output
    /// pixel is the mean of its block weighted by its pixels' exact solid angles, and every
    /// pixel falls in a block, so the sky's integral (the constant term) is kept up to
    /// rounding and the other coefficients change only by what the box filter smooths.
    pub fn downsampled(&self, min_width: usize) -> Panorama {
        let most = (self.width / min_width.max(1)).max(1);
        let f = (1..=most)
            .rev()
            .find(|f| self.width.is_multiple_of(*f) && self.height.is_multiple_of(*f))
            .unwrap_or(1);
        if f == 1 {
            return self.clone();
        }
        let (w, h) = (self.width / f, self.height / f);
        let mut rgb = vec![[0.0f32; 3]; w * h];
        for (j, row) in rgb.chunks_mut(w).enumerate() {
            for (i, out) in row.iter_mut().enumerate() {
                let (mut sum, mut weight) = ([0.0f64; 3], 0.0f64);
                for jj in j * f..(j + 1) * f {
                    let c = self.row_band(jj);
                    for ii in i * f..(i + 1) * f {
                        let p = self.rgb[jj * self.width + ii];
                        for k in 0..3 {
                            sum[k] += c * f64::from(p[k]);
                        }
                        weight += c;
                    }
                }
                *out = sum.map(|s| (s / weight.max(f64::MIN_POSITIVE)) as f32);
            }
        }
        Panorama {
            width: w,
            height: h,
            rgb,
        }
    }

    /// Elevation of row `j`'s centre above the horizon, radians.
    fn row_elevation(&self, j: usize) -> f64 {
        std::f64::consts::PI * (0.5 - (j as f64 + 0.5) / self.height as f64)
    }

    /// Row `j`'s solid angle per radian of azimuth, `cos θ₀ − cos θ₁` over its polar
    /// angles `θ₀ = πj/H`, `θ₁ = π(j+1)/H`.
    fn row_band(&self, j: usize) -> f64 {
        let theta = |j: usize| std::f64::consts::PI * j as f64 / self.height as f64;
        theta(j).cos() - theta(j + 1).cos()
    }

    /// The radiance the sky shows along model direction `m` (need not be unit) with the
    /// panorama turned by `rotation_rad`, bilinear between pixel centres (wrapping across
    /// the seam, clamped at the poles).
    pub fn radiance(&self, m: [f64; 3], rotation_rad: f64) -> [f64; 3] {
        use std::f64::consts::PI;
        let b = [m[0], -m[2], m[1]];
        let (s, c) = rotation_rad.sin_cos();
        let d = [c * b[0] - s * b[1], s * b[0] + c * b[1], b[2]];
        let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let u = 0.5 - d[1].atan2(d[0]) / (2.0 * PI);
        let v = 0.5 + (d[2] / len).clamp(-1.0, 1.0).asin() / PI;
        let x = u * self.width as f64 - 0.5;
        let y = ((1.0 - v) * self.height as f64 - 0.5).clamp(0.0, (self.height - 1) as f64);
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = (x - x0, y - y0);
        let col = |i: f64| (i as i64).rem_euclid(self.width as i64) as usize;
        let row = |j: f64| (j as usize).min(self.height - 1);
        let at = |i: f64, j: f64| self.rgb[row(j) * self.width + col(i)];
        let (p00, p10, p01, p11) = (
            at(x0, y0),
            at(x0 + 1.0, y0),
            at(x0, y0 + 1.0),
            at(x0 + 1.0, y0 + 1.0),
        );
        std::array::from_fn(|k| {
            let top = f64::from(p00[k]) * (1.0 - fx) + f64::from(p10[k]) * fx;
            let bottom = f64::from(p01[k]) * (1.0 - fx) + f64::from(p11[k]) * fx;
            top * (1.0 - fy) + bottom * fy
        })
    }

    /// Every pixel as the sky shows it with the panorama turned by `rotation_rad`: its
    /// centre's model direction (unit), its radiance and its solid angle
    /// `(2π/W)(cos θ₀ − cos θ₁)` (the exact area of its patch between polar angles
    /// `θ₀ = πj/H` and `θ₁ = π(j+1)/H`), row by row from the top.
    pub fn texels(
        &self,
        rotation_rad: f64,
    ) -> impl Iterator<Item = ([f64; 3], [f32; 3], f64)> + '_ {
        use std::f64::consts::PI;
        let to_model = lookup_to_model(rotation_rad);
        let d_az = 2.0 * PI / self.width as f64;
        (0..self.height).flat_map(move |j| {
            let (sin_el, cos_el) = self.row_elevation(j).sin_cos();
            let band = self.row_band(j);
            (0..self.width).map(move |i| {
                // The lookup direction d' of this pixel, back through the rotation to
                // Blender's world axes, then to the model's.
                let az = PI * (1.0 - 2.0 * (i as f64 + 0.5) / self.width as f64);
                let (sin_az, cos_az) = az.sin_cos();
                let d = [cos_el * cos_az, cos_el * sin_az, sin_el];
                (
                    mat_vec(&to_model, d),
                    self.rgb[j * self.width + i],
                    d_az * band,
                )
            })
        })
    }

    /// The order-2 coefficients of the sky (the panorama turned by `rotation_rad`, scaled by
    /// `intensity`) in the frame `x_frame = frame · x_model` (rows of `frame` are the frame's
    /// axes in model coordinates; the identity for the model frame, a camera's
    /// world-to-camera rotation for the camera frame).
    ///
    /// Exact for the panorama as a piecewise-constant sky, each pixel constant over its
    /// patch of the sphere (a band of polar angle `[πj/H, π(j+1)/H]` and of azimuth
    /// `2π/W` wide): the basis is a polynomial of degree ≤ 2 in the direction, so each
    /// coefficient is a combination of the sky's integrals of `1`, `d` and `d dᵀ` over
    /// the lookup directions `d` ([`Panorama::moments`]), and those have closed forms on
    /// each patch. A uniform sky of radiance `c` gives `2√π·c` and zeros at any size, up
    /// to rounding.
    pub fn project_sh2(&self, rotation_rad: f64, intensity: f64, frame: [[f64; 3]; 3]) -> Sh2 {
        self.moments().project_sh2(rotation_rad, intensity, frame)
    }

    /// The sky's integrals that its coefficients at any turn, intensity and frame are made
    /// of ([`SkyMoments::project_sh2`]), once per panorama.
    pub fn moments(&self) -> SkyMoments {
        SkyMoments {
            channels: self.lookup_moments(),
            largest_radiance: self.largest_radiance(),
        }
    }

    /// Per RGB channel, the integrals `∫ L dω`, `∫ L d dω` and `∫ L d dᵀ dω` of the
    /// piecewise-constant sky over the lookup directions `d = (sin θ cos φ, sin θ sin φ,
    /// cos θ)` (Blender's world axes after the turn; `θ` from the zenith, `φ` the azimuth
    /// `atan2(d_y, d_x)`), in closed form on each pixel's patch: a polar band factor times
    /// an azimuth factor.
    fn lookup_moments(&self) -> [Moments; 3] {
        use std::f64::consts::PI;
        let theta = |j: usize| PI * j as f64 / self.height as f64;
        let phi = |i: usize| PI * (1.0 - 2.0 * i as f64 / self.width as f64);
        let d_phi = 2.0 * PI / self.width as f64;
        // Azimuth factors of column i, over φ ∈ [φ(i+1), φ(i)]: ∫1, ∫cos, ∫sin, ∫cos²,
        // ∫sin², ∫cos·sin.
        let columns: Vec<[f64; 6]> = (0..self.width)
            .map(|i| {
                let (s1, c1) = phi(i).sin_cos();
                let (s0, c0) = phi(i + 1).sin_cos();
                let half_sin_2 = 0.5 * (s1 * c1 - s0 * c0);
                [
                    d_phi,
                    s1 - s0,
                    c0 - c1,
                    0.5 * d_phi + half_sin_2,
                    0.5 * d_phi - half_sin_2,
                    0.5 * (s1 * s1 - s0 * s0),
                ]
            })
            .collect();
        let mut out = [Moments::default(); 3];
        for j in 0..self.height {
            // Polar factors of row j, over θ ∈ [θ(j), θ(j+1)] with dω = sin θ dθ dφ:
            // ∫sin θ, ∫sin²θ, ∫cos θ sin θ, ∫sin³θ, ∫cos θ sin²θ, ∫cos²θ sin θ.
            let (t0, t1) = (theta(j), theta(j + 1));
            let (s0, c0) = t0.sin_cos();
            let (s1, c1) = t1.sin_cos();
            let band = c0 - c1;
            let cubes = (c0 * c0 * c0 - c1 * c1 * c1) / 3.0;
            let z = [
                band,
                0.5 * (t1 - t0) - 0.5 * (s1 * c1 - s0 * c0),
                0.5 * (s1 * s1 - s0 * s0),
                band - cubes,
                (s1 * s1 * s1 - s0 * s0 * s0) / 3.0,
                cubes,
            ];
            // The row's radiance against each azimuth factor.
            let mut row = [[0.0f64; 6]; 3];
            for (p, col) in self.rgb[j * self.width..(j + 1) * self.width]
                .iter()
                .zip(&columns)
            {
                for (k, r) in row.iter_mut().enumerate() {
                    let l = f64::from(p[k]);
                    for (r, c) in r.iter_mut().zip(col) {
                        *r += l * c;
                    }
                }
            }
            for (m, r) in out.iter_mut().zip(&row) {
                m.zeroth += z[0] * r[0];
                m.first[0] += z[1] * r[1];
                m.first[1] += z[1] * r[2];
                m.first[2] += z[2] * r[0];
                let xx = z[3] * r[3];
                let yy = z[3] * r[4];
                let xy = z[3] * r[5];
                let xz = z[4] * r[1];
                let yz = z[4] * r[2];
                let zz = z[5] * r[0];
                for (e, v) in [
                    ((0, 0), xx),
                    ((1, 1), yy),
                    ((2, 2), zz),
                    ((0, 1), xy),
                    ((0, 2), xz),
                    ((1, 2), yz),
                ] {
                    m.second[e.0][e.1] += v;
                    if e.0 != e.1 {
                        m.second[e.1][e.0] += v;
                    }
                }
            }
        }
        out
    }

    /// The largest magnitude of any pixel's radiance (0 for an all-black panorama).
    pub fn largest_radiance(&self) -> f64 {
        self.rgb
            .iter()
            .flatten()
            .fold(0.0f64, |m, c| m.max(f64::from(c.abs())))
    }

    /// The exact irradiance `∫ L(ω) max(0, n·ω) dω` at unit model normal `n` of the sky
    /// (turned by `rotation_rad`, scaled by `intensity`), summed over every pixel: what
    /// [`irradiance`] approximates from the nine coefficients.
    pub fn irradiance_exact(&self, rotation_rad: f64, intensity: f64, n: [f64; 3]) -> [f64; 3] {
        let texels: Vec<_> = self.texels(rotation_rad).collect();
        irradiance_of_texels(&texels, intensity, n)
    }
}

/// What a panorama's order-2 coefficients are made of, per RGB channel: the sky's integrals
/// `∫ L dω`, `∫ L d dω`, `∫ L d dᵀ dω` over the lookup directions `d` (Blender's world axes
/// after the turn), which neither the turn nor the frame changes; with the panorama's
/// largest radiance. A few hundred bytes that stand for the whole panorama's lighting.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SkyMoments {
    channels: [Moments; 3],
    largest_radiance: f64,
}

impl SkyMoments {
    /// The coefficients [`Panorama::project_sh2`] gives for the panorama these are of.
    pub fn project_sh2(&self, rotation_rad: f64, intensity: f64, frame: [[f64; 3]; 3]) -> Sh2 {
        // Frame coordinates of a lookup direction: x = A·d.
        let a = mat_mul(&frame, &lookup_to_model(rotation_rad));
        let c0 = 0.5 * (1.0 / std::f64::consts::PI).sqrt();
        let c1 = (3.0 / (4.0 * std::f64::consts::PI)).sqrt();
        let c2 = 0.5 * (15.0 / std::f64::consts::PI).sqrt();
        let c20 = 0.25 * (5.0 / std::f64::consts::PI).sqrt();
        let c22 = 0.25 * (15.0 / std::f64::consts::PI).sqrt();
        let mut out = [[0.0f64; 3]; 9];
        for (k, m) in self.channels.iter().enumerate() {
            // ∫ L x dω = A·∫ L d dω and ∫ L x xᵀ dω = A·(∫ L d dᵀ dω)·Aᵀ.
            let m1 = mat_vec(&a, m.first);
            let m2 = mat_mul(&mat_mul(&a, &m.second), &transpose(&a));
            let y = [
                c0 * m.zeroth,
                c1 * m1[1],
                c1 * m1[2],
                c1 * m1[0],
                c2 * m2[0][1],
                c2 * m2[1][2],
                c20 * (3.0 * m2[2][2] - m.zeroth),
                c2 * m2[0][2],
                c22 * (m2[0][0] - m2[1][1]),
            ];
            for (o, v) in out.iter_mut().zip(y) {
                o[k] = intensity * v;
            }
        }
        out
    }

    /// The largest magnitude of any pixel's radiance ([`Panorama::largest_radiance`]).
    pub fn largest_radiance(&self) -> f64 {
        self.largest_radiance
    }
}

/// [`Panorama::irradiance_exact`] from texels collected once from [`Panorama::texels`], for
/// callers that light many normals with one sky.
pub fn irradiance_of_texels(
    texels: &[([f64; 3], [f32; 3], f64)],
    intensity: f64,
    n: [f64; 3],
) -> [f64; 3] {
    let mut e = [0.0f64; 3];
    for (m, p, solid_angle) in texels {
        let cos = m[0] * n[0] + m[1] * n[1] + m[2] * n[2];
        if cos > 0.0 {
            for k in 0..3 {
                e[k] += intensity * solid_angle * cos * f64::from(p[k]);
            }
        }
    }
    e
}

/// One channel's integrals of the sky over the lookup directions `d`: `∫ L dω`,
/// `∫ L d dω`, `∫ L d dᵀ dω`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Moments {
    zeroth: f64,
    first: [f64; 3],
    second: [[f64; 3]; 3],
}

/// The matrix taking a lookup direction `d'` (Blender's world axes turned by the scene's
/// `R_z(θ)`) to the model direction it is seen along: `m = P·R_z(θ)ᵀ·d'`, where `P` takes
/// Blender's `(x, y, z)` to the model's `(x, z, −y)`.
fn lookup_to_model(rotation_rad: f64) -> [[f64; 3]; 3] {
    let (s, c) = rotation_rad.sin_cos();
    // R_z(θ)ᵀ·d' = (c·d₀ + s·d₁, −s·d₀ + c·d₁, d₂); then m = (b₀, b₂, −b₁).
    [[c, s, 0.0], [0.0, 0.0, 1.0], [s, -c, 0.0]]
}

fn mat_mul(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    std::array::from_fn(|r| std::array::from_fn(|c| (0..3).map(|k| a[r][k] * b[k][c]).sum()))
}

fn transpose(a: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    std::array::from_fn(|r| std::array::from_fn(|c| a[c][r]))
}

fn mat_vec(a: &[[f64; 3]; 3], x: [f64; 3]) -> [f64; 3] {
    std::array::from_fn(|r| a[r][0] * x[0] + a[r][1] * x[1] + a[r][2] * x[2])
}

/// The nine real spherical harmonics of order `l ≤ 2` at unit direction `d`, in the
/// module's order.
pub fn sh2_basis(d: [f64; 3]) -> [f64; 9] {
    use std::f64::consts::PI;
    let [x, y, z] = d;
    let c0 = 0.5 * (1.0 / PI).sqrt();
    let c1 = (3.0 / (4.0 * PI)).sqrt();
    let c2 = 0.5 * (15.0 / PI).sqrt();
    let c20 = 0.25 * (5.0 / PI).sqrt();
    let c22 = 0.25 * (15.0 / PI).sqrt();
    [
        c0,
        c1 * y,
        c1 * z,
        c1 * x,
        c2 * x * y,
        c2 * y * z,
        c20 * (3.0 * z * z - 1.0),
        c2 * x * z,
        c22 * (x * x - y * y),
    ]
}

/// Irradiance `E(n) = ∫ L(ω) max(0, n·ω) dω` at unit normal `n` (in the coefficients'
/// frame) from order-2 coefficients: the clamped cosine's own coefficients are
/// `π, 2π/3, π/4` per order, so `E(n) = Σ Â_l L_lm Y_lm(n)`; for a smooth sky this is
/// within a few per cent of the exact integral ([`Panorama::irradiance_exact`]), less
/// close where small bright lights dominate.
pub fn irradiance(sh: &Sh2, n: [f64; 3]) -> [f64; 3] {
    use std::f64::consts::PI;
    let a = [
        PI,
        2.0 * PI / 3.0,
        2.0 * PI / 3.0,
        2.0 * PI / 3.0,
        PI / 4.0,
        PI / 4.0,
        PI / 4.0,
        PI / 4.0,
        PI / 4.0,
    ];
    let y = sh2_basis(n);
    std::array::from_fn(|k| (0..9).map(|i| a[i] * sh[i][k] * y[i]).sum())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    const IDENTITY: [[f64; 3]; 3] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

    /// A panorama whose pixels are `f` of their centre's model direction.
    fn panorama_of(w: usize, h: usize, f: impl Fn([f64; 3]) -> [f64; 3]) -> Panorama {
        let mut rgb = Vec::with_capacity(w * h);
        for j in 0..h {
            let el = PI * (0.5 - (j as f64 + 0.5) / h as f64);
            for i in 0..w {
                let az = PI * (1.0 - 2.0 * (i as f64 + 0.5) / w as f64);
                let b = [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()];
                rgb.push(f([b[0], b[2], -b[1]]).map(|x| x as f32));
            }
        }
        Panorama::new(w, h, rgb).unwrap()
    }

    fn rotation(axis: usize, angle: f64) -> [[f64; 3]; 3] {
        let (s, c) = angle.sin_cos();
        let (a, b) = ((axis + 1) % 3, (axis + 2) % 3);
        let mut r = IDENTITY;
        r[a][a] = c;
        r[a][b] = -s;
        r[b][a] = s;
        r[b][b] = c;
        r
    }

    /// Each basis function, painted as a panorama, projects onto itself alone: the basis is
    /// orthonormal and the pixels, each its centre's value, see it (1e-3 at 256 × 128).
    #[test]
    fn each_basis_function_projects_onto_itself() {
        for l in 0..9 {
            let p = panorama_of(256, 128, |m| {
                let y = sh2_basis(m)[l];
                [y + 1.0, 0.5 * y + 1.0, 1.0]
            });
            let sh = p.project_sh2(0.0, 1.0, IDENTITY);
            for (i, c) in sh.iter().enumerate() {
                let want = if i == l { 1.0 } else { 0.0 };
                // The constant 1 added to keep radiance ≥ 0 lands in Y₀₀ only, as
                // `∫ Y₀₀ dω = 2√π`.
                let offset = if i == 0 { 2.0 * PI.sqrt() } else { 0.0 };
                assert!(
                    (c[0] - offset - want).abs() < 1e-3,
                    "l {l} coefficient {i}: {c:?}"
                );
                assert!(
                    (c[1] - offset - 0.5 * want).abs() < 1e-3,
                    "l {l} coefficient {i}: {c:?}"
                );
            }
        }
    }

    /// A uniform sky of radiance `c` has `L₀₀ = 2√π·c` and nothing else, lights every
    /// normal with `π·c`, and reads `c` everywhere at any rotation.
    #[test]
    fn a_uniform_sky_is_its_constant_term() {
        let p = Panorama::new(128, 64, vec![[0.5, 1.0, 2.0]; 128 * 64]).unwrap();
        let sh = p.project_sh2(0.7, 3.0, rotation(0, 0.4));
        for k in 0..3 {
            let c = 3.0 * [0.5, 1.0, 2.0][k];
            assert!((sh[0][k] - 2.0 * PI.sqrt() * c).abs() < 1e-3 * c, "{sh:?}");
            for row in &sh[1..] {
                assert!(row[k].abs() < 1e-3 * c, "{sh:?}");
            }
            for n in [[0.0, 1.0, 0.0], [0.6, 0.0, -0.8], [0.0, 0.0, 1.0]] {
                let e = irradiance(&sh, n)[k];
                assert!((e - PI * c).abs() < 1e-3 * c, "{e}");
            }
        }
        let r = p.radiance([0.3, -0.2, 0.9], 2.0);
        assert!((r[2] - 2.0).abs() < 1e-6, "{r:?}");
    }

    /// A uniform sky projects exactly at any size, the coarsest included, for any turn and
    /// frame: `L₀₀ = 2√π·c` and every other coefficient 0, within 1e-12 of `L₀₀`. (The
    /// midpoint quadrature this replaced gave 5.5683 for `c = 1` at 1 × 2 pixels, 3.9374 at
    /// 2 × 4 and 3.5678 at 8 × 16, against 3.5449.)
    #[test]
    fn a_uniform_sky_projects_exactly_at_any_size() {
        let c = [0.5f32, 1.0, 2.0];
        for (h, w) in [(1, 2), (2, 4), (3, 6), (8, 16), (1, 1), (5, 7)] {
            let p = Panorama::new(w, h, vec![c; w * h]).unwrap();
            for (turn, frame) in [
                (0.0, IDENTITY),
                (0.7, rotation(0, 0.4)),
                (-2.1, mat_mul(&rotation(2, 1.1), &rotation(1, 0.3))),
            ] {
                let sh = p.project_sh2(turn, 3.0, frame);
                for k in 0..3 {
                    let want = 2.0 * PI.sqrt() * 3.0 * f64::from(c[k]);
                    assert!(
                        (sh[0][k] - want).abs() <= 1e-12 * want,
                        "{h} × {w}: {} vs {want}",
                        sh[0][k]
                    );
                    for (l, row) in sh.iter().enumerate().skip(1) {
                        assert!(row[k].abs() <= 1e-12 * want, "{h} × {w}: Y{l} {row:?}");
                    }
                }
            }
        }
    }

    /// The coefficients of a coarse panorama of random pixels, as a piecewise-constant sky,
    /// against a brute-force quadrature of that sky: 256 × 256 midpoint sub-samples per
    /// pixel in polar angle and azimuth (`dω = sin θ dθ dφ`), each sub-sample's model
    /// direction from the lookup turned back, its pixel found by the documented lookup
    /// (`u = ½ − atan2(d'_y, d'_x)/2π`, `v = ½ + asin(d'_z)/π`) and the basis taken in the
    /// frame. They agree within 2e-5 of the largest coefficient (the sub-samples' own
    /// error is about 1e-6).
    #[test]
    fn a_coarse_panorama_projects_as_its_piecewise_constant_sky() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let n = 256usize;
        for (h, w, turn) in [(2usize, 4usize, 0.0), (3, 6, 0.9), (4, 8, -2.4)] {
            let rgb: Vec<[f32; 3]> = (0..w * h)
                .map(|_| std::array::from_fn(|_| rng.random::<f32>()))
                .collect();
            let p = Panorama::new(w, h, rgb.clone()).unwrap();
            let frame = mat_mul(&rotation(0, 0.5), &rotation(2, -0.8));
            let got = p.project_sh2(turn, 1.0, frame);
            let mut want = [[0.0f64; 3]; 9];
            let (s, c) = f64::sin_cos(turn);
            let (d_theta, d_phi) = (PI / (h * n) as f64, 2.0 * PI / (w * n) as f64);
            for a in 0..h * n {
                let theta = (a as f64 + 0.5) * d_theta;
                for b in 0..w * n {
                    let phi = PI - (b as f64 + 0.5) * d_phi;
                    let d = [
                        theta.sin() * phi.cos(),
                        theta.sin() * phi.sin(),
                        theta.cos(),
                    ];
                    // d' = R_z(θ)·(m_x, −m_z, m_y), turned back.
                    let bl = [c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]];
                    let m = [bl[0], bl[2], -bl[1]];
                    // The documented lookup of m.
                    let bm = [m[0], -m[2], m[1]];
                    let dm = [c * bm[0] - s * bm[1], s * bm[0] + c * bm[1], bm[2]];
                    let u = 0.5 - dm[1].atan2(dm[0]) / (2.0 * PI);
                    let v = 0.5 + dm[2].clamp(-1.0, 1.0).asin() / PI;
                    let (i, j) = ((u * w as f64) as usize, ((1.0 - v) * h as f64) as usize);
                    assert_eq!((i, j), (b / n, a / n), "sub-sample ({b}, {a})");
                    let l = rgb[j * w + i];
                    let y = sh2_basis(mat_vec(&frame, m));
                    let weight = theta.sin() * d_theta * d_phi;
                    for (o, yl) in want.iter_mut().zip(y) {
                        for k in 0..3 {
                            o[k] += weight * yl * f64::from(l[k]);
                        }
                    }
                }
            }
            let scale = want.iter().flatten().fold(0.0f64, |m, x| m.max(x.abs()));
            for (l, (g, r)) in got.iter().zip(&want).enumerate() {
                for k in 0..3 {
                    assert!(
                        (g[k] - r[k]).abs() < 2e-5 * scale,
                        "{h} × {w}: Y{l} channel {k}: {} vs brute force {}",
                        g[k],
                        r[k]
                    );
                }
            }
        }
    }

    /// Irradiance from the nine coefficients against the integral of `L·max(0, n·ω)` over
    /// every pixel, for a sky with a bright patch: within 5% of the brightest irradiance.
    #[test]
    fn irradiance_agrees_with_the_cosine_integral() {
        let sun = [0.48, 0.6, 0.64];
        let p = panorama_of(256, 128, |m| {
            let c = m[0] * sun[0] + m[1] * sun[1] + m[2] * sun[2];
            let g = 0.2 + 4.0 * c.max(0.0).powi(8);
            [g, 0.5 * g, 0.2]
        });
        let sh = p.project_sh2(0.0, 1.0, IDENTITY);
        let (mut brute_max, mut worst) = (0.0f64, 0.0f64);
        for n in [
            sun,
            [0.0, 1.0, 0.0],
            [-0.48, -0.6, -0.64],
            [1.0, 0.0, 0.0],
            [0.0, 0.0, -1.0],
        ] {
            let exact = p.irradiance_exact(0.0, 1.0, n)[0];
            brute_max = brute_max.max(exact);
            worst = worst.max((irradiance(&sh, n)[0] - exact).abs());
        }
        assert!(worst < 0.05 * brute_max, "worst {worst} of {brute_max}");
        // A uniform sky of 1 lights every normal with π.
        let one = Panorama::new(128, 64, vec![[1.0; 3]; 128 * 64]).unwrap();
        let e = one.irradiance_exact(0.4, 1.0, [0.0, 0.0, 1.0]);
        assert!((e[1] - PI).abs() < 1e-3, "{e:?}");
    }

    /// Turning the sky by a whole number of pixels is shifting its columns; and the camera
    /// frame's coefficients are the model frame's evaluated at rotated directions, so a
    /// rotation about the vertical by θ equals the frame rotation by −θ about y.
    #[test]
    fn rotations_of_the_sky_and_of_the_frame_agree() {
        let p = panorama_of(128, 64, |m| {
            [
                (1.0 + m[0]).powi(2),
                (1.0 + m[2] * m[1]).abs(),
                0.1 + m[1].max(0.0),
            ]
        });
        let theta = 2.0 * PI * 5.0 / 128.0;
        let turned = p.project_sh2(theta, 1.0, IDENTITY);
        // The lookup turns by +θ in Blender's z, which is the model's y.
        let framed = p.project_sh2(0.0, 1.0, rotation(1, -theta));
        for (a, b) in turned.iter().zip(&framed) {
            for k in 0..3 {
                assert!(
                    (a[k] - b[k]).abs() < 1e-9 * (1.0 + a[k].abs()),
                    "{turned:?} vs {framed:?}"
                );
            }
        }
        // The radiance lookup follows the same rotation.
        let m = [0.3, 0.5, -0.81];
        let r = rotation(1, -theta);
        let rm = mat_vec(&r, m);
        let back = [
            r[0][0] * rm[0] + r[1][0] * rm[1] + r[2][0] * rm[2],
            r[0][1] * rm[0] + r[1][1] * rm[1] + r[2][1] * rm[2],
            r[0][2] * rm[0] + r[1][2] * rm[1] + r[2][2] * rm[2],
        ];
        assert!((back[0] - m[0]).abs() < 1e-12);
        let a = p.radiance(m, theta);
        let b = p.radiance(mat_vec(&rotation(1, theta), m), 0.0);
        for k in 0..3 {
            assert!(
                (a[k] - b[k]).abs() < 1e-6 * (1.0 + a[k].abs()),
                "{a:?} vs {b:?}"
            );
        }
    }

    /// Downsampling keeps the coefficients (a smooth sky: 1e-2 of its constant term, and
    /// the constant term itself, the sky's integral, within 1e-6: the rounding of pixels
    /// stored as f32) and the lookup reads a pixel's own value at its centre.
    #[test]
    fn downsampling_keeps_the_coefficients() {
        let p = panorama_of(512, 256, |m| [1.0 + m[0], 1.0 + m[1] * m[2], 1.5 - m[2]]);
        let small = p.downsampled(64);
        assert_eq!((small.width(), small.height()), (64, 32));
        let (a, b) = (
            p.project_sh2(0.3, 1.0, IDENTITY),
            small.project_sh2(0.3, 1.0, IDENTITY),
        );
        for (x, y) in a.iter().zip(&b) {
            for k in 0..3 {
                assert!((x[k] - y[k]).abs() < 1e-2 * a[0][k], "{a:?} vs {b:?}");
            }
        }
        for k in 0..3 {
            assert!((a[0][k] - b[0][k]).abs() < 1e-6 * a[0][k], "{a:?} vs {b:?}");
        }
        assert_eq!(p.downsampled(1024), p);
        // Only whole blocks: 512 × 256 by 3 would leave a column over, so 2 it is.
        assert_eq!(p.downsampled(170).width(), 256);
        let odd = panorama_of(30, 15, |_| [1.0; 3]);
        assert_eq!(
            (odd.downsampled(8).width(), odd.downsampled(8).height()),
            (10, 5)
        );
        // Pixel (10, 7)'s centre direction.
        let q = panorama_of(32, 16, |m| [m[0] + 2.0, m[1] + 2.0, m[2] + 2.0]);
        let (i, j) = (10.0, 7.0);
        let el = PI * (0.5 - (j + 0.5) / 16.0);
        let az = PI * (1.0 - 2.0 * (i + 0.5) / 32.0);
        let b = [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()];
        let m = [b[0], b[2], -b[1]];
        let got = q.radiance(m, 0.0);
        for k in 0..3 {
            assert!((got[k] - (m[k] + 2.0)).abs() < 1e-6, "{got:?} at {m:?}");
        }
    }

    /// Bad panoramas are refused, naming what is wrong; slightly negative values are kept.
    #[test]
    fn bad_panoramas_are_refused() {
        assert!(
            Panorama::new(0, 4, vec![])
                .unwrap_err()
                .to_string()
                .contains("empty")
        );
        assert!(
            Panorama::new(2, 2, vec![[0.0; 3]; 3])
                .unwrap_err()
                .to_string()
                .contains("3 pixels")
        );
        let mut px = vec![[0.0f32; 3]; 4];
        px[3] = [0.0, f32::NAN, 0.0];
        let e = Panorama::new(2, 2, px).unwrap_err().to_string();
        assert!(e.contains("pixel 1 of row 1"), "{e}");
        let e = Panorama::new(1, 1, vec![[f32::INFINITY, 0.0, 0.0]])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("pixel 0 of row 0") && e.contains("finite"),
            "{e}"
        );
        assert!(Panorama::new(1, 1, vec![[-1e-7, 1.0, 0.0]]).is_ok());
        // Negative beyond 1% of the brightest value, or with nothing brighter than 0.
        for (px, at) in [
            (vec![[1.0, 1.0, 1.0], [1.0, -0.02, 1.0]], "pixel 1 of row 0"),
            (vec![[-1e6; 3], [-1e6; 3]], "pixel 0 of row 0"),
        ] {
            let e = Panorama::new(2, 1, px).unwrap_err().to_string();
            assert!(
                e.contains(at) && e.contains("negative radiance; expected values ≥ 0"),
                "{e}"
            );
        }
        assert!(Panorama::new(2, 1, vec![[1.0; 3], [-0.0099, 1.0, 1.0]]).is_ok());
    }
}
