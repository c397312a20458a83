//! Pick-and-place: a top-down parallel gripper must pick a block up and put it down inside a
//! target region (docs/TASKS.md).
//!
//! The task keeps seed 000's structure on a problem that a cpu-small policy learns in minutes:
//! a gripper that opens and closes (so that Algorithm 2's gripper transitions are real events),
//! an active object and a target region (Algorithm 1's masks), a fixed top camera and a wrist
//! camera that moves with the gripper, a random pose of block and target in every scenario,
//! and exact ground truth from the simulator (instance ids, optical flow, poses).
//!
//! World: the 512 x 512 arena of PushT (y down in images), drawn with PushT's renderer. The
//! gripper moves at most [`PickPlaceConfig::max_speed`] per step towards the commanded point;
//! its fingers open and close by [`GRIP_RATE`] of their travel per step. Closing with the
//! block between the fingers holds it (the fingers stop on its faces); opening lets it go
//! where it is. The episode succeeds when the block has lain released, with at least 95 % of
//! its area inside the target and the fingers open, for [`SETTLE_STEPS`] steps. The reward is
//! the share of the block's area inside the target.

use crate::env::{Env, EnvSpec, FailureMode, Step};
use crate::pusht::geometry::{Pose, Vec2, convex_overlap};
use crate::pusht::render::{Camera, Frame, Item, Scene, Shape};
use crate::views::{Views, describe_top_and_wrist, f32_array};
use manirep_data::Observation;
use manirep_data::keys;
use manirep_data::store::ArrayData;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Version of the task definition written into stores; bump when dynamics or rendering change.
pub const TASK_VERSION: u32 = 1;

/// Side of the square block, world units.
pub const BLOCK_SIDE: f64 = 48.0;
/// Side of the square target region, world units.
pub const TARGET_SIDE: f64 = 112.0;
/// Share of the block's area inside the target above which a released block counts as placed.
pub const SUCCESS_COVERAGE: f64 = 0.95;
/// Steps a placed block must stay placed (released, fingers open) before the episode succeeds:
/// the frames after the release are what lets Algorithm 2 see the opening as a transition.
pub const SETTLE_STEPS: usize = 3;
/// Change of the finger opening per step (the opening runs from 0, shut, to 1, open).
pub const GRIP_RATE: f64 = 0.25;
/// Finger centre offset from the gripper centre when shut and its growth to fully open.
const FINGER_MIN: f64 = 6.0;
const FINGER_TRAVEL: f64 = 36.0;
/// Half the thickness of a finger across the closing direction.
const FINGER_HALF: f64 = 3.0;
/// Largest distance of the gripper centre from the block centre, along and across the
/// fingers, at which closing takes hold of the block.
const GRASP_TOLERANCE: f64 = 16.0;

/// Instance ids in the id buffers (0 is the floor).
pub mod ids {
    /// The target region.
    pub const TARGET: u8 = 2;
    /// The block.
    pub const BLOCK: u8 = 3;
    /// The gripper's palm.
    pub const PALM: u8 = 4;
    /// The finger on the palm's left (smaller x).
    pub const LEFT_FINGER: u8 = 5;
    /// The finger on the right.
    pub const RIGHT_FINGER: u8 = 6;
    /// Names for legends, in id order.
    pub const NAMES: [(u8, &str); 5] = [
        (TARGET, "target"),
        (BLOCK, "block"),
        (PALM, "palm"),
        (LEFT_FINGER, "left finger"),
        (RIGHT_FINGER, "right finger"),
    ];
}

mod colors {
    pub const FLOOR: [u8; 3] = [255, 255, 255];
    pub const TARGET: [u8; 3] = [144, 238, 144];
    pub const BLOCK: [u8; 3] = [214, 69, 65];
    pub const PALM: [u8; 3] = [65, 105, 225];
    pub const FINGER: [u8; 3] = [40, 50, 120];
}

/// Construction parameters of the task.
#[derive(Clone, Debug)]
pub struct PickPlaceConfig {
    /// Image side of both cameras.
    pub resolution: usize,
    /// World units across the wrist camera's view.
    pub wrist_span: f64,
    /// Largest gripper move per step, world units.
    pub max_speed: f64,
    /// Episode length limit.
    pub max_steps: usize,
}

impl Default for PickPlaceConfig {
    fn default() -> Self {
        Self {
            resolution: 96,
            wrist_span: 192.0,
            max_speed: 24.0,
            max_steps: 120,
        }
    }
}

/// The simulated world (privileged).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct World {
    /// Gripper centre.
    pub gripper: Vec2,
    /// Finger opening, 0 (shut) to 1 (open).
    pub opening: f64,
    /// Block pose (centre, rotation).
    pub block: Pose,
    /// The fingers hold the block.
    pub held: bool,
    /// Centre of the axis-aligned target region.
    pub target: Vec2,
}

impl World {
    /// The block's outline in world coordinates, counter-clockwise in a y-up frame.
    pub fn block_corners(&self) -> [Vec2; 4] {
        square(BLOCK_SIDE).map(|p| self.block.apply(p))
    }

    /// Share of the block's area inside the target region.
    pub fn coverage(&self) -> f64 {
        let t = square(TARGET_SIDE).map(|p| [p[0] + self.target[0], p[1] + self.target[1]]);
        convex_overlap(&self.block_corners(), &t) / (BLOCK_SIDE * BLOCK_SIDE)
    }

    /// Placed: released, fingers fully open, and the block inside the target.
    pub fn placed(&self) -> bool {
        !self.held && self.opening >= 1.0 && self.coverage() >= SUCCESS_COVERAGE
    }

    /// Half the block's extent along the closing direction (x): where the fingers meet it.
    fn block_half_width(&self) -> f64 {
        let (s, c) = self.block.angle.sin_cos();
        BLOCK_SIDE / 2.0 * (c.abs() + s.abs())
    }

    /// The opening at which the fingers touch the block's faces.
    fn touching_opening(&self) -> f64 {
        ((self.block_half_width() + FINGER_HALF - FINGER_MIN) / FINGER_TRAVEL).clamp(0.0, 1.0)
    }

    /// The block lies between the fingers, close enough to the palm to be taken.
    fn graspable(&self) -> bool {
        (self.gripper[0] - self.block.x).abs() < GRASP_TOLERANCE
            && (self.gripper[1] - self.block.y).abs() < GRASP_TOLERANCE
    }

    /// Finger centre offset from the gripper centre.
    fn finger_offset(&self) -> f64 {
        FINGER_MIN + FINGER_TRAVEL * self.opening
    }

    /// One control step: move towards `goal` (at most `max_speed`), then open or close.
    fn step(&mut self, goal: Vec2, close: bool, max_speed: f64) {
        let moved = move_toward(self.gripper, goal, max_speed);
        self.gripper = [self.gripper[0] + moved[0], self.gripper[1] + moved[1]];
        if self.held {
            self.block.x += moved[0];
            self.block.y += moved[1];
        }
        let touch = self.touching_opening();
        if close {
            let before = self.opening;
            self.opening = (self.opening - GRIP_RATE).max(0.0);
            // Fingers closing across the block's faces stop there and hold it.
            if !self.held && before > touch && self.opening <= touch && self.graspable() {
                self.held = true;
            }
            if self.held {
                self.opening = self.opening.max(touch);
            }
        } else {
            self.opening = (self.opening + GRIP_RATE).min(1.0);
            if self.held && self.opening > touch {
                self.held = false;
            }
        }
    }
}

/// The move from `from` towards `goal`, at most `max` long.
fn move_toward(from: Vec2, goal: Vec2, max: f64) -> Vec2 {
    let d = [goal[0] - from[0], goal[1] - from[1]];
    let len = d[0].hypot(d[1]);
    let k = if len > max { max / len } else { 1.0 };
    [d[0] * k, d[1] * k]
}

/// The point at most `max` from `from` on the way to `goal`.
fn toward(from: Vec2, goal: Vec2, max: f64) -> Vec2 {
    let m = move_toward(from, goal, max);
    [from[0] + m[0], from[1] + m[1]]
}

/// A square of side `side` centred on the origin, counter-clockwise in a y-up frame.
fn square(side: f64) -> [Vec2; 4] {
    let h = side / 2.0;
    [[-h, -h], [h, -h], [h, h], [-h, h]]
}

fn rect(x0: f64, y0: f64, x1: f64, y1: f64) -> Shape {
    Shape::Polygon(vec![[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
}

/// The scenario of `seed`: gripper start, block pose and target centre, the block at least
/// 160 units from the target so that every episode needs a carry.
pub fn sample_scenario(seed: u64) -> World {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let gripper = [rng.random_range(64.0..448.0), rng.random_range(64.0..448.0)];
    let block = Pose::new(
        rng.random_range(96.0..416.0),
        rng.random_range(96.0..416.0),
        rng.random_range(0.0..std::f64::consts::FRAC_PI_2),
    );
    let target = loop {
        let t: Vec2 = [rng.random_range(96.0..416.0), rng.random_range(96.0..416.0)];
        if (t[0] - block.x).hypot(t[1] - block.y) >= 160.0 {
            break t;
        }
    };
    World {
        gripper,
        opening: 1.0,
        block,
        held: false,
        target,
    }
}

/// Phases of the scripted expert.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    Approach,
    Close,
    Carry,
    Release,
}

/// The scripted demonstrator: approach the block, close, carry to a point inside the target,
/// open. Per-episode jitter of speed, aim and pauses gives the demonstrations variety.
struct Expert {
    phase: Phase,
    speed: f64,
    grasp_aim: Vec2,
    place_aim: Vec2,
    pause: usize,
    rng: ChaCha8Rng,
}

impl Expert {
    fn new(seed: u64, max_speed: f64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x9e37_79b9_7f4a_7c15);
        let speed = max_speed * rng.random_range(0.6..0.95);
        let grasp_aim = [rng.random_range(-4.0..4.0), rng.random_range(-4.0..4.0)];
        let place_aim = [rng.random_range(-15.0..15.0), rng.random_range(-15.0..15.0)];
        Self {
            phase: Phase::Approach,
            speed,
            grasp_aim,
            place_aim,
            pause: 0,
            rng,
        }
    }

    /// The next action `[x, y, grip]` (grip 1 closes, 0 opens).
    fn act(&mut self, w: &World) -> [f64; 3] {
        let at = |goal: Vec2| (goal[0] - w.gripper[0]).hypot(goal[1] - w.gripper[1]) < 1.0;
        let grasp = [w.block.x + self.grasp_aim[0], w.block.y + self.grasp_aim[1]];
        let place = [
            w.target[0] + self.place_aim[0],
            w.target[1] + self.place_aim[1],
        ];
        // A lost grip (never expected) starts the pick again.
        if matches!(self.phase, Phase::Carry) && !w.held {
            self.phase = Phase::Approach;
        }
        match self.phase {
            Phase::Approach => {
                if at(grasp) && w.opening >= 1.0 {
                    self.phase = Phase::Close;
                    self.pause = self.rng.random_range(0..3);
                    return self.act(w);
                }
                let p = toward(w.gripper, grasp, self.speed);
                [p[0], p[1], 0.0]
            }
            Phase::Close => {
                if self.pause > 0 {
                    self.pause -= 1;
                    return [w.gripper[0], w.gripper[1], 0.0];
                }
                if w.held {
                    self.phase = Phase::Carry;
                    return self.act(w);
                }
                if w.opening <= 0.0 {
                    self.phase = Phase::Approach;
                    return [w.gripper[0], w.gripper[1], 0.0];
                }
                [w.gripper[0], w.gripper[1], 1.0]
            }
            Phase::Carry => {
                if at(place) {
                    self.phase = Phase::Release;
                    self.pause = self.rng.random_range(0..3);
                    return self.act(w);
                }
                let p = toward(w.gripper, place, self.speed);
                [p[0], p[1], 1.0]
            }
            Phase::Release => {
                if self.pause > 0 {
                    self.pause -= 1;
                    return [w.gripper[0], w.gripper[1], 1.0];
                }
                [w.gripper[0], w.gripper[1], 0.0]
            }
        }
    }
}

/// The pick-and-place task with its two cameras.
pub struct PickPlace {
    cfg: PickPlaceConfig,
    spec: EnvSpec,
    world: World,
    expert: Expert,
    steps: usize,
    /// Consecutive steps the block has been placed.
    settled: usize,
    /// Top and wrist views, now and before the last step.
    views: Views<2>,
}

impl PickPlace {
    /// A new task (call [`Env::reset`] before stepping).
    pub fn new(cfg: PickPlaceConfig) -> Self {
        let n = cfg.resolution;
        let task = if n == 96 {
            "pickplace".to_string()
        } else {
            format!("pickplace:{n}")
        };
        let spec = EnvSpec {
            task,
            cameras: vec!["top".into(), "wrist".into()],
            image_size: (n, n),
            low_dim: 3,
            action_dim: 3,
            action_low: vec![0.0, 0.0, 0.0],
            action_high: vec![512.0, 512.0, 1.0],
            max_steps: cfg.max_steps,
        };
        Self {
            world: sample_scenario(0),
            expert: Expert::new(0, cfg.max_speed),
            spec,
            steps: 0,
            settled: 0,
            views: Views::new(n, colors::FLOOR),
            cfg,
        }
    }

    /// The simulated world (privileged).
    pub fn world(&self) -> &World {
        &self.world
    }

    /// Current frames (RGB and instance ids): top, wrist.
    pub fn frames(&self) -> &[Frame; 2] {
        self.views.frames()
    }

    fn build_scene(&self) -> Scene {
        let w = &self.world;
        let at = |x: f64, y: f64| Pose::new(x, y, 0.0);
        let off = w.finger_offset();
        let (g, h) = (w.gripper, FINGER_HALF);
        let finger = rect(-h, -12.0, h, 12.0);
        Scene {
            floor: colors::FLOOR,
            items: vec![
                Item {
                    id: ids::TARGET,
                    shapes: vec![Shape::Polygon(square(TARGET_SIDE).to_vec())],
                    pose: at(w.target[0], w.target[1]),
                    color: colors::TARGET,
                    height: 0.0,
                },
                Item {
                    id: ids::BLOCK,
                    shapes: vec![Shape::Polygon(square(BLOCK_SIDE).to_vec())],
                    pose: w.block,
                    color: colors::BLOCK,
                    height: 20.0,
                },
                Item {
                    id: ids::PALM,
                    shapes: vec![Shape::Circle { radius: 8.0 }],
                    pose: at(g[0], g[1]),
                    color: colors::PALM,
                    height: 40.0,
                },
                Item {
                    id: ids::LEFT_FINGER,
                    shapes: vec![finger.clone()],
                    pose: at(g[0] - off, g[1]),
                    color: colors::FINGER,
                    height: 40.0,
                },
                Item {
                    id: ids::RIGHT_FINGER,
                    shapes: vec![finger],
                    pose: at(g[0] + off, g[1]),
                    color: colors::FINGER,
                    height: 40.0,
                },
            ],
            light: None,
            intensity: 1.0,
        }
    }

    fn build_cameras(&self) -> [Camera; 2] {
        let n = self.cfg.resolution;
        [
            Camera::top(n, n),
            Camera {
                center: self.world.gripper,
                span: self.cfg.wrist_span,
                width: n,
                height: n,
            },
        ]
    }

    fn observation(&self) -> Observation {
        let w = &self.world;
        Observation {
            images: self.views.images(),
            low_dim: vec![w.gripper[0] as f32, w.gripper[1] as f32, w.opening as f32],
            goal: Vec::new(),
        }
    }

    /// Exact optical flow of the last step for camera `cam` (0 top, 1 wrist).
    pub fn flow(&self, cam: usize) -> Vec<f32> {
        self.views.flow(cam)
    }
}

/// Columns of [`Env::state`].
pub mod state {
    /// Gripper x, y.
    pub const GRIPPER: usize = 0;
    /// Finger opening.
    pub const OPENING: usize = 2;
    /// Block x, y, angle.
    pub const BLOCK: usize = 3;
    /// 1 while the block is held.
    pub const HELD: usize = 6;
    /// Target centre x, y.
    pub const TARGET: usize = 7;
    /// Share of the block inside the target.
    pub const COVERAGE: usize = 9;
}

impl Env for PickPlace {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Observation {
        self.world = sample_scenario(seed);
        self.expert = Expert::new(seed, self.cfg.max_speed);
        self.steps = 0;
        self.settled = 0;
        self.views.reset(self.build_scene(), self.build_cameras());
        self.observation()
    }

    fn step(&mut self, action: &[f32]) -> Step {
        // A non-finite coordinate holds the gripper where it is; a non-finite grip opens.
        let here = self.world.gripper;
        let goal = [0, 1].map(|i| {
            let a = action.get(i).copied().unwrap_or(f32::NAN) as f64;
            if a.is_finite() {
                a.clamp(0.0, 512.0)
            } else {
                here[i]
            }
        });
        let close = action.get(2).is_some_and(|&g| g > 0.5);
        self.world.step(goal, close, self.cfg.max_speed);
        self.steps += 1;
        self.views.advance(self.build_scene(), self.build_cameras());
        self.settled = if self.world.placed() {
            self.settled + 1
        } else {
            0
        };
        let success = self.settled >= SETTLE_STEPS;
        Step {
            obs: self.observation(),
            reward: self.world.coverage() as f32,
            success,
            done: success || self.steps >= self.cfg.max_steps,
        }
    }

    fn state(&self) -> Vec<f32> {
        let w = &self.world;
        [
            w.gripper[0],
            w.gripper[1],
            w.opening,
            w.block.x,
            w.block.y,
            w.block.angle,
            f64::from(u8::from(w.held)),
            w.target[0],
            w.target[1],
            w.coverage(),
        ]
        .map(|x| x as f32)
        .to_vec()
    }

    fn expert_action(&mut self) -> Vec<f32> {
        let a = self.expert.act(&self.world);
        a.map(|x| x as f32).to_vec()
    }

    fn classify_failure(&self, trajectory: &[Vec<f32>]) -> FailureMode {
        classify(trajectory)
    }

    fn frame_extras(&mut self) -> Vec<(String, ArrayData)> {
        let w = self.world;
        let mut out = self.views.id_arrays(&self.spec.cameras);
        out.push((
            "block_pose".into(),
            f32_array(vec![3], [w.block.x, w.block.y, w.block.angle]),
        ));
        out.push(("target_pos".into(), f32_array(vec![2], w.target)));
        out.push((
            "held".into(),
            f32_array(vec![1], [f64::from(u8::from(w.held))]),
        ));
        out.push(("coverage".into(), f32_array(vec![1], [w.coverage()])));
        out.push((
            "keypoint".into(),
            f32_array(vec![4, 2], w.block_corners().into_iter().flatten()),
        ));
        out
    }

    fn step_extras(&mut self) -> Vec<(String, ArrayData)> {
        self.views.flow_arrays(&self.spec.cameras)
    }

    fn describe(&self) -> serde_json::Value {
        serde_json::json!({
            "task": "pickplace",
            "task_version": TASK_VERSION,
            "cameras": describe_top_and_wrist(self.cfg.resolution, self.cfg.wrist_span),
            "ids": ids::NAMES.iter().map(|(i, n)| serde_json::json!([i, n])).collect::<Vec<_>>(),
            "active_ids": [ids::BLOCK, ids::TARGET],
            // Algorithm 2 on the finger opening (agent_pos column 2), which moves by 0.25 a
            // step while the fingers travel and holds still once they are open, shut or on
            // the block; the keypoints are the gripper's positions at those frames.
            "keypoints": {
                "trace": { "key": keys::AGENT_POS, "columns": [2, 3] },
                "position": { "key": keys::AGENT_POS, "columns": [0, 2] },
                "epsilon": 0.1,
            },
            "block_side": BLOCK_SIDE,
            "target_side": TARGET_SIDE,
            "max_speed": self.cfg.max_speed,
            "grip_rate": GRIP_RATE,
            "flow": "flow_<camera>[t]: pixel displacement (du, dv) from frame t to frame t+1",
        })
    }
}

/// Why a pick-and-place episode failed, from its states ([`state`] columns): seed 000's
/// categories as this task shows them.
///
/// - never held the block: `execution-stalling` if the gripper moved less than 40 units in
///   all, `blind-execution` if it went on to the target region anyway, else `off-target`
///   (it closed elsewhere or never closed);
/// - held it at some point: `object-drop` if it let go outside the target, `execution-stalling`
///   if it still holds it over the target at the end (it never let go), else `off-target`
///   (it carried the block elsewhere).
pub fn classify(trajectory: &[Vec<f32>]) -> FailureMode {
    let Some(first) = trajectory.first() else {
        return FailureMode::Unclassified;
    };
    let col = |s: &Vec<f32>, c: usize| f64::from(s[c]);
    let ever_held = trajectory.iter().any(|s| col(s, state::HELD) > 0.5);
    let in_target = |s: &Vec<f32>| {
        let (dx, dy) = (
            col(s, state::GRIPPER) - col(first, state::TARGET),
            col(s, state::GRIPPER + 1) - col(first, state::TARGET + 1),
        );
        dx.abs() < TARGET_SIDE / 2.0 && dy.abs() < TARGET_SIDE / 2.0
    };
    if !ever_held {
        let travelled: f64 = trajectory
            .windows(2)
            .map(|p| {
                (col(&p[1], state::GRIPPER) - col(&p[0], state::GRIPPER))
                    .hypot(col(&p[1], state::GRIPPER + 1) - col(&p[0], state::GRIPPER + 1))
            })
            .sum();
        return if travelled < 40.0 {
            FailureMode::ExecutionStalling
        } else if trajectory.iter().any(in_target) {
            FailureMode::BlindExecution
        } else {
            FailureMode::OffTarget
        };
    }
    let last = trajectory.last().unwrap_or(first);
    let dropped = trajectory.windows(2).any(|p| {
        col(&p[0], state::HELD) > 0.5
            && col(&p[1], state::HELD) < 0.5
            && col(&p[1], state::COVERAGE) < SUCCESS_COVERAGE
    });
    if dropped {
        FailureMode::ObjectDrop
    } else if col(last, state::HELD) > 0.5 && col(last, state::COVERAGE) >= SUCCESS_COVERAGE {
        FailureMode::ExecutionStalling
    } else {
        FailureMode::OffTarget
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run_expert(env: &mut PickPlace, seed: u64) -> (bool, usize) {
        env.reset(seed);
        for t in 0..env.spec().max_steps {
            let a = env.expert_action();
            if env.step(&a).success {
                return (true, t + 1);
            }
        }
        (false, env.spec().max_steps)
    }

    #[test]
    fn expert_places_the_block_in_nearly_every_scenario() {
        let mut env = PickPlace::new(PickPlaceConfig {
            resolution: 24,
            ..Default::default()
        });
        let runs: Vec<(bool, usize)> = (0..200).map(|s| run_expert(&mut env, s)).collect();
        let solved = runs.iter().filter(|r| r.0).count();
        assert!(solved >= 196, "expert solved {solved} of 200");
        let longest = runs.iter().map(|r| r.1).max().unwrap();
        assert!(longest < 100, "longest expert episode {longest} steps");
    }

    #[test]
    fn algorithm_2_finds_the_close_and_the_open_in_every_demonstration() {
        let mut env = PickPlace::new(PickPlaceConfig {
            resolution: 24,
            ..Default::default()
        });
        for seed in 0..50 {
            // The frames a demonstration records: the observation before each action.
            let mut trace = vec![f64::from(env.reset(seed).low_dim[2])];
            loop {
                let a = env.expert_action();
                let step = env.step(&a);
                if step.done {
                    assert!(step.success, "seed {seed}");
                    break;
                }
                trace.push(f64::from(step.obs.low_dim[2]));
            }
            let pairs: Vec<[f64; 2]> = trace.iter().map(|&q| [q, q]).collect();
            let found = manirep_data::annotate::transition_indices(&pairs, 0.1);
            assert_eq!(found.len(), 2, "seed {seed}: transitions at {found:?}");
        }
    }

    #[test]
    fn grasp_needs_the_block_between_the_fingers() {
        let mut w = sample_scenario(1);
        w.gripper = [w.block.x + 40.0, w.block.y];
        for _ in 0..4 {
            w.step(w.gripper, true, 24.0);
        }
        assert!(!w.held, "closed beside the block yet holds it");
        assert_eq!(w.opening, 0.0);
        for _ in 0..4 {
            w.step(w.gripper, false, 24.0);
        }
        w.gripper = [w.block.x + 5.0, w.block.y - 5.0];
        for _ in 0..4 {
            w.step(w.gripper, true, 24.0);
        }
        assert!(w.held);
        assert!(w.opening > 0.0, "fingers stop on the block's faces");
        let before = w.block;
        let goal = [w.gripper[0] + 10.0, w.gripper[1]];
        w.step(goal, true, 24.0);
        assert_eq!(w.block.x, before.x + 10.0);
        w.step(w.gripper, false, 24.0);
        assert!(!w.held, "opening lets go");
    }

    #[test]
    fn reset_is_seeded_and_scenarios_vary() {
        let mut env = PickPlace::new(PickPlaceConfig {
            resolution: 24,
            ..Default::default()
        });
        let a = env.reset(7);
        assert_eq!(env.reset(7), a);
        assert_ne!(env.reset(8), a);
        let w = sample_scenario(8);
        assert!((w.target[0] - w.block.x).hypot(w.target[1] - w.block.y) >= 160.0);
    }

    #[test]
    fn failures_are_told_apart() {
        let mut env = PickPlace::new(PickPlaceConfig {
            resolution: 24,
            ..Default::default()
        });
        // Holding still: stalling.
        env.reset(3);
        let mut traj = vec![env.state()];
        for _ in 0..20 {
            let g = env.world().gripper;
            env.step(&[g[0] as f32, g[1] as f32, 0.0]);
            traj.push(env.state());
        }
        assert_eq!(classify(&traj), FailureMode::ExecutionStalling);
        // Straight to the target without the block: blind execution.
        env.reset(3);
        let t = env.world().target;
        let mut traj = vec![env.state()];
        for _ in 0..40 {
            env.step(&[t[0] as f32, t[1] as f32, 0.0]);
            traj.push(env.state());
        }
        assert_eq!(classify(&traj), FailureMode::BlindExecution);
        // Pick, then let go halfway: a drop.
        env.reset(3);
        let mut traj = vec![env.state()];
        while !env.world().held {
            let a = env.expert_action();
            env.step(&a);
            traj.push(env.state());
        }
        let g = env.world().gripper;
        env.step(&[g[0] as f32, g[1] as f32, 0.0]);
        traj.push(env.state());
        assert_eq!(classify(&traj), FailureMode::ObjectDrop);
    }

    #[test]
    fn flow_moves_the_block_with_the_gripper() {
        let mut env = PickPlace::new(PickPlaceConfig::default());
        env.reset(5);
        while !env.world().held {
            let a = env.expert_action();
            env.step(&a);
        }
        let before = env.world().block;
        let ids = env.frames()[0].ids.clone();
        let g = env.world().gripper;
        env.step(&[(g[0] + 16.0) as f32, g[1] as f32, 1.0]);
        let moved = env.world().block.x - before.x;
        assert!((moved - 16.0).abs() < 1e-9);
        let flow = env.flow(0);
        let scale = 96.0 / 512.0;
        let block_px: Vec<usize> = (0..ids.len()).filter(|&i| ids[i] == ids::BLOCK).collect();
        assert!(!block_px.is_empty());
        for i in block_px {
            assert!((f64::from(flow[2 * i]) - 16.0 * scale).abs() < 1e-4);
            assert!(flow[2 * i + 1].abs() < 1e-4);
        }
    }
}
