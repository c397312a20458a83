//! AdamW, the cosine learning-rate schedule with warm-up, EMA of weights and global-norm
//! gradient clipping, written over `manirep_nn::params` so that their state is ours to save.
//!
//! AdamW follows PyTorch's update exactly (decoupled decay first, bias-corrected moments);
//! EMA follows Diffusion Policy's `EMAModel` (decay = 1 - (1 + step / inv_gamma)^-power).

use manirep_nn::Tensor;
use manirep_nn::burn::module::Module;
use manirep_nn::optim_kernels::{self, AdamScalars};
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

/// EMA decay of the update after step `step` (counting from 0). Diffusion Policy's
/// `EMAModel.get_decay` is called with the number of updates before this one and lags it by one
/// more, so the first two updates copy the weights and the third decays by 1 - 2^-power.
pub fn ema_decay(cfg: &OptimConfig, step: usize) -> f64 {
    if step <= 1 {
        return 0.0;
    }
    let lagged = (step - 1) as f64;
    let v = 1.0 - (1.0 + lagged / cfg.ema_inv_gamma).powf(-cfg.ema_power);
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
    // Per-parameter sums added on the host in a fixed order: parameters whose gradient is
    // exactly zero (auxiliary decoders at w = 0) must not change the norm. On the CPU each sum
    // is one pass without a squared copy; elsewhere one device sum per parameter, read back
    // together.
    let fused: Option<Vec<f64>> = grads
        .iter()
        .map(|g| optim_kernels::sum_squares(&g.value))
        .collect();
    let per_param = fused.unwrap_or_else(|| {
        let sq: Vec<Tensor<1>> = grads
            .iter()
            .map(|g| g.value.clone().powi_scalar(2).sum())
            .collect();
        let sums = params::to_vec(&Tensor::cat(sq, 0));
        sums.iter().map(|&x| x as f64).collect()
    });
    per_param.iter().sum::<f64>().sqrt()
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
    let scalars = AdamScalars {
        b1: b1 as f32,
        b2: b2 as f32,
        step_size,
        bc2_sqrt: bc2_sqrt as f32,
        eps,
        decay,
        clip,
    };
    let module = params::replace(module, |path, p| {
        let Some(g) = by_path.remove(path) else {
            return p;
        };
        let zeros = || Tensor::<1>::zeros(g.dims(), &g.device());
        let m = state.m.remove(path).unwrap_or_else(zeros);
        let v = state.v.remove(path).unwrap_or_else(zeros);
        // One pass per parameter on the CPU, composed tensor ops elsewhere.
        let (p, m, v) = match optim_kernels::adamw(p, &g, m, v, scalars) {
            Ok(updated) => updated,
            Err((p, m, v)) => adamw_composed(p, g, m, v, scalars),
        };
        state.m.insert(path.to_string(), m);
        state.v.insert(path.to_string(), v);
        p
    });
    (module, norm)
}

/// The AdamW update of one flat parameter from tensor ops (any device).
fn adamw_composed(
    p: Tensor<1>,
    g: Tensor<1>,
    m: Tensor<1>,
    v: Tensor<1>,
    s: AdamScalars,
) -> (Tensor<1>, Tensor<1>, Tensor<1>) {
    let g = if s.clip != 1.0 {
        g.mul_scalar(s.clip)
    } else {
        g
    };
    let m = m.mul_scalar(s.b1) + g.clone().mul_scalar(1.0 - s.b1);
    let v = v.mul_scalar(s.b2) + g.powi_scalar(2).mul_scalar(1.0 - s.b2);
    let denom = v.clone().sqrt().div_scalar(s.bc2_sqrt).add_scalar(s.eps);
    let p = p.mul_scalar(s.decay) - (m.clone() / denom).mul_scalar(s.step_size);
    (p, m, v)
}

/// Move `ema` toward `model` with the decay of `step`.
pub fn ema_update<M: Module, E: Module>(ema: E, model: &M, cfg: &OptimConfig, step: usize) -> E {
    ema_update_except(ema, model, cfg, step, |_| false)
}

/// [`ema_update`] for every parameter but those `fixed` names, which keep their EMA value
/// bit for bit (a frozen encoder's: `d * p + (1 - d) * p` need not round back to `p`).
pub fn ema_update_except<M: Module, E: Module>(
    ema: E,
    model: &M,
    cfg: &OptimConfig,
    step: usize,
    fixed: impl Fn(&str) -> bool,
) -> E {
    let decay = ema_decay(cfg, step) as f32;
    let mut current: HashMap<String, Tensor<1>> = params::collect(model)
        .into_iter()
        .filter(|p| !fixed(&p.path))
        .map(|p| (p.path, p.value))
        .collect();
    params::replace(ema, |path, e| match current.remove(path) {
        None => e,
        Some(p) if decay == 0.0 => p,
        Some(p) => optim_kernels::ema(e, &p, decay)
            .unwrap_or_else(|e| e.mul_scalar(decay) + p.mul_scalar(1.0 - decay)),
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
    fn fused_adamw_equals_the_composed_update() {
        let d = manirep_nn::Device::flex();
        let vals = |n: usize, k: f32| -> Tensor<1> {
            params::from_vec((0..n).map(|i| (i as f32 * k).sin()).collect(), &d)
        };
        let n = 100_003; // several parallel chunks and a ragged end
        let (p, g, m, v) = (
            vals(n, 0.37),
            vals(n, 1.3),
            vals(n, 0.11),
            vals(n, 0.7).abs(),
        );
        let s = AdamScalars {
            b1: 0.95,
            b2: 0.999,
            step_size: 1e-3,
            bc2_sqrt: 0.3,
            eps: 1e-8,
            decay: 0.9999,
            clip: 0.5,
        };
        let composed = adamw_composed(p.clone(), g.clone(), m.clone(), v.clone(), s);
        let fused = optim_kernels::adamw(p, &g, m, v, s).expect("flex takes the fused path");
        for (a, b) in [
            (fused.0, composed.0),
            (fused.1, composed.1),
            (fused.2, composed.2),
        ] {
            let (a, b) = (params::to_vec(&a), params::to_vec(&b));
            for (x, y) in a.iter().zip(&b) {
                assert!((x - y).abs() <= 1e-6 * (1.0 + y.abs()), "{x} vs {y}");
            }
        }
    }

    #[test]
    fn fused_ema_equals_the_composed_blend_and_runs_in_place() {
        let d = manirep_nn::Device::flex();
        let n = 100_003;
        let e: Tensor<1> = params::from_vec((0..n).map(|i| (i as f32 * 0.3).cos()).collect(), &d);
        let p: Tensor<1> = params::from_vec((0..n).map(|i| (i as f32 * 0.7).sin()).collect(), &d);
        let decay = 0.9f32;
        let want = e.clone().mul_scalar(decay) + p.clone().mul_scalar(1.0 - decay);
        let want = params::to_vec(&want);
        let got = optim_kernels::ema(e, &p, decay).expect("flex takes the fused path");
        // Same arithmetic in the same order: checkpoints of earlier runs stay reproducible.
        let first_diff = params::to_vec(&got)
            .iter()
            .zip(&want)
            .position(|(a, b)| a != b);
        assert_eq!(first_diff, None);
        // A shared EMA buffer is copied, not overwritten under its other owner.
        let shared = params::from_vec(vec![1.0; 8], &d);
        let blended = optim_kernels::ema(shared.clone(), &params::from_vec(vec![0.0; 8], &d), 0.5);
        assert_eq!(params::to_vec(&blended.unwrap()), vec![0.5; 8]);
        assert_eq!(params::to_vec(&shared), vec![1.0; 8]);
    }

    #[test]
    fn adamw_first_step_moves_by_the_learning_rate() {
        // PyTorch's AdamW at t = 1: m = (1 - b1) g, v = (1 - b2) g^2, so the bias-corrected
        // step is lr * g / (|g| + eps') = lr * sign(g), after decay p (1 - lr wd).
        let d = manirep_nn::Device::flex();
        let module = manirep_nn::burn::nn::LinearConfig::new(3, 2).init(&d);
        let before = params::collect(&module);
        let grads: Vec<Named> = before
            .iter()
            .map(|p| Named {
                path: p.path.clone(),
                shape: p.shape.clone(),
                value: p.value.clone().mul_scalar(0.0).add_scalar(-2.0),
            })
            .collect();
        let cfg = OptimConfig::default();
        let (module, _) = adamw_step(module, grads, &mut AdamState::default(), &cfg, 1e-3);
        for (a, b) in before.iter().zip(params::collect(&module)) {
            for (x, y) in params::to_vec(&a.value)
                .iter()
                .zip(params::to_vec(&b.value))
            {
                let want = x * (1.0 - 1e-3 * 1e-6) + 1e-3;
                assert!((y - want).abs() < 1e-6, "{}: {y} vs {want}", a.path);
            }
        }
    }

    #[test]
    fn ema_decay_follows_the_reference() {
        let cfg = OptimConfig::default();
        assert_eq!(ema_decay(&cfg, 0), 0.0);
        assert_eq!(ema_decay(&cfg, 1), 0.0);
        assert!((ema_decay(&cfg, 2) - (1.0 - 2f64.powf(-0.75))).abs() < 1e-12);
        assert_eq!(ema_decay(&cfg, 100_000_000), 0.9999);
    }
}
