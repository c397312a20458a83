//! One time step's observation, as environments produce it and policies consume it.

use serde::{Deserialize, Serialize};

/// An RGB image, rows top to bottom, `height * width * 3` bytes (HWC).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Image {
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// Interleaved RGB bytes.
    pub data: Vec<u8>,
}

impl Image {
    /// A blank (black) image.
    pub fn new(height: usize, width: usize) -> Self {
        Self {
            height,
            width,
            data: vec![0; height * width * 3],
        }
    }
}

/// Camera images (in the task's camera order) plus low-dimensional state (proprioception),
/// and the scenario's goal frames when the evaluator serves them.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    /// One image per camera.
    pub images: Vec<Image>,
    /// Low-dimensional observation, unnormalised.
    pub low_dim: Vec<f32>,
    /// The scenario's goal frame per camera (what the expert's final state looks like), for a
    /// policy that asks for it (`manirep_policy::Policy::wants_goal`);
    /// empty otherwise.
    #[serde(default)]
    pub goal: Vec<Image>,
}
