//! Deriving a rig from data: least-squares sphere fits (eye centres), rigid fits of a
//! blend shape's displacement (the jaw hinge), per-vertex weights that explain a blend shape
//! by a rotation, and minimum-norm joint-regressor rows.
//!
//! * Sphere fit: minimise `Σ (‖x‖² − 2 c·x − d)²` over `(c, d)` (linear), radius
//!   `r = √(d + ‖c‖²)`; the residual reported is the RMS of `‖x − c‖ − r`.
//! * Rigid fit (Kabsch): `min Σ ‖R p + t − q‖²` via the SVD of the 3×3 cross-covariance.
//! * Regressor row: the minimum-norm weights `w` with `Σ w = 1` and `Σ w_v x_v = t`, i.e.
//!   `w = Aᵀ (A Aᵀ)⁻¹ b` for `A = [1ᵀ; Xᵀ]` (`4 × n`), `b = [1; t]`: exact on the template
//!   and translation-covariant, so joints follow any identity shape.

use nalgebra::{Matrix3, Matrix4, Vector3, Vector4};

/// A fitted sphere.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sphere {
    /// Centre (cm).
    pub centre: [f64; 3],
    /// Radius (cm).
    pub radius: f64,
    /// RMS of `‖x − c‖ − r` over the fitted points (cm).
    pub rms_residual: f64,
}

/// Least-squares sphere through `points` (at least 4, not coplanar).
pub fn fit_sphere(points: &[[f64; 3]]) -> Option<Sphere> {
    let mut ata = Matrix4::<f64>::zeros();
    let mut atb = Vector4::<f64>::zeros();
    for p in points {
        let row = Vector4::new(2.0 * p[0], 2.0 * p[1], 2.0 * p[2], 1.0);
        let y = p[0] * p[0] + p[1] * p[1] + p[2] * p[2];
        ata += row * row.transpose();
        atb += row * y;
    }
    let s = ata.lu().solve(&atb)?;
    let c = Vector3::new(s[0], s[1], s[2]);
    let radius = (s[3] + c.norm_squared()).max(0.0).sqrt();
    let ss: f64 = points
        .iter()
        .map(|p| ((Vector3::from(*p) - c).norm() - radius).powi(2))
        .sum();
    Some(Sphere {
        centre: c.into(),
        radius,
        rms_residual: (ss / points.len() as f64).sqrt(),
    })
}

/// A rigid motion `q ≈ R p + t` fitted to point pairs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RigidFit {
    /// Rotation, row-major.
    pub rotation: [[f64; 3]; 3],
    /// Translation (cm).
    pub translation: [f64; 3],
    /// RMS residual `‖R p + t − q‖` (cm).
    pub rms_residual: f64,
    /// Whether the best orthogonal map from `p` to `q` is a reflection (`det H < 0` for the
    /// cross-covariance `H = Σ (p − p̄)(q − q̄)ᵀ`): `q` is a mirror image of `p`, which no
    /// rotation fits (`rotation` is then the best proper rotation, with a large residual).
    pub mirrored: bool,
}

/// Kabsch fit of `q ≈ R p + t` (at least 3 non-collinear pairs).
pub fn fit_rigid(p: &[[f64; 3]], q: &[[f64; 3]]) -> RigidFit {
    let n = p.len() as f64;
    let mean = |x: &[[f64; 3]]| {
        x.iter()
            .fold(Vector3::zeros(), |a, v| a + Vector3::from(*v))
            / n
    };
    let (cp, cq) = (mean(p), mean(q));
    let mut h = Matrix3::<f64>::zeros();
    for (a, b) in p.iter().zip(q) {
        h += (Vector3::from(*a) - cp) * (Vector3::from(*b) - cq).transpose();
    }
    let svd = h.svd(true, true);
    let (u, vt) = (svd.u.expect("u requested"), svd.v_t.expect("v requested"));
    let d = (vt.transpose() * u.transpose()).determinant().signum();
    let r = vt.transpose() * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose();
    let t = cq - r * cp;
    let ss: f64 = p
        .iter()
        .zip(q)
        .map(|(a, b)| (r * Vector3::from(*a) + t - Vector3::from(*b)).norm_squared())
        .sum();
    RigidFit {
        rotation: std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)])),
        translation: t.into(),
        rms_residual: (ss / n).sqrt(),
        mirrored: h.determinant() < 0.0,
    }
}

/// A rotation about a hinge, read from a rigid motion: unit axis, angle (radians) and the
/// point on the axis closest to the plane `x = 0` (the model's mid-sagittal plane).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hinge {
    /// Unit rotation axis.
    pub axis: [f64; 3],
    /// Rotation angle about `axis` (radians, right-handed).
    pub angle: f64,
    /// Pivot on the axis (cm).
    pub pivot: [f64; 3],
}

/// The hinge of a rigid motion: its rotation axis and a pivot `p` on it with
/// `(I − R) p = t` in the least-squares sense (the screw component along the axis, which a
/// pure rotation cannot produce, is dropped).
pub fn hinge_of(fit: &RigidFit) -> Hinge {
    let r = Matrix3::from_fn(|i, j| fit.rotation[i][j]);
    let t = Vector3::from(fit.translation);
    let angle = ((r.trace() - 1.0) / 2.0).clamp(-1.0, 1.0).acos();
    let axis = Vector3::new(
        r[(2, 1)] - r[(1, 2)],
        r[(0, 2)] - r[(2, 0)],
        r[(1, 0)] - r[(0, 1)],
    )
    .normalize();
    // (I − R) is singular along the axis: its pseudo-inverse gives the pivot closest to 0.
    let m = Matrix3::identity() - r;
    let t_perp = t - axis * axis.dot(&t);
    let p0 = m.pseudo_inverse(1e-9).expect("3×3 pseudo-inverse") * t_perp;
    let s = if axis[0].abs() > 1e-6 {
        -p0[0] / axis[0]
    } else {
        0.0
    };
    Hinge {
        axis: axis.into(),
        angle,
        pivot: (p0 + axis * s).into(),
    }
}

/// Minimum-norm regressor weights over `points` that reproduce `target` exactly (see the
/// module docs). `None` when the points are degenerate (coplanar).
pub fn regressor_weights(points: &[[f64; 3]], target: [f64; 3]) -> Option<Vec<f64>> {
    let mut aat = Matrix4::<f64>::zeros();
    for p in points {
        let a = Vector4::new(1.0, p[0], p[1], p[2]);
        aat += a * a.transpose();
    }
    let y = aat
        .lu()
        .solve(&Vector4::new(1.0, target[0], target[1], target[2]))?;
    Some(
        points
            .iter()
            .map(|p| y.dot(&Vector4::new(1.0, p[0], p[1], p[2])))
            .collect(),
    )
}

/// Rotation matrix (row-major) about a unit `axis` by `angle` (Rodrigues).
pub fn axis_angle(axis: [f64; 3], angle: f64) -> [[f64; 3]; 3] {
    let r = nalgebra::Rotation3::from_axis_angle(
        &nalgebra::Unit::new_normalize(Vector3::from(axis)),
        angle,
    );
    std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)]))
}

/// Euler angles `[a, b, c]` with `Rx(a)·Ry(b)·Rz(c) = R` (see [`crate::skeleton`]), for
/// `|b| < 90°`.
pub fn matrix_to_euler(r: &[[f64; 3]; 3]) -> [f64; 3] {
    // From the product written out in `skeleton::euler_to_matrix`: r02 = sin b,
    // r12 = −sin a cos b, r22 = cos a cos b, r01 = −cos b sin c, r00 = cos b cos c.
    let b = r[0][2].clamp(-1.0, 1.0).asin();
    let a = (-r[1][2]).atan2(r[2][2]);
    let c = (-r[0][1]).atan2(r[0][0]);
    [a, b, c]
}

#[cfg(test)]
// Tests compare several 3-vectors component by component.
#[allow(clippy::needless_range_loop)]
mod tests {
    use super::*;
    use crate::skeleton::euler_to_matrix;
    use approx::assert_abs_diff_eq;

    #[test]
    fn sphere_fit_recovers_a_sampled_sphere() {
        let (c, r) = ([1.0, -2.0, 3.0], 1.5);
        let pts: Vec<[f64; 3]> = (0..200)
            .map(|i| {
                let (th, ph) = (i as f64 * 0.37, i as f64 * 0.11);
                [
                    c[0] + r * th.sin() * ph.cos(),
                    c[1] + r * th.sin() * ph.sin(),
                    c[2] + r * th.cos(),
                ]
            })
            .collect();
        let s = fit_sphere(&pts).unwrap();
        for k in 0..3 {
            assert_abs_diff_eq!(s.centre[k], c[k], epsilon = 1e-9);
        }
        assert_abs_diff_eq!(s.radius, r, epsilon = 1e-9);
        assert!(s.rms_residual < 1e-9);
    }

    #[test]
    fn hinge_recovers_rotation_about_a_pivot() {
        let (axis, angle, pivot) = ([1.0, 0.0, 0.0], 0.3, [0.0, -4.0, 1.0]);
        let r = axis_angle(axis, angle);
        let pts: Vec<[f64; 3]> = (0..50)
            .map(|i| {
                [
                    i as f64 * 0.1 - 2.0,
                    (i % 7) as f64 - 8.0,
                    (i % 5) as f64 + 3.0,
                ]
            })
            .collect();
        let moved: Vec<[f64; 3]> = pts
            .iter()
            .map(|p| {
                let d = [p[0] - pivot[0], p[1] - pivot[1], p[2] - pivot[2]];
                std::array::from_fn(|i| (0..3).map(|j| r[i][j] * d[j]).sum::<f64>() + pivot[i])
            })
            .collect();
        let h = hinge_of(&fit_rigid(&pts, &moved));
        assert_abs_diff_eq!(h.angle, angle, epsilon = 1e-9);
        for k in 0..3 {
            assert_abs_diff_eq!(h.axis[k], axis[k], epsilon = 1e-9);
            assert_abs_diff_eq!(h.pivot[k], pivot[k], epsilon = 1e-7);
        }
    }

    proptest::proptest! {
        /// A rigid motion of a point cloud is fitted exactly and is not a mirror; the same
        /// cloud with any one axis flipped (or all three) is a mirror image.
        #[test]
        fn rigid_fit_tells_rotations_from_mirror_images(
            e in proptest::array::uniform3(-3.0f64..3.0),
            t in proptest::array::uniform3(-10.0f64..10.0),
            seed in 0u64..1000,
            flip in 0usize..4,
        ) {
            let mut x = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            let mut next = || {
                x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                (x >> 11) as f64 / (1u64 << 53) as f64 * 4.0 - 2.0
            };
            let pts: Vec<[f64; 3]> = (0..40).map(|_| [next(), next(), next()]).collect();
            let r = euler_to_matrix(e);
            let moved: Vec<[f64; 3]> = pts
                .iter()
                .map(|p| std::array::from_fn(|i| (0..3).map(|j| r[i][j] * p[j]).sum::<f64>() + t[i]))
                .collect();
            let fit = fit_rigid(&pts, &moved);
            proptest::prop_assert!(!fit.mirrored);
            proptest::prop_assert!(fit.rms_residual < 1e-9, "residual {}", fit.rms_residual);
            let mirror: Vec<[f64; 3]> = moved
                .iter()
                .map(|q| std::array::from_fn(|i| if flip == 3 || i == flip { -q[i] } else { q[i] }))
                .collect();
            let fit = fit_rigid(&pts, &mirror);
            proptest::prop_assert!(fit.mirrored);
            proptest::prop_assert!(fit.rms_residual > 0.1, "residual {}", fit.rms_residual);
        }
    }

    #[test]
    fn regressor_reproduces_target_and_sums_to_one() {
        let pts: Vec<[f64; 3]> = (0..30)
            .map(|i| [(i as f64).sin(), (i as f64 * 1.3).cos(), i as f64 * 0.1])
            .collect();
        let target = [0.2, -0.1, 1.0];
        let w = regressor_weights(&pts, target).unwrap();
        assert_abs_diff_eq!(w.iter().sum::<f64>(), 1.0, epsilon = 1e-12);
        for k in 0..3 {
            assert_abs_diff_eq!(
                pts.iter().zip(&w).map(|(p, w)| p[k] * w).sum::<f64>(),
                target[k],
                epsilon = 1e-10
            );
        }
    }

    #[test]
    fn euler_round_trip() {
        let e = [0.3, -0.4, 0.2];
        let back = matrix_to_euler(&euler_to_matrix(e));
        for k in 0..3 {
            assert_abs_diff_eq!(back[k], e[k], epsilon = 1e-12);
        }
    }
}
