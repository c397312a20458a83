//! The observation encoder: one vision encoder per camera, features concatenated with the
//! (already normalised) low-dimensional state.

use crate::vision::{EncoderConfig, VisionEncoder};
use burn::module::Module;
use burn::tensor::{Device, Tensor};

/// Per-camera encoders plus low-dim pass-through.
#[derive(Module, Debug)]
pub struct ObsEncoder {
    cameras: Vec<VisionEncoder>,
    low_dim: usize,
    per_camera: usize,
}

impl ObsEncoder {
    /// One encoder per camera, each built from `config`.
    pub fn new(config: &EncoderConfig, cameras: usize, low_dim: usize, device: &Device) -> Self {
        Self {
            cameras: (0..cameras)
                .map(|c| config.init_camera(c, device))
                .collect(),
            low_dim,
            per_camera: config.out_dim,
        }
    }

    /// Width of one frame's feature vector.
    pub fn out_dim(&self) -> usize {
        self.cameras.len() * self.per_camera + self.low_dim
    }

    /// The encoder of camera `i`.
    pub fn camera(&self, i: usize) -> &VisionEncoder {
        &self.cameras[i]
    }

    /// Number of cameras.
    pub fn num_cameras(&self) -> usize {
        self.cameras.len()
    }

    /// `images[c]` is (N, 3, H, W) for camera c, `low_dim` is (N, S): -> (N, out_dim).
    pub fn forward(&self, images: Vec<Tensor<4>>, low_dim: Tensor<2>) -> Tensor<2> {
        assert_eq!(
            images.len(),
            self.cameras.len(),
            "one image batch per camera"
        );
        let mut parts: Vec<Tensor<2>> = self
            .cameras
            .iter()
            .zip(images)
            .map(|(enc, img)| enc.forward(img))
            .collect();
        if self.low_dim > 0 {
            parts.push(low_dim);
        }
        Tensor::cat(parts, 1)
    }
}
