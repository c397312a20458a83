//! The auxiliary tasks of joint training, by name: what the trainer decodes from the encoder's
//! latents and what `annotate` writes ground truth for. One enum for both, so a config's
//! `aux.tasks`, `manirep annotate --aux` and a study's preparation name the same things.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// An auxiliary task (the auxiliary-task paper's Table III).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AuxTask {
    /// Reconstruct the current frame (L2 on [-1, 1] pixels); needs no ground truth.
    Image,
    /// Active-object mask of the current frame (binary cross-entropy): `mask_<cam>`, uint8
    /// (H, W), from `ids_<cam>` (Algorithm 1).
    Mask,
    /// The episode's (up to) four keypoints, from the current frame (L2 on the valid ones):
    /// `keypoints_<cam>` float32 (4, 2) and `keypoints_valid_<cam>` float32 (4), the
    /// gripper-transition keypoints in the camera of each frame (Algorithm 2).
    Keypoints,
    /// Optical flow from the previous observation to the current one (L2, pixels):
    /// `flow_<cam>` float32 (H, W, 2), exact from the simulator or by global matching.
    Flow,
}

impl AuxTask {
    /// Every task, in the order losses are reported.
    pub const ALL: [AuxTask; 4] = [
        AuxTask::Image,
        AuxTask::Mask,
        AuxTask::Keypoints,
        AuxTask::Flow,
    ];

    /// The tasks whose ground truth a store must hold.
    pub const WITH_GROUND_TRUTH: [AuxTask; 3] = [AuxTask::Mask, AuxTask::Keypoints, AuxTask::Flow];

    /// The lowercase name used in configs, metrics and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            AuxTask::Image => "image",
            AuxTask::Mask => "mask",
            AuxTask::Keypoints => "keypoints",
            AuxTask::Flow => "flow",
        }
    }

    /// Whether the task reads ground truth from the store.
    pub fn needs_ground_truth(self) -> bool {
        self != AuxTask::Image
    }
}

impl fmt::Display for AuxTask {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for AuxTask {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        AuxTask::ALL
            .into_iter()
            .find(|t| t.name() == s)
            .ok_or_else(|| {
                format!("unknown auxiliary task '{s}' (expected image, mask, keypoints or flow)")
            })
    }
}
