//! Sampling 100,000 scene specs (no meshes) in parallel with a 53-dimensional, 8-component
//! full-covariance identity prior and the ICT-FaceKit expression names. Target: < 10 s.
//!
//! Run: `cargo bench -p facefit-sampler --bench scenes`

use facefit_sampler::{
    Asset, AssetManifest, CovarianceMatrix, CovarianceType, ExpressionLibrary, FaceTexture,
    HairLibrary, IdentityPrior, Libraries, LibraryFiles, PriorComponent, SamplerConfig,
    SceneSampler,
};

const ICT_EXPRESSIONS: &str = "browDown_L browDown_R browInnerUp_L browInnerUp_R browOuterUp_L \
    browOuterUp_R cheekPuff_L cheekPuff_R cheekSquint_L cheekSquint_R eyeBlink_L eyeBlink_R \
    eyeLookDown_L eyeLookDown_R eyeLookIn_L eyeLookIn_R eyeLookOut_L eyeLookOut_R eyeLookUp_L \
    eyeLookUp_R eyeSquint_L eyeSquint_R eyeWide_L eyeWide_R jawForward jawLeft jawOpen jawRight \
    mouthClose mouthDimple_L mouthDimple_R mouthFrown_L mouthFrown_R mouthFunnel mouthLeft \
    mouthLowerDown_L mouthLowerDown_R mouthPress_L mouthPress_R mouthPucker mouthRight \
    mouthRollLower mouthRollUpper mouthShrugLower mouthShrugUpper mouthSmile_L mouthSmile_R \
    mouthStretch_L mouthStretch_R mouthUpperUp_L mouthUpperUp_R noseSneer_L noseSneer_R";

fn sampler() -> SceneSampler {
    let names: Vec<String> = ICT_EXPRESSIONS
        .split_whitespace()
        .map(String::from)
        .collect();
    let k: usize = 53;
    let components = (0..8)
        .map(|c| PriorComponent {
            weight: 1.0 / 8.0,
            mean: (0..k).map(|j| ((c * k + j) as f64).sin()).collect(),
            covariance: CovarianceMatrix::Full(
                (0..k)
                    .map(|i| {
                        (0..k)
                            .map(|j| {
                                if i == j {
                                    1.0
                                } else {
                                    0.3f64.powi(i.abs_diff(j) as i32)
                                }
                            })
                            .collect()
                    })
                    .collect(),
            ),
        })
        .collect();
    let prior = IdentityPrior {
        version: 1,
        dim: k,
        covariance_type: CovarianceType::Full,
        sigma: Some(0.8),
        components,
        fit: None,
    };
    let a = |p: &str, n: usize| {
        (0..n)
            .map(|i| Asset {
                id: format!("{p}{i}"),
                path: format!("{p}/{i}"),
            })
            .collect::<Vec<_>>()
    };
    let assets = AssetManifest {
        version: 1,
        textures: (0..100)
            .map(|i| FaceTexture {
                id: format!("face{i}"),
                diffuse: format!("faces/{i}/albedo.png"),
                displacement_coarse: format!("faces/{i}/coarse.exr"),
                displacement_fine: format!("faces/{i}/fine.exr"),
                roughness: String::new(),
            })
            .collect(),
        eye_colours: a("iris", 20),
        mouth_textures: a("mouth", 3),
        teeth_textures: a("teeth", 5),
        tongue_textures: a("tongue", 3),
        hair: HairLibrary {
            scalp: a("scalp", 50),
            eyebrows: a("brows", 20),
            beard: a("beard", 20),
            eyelashes: a("lashes", 5),
        },
        hdris: AssetManifest::shared_hdris(std::path::Path::new("../shared/hdri")),
    };
    let config = SamplerConfig {
        identity_dim: k,
        expression_names: names.clone(),
        ..SamplerConfig::default()
    };
    let libraries = Libraries {
        prior,
        expressions: ExpressionLibrary::default_for(&names),
        assets,
        files: LibraryFiles::default(),
    };
    SceneSampler::new(&config, &libraries).expect("valid inputs")
}

/// 100,000 specs in parallel.
#[divan::bench(sample_count = 5, sample_size = 1)]
fn sample_100k_specs(bencher: divan::Bencher) {
    let s = sampler();
    bencher.bench_local(|| s.sample_batch(1, 0..100_000).len());
}

/// 100,000 specs sampled and serialised to JSON (what `facegen sample` writes).
#[divan::bench(sample_count = 3, sample_size = 1)]
fn sample_and_serialise_100k_specs(bencher: divan::Bencher) {
    use rayon::prelude::*;
    let s = sampler();
    bencher.bench_local(|| {
        s.sample_batch(1, 0..100_000)
            .par_iter()
            .map(|spec| serde_json::to_string(spec).expect("serialise").len())
            .sum::<usize>()
    });
}

fn main() {
    divan::main();
}
