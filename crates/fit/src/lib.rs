//! facefit-fit (see the crate description).
