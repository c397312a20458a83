//! PushT: push a T-shaped block onto a goal pose with a disk agent (REFERENCE.md section 2).

#[allow(clippy::all, clippy::pedantic, unsafe_op_in_unsafe_fn)]
mod chipmunk_ffi;
pub mod expert;
pub mod failure;
pub mod geometry;
pub mod np_random;
pub mod physics;
pub mod render;
pub mod variant;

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

pub use variant::Variant;

use crate::env::{Env, EnvSpec, FailureMode, Step};
use crate::views::{Views, describe_top_and_wrist, f32_array};
use expert::{Expert, ExpertView};
use geometry::{GOAL, T_PARTS, coverage, reward};
use manirep_data::Observation;
use manirep_data::store::ArrayData;
use physics::{AGENT_RADIUS, Physics, PhysicsConfig, WALL_RADIUS, WALLS};
use render::{Camera, Frame, Item, Scene, Shape};
use variant::Appearance;

/// Instance ids in the id buffers (0 is the floor).
pub mod ids {
    /// The four walls.
    pub const WALLS: u8 = 1;
    /// The goal region.
    pub const GOAL: u8 = 2;
    /// The T block.
    pub const BLOCK: u8 = 3;
    /// The agent's disk.
    pub const AGENT: u8 = 4;
    /// First distractor (`clutter`); distractors take consecutive ids.
    pub const DISTRACTOR: u8 = 5;
    /// The out-of-distribution nuisance object (`ood-object`).
    pub const NUISANCE: u8 = 9;
    /// Names for legends, in id order.
    pub const NAMES: [(u8, &str); 9] = [
        (1, "walls"),
        (2, "goal"),
        (3, "block"),
        (4, "agent"),
        (5, "distractor"),
        (6, "distractor"),
        (7, "distractor"),
        (8, "distractor"),
        (9, "nuisance"),
    ];
}

/// Colours of the reference renderer (gym-pusht 0.1.8, measured).
mod colors {
    pub const FLOOR: [u8; 3] = [255, 255, 255];
    pub const GOAL: [u8; 3] = [144, 238, 144];
    pub const BLOCK_EDGE: [u8; 3] = [119, 136, 153];
    pub const BLOCK_FILL: [u8; 3] = [143, 163, 184];
    pub const AGENT_EDGE: [u8; 3] = [65, 105, 225];
    pub const AGENT_FILL: [u8; 3] = [78, 126, 255];
    pub const WALLS: [u8; 3] = [211, 211, 211];
    /// Distractor colours, none of them a task colour.
    pub const DISTRACTORS: [[u8; 3]; 5] = [
        [230, 159, 0],
        [204, 121, 167],
        [240, 228, 66],
        [213, 94, 0],
        [86, 180, 233],
    ];
    pub const NUISANCE: [u8; 3] = [200, 30, 200];
}

/// Version of the task definition written into stores; bump when dynamics or rendering change.
pub const TASK_VERSION: u32 = 1;

/// Construction parameters of PushT.
#[derive(Clone, Debug)]
pub struct PushTConfig {
    /// Image side of both cameras.
    pub resolution: usize,
    /// World units across the wrist camera's view.
    pub wrist_span: f64,
    /// Appearance variant.
    pub variant: Variant,
    /// Physics constants.
    pub physics: PhysicsConfig,
    /// Episode length limit.
    pub max_steps: usize,
}

impl Default for PushTConfig {
    fn default() -> Self {
        Self {
            resolution: 96,
            wrist_span: 128.0,
            variant: Variant::default(),
            physics: PhysicsConfig::default(),
            max_steps: 300,
        }
    }
}

/// The PushT task with its two cameras.
pub struct PushT {
    cfg: PushTConfig,
    spec: EnvSpec,
    physics: Physics,
    look: Appearance,
    expert: Expert,
    steps: usize,
    coverage: f64,
    /// Top and wrist views, now and before the last step.
    views: Views<2>,
}

impl PushT {
    /// A new task (call [`Env::reset`] before stepping).
    pub fn new(cfg: PushTConfig) -> Self {
        let n = cfg.resolution;
        let spec = EnvSpec {
            task: cfg.variant.task_name(n),
            cameras: vec!["top".into(), "wrist".into()],
            image_size: (n, n),
            low_dim: 2,
            action_dim: 2,
            action_low: vec![0.0, 0.0],
            action_high: vec![512.0, 512.0],
            max_steps: cfg.max_steps,
        };
        Self {
            physics: Physics::new(cfg.physics.clone()),
            spec,
            look: Appearance::default(),
            expert: Expert::jittered(0),
            steps: 0,
            coverage: 0.0,
            views: Views::new(n, colors::FLOOR),
            cfg,
        }
    }

    /// Fraction of the goal covered by the block now.
    pub fn coverage(&self) -> f64 {
        self.coverage
    }

    /// The simulated world (privileged).
    pub fn physics(&self) -> &Physics {
        &self.physics
    }

    /// Cameras of the current frame: top, wrist.
    pub fn cameras(&self) -> &[Camera; 2] {
        self.views.cameras()
    }

    /// Current frames (RGB and instance ids): top, wrist.
    pub fn frames(&self) -> &[Frame; 2] {
        self.views.frames()
    }

    /// Scene of the current frame (item poses, light), for ground truth.
    pub fn scene(&self) -> &Scene {
        self.views.scene()
    }

    /// Exact optical flow of the last step for camera `cam` (0 top, 1 wrist): H*W*2 pixel
    /// displacements from the frame before the step to the frame after it.
    pub fn flow(&self, cam: usize) -> Vec<f32> {
        self.views.flow(cam)
    }

    fn build_scene(&self) -> Scene {
        let block = self.physics.block_pose();
        let agent = self.physics.agent_pos();
        let agent_pose = geometry::Pose::new(agent[0], agent[1], 0.0);
        let polys = |parts: &[[geometry::Vec2; 4]]| {
            parts
                .iter()
                .map(|p| Shape::Polygon(p.to_vec()))
                .collect::<Vec<_>>()
        };
        // The reference outlines the block and the agent in a darker shade.
        let inset = T_PARTS.map(|p| {
            let (x0, x1, y0, y1) = (p[0][0] + 2.0, p[1][0] - 2.0, p[0][1] + 2.0, p[2][1] - 2.0);
            [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]
        });
        let mut items = vec![Item {
            id: ids::GOAL,
            shapes: polys(&T_PARTS),
            pose: GOAL,
            color: colors::GOAL,
            height: 0.0,
        }];
        items.extend(self.look.decals.iter().cloned());
        items.extend([
            Item {
                id: ids::BLOCK,
                shapes: polys(&T_PARTS),
                pose: block,
                color: colors::BLOCK_EDGE,
                height: 25.0,
            },
            Item {
                id: ids::BLOCK,
                shapes: polys(&inset),
                pose: block,
                color: colors::BLOCK_FILL,
                height: 25.0,
            },
            Item {
                id: ids::AGENT,
                shapes: vec![Shape::Circle {
                    radius: AGENT_RADIUS,
                }],
                pose: agent_pose,
                color: colors::AGENT_EDGE,
                height: 30.0,
            },
            Item {
                id: ids::AGENT,
                shapes: vec![Shape::Circle { radius: 11.0 }],
                pose: agent_pose,
                color: colors::AGENT_FILL,
                height: 30.0,
            },
            Item {
                id: ids::WALLS,
                shapes: wall_shapes(),
                pose: geometry::Pose::new(0.0, 0.0, 0.0),
                color: colors::WALLS,
                height: 15.0,
            },
        ]);
        Scene {
            floor: colors::FLOOR,
            items,
            light: self.look.light.clone(),
            intensity: self.look.intensity,
        }
    }

    fn build_cameras(&self) -> [Camera; 2] {
        let n = self.cfg.resolution;
        let agent = self.physics.agent_pos();
        [
            Camera::top(n, n),
            Camera {
                center: agent,
                span: self.cfg.wrist_span,
                width: n,
                height: n,
            },
        ]
    }

    fn observation(&self) -> Observation {
        let a = self.physics.agent_pos();
        Observation {
            images: self.views.images(),
            low_dim: vec![a[0] as f32, a[1] as f32],
            goal: Vec::new(),
        }
    }
}

/// The walls as rectangles around their segments.
fn wall_shapes() -> Vec<Shape> {
    WALLS
        .iter()
        .map(|[a, b]| {
            let (x0, x1) = (a[0].min(b[0]) - WALL_RADIUS, a[0].max(b[0]) + WALL_RADIUS);
            let (y0, y1) = (a[1].min(b[1]) - WALL_RADIUS, a[1].max(b[1]) + WALL_RADIUS);
            Shape::Polygon(vec![[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
        })
        .collect()
}

impl Env for PushT {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Observation {
        self.physics = Physics::new(self.cfg.physics.clone());
        let (agent, block) = sample_scenario(seed);
        self.physics.set_state(agent, block);
        self.look = self.cfg.variant.appearance(seed);
        self.expert = Expert::jittered(seed);
        self.steps = 0;
        self.coverage = coverage(&self.physics.block_pose(), &GOAL);
        self.views.reset(self.build_scene(), self.build_cameras());
        self.observation()
    }

    fn step(&mut self, action: &[f32]) -> Step {
        // A non-finite action holds the agent where it is; bounds are the arena.
        let here = self.physics.agent_pos();
        let target = [0, 1].map(|i| {
            let a = action.get(i).copied().unwrap_or(f32::NAN) as f64;
            if a.is_finite() {
                a.clamp(0.0, 512.0)
            } else {
                here[i]
            }
        });
        self.physics.step(target);
        self.steps += 1;
        self.coverage = coverage(&self.physics.block_pose(), &GOAL);
        self.views.advance(self.build_scene(), self.build_cameras());
        let success = self.coverage > geometry::SUCCESS_COVERAGE;
        Step {
            obs: self.observation(),
            reward: reward(self.coverage) as f32,
            success,
            done: success || self.steps >= self.cfg.max_steps,
        }
    }

    fn state(&self) -> Vec<f32> {
        let a = self.physics.agent_pos();
        let b = self.physics.block_pose();
        let angle = b.angle.rem_euclid(std::f64::consts::TAU);
        [a[0], a[1], b.x, b.y, angle].map(|x| x as f32).to_vec()
    }

    fn classify_failure(&self, trajectory: &[Vec<f32>]) -> FailureMode {
        failure::classify(trajectory)
    }

    fn expert_action(&mut self) -> Vec<f32> {
        let view = ExpertView {
            agent: self.physics.agent_pos(),
            agent_vel: self.physics.agent_vel(),
            block: self.physics.block_pose(),
        };
        let a = self.expert.act(&view);
        vec![a[0] as f32, a[1] as f32]
    }

    fn frame_extras(&mut self) -> Vec<(String, ArrayData)> {
        let b = self.physics.block_pose();
        let corners = geometry::t_parts(&b);
        let mut out = self.views.id_arrays(&self.spec.cameras);
        out.push(("block_pose".into(), f32_array(vec![3], [b.x, b.y, b.angle])));
        out.push((
            "agent_vel".into(),
            f32_array(vec![2], self.physics.agent_vel()),
        ));
        out.push((
            "agent_contact".into(),
            f32_array(vec![1], [self.physics.agent_contact() as u8 as f64]),
        ));
        out.push((
            "contact_points".into(),
            f32_array(vec![1], [self.physics.contact_points() as f64]),
        ));
        out.push(("coverage".into(), f32_array(vec![1], [self.coverage])));
        // The reference's 8 keypoints: the bar's corners, then the stem's.
        out.push((
            "keypoint".into(),
            f32_array(vec![8, 2], corners.iter().flatten().flatten().copied()),
        ));
        out
    }

    fn step_extras(&mut self) -> Vec<(String, ArrayData)> {
        self.views.flow_arrays(&self.spec.cameras)
    }

    fn describe(&self) -> serde_json::Value {
        serde_json::json!({
            "task": "pusht",
            "task_version": TASK_VERSION,
            "variant": self.cfg.variant,
            "cameras": describe_top_and_wrist(self.cfg.resolution, self.cfg.wrist_span),
            "ids": ids::NAMES.iter().map(|(i, n)| serde_json::json!([i, n])).collect::<Vec<_>>(),
            "active_ids": [ids::BLOCK, ids::GOAL],
            "physics": {
                "dt": self.cfg.physics.dt, "substeps": self.cfg.physics.substeps,
                "kp": self.cfg.physics.kp, "kv": self.cfg.physics.kv,
                "friction": self.cfg.physics.friction, "damping": self.cfg.physics.damping,
            },
            "goal": [GOAL.x, GOAL.y, GOAL.angle],
            "flow": "flow_<camera>[t]: pixel displacement (du, dv) from frame t to frame t+1",
        })
    }
}
