//! Learning signals without rollouts, scored on held-out demonstrations at every checkpoint:
//!
//! - the **validation loss**: the class's training objective (Diffusion Policy's
//!   epsilon-prediction MSE, a BC head's action MSE) on windows of the validation episodes,
//!   with every random draw fixed by a constant seed (for diffusion: noise, and every step of
//!   the schedule equally often), so that two checkpoints, or two runs on the same split, are
//!   scored on exactly the same problem;
//! - the **open-loop action error**: the MSE between the action chunk the policy predicts (its
//!   configured sampler, fixed noise) and the demonstration's at the same window positions
//!   (Diffusion Policy's: the whole prediction horizon), in normalised units (actions scaled
//!   to [-1, 1]).
//!
//! Windows are centred crops (as at inference), spread evenly over the validation episodes.

use crate::checkpoint;
use crate::class::{ClassVisitor, PolicyNet};
use crate::config::RunConfig;
use crate::model::{Dims, batch_inputs};
use crate::runner::LoadedPolicy;
use crate::train::load_data;
use anyhow::{Result, bail};
use manirep_data::loader::{Batch, BatchSpec, Dataset, batch_of};
use manirep_data::sampler::SequenceSampler;
use manirep_nn::backend;
use manirep_nn::{Device, Tensor};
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
    pub fn score<M: PolicyNet>(
        &self,
        model: &M,
        cfg: &RunConfig,
        dims: Dims,
        device: &Device,
    ) -> ValidationScore {
        // Every stride-th window is sampled, so that the sampled ones span the episodes.
        let stride = LOSS_WINDOWS / ACTION_WINDOWS;
        let to = cfg.policy.n_obs_steps;
        let start = M::chunk_start(cfg);
        let mut rng = ChaCha8Rng::seed_from_u64(NOISE_SEED);
        let (mut loss_sum, mut windows) = (0.0, 0);
        let (mut err_sum, mut sampled) = (0.0, 0);
        for batch in &self.batches {
            let b = batch.size;
            let (images, low_dim) = batch_inputs(batch, dims, device);
            let feats = model.features(images, low_dim);
            let loss = model.held_out_loss(feats.clone(), batch, windows, cfg, dims, &mut rng);
            loss_sum += loss.into_scalar::<f32>() as f64 * b as f64;
            let pick: Vec<usize> = (0..b).filter(|i| (windows + i) % stride == 0).collect();
            windows += b;
            if pick.is_empty() {
                continue;
            }
            let frames: Vec<i64> = pick
                .iter()
                .flat_map(|&i| (i * to..(i + 1) * to).map(|f| f as i64))
                .collect();
            let rows = Tensor::<1, manirep_nn::Int>::from_ints(frames.as_slice(), device);
            let chunk = model.act(feats.select(0, rows), pick.len(), cfg, dims, &mut rng);
            let len = chunk.dims()[1];
            let got = manirep_nn::params::to_vec(&chunk.reshape([pick.len() * len * dims.action]));
            // The demonstration's actions at the chunk's window positions.
            let (per, window) = (len * dims.action, cfg.policy.horizon * dims.action);
            for (k, &i) in pick.iter().enumerate() {
                let first = i * window + start * dims.action;
                let want = &batch.actions[first..first + per];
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

struct Validate<'a> {
    side_path: &'a Path,
    cfg: &'a RunConfig,
    set: &'a ValidationSet,
    dims: Dims,
}

impl ClassVisitor for Validate<'_> {
    type Output = Result<ValidationScore>;
    fn visit<M: PolicyNet>(self) -> Self::Output {
        let device = backend::device(self.cfg.device).map_err(anyhow::Error::msg)?;
        let policy = LoadedPolicy::<M>::load(self.side_path, true, &device)?;
        Ok(self.set.score(&policy.model, self.cfg, self.dims, &device))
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
    cfg.policy.kind.visit(Validate {
        side_path: &side_path,
        cfg: &cfg,
        set: &set,
        dims: data.dims,
    })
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
