//! facefit-model (see the crate description).
