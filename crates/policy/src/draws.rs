//! The random draws of a Diffusion Policy training run, written out so that another trainer
//! (tools/train_torch.py --replay) can train on exactly the windows, crops, noise and
//! diffusion steps manirep's trainer uses.
//!
//! Every draw of training step `s` is a function of the seed and `s` (see [`crate::train`]),
//! so the draws are recomputed here by the trainer's own functions (its window sampler and
//! batch order, the loader's crops, the step's noise stream) without training.

use crate::checkpoint::{self, TensorMap};
use crate::class::PolicyKind;
use crate::config::RunConfig;
use crate::model::{diffusion_draws, step_rng};
use crate::scheduler::NoiseSchedule;
use crate::train::{LoadedData, load_data, training_windows};
use anyhow::{Result, bail};
use manirep_data::loader::make_batch;
use manirep_data::sampler::BatchOrder;
use std::path::Path;

/// Write the draws of training steps `0..steps` of the run `cfg` configures to `out`
/// (safetensors, all f32; row `s` of each tensor is step `s`):
/// `episode` and `first` (B): each window's episode and its first frame relative to the
/// episode's start (negative when the window starts in the padding); `crop_top_<c>`,
/// `crop_left_<c>` (B * To) per camera `c` in `data.cameras` order; `noise` (B, horizon,
/// action); `timesteps` (B).
pub fn record_draws(cfg: &RunConfig, steps: usize, out: &Path) -> Result<()> {
    if cfg.policy.kind != PolicyKind::Diffusion || !cfg.aux.tasks.is_empty() {
        bail!(
            "draws are recorded for the diffusion policy without auxiliary tasks only (policy.kind = {:?}, aux.tasks = {:?})",
            cfg.policy.kind.name(),
            cfg.aux.tasks
        );
    }
    let tc = &cfg.train;
    let data = load_data(&cfg.data, &cfg.aux.tasks, tc.seed)?;
    let (sampler, spec) = training_windows(cfg, &data)?;
    let schedule = NoiseSchedule::new(cfg.policy.noise.clone());
    let (b, to) = (tc.batch_size, cfg.policy.n_obs_steps);
    let per_window = cfg.policy.horizon * data.dims.action;
    let mut rows = Rows::default();
    let mut order = BatchOrder::new(tc.seed, sampler.len(), b);
    for step in 0..steps {
        let batch = make_batch(&data.dataset, &sampler, &mut order, &spec, tc.seed, step);
        for &i in &batch.indices {
            let w = sampler.window(i);
            rows.episode.push(episode_of(&data, w.start) as f32);
            rows.first.push((w.first - w.start as isize) as f32);
        }
        rows.crops
            .resize(batch.crop_offsets.len(), (Vec::new(), Vec::new()));
        for (c, offsets) in batch.crop_offsets.iter().enumerate() {
            rows.crops[c].0.extend(offsets.iter().map(|o| o.0 as f32));
            rows.crops[c].1.extend(offsets.iter().map(|o| o.1 as f32));
        }
        let (noise, t) = diffusion_draws(&mut step_rng(tc.seed, step), b, per_window, &schedule);
        rows.noise.extend(noise);
        rows.timesteps.extend(t.iter().map(|&t| t as f32));
    }
    let mut tensors = TensorMap::new();
    tensors.insert("episode".into(), (vec![steps, b], rows.episode));
    tensors.insert("first".into(), (vec![steps, b], rows.first));
    for (c, (top, left)) in rows.crops.into_iter().enumerate() {
        tensors.insert(format!("crop_top_{c}"), (vec![steps, b * to], top));
        tensors.insert(format!("crop_left_{c}"), (vec![steps, b * to], left));
    }
    let shape = vec![steps, b, cfg.policy.horizon, data.dims.action];
    tensors.insert("noise".into(), (shape, rows.noise));
    tensors.insert("timesteps".into(), (vec![steps, b], rows.timesteps));
    checkpoint::write_atomic(out, &checkpoint::to_safetensors(&tensors)?)
}

/// [`record_draws`] for the run of checkpoint `path` (its sidecar's configuration), from
/// `store` instead of the run's when given, for `steps` steps (default: the run's).
pub fn record_checkpoint_draws(
    path: &Path,
    store: Option<&Path>,
    steps: Option<usize>,
    out: &Path,
) -> Result<()> {
    let side_path = checkpoint::resolve(path)?;
    let mut cfg = checkpoint::read_sidecar(&side_path)?.config;
    if let Some(s) = store {
        cfg.data.store = s.to_path_buf();
    }
    let steps = steps.unwrap_or(cfg.train.steps);
    record_draws(&cfg, steps, out)
}

#[derive(Default)]
struct Rows {
    episode: Vec<f32>,
    first: Vec<f32>,
    crops: Vec<(Vec<f32>, Vec<f32>)>,
    noise: Vec<f32>,
    timesteps: Vec<f32>,
}

/// The index of the episode that starts at global frame `start`.
fn episode_of(data: &LoadedData, start: usize) -> usize {
    // Episode e starts where episode e - 1 ends: e episode ends are at or before it.
    data.dataset
        .episode_ends
        .partition_point(|&end| end <= start)
}
