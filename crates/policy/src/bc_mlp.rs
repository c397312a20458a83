//! Behaviour cloning with an MLP head (`policy.kind = "bc-mlp"`): the observation encoder of
//! the diffusion policy, its To frames' features concatenated, then a ReLU MLP that regresses
//! the next `chunk` actions (normalised units, MSE). Deterministic: no noise, no sampler; the
//! diffusion sections of a configuration (`policy.unet`, `noise`, `inference`) are not read.
//!
//! With `policy.encoder.frozen = true` the encoder keeps its initial weights (no gradients,
//! no optimiser state): the head then learns from fixed features, the frozen-encoder protocol
//! of representation diagnostics.

use crate::class::PolicyNet;
use crate::config::{PolicyConfig, RunConfig};
use crate::model::{Dims, aux_decoders, window_features};
use crate::objective::AuxHeads;
use manirep_data::loader::Batch;
use manirep_nn::burn;
use manirep_nn::burn::module::Module;
use manirep_nn::burn::nn::{Linear, LinearConfig};
use manirep_nn::burn::tensor::activation::relu;
use manirep_nn::obs::ObsEncoder;
use manirep_nn::{Device, Tensor, TensorData};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// `[policy.mlp]`: the head of a `bc-mlp` policy.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct MlpConfig {
    /// Hidden layer widths, each followed by a ReLU.
    #[serde(default = "d_hidden")]
    pub hidden: Vec<usize>,
    /// Actions predicted per observation window, from the current frame on (1: the next
    /// action only); default `policy.n_action_steps`, which must not exceed it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub chunk: Option<usize>,
}

fn d_hidden() -> Vec<usize> {
    vec![256, 128, 64]
}

impl Default for MlpConfig {
    fn default() -> Self {
        Self {
            hidden: d_hidden(),
            chunk: None,
        }
    }
}

impl PolicyConfig {
    /// The `bc-mlp` head's settings (`policy.mlp`, its defaults when absent).
    pub fn mlp(&self) -> MlpConfig {
        self.mlp.clone().unwrap_or_default()
    }
}

impl MlpConfig {
    /// Actions per prediction.
    pub fn chunk(&self, p: &PolicyConfig) -> usize {
        self.chunk.unwrap_or(p.n_action_steps)
    }

    /// Consistency with the rest of the policy's shape.
    pub fn validate(&self, p: &PolicyConfig) -> Result<(), String> {
        let chunk = self.chunk(p);
        if chunk < p.n_action_steps
            || p.n_obs_steps.saturating_sub(1).saturating_add(chunk) > p.horizon
        {
            return Err(format!(
                "policy.mlp.chunk = {chunk}: need n_action_steps ({}) <= chunk and n_obs_steps - 1 + chunk <= horizon ({})",
                p.n_action_steps, p.horizon
            ));
        }
        if self.hidden.contains(&0) {
            return Err("policy.mlp.hidden: every width must be positive".into());
        }
        Ok(())
    }
}

/// Encoder, MLP head and (in joint training) auxiliary decoders.
#[derive(Module, Debug)]
pub struct BcMlpModel {
    /// Per-camera encoders plus low-dim state.
    pub obs_encoder: ObsEncoder,
    /// Hidden layers.
    pub hidden: Vec<Linear>,
    /// Output layer: chunk x action values.
    pub out: Linear,
    /// Auxiliary decoders: empty, or one set.
    pub aux: Vec<AuxHeads>,
}

impl BcMlpModel {
    /// The policy without auxiliary decoders.
    pub fn new(p: &PolicyConfig, dims: Dims, device: &Device) -> Self {
        let obs_encoder = ObsEncoder::new(&p.encoder, dims.cameras, dims.low_dim, device);
        let mut width = obs_encoder.out_dim() * p.n_obs_steps;
        let mut hidden = Vec::new();
        for &h in &p.mlp().hidden {
            hidden.push(LinearConfig::new(width, h).init(device));
            width = h;
        }
        let out = LinearConfig::new(width, p.mlp().chunk(p) * dims.action).init(device);
        Self {
            obs_encoder,
            hidden,
            out,
            aux: Vec::new(),
        }
    }

    /// Normalised actions (B, chunk, action) from per-frame features (B * To, F).
    fn forward(&self, feats: Tensor<2>, batch: usize, chunk: usize, action: usize) -> Tensor<3> {
        let mut x = window_features(feats, batch);
        for layer in &self.hidden {
            x = relu(layer.forward(x));
        }
        self.out.forward(x).reshape([batch, chunk, action])
    }

    /// MSE of the predicted chunk against the demonstrated actions at its window positions.
    fn chunk_mse(&self, feats: Tensor<2>, batch: &Batch, cfg: &RunConfig, dims: Dims) -> Tensor<1> {
        let p = &cfg.policy;
        let chunk = p.mlp().chunk(p);
        let (b, a, start) = (batch.size, dims.action, p.n_obs_steps - 1);
        let mut target = Vec::with_capacity(b * chunk * a);
        for w in 0..b {
            let first = (w * p.horizon + start) * a;
            target.extend_from_slice(&batch.actions[first..first + chunk * a]);
        }
        let device = feats.device();
        let target = Tensor::<3>::from_data(TensorData::new(target, [b, chunk, a]), &device);
        (self.forward(feats, b, chunk, a) - target)
            .powi_scalar(2)
            .mean()
    }
}

impl PolicyNet for BcMlpModel {
    const SAMPLES: bool = false;

    fn build(cfg: &RunConfig, dims: Dims, device: &Device) -> Self {
        let mut m = Self::new(&cfg.policy, dims, device);
        m.aux = aux_decoders(&cfg.policy, &cfg.aux, dims, device);
        m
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
        _rng: &mut ChaCha8Rng,
    ) -> Tensor<1> {
        self.chunk_mse(feats, batch, cfg, dims)
    }

    fn held_out_loss(
        &self,
        feats: Tensor<2>,
        batch: &Batch,
        _first: usize,
        cfg: &RunConfig,
        dims: Dims,
        _rng: &mut ChaCha8Rng,
    ) -> Tensor<1> {
        self.chunk_mse(feats, batch, cfg, dims)
    }

    fn act(
        &self,
        feats: Tensor<2>,
        batch: usize,
        cfg: &RunConfig,
        dims: Dims,
        _rng: &mut ChaCha8Rng,
    ) -> Tensor<3> {
        let p = &cfg.policy;
        self.forward(feats, batch, p.mlp().chunk(p), dims.action)
    }

    fn chunk_start(cfg: &RunConfig) -> usize {
        cfg.policy.n_obs_steps - 1
    }

    fn check_config(cfg: &RunConfig) -> Result<(), String> {
        cfg.policy.mlp().validate(&cfg.policy)
    }
}
