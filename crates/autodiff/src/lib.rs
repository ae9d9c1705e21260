//! facefit-autodiff (see the crate description).
