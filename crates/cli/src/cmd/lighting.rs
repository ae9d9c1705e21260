//! `facegen lighting`: an HDR panorama's order-2 spherical-harmonic coefficients, the
//! lighting label `facegen render` writes into each annotation (`illumination_sh2`), for
//! a panorama turned and scaled as a scene spec says; with how closely they light a
//! diffuse sphere, and a picture of the panorama above a grey sphere lit by the nine
//! coefficients beside one lit by the panorama itself.

use std::path::PathBuf;

use anyhow::{Result, bail};
use facefit_sampler::{Panorama, irradiance, irradiance_of_texels};
use image::{Rgb, RgbImage};

use crate::picture;

/// The lighting label `--out` writes (data_schema/lighting.schema.json); `facefit info`
/// reads it back.
#[derive(Debug, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LightingLabel {
    /// The panorama file.
    pub hdri: String,
    /// Turn about the vertical axis, radians.
    pub rotation_rad: f64,
    /// Scale of the radiance.
    pub intensity: f64,
    /// `"model"`: x towards the subject's left, y up, z out of the face.
    pub frame: String,
    /// `L_lm` per RGB channel, `[9][3]`, in annotation.schema.json's order.
    pub sh2: [[f64; 3]; 9],
    /// RMS over 642 normals of the irradiance difference, over the brightest irradiance.
    pub irradiance_rms_fraction: f64,
    /// The largest of those differences, over the brightest irradiance.
    pub irradiance_worst_fraction: f64,
}

/// Arguments of `facegen lighting`.
#[derive(clap::Args, Debug)]
#[command(
    after_help = "Example:\n  facegen lighting --hdri ../shared/hdri/studio.hdr --rotation 0.3 --out studio.json --picture studio.png\n\nPrints the 9 × 3 coefficients in the model frame (y up, z out of the face; basis and order in\ndata_schema/annotation.schema.json, illumination_sh2) and how far the irradiance they give a\ndiffuse surface is from the panorama's own, over 642 normals."
)]
pub struct Args {
    /// HDR panorama, equirectangular (.hdr or .exr).
    #[arg(long)]
    pub hdri: PathBuf,
    /// Turn about the vertical axis, radians (a scene spec's illumination.rotation_rad).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub rotation: f64,
    /// Scale of the radiance (a scene spec's illumination.intensity).
    #[arg(long, default_value_t = 1.0, allow_negative_numbers = true)]
    pub intensity: f64,
    /// Write the coefficients and the irradiance check as JSON here (another file than
    /// --hdri and --picture).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Write a picture here (PNG): the panorama, and below it a grey sphere seen from the
    /// front lit by the nine coefficients (left) and by the panorama itself (right).
    #[arg(long)]
    pub picture: Option<PathBuf>,
}

/// Unit normals spread over the sphere: the vertices of an icosahedron subdivided three
/// times (642 of them).
fn sphere_normals() -> Vec<[f64; 3]> {
    let t = (1.0 + 5f64.sqrt()) / 2.0;
    let mut v: Vec<[f64; 3]> = vec![
        [-1.0, t, 0.0],
        [1.0, t, 0.0],
        [-1.0, -t, 0.0],
        [1.0, -t, 0.0],
        [0.0, -1.0, t],
        [0.0, 1.0, t],
        [0.0, -1.0, -t],
        [0.0, 1.0, -t],
        [t, 0.0, -1.0],
        [t, 0.0, 1.0],
        [-t, 0.0, -1.0],
        [-t, 0.0, 1.0],
    ];
    let mut faces: Vec<[usize; 3]> = vec![
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ];
    for _ in 0..3 {
        let mut mid = std::collections::HashMap::new();
        let mut next = Vec::with_capacity(faces.len() * 4);
        for f in &faces {
            let mut m = [0usize; 3];
            for k in 0..3 {
                let (a, b) = (f[k].min(f[(k + 1) % 3]), f[k].max(f[(k + 1) % 3]));
                m[k] = *mid.entry((a, b)).or_insert_with(|| {
                    v.push(std::array::from_fn(|c| (v[a][c] + v[b][c]) / 2.0));
                    v.len() - 1
                });
            }
            next.extend([
                [f[0], m[0], m[2]],
                [f[1], m[1], m[0]],
                [f[2], m[2], m[1]],
                [m[0], m[1], m[2]],
            ]);
        }
        faces = next;
    }
    v.iter()
        .map(|p| {
            let l = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
            p.map(|c| c / l)
        })
        .collect()
}

/// Linear radiance to an 8-bit sRGB value after `exposure` and Reinhard's `x / (1 + x)`.
fn display(x: f64, exposure: f64) -> u8 {
    let t = (x * exposure).max(0.0);
    let t = t / (1.0 + t);
    let s = if t <= 0.003_130_8 {
        12.92 * t
    } else {
        1.055 * t.powf(1.0 / 2.4) - 0.055
    };
    (s * 255.0).round().clamp(0.0, 255.0) as u8
}

/// The picture: the panorama turned as the scene shows it (256 × 128, seen from inside,
/// the model's front at the centre) above two 128-pixel spheres of albedo 0.8, lit by the
/// coefficients and by the panorama.
fn lighting_picture(
    pano: &Panorama,
    texels: &[([f64; 3], [f32; 3], f64)],
    sh: &facefit_sampler::Sh2,
    rotation: f64,
    intensity: f64,
) -> RgbImage {
    use std::f64::consts::PI;
    let (w, h, size) = (256u32, 128u32, 128u32);
    let mut img = RgbImage::from_pixel(w, h + size, Rgb([255, 255, 255]));
    // Exposure from the sky's mean radiance, `L₀₀ / 2√π`.
    let mean = (0..3).map(|k| sh[0][k]).sum::<f64>() / 3.0 / (2.0 * PI.sqrt());
    let exposure = 0.5 / mean.max(1e-12);
    for y in 0..h {
        let el = PI * (0.5 - (f64::from(y) + 0.5) / f64::from(h));
        for x in 0..w {
            // Azimuth about the model's y from +z (the front) at the centre, +x to the left.
            let az = 2.0 * PI * ((f64::from(x) + 0.5) / f64::from(w) - 0.5);
            let m = [-el.cos() * az.sin(), el.sin(), el.cos() * az.cos()];
            let r = pano.radiance(m, rotation).map(|c| c * intensity);
            img.put_pixel(x, y, Rgb(r.map(|c| display(c, exposure))));
        }
    }
    let albedo = 0.8 / PI;
    for (k, exact) in [false, true].into_iter().enumerate() {
        for y in 0..size {
            for x in 0..size {
                let u = 2.0 * (f64::from(x) + 0.5) / f64::from(size) - 1.0;
                let v = 1.0 - 2.0 * (f64::from(y) + 0.5) / f64::from(size);
                let rr = u * u + v * v;
                if rr >= 1.0 {
                    continue;
                }
                // Seen from the front (+z): image right is the model's +x, up is +y.
                let n = [u, v, (1.0 - rr).sqrt()];
                let e = if exact {
                    irradiance_of_texels(texels, intensity, n)
                } else {
                    irradiance(sh, n)
                };
                let px = e.map(|c| display(albedo * c, exposure));
                img.put_pixel(k as u32 * size + x, h + y, Rgb(px));
            }
        }
    }
    img
}

/// The panorama at about 128 pixels wide for the irradiance check: box-filtered down
/// ([`Panorama::downsampled`]), or, when narrower, each pixel repeated over a block (the
/// same piecewise-constant sky the coefficients are exact for), since the check sums
/// pixel centres and a panorama of a few pixels would measure its own sampling (a uniform
/// 2 × 1 sky read as 50% off).
fn about_128_wide(full: &Panorama) -> Result<Panorama> {
    let (w, h) = (full.width(), full.height());
    if w >= 128 {
        return Ok(full.downsampled(128));
    }
    let k = 128usize.div_ceil(w);
    let px: Vec<[f32; 3]> = full.texels(0.0).map(|t| t.1).collect();
    let rgb = (0..h * k)
        .flat_map(|j| (0..w * k).map(move |i| (j / k) * w + i / k))
        .map(|n| px[n])
        .collect();
    Ok(Panorama::new(w * k, h * k, rgb)?)
}

/// Computes, prints and writes the coefficients.
pub fn run(args: Args) -> Result<()> {
    if !args.rotation.is_finite() {
        bail!(
            "--rotation {}: must be a finite angle (radians)",
            args.rotation
        );
    }
    if !args.intensity.is_finite() || args.intensity < 0.0 {
        bail!(
            "--intensity {}: must be a finite number ≥ 0",
            args.intensity
        );
    }
    if let Some(p) = &args.picture {
        picture::check_png_path(p, "--picture")?;
    }
    if let Some(out) = &args.out {
        crate::check_output(out, "--out")?;
        // Written over the panorama, the JSON would destroy it; written where the picture
        // goes, the picture would replace it after it was reported written.
        if crate::same_file(out, &args.hdri) {
            bail!(
                "--out {}: is the panorama given as --hdri; name another file for the \
                 coefficients (such as {})",
                out.display(),
                out.with_extension("json").display()
            );
        }
        if let Some(p) = args.picture.as_deref().filter(|p| crate::same_file(out, p)) {
            bail!(
                "--out {}: is also the --picture {}; name two files, the coefficients' \
                 JSON and the PNG",
                out.display(),
                p.display()
            );
        }
        crate::check_json_output(out, "--out", &[], None)?;
    }
    let full = super::render::read_panorama(&args.hdri)?;
    // The annotations' computation: the whole panorama, each pixel over its patch.
    let identity = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let sh = full.project_sh2(args.rotation, args.intensity, identity);
    // How well nine coefficients light a diffuse surface: against the exact irradiance
    // of a copy about 128 pixels wide, over normals spread on the sphere, relative to the
    // brightest exact irradiance.
    let coarse = about_128_wide(&full)?;
    let texels: Vec<_> = coarse.texels(args.rotation).collect();
    let (mut peak, mut worst, mut sum_sq) = (0.0f64, 0.0f64, 0.0f64);
    let normals = sphere_normals();
    let mut errors = Vec::with_capacity(normals.len());
    for n in &normals {
        let (a, b) = (
            irradiance(&sh, *n),
            irradiance_of_texels(&texels, args.intensity, *n),
        );
        let lum = |e: [f64; 3]| (e[0] + e[1] + e[2]) / 3.0;
        peak = peak.max(lum(b));
        errors.push((lum(a) - lum(b)).abs());
    }
    for e in &errors {
        worst = worst.max(*e);
        sum_sq += e * e;
    }
    let rms = (sum_sq / errors.len() as f64).sqrt();
    let (worst, rms) = (worst / peak.max(1e-300), rms / peak.max(1e-300));
    // Before anything is printed or written: an intensity that overflows the radiance
    // would print and write infinities and NaNs (JSON nulls).
    super::render::panorama::check_finite_lighting(
        &args.hdri,
        full.largest_radiance(),
        args.intensity,
        "--intensity",
        sh.iter().flatten().copied().chain([peak, rms, worst]),
    )?;
    let names = [
        "Y00", "Y1-1 y", "Y10 z", "Y11 x", "Y2-2 xy", "Y2-1 yz", "Y20", "Y21 xz", "Y22",
    ];
    crate::say(&format!(
        "{} ({} × {} pixels), turned {} rad, × {}: order-2 coefficients in the model frame (R, G, B)",
        args.hdri.display(),
        full.width(),
        full.height(),
        args.rotation,
        args.intensity
    ));
    for (name, c) in names.iter().zip(&sh) {
        crate::say(&format!(
            "  {name:<8} {:>10.4} {:>10.4} {:>10.4}",
            c[0], c[1], c[2]
        ));
    }
    crate::say(&format!(
        "diffuse irradiance from them against the panorama's own over {} normals: RMS {:.1}%, worst {:.1}% of the brightest",
        normals.len(),
        100.0 * rms,
        100.0 * worst
    ));
    // Both files, or neither: the picture is staged before the coefficients are written.
    let picture = match &args.picture {
        Some(p) => Some(picture::stage_png(
            &lighting_picture(&full, &texels, &sh, args.rotation, args.intensity),
            p,
        )?),
        None => None,
    };
    if let Some(out) = &args.out {
        crate::write_json(
            out,
            &LightingLabel {
                hdri: args.hdri.display().to_string(),
                rotation_rad: args.rotation,
                intensity: args.intensity,
                frame: "model".into(),
                sh2: sh,
                irradiance_rms_fraction: rms,
                irradiance_worst_fraction: worst,
            },
        )?;
    }
    if let (Some(staged), Some(p)) = (picture, &args.picture) {
        staged.commit()?;
        crate::say(&format!("wrote {}", p.display()));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The normals are 642 distinct unit vectors, spread evenly enough that every octant
    /// holds some.
    #[test]
    fn sphere_normals_are_unit_and_spread() {
        let n = sphere_normals();
        assert_eq!(n.len(), 642);
        let mut octants = [0usize; 8];
        for v in &n {
            let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            assert!((l - 1.0).abs() < 1e-12);
            let o = usize::from(v[0] > 0.0)
                | usize::from(v[1] > 0.0) << 1
                | usize::from(v[2] > 0.0) << 2;
            octants[o] += 1;
        }
        assert!(octants.iter().all(|&c| c > 40), "{octants:?}");
    }
}
