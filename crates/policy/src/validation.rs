//! Learning signals without rollouts, scored on held-out demonstrations at every checkpoint:
//!
//! - the **validation loss**: the epsilon-prediction MSE of the training objective on windows
//!   of the validation episodes, with noise and diffusion steps fixed by a constant seed (every
//!   step of the schedule equally often), so that two checkpoints, or two runs on the same
//!   split, are scored on exactly the same problem;
//! - the **open-loop action error**: the MSE between the action chunk the policy samples (its
//!   configured sampler, fixed noise) and the demonstration's, over the whole prediction
//!   horizon, in normalised units (actions scaled to [-1, 1]).
//!
//! Windows are centred crops (as at inference), spread evenly over the validation episodes.

use crate::checkpoint;
use crate::config::RunConfig;
use crate::model::{
    DiffusionModel, Dims, batch_inputs, noise_prediction_loss, randn, sample_actions,
};
use crate::runner::DiffusionPolicy;
use crate::scheduler::NoiseSchedule;
use crate::train::load_data;
use anyhow::{Result, bail};
use manirep_data::loader::{Batch, BatchSpec, Dataset, batch_of};
use manirep_data::sampler::SequenceSampler;
use manirep_nn::backend;
use manirep_nn::{Device, Tensor, TensorData};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Windows scored by the validation loss.
pub const LOSS_WINDOWS: usize = 256;
/// Windows whose action chunks are sampled for the open-loop action error.
pub const ACTION_WINDOWS: usize = 64;
/// Windows per forward pass.
const CHUNK: usize = 64;
/// Seed of the fixed noise: a constant, not the run's seed, so that runs compare.
const NOISE_SEED: u64 = 0x7a11d;

/// The held-out signals of one set of weights.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ValidationScore {
    /// Epsilon-prediction MSE on the validation windows.
    pub loss: f64,
    /// MSE of sampled against demonstrated action chunks (normalised units).
    pub action_mse: f64,
    /// Windows the loss was averaged over.
    pub windows: usize,
    /// Windows whose chunks were sampled.
    pub action_windows: usize,
}

/// The fixed validation windows of a run, cut into batches once.
pub struct ValidationSet {
    batches: Vec<Batch>,
}

/// `n` indices spread evenly over `0..len` (all of them when `len <= n`).
fn spread(len: usize, n: usize) -> Vec<usize> {
    if len <= n {
        return (0..len).collect();
    }
    (0..n).map(|k| k * len / n).collect()
}

impl ValidationSet {
    /// The windows of `episodes` (the run's validation episodes); `None` when there are none.
    pub fn new(cfg: &RunConfig, dataset: &Dataset, episodes: &[usize]) -> Option<Self> {
        let p = &cfg.policy;
        let sampler = SequenceSampler::new(
            &dataset.episode_ends,
            episodes,
            p.horizon,
            p.n_obs_steps - 1,
            p.n_action_steps - 1,
        );
        if sampler.is_empty() {
            return None;
        }
        let idx = spread(sampler.len(), LOSS_WINDOWS);
        let spec = BatchSpec {
            batch_size: CHUNK,
            n_obs_steps: p.n_obs_steps,
            crop: p.crop.map(|[h, w]| (h, w)),
            random_crop: false,
            crop_per_window: false,
        };
        let batches = idx
            .chunks(CHUNK)
            .map(|c| batch_of(dataset, &sampler, c, &spec, 0, 0))
            .collect();
        Some(Self { batches })
    }

    /// Score `model` (the EMA weights, on an inference device).
    pub fn score(
        &self,
        model: &DiffusionModel,
        cfg: &RunConfig,
        dims: Dims,
        device: &Device,
    ) -> ValidationScore {
        let p = &cfg.policy;
        let schedule = NoiseSchedule::new(p.noise.clone());
        let steps = schedule.config.num_train_timesteps;
        // Every stride-th window is sampled, so that the sampled ones span the episodes.
        let stride = LOSS_WINDOWS / ACTION_WINDOWS;
        let mut rng = ChaCha8Rng::seed_from_u64(NOISE_SEED);
        let (mut loss_sum, mut windows) = (0.0, 0);
        let (mut err_sum, mut sampled) = (0.0, 0);
        for batch in &self.batches {
            let b = batch.size;
            let (images, low_dim) = batch_inputs(batch, dims, device);
            let cond = model.condition(images, low_dim, b);
            let shape = [b, p.horizon, dims.action];
            let actions =
                Tensor::<3>::from_data(TensorData::new(batch.actions.clone(), shape), device);
            let noise = randn(&mut rng, b * p.horizon * dims.action);
            let t: Vec<usize> = (windows..windows + b).map(|i| i % steps).collect();
            let loss = noise_prediction_loss(model, &schedule, cond.clone(), actions, noise, &t);
            loss_sum += loss.into_scalar::<f32>() as f64 * b as f64;
            let pick: Vec<usize> = (0..b).filter(|i| (windows + i) % stride == 0).collect();
            windows += b;
            if pick.is_empty() {
                continue;
            }
            let rows = Tensor::<1, manirep_nn::Int>::from_ints(
                pick.iter()
                    .map(|&i| i as i64)
                    .collect::<Vec<_>>()
                    .as_slice(),
                device,
            );
            let chunk = sample_actions(
                model,
                &schedule,
                cond.select(0, rows),
                p.inference,
                p.horizon,
                dims.action,
                &mut rng,
            );
            let got =
                manirep_nn::params::to_vec(&chunk.reshape([pick.len() * p.horizon * dims.action]));
            let per = p.horizon * dims.action;
            for (k, &i) in pick.iter().enumerate() {
                let want = &batch.actions[i * per..(i + 1) * per];
                let have = &got[k * per..(k + 1) * per];
                err_sum += want
                    .iter()
                    .zip(have)
                    .map(|(&a, &b)| ((a - b) as f64).powi(2))
                    .sum::<f64>()
                    / per as f64;
            }
            sampled += pick.len();
        }
        ValidationScore {
            loss: loss_sum / windows.max(1) as f64,
            action_mse: err_sum / sampled.max(1) as f64,
            windows,
            action_windows: sampled,
        }
    }
}

/// Score a checkpoint's EMA weights on its run's validation episodes, read from `store`
/// (default: the store it was trained on), which must hold the data it was trained on.
pub fn validate_checkpoint(path: &Path, store: Option<&Path>) -> Result<ValidationScore> {
    let side_path = checkpoint::resolve(path)?;
    let side = checkpoint::read_sidecar(&side_path)?;
    let mut cfg = side.config.clone();
    if let Some(s) = store {
        cfg.data.store = s.to_path_buf();
    }
    let data = load_data(&cfg.data, &[], cfg.train.seed)?;
    if data.normalizers != side.normalizers || data.dims != side.dims {
        bail!(
            "checkpoint {}: store {} does not hold the data it was trained on (normalisers or widths differ)",
            side_path.display(),
            cfg.data.store.display()
        );
    }
    let Some(set) = ValidationSet::new(&cfg, &data.dataset, &data.val_episodes) else {
        bail!(
            "checkpoint {}: its run has no validation episodes (data.val_ratio = {})",
            side_path.display(),
            cfg.data.val_ratio
        );
    };
    let device = backend::device(cfg.device).map_err(anyhow::Error::msg)?;
    let policy = DiffusionPolicy::load(&side_path, true, &device)?;
    Ok(set.score(&policy.model, &cfg, data.dims, &device))
}

#[cfg(test)]
mod tests {
    use super::spread;

    #[test]
    fn spread_covers_the_range_evenly() {
        assert_eq!(spread(3, 8), vec![0, 1, 2]);
        assert_eq!(spread(10, 4), vec![0, 2, 5, 7]);
        assert_eq!(spread(1000, 256).len(), 256);
    }
}
