//! Why a PushT evaluation episode failed, from its privileged trajectory
//! (`[agent x, agent y, block x, block y, block angle]` per step, as `PushT::state` gives it).
//!
//! The categories are checked in this order, the first that holds names the failure:
//! 1. never touched: the block never moved;
//! 2. wrong orientation: the block ends on the goal position but turned away from the goal;
//! 3. execution stalling: the agent ends frozen (it barely moved over the last seconds);
//! 4. off-target execution: the block was pushed, but ends away from the goal.
//!
//! Seed 000's gripper-stuck, blind-execution and object-drop categories do not exist in PushT
//! (no gripper, one stage, nothing is carried).

use super::geometry::{GOAL, Pose, T_COG};
use crate::env::FailureMode;

/// The block counts as moved beyond this displacement (world units; the arena is 512 wide)...
pub const MOVED_DISTANCE: f64 = 2.0;
/// ...or this rotation (radians).
pub const MOVED_ANGLE: f64 = 0.02;
/// The block's centre of gravity within this distance of the goal's is "on the goal position".
pub const ON_GOAL_DISTANCE: f64 = 20.0;
/// On the goal position, an angle error above this (radians, about 11 degrees) is the failure.
pub const WRONG_ANGLE: f64 = 0.2;
/// The last this many steps (5 s at 10 Hz) decide whether the agent froze...
pub const STALL_STEPS: usize = 50;
/// ...by travelling less than this in total over them.
pub const STALL_PATH: f64 = 10.0;

fn angle_error(a: f64, b: f64) -> f64 {
    (a - b + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

fn block(s: &[f32]) -> Pose {
    Pose::new(s[2] as f64, s[3] as f64, s[4] as f64)
}

/// Classify a failed episode. Trajectories with fewer than two states, or states narrower than
/// five values, are unclassified.
pub fn classify(trajectory: &[Vec<f32>]) -> FailureMode {
    if trajectory.len() < 2 || trajectory.iter().any(|s| s.len() < 5) {
        return FailureMode::Unclassified;
    }
    let first = block(&trajectory[0]);
    let moved = trajectory.iter().any(|s| {
        let b = block(s);
        (b.x - first.x).hypot(b.y - first.y) > MOVED_DISTANCE
            || angle_error(b.angle, first.angle).abs() > MOVED_ANGLE
    });
    if !moved {
        return FailureMode::NeverTouched;
    }
    let last = block(trajectory.last().expect("two states or more"));
    let (c, g) = (last.apply(T_COG), GOAL.apply(T_COG));
    // On the goal at nearly the right angle but below the coverage threshold falls through:
    // the agent either froze short of it or kept pushing without finishing.
    if (c[0] - g[0]).hypot(c[1] - g[1]) < ON_GOAL_DISTANCE
        && angle_error(last.angle, GOAL.angle).abs() > WRONG_ANGLE
    {
        return FailureMode::WrongOrientation;
    }
    let tail = &trajectory[trajectory.len().saturating_sub(STALL_STEPS + 1)..];
    let path: f64 = tail
        .windows(2)
        .map(|w| ((w[1][0] - w[0][0]) as f64).hypot((w[1][1] - w[0][1]) as f64))
        .sum();
    if tail.len() > STALL_STEPS && path < STALL_PATH {
        return FailureMode::ExecutionStalling;
    }
    FailureMode::OffTarget
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A trajectory of `n` states: the agent moves by `agent_step` per step until `freeze_at`,
    /// the block goes linearly from `from` to `to`.
    fn traj(n: usize, agent_step: f32, freeze_at: usize, from: Pose, to: Pose) -> Vec<Vec<f32>> {
        (0..n)
            .map(|t| {
                let a = agent_step * t.min(freeze_at) as f32;
                let f = t as f64 / (n - 1) as f64;
                let b = |x: f64, y: f64| x + (y - x) * f;
                vec![
                    100.0 + a,
                    100.0,
                    b(from.x, to.x) as f32,
                    b(from.y, to.y) as f32,
                    b(from.angle, to.angle) as f32,
                ]
            })
            .collect()
    }

    /// The block pose whose centre of gravity lies at the goal's, turned by `dangle`.
    fn on_goal(dangle: f64) -> Pose {
        let angle = GOAL.angle + dangle;
        let g = GOAL.apply(T_COG);
        let r = Pose::new(0.0, 0.0, angle).rotate(T_COG);
        Pose::new(g[0] - r[0], g[1] - r[1], angle)
    }

    #[test]
    fn a_block_that_never_moves_was_never_touched() {
        let p = Pose::new(200.0, 300.0, 1.0);
        assert_eq!(
            classify(&traj(300, 3.0, 300, p, p)),
            FailureMode::NeverTouched
        );
        // Sub-threshold jitter is still "never touched".
        let q = Pose::new(201.0, 300.5, 1.01);
        assert_eq!(
            classify(&traj(300, 3.0, 300, p, q)),
            FailureMode::NeverTouched
        );
    }

    #[test]
    fn a_block_on_the_goal_position_at_the_wrong_angle() {
        let start = Pose::new(150.0, 350.0, 0.0);
        let c = classify(&traj(300, 3.0, 300, start, on_goal(0.6)));
        assert_eq!(c, FailureMode::WrongOrientation);
        // The same position at nearly the right angle is not an orientation failure.
        let c = classify(&traj(300, 3.0, 300, start, on_goal(0.05)));
        assert_eq!(c, FailureMode::OffTarget);
    }

    #[test]
    fn a_frozen_agent_is_stalling_a_moving_one_is_off_target() {
        let (start, end) = (Pose::new(150.0, 350.0, 0.0), Pose::new(180.0, 380.0, 0.3));
        let frozen = traj(300, 3.0, 200, start, end);
        assert_eq!(classify(&frozen), FailureMode::ExecutionStalling);
        let moving = traj(300, 3.0, 300, start, end);
        assert_eq!(classify(&moving), FailureMode::OffTarget);
        // Too short to judge stalling: off target.
        assert_eq!(
            classify(&traj(30, 0.0, 0, start, end)),
            FailureMode::OffTarget
        );
    }

    #[test]
    fn angle_errors_wrap() {
        let e = angle_error(0.05, std::f64::consts::TAU - 0.05);
        assert!((e - 0.1).abs() < 1e-12, "{e}");
        assert_eq!(classify(&[vec![0.0; 5]]), FailureMode::Unclassified);
        assert_eq!(
            classify(&[vec![0.0; 3], vec![0.0; 3]]),
            FailureMode::Unclassified
        );
    }
}
