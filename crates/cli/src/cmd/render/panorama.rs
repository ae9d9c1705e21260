//! Reading an HDR panorama (Radiance `.hdr` or OpenEXR `.exr`) as linear radiance, with
//! errors that name the file, say what is wrong with it and what was expected: an empty or
//! truncated file, one that is not of its kind, a header whose size is too large, or an
//! image that is not an equirectangular (2:1) panorama.

use std::io::Cursor;
use std::path::Path;

use anyhow::{Result, anyhow, bail};
use facefit_sampler::Panorama;

/// The most pixels a panorama may have: 16384 × 8192 (1.5 GiB as f32 RGB). A larger header
/// is refused before any pixel is decoded.
pub const MAX_PANORAMA_PIXELS: u64 = 16384 * 8192;

/// The width-to-height ratios accepted as equirectangular: such a panorama is 2:1, and
/// one far from it is some other image.
pub const PANORAMA_ASPECT: [f64; 2] = [1.5, 2.5];

/// An HDR panorama as linear radiance: Radiance `.hdr`, or OpenEXR (`.exr`) with `R`, `G`,
/// `B` channels (of its first layer that has them); equirectangular, so about twice as
/// wide as it is tall ([`PANORAMA_ASPECT`]), and at most [`MAX_PANORAMA_PIXELS`].
pub fn read_panorama(path: &Path) -> Result<Panorama> {
    let shown = path.display();
    if path.is_dir() {
        bail!(
            "HDRI {shown}: a folder, not a panorama; expected a Radiance HDR (.hdr) or \
             OpenEXR (.exr) file (a folder of them is `facegen sample --hdri-dir`)"
        );
    }
    let bytes = std::fs::read(path).map_err(|e| anyhow!("reading HDRI {shown}: {e}"))?;
    let exr = path
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("exr"));
    let expected = if exr {
        "an OpenEXR (.exr) equirectangular panorama with R, G, B channels"
    } else {
        "a Radiance HDR (.hdr) equirectangular panorama"
    };
    if bytes.is_empty() {
        bail!("HDRI {shown}: the file is empty (0 bytes); expected {expected}");
    }
    let (w, h, rgb) = if exr {
        read_exr(path, &bytes, expected)?
    } else {
        read_hdr(path, &bytes, expected)?
    };
    Panorama::new(w, h, rgb).map_err(|e| e.in_file(path).into())
}

/// What `bytes` look like when they are not the expected kind: " (it starts like a PNG
/// file)", or nothing.
fn looks_like(bytes: &[u8]) -> String {
    let Some(name) = image::guess_format(bytes)
        .ok()
        .and_then(|f| f.extensions_str().first().copied())
    else {
        return String::new();
    };
    let name = name.to_ascii_uppercase();
    let an = name.starts_with(['A', 'E', 'I', 'O', 'U', 'H']);
    format!(
        " (it starts like {} {name} file)",
        if an { "an" } else { "a" }
    )
}

/// Refuses a header's size before its pixels are decoded: empty, more than
/// [`MAX_PANORAMA_PIXELS`], or not about 2:1.
fn check_size(path: &Path, w: u64, h: u64) -> Result<()> {
    let shown = path.display();
    if w == 0 || h == 0 {
        bail!("HDRI {shown}: the header says {w} × {h} pixels: an empty image");
    }
    if w.saturating_mul(h) > MAX_PANORAMA_PIXELS {
        bail!(
            "HDRI {shown}: the header says {w} × {h} pixels, too large for a panorama \
             (at most {MAX_PANORAMA_PIXELS} pixels, 16384 × 8192)"
        );
    }
    let aspect = w as f64 / h as f64;
    if !(PANORAMA_ASPECT[0]..=PANORAMA_ASPECT[1]).contains(&aspect) {
        bail!(
            "HDRI {shown}: {w} × {h} pixels is not an equirectangular panorama, which is \
             2:1, twice as wide as it is tall (width/height {aspect:.3} here; {} to {} \
             accepted)",
            PANORAMA_ASPECT[0],
            PANORAMA_ASPECT[1]
        );
    }
    Ok(())
}

/// A Radiance HDR file's size and pixels.
fn read_hdr(path: &Path, bytes: &[u8], expected: &str) -> Result<(usize, usize, Vec<[f32; 3]>)> {
    use image::ImageDecoder;
    use image::codecs::hdr::{HdrDecoder, SIGNATURE};
    let shown = path.display();
    if !bytes.starts_with(SIGNATURE) {
        if SIGNATURE.starts_with(bytes) {
            bail!(
                "HDRI {shown}: truncated: {} bytes, ending inside the '#?RADIANCE' signature; \
                 expected {expected}",
                bytes.len()
            );
        }
        bail!(
            "HDRI {shown}: not a Radiance HDR file: it does not start with '#?RADIANCE'{}; \
             expected {expected}",
            looks_like(bytes)
        );
    }
    let decoder = HdrDecoder::new(Cursor::new(bytes)).map_err(|e| {
        let why = match hdr_problem(&e) {
            Problem::Truncated(m) => format!("truncated: the file ends inside its header ({m})"),
            Problem::Other(m) => format!("bad Radiance HDR header: {m}"),
        };
        anyhow!(
            "HDRI {shown}: {why}; expected {expected} (a '#?RADIANCE' header, a blank line, \
             '-Y HEIGHT +X WIDTH', then the pixels)"
        )
    })?;
    let (w, h) = decoder.dimensions();
    check_size(path, u64::from(w), u64::from(h))?;
    let img = image::DynamicImage::from_decoder(decoder).map_err(|e| {
        let why = match hdr_problem(&e) {
            Problem::Truncated(m) => format!(
                "truncated: the header says {w} × {h} pixels but the pixel data ends early \
                 ({} bytes in the file; {m})",
                bytes.len()
            ),
            Problem::Other(m) => format!("bad Radiance HDR pixel data ({w} × {h} pixels): {m}"),
        };
        anyhow!("HDRI {shown}: {why}")
    })?;
    let img = img.into_rgb32f();
    Ok((w as usize, h as usize, img.pixels().map(|p| p.0).collect()))
}

/// An image-crate error as either the file ending early or something else, in the
/// innermost words (the decoder's own message, once).
enum Problem {
    Truncated(String),
    Other(String),
}

fn hdr_problem(e: &image::ImageError) -> Problem {
    use std::error::Error;
    match e {
        image::ImageError::IoError(io) if io.kind() == std::io::ErrorKind::UnexpectedEof => {
            Problem::Truncated("unexpected end of file".into())
        }
        image::ImageError::Decoding(d) => {
            let inner = d.source().map_or_else(|| d.to_string(), |s| s.to_string());
            if inner.starts_with("EOF") {
                Problem::Truncated(inner)
            } else {
                Problem::Other(inner)
            }
        }
        other => Problem::Other(other.to_string()),
    }
}

/// The first four bytes of every OpenEXR file.
const EXR_MAGIC: [u8; 4] = [0x76, 0x2f, 0x31, 0x01];

/// An OpenEXR file's size and the pixels of its first layer with `R`, `G`, `B` channels.
fn read_exr(path: &Path, bytes: &[u8], expected: &str) -> Result<(usize, usize, Vec<[f32; 3]>)> {
    use exr::prelude::*;
    let shown = path.display();
    if !bytes.starts_with(&EXR_MAGIC) {
        if EXR_MAGIC.starts_with(bytes) {
            bail!(
                "HDRI {shown}: truncated: {} bytes, ending inside the OpenEXR magic number; \
                 expected {expected}",
                bytes.len()
            );
        }
        bail!(
            "HDRI {shown}: not an OpenEXR file: it does not start with OpenEXR's magic \
             number{}; expected {expected}",
            looks_like(bytes)
        );
    }
    let truncated = |e: &exr::error::Error| match e {
        exr::error::Error::Io(io) => io.kind() == std::io::ErrorKind::UnexpectedEof,
        exr::error::Error::Invalid(m) => m.contains("missing bytes"),
        _ => false,
    };
    let meta = exr::meta::MetaData::read_from_buffered(Cursor::new(bytes), false).map_err(|e| {
        if truncated(&e) {
            anyhow!(
                "HDRI {shown}: truncated: the file ends inside its OpenEXR header ({} bytes; \
                 {e}); expected {expected}",
                bytes.len()
            )
        } else {
            anyhow!("HDRI {shown}: bad OpenEXR header: {e}; expected {expected}")
        }
    })?;
    let has_rgb = |names: &[String]| {
        ["R", "G", "B"].iter().all(|c| {
            names
                .iter()
                .any(|n| n == c || n.ends_with(&format!(".{c}")))
        })
    };
    let header = meta
        .headers
        .iter()
        .find(|h| {
            let names: Vec<String> = h.channels.list.iter().map(|c| c.name.to_string()).collect();
            has_rgb(&names)
        })
        .ok_or_else(|| {
            anyhow!("HDRI {shown}: no layer with R, G and B channels; expected {expected}")
        })?;
    let (w, h) = (header.layer_size.0, header.layer_size.1);
    check_size(path, w as u64, h as u64)?;
    let image = read()
        .no_deep_data()
        .largest_resolution_level()
        .all_channels()
        .all_layers()
        .all_attributes()
        .from_buffered(Cursor::new(bytes))
        .map_err(|e| {
            if truncated(&e) {
                anyhow!(
                    "HDRI {shown}: truncated: the header says {w} × {h} pixels but the pixel \
                     data ends early ({} bytes in the file; {e})",
                    bytes.len()
                )
            } else {
                anyhow!("HDRI {shown}: bad OpenEXR pixel data ({w} × {h} pixels): {e}")
            }
        })?;
    for layer in &image.layer_data {
        if (layer.size.0, layer.size.1) != (w, h) {
            continue;
        }
        let get = |c: &str| {
            layer
                .channel_data
                .list
                .iter()
                .find(|ch| {
                    let n = ch.name.to_string();
                    n == c || n.ends_with(&format!(".{c}"))
                })
                .map(|ch| ch.sample_data.values_as_f32().collect::<Vec<f32>>())
        };
        if let (Some(r), Some(g), Some(b)) = (get("R"), get("G"), get("B")) {
            if [&r, &g, &b].iter().any(|c| c.len() != w * h) {
                bail!(
                    "HDRI {shown}: subsampled R, G, B channels ({}, {}, {} samples for \
                     {w} × {h} pixels); expected {expected}",
                    r.len(),
                    g.len(),
                    b.len()
                );
            }
            let rgb = (0..w * h).map(|i| [r[i], g[i], b[i]]).collect();
            return Ok((w, h, rgb));
        }
    }
    bail!("HDRI {shown}: no {w} × {h} layer with R, G and B channels; expected {expected}")
}

/// Refuses lighting that is not finite: the panorama's largest radiance `peak` scaled by
/// `intensity` beyond the largest finite number, or any of `values` (the coefficients and
/// what is computed from them) infinite or NaN. The error names the file and the
/// intensity, and `origin` says where the intensity came from (`--intensity`, a scene's
/// `illumination.intensity`).
pub fn check_finite_lighting(
    path: &Path,
    peak: f64,
    intensity: f64,
    origin: &str,
    values: impl IntoIterator<Item = f64>,
) -> Result<()> {
    let bad = values.into_iter().filter(|v| !v.is_finite()).count();
    if !(peak * intensity).is_finite() || bad > 0 {
        bail!(
            "HDRI {}: at {origin} {} the lighting is not finite: the panorama's radiance \
             (up to {}) scaled by it, or the coefficients of that, pass the largest finite \
             number (about 1.8e308) and would be infinite or NaN; use a smaller intensity",
            path.display(),
            crate::number(intensity, None),
            crate::number(peak, Some(4))
        );
    }
    Ok(())
}
