//! The JSON the sampler writes validates against the schemas in data_schema/, and the
//! schemas reject documents that break them (so they are not vacuous).

mod support;

use facefit_sampler::{
    Asset, AssetManifest, CovarianceType, ExpressionLibrary, FaceTexture, GmmConfig, HairLibrary,
    IdentityPrior, Libraries, LibraryFiles, SamplerConfig, SceneSampler, fit,
};
use serde_json::Value;

fn schema(name: &str) -> jsonschema::Validator {
    let path = support::workspace_root().join("data_schema").join(name);
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let value: Value = serde_json::from_str(&text).unwrap();
    jsonschema::validator_for(&value)
        .unwrap_or_else(|e| panic!("{name} is not a valid schema: {e}"))
}

fn assert_valid(v: &jsonschema::Validator, doc: &Value, what: &str) {
    let errors: Vec<String> = v
        .iter_errors(doc)
        .map(|e| format!("{} at {}", e, e.instance_path()))
        .collect();
    assert!(errors.is_empty(), "{what}: {errors:#?}");
}

fn names() -> Vec<String> {
    [
        "eyeBlink_L",
        "eyeBlink_R",
        "eyeWide_L",
        "eyeWide_R",
        "mouthSmile_L",
        "mouthSmile_R",
        "jawOpen",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

fn manifest() -> AssetManifest {
    let a = |p: &str| {
        vec![Asset {
            id: format!("{p}0"),
            path: format!("{p}/0.png"),
        }]
    };
    AssetManifest {
        version: 1,
        textures: vec![FaceTexture {
            id: "face0".into(),
            diffuse: "a.png".into(),
            displacement_coarse: "c.exr".into(),
            displacement_fine: "f.exr".into(),
            roughness: String::new(),
        }],
        eye_colours: a("iris"),
        mouth_textures: a("mouth"),
        teeth_textures: a("teeth"),
        tongue_textures: a("tongue"),
        hair: HairLibrary {
            scalp: a("scalp"),
            eyebrows: a("brows"),
            beard: vec![],
            eyelashes: a("lashes"),
        },
        hdris: AssetManifest::shared_hdris(std::path::Path::new("hdri")),
    }
}

#[test]
fn prior_validates_against_its_schema() {
    let v = schema("prior.schema.json");
    let (x, _) = support::mixture_data(500, 3, 2, 5.0, 1);
    for covariance_type in [CovarianceType::Full, CovarianceType::Diag] {
        let config = GmmConfig {
            n_components: 2,
            covariance_type,
            ..GmmConfig::default()
        };
        let (m, report) = fit(x.as_ref(), &config).unwrap();
        let summary = facefit_sampler::PriorFitSummary {
            n_samples: 500,
            mean_log_likelihood: report.mean_log_likelihood,
            bic: m.bic(x.as_ref()).unwrap(),
            n_iter: report.n_iter,
            converged: report.converged,
            reg_covar: config.reg_covar,
            n_init: config.n_init,
        };
        let doc = serde_json::to_value(m.to_prior(Some(0.8), Some(summary))).unwrap();
        assert_valid(&v, &doc, "fitted prior");
    }
    assert_valid(
        &v,
        &serde_json::to_value(IdentityPrior::standard_normal(4)).unwrap(),
        "N(0, I)",
    );
    let mut bad = serde_json::to_value(IdentityPrior::standard_normal(4)).unwrap();
    bad["covariance_type"] = "tied".into();
    assert!(!v.is_valid(&bad));
    bad["covariance_type"] = "diag".into();
    bad["components"][0]["weight"] = 1.5.into();
    assert!(!v.is_valid(&bad));
}

#[test]
fn expression_library_validates_against_its_schema() {
    let v = schema("expression_library.schema.json");
    let doc = serde_json::to_value(ExpressionLibrary::default_for(&names())).unwrap();
    assert_valid(&v, &doc, "default library");
    let mut bad = doc.clone();
    bad["entries"][1]["weights"]["jawOpen"] = 1.2.into();
    assert!(!v.is_valid(&bad));
    let mut bad = doc;
    bad["entries"][0]["pose"] = serde_json::json!({ "tail": [0.0, 0.0, 0.0] });
    assert!(!v.is_valid(&bad));
}

#[test]
fn asset_manifest_validates_against_its_schema() {
    let v = schema("asset_manifest.schema.json");
    let doc = serde_json::to_value(manifest()).unwrap();
    assert_valid(&v, &doc, "manifest");
    let mut bad = doc;
    bad["eye_colours"] = serde_json::json!([]);
    assert!(!v.is_valid(&bad));
}

#[test]
fn scene_specs_validate_against_their_schema() {
    let v = schema("scene.schema.json");
    let mut config = SamplerConfig {
        identity_dim: 4,
        expression_names: names(),
        ..SamplerConfig::default()
    };
    config.assets.beard_none_probability = 1.0;
    let libraries = Libraries {
        prior: IdentityPrior::standard_normal(4),
        expressions: ExpressionLibrary::default_for(&names()),
        assets: manifest(),
        files: LibraryFiles::default(),
    };
    let sampler = SceneSampler::new(&config, &libraries).unwrap();
    for spec in sampler.sample_batch(5, 0..200) {
        assert_valid(&v, &serde_json::to_value(&spec).unwrap(), "scene");
    }
    let mut bad = serde_json::to_value(sampler.sample(5, 0)).unwrap();
    bad.as_object_mut().unwrap().remove("camera");
    assert!(!v.is_valid(&bad));
}
