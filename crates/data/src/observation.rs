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

/// Camera images (in the task's camera order) plus low-dimensional state (proprioception).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    /// One image per camera.
    pub images: Vec<Image>,
    /// Low-dimensional observation, unnormalised.
    pub low_dim: Vec<f32>,
}
