//! The movement stick of the joystick condition: its deflection in the unit disk (x right, y up
//! on screen = the avatar's front, as the facing stick's) and the velocity it asks for, by the
//! table a joystick session's server hello announces ([`StickSpeeds`]). The browser sends the raw
//! deflection; the bot inverts the table to follow a finger gait's path at its speed.

use glam::Vec2;
use touchwalker_proto::StickSpeeds;

/// The deflection along one axis that asks for `speed_m_per_s`, by that axis' `[half, full]`
/// speeds (linear from the centre to half, then to full; capped at full deflection).
fn axis_deflection(speed_m_per_s: f32, [half, full]: [f32; 2]) -> f32 {
    if speed_m_per_s <= 0.0 || half <= 0.0 {
        return 0.0;
    }
    if speed_m_per_s <= half {
        0.5 * speed_m_per_s / half
    } else if full > half {
        (0.5 + 0.5 * (speed_m_per_s - half) / (full - half)).min(1.0)
    } else {
        1.0
    }
}

/// The stick deflection (x right, y front; unit disk) that asks for `velocity_m_per_s` (avatar
/// frame: x = left, z = front). Along an axis it is exact; between two axes the deflection is
/// interpolated by the direction's share of each (squared cosines), which the baseline's blend
/// space answers with about that speed.
pub fn stick_for_velocity(velocity_m_per_s: Vec2, speeds: &StickSpeeds) -> Vec2 {
    let speed = velocity_m_per_s.length();
    if speed < 1e-4 {
        return Vec2::ZERO;
    }
    let dir = velocity_m_per_s / speed;
    let front = if dir.y >= 0.0 { speeds.forward } else { speeds.backward };
    let side = if dir.x >= 0.0 { speeds.left } else { speeds.right };
    let (c2, s2) = (dir.y * dir.y, dir.x * dir.x);
    let deflection = c2 * axis_deflection(speed, front) + s2 * axis_deflection(speed, side);
    // Screen x is the avatar's right: its -x.
    Vec2::new(-dir.x, dir.y) * deflection.min(1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    const SPEEDS: StickSpeeds =
        StickSpeeds { forward: [1.5, 3.3], backward: [1.1, 1.35], left: [1.6, 2.0], right: [1.6, 2.0] };

    #[test]
    fn axis_speeds_invert_exactly_and_saturate_at_the_rim() {
        assert_eq!(stick_for_velocity(Vec2::new(0.0, 1.5), &SPEEDS), Vec2::new(0.0, 0.5));
        assert_eq!(stick_for_velocity(Vec2::new(0.0, 0.75), &SPEEDS), Vec2::new(0.0, 0.25));
        let run = stick_for_velocity(Vec2::new(0.0, 2.4), &SPEEDS);
        assert!((run.y - 0.75).abs() < 1e-5, "{run}");
        assert_eq!(stick_for_velocity(Vec2::new(0.0, 9.0), &SPEEDS), Vec2::new(0.0, 1.0));
        let left = stick_for_velocity(Vec2::new(0.4, 0.0), &SPEEDS);
        assert!(left.x < 0.0 && left.y == 0.0, "the avatar's left is the stick's -x: {left}");
        assert!(stick_for_velocity(Vec2::new(0.0, -0.6), &SPEEDS).y < 0.0);
        assert_eq!(stick_for_velocity(Vec2::ZERO, &SPEEDS), Vec2::ZERO);
    }
}
