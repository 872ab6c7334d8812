//! The touch region's contract: the square region of the screen that stands for a ground patch
//! centred on the avatar (region <-> avatar frame, its size in cm), the facing joystick's response
//! curve (deflection <-> turn), and the snapshot of the screen's touches a trace line or a
//! synthesized gait holds. The client's TouchWalker-UI, the recording exporter and the offline
//! tools all map through these; `touch_trace` writes and reads them as files.
//!
//! Touch positions are in normalised region coordinates: `(0, 0)` is the region's bottom-left
//! corner, `(1, 1)` its top-right, y grows upwards and "up" on screen is the avatar's front.

use glam::Vec2;

/// The square touch region and the square ground patch it stands for, centred on the avatar.
///
/// The region's centre is the avatar origin; screen right is the avatar's right (avatar-local
/// **-x**) and screen up its front (+z).
///
/// # The default scale: 2 m of ground across the region
/// A person walking at 1.2 m/s with 2 steps/s keeps each foot down for about 0.57 s, so a stance
/// foot travels about 0.68 m relative to the body per step (it lands ~0.34 m ahead of the pelvis
/// and lifts ~0.34 m behind; the server's synthetic walk uses exactly these numbers). A fingertip
/// planted on the paper's pad (4.25 cm per side, 6 cm across its diagonal) slides about a third
/// of the side during its stance, ~1.4 cm, so 0.68 m / 1.4 cm ≈ 0.47 m of ground per finger
/// centimetre, i.e. 4.25 cm × 0.47 m/cm ≈ 2.0 m across the region. With 2 m the region reaches 1 m ahead, behind and to each side, which holds a long
/// running stride, and its farthest point (a corner, 1.41 m away) stays inside the server's
/// default `max_foot_distance_m` of 1.5 m, so no touch inside the region is refused.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TouchRegion {
    /// Side of the square ground patch the region covers (m).
    pub ground_side_m: f32,
    /// Side of the region on the screen (cm); the browser sizes the region from it.
    pub physical_side_cm: f32,
}

impl Default for TouchRegion {
    fn default() -> Self {
        Self { ground_side_m: Self::DEFAULT_GROUND_SIDE_M, physical_side_cm: Self::DEFAULT_PHYSICAL_SIDE_CM }
    }
}

impl TouchRegion {
    /// Ground covered by the region by default (m); see the type's documentation.
    pub const DEFAULT_GROUND_SIDE_M: f32 = 2.0;
    /// The paper's region size on screen (cm per side; its diagonal is 6 cm).
    pub const DEFAULT_PHYSICAL_SIDE_CM: f32 = 4.25;
    /// Smallest and largest scale a user may give the on-screen region (the paper's ×0.5..×1.5).
    pub const SCALE_RANGE: (f32, f32) = (0.5, 1.5);

    /// The default region with its on-screen size scaled by `scale` (clamped to
    /// [`Self::SCALE_RANGE`]). The ground patch stays the same: a larger pad means larger finger
    /// strokes for the same foot strides.
    pub fn scaled(scale: f32) -> Self {
        let (lo, hi) = Self::SCALE_RANGE;
        let scale = if scale.is_finite() { scale.clamp(lo, hi) } else { 1.0 };
        Self { physical_side_cm: Self::DEFAULT_PHYSICAL_SIDE_CM * scale, ..Self::default() }
    }

    /// Metres of ground per centimetre of finger travel.
    pub fn ground_m_per_finger_cm(&self) -> f32 {
        self.ground_side_m / self.physical_side_cm
    }

    /// True if a region position lies inside the region (edges included).
    pub fn contains(&self, region_pos: Vec2) -> bool {
        (0.0..=1.0).contains(&region_pos.x) && (0.0..=1.0).contains(&region_pos.y)
    }

    /// Avatar-local ground position (x = left, z = front, m) of a region position.
    pub fn avatar_from_region(&self, region_pos: Vec2) -> Vec2 {
        let centred = region_pos - Vec2::splat(0.5);
        Vec2::new(-centred.x, centred.y) * self.ground_side_m
    }

    /// Region position of an avatar-local ground position (for drawing markers); may fall
    /// outside `[0, 1]²`.
    pub fn region_from_avatar(&self, avatar_m: Vec2) -> Vec2 {
        let centred = avatar_m / self.ground_side_m;
        Vec2::new(-centred.x, centred.y) + Vec2::splat(0.5)
    }
}

/// The facing joystick: its sideways deflection turns the avatar, at a rate a person can steer.
///
/// Response: only the horizontal deflection `x` counts (pushing up or down neither turns nor
/// hinders a turn). Within the dead zone (`|x| ≤ dead_zone`) there is no target and the heading is
/// kept. Beyond it `u = (|x| − dead_zone) / (1 − dead_zone)` rises from 0 to 1 and the turn asked
/// for is `max_turn_rad × u × (LINEAR_SHARE + (1 − LINEAR_SHARE) × u)`: gentle near the centre for
/// fine corrections, [`MAX_TURN_RATE_RAD_PER_S`] (90°/s) at the rim. With the defaults at 30 Hz a
/// half push (`|x| = 0.5`) asks for ≈ 26°/s, a full push for 90°/s. Pushed left turns left.
///
/// The server takes the target relative to the current heading and turns toward it by at most its
/// `max_turn_rad_per_tick` each step, so the value is a turn per step (held, it keeps turning);
/// released, the server stops the turn where the heading is (`server/src/runtime/engine.rs`).
/// [`FacingJoystick::for_server`] sets `max_turn_rad` from a server hello's tick rate and limit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FacingJoystick {
    /// Sideways deflections up to this (fraction of the radius) give no target.
    pub dead_zone: f32,
    /// Heading change asked for at full deflection (rad per step).
    pub max_turn_rad: f32,
}

/// The fastest turn the facing joystick asks for (rad/s): 90°/s, a brisk turn on the spot.
pub const MAX_TURN_RATE_RAD_PER_S: f32 = std::f32::consts::FRAC_PI_2;
/// The linear part of the joystick's response curve (the rest is quadratic).
pub const LINEAR_SHARE: f32 = 0.5;
/// The tick rate the default joystick assumes (Hz), the shipped server's.
const DEFAULT_TICK_HZ: f32 = 30.0;

impl Default for FacingJoystick {
    fn default() -> Self {
        Self { dead_zone: 0.15, max_turn_rad: MAX_TURN_RATE_RAD_PER_S / DEFAULT_TICK_HZ }
    }
}

impl FacingJoystick {
    /// The default joystick for a server stepping `tick_hz` times a second that turns at most
    /// `limit_rad_per_tick` a step: [`MAX_TURN_RATE_RAD_PER_S`] at full deflection, or the
    /// server's limit if that is lower. Unusable values keep the default.
    pub fn for_server(tick_hz: f32, limit_rad_per_tick: f32) -> Self {
        let mut stick = Self::default();
        if tick_hz.is_finite() && tick_hz > 0.0 {
            stick.max_turn_rad = MAX_TURN_RATE_RAD_PER_S / tick_hz;
        }
        if limit_rad_per_tick.is_finite() && limit_rad_per_tick > 0.0 {
            stick.max_turn_rad = stick.max_turn_rad.min(limit_rad_per_tick);
        }
        stick
    }

    /// Share of the full turn (0..=1) at `u`, the deflection beyond the dead zone (0..=1).
    fn curve(u: f32) -> f32 {
        u * (LINEAR_SHARE + (1.0 - LINEAR_SHARE) * u)
    }

    /// Target heading change for a deflection (rad, positive = left); `None` in the dead zone.
    pub fn turn_rad(&self, deflection: Vec2) -> Option<f32> {
        let sideways = deflection.x.clamp(-1.0, 1.0);
        if !sideways.is_finite() || sideways.abs() <= self.dead_zone {
            return None;
        }
        let u = ((sideways.abs() - self.dead_zone) / (1.0 - self.dead_zone).max(f32::EPSILON)).min(1.0);
        // Screen left (-x) is a left turn (positive).
        Some(-sideways.signum() * Self::curve(u) * self.max_turn_rad)
    }

    /// The deflection (straight sideways) that asks for `turn_rad`, capped at the rim: the
    /// inverse of [`Self::turn_rad`], for writing recorded turns as touch traces. Zero for none.
    pub fn deflection_for_turn(&self, turn_rad: Option<f32>) -> Vec2 {
        let Some(turn) = turn_rad.filter(|t| t.is_finite() && *t != 0.0) else {
            return Vec2::ZERO;
        };
        if self.max_turn_rad <= 0.0 {
            return Vec2::ZERO;
        }
        let share = (turn.abs() / self.max_turn_rad).min(1.0);
        // Solve (1 - L) u² + L u = share for u ≥ 0.
        let l = LINEAR_SHARE;
        let u = if l >= 1.0 { share } else { (-l + (l * l + 4.0 * (1.0 - l) * share).sqrt()) / (2.0 * (1.0 - l)) };
        let x = self.dead_zone + u * (1.0 - self.dead_zone);
        Vec2::new(-turn.signum() * x.min(1.0), 0.0)
    }
}

/// A snapshot of the screen's touches at one time: what a trace line or a synthesized gait holds.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TouchFrame {
    /// When the snapshot was taken (s, any origin).
    pub time_secs: f64,
    /// Every touch down in or near the region: `(id, region position)`.
    pub touches: Vec<(u32, Vec2)>,
    /// Facing joystick deflection (unit disc, x right, y up); zero when untouched.
    pub joystick: Vec2,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn corners_and_centre_map_to_the_ground_patch() {
        let region = TouchRegion::default();
        let half = region.ground_side_m / 2.0;
        let cases = [
            (Vec2::new(0.5, 0.5), Vec2::ZERO),
            (Vec2::new(0.0, 0.0), Vec2::new(half, -half)), // bottom-left: avatar's left, behind
            (Vec2::new(1.0, 0.0), Vec2::new(-half, -half)), // bottom-right: right, behind
            (Vec2::new(0.0, 1.0), Vec2::new(half, half)),  // top-left: left, ahead
            (Vec2::new(1.0, 1.0), Vec2::new(-half, half)), // top-right: right, ahead
        ];
        for (region_pos, avatar_m) in cases {
            let got = region.avatar_from_region(region_pos);
            assert!((got - avatar_m).length() < 1e-6, "{region_pos} -> {got}, wanted {avatar_m}");
            let back = region.region_from_avatar(got);
            assert!((back - region_pos).length() < 1e-6, "{avatar_m} -> {back}, wanted {region_pos}");
        }
        let odd = Vec2::new(0.13, 0.77);
        assert!((region.region_from_avatar(region.avatar_from_region(odd)) - odd).length() < 1e-6);
    }

    #[test]
    fn a_natural_finger_stance_slide_is_a_natural_foot_stance() {
        let region = TouchRegion::default();
        // 1.4 cm of finger slide on the 4.25 cm pad.
        let slide_m = region.ground_m_per_finger_cm() * 1.4;
        assert!((0.6..=0.75).contains(&slide_m), "{slide_m} m");
        let far_corner_m = region.avatar_from_region(Vec2::ONE).length();
        assert!(far_corner_m < 1.5, "corners stay within the server's foot distance limit: {far_corner_m}");
        assert_eq!(TouchRegion::scaled(3.0).physical_side_cm, 4.25 * 1.5);
        assert_eq!(TouchRegion::scaled(0.5).ground_side_m, region.ground_side_m);
    }

    #[test]
    fn joystick_dead_zone_gives_no_target() {
        let stick = FacingJoystick::default();
        assert_eq!(stick.turn_rad(Vec2::ZERO), None);
        assert_eq!(stick.turn_rad(Vec2::new(-0.1, 0.1)), None);
        assert!(stick.turn_rad(Vec2::new(-0.5, 0.0)).is_some());
    }

    #[test]
    fn joystick_left_turns_left_and_right_turns_right() {
        let stick = FacingJoystick::default();
        let left = stick.turn_rad(Vec2::new(-1.0, 0.0)).unwrap();
        let right = stick.turn_rad(Vec2::new(1.0, 0.0)).unwrap();
        assert!((left - stick.max_turn_rad).abs() < 1e-6, "{left}");
        assert!((right + stick.max_turn_rad).abs() < 1e-6, "{right}");
        let half_left = stick.turn_rad(Vec2::new(-0.6, 0.0)).unwrap();
        assert!(half_left > 0.0 && half_left < left, "a smaller push turns less: {half_left}");
        assert_eq!(stick.turn_rad(Vec2::new(0.0, 1.0)), None, "straight up keeps the heading");
        assert_eq!(stick.turn_rad(Vec2::new(0.05, -1.0)), None, "straight down too");
        let up_left = stick.turn_rad(Vec2::new(-0.6, 0.6)).unwrap();
        assert!((up_left - half_left).abs() < 1e-6, "only the sideways push counts: {up_left}");
    }

    #[test]
    fn joystick_rates_follow_the_documented_curve() {
        let stick = FacingJoystick::default();
        let rate_deg = |x: f32| stick.turn_rad(Vec2::new(-x, 0.0)).unwrap_or(0.0) * 30.0 * 180.0 / std::f32::consts::PI;
        assert!((rate_deg(1.0) - 90.0).abs() < 1e-3, "full push: {} deg/s", rate_deg(1.0));
        assert!((20.0..32.0).contains(&rate_deg(0.5)), "half push: {} deg/s", rate_deg(0.5));
        assert_eq!(rate_deg(0.15), 0.0, "the dead zone's edge");
        // Rising all the way, and gently at first: the curve is below the straight line.
        let rates: Vec<f32> = (16..=100).map(|i| rate_deg(i as f32 / 100.0)).collect();
        assert!(rates.windows(2).all(|w| w[1] > w[0]));
        assert!(rate_deg(0.3) < 90.0 * (0.3 - 0.15) / 0.85);
        // The server's hello: a lower server limit wins, a faster tick asks for less per step.
        assert_eq!(FacingJoystick::for_server(30.0, 0.02).max_turn_rad, 0.02);
        assert!((FacingJoystick::for_server(60.0, 0.09).max_turn_rad - MAX_TURN_RATE_RAD_PER_S / 60.0).abs() < 1e-7);
        assert_eq!(FacingJoystick::for_server(f32::NAN, f32::NAN), FacingJoystick::default());
    }

    #[test]
    fn deflection_for_turn_inverts_the_curve() {
        let stick = FacingJoystick::default();
        for turn in [0.001_f32, 0.01, 0.03, -0.02, stick.max_turn_rad, -stick.max_turn_rad] {
            let deflection = stick.deflection_for_turn(Some(turn));
            let back = stick.turn_rad(deflection).unwrap();
            assert!((back - turn).abs() < 1e-5, "{turn} -> {deflection} -> {back}");
        }
        assert_eq!(stick.deflection_for_turn(Some(1.0)), Vec2::new(-1.0, 0.0), "capped at the rim");
        assert_eq!(stick.deflection_for_turn(None), Vec2::ZERO);
    }
}
