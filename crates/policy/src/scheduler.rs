//! DDPM and DDIM noise schedulers, numerically matching diffusers' `DDPMScheduler` and
//! `DDIMScheduler` as Diffusion Policy configures them (epsilon prediction, `fixed_small`
//! variance, sample clipping, DDIM with eta = 0). Coefficients are computed on the host in f32,
//! in the same order as diffusers, and applied to tensors.

use manirep_nn::Tensor;
use serde::{Deserialize, Serialize};

/// Beta schedule.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum BetaSchedule {
    /// The cosine schedule of improved DDPM, betas capped at 0.999 (Diffusion Policy's choice).
    SquaredcosCapV2,
    /// Linear from `beta_start` to `beta_end`.
    Linear,
}

/// Training-time noise configuration.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct NoiseConfig {
    /// Diffusion steps in training.
    #[serde(default = "d_train_steps")]
    pub num_train_timesteps: usize,
    /// First beta (linear schedule only).
    #[serde(default = "d_beta_start")]
    pub beta_start: f64,
    /// Last beta (linear schedule only).
    #[serde(default = "d_beta_end")]
    pub beta_end: f64,
    /// Schedule shape.
    #[serde(default = "d_schedule")]
    pub beta_schedule: BetaSchedule,
    /// Clip the predicted clean sample to [-clip_range, clip_range].
    #[serde(default = "d_true")]
    pub clip_sample: bool,
    /// Clip range.
    #[serde(default = "d_one")]
    pub clip_range: f32,
}

fn d_train_steps() -> usize {
    100
}
fn d_beta_start() -> f64 {
    1e-4
}
fn d_beta_end() -> f64 {
    0.02
}
fn d_schedule() -> BetaSchedule {
    BetaSchedule::SquaredcosCapV2
}
fn d_true() -> bool {
    true
}
fn d_one() -> f32 {
    1.0
}

impl Default for NoiseConfig {
    fn default() -> Self {
        Self {
            num_train_timesteps: 100,
            beta_start: 1e-4,
            beta_end: 0.02,
            beta_schedule: BetaSchedule::SquaredcosCapV2,
            clip_sample: true,
            clip_range: 1.0,
        }
    }
}

/// How actions are sampled at inference.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(tag = "sampler", rename_all = "lowercase", deny_unknown_fields)]
pub enum Sampler {
    /// Ancestral DDPM sampling with `steps` steps.
    Ddpm {
        /// Inference steps (100 in simulation).
        steps: usize,
    },
    /// Deterministic DDIM (eta = 0) with `steps` steps.
    Ddim {
        /// Inference steps (10-16 for real-time use).
        steps: usize,
    },
}

impl Sampler {
    /// Steps of the denoising loop.
    pub fn steps(&self) -> usize {
        match self {
            Sampler::Ddpm { steps } | Sampler::Ddim { steps } => *steps,
        }
    }
}

impl std::fmt::Display for Sampler {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Sampler::Ddpm { steps } => write!(f, "ddpm-{steps}"),
            Sampler::Ddim { steps } => write!(f, "ddim-{steps}"),
        }
    }
}

impl std::str::FromStr for Sampler {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let (kind, n) = s
            .split_once('-')
            .ok_or_else(|| format!("sampler '{s}': expected ddpm-N or ddim-N"))?;
        let steps: usize = n
            .parse()
            .map_err(|_| format!("sampler '{s}': '{n}' is not a step count"))?;
        match kind {
            "ddpm" => Ok(Sampler::Ddpm { steps }),
            "ddim" => Ok(Sampler::Ddim { steps }),
            _ => Err(format!("sampler '{s}': expected ddpm-N or ddim-N")),
        }
    }
}

/// Precomputed schedule.
#[derive(Clone, Debug)]
pub struct NoiseSchedule {
    /// The configuration it was built from.
    pub config: NoiseConfig,
    /// Betas (f32, as diffusers stores them).
    pub betas: Vec<f32>,
    /// Cumulative products of (1 - beta), in f32.
    pub alphas_cumprod: Vec<f32>,
}

/// One denoising step's results.
pub struct StepOutput {
    /// x_{t-1}.
    pub prev_sample: Tensor<3>,
    /// The predicted clean sample x_0 (after clipping).
    pub pred_original: Tensor<3>,
}

impl NoiseSchedule {
    /// Build the schedule.
    pub fn new(config: NoiseConfig) -> Self {
        let n = config.num_train_timesteps;
        let betas: Vec<f32> = match config.beta_schedule {
            BetaSchedule::SquaredcosCapV2 => {
                let alpha_bar = |t: f64| {
                    ((t + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2)
                        .cos()
                        .powi(2)
                };
                (0..n)
                    .map(|i| {
                        let (t1, t2) = (i as f64 / n as f64, (i + 1) as f64 / n as f64);
                        (1.0 - alpha_bar(t2) / alpha_bar(t1)).min(0.999) as f32
                    })
                    .collect()
            }
            BetaSchedule::Linear => (0..n)
                .map(|i| {
                    let f = if n == 1 {
                        0.0
                    } else {
                        i as f64 / (n - 1) as f64
                    };
                    (config.beta_start + f * (config.beta_end - config.beta_start)) as f32
                })
                .collect(),
        };
        let mut acc = 1.0f32;
        let alphas_cumprod = betas
            .iter()
            .map(|b| {
                acc *= 1.0 - b;
                acc
            })
            .collect();
        Self {
            config,
            betas,
            alphas_cumprod,
        }
    }

    /// The inference timesteps of `sampler` ("leading" spacing, descending).
    pub fn timesteps(&self, steps: usize) -> Vec<usize> {
        let ratio = self.config.num_train_timesteps / steps.max(1);
        (0..steps).rev().map(|i| i * ratio).collect()
    }

    /// Coefficients (sqrt(acp_t), sqrt(1 - acp_t)) for forward noising.
    pub fn noise_coefficients(&self, t: usize) -> (f32, f32) {
        let a = self.alphas_cumprod[t];
        (a.sqrt(), (1.0 - a).sqrt())
    }

    fn pred_original(&self, eps: Tensor<3>, t: usize, sample: Tensor<3>) -> Tensor<3> {
        let a = self.alphas_cumprod[t];
        let x0 = (sample - eps.mul_scalar((1.0 - a).sqrt())).div_scalar(a.sqrt());
        if self.config.clip_sample {
            x0.clamp(-self.config.clip_range, self.config.clip_range)
        } else {
            x0
        }
    }

    /// One DDPM step from `sample` at `t` given the predicted noise `eps`; `noise` is the
    /// standard normal draw of the variance term (ignored at t = 0).
    pub fn ddpm_step(
        &self,
        eps: Tensor<3>,
        t: usize,
        sample: Tensor<3>,
        noise: Tensor<3>,
        steps: usize,
    ) -> StepOutput {
        let ratio = self.config.num_train_timesteps / steps.max(1);
        let prev_t = t as isize - ratio as isize;
        let a_t = self.alphas_cumprod[t];
        let a_prev = if prev_t >= 0 {
            self.alphas_cumprod[prev_t as usize]
        } else {
            1.0
        };
        let (b_t, b_prev) = (1.0 - a_t, 1.0 - a_prev);
        let cur_alpha = a_t / a_prev;
        let cur_beta = 1.0 - cur_alpha;
        let x0 = self.pred_original(eps, t, sample.clone());
        let c0 = (a_prev.sqrt() * cur_beta) / b_t;
        let cs = cur_alpha.sqrt() * b_prev / b_t;
        let mut prev = x0.clone().mul_scalar(c0) + sample.mul_scalar(cs);
        if t > 0 {
            let variance = (b_prev / b_t * cur_beta).max(1e-20);
            prev = prev + noise.mul_scalar(variance.sqrt());
        }
        StepOutput {
            prev_sample: prev,
            pred_original: x0,
        }
    }

    /// One DDIM step (eta = 0) from `sample` at `t`.
    pub fn ddim_step(
        &self,
        eps: Tensor<3>,
        t: usize,
        sample: Tensor<3>,
        steps: usize,
    ) -> StepOutput {
        let ratio = self.config.num_train_timesteps / steps.max(1);
        let prev_t = t as isize - ratio as isize;
        let a_prev = if prev_t >= 0 {
            self.alphas_cumprod[prev_t as usize]
        } else {
            1.0
        };
        let x0 = self.pred_original(eps.clone(), t, sample);
        let prev = x0.clone().mul_scalar(a_prev.sqrt()) + eps.mul_scalar((1.0 - a_prev).sqrt());
        StepOutput {
            prev_sample: prev,
            pred_original: x0,
        }
    }
}
