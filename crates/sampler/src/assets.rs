//! Asset libraries and their sampling: face textures (albedo + two displacement maps),
//! eye (iris) colours, mouth-interior textures (mouth, teeth, tongue), hair grooms per
//! region (scalp, eyebrows, beard, eyelashes), HDR environment maps; plus one hair colour
//! per scene shared by all regions.
//!
//! Each groom can also be used mirrored along x, which doubles the library; scalp and
//! beard can be "none" with a configured probability. Everything is chosen uniformly and
//! independently.
//!
//! Hair colour uses Blender's Principled Hair BSDF "melanin" parametrisation (after
//! Chiang et al. 2016, "A practical and controllable hair and fur model for production
//! path tracing", and d'Eon et al. 2011): `melanin` ∈ [0, 1] is the eumelanin quantity
//! (0 white/blond … 1 black), `melanin_redness` ∈ [0, 1] the pheomelanin ratio. The
//! distribution ([`HairColourConfig`]): melanin ~ Beta(2.0, 1.3) (mean 0.61: mostly brown
//! to black, with a tail of blond, as in human populations where dark hair dominates),
//! redness ~ Beta(1.5, 4.0) (mean 0.27: mostly low, occasionally red), and with
//! probability 0.2 the hair is greying with grey fraction ~ U(0, 1) (fraction of
//! unpigmented fibres the renderer mixes in; 0 otherwise).
//!
//! JSON format of the manifest: `data_schema/asset_manifest.schema.json`.

use std::collections::BTreeSet;
use std::path::Path;

use rand::{Rng, RngExt};
use rand_distr::{Beta, Distribution};
use serde::{Deserialize, Serialize};

use crate::error::{Result, SamplerError, read_json, write_json};

/// The HDR environment maps shipped in `shared/hdri` (`NAME.hdr`, `NAME.exr`).
pub const SHARED_HDRI_NAMES: [&str; 8] = [
    "city",
    "courtyard",
    "forest",
    "interior",
    "night",
    "studio",
    "sunrise",
    "sunset",
];

/// A face texture set.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FaceTexture {
    /// Unique id.
    pub id: String,
    /// Albedo (diffuse colour) map path.
    pub diffuse: String,
    /// Coarse (meso-scale) displacement map path.
    pub displacement_coarse: String,
    /// Fine (pore-scale) displacement map path.
    pub displacement_fine: String,
    /// Specular roughness map path (grey, 0–1); empty for the renderer's constant.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub roughness: String,
}

/// An asset with one file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Asset {
    /// Unique id within its list.
    pub id: String,
    /// File path (relative paths are relative to the manifest's folder).
    pub path: String,
}

/// Hair grooms per region.
#[derive(Clone, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HairLibrary {
    /// Scalp hair grooms.
    pub scalp: Vec<Asset>,
    /// Eyebrow grooms.
    pub eyebrows: Vec<Asset>,
    /// Beard grooms.
    pub beard: Vec<Asset>,
    /// Eyelash grooms.
    pub eyelashes: Vec<Asset>,
}

/// The asset manifest (file format version 1).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AssetManifest {
    /// File format version; 1.
    pub version: u32,
    /// Face texture sets.
    pub textures: Vec<FaceTexture>,
    /// Iris colour textures.
    pub eye_colours: Vec<Asset>,
    /// Mouth-interior textures.
    pub mouth_textures: Vec<Asset>,
    /// Teeth textures.
    pub teeth_textures: Vec<Asset>,
    /// Tongue textures.
    pub tongue_textures: Vec<Asset>,
    /// Hair grooms per region.
    pub hair: HairLibrary,
    /// HDR environment maps.
    pub hdris: Vec<Asset>,
}

/// A groom choice: the asset and whether it is mirrored along x.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GroomChoice {
    /// Groom id.
    pub id: String,
    /// Groom path.
    pub path: String,
    /// Mirrored along x (x → −x).
    pub mirrored: bool,
}

/// Hair colour shared by all regions (Principled Hair BSDF, melanin parametrisation).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HairColour {
    /// Eumelanin quantity ∈ [0, 1].
    pub melanin: f64,
    /// Pheomelanin ratio ∈ [0, 1].
    pub melanin_redness: f64,
    /// Fraction of grey (unpigmented) fibres ∈ [0, 1].
    pub grey_fraction: f64,
}

/// The hair-colour distribution (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HairColourConfig {
    /// Beta(α, β) of melanin (default (2.0, 1.3)).
    pub melanin_beta: [f64; 2],
    /// Beta(α, β) of melanin redness (default (1.5, 4.0)).
    pub redness_beta: [f64; 2],
    /// Probability of greying hair (default 0.2); the grey fraction is then U(0, 1).
    pub grey_probability: f64,
}

impl Default for HairColourConfig {
    fn default() -> Self {
        Self {
            melanin_beta: [2.0, 1.3],
            redness_beta: [1.5, 4.0],
            grey_probability: 0.2,
        }
    }
}

/// Which assets a scene uses, and probabilities of "none".
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AssetConfig {
    /// Probability of no scalp hair (default 0.1).
    pub scalp_none_probability: f64,
    /// Probability of no beard (default 0.6).
    pub beard_none_probability: f64,
    /// Hair colour distribution.
    pub hair_colour: HairColourConfig,
    /// Restrict HDRIs to these ids (all when absent).
    pub hdri_ids: Option<Vec<String>>,
}

impl Default for AssetConfig {
    fn default() -> Self {
        Self {
            scalp_none_probability: 0.1,
            beard_none_probability: 0.6,
            hair_colour: HairColourConfig::default(),
            hdri_ids: None,
        }
    }
}

/// The assets of one scene.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AssetChoice {
    /// Face texture set.
    pub texture: FaceTexture,
    /// Iris colour.
    pub eye_colour: Asset,
    /// Mouth-interior texture.
    pub mouth: Asset,
    /// Teeth texture.
    pub teeth: Asset,
    /// Tongue texture.
    pub tongue: Asset,
    /// Scalp groom; `None` for no scalp hair.
    pub scalp: Option<GroomChoice>,
    /// Eyebrow groom.
    pub eyebrows: GroomChoice,
    /// Beard groom; `None` for no beard.
    pub beard: Option<GroomChoice>,
    /// Eyelash groom.
    pub eyelashes: GroomChoice,
    /// Hair colour for all regions.
    pub hair_colour: HairColour,
}

impl AssetManifest {
    /// Reads and validates a manifest, and resolves its files: a relative path is relative
    /// to the manifest's folder and becomes absolute, so that the scene specs that copy it
    /// render from any working directory, and every file named must exist (errors name the
    /// file and field, e.g. `hdris[0].path`).
    pub fn from_json_file(path: &Path) -> Result<Self> {
        let mut manifest: Self = read_json(path)?;
        manifest.validate().map_err(|e| e.in_file(path))?;
        let dir = path.parent().unwrap_or(Path::new(""));
        manifest.resolve_files(dir).map_err(|e| e.in_file(path))?;
        Ok(manifest)
    }

    /// Makes every file path absolute (relative ones from `dir`) and checks that it names a
    /// file; built-in assets (an empty path or `builtin:…`) are left as they are.
    pub fn resolve_files(&mut self, dir: &Path) -> Result<()> {
        let resolve = |field: String, p: &mut String| -> Result<()> {
            if p.is_empty() || p.starts_with("builtin:") {
                return Ok(());
            }
            let full = std::path::absolute(dir.join(p.as_str()))
                .map_err(|e| SamplerError::invalid(field.clone(), format!("'{p}': {e}")))?;
            if !full.is_file() {
                return Err(SamplerError::invalid(
                    field,
                    format!(
                        "'{p}' is not a file (looked for {}; relative paths are relative to the manifest's folder)",
                        full.display()
                    ),
                ));
            }
            *p = full.canonicalize().unwrap_or(full).display().to_string();
            Ok(())
        };
        for (i, t) in self.textures.iter_mut().enumerate() {
            resolve(format!("textures[{i}].diffuse"), &mut t.diffuse)?;
            resolve(
                format!("textures[{i}].displacement_coarse"),
                &mut t.displacement_coarse,
            )?;
            resolve(
                format!("textures[{i}].displacement_fine"),
                &mut t.displacement_fine,
            )?;
            resolve(format!("textures[{i}].roughness"), &mut t.roughness)?;
        }
        let lists: [(&str, &mut Vec<Asset>); 9] = [
            ("eye_colours", &mut self.eye_colours),
            ("mouth_textures", &mut self.mouth_textures),
            ("teeth_textures", &mut self.teeth_textures),
            ("tongue_textures", &mut self.tongue_textures),
            ("hair.scalp", &mut self.hair.scalp),
            ("hair.eyebrows", &mut self.hair.eyebrows),
            ("hair.beard", &mut self.hair.beard),
            ("hair.eyelashes", &mut self.hair.eyelashes),
            ("hdris", &mut self.hdris),
        ];
        for (name, list) in lists {
            for (i, a) in list.iter_mut().enumerate() {
                resolve(format!("{name}[{i}].path"), &mut a.path)?;
            }
        }
        Ok(())
    }

    /// Writes the manifest as pretty JSON, atomically (a temporary file beside it, renamed over
    /// it): a failed write leaves any earlier file whole.
    pub fn to_json_file(&self, path: &Path) -> Result<()> {
        write_json(path, self)
    }

    /// HDRI entries for the maps in `dir` (the shared folder's layout: `NAME.hdr`).
    pub fn shared_hdris(dir: &Path) -> Vec<Asset> {
        SHARED_HDRI_NAMES
            .iter()
            .map(|n| Asset {
                id: (*n).to_string(),
                path: dir.join(format!("{n}.hdr")).display().to_string(),
            })
            .collect()
    }

    /// Version 1; every list non-empty (except beard and scalp when their "none"
    /// probability is 1, checked by the scene sampler) and ids unique within each list.
    pub fn validate(&self) -> Result<()> {
        if self.version != 1 {
            return Err(SamplerError::invalid(
                "version",
                format!("unsupported version {}, expected 1", self.version),
            ));
        }
        let ids = |field: &str, ids: Vec<&str>, may_be_empty: bool| -> Result<()> {
            if ids.is_empty() && !may_be_empty {
                return Err(SamplerError::invalid(field, "the library is empty"));
            }
            let mut seen = BTreeSet::new();
            for (i, id) in ids.iter().enumerate() {
                if !seen.insert(*id) {
                    return Err(SamplerError::invalid(
                        format!("{field}[{i}].id"),
                        format!("duplicate id '{id}'"),
                    ));
                }
            }
            Ok(())
        };
        ids(
            "textures",
            self.textures.iter().map(|t| t.id.as_str()).collect(),
            false,
        )?;
        ids("eye_colours", of(&self.eye_colours), false)?;
        ids("mouth_textures", of(&self.mouth_textures), false)?;
        ids("teeth_textures", of(&self.teeth_textures), false)?;
        ids("tongue_textures", of(&self.tongue_textures), false)?;
        ids("hair.scalp", of(&self.hair.scalp), true)?;
        ids("hair.eyebrows", of(&self.hair.eyebrows), false)?;
        ids("hair.beard", of(&self.hair.beard), true)?;
        ids("hair.eyelashes", of(&self.hair.eyelashes), false)?;
        ids("hdris", of(&self.hdris), false)?;
        Ok(())
    }

    /// The HDRI with `id`; errors name `field`.
    pub fn hdri(&self, id: &str, field: &str) -> Result<&Asset> {
        find(&self.hdris, id, field, "hdris")
    }

    /// Checks that every asset a scene names exists in this manifest with the same path;
    /// errors name the scene field (e.g. `assets.eye_colour.id`).
    pub fn check_choice(&self, choice: &AssetChoice) -> Result<()> {
        let t = &choice.texture;
        if !self.textures.iter().any(|x| x == t) {
            return Err(SamplerError::invalid(
                "assets.texture.id",
                format!(
                    "unknown texture '{}' (not in the manifest's textures)",
                    t.id
                ),
            ));
        }
        let checks: [(&[Asset], &str, &str, &str); 4] = [
            (
                &self.eye_colours,
                &choice.eye_colour.id,
                "assets.eye_colour.id",
                "eye_colours",
            ),
            (
                &self.mouth_textures,
                &choice.mouth.id,
                "assets.mouth.id",
                "mouth_textures",
            ),
            (
                &self.teeth_textures,
                &choice.teeth.id,
                "assets.teeth.id",
                "teeth_textures",
            ),
            (
                &self.tongue_textures,
                &choice.tongue.id,
                "assets.tongue.id",
                "tongue_textures",
            ),
        ];
        for (list, id, field, name) in checks {
            find(list, id, field, name)?;
        }
        let grooms = [
            (
                &self.hair.scalp,
                choice.scalp.as_ref(),
                "assets.scalp.id",
                "hair.scalp",
            ),
            (
                &self.hair.eyebrows,
                Some(&choice.eyebrows),
                "assets.eyebrows.id",
                "hair.eyebrows",
            ),
            (
                &self.hair.beard,
                choice.beard.as_ref(),
                "assets.beard.id",
                "hair.beard",
            ),
            (
                &self.hair.eyelashes,
                Some(&choice.eyelashes),
                "assets.eyelashes.id",
                "hair.eyelashes",
            ),
        ];
        for (list, groom, field, name) in grooms {
            if let Some(g) = groom {
                find(list, &g.id, field, name)?;
            }
        }
        Ok(())
    }
}

fn of(v: &[Asset]) -> Vec<&str> {
    v.iter().map(|a| a.id.as_str()).collect()
}

fn find<'a>(list: &'a [Asset], id: &str, field: &str, list_name: &str) -> Result<&'a Asset> {
    list.iter().find(|a| a.id == id).ok_or_else(|| {
        SamplerError::invalid(
            field,
            format!("unknown asset id '{id}' (not in the manifest's {list_name})"),
        )
    })
}

fn pick<'a, T, R: Rng + ?Sized>(list: &'a [T], rng: &mut R) -> &'a T {
    &list[rng.random_range(0..list.len())]
}

/// Uniform over the 2·len (groom, mirrored) pairs.
fn pick_groom<R: Rng + ?Sized>(list: &[Asset], rng: &mut R) -> GroomChoice {
    let k = rng.random_range(0..2 * list.len());
    let a = &list[k / 2];
    GroomChoice {
        id: a.id.clone(),
        path: a.path.clone(),
        mirrored: k % 2 == 1,
    }
}

impl HairColourConfig {
    /// Checks the Beta parameters are positive and the probability in [0, 1]; errors name
    /// `prefix.melanin_beta` etc.
    pub fn validate(&self, prefix: &str) -> Result<()> {
        for (p, field) in [
            (self.melanin_beta, "melanin_beta"),
            (self.redness_beta, "redness_beta"),
        ] {
            if !p.iter().all(|v| v.is_finite() && *v > 0.0) {
                return Err(SamplerError::invalid(
                    format!("{prefix}.{field}"),
                    "Beta parameters must be positive and finite",
                ));
            }
        }
        if !(0.0..=1.0).contains(&self.grey_probability) {
            return Err(SamplerError::invalid(
                format!("{prefix}.grey_probability"),
                "must be in [0, 1]",
            ));
        }
        Ok(())
    }

    /// One hair colour.
    pub fn sample<R: Rng + ?Sized>(&self, rng: &mut R) -> HairColour {
        let beta = |p: [f64; 2]| Beta::new(p[0], p[1]).expect("validated Beta parameters");
        let melanin = beta(self.melanin_beta).sample(rng);
        let melanin_redness = beta(self.redness_beta).sample(rng);
        let greying = rng.random::<f64>() < self.grey_probability;
        let grey: f64 = rng.random();
        HairColour {
            melanin,
            melanin_redness,
            grey_fraction: if greying { grey } else { 0.0 },
        }
    }
}

impl AssetConfig {
    /// Checks probabilities and that the HDRI subset and the "none" probabilities agree
    /// with `manifest`; errors name `prefix.field`.
    pub fn validate(&self, prefix: &str, manifest: &AssetManifest) -> Result<()> {
        for (p, field, list, name) in [
            (
                self.scalp_none_probability,
                "scalp_none_probability",
                &manifest.hair.scalp,
                "hair.scalp",
            ),
            (
                self.beard_none_probability,
                "beard_none_probability",
                &manifest.hair.beard,
                "hair.beard",
            ),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return Err(SamplerError::invalid(
                    format!("{prefix}.{field}"),
                    "must be in [0, 1]",
                ));
            }
            if p < 1.0 && list.is_empty() {
                return Err(SamplerError::invalid(
                    name,
                    format!("the library is empty but {prefix}.{field} is {p} < 1"),
                ));
            }
        }
        self.hair_colour
            .validate(&format!("{prefix}.hair_colour"))?;
        if let Some(ids) = &self.hdri_ids {
            if ids.is_empty() {
                return Err(SamplerError::invalid(
                    format!("{prefix}.hdri_ids"),
                    "is empty",
                ));
            }
            for (i, id) in ids.iter().enumerate() {
                manifest.hdri(id, &format!("{prefix}.hdri_ids[{i}]"))?;
            }
        }
        Ok(())
    }

    /// Chooses every asset and the hair colour. Consumes a fixed number of random values.
    pub fn sample<R: Rng + ?Sized>(&self, manifest: &AssetManifest, rng: &mut R) -> AssetChoice {
        let texture = pick(&manifest.textures, rng).clone();
        let eye_colour = pick(&manifest.eye_colours, rng).clone();
        let mouth = pick(&manifest.mouth_textures, rng).clone();
        let teeth = pick(&manifest.teeth_textures, rng).clone();
        let tongue = pick(&manifest.tongue_textures, rng).clone();
        let optional = |list: &[Asset], p_none: f64, rng: &mut R| {
            let none = rng.random::<f64>() < p_none;
            let k: u64 = rng.random();
            if none || list.is_empty() {
                None
            } else {
                let k = (k % (2 * list.len() as u64)) as usize;
                Some(GroomChoice {
                    id: list[k / 2].id.clone(),
                    path: list[k / 2].path.clone(),
                    mirrored: k % 2 == 1,
                })
            }
        };
        let scalp = optional(&manifest.hair.scalp, self.scalp_none_probability, rng);
        let eyebrows = pick_groom(&manifest.hair.eyebrows, rng);
        let beard = optional(&manifest.hair.beard, self.beard_none_probability, rng);
        let eyelashes = pick_groom(&manifest.hair.eyelashes, rng);
        let hair_colour = self.hair_colour.sample(rng);
        AssetChoice {
            texture,
            eye_colour,
            mouth,
            teeth,
            tongue,
            scalp,
            eyebrows,
            beard,
            eyelashes,
            hair_colour,
        }
    }
}
