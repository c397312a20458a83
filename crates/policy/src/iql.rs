//! Reward-free implicit Q-learning on frozen embeddings (seed 003 §3, Appendix B): Q from
//! expert transitions by inverse soft-Q learning (IQ-Learn, Garg et al. 2021), V by IQL's
//! expectile regression on the target critics, and an actor by advantage-weighted regression.
//!
//! With expert transitions (s, a, s', done) only, IQ-Learn's offline objective with its
//! chi-squared regulariser is, per critic, with the implicit reward r = Q(s, a) - gamma (1 -
//! done) V(s'):
//!
//!   L_Q = -E[r] + E[V(s) - gamma (1 - done) V(s')] + E[r^2] / (4 alpha),
//!
//! V held fixed, so the second term, constant in Q, is left out of the gradient. IQL's value loss is the expectile
//! regression L_V = E[|tau - 1(u < 0)| u^2] with u = min(Q1', Q2')(s, a) - V(s), and the actor
//! maximises E[exp(beta (min Q' - V)) log pi(a|s)] with weights clipped at 100, pi a unit
//! Gaussian around the actor's output (so log pi is -|a - mu(s)|^2 / 2 up to a constant).
//! Target critics follow the critics by Polyak averaging.

use crate::frozen::{CurvePoint, Mlp, Rows, adam};
use crate::optim::{AdamState, adamw_step};
use anyhow::{Result, bail};
use manirep_nn::backend::seeded_module;
use manirep_nn::{Device, Tensor, TensorData, params};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// IQL's settings (seed 003's Appendix B where it gives them, IQL's defaults elsewhere).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct IqlConfig {
    /// Hidden widths of the actor, critics and value network.
    pub hidden: Vec<usize>,
    /// Gradient steps.
    pub steps: usize,
    /// Transitions per step.
    pub batch: usize,
    /// Actor learning rate.
    pub actor_lr: f64,
    /// Critic learning rate.
    pub q_lr: f64,
    /// Value learning rate.
    pub v_lr: f64,
    /// Expectile of the value regression.
    pub expectile: f64,
    /// Inverse temperature of the advantage weights.
    pub beta: f64,
    /// Polyak rate of the target critics.
    pub polyak: f64,
    /// Discount.
    pub gamma: f64,
    /// IQ-Learn's chi-squared regularisation strength.
    pub alpha: f64,
    /// Initialisation and batch order.
    pub seed: u64,
    /// Validation losses every this many steps (and at the end).
    pub eval_every: usize,
}

impl Default for IqlConfig {
    fn default() -> Self {
        Self {
            hidden: vec![256, 256],
            steps: 10_000,
            batch: 256,
            actor_lr: 1.5e-4,
            q_lr: 3e-4,
            v_lr: 3e-4,
            expectile: 0.7,
            beta: 3.0,
            polyak: 0.05,
            gamma: 0.99,
            alpha: 0.5,
            seed: 0,
            eval_every: 1_000,
        }
    }
}

/// Advantage weights are clipped here, as IQL's implementation does.
const MAX_WEIGHT: f32 = 100.0;

/// IQL's expectile loss of residuals u: mean of |tau - 1(u < 0)| u^2.
pub fn expectile_loss(u: Tensor<1>, tau: f64) -> Tensor<1> {
    let below = u.clone().lower_elem(0.0).float();
    let weight = below.mul_scalar(-1.0).add_scalar(tau).abs();
    (weight * u.powi_scalar(2)).mean()
}

/// Advantage weights exp(beta * adv), clipped at [`MAX_WEIGHT`].
pub fn awr_weights(adv: Tensor<1>, beta: f64) -> Tensor<1> {
    adv.mul_scalar(beta).exp().clamp_max(MAX_WEIGHT)
}

/// The actor's loss: the weighted negative log-likelihood of the actions under a unit
/// Gaussian around the prediction, -E[w log pi] = E[w |a - mu|^2] / 2 (constant dropped).
pub fn awr_loss(pred: Tensor<2>, actions: Tensor<2>, weights: Tensor<1>) -> Tensor<1> {
    let [b, _] = pred.dims();
    let sq = (pred - actions).powi_scalar(2).sum_dim(1).reshape([b]);
    (weights * sq).mean().mul_scalar(0.5)
}

/// IQ-Learn's critic loss for one critic: -E[r] + E[r^2] / (4 alpha) with r = q - target,
/// `target` = gamma (1 - done) V(s') held fixed.
pub fn iq_loss(q: Tensor<1>, target: Tensor<1>, alpha: f64) -> Tensor<1> {
    let r = q - target;
    r.clone().mean().neg() + r.powi_scalar(2).mean().div_scalar(4.0 * alpha)
}

/// Expert transitions: states (n, ds), actions (n, da), next states (n, ds), done (n).
#[derive(Clone, Debug, Default)]
pub struct Transitions {
    /// States and actions, as behaviour cloning reads them.
    pub rows: Rows,
    /// Next states.
    pub next: Vec<f32>,
    /// 1 at an episode's last frame.
    pub done: Vec<f32>,
}

struct Nets {
    actor: Mlp,
    /// The twin critics.
    q: Vec<Mlp>,
    q_target: Vec<Mlp>,
    v: Mlp,
}

/// A scalar network's output (B,).
fn scalar(net: &Mlp, x: Tensor<2>) -> Tensor<1> {
    let [b, _] = x.dims();
    net.forward(x).reshape([b])
}

fn polyak(target: Mlp, online: &Mlp, rate: f64) -> Mlp {
    let online: std::collections::HashMap<String, Tensor<1>> = params::collect(online)
        .into_iter()
        .map(|p| (p.path, p.value))
        .collect();
    params::replace(target, |path, t| {
        let o = online[path].clone();
        t.mul_scalar(1.0 - rate) + o.mul_scalar(rate)
    })
}

/// A batch of transitions as tensors: (s, a, s', done).
fn batch_of(
    tr: &Transitions,
    idx: &[usize],
    [ds, da]: [usize; 2],
    device: &Device,
) -> [Tensor<2>; 4] {
    let gather = |v: &[f32], w: usize| -> Vec<f32> {
        idx.iter()
            .flat_map(|&i| v[i * w..(i + 1) * w].iter().copied())
            .collect()
    };
    let b = idx.len();
    [
        Tensor::from_data(TensorData::new(gather(&tr.rows.x, ds), [b, ds]), device),
        Tensor::from_data(TensorData::new(gather(&tr.rows.y, da), [b, da]), device),
        Tensor::from_data(TensorData::new(gather(&tr.next, ds), [b, ds]), device),
        Tensor::from_data(TensorData::new(gather(&tr.done, 1), [b, 1]), device),
    ]
}

/// Train on expert transitions; returns the actor and its curve (validation: the actor's
/// MSE on `val`'s actions, as behaviour cloning reports it).
pub fn fit(
    train: &Transitions,
    val: &Rows,
    [ds, da]: [usize; 2],
    cfg: &IqlConfig,
    device: &Device,
) -> Result<(Mlp, Vec<CurvePoint>)> {
    let n = train.rows.x.len() / ds;
    if n == 0 {
        bail!("IQL needs training transitions");
    }
    let dev = &device.clone().autodiff();
    let build = |k: u64, din: usize, dout: usize| {
        seeded_module(dev, cfg.seed.wrapping_mul(7).wrapping_add(k), || {
            Mlp::new(din, &cfg.hidden, dout, dev)
        })
    };
    let q = vec![build(1, ds + da, 1), build(2, ds + da, 1)];
    let mut nets = Nets {
        actor: build(0, ds, da),
        q_target: q.clone(),
        q,
        v: build(3, ds, 1),
    };
    let (oa, oq, ov) = (adam(cfg.actor_lr), adam(cfg.q_lr), adam(cfg.v_lr));
    let (mut adam_a, mut adam_q, mut adam_v) = (
        AdamState::default(),
        [AdamState::default(), AdamState::default()],
        AdamState::default(),
    );
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x1A1);
    let batch = cfg.batch.min(n);
    let (mut curve, mut running, mut since) = (Vec::new(), 0.0f64, 0usize);
    for step in 1..=cfg.steps {
        let idx: Vec<usize> = (0..batch).map(|_| rng.random_range(0..n)).collect();
        let [s, a, s2, done] = batch_of(train, &idx, [ds, da], dev);
        let sa = Tensor::cat(vec![s.clone(), a.clone()], 1);
        let q_min = {
            let q1 = scalar(&nets.q_target[0], sa.clone()).detach();
            let q2 = scalar(&nets.q_target[1], sa.clone()).detach();
            q1.min_pair(q2)
        };
        // Value: expectile of the target critics.
        let v_loss = expectile_loss(q_min.clone() - scalar(&nets.v, s.clone()), cfg.expectile);
        let grads = params::collect_grads(&nets.v, &v_loss.backward());
        nets.v = adamw_step(nets.v, grads, &mut adam_v, &ov, cfg.v_lr).0;
        // Critics: IQ-Learn against the (fixed) value of the next state.
        let v_next = scalar(&nets.v, s2).detach();
        let not_done = done.reshape([batch]).mul_scalar(-1.0).add_scalar(1.0);
        let target = (v_next * not_done).mul_scalar(cfg.gamma);
        nets.q = std::mem::take(&mut nets.q)
            .into_iter()
            .zip(adam_q.iter_mut())
            .map(|(q, adam)| {
                let loss = iq_loss(scalar(&q, sa.clone()), target.clone(), cfg.alpha);
                let grads = params::collect_grads(&q, &loss.backward());
                adamw_step(q, grads, adam, &oq, cfg.q_lr).0
            })
            .collect();
        // Actor: advantage-weighted regression.
        let adv = (q_min - scalar(&nets.v, s.clone())).detach();
        let loss = awr_loss(nets.actor.forward(s), a, awr_weights(adv, cfg.beta));
        let value: f32 = loss.clone().into_scalar();
        if !value.is_finite() {
            bail!("IQL step {step}: actor loss is {value}");
        }
        let grads = params::collect_grads(&nets.actor, &loss.backward());
        nets.actor = adamw_step(nets.actor, grads, &mut adam_a, &oa, cfg.actor_lr).0;
        nets.q_target = std::mem::take(&mut nets.q_target)
            .into_iter()
            .zip(&nets.q)
            .map(|(t, q)| polyak(t, q, cfg.polyak))
            .collect();
        running += value as f64;
        since += 1;
        if step % cfg.eval_every.max(1) == 0 || step == cfg.steps {
            curve.push(CurvePoint {
                step,
                train_loss: running / since as f64,
                val_loss: crate::frozen::mse(&nets.actor, val, ds, da, dev),
            });
            (running, since) = (0.0, 0);
        }
    }
    Ok((nets.actor, curve))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t1(v: &[f32]) -> Tensor<1> {
        Tensor::from_floats(v, &Device::flex())
    }

    fn scalar_of(t: Tensor<1>) -> f32 {
        t.into_scalar()
    }

    #[test]
    fn expectile_weights_positive_residuals_by_tau() {
        // u = [2, -1, 0.5]: weights [0.7, 0.3, 0.7] -> (0.7*4 + 0.3*1 + 0.7*0.25) / 3.
        let got = scalar_of(expectile_loss(t1(&[2.0, -1.0, 0.5]), 0.7));
        let want = (0.7 * 4.0 + 0.3 * 1.0 + 0.7 * 0.25) / 3.0;
        assert!((got - want).abs() < 1e-6, "{got} vs {want}");
    }

    #[test]
    fn awr_weights_and_loss() {
        // adv [0, 1, 10] with beta 3: [1, e^3, clipped 100].
        let w = params::to_vec(&awr_weights(t1(&[0.0, 1.0, 10.0]), 3.0));
        assert!((w[0] - 1.0).abs() < 1e-6 && (w[1] - 3f32.exp()).abs() < 1e-3 && w[2] == 100.0);
        // Two rows, errors |a - mu|^2 = 1 and 4, weights 1 and 2: (1 + 8) / 2 / 2.
        let device = Device::flex();
        let pred = Tensor::<2>::from_data(
            TensorData::new(vec![0.0f32, 0.0, 2.0, 0.0], [2, 2]),
            &device,
        );
        let act = Tensor::<2>::from_data(
            TensorData::new(vec![1.0f32, 0.0, 0.0, 0.0], [2, 2]),
            &device,
        );
        let got = scalar_of(awr_loss(pred, act, t1(&[1.0, 2.0])));
        assert!((got - 2.25).abs() < 1e-6, "{got}");
    }

    #[test]
    fn iq_loss_is_minimal_at_reward_two_alpha() {
        // r = q - target; -E[r] + E[r^2] / (4 alpha) is minimal at r = 2 alpha, value -alpha.
        let got = scalar_of(iq_loss(t1(&[1.5, 1.5]), t1(&[0.5, 0.5]), 0.5));
        assert!((got - -0.5).abs() < 1e-6, "{got}");
        let off = scalar_of(iq_loss(t1(&[3.0, 0.0]), t1(&[0.0, 0.0]), 0.5));
        // r = [3, 0]: -(1.5) + (9 + 0) / 2 / 2 = 0.75.
        assert!((off - 0.75).abs() < 1e-6, "{off}");
    }
}
