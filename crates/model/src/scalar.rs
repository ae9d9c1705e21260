//! The floating-point types the forward pass runs in: `f32` (fast batches) and `f64`
//! (training, tests). Model files always hold `f64`; an [`crate::Evaluator`] converts once.

use std::ops::{Add, AddAssign, Div, Mul, Neg, Sub};

/// A real scalar the forward pass is generic over; implemented for `f32` and `f64`.
pub trait Real:
    faer::traits::RealField
    + Copy
    + Send
    + Sync
    + Default
    + PartialOrd
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + AddAssign
    + 'static
{
    /// Converts from `f64` (rounding for `f32`).
    fn of(x: f64) -> Self;
    /// Converts to `f64` exactly.
    fn to_f64(self) -> f64;
    /// Sine and cosine, in one call.
    fn sin_cos(self) -> (Self, Self);
}

impl Real for f64 {
    fn of(x: f64) -> Self {
        x
    }
    fn to_f64(self) -> f64 {
        self
    }
    fn sin_cos(self) -> (Self, Self) {
        f64::sin_cos(self)
    }
}

impl Real for f32 {
    fn of(x: f64) -> Self {
        x as f32
    }
    fn to_f64(self) -> f64 {
        self as f64
    }
    fn sin_cos(self) -> (Self, Self) {
        f32::sin_cos(self)
    }
}
