//! facefit-sampler: the identity prior (a Gaussian mixture fitted by EM over the per-scan
//! identity coefficients α) and independent, seeded sampling of everything else a
//! synthetic image needs (expression, pose and gaze, assets, lighting, camera) into scene
//! specs that the renderer reads.
//!
//! The crate gets plain data (names, dimensions, limits) and knows nothing of meshes or of
//! the model crate; it never prints and never touches the file system except in the
//! explicit `*_json_file` helpers. Scene `i` of seed `s` depends only on `(s, i)`.

pub mod error;
pub mod gmm;
pub mod prior;

pub use error::{Result, SamplerError};
pub use gmm::{
    BicRow, BicSelection, CovarianceType, Covariances, FitReport, GaussianMixture, GmmConfig,
    InitMethod, em_step, fit, select_by_bic,
};
pub use prior::{
    CovarianceMatrix, IdentityPrior, PriorComponent, PriorFitSummary, PriorSampler, SEED_SIGMA,
};
