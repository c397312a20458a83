//! Neural-network modules of manirep and the thin layer over burn.
//!
//! Owns: vision encoders (ResNet-18 with GroupNorm, a small CPU CNN, spatial-softmax and
//! average-pool heads), the multi-camera observation encoder, seed 000's auxiliary-task
//! decoders and losses, and the ConditionalUnet1D noise-prediction network of Diffusion Policy.
//! Also owns [`backend`] and [`params`], the only places that know how burn selects devices and
//! walks parameters, so that a burn upgrade touches this crate alone.
//!
//! Also owns [`cpu`]: the instruction-set cap and the report of which kernels a run chose.
//!
//! Must not know: files, datasets, noise schedulers or training loops. Modules are pure functions
//! of their inputs and parameters.

pub mod act;
pub mod backend;
pub mod conv;
pub mod cpu;
pub mod decoders;
pub mod detection;
mod flex;
pub mod imagenet;
pub mod norm;
pub mod obs;
pub mod optim_kernels;
pub mod params;
pub mod profile;
pub mod simd;
pub mod temporal;
pub mod tfd;
pub mod unet;
pub mod vgg;
pub mod vision;
pub mod vit;

/// Re-exported so that downstream crates use the exact pinned burn through this layer.
pub use burn;
pub use burn::tensor::{Device, Int, Tensor, TensorData};
