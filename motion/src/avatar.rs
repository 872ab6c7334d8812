//! The avatar frame {t} — the one definition of it.
//!
//! Origin: the pelvis projected on the ground (y = 0). Axes: y up; x along the hip line, pointing
//! from the right hip to the left hip (projected on the ground); z = x × y, the facing direction.
//! This is the paper's "x along the hip line, y up, z their cross product", with x oriented so that
//! {t} is a right-handed rotation whose z looks forward. So in avatar-local coordinates **+x is the
//! avatar's left and +z its front**. The heading θ is the yaw of z: z = (sin θ, 0, cos θ).

use glam::{Quat, Vec2, Vec3};
use serde::{Deserialize, Serialize};

/// A ground-plane frame: `world_from_avatar` as a position on the ground and a heading.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AvatarFrame {
    /// Origin on the ground, world (x, z), metres.
    pub origin_m: Vec2,
    /// Yaw of the facing direction, radians (0 faces world +Z).
    pub heading_rad: f32,
}

impl AvatarFrame {
    /// The frame at the world origin facing +Z.
    pub const IDENTITY: Self = Self { origin_m: Vec2::ZERO, heading_rad: 0.0 };

    /// The avatar frame of a pose from its pelvis and hip joint world positions.
    pub fn from_hips(pelvis_m: Vec3, left_hip_m: Vec3, right_hip_m: Vec3) -> Self {
        let across = left_hip_m - right_hip_m;
        // x = (cos θ, 0, -sin θ)
        let heading_rad = (-across.z).atan2(across.x);
        Self { origin_m: Vec2::new(pelvis_m.x, pelvis_m.z), heading_rad }
    }

    /// The rotation part of `world_from_avatar`.
    pub fn rotation(&self) -> Quat {
        Quat::from_rotation_y(self.heading_rad)
    }

    /// The facing direction (the z axis) on the ground, world (x, z).
    pub fn facing(&self) -> Vec2 {
        Vec2::new(self.heading_rad.sin(), self.heading_rad.cos())
    }

    /// A world point expressed in this frame.
    pub fn local_from_world_point(&self, world_m: Vec3) -> Vec3 {
        self.rotation().inverse() * (world_m - Vec3::new(self.origin_m.x, 0.0, self.origin_m.y))
    }

    /// A point of this frame expressed in world space.
    pub fn world_from_local_point(&self, local_m: Vec3) -> Vec3 {
        self.rotation() * local_m + Vec3::new(self.origin_m.x, 0.0, self.origin_m.y)
    }

    /// A world direction expressed in this frame.
    pub fn local_from_world_vector(&self, world: Vec3) -> Vec3 {
        self.rotation().inverse() * world
    }

    /// A ground point (world x, z) in this frame's (x, z).
    pub fn local_from_world_ground(&self, world_xz: Vec2) -> Vec2 {
        let p = self.local_from_world_point(Vec3::new(world_xz.x, 0.0, world_xz.y));
        Vec2::new(p.x, p.z)
    }

    /// A ground point of this frame's (x, z) in world (x, z).
    pub fn world_from_local_ground(&self, local_xz: Vec2) -> Vec2 {
        let p = self.world_from_local_point(Vec3::new(local_xz.x, 0.0, local_xz.y));
        Vec2::new(p.x, p.z)
    }

    /// `other` expressed in this frame: its origin as local (x, z) and its heading relative to ours.
    pub fn relative(&self, other: &AvatarFrame) -> (Vec2, f32) {
        (
            self.local_from_world_ground(other.origin_m),
            crate::rotation::wrap_angle(other.heading_rad - self.heading_rad),
        )
    }

    /// The frame reached by moving to local (x, z) `origin_local_m` and turning by `turn_rad`.
    pub fn compose(&self, origin_local_m: Vec2, turn_rad: f32) -> AvatarFrame {
        AvatarFrame {
            origin_m: self.world_from_local_ground(origin_local_m),
            heading_rad: crate::rotation::wrap_angle(self.heading_rad + turn_rad),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn avatar_frame_of_a_known_pose() {
        // Standing at (2, 0.9, 3) facing world +X with Y up: left = up × forward = -Z.
        let pelvis = Vec3::new(2.0, 0.9, 3.0);
        let left = pelvis + Vec3::new(0.0, 0.0, -0.1);
        let right = pelvis + Vec3::new(0.0, 0.0, 0.1);
        let frame = AvatarFrame::from_hips(pelvis, left, right);
        assert!((frame.facing() - Vec2::new(1.0, 0.0)).length() < 1e-6, "{:?}", frame.facing());
        assert_eq!(frame.origin_m, Vec2::new(2.0, 3.0));
        // One metre ahead is local +z, the left hip is local +x.
        let ahead = frame.local_from_world_point(Vec3::new(3.0, 0.0, 3.0));
        assert!((ahead - Vec3::new(0.0, 0.0, 1.0)).length() < 1e-6);
        let l = frame.local_from_world_point(left);
        assert!(l.x > 0.09 && l.z.abs() < 1e-6);
        let back = frame.world_from_local_point(ahead);
        assert!((back - Vec3::new(3.0, 0.0, 3.0)).length() < 1e-6);
    }

    #[test]
    fn relative_and_compose_are_inverse() {
        let a = AvatarFrame { origin_m: Vec2::new(1.0, -2.0), heading_rad: 0.7 };
        let b = AvatarFrame { origin_m: Vec2::new(1.5, -1.0), heading_rad: -2.9 };
        let (offset, turn) = a.relative(&b);
        let c = a.compose(offset, turn);
        assert!((c.origin_m - b.origin_m).length() < 1e-5);
        assert!(crate::rotation::wrap_angle(c.heading_rad - b.heading_rad).abs() < 1e-5);
    }
}
