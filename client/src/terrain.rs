//! The ground the avatar walks on: a heightfield on a regular grid in world (x, z) with bilinear
//! heights, and builders for flat ground, slopes, steps, pits and a demo course.

use std::fmt;

use glam::Vec2;

/// A terrain feature; a terrain's height is the sum of its features' heights.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Feature {
    /// A ramp that starts at `start_m` and climbs along `uphill` (any length, normalised here) at
    /// `angle_rad` for `length_m`, then stays at its top; `width_m` wide, centred on the line.
    Slope {
        /// World (x, z) of the foot of the ramp's centre line (m).
        start_m: Vec2,
        /// Direction it climbs, world (x, z).
        uphill: Vec2,
        /// Inclination (rad; negative goes down).
        angle_rad: f32,
        /// Horizontal length of the incline (m).
        length_m: f32,
        /// Width across (m).
        width_m: f32,
    },
    /// A flight of `count` steps starting at `start_m` along `uphill`, each `rise_m` high and
    /// `run_m` deep, then staying at the top; `width_m` wide.
    Steps {
        /// World (x, z) of the first riser's centre (m).
        start_m: Vec2,
        /// Direction it climbs, world (x, z).
        uphill: Vec2,
        /// Height of each step (m; negative goes down).
        rise_m: f32,
        /// Depth of each step (m).
        run_m: f32,
        /// Number of steps.
        count: u32,
        /// Width across (m).
        width_m: f32,
    },
    /// A round pit with vertical walls.
    Pit {
        /// World (x, z) of its centre (m).
        centre_m: Vec2,
        /// Radius (m).
        radius_m: f32,
        /// Depth (m, positive goes down).
        depth_m: f32,
    },
}

impl Feature {
    /// This feature's height at a world (x, z) point (m).
    pub fn height_at(&self, world_xz: Vec2) -> f32 {
        // Distance along and across a direction from a start point.
        let along_across = |start: Vec2, uphill: Vec2| {
            let along_dir = uphill.normalize_or(Vec2::Y);
            let d = world_xz - start;
            (d.dot(along_dir), d.perp_dot(along_dir).abs())
        };
        match *self {
            Self::Slope { start_m, uphill, angle_rad, length_m, width_m } => {
                let (along, across) = along_across(start_m, uphill);
                if across > width_m / 2.0 { 0.0 } else { along.clamp(0.0, length_m.max(0.0)) * angle_rad.tan() }
            }
            Self::Steps { start_m, uphill, rise_m, run_m, count, width_m } => {
                let (along, across) = along_across(start_m, uphill);
                if across > width_m / 2.0 || along < 0.0 {
                    0.0
                } else {
                    let climbed = (along / run_m.max(1e-3)).floor() + 1.0;
                    climbed.min(count as f32) * rise_m
                }
            }
            Self::Pit { centre_m, radius_m, depth_m } => {
                if world_xz.distance(centre_m) < radius_m {
                    -depth_m
                } else {
                    0.0
                }
            }
        }
    }
}

/// What was wrong with a heightfield's description.
#[derive(Clone, Debug, PartialEq)]
pub struct TerrainError(pub String);

impl fmt::Display for TerrainError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "bad terrain: {}", self.0)
    }
}

impl std::error::Error for TerrainError {}

/// A heightfield: `width × depth` height samples `cell_m` apart, sample `(ix, iz)` at world
/// `origin_m + (ix, iz) * cell_m`, stored row by row (`heights_m[iz * width + ix]`).
///
/// Between samples the height is bilinear. Outside the grid it is the nearest edge sample's
/// height (clamped), so the ground never drops away at the border. A step edge is a ramp one
/// cell wide.
#[derive(Clone, Debug, PartialEq)]
pub struct Terrain {
    /// World (x, z) of sample (0, 0) (m).
    pub origin_m: Vec2,
    /// Spacing of the samples (m).
    pub cell_m: f32,
    /// Samples along world x.
    pub width: usize,
    /// Samples along world z.
    pub depth: usize,
    /// Heights (m), row by row along x.
    heights_m: Vec<f32>,
}

impl Default for Terrain {
    fn default() -> Self {
        Self::flat()
    }
}

impl Terrain {
    /// Flat ground at height 0 everywhere (one sample).
    pub fn flat() -> Self {
        Self { origin_m: Vec2::ZERO, cell_m: 1.0, width: 1, depth: 1, heights_m: vec![0.0] }
    }

    /// A heightfield from its samples; checks the sizes, the spacing and that heights are finite.
    pub fn new(
        origin_m: Vec2,
        cell_m: f32,
        width: usize,
        depth: usize,
        heights_m: Vec<f32>,
    ) -> Result<Self, TerrainError> {
        let cell_ok = cell_m.is_finite() && cell_m > 0.0;
        if !cell_ok || !origin_m.is_finite() {
            return Err(TerrainError(format!("cell size {cell_m} m and origin {origin_m} must be finite, cell > 0")));
        }
        if width == 0 || depth == 0 || heights_m.len() != width * depth {
            return Err(TerrainError(format!(
                "{} heights for a {width} × {depth} grid (need at least one sample)",
                heights_m.len()
            )));
        }
        if let Some(i) = heights_m.iter().position(|h| !h.is_finite()) {
            return Err(TerrainError(format!("sample ({}, {}) is {}", i % width, i / width, heights_m[i])));
        }
        Ok(Self { origin_m, cell_m, width, depth, heights_m })
    }

    /// A grid covering `min_m..=max_m` (world x, z) at `cell_m`, sampling `height_m` at each point.
    pub fn from_fn(min_m: Vec2, max_m: Vec2, cell_m: f32, height_m: impl Fn(Vec2) -> f32) -> Self {
        let cell_m = if cell_m.is_finite() && cell_m > 0.0 { cell_m } else { 0.05 };
        let extent = (max_m - min_m).max(Vec2::ZERO);
        let width = (extent.x / cell_m).round() as usize + 1;
        let depth = (extent.y / cell_m).round() as usize + 1;
        let mut heights_m = Vec::with_capacity(width * depth);
        for iz in 0..depth {
            for ix in 0..width {
                let h = height_m(min_m + Vec2::new(ix as f32, iz as f32) * cell_m);
                heights_m.push(if h.is_finite() { h } else { 0.0 });
            }
        }
        Self { origin_m: min_m, cell_m, width, depth, heights_m }
    }

    /// A grid over `min_m..=max_m` holding the sum of `features`.
    pub fn from_features(min_m: Vec2, max_m: Vec2, cell_m: f32, features: &[Feature]) -> Self {
        Self::from_fn(min_m, max_m, cell_m, |p| features.iter().map(|f| f.height_at(p)).sum())
    }

    /// A 3 m wide ramp climbing `angle_rad` along world `uphill` from `start_m` for `length_m`,
    /// on a grid reaching 2 m around it.
    pub fn slope(start_m: Vec2, uphill: Vec2, angle_rad: f32, length_m: f32) -> Self {
        let feature = Feature::Slope { start_m, uphill, angle_rad, length_m, width_m: 3.0 };
        let end = start_m + uphill.normalize_or(Vec2::Y) * length_m;
        Self::around(&[start_m, end], &[feature])
    }

    /// A 3 m wide flight of `count` steps along world `uphill` from `start_m`.
    pub fn steps(start_m: Vec2, uphill: Vec2, rise_m: f32, run_m: f32, count: u32) -> Self {
        let feature = Feature::Steps { start_m, uphill, rise_m, run_m, count, width_m: 3.0 };
        let end = start_m + uphill.normalize_or(Vec2::Y) * run_m * count as f32;
        Self::around(&[start_m, end], &[feature])
    }

    /// Flat ground with round pits `(centre, radius, depth)`.
    pub fn holes(pits: &[(Vec2, f32, f32)]) -> Self {
        let features: Vec<Feature> =
            pits.iter().map(|&(centre_m, radius_m, depth_m)| Feature::Pit { centre_m, radius_m, depth_m }).collect();
        let points: Vec<Vec2> = pits.iter().flat_map(|&(c, r, _)| [c - Vec2::splat(r), c + Vec2::splat(r)]).collect();
        Self::around(&points, &features)
    }

    /// The demo course, straight ahead of an avatar at the origin facing +Z, in a 3 m wide lane
    /// (x in -1.5..1.5): flat to z = 2 m, a 10° ramp up to z = 4 m (0.35 m high), a landing,
    /// three 0.12 m steps up from z = 5.5 m (0.35 m deep), and a 0.15 m deep pit of 0.4 m radius
    /// beside the lane at (2.2, 3). 5 cm cells over x -4..4, z -3..12.
    pub fn demo() -> Self {
        let features = [
            Feature::Slope {
                start_m: Vec2::new(0.0, 2.0),
                uphill: Vec2::Y,
                angle_rad: 10f32.to_radians(),
                length_m: 2.0,
                width_m: 3.0,
            },
            Feature::Steps {
                start_m: Vec2::new(0.0, 5.5),
                uphill: Vec2::Y,
                rise_m: 0.12,
                run_m: 0.35,
                count: 3,
                width_m: 3.0,
            },
            Feature::Pit { centre_m: Vec2::new(2.2, 3.0), radius_m: 0.4, depth_m: 0.15 },
        ];
        Self::from_features(Vec2::new(-4.0, -3.0), Vec2::new(4.0, 12.0), 0.05, &features)
    }

    /// A 5 cm grid reaching 2 m beyond the bounding box of `points`.
    fn around(points: &[Vec2], features: &[Feature]) -> Self {
        let min = points.iter().copied().fold(Vec2::splat(f32::INFINITY), Vec2::min) - Vec2::splat(2.0);
        let max = points.iter().copied().fold(Vec2::splat(f32::NEG_INFINITY), Vec2::max) + Vec2::splat(2.0);
        if !(min.is_finite() && max.is_finite()) {
            return Self::flat();
        }
        Self::from_features(min, max, 0.05, features)
    }

    /// The sample heights (m), row by row along x.
    pub fn heights_m(&self) -> &[f32] {
        &self.heights_m
    }

    /// Ground height at a world (x, z) point (m): bilinear inside the grid, the nearest edge
    /// sample's outside.
    pub fn height_at(&self, world_xz: Vec2) -> f32 {
        let grid = (world_xz - self.origin_m) / self.cell_m;
        let max = Vec2::new((self.width - 1) as f32, (self.depth - 1) as f32);
        let grid = if grid.is_finite() { grid.clamp(Vec2::ZERO, max) } else { Vec2::ZERO };
        let (x0, z0) = (grid.x.floor() as usize, grid.y.floor() as usize);
        let (x1, z1) = ((x0 + 1).min(self.width - 1), (z0 + 1).min(self.depth - 1));
        let (fx, fz) = (grid.x - x0 as f32, grid.y - z0 as f32);
        let h = |x: usize, z: usize| self.heights_m[z * self.width + x];
        let near = h(x0, z0) + (h(x1, z0) - h(x0, z0)) * fx;
        let far = h(x0, z1) + (h(x1, z1) - h(x0, z1)) * fx;
        near + (far - near) * fz
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flat_is_zero_everywhere() {
        let flat = Terrain::flat();
        for p in [Vec2::ZERO, Vec2::new(100.0, -3.0), Vec2::new(-1e6, 1e6)] {
            assert_eq!(flat.height_at(p), 0.0);
        }
    }

    #[test]
    fn bilinear_between_samples_and_clamped_outside() {
        // 2 × 2 cells of 1 m: heights 0 1 / 2 3 (z rows).
        let t = Terrain::new(Vec2::new(10.0, 20.0), 1.0, 2, 2, vec![0.0, 1.0, 2.0, 3.0]).unwrap();
        assert!((t.height_at(Vec2::new(10.5, 20.5)) - 1.5).abs() < 1e-6);
        assert!((t.height_at(Vec2::new(10.25, 20.0)) - 0.25).abs() < 1e-6);
        assert!((t.height_at(Vec2::new(11.0, 21.0)) - 3.0).abs() < 1e-6);
        assert!((t.height_at(Vec2::new(50.0, 21.0)) - 3.0).abs() < 1e-6, "beyond +x: the edge height");
        assert!((t.height_at(Vec2::new(0.0, 0.0)) - 0.0).abs() < 1e-6, "beyond the corner: the corner height");
        assert!((t.height_at(Vec2::new(10.5, -5.0)) - 0.5).abs() < 1e-6);
        assert_eq!(t.height_at(Vec2::NAN), 0.0, "a NaN point reads the first sample, not NaN");
    }

    #[test]
    fn malformed_grids_are_refused() {
        assert!(Terrain::new(Vec2::ZERO, 1.0, 2, 2, vec![0.0; 3]).unwrap_err().0.contains("3 heights for a 2 × 2"));
        assert!(Terrain::new(Vec2::ZERO, 0.0, 1, 1, vec![0.0]).is_err());
        assert!(Terrain::new(Vec2::ZERO, 1.0, 2, 1, vec![0.0, f32::NAN]).unwrap_err().0.contains("sample (1, 0)"));
    }

    #[test]
    fn slope_rises_at_its_angle_then_levels() {
        let angle = 0.2f32;
        let t = Terrain::slope(Vec2::new(0.0, 1.0), Vec2::Y, angle, 2.0);
        assert!(t.height_at(Vec2::new(0.0, 0.5)).abs() < 1e-6);
        assert!((t.height_at(Vec2::new(0.3, 2.0)) - angle.tan()).abs() < 1e-3);
        assert!((t.height_at(Vec2::new(0.0, 5.0)) - 2.0 * angle.tan()).abs() < 1e-3);
        assert!(t.height_at(Vec2::new(2.0, 2.0)).abs() < 1e-6, "beside the ramp is flat");
    }

    #[test]
    fn steps_climb_by_their_rise() {
        let t = Terrain::steps(Vec2::new(0.0, 1.0), Vec2::Y, 0.15, 0.3, 3);
        let at = |z: f32| t.height_at(Vec2::new(0.0, z));
        assert!(at(0.9).abs() < 1e-6);
        assert!((at(1.1) - 0.15).abs() < 1e-5);
        assert!((at(1.45) - 0.30).abs() < 1e-5);
        assert!((at(1.75) - 0.45).abs() < 1e-5);
        assert!((at(4.0) - 0.45).abs() < 1e-5, "the top stays level");
    }

    #[test]
    fn pits_sink_inside_their_radius() {
        let t = Terrain::holes(&[(Vec2::new(1.0, 1.0), 0.5, 0.2)]);
        assert!((t.height_at(Vec2::new(1.0, 1.0)) + 0.2).abs() < 1e-6);
        assert!(t.height_at(Vec2::new(1.7, 1.0)).abs() < 1e-6);
    }

    #[test]
    fn demo_course_lies_ahead_of_the_origin() {
        let t = Terrain::demo();
        assert!(t.height_at(Vec2::ZERO).abs() < 1e-6, "the avatar starts on flat ground");
        assert!((t.height_at(Vec2::new(0.0, 3.0)) - 10f32.to_radians().tan()).abs() < 1e-3, "ramp");
        let landing = 2.0 * 10f32.to_radians().tan();
        assert!((t.height_at(Vec2::new(0.0, 5.0)) - landing).abs() < 1e-3);
        assert!((t.height_at(Vec2::new(0.0, 7.0)) - (landing + 0.36)).abs() < 1e-3, "three steps up");
        assert!(t.height_at(Vec2::new(2.2, 3.0)) < -0.1, "the pit");
    }
}
