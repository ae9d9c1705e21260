//! facefit-sampler (see the crate description).
