//! The Diffusion Policy network (observation encoder + ConditionalUnet1D), its training loss
//! and its denoising loop.

use crate::class::PolicyNet;
use crate::config::{AuxConfig, PolicyConfig, RunConfig};
use crate::objective::{AuxHeads, HeadSpec, decoder_grid};
use crate::scheduler::{NoiseSchedule, Sampler};
use manirep_data::loader::{Batch, ImageBatch};
use manirep_nn::burn;
use manirep_nn::burn::module::Module;
use manirep_nn::obs::ObsEncoder;
use manirep_nn::unet::ConditionalUnet1d;
use manirep_nn::{Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

/// Widths the network is built for (taken from the data).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Dims {
    /// Cameras.
    pub cameras: usize,
    /// Low-dim observation width.
    pub low_dim: usize,
    /// Action width.
    pub action: usize,
}

/// Observation encoder and noise-prediction network, trained together, with the auxiliary
/// decoders of joint training when there are any (inference never uses them, and a policy
/// loads from a checkpoint without them).
#[derive(Module, Debug)]
pub struct DiffusionModel {
    /// Per-camera encoders plus low-dim state.
    pub obs_encoder: ObsEncoder,
    /// Noise-prediction network.
    pub unet: ConditionalUnet1d,
    /// Auxiliary decoders: empty, or one set.
    pub aux: Vec<AuxHeads>,
}

impl DiffusionModel {
    /// Build with the policy configuration.
    pub fn new(cfg: &PolicyConfig, dims: Dims, device: &Device) -> Self {
        let obs_encoder = ObsEncoder::new(&cfg.encoder, dims.cameras, dims.low_dim, device);
        let cond = obs_encoder.out_dim() * cfg.n_obs_steps;
        let unet = cfg.unet.init(dims.action, cond, device);
        Self {
            obs_encoder,
            unet,
            aux: Vec::new(),
        }
    }

    /// The policy with auxiliary decoders for `aux.tasks` (none when the list is empty); the
    /// decoders are initialised after the policy, so the policy's initial weights do not
    /// depend on them.
    pub fn with_aux(cfg: &PolicyConfig, aux: &AuxConfig, dims: Dims, device: &Device) -> Self {
        let mut m = Self::new(cfg, dims, device);
        m.aux = aux_decoders(cfg, aux, dims, device);
        m
    }

    /// Global condition (B, To * F) from per-camera images (B * To, 3, h, w) and low-dim
    /// state (B * To, S), frames of a window adjacent.
    pub fn condition(&self, images: Vec<Tensor<4>>, low_dim: Tensor<2>, batch: usize) -> Tensor<2> {
        window_features(self.obs_encoder.forward(images, low_dim), batch)
    }
}

impl PolicyNet for DiffusionModel {
    const SAMPLES: bool = true;

    fn build(cfg: &RunConfig, dims: Dims, device: &Device) -> Self {
        Self::with_aux(&cfg.policy, &cfg.aux, dims, device)
    }

    fn build_for_inference(cfg: &RunConfig, dims: Dims, device: &Device) -> Self {
        Self::new(&cfg.policy, dims, device)
    }

    fn encoder(&self) -> &ObsEncoder {
        &self.obs_encoder
    }

    fn aux_heads(&self) -> Option<&AuxHeads> {
        self.aux.first()
    }

    fn action_loss(
        &self,
        feats: Tensor<2>,
        batch: &Batch,
        cfg: &RunConfig,
        dims: Dims,
        rng: &mut ChaCha8Rng,
    ) -> Tensor<1> {
        let schedule = NoiseSchedule::new(cfg.policy.noise.clone());
        let device = feats.device();
        action_loss(
            self,
            &schedule,
            feats,
            batch,
            dims,
            cfg.policy.horizon,
            rng,
            &device,
        )
    }

    /// Fixed noise from `rng`; diffusion steps cycle through the schedule by window index,
    /// so every step is scored equally often.
    fn held_out_loss(
        &self,
        feats: Tensor<2>,
        batch: &Batch,
        first: usize,
        cfg: &RunConfig,
        dims: Dims,
        rng: &mut ChaCha8Rng,
    ) -> Tensor<1> {
        let p = &cfg.policy;
        let schedule = NoiseSchedule::new(p.noise.clone());
        let steps = schedule.config.num_train_timesteps;
        let (b, device) = (batch.size, feats.device());
        let cond = window_features(feats, b);
        let shape = [b, p.horizon, dims.action];
        let actions =
            Tensor::<3>::from_data(TensorData::new(batch.actions.clone(), shape), &device);
        let noise = randn(rng, b * p.horizon * dims.action);
        let t: Vec<usize> = (first..first + b).map(|i| i % steps).collect();
        noise_prediction_loss(self, &schedule, cond, actions, noise, &t)
    }

    fn act(
        &self,
        feats: Tensor<2>,
        batch: usize,
        cfg: &RunConfig,
        dims: Dims,
        rng: &mut ChaCha8Rng,
    ) -> Tensor<3> {
        let p = &cfg.policy;
        let cond = window_features(feats, batch);
        let schedule = NoiseSchedule::new(p.noise.clone());
        sample_actions(
            self,
            &schedule,
            cond,
            p.inference,
            p.horizon,
            dims.action,
            rng,
        )
    }

    fn chunk_start(_: &RunConfig) -> usize {
        0
    }
}

/// The auxiliary decoders of joint training for a policy's encoders: one set for `aux.tasks`,
/// or none when the list is empty. Every class builds its own network first and these after
/// it, so the policy's initial weights do not depend on the tasks.
pub fn aux_decoders(
    cfg: &PolicyConfig,
    aux: &AuxConfig,
    dims: Dims,
    device: &Device,
) -> Vec<AuxHeads> {
    if aux.tasks.is_empty() {
        return Vec::new();
    }
    let crop = cfg
        .crop
        .expect("joint training needs policy.crop (checked on load)");
    let spec = HeadSpec {
        cfg: aux,
        latent: cfg.encoder.out_dim,
        grid: decoder_grid(crop, cfg.encoder.downsampling()),
        crop,
    };
    vec![AuxHeads::new(&spec, dims.cameras, device)]
}

/// Per-window features (B, To * F) from per-frame ones (B * To, F), a window's frames adjacent:
/// the condition of the U-Net, the input of a BC head.
pub fn window_features(feats: Tensor<2>, batch: usize) -> Tensor<2> {
    let [n, f] = feats.dims();
    feats.reshape([batch, n / batch * f])
}

/// Host image batch -> tensor (n, 3, h, w).
pub fn image_tensor(b: &ImageBatch, device: &Device) -> Tensor<4> {
    Tensor::from_data(
        TensorData::new(b.data.clone(), [b.n, 3, b.height, b.width]),
        device,
    )
}

/// Standard normal values from `rng`.
pub fn randn(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..n)
        .map(|_| rng.sample::<f32, _>(StandardNormal))
        .collect()
}

/// The RNG of training step `step` (noise and diffusion steps), a pure function of the seed.
pub fn step_rng(seed: u64, step: usize) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(
        seed.wrapping_mul(0x2545_F491_4F6C_DD1D) ^ (step as u64).wrapping_add(1).rotate_left(29),
    )
}

/// The batch's images as tensors, one (B * To, 3, h, w) per camera, and its low-dim state.
pub fn batch_inputs(batch: &Batch, dims: Dims, device: &Device) -> (Vec<Tensor<4>>, Tensor<2>) {
    let images = batch
        .images
        .iter()
        .map(|i| image_tensor(i, device))
        .collect();
    let n_frames = batch.images.first().map(|i| i.n).unwrap_or(batch.size);
    let low_dim = Tensor::from_data(
        TensorData::new(batch.low_dim.clone(), [n_frames, dims.low_dim]),
        device,
    );
    (images, low_dim)
}

/// The epsilon-prediction MSE of one batch.
pub fn diffusion_loss(
    model: &DiffusionModel,
    schedule: &NoiseSchedule,
    batch: &Batch,
    dims: Dims,
    horizon: usize,
    rng: &mut ChaCha8Rng,
    device: &Device,
) -> Tensor<1> {
    let (images, low_dim) = batch_inputs(batch, dims, device);
    let feats = model.features(images, low_dim);
    action_loss(model, schedule, feats, batch, dims, horizon, rng, device)
}

/// The epsilon-prediction MSE given the batch's per-frame features (B * To, F).
#[allow(clippy::too_many_arguments)]
pub fn action_loss(
    model: &DiffusionModel,
    schedule: &NoiseSchedule,
    feats: Tensor<2>,
    batch: &Batch,
    dims: Dims,
    horizon: usize,
    rng: &mut ChaCha8Rng,
    device: &Device,
) -> Tensor<1> {
    let b = batch.size;
    let cond = window_features(feats, b);
    let actions = Tensor::<3>::from_data(
        TensorData::new(batch.actions.clone(), [b, horizon, dims.action]),
        device,
    );
    let (noise, t) = diffusion_draws(rng, b, horizon * dims.action, schedule);
    noise_prediction_loss(model, schedule, cond, actions, noise, &t)
}

/// The random part of a training step's epsilon-prediction loss, in the order it is drawn:
/// standard normal noise for `b` windows of `per_window` action values each, then one
/// diffusion step per window, uniform over the schedule's training steps.
pub fn diffusion_draws(
    rng: &mut ChaCha8Rng,
    b: usize,
    per_window: usize,
    schedule: &NoiseSchedule,
) -> (Vec<f32>, Vec<usize>) {
    let noise = randn(rng, b * per_window);
    let t = (0..b)
        .map(|_| rng.random_range(0..schedule.config.num_train_timesteps))
        .collect();
    (noise, t)
}

/// The epsilon-prediction MSE of clean normalised `actions` (B, horizon, action) noised with
/// `noise` (as many values) to the diffusion steps `t` (one per window), given the condition.
pub fn noise_prediction_loss(
    model: &DiffusionModel,
    schedule: &NoiseSchedule,
    cond: Tensor<2>,
    actions: Tensor<3>,
    noise: Vec<f32>,
    t: &[usize],
) -> Tensor<1> {
    let device = &cond.device();
    let shape = actions.dims();
    let b = shape[0];
    let noise = Tensor::<3>::from_data(TensorData::new(noise, shape), device);
    let (ca, cn): (Vec<f32>, Vec<f32>) = t.iter().map(|&t| schedule.noise_coefficients(t)).unzip();
    let ca = Tensor::<1>::from_floats(ca.as_slice(), device).reshape([b, 1, 1]);
    let cn = Tensor::<1>::from_floats(cn.as_slice(), device).reshape([b, 1, 1]);
    let noisy = actions * ca + noise.clone() * cn;
    let tf: Vec<f32> = t.iter().map(|&t| t as f32).collect();
    let pred = model
        .unet
        .forward(noisy, Tensor::from_floats(tf.as_slice(), device), cond);
    (pred - noise).powi_scalar(2).mean()
}

/// Denoise from Gaussian noise to a normalised action sequence (B, horizon, action) given the
/// global condition (B, C).
pub fn sample_actions(
    model: &DiffusionModel,
    schedule: &NoiseSchedule,
    cond: Tensor<2>,
    sampler: Sampler,
    horizon: usize,
    action_dim: usize,
    rng: &mut ChaCha8Rng,
) -> Tensor<3> {
    let device = cond.device();
    let b = cond.dims()[0];
    let shape = [b, horizon, action_dim];
    let n = b * horizon * action_dim;
    let mut x = Tensor::<3>::from_data(TensorData::new(randn(rng, n), shape), &device);
    let steps = sampler.steps();
    for t in schedule.timesteps(steps) {
        let tt = Tensor::<1>::from_floats(vec![t as f32; b].as_slice(), &device);
        let eps = model.unet.forward(x.clone(), tt, cond.clone());
        x = match sampler {
            Sampler::Ddpm { .. } => {
                let z = Tensor::<3>::from_data(TensorData::new(randn(rng, n), shape), &device);
                schedule.ddpm_step(eps, t, x, z, steps).prev_sample
            }
            Sampler::Ddim { .. } => schedule.ddim_step(eps, t, x, steps).prev_sample,
        };
    }
    x
}
