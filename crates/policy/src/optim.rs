//! AdamW, the cosine learning-rate schedule with warm-up, EMA of weights and global-norm
//! gradient clipping, written over `manirep_nn::params` so that their state is ours to save.
//!
//! AdamW follows PyTorch's update exactly (decoupled decay first, bias-corrected moments);
//! EMA follows Diffusion Policy's `EMAModel` (decay = 1 - (1 + step / inv_gamma)^-power).

use manirep_nn::Tensor;
use manirep_nn::burn::module::Module;
use manirep_nn::params::{self, Named};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// Optimiser hyper-parameters (defaults: Diffusion Policy's).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct OptimConfig {
    /// Peak learning rate.
    #[serde(default = "d_lr")]
    pub lr: f64,
    /// Adam betas.
    #[serde(default = "d_betas")]
    pub betas: [f64; 2],
    /// Adam epsilon.
    #[serde(default = "d_eps")]
    pub eps: f64,
    /// Decoupled weight decay.
    #[serde(default = "d_wd")]
    pub weight_decay: f64,
    /// Linear warm-up steps of the cosine schedule.
    #[serde(default = "d_warmup")]
    pub warmup_steps: usize,
    /// Clip the global gradient norm to this value (off when absent).
    #[serde(default)]
    pub grad_clip: Option<f64>,
    /// EMA power (0.75) ...
    #[serde(default = "d_power")]
    pub ema_power: f64,
    /// ... inverse gamma (1.0) ...
    #[serde(default = "d_one")]
    pub ema_inv_gamma: f64,
    /// ... and maximum decay (0.9999).
    #[serde(default = "d_max_decay")]
    pub ema_max_decay: f64,
}

fn d_lr() -> f64 {
    1e-4
}
fn d_betas() -> [f64; 2] {
    [0.95, 0.999]
}
fn d_eps() -> f64 {
    1e-8
}
fn d_wd() -> f64 {
    1e-6
}
fn d_warmup() -> usize {
    500
}
fn d_power() -> f64 {
    0.75
}
fn d_one() -> f64 {
    1.0
}
fn d_max_decay() -> f64 {
    0.9999
}

impl Default for OptimConfig {
    fn default() -> Self {
        toml::from_str("").expect("all fields have defaults")
    }
}

/// Learning rate at `step` of `total`: linear warm-up, then half a cosine to zero.
pub fn cosine_lr(cfg: &OptimConfig, step: usize, total: usize) -> f64 {
    if step < cfg.warmup_steps {
        return cfg.lr * step as f64 / cfg.warmup_steps.max(1) as f64;
    }
    let progress =
        (step - cfg.warmup_steps) as f64 / (total.saturating_sub(cfg.warmup_steps)).max(1) as f64;
    cfg.lr * (0.5 * (1.0 + (std::f64::consts::PI * progress).cos())).max(0.0)
}

/// EMA decay after `step` optimisation steps.
pub fn ema_decay(cfg: &OptimConfig, step: usize) -> f64 {
    if step == 0 {
        return 0.0;
    }
    let v = 1.0 - (1.0 + step as f64 / cfg.ema_inv_gamma).powf(-cfg.ema_power);
    v.clamp(0.0, cfg.ema_max_decay)
}

/// Adam moments of every parameter, keyed by path.
#[derive(Clone, Debug, Default)]
pub struct AdamState {
    /// Completed steps (for bias correction).
    pub t: u64,
    /// First moments.
    pub m: HashMap<String, Tensor<1>>,
    /// Second moments.
    pub v: HashMap<String, Tensor<1>>,
}

/// Global L2 norm of a set of gradients.
pub fn global_norm(grads: &[Named]) -> f64 {
    if grads.is_empty() {
        return 0.0;
    }
    let sq: Vec<Tensor<1>> = grads
        .iter()
        .map(|g| g.value.clone().powi_scalar(2).sum())
        .collect();
    // Per-parameter sums added on the host in a fixed order: a device-side sum's rounding
    // depends on how many parameters there are, and parameters whose gradient is exactly zero
    // (auxiliary decoders at w = 0) must not change the norm.
    let per_param = params::to_vec(&Tensor::cat(sq, 0));
    per_param.iter().map(|&x| x as f64).sum::<f64>().sqrt()
}

/// Apply one AdamW step with learning rate `lr` to `module`, given its gradients. Returns the
/// global gradient norm before clipping.
pub fn adamw_step<M: Module>(
    module: M,
    grads: Vec<Named>,
    state: &mut AdamState,
    cfg: &OptimConfig,
    lr: f64,
) -> (M, f64) {
    let norm = global_norm(&grads);
    let clip = match cfg.grad_clip {
        Some(max) if norm > max => (max / (norm + 1e-6)) as f32,
        _ => 1.0,
    };
    let mut by_path: HashMap<String, Tensor<1>> =
        grads.into_iter().map(|g| (g.path, g.value)).collect();
    state.t += 1;
    let t = state.t as i32;
    let (b1, b2) = (cfg.betas[0], cfg.betas[1]);
    let bc1 = 1.0 - b1.powi(t);
    let bc2_sqrt = (1.0 - b2.powi(t)).sqrt();
    let step_size = (lr / bc1) as f32;
    let decay = (1.0 - lr * cfg.weight_decay) as f32;
    let eps = cfg.eps as f32;
    let module = params::replace(module, |path, p| {
        let mut g = by_path.remove(path)?;
        if clip != 1.0 {
            g = g.mul_scalar(clip);
        }
        let m = match state.m.remove(path) {
            Some(m) => m.mul_scalar(b1 as f32) + g.clone().mul_scalar((1.0 - b1) as f32),
            None => g.clone().mul_scalar((1.0 - b1) as f32),
        };
        let g2 = g.powi_scalar(2).mul_scalar((1.0 - b2) as f32);
        let v = match state.v.remove(path) {
            Some(v) => v.mul_scalar(b2 as f32) + g2,
            None => g2,
        };
        let denom = v.clone().sqrt().div_scalar(bc2_sqrt as f32).add_scalar(eps);
        let updated = p.mul_scalar(decay) - (m.clone() / denom).mul_scalar(step_size);
        state.m.insert(path.to_string(), m);
        state.v.insert(path.to_string(), v);
        Some(updated)
    });
    (module, norm)
}

/// Move `ema` toward `model` with the decay of `step`.
pub fn ema_update<M: Module, E: Module>(ema: E, model: &M, cfg: &OptimConfig, step: usize) -> E {
    let decay = ema_decay(cfg, step) as f32;
    let mut current: HashMap<String, Tensor<1>> = params::collect(model)
        .into_iter()
        .map(|p| (p.path, p.value))
        .collect();
    params::replace(ema, |path, e| {
        let p = current.remove(path)?;
        Some(if decay == 0.0 {
            p
        } else {
            e.mul_scalar(decay) + p.mul_scalar(1.0 - decay)
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_warms_up_then_decays() {
        let cfg = OptimConfig {
            warmup_steps: 10,
            ..Default::default()
        };
        assert_eq!(cosine_lr(&cfg, 0, 100), 0.0);
        assert!((cosine_lr(&cfg, 5, 100) - 0.5e-4).abs() < 1e-12);
        assert!((cosine_lr(&cfg, 10, 100) - 1e-4).abs() < 1e-12);
        assert!(cosine_lr(&cfg, 100, 100).abs() < 1e-12);
        assert!((cosine_lr(&cfg, 55, 100) - 0.5e-4).abs() < 1e-9);
    }

    #[test]
    fn ema_decay_follows_the_reference() {
        let cfg = OptimConfig::default();
        assert_eq!(ema_decay(&cfg, 0), 0.0);
        assert!((ema_decay(&cfg, 1) - (1.0 - 2f64.powf(-0.75))).abs() < 1e-12);
        assert_eq!(ema_decay(&cfg, 100_000_000), 0.9999);
    }
}
