//! Rotation forms: unit quaternions (glam), 3x3 matrices and the continuous 6D representation.
//!
//! 6D layout (shared with the Python trainer): the first two columns of the rotation matrix,
//! `[c0.x, c0.y, c0.z, c1.x, c1.y, c1.z]`; decoding is Gram-Schmidt: `a = norm(c0)`,
//! `b = norm(c1 - (a.c1) a)`, `c = a x b`.

use glam::{Mat3, Quat, Vec3};

/// Encodes a rotation as 6 numbers: the first two columns of its matrix.
pub fn quat_to_6d(q: Quat) -> [f32; 6] {
    let m = Mat3::from_quat(q);
    [m.x_axis.x, m.x_axis.y, m.x_axis.z, m.y_axis.x, m.y_axis.y, m.y_axis.z]
}

/// Decodes 6 numbers to a rotation matrix by Gram-Schmidt; `None` if degenerate or non-finite.
pub fn mat_from_6d(v: &[f32]) -> Option<Mat3> {
    let c0 = Vec3::new(v[0], v[1], v[2]);
    let c1 = Vec3::new(v[3], v[4], v[5]);
    let a = c0.try_normalize()?;
    let b = (c1 - a * a.dot(c1)).try_normalize()?;
    Some(Mat3::from_cols(a, b, a.cross(b)))
}

/// Decodes 6 numbers to a unit quaternion; `None` if degenerate or non-finite.
pub fn quat_from_6d(v: &[f32]) -> Option<Quat> {
    mat_from_6d(v).map(|m| Quat::from_mat3(&m).normalize())
}

/// Rotation about the world up axis (Y) by `heading_rad`; maps +Z to `(sin, 0, cos)`.
pub fn yaw(heading_rad: f32) -> Quat {
    Quat::from_rotation_y(heading_rad)
}

/// Wraps an angle to (-pi, pi].
pub fn wrap_angle(angle_rad: f32) -> f32 {
    let two_pi = std::f32::consts::TAU;
    let mut a = angle_rad % two_pi;
    if a > std::f32::consts::PI {
        a -= two_pi;
    } else if a <= -std::f32::consts::PI {
        a += two_pi;
    }
    a
}

/// Normalised linear interpolation from `from` toward `to` by `weight` (0 keeps `from`),
/// taking the short way round.
pub fn nlerp(from: Quat, to: Quat, weight: f32) -> Quat {
    let to = if from.dot(to) < 0.0 { -to } else { to };
    (from * (1.0 - weight) + to * weight).normalize()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn six_d_round_trips_random_rotations() {
        let mut seed = 1u32;
        let mut next = || {
            seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (seed >> 8) as f32 / (1u32 << 24) as f32 * 2.0 - 1.0
        };
        for _ in 0..1000 {
            let q = Quat::from_xyzw(next(), next(), next(), next()).normalize();
            let back = quat_from_6d(&quat_to_6d(q)).unwrap();
            assert!(q.dot(back).abs() > 1.0 - 1e-6, "{q:?} came back as {back:?}");
            let m = Mat3::from_quat(q);
            let m_back = mat_from_6d(&quat_to_6d(q)).unwrap();
            assert!((m - m_back).abs_diff_eq(Mat3::ZERO, 1e-6));
        }
    }

    #[test]
    fn degenerate_6d_is_refused() {
        assert!(quat_from_6d(&[0.0; 6]).is_none());
        assert!(quat_from_6d(&[1.0, 0.0, 0.0, 2.0, 0.0, 0.0]).is_none());
        assert!(quat_from_6d(&[f32::NAN, 0.0, 0.0, 0.0, 1.0, 0.0]).is_none());
    }

    #[test]
    fn yaw_maps_forward_to_heading() {
        let z = yaw(0.5) * Vec3::Z;
        assert!((z - Vec3::new(0.5f32.sin(), 0.0, 0.5f32.cos())).length() < 1e-6);
        assert!((wrap_angle(3.0 * std::f32::consts::PI) - std::f32::consts::PI).abs() < 1e-5);
    }
}
