//! PushT: push a T-shaped block onto a goal pose with a disk agent (REFERENCE.md section 2).

pub mod expert;
pub mod geometry;
pub mod np_random;
pub mod physics;

use geometry::{Pose, Vec2};
use np_random::NpGenerator;

/// The scenario of `seed` as gym-pusht samples it: agent position and the block pose asked
/// for (before the reference's turn about the centre of gravity moves the origin).
pub fn sample_scenario(seed: u64) -> (Vec2, Pose) {
    let mut g = NpGenerator::new(seed);
    let ax = g.integers(50, 450) as f64;
    let ay = g.integers(50, 450) as f64;
    let bx = g.integers(100, 400) as f64;
    let by = g.integers(100, 400) as f64;
    let angle = g.uniform(-std::f64::consts::PI, std::f64::consts::PI);
    ([ax, ay], Pose::new(bx, by, angle))
}
