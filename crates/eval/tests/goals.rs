//! Goal images of the worker suites, against the real Franka Kitchen (gymnasium-robotics 1.4.2)
//! in the robosuite worker environment (CI installs it; locally `manirep setup suites` or
//! `MANIREP_ROBOSUITE_PYTHON`).

use manirep_data::keys::CameraArray;
use manirep_data::store::Values;
use manirep_data::{Image, Observation};
use manirep_eval::{goal_frames, has_goal_images, record_episode, rollout};
use manirep_policy::Policy;

const TASK: &str = "kitchen:light";

/// A goal-conditioned policy that holds still and keeps every goal it was served.
struct Watcher {
    dim: usize,
    seen: Vec<Vec<Image>>,
}

impl Policy for Watcher {
    fn reset(&mut self, _seed: u64) {
        self.seen.clear();
    }
    fn act(&mut self, obs: &Observation) -> Vec<f32> {
        self.seen.push(obs.goal.clone());
        vec![0.0; self.dim]
    }
    fn wants_goal(&self) -> bool {
        true
    }
}

#[test]
fn the_goal_is_the_experts_final_frame_stored_and_served() {
    let mut env = manirep_bridge::make(TASK).unwrap_or_else(|e| panic!("{e}"));
    assert!(has_goal_images(env.as_ref()));
    let cams = env.spec().cameras.clone();
    let (ep, success) = record_episode(env.as_mut(), 3).unwrap();
    assert!(success, "the expert failed seed 3");

    let (goal, solved) = goal_frames(env.as_mut(), 3);
    assert!(solved);
    assert_eq!(goal.len(), cams.len());
    for (c, cam) in cams.iter().enumerate() {
        let stored = &ep.arrays[&CameraArray::Goal.key(cam)];
        let images = &ep.arrays[&CameraArray::Image.key(cam)];
        assert_eq!(stored.shape, images.shape, "{cam}: a goal per frame");
        let (Values::U8(bytes), Values::U8(seen)) = (&stored.values, &images.values) else {
            panic!("{cam}: frames are not u8");
        };
        let frame = goal[c].data.len();
        for (t, row) in bytes.chunks(frame).enumerate() {
            assert_eq!(row, goal[c].data.as_slice(), "{cam}: frame {t}'s goal");
        }
        assert_ne!(
            &seen[..frame],
            goal[c].data.as_slice(),
            "{cam}: the goal is the start"
        );
    }

    let mut other = goal_frames(env.as_mut(), 4).0;
    assert_ne!(
        other.remove(0).data,
        goal[0].data,
        "seeds 3 and 4 share a goal"
    );

    let dim = env.spec().action_dim;
    let mut policy = Watcher {
        dim,
        seen: Vec::new(),
    };
    let result = rollout(env.as_mut(), &mut policy, 3);
    assert!(
        !result.success,
        "a policy holding still switched the light on"
    );
    assert_eq!(policy.seen.len(), result.length);
    assert!(
        policy.seen.iter().all(|g| *g == goal),
        "served another goal"
    );
}
