//! Planar geometry of PushT: rigid poses, the T's two convex parts, exact convex clipping and
//! the goal coverage that defines reward and success.

use serde::{Deserialize, Serialize};

/// A point or vector in world units (the arena is 512 x 512, y pointing down in images).
pub type Vec2 = [f64; 2];

/// A rigid pose: translation of the body origin and rotation (radians) about it.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Origin x.
    pub x: f64,
    /// Origin y.
    pub y: f64,
    /// Rotation, radians.
    pub angle: f64,
}

impl Pose {
    /// A pose from its parts.
    pub const fn new(x: f64, y: f64, angle: f64) -> Self {
        Self { x, y, angle }
    }

    /// World coordinates of body-local point `p`.
    pub fn apply(&self, p: Vec2) -> Vec2 {
        let (s, c) = self.angle.sin_cos();
        [self.x + c * p[0] - s * p[1], self.y + s * p[0] + c * p[1]]
    }

    /// Body-local coordinates of world point `p` (the inverse of [`Pose::apply`]).
    pub fn inverse_apply(&self, p: Vec2) -> Vec2 {
        let (s, c) = self.angle.sin_cos();
        let (dx, dy) = (p[0] - self.x, p[1] - self.y);
        [c * dx + s * dy, -s * dx + c * dy]
    }

    /// Rotate a body-local direction into the world.
    pub fn rotate(&self, v: Vec2) -> Vec2 {
        let (s, c) = self.angle.sin_cos();
        [c * v[0] - s * v[1], s * v[0] + c * v[1]]
    }
}

/// The T's parts in body coordinates, counter-clockwise in a y-up frame: the bar 120 x 30 with
/// its top edge centred on the origin, then the stem 30 x 90 below it (REFERENCE.md section 2).
pub const T_PARTS: [[Vec2; 4]; 2] = [
    [[-60.0, 0.0], [60.0, 0.0], [60.0, 30.0], [-60.0, 30.0]],
    [[-15.0, 30.0], [15.0, 30.0], [15.0, 120.0], [-15.0, 120.0]],
];

/// Area of the T: 120 * 30 + 30 * 90.
pub const T_AREA: f64 = 6300.0;

/// Centre of gravity of the block in body coordinates: the mean of the two parts' centroids.
pub const T_COG: Vec2 = [0.0, 45.0];

/// Goal pose of the block.
pub const GOAL: Pose = Pose::new(256.0, 256.0, std::f64::consts::FRAC_PI_4);

/// Coverage above which the task counts as solved.
pub const SUCCESS_COVERAGE: f64 = 0.95;

/// The T's parts placed at `pose`, in world coordinates.
pub fn t_parts(pose: &Pose) -> [[Vec2; 4]; 2] {
    T_PARTS.map(|part| part.map(|p| pose.apply(p)))
}

/// Signed area (positive when the vertices run counter-clockwise in a y-up frame).
pub fn signed_area(poly: &[Vec2]) -> f64 {
    let n = poly.len();
    (0..n)
        .map(|i| {
            let (a, b) = (poly[i], poly[(i + 1) % n]);
            a[0] * b[1] - b[0] * a[1]
        })
        .sum::<f64>()
        / 2.0
}

/// Intersection of two convex polygons of the same orientation (Sutherland-Hodgman: clip
/// `subject` by every edge of `clip`). Exact up to floating point.
pub fn clip_convex(subject: &[Vec2], clip: &[Vec2]) -> Vec<Vec2> {
    let orient = signed_area(clip).signum();
    let mut out = subject.to_vec();
    for i in 0..clip.len() {
        if out.is_empty() {
            break;
        }
        let (a, b) = (clip[i], clip[(i + 1) % clip.len()]);
        // Positive when `p` lies on the inner side of edge a -> b.
        let side =
            |p: Vec2| orient * ((b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]));
        let input = std::mem::take(&mut out);
        for j in 0..input.len() {
            let (p, q) = (input[j], input[(j + 1) % input.len()]);
            let (sp, sq) = (side(p), side(q));
            if sp >= 0.0 {
                out.push(p);
            }
            if (sp >= 0.0) != (sq >= 0.0) {
                let t = sp / (sp - sq);
                out.push([p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])]);
            }
        }
    }
    out
}

/// Area of the intersection of two convex polygons.
pub fn convex_overlap(a: &[Vec2], b: &[Vec2]) -> f64 {
    signed_area(&clip_convex(a, b)).abs()
}

/// Fraction of the goal T covered by the block T. The parts of one T meet only along an edge,
/// so the intersection of the two unions is the sum of the four part-by-part intersections.
pub fn coverage(block: &Pose, goal: &Pose) -> f64 {
    let (b, g) = (t_parts(block), t_parts(goal));
    let area: f64 = b
        .iter()
        .flat_map(|pb| g.iter().map(move |pg| convex_overlap(pb, pg)))
        .sum();
    area / T_AREA
}

/// The reward of a coverage: clip(coverage / 0.95, 0, 1).
pub fn reward(coverage: f64) -> f64 {
    (coverage / SUCCESS_COVERAGE).clamp(0.0, 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn t_area_and_centroid() {
        let parts = T_PARTS;
        let areas: Vec<f64> = parts.iter().map(|p| signed_area(p)).collect();
        assert_eq!(areas, vec![3600.0, 2700.0]);
        assert!((areas.iter().sum::<f64>() - T_AREA).abs() < 1e-9);
    }

    #[test]
    fn coverage_at_goal_is_one() {
        assert!((coverage(&GOAL, &GOAL) - 1.0).abs() < 1e-12);
        assert_eq!(reward(coverage(&GOAL, &GOAL)), 1.0);
    }

    #[test]
    fn coverage_of_known_offsets() {
        let g = Pose::new(0.0, 0.0, 0.0);
        // Shift along x by 10: the bar keeps 110 x 30, the stem keeps 20 x 90 and gains nothing
        // from the bar (the bar spans the stem's x range), so 3300 + 1800 = 5100.
        let c = coverage(&Pose::new(10.0, 0.0, 0.0), &g);
        assert!((c - 5100.0 / 6300.0).abs() < 1e-12, "{c}");
        // Shift along y by 30: the block's bar lands on the goal's stem top (30 x 30), the
        // block's stem overlaps the goal's stem over 60 rows: 900 + 1800 = 2700.
        let c = coverage(&Pose::new(0.0, 30.0, 0.0), &g);
        assert!((c - 2700.0 / 6300.0).abs() < 1e-12, "{c}");
        // Far away: nothing.
        assert_eq!(coverage(&Pose::new(500.0, 0.0, 0.0), &g), 0.0);
        // Half a turn about the origin: only the bar's stripe ... the stems point opposite ways,
        // the bars occupy y in [0, 30] and [-30, 0]: they touch along a line, area 0.
        let c = coverage(&Pose::new(0.0, 0.0, std::f64::consts::PI), &g);
        assert!(c.abs() < 1e-9, "{c}");
    }

    #[test]
    fn pose_inverse_round_trips() {
        let p = Pose::new(3.0, -4.0, 0.7);
        let w = p.apply([5.0, 6.0]);
        let l = p.inverse_apply(w);
        assert!((l[0] - 5.0).abs() < 1e-12 && (l[1] - 6.0).abs() < 1e-12);
    }
}
