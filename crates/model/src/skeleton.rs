//! The face skeleton: four joints (neck, the root; jaw, eye_l and eye_r, its children),
//! the Euler-angle convention, anatomical limits, and the joint regressor that makes joint
//! positions linear in identity.
//!
//! **Euler convention (the one place it is stated).** A joint's rotation from its angles
//! `γ = [a, b, c]` (radians) is `R(γ) = Rx(a) · Ry(b) · Rz(c)`, acting on column vectors,
//! where `Rx(a)` rotates by `a` about the model's +X axis (the model's left), `Ry` about +Y
//! (up) and `Rz` about +Z (out of the face), each right-handed. So `a` is pitch (positive
//! turns the face down: `Rx` maps +Z towards −Y), `b` is yaw (positive turns the face
//! towards +X, the model's left) and `c` is roll (positive tips +Y towards −X). Matrices
//! are row-major `[[T; 3]; 3]`; see [`euler_to_matrix`].
//!
//! **Joint positions.** Joint `j` sits at `t_j = Σ_v J[j, v] · x_v` where `x` is the identity
//! shape `V̄0 + Φα` (no expression) and the rows of the regressor `J` sum to 1, so the
//! skeleton follows the learned identity basis for free: `t_j = J_j V̄0 + (J_j Φ) α`.
//!
//! **Skin influences.** Skinning blends five frames per vertex: the static base (the body
//! below the neck: identity rotation, moved only by the global translation) and the four
//! joints. The base frame lets the neck bend while the cut at the bottom of the neck stays
//! with the body; without it "weights that fall off down the neck" would have nowhere to go.

use crate::scalar::Real;

/// Number of skeleton joints `J` (neck, jaw, eye_l, eye_r).
pub const N_JOINTS: usize = 4;
/// Number of skinning influences: the static base plus the [`N_JOINTS`] joints.
pub const N_INFLUENCES: usize = N_JOINTS + 1;
/// Joint names in storage order.
pub const JOINT_NAMES: [&str; N_JOINTS] = ["neck", "jaw", "eye_l", "eye_r"];
/// Parent of each joint (`None` = root, attached to the static base).
pub const JOINT_PARENTS: [Option<usize>; N_JOINTS] = [None, Some(0), Some(0), Some(0)];
/// Index of the neck joint.
pub const NECK: usize = 0;
/// Index of the jaw joint.
pub const JAW: usize = 1;
/// Index of the left-eye joint (the model's left, +X).
pub const EYE_L: usize = 2;
/// Index of the right-eye joint (−X).
pub const EYE_R: usize = 3;

/// One joint's angle limits, `[axis][lo, hi]` in radians, for the [`euler_to_matrix`]
/// angles.
pub type AngleLimits = [[f64; 2]; 3];

/// The skeleton: limits per joint and the joint regressor.
#[derive(Clone, Debug, PartialEq)]
pub struct Skeleton {
    /// `[J]` anatomical limits per joint (radians), see [`AngleLimits`].
    pub limits: [AngleLimits; N_JOINTS],
    /// `[J]` sparse rows of the joint regressor: `(vertex_idx, weight)`, weights sum to 1.
    pub regressor: [Vec<(u32, f64)>; N_JOINTS],
}

impl Skeleton {
    /// Default anatomical limits (degrees converted to radians): neck pitch ±45°, yaw ±70°,
    /// roll ±35°; jaw pitch from −2° (closed past rest) to 30° open, yaw and roll ±5°;
    /// eyes pitch ±30°, yaw ±40°, roll ±1° (eyes barely roll).
    pub fn default_limits() -> [AngleLimits; N_JOINTS] {
        let d = |lo: f64, hi: f64| [lo.to_radians(), hi.to_radians()];
        let eye = [d(-30.0, 30.0), d(-40.0, 40.0), d(-1.0, 1.0)];
        [
            [d(-45.0, 45.0), d(-70.0, 70.0), d(-35.0, 35.0)],
            [d(-2.0, 30.0), d(-5.0, 5.0), d(-5.0, 5.0)],
            eye,
            eye,
        ]
    }

    /// Joint positions `[J][3]` for an identity shape given as `[V][3]` positions.
    pub fn joint_positions<T: Real>(&self, shape: &[[T; 3]]) -> [[T; 3]; N_JOINTS] {
        let mut out = [[T::default(); 3]; N_JOINTS];
        for (j, row) in self.regressor.iter().enumerate() {
            for &(v, w) in row {
                let w = T::of(w);
                for c in 0..3 {
                    out[j][c] += w * shape[v as usize][c];
                }
            }
        }
        out
    }
}

/// Rotation matrix `R = Rx(a)·Ry(b)·Rz(c)` (row-major) for angles `[a, b, c]` in radians.
pub fn euler_to_matrix<T: Real>(angles: [T; 3]) -> [[T; 3]; 3] {
    let (sa, ca) = angles[0].sin_cos();
    let (sb, cb) = angles[1].sin_cos();
    let (sc, cc) = angles[2].sin_cos();
    // Rx·Ry·Rz multiplied out by hand; the test `euler_matches_product` checks it.
    [
        [cb * cc, -(cb * sc), sb],
        [sa * sb * cc + ca * sc, ca * cc - sa * sb * sc, -(sa * cb)],
        [sa * sc - ca * sb * cc, ca * sb * sc + sa * cc, ca * cb],
    ]
}

/// A rigid transform `x ↦ R x + t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rigid<T> {
    /// Rotation, row-major.
    pub rotation: [[T; 3]; 3],
    /// Translation (cm).
    pub translation: [T; 3],
}

impl<T: Real> Rigid<T> {
    /// The identity transform.
    pub fn identity() -> Self {
        let (o, z) = (T::of(1.0), T::default());
        Rigid {
            rotation: [[o, z, z], [z, o, z], [z, z, o]],
            translation: [z; 3],
        }
    }

    /// Rotation `R` about the pivot `p`: `x ↦ R (x − p) + p`.
    pub fn about(rotation: [[T; 3]; 3], pivot: [T; 3]) -> Self {
        let rp = mat_vec(&rotation, pivot);
        Rigid {
            rotation,
            translation: [pivot[0] - rp[0], pivot[1] - rp[1], pivot[2] - rp[2]],
        }
    }

    /// Applies the transform to a point.
    pub fn apply(&self, x: [T; 3]) -> [T; 3] {
        let r = mat_vec(&self.rotation, x);
        [
            r[0] + self.translation[0],
            r[1] + self.translation[1],
            r[2] + self.translation[2],
        ]
    }

    /// Composition `self ∘ other` (apply `other` first).
    pub fn compose(&self, other: &Rigid<T>) -> Rigid<T> {
        let mut rotation = [[T::default(); 3]; 3];
        for (i, row) in rotation.iter_mut().enumerate() {
            for (j, r) in row.iter_mut().enumerate() {
                for k in 0..3 {
                    *r += self.rotation[i][k] * other.rotation[k][j];
                }
            }
        }
        Rigid {
            rotation,
            translation: self.apply(other.translation),
        }
    }
}

fn mat_vec<T: Real>(m: &[[T; 3]; 3], x: [T; 3]) -> [T; 3] {
    [
        m[0][0] * x[0] + m[0][1] * x[1] + m[0][2] * x[2],
        m[1][0] * x[0] + m[1][1] * x[1] + m[1][2] * x[2],
        m[2][0] * x[0] + m[2][1] * x[1] + m[2][2] * x[2],
    ]
}

/// Global frames of the five skin influences `[base, neck, jaw, eye_l, eye_r]` for joint
/// angles `pose[j]` (radians) about joint positions `joints[j]`: the base is the identity,
/// each joint rotates about its own position and inherits its parent's frame
/// (`G_j = G_parent(j) ∘ (R_j about t_j)`). The global translation is not included.
pub fn rigid_transforms<T: Real>(
    pose: &[[T; 3]; N_JOINTS],
    joints: &[[T; 3]; N_JOINTS],
) -> [Rigid<T>; N_INFLUENCES] {
    let mut out = [Rigid::identity(); N_INFLUENCES];
    for j in 0..N_JOINTS {
        let local = Rigid::about(euler_to_matrix(pose[j]), joints[j]);
        let parent = JOINT_PARENTS[j].map_or(0, |p| p + 1);
        out[j + 1] = out[parent].compose(&local);
    }
    out
}

#[cfg(test)]
// Tests compare several 3-vectors component by component.
#[allow(clippy::needless_range_loop)]
mod tests {
    use super::*;
    use approx::assert_abs_diff_eq;

    fn mul(a: [[f64; 3]; 3], b: [[f64; 3]; 3]) -> [[f64; 3]; 3] {
        let mut c = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                for k in 0..3 {
                    c[i][j] += a[i][k] * b[k][j];
                }
            }
        }
        c
    }

    #[test]
    fn euler_matches_product() {
        // R = Rx(a)·Ry(b)·Rz(c), each elementary rotation written out directly.
        let (a, b, c): (f64, f64, f64) = (0.3, -0.7, 1.1);
        let rx = [
            [1.0, 0.0, 0.0],
            [0.0, a.cos(), -a.sin()],
            [0.0, a.sin(), a.cos()],
        ];
        let ry = [
            [b.cos(), 0.0, b.sin()],
            [0.0, 1.0, 0.0],
            [-b.sin(), 0.0, b.cos()],
        ];
        let rz = [
            [c.cos(), -c.sin(), 0.0],
            [c.sin(), c.cos(), 0.0],
            [0.0, 0.0, 1.0],
        ];
        let want = mul(mul(rx, ry), rz);
        let got = euler_to_matrix([a, b, c]);
        for i in 0..3 {
            for j in 0..3 {
                assert_abs_diff_eq!(got[i][j], want[i][j], epsilon = 1e-15);
            }
        }
    }

    #[test]
    fn child_inherits_parent_rotation() {
        let joints = [
            [0.0, -5.0, 0.0],
            [0.0, -3.0, 5.0],
            [3.0, 3.6, 8.0],
            [-3.0, 3.6, 8.0],
        ];
        let mut pose = [[0.0; 3]; N_JOINTS];
        pose[NECK] = [0.0, 0.5, 0.0];
        let g = rigid_transforms(&pose, &joints);
        // With only the neck rotated, every child frame equals the neck frame.
        for j in 2..N_INFLUENCES {
            assert_eq!(g[j], g[1]);
        }
        // The neck's pivot is fixed by its own rotation.
        let p = g[1].apply(joints[NECK]);
        for c in 0..3 {
            assert_abs_diff_eq!(p[c], joints[NECK][c], epsilon = 1e-12);
        }
    }
}
