//! The names of an episode store's arrays: the only place that spells a key or its
//! per-camera form, so that writers (demonstrations, annotation, replay, importers) and
//! readers (training, pictures, studies) cannot disagree.
//!
//! Per-camera arrays are `<kind>_<camera>`: `image_top`, `ids_top`, `mask_top`, `flow_top`,
//! `keypoints_top`, `keypoints_valid_top`, `camera_top` (per-frame projection matrices),
//! `goal_top` (the episode's goal frame). A camera is named by its image key without the
//! `image_` prefix (`image_top` -> `top`); an image key of another scheme (an imported store's
//! `img`) names itself.

/// Actions, one row per frame.
pub const ACTION: &str = "action";
/// The agent's (gripper's) position and, where a task has them, further proprioception.
pub const AGENT_POS: &str = "agent_pos";
/// A native task's state at each frame (object and agent poses).
pub const STATE: &str = "state";
/// A worker task's full simulator state at each frame (MuJoCo's flattened state), which
/// replay restores to render ids, flow and camera matrices after the fact.
pub const SIM_STATE: &str = "sim_state";

/// A per-camera array of a store.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum CameraArray {
    /// RGB frames (N, H, W, 3) u8.
    Image,
    /// Instance ids per pixel (N, H, W) u8.
    Ids,
    /// The active-object mask (N, H, W) u8, 0 or 1.
    Mask,
    /// Optical flow from frame t to t + 1 (N, H, W, 2) f32, pixels.
    Flow,
    /// The episode's keypoints in pixels (N, 4, 2) f32.
    Keypoints,
    /// Which keypoints exist (N, 4) f32, 0 or 1.
    KeypointsValid,
    /// The camera's 3 x 4 projection `K [R | t]` at each frame (N, 3, 4) f64 (a camera that
    /// moves).
    Projection,
    /// The boxes of the hand (gripper / agent) and of the object of change, (N, 2, 4) f32,
    /// normalised (cx, cy, w, h) (seed 001's SCOD labels, `annotate --aux tfd`).
    Boxes,
    /// Which of the two boxes the frame shows (N, 2) f32, 0 or 1.
    BoxesValid,
    /// The episode's goal frame (N, H, W, 3) u8, the same on every frame of an episode: what
    /// the camera sees in the expert's final state of the episode's scenario (goal-conditioned
    /// tasks; zstd stores the repeats of a chunk at about the cost of one frame).
    Goal,
}

impl CameraArray {
    /// Every kind, those whose prefix extends another's first (so that [`CameraArray::parse`]
    /// reads `keypoints_valid_top` as validity, not as keypoints of camera `valid_top`).
    pub const ALL: [CameraArray; 10] = [
        CameraArray::KeypointsValid,
        CameraArray::Keypoints,
        CameraArray::BoxesValid,
        CameraArray::Boxes,
        CameraArray::Image,
        CameraArray::Ids,
        CameraArray::Mask,
        CameraArray::Flow,
        CameraArray::Projection,
        CameraArray::Goal,
    ];

    /// The key's prefix, with its trailing underscore.
    pub const fn prefix(self) -> &'static str {
        match self {
            CameraArray::Image => "image_",
            CameraArray::Ids => "ids_",
            CameraArray::Mask => "mask_",
            CameraArray::Flow => "flow_",
            CameraArray::Keypoints => "keypoints_",
            CameraArray::KeypointsValid => "keypoints_valid_",
            CameraArray::Projection => "camera_",
            CameraArray::Goal => "goal_",
            CameraArray::Boxes => "boxes_",
            CameraArray::BoxesValid => "boxes_valid_",
        }
    }

    /// The array of camera `camera` (a camera name, not an image key).
    pub fn key(self, camera: &str) -> String {
        format!("{}{camera}", self.prefix())
    }

    /// The array of the camera whose images are `image_key` (see [`camera_name`]).
    pub fn key_for_image(self, image_key: &str) -> String {
        self.key(camera_name(image_key))
    }

    /// (kind, camera) of a per-camera key, `None` for any other key.
    pub fn parse(key: &str) -> Option<(CameraArray, &str)> {
        Self::ALL.iter().find_map(|&k| {
            key.strip_prefix(k.prefix())
                .filter(|c| !c.is_empty())
                .map(|c| (k, c))
        })
    }

    /// Whether `key` is an array of this kind (of any camera).
    pub fn matches(self, key: &str) -> bool {
        Self::parse(key).is_some_and(|(k, _)| k == self)
    }
}

/// The camera an image key names: `image_top` -> `top`; a key without the prefix names itself.
pub fn camera_name(image_key: &str) -> &str {
    image_key
        .strip_prefix(CameraArray::Image.prefix())
        .unwrap_or(image_key)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_round_trip_and_validity_is_not_a_camera() {
        for k in CameraArray::ALL {
            assert_eq!(CameraArray::parse(&k.key("wrist")), Some((k, "wrist")));
        }
        assert_eq!(
            CameraArray::parse("keypoints_valid_top"),
            Some((CameraArray::KeypointsValid, "top"))
        );
        assert!(CameraArray::Keypoints.matches("keypoints_top"));
        assert!(!CameraArray::Keypoints.matches("keypoints_valid_top"));
        assert_eq!(CameraArray::parse("action"), None);
        assert_eq!(CameraArray::parse("mask_"), None);
        assert_eq!(camera_name("image_top"), "top");
        assert_eq!(camera_name("img"), "img");
        assert_eq!(CameraArray::Flow.key_for_image("image_top"), "flow_top");
    }
}
