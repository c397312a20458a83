//! The environment contract shared by native tasks and (later) Python-worker environments.

use manirep_data::Observation;
use manirep_data::store::ArrayData;
use serde::{Deserialize, Serialize};

/// What an environment offers: cameras, observation and action widths, limits.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnvSpec {
    /// Task name, e.g. `reach`.
    pub task: String,
    /// Camera names in observation order.
    pub cameras: Vec<String>,
    /// (height, width) of every camera image.
    pub image_size: (usize, usize),
    /// Width of the low-dim observation.
    pub low_dim: usize,
    /// Width of an action.
    pub action_dim: usize,
    /// Lower action bound per dimension.
    pub action_low: Vec<f32>,
    /// Upper action bound per dimension.
    pub action_high: Vec<f32>,
    /// Episode length limit.
    pub max_steps: usize,
}

/// The outcome of one step.
#[derive(Clone, Debug)]
pub struct Step {
    /// Observation after the step.
    pub obs: Observation,
    /// Reward of the step.
    pub reward: f32,
    /// Task solved.
    pub success: bool,
    /// Episode over (success, failure or limit).
    pub done: bool,
}

/// Why an evaluation episode failed, judged from its privileged trajectory. The first five are
/// seed 000's categories (its Table VI); the rest are PushT's own. A task names only the ones
/// that apply to it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FailureMode {
    /// The gripper is blocked by an object and cannot go on.
    GripperStuck,
    /// The policy stops producing motion: the robot freezes before the task is done.
    ExecutionStalling,
    /// The robot acts on the wrong place: the object ends away from its target.
    OffTarget,
    /// A later stage is started although an earlier one failed.
    BlindExecution,
    /// The object is dropped on the way.
    ObjectDrop,
    /// PushT: the block never moved.
    NeverTouched,
    /// PushT: the block ends on the goal position at the wrong angle.
    WrongOrientation,
    /// None of the task's categories fits.
    Unclassified,
}

impl FailureMode {
    /// The kebab-case name used in results and tables.
    pub fn name(self) -> &'static str {
        match self {
            FailureMode::GripperStuck => "gripper-stuck",
            FailureMode::ExecutionStalling => "execution-stalling",
            FailureMode::OffTarget => "off-target",
            FailureMode::BlindExecution => "blind-execution",
            FailureMode::ObjectDrop => "object-drop",
            FailureMode::NeverTouched => "never-touched",
            FailureMode::WrongOrientation => "wrong-orientation",
            FailureMode::Unclassified => "unclassified",
        }
    }

    /// A row label for tables.
    pub fn label(self) -> &'static str {
        match self {
            FailureMode::GripperStuck => "Gripper Stuck",
            FailureMode::ExecutionStalling => "Execution Stalling",
            FailureMode::OffTarget => "Off-target Execution",
            FailureMode::BlindExecution => "Blind Execution",
            FailureMode::ObjectDrop => "Object Drop",
            FailureMode::NeverTouched => "Block Never Touched",
            FailureMode::WrongOrientation => "Wrong Orientation",
            FailureMode::Unclassified => "Unclassified",
        }
    }
}

/// A seeded, steppable task.
pub trait Env: Send {
    /// Static description.
    fn spec(&self) -> &EnvSpec;
    /// Start the scenario of `seed` (the same seed gives the same scenario everywhere).
    fn reset(&mut self, seed: u64) -> Observation;
    /// Apply one action.
    fn step(&mut self, action: &[f32]) -> Step;
    /// Privileged simulator state (for experts, ground truth and failure analysis).
    fn state(&self) -> Vec<f32>;
    /// The scripted expert's action for the current state.
    fn expert_action(&mut self) -> Vec<f32>;
    /// Ground truth of the current frame to record beside the observation (instance ids,
    /// privileged poses, contacts), one array per key without the time axis.
    fn frame_extras(&mut self) -> Vec<(String, ArrayData)> {
        Vec::new()
    }
    /// Ground truth of the last step (optical flow from the frame before it to the frame after
    /// it), one array per key without the time axis; recorded with the frame before the step.
    fn step_extras(&mut self) -> Vec<(String, ArrayData)> {
        Vec::new()
    }
    /// Why a failed episode failed, from its privileged states (the initial state, then the
    /// state after every step, as [`Env::state`] returns them).
    fn classify_failure(&self, trajectory: &[Vec<f32>]) -> FailureMode {
        let _ = trajectory;
        FailureMode::Unclassified
    }
    /// What a store should remember about the task: version, variant, camera models.
    fn describe(&self) -> serde_json::Value {
        serde_json::Value::Null
    }
}
