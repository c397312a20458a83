//! Seed 000's failure categories (Table VI) for the robosuite tasks, judged from the privileged
//! trajectory the worker reports with every observation. Its layout (`describe.privileged`):
//! end-effector position (3), gripper opening (1), object position (3), target position (3),
//! object grasped (1, 0 or 1). Distances are metres.

use manirep_sim::FailureMode;
use serde_json::Value;

const EEF: usize = 0;
const OBJ: usize = 4;
const TARGET: usize = 7;
const GRASPED: usize = 10;
const WIDTH: usize = 11;

/// Lifted: the object rose this far above where it started.
const LIFT: f32 = 0.03;
/// Near: within this distance (metres).
const NEAR: f32 = 0.05;
/// Motion below this over the final quarter of the episode counts as frozen.
const FROZEN: f32 = 0.01;

fn dist(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f32>()
        .sqrt()
}

fn dist_xy(a: &[f32], b: &[f32]) -> f32 {
    dist(&a[..2], &b[..2])
}

/// Classifies a failed robosuite episode; `Unclassified` for other layouts.
pub fn classify(task: &str, describe: &Value, trajectory: &[Vec<f32>]) -> FailureMode {
    let layout_ok = describe["privileged_width"].as_u64() == Some(WIDTH as u64);
    if !task.starts_with("robosuite:") || !layout_ok || trajectory.len() < 4 {
        return FailureMode::Unclassified;
    }
    if trajectory.iter().any(|s| s.len() != WIDTH) {
        return FailureMode::Unclassified;
    }
    let first = &trajectory[0];
    let last = trajectory.last().expect("non-empty");
    let eef = |s: &Vec<f32>| s[EEF..EEF + 3].to_vec();
    let obj = |s: &Vec<f32>| s[OBJ..OBJ + 3].to_vec();
    let target = |s: &Vec<f32>| s[TARGET..TARGET + 3].to_vec();
    let start_z = first[OBJ + 2];

    let held_high = trajectory
        .iter()
        .position(|s| s[GRASPED] > 0.5 && s[OBJ + 2] > start_z + LIFT);
    let ends_low = last[OBJ + 2] < start_z + LIFT && last[GRASPED] < 0.5;
    let at_target = dist_xy(&obj(last), &target(last)) < NEAR;
    if held_high.is_some() && ends_low && !at_target {
        return FailureMode::ObjectDrop;
    }
    let ever_grasped = trajectory.iter().any(|s| s[GRASPED] > 0.5);
    let went_to_target = trajectory
        .iter()
        .any(|s| dist_xy(&eef(s), &target(s)) < NEAR);
    if !ever_grasped && went_to_target {
        return FailureMode::BlindExecution;
    }
    let tail = &trajectory[trajectory.len() * 3 / 4..];
    let motion: f32 = tail
        .windows(2)
        .map(|w| dist(&eef(&w[0]), &eef(&w[1])))
        .sum();
    if motion < FROZEN {
        return if dist(&eef(last), &obj(last)) < NEAR {
            FailureMode::GripperStuck
        } else {
            FailureMode::ExecutionStalling
        };
    }
    if dist(&obj(last), &obj(first)) > LIFT && !at_target {
        return FailureMode::OffTarget;
    }
    FailureMode::Unclassified
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn state(eef: [f32; 3], obj: [f32; 3], grasped: bool) -> Vec<f32> {
        let mut s = eef.to_vec();
        s.push(0.04);
        s.extend(obj);
        s.extend([0.5, 0.5, 0.8]);
        s.push(if grasped { 1.0 } else { 0.0 });
        s
    }

    fn classify_trace(t: &[Vec<f32>]) -> FailureMode {
        classify("robosuite:can", &json!({"privileged_width": WIDTH}), t)
    }

    #[test]
    fn categories_from_constructed_traces() {
        let o = [0.0, 0.0, 0.8];
        // Picked up, carried half way, dropped.
        let mut t = vec![state([0.0, 0.0, 0.9], o, false)];
        for i in 0..10 {
            let z = 0.8 + 0.01 * i as f32;
            t.push(state(
                [0.02 * i as f32, 0.0, z + 0.02],
                [0.02 * i as f32, 0.0, z],
                true,
            ));
        }
        t.push(state([0.25, 0.0, 0.9], [0.2, 0.0, 0.8], false));
        t.push(state([0.3, 0.0, 0.9], [0.2, 0.0, 0.8], false));
        t.push(state([0.35, 0.0, 0.9], [0.2, 0.0, 0.8], false));
        assert_eq!(classify_trace(&t), FailureMode::ObjectDrop);

        // Went to the target with nothing in the gripper.
        let t: Vec<_> = (0..12)
            .map(|i| state([0.05 * i as f32, 0.05 * i as f32, 0.9], o, false))
            .collect();
        assert_eq!(classify_trace(&t), FailureMode::BlindExecution);

        // Froze beside the object / far from everything.
        let t: Vec<_> = (0..12)
            .map(|_| state([0.0, 0.02, 0.82], o, false))
            .collect();
        assert_eq!(classify_trace(&t), FailureMode::GripperStuck);
        let t: Vec<_> = (0..12).map(|_| state([0.2, -0.2, 1.0], o, false)).collect();
        assert_eq!(classify_trace(&t), FailureMode::ExecutionStalling);

        // Pushed the object somewhere else and kept moving.
        let t: Vec<_> = (0..12)
            .map(|i| {
                let x = -0.01 * i as f32;
                state([x, 0.1 * (i % 2) as f32, 0.85], [x, 0.0, 0.8], false)
            })
            .collect();
        assert_eq!(classify_trace(&t), FailureMode::OffTarget);

        // Other layouts are not judged.
        assert_eq!(
            classify("robosuite:can", &json!({}), &t),
            FailureMode::Unclassified
        );
    }
}
