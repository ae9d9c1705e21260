//! facefit-sampler: the identity prior (a Gaussian mixture fitted by EM over the per-scan
//! identity coefficients α) and independent, seeded sampling of everything else a
//! synthetic image needs (expression, pose and gaze, assets, lighting, camera) into scene
//! specs that the renderer reads.
//!
//! The crate gets plain data (names, dimensions, limits) and knows nothing of meshes or of
//! the model crate; it never prints and never touches the file system except in the
//! explicit `*_json_file` helpers. Scene `i` of seed `s` depends only on `(s, i)`.

pub mod assets;
pub mod camera;
pub mod error;
pub mod expression;
pub mod gmm;
pub mod lighting;
pub mod pose;
pub mod prior;
pub mod scene;
pub mod truncated;

pub use assets::{
    Asset, AssetChoice, AssetConfig, AssetManifest, FaceTexture, GroomChoice, HairColour,
    HairColourConfig, HairLibrary, SHARED_HDRI_NAMES,
};
pub use camera::{
    Camera, CameraConfig, Illumination, LightingConfig, MAX_RESOLUTION, MAX_SAMPLES,
    MIN_RESOLUTION, RenderDevice, RenderSettings,
};
pub use error::{Result, SamplerError};
pub use expression::{ExpressionEntry, ExpressionLibrary};
pub use gmm::{
    BicRow, BicSelection, CovarianceType, Covariances, DegenerateComponent, FitReport,
    GaussianMixture, GmmConfig, InitMethod, em_step, fit, max_supported_components,
    min_samples_per_component, select_by_bic,
};
pub use lighting::{
    NEGATIVE_RADIANCE_TOLERANCE, Panorama, Sh2, SkyMoments, irradiance, irradiance_of_texels,
    sh2_basis,
};
pub use pose::{
    AngleDistribution, EyelidConfig, EyelidCorrection, JOINT_NAMES, Pose, PoseConfig, sample_pose,
};
pub use prior::{
    CovarianceMatrix, IdentityPrior, PriorComponent, PriorFitSummary, PriorSampler, SEED_SIGMA,
};
pub use scene::{
    ExpressionChoice, Libraries, LibraryFiles, ModelRef, SCENE_VERSION, SamplerConfig,
    SceneSampler, SceneSpec, sample_scene, sample_scenes,
};
pub use truncated::TruncatedNormal;
