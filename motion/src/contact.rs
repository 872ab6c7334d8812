//! Foot-contact labels. A foot is in contact when its foot point is lower than 0.10 m and slower
//! than 0.24 m/s (the paper's thresholds).
//!
//! The foot point is the midpoint of the ankle and toe joints: the ankle alone lifts early in
//! push-off and the toe alone lands late after a heel strike, while the midpoint sits under the
//! sole's centre, which is also where a fingertip presses in TouchWalker-UI.

use glam::Vec3;
use serde::{Deserialize, Serialize};

/// Thresholds for contact labels.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ContactThresholds {
    /// Foot point below this height (metres) ...
    pub height_m: f32,
    /// ... and slower than this (metres per second) is a contact.
    pub speed_m_per_s: f32,
}

impl Default for ContactThresholds {
    fn default() -> Self {
        Self { height_m: 0.10, speed_m_per_s: 0.24 }
    }
}

/// The foot point of one foot: the midpoint of ankle and toe.
pub fn foot_point(ankle_m: Vec3, toe_m: Vec3) -> Vec3 {
    (ankle_m + toe_m) * 0.5
}

/// Contact label per frame for one foot's trajectory sampled at `fps`. Speed is the backward
/// difference (the forward one on frame 0).
pub fn contact_labels(points_m: &[Vec3], fps: f32, thresholds: ContactThresholds) -> Vec<bool> {
    (0..points_m.len())
        .map(|t| {
            let speed = match (t, points_m.len()) {
                (_, 1) => 0.0,
                (0, _) => (points_m[1] - points_m[0]).length() * fps,
                _ => (points_m[t] - points_m[t - 1]).length() * fps,
            };
            points_m[t].y < thresholds.height_m && speed < thresholds.speed_m_per_s
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn synthetic_stepping_motion() {
        // 30 fps: planted for 10 frames, swinging (raised and moving 1.2 m/s) for 10, planted again.
        let fps = 30.0;
        let mut points = Vec::new();
        let mut x = 0.0;
        for t in 0..30 {
            let swing = (10..20).contains(&t);
            if swing {
                x += 1.2 / fps;
            }
            let height = if swing { 0.03 + 0.1 * ((t - 10) as f32 / 9.0 * std::f32::consts::PI).sin() } else { 0.03 };
            points.push(Vec3::new(x, height, 0.0));
        }
        let labels = contact_labels(&points, fps, ContactThresholds::default());
        assert!(labels[..10].iter().all(|c| *c));
        assert!(labels[10..20].iter().all(|c| !*c), "{labels:?}");
        assert!(labels[21..].iter().all(|c| *c));
        // Low but sliding fast is not a contact; still but high is not either.
        let sliding: Vec<Vec3> = (0..3).map(|t| Vec3::new(t as f32 * 0.02, 0.02, 0.0)).collect();
        assert!(contact_labels(&sliding, fps, ContactThresholds::default()).iter().all(|c| !*c));
        let high = vec![Vec3::new(0.0, 0.3, 0.0); 3];
        assert!(contact_labels(&high, fps, ContactThresholds::default()).iter().all(|c| !*c));
    }
}
