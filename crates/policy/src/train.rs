//! The trainer: loads an episode store, fits normalisers, trains the policy with AdamW + EMA,
//! logs `metrics.jsonl`, checkpoints atomically and resumes exactly.
//!
//! Every random draw of step `s` (batch windows, crops, noise, diffusion steps) is a function of
//! `(seed, s)`, and the checkpoint holds the model, EMA and Adam state bit for bit, so a run
//! resumed from a checkpoint logs the same losses as one that was never interrupted.

use crate::aux::StepPass;
use crate::checkpoint::{self, Normalizers, Sidecar, TensorMap};
use crate::class::{ClassVisitor, PolicyNet};
use crate::config::{AuxTask, DataConfig, GradientRule, RunConfig};
use crate::model::Dims;
use crate::optim::{AdamState, adamw_step, cosine_lr, ema_update_except};
use crate::validation::ValidationSet;
use anyhow::{Context, Result, bail};
use manirep_data::MinMax;
use manirep_data::ground_truth::GroundTruth;
use manirep_data::loader::{
    Batch, BatchSpec, CameraAux, CameraFrames, Dataset, Loader, make_batch,
};
use manirep_data::sampler::{BatchOrder, SequenceSampler, split_episodes};
use manirep_data::store::{EpisodeStore, Values};
use manirep_nn::backend;
use manirep_nn::params;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// How a training run is driven (not part of the model configuration).
#[derive(Clone, Debug, Default)]
pub struct TrainOptions {
    /// Run directory (config.toml, metrics.jsonl, checkpoints/).
    pub out_dir: PathBuf,
    /// Continue from the latest checkpoint in `out_dir`.
    pub resume: bool,
    /// Show a progress bar on stderr.
    pub progress: bool,
    /// Stop after this global step without a final checkpoint, as if killed (tests, budgets).
    pub stop_after: Option<usize>,
    /// Write a checkpoint of the initial weights (step 0) before the first step of a new run,
    /// so that the untrained policy can be evaluated like any checkpoint.
    pub checkpoint_initial: bool,
}

/// One row of `metrics.jsonl`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MetricsRow {
    /// Completed steps.
    pub step: usize,
    /// Loss of the last step.
    pub loss: f64,
    /// Mean loss since the previous row.
    pub loss_mean: f64,
    /// Learning rate used by the last step.
    pub lr: f64,
    /// Global gradient norm of the last step (before clipping).
    pub grad_norm: f64,
    /// Mean wall time of a step since the previous row (ms).
    pub step_ms: f64,
    /// Mean time a step waited for the data loader (ms).
    pub data_wait_ms: f64,
    /// Action loss of the last step, when auxiliary tasks are trained (`loss` is then the total).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_loss: Option<f64>,
    /// Each auxiliary task's loss of the last step (unweighted).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub aux_losses: BTreeMap<String, f64>,
    /// Cosine between the gradients of L_action and of w * L_aux on the encoders, at this step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grad_cos: Option<f64>,
    /// Norm of L_action's gradient on the encoders, at this step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grad_norm_action: Option<f64>,
    /// Norm of w * L_aux's gradient on the encoders, at this step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grad_norm_aux: Option<f64>,
    /// Held-out signals of the EMA weights, at checkpoint steps (`crate::validation`).
    #[serde(default, flatten, skip_serializing_if = "Option::is_none")]
    pub val: Option<ValRow>,
}

/// The validation columns of a checkpoint's metrics row.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ValRow {
    /// Validation epsilon-prediction loss.
    pub val_loss: f64,
    /// Open-loop action error on validation windows (normalised units).
    pub val_action_mse: f64,
}

/// What a finished (or stopped) run reports.
#[derive(Clone, Debug)]
pub struct TrainSummary {
    /// Steps completed in total.
    pub steps: usize,
    /// Loss of the last step.
    pub final_loss: f64,
    /// Latest checkpoint sidecar, if one was written.
    pub checkpoint: Option<PathBuf>,
    /// Median step time in this process (ms).
    pub median_step_ms: f64,
    /// Fraction of step time spent waiting for data.
    pub data_wait_fraction: f64,
    /// Parameters of the model.
    pub num_params: usize,
}

/// Training data loaded from a store, with the normalisers fitted on its training episodes.
pub struct LoadedData {
    /// Normalised frames.
    pub dataset: Dataset,
    /// Network widths.
    pub dims: Dims,
    /// Normalisers.
    pub normalizers: Normalizers,
    /// Training episodes.
    pub train_episodes: Vec<usize>,
    /// Validation episodes.
    pub val_episodes: Vec<usize>,
}

fn first_non_finite(store: &Path, key: &str, values: &[f32], width: usize) -> Result<()> {
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        bail!(
            "store {}: key '{key}' frame {} holds {} (non-finite)",
            store.display(),
            i / width.max(1),
            values[i]
        );
    }
    Ok(())
}

/// Load the arrays a policy needs (with the ground truth of `aux` tasks) and fit normalisers
/// on the training split.
pub fn load_data(cfg: &DataConfig, aux: &[AuxTask], seed: u64) -> Result<LoadedData> {
    if cfg.store.as_os_str().is_empty() {
        bail!("no episode store given (set data.store or pass --store)");
    }
    let store = EpisodeStore::open(&cfg.store)?;
    let n = store.num_frames();
    if store.num_episodes() == 0 {
        bail!("store {}: holds no episodes", cfg.store.display());
    }
    let mut cameras = Vec::new();
    for cam in &cfg.cameras {
        let arr = store.read(cam, 0..n)?;
        let s = arr.shape.clone();
        if s.len() != 4 || s[3] != 3 {
            bail!(
                "store {}: key '{cam}' has shape {s:?}, expected (N, H, W, 3) images",
                cfg.store.display()
            );
        }
        let data = match arr.values {
            Values::U8(v) => v,
            other => other
                .to_f32()
                .iter()
                .map(|x| x.round().clamp(0.0, 255.0) as u8)
                .collect(),
        };
        cameras.push(CameraFrames {
            height: s[1],
            width: s[2],
            data,
        });
    }
    let mut low_dim = Vec::new();
    let mut width = 0;
    let mut columns: Vec<(Vec<f32>, usize)> = Vec::new();
    for key in &cfg.low_dim {
        let (shape, v) = store.read_f32(key, 0..n)?;
        let w: usize = shape[1..].iter().product();
        first_non_finite(&cfg.store, key, &v, w)?;
        columns.push((v, w));
        width += w;
    }
    let keep = cfg.low_dim_width.unwrap_or(width).min(width);
    for f in 0..n {
        let mut row = Vec::with_capacity(width);
        for (v, w) in &columns {
            row.extend_from_slice(&v[f * w..(f + 1) * w]);
        }
        low_dim.extend_from_slice(&row[..keep]);
    }
    let (ashape, actions) = store.read_f32(&cfg.action, 0..n)?;
    let action_dim: usize = ashape[1..].iter().product();
    first_non_finite(&cfg.store, &cfg.action, &actions, action_dim)?;

    let mut dataset = Dataset {
        episode_ends: store.episode_ends().to_vec(),
        cameras,
        low_dim,
        low_dim_dim: keep,
        actions,
        action_dim,
        aux: load_aux(&store, cfg, aux)?,
    };
    let episodes = store.num_episodes();
    let (train_episodes, val_episodes) = if cfg.val_last > 0 {
        if cfg.val_last >= episodes {
            bail!(
                "data.val_last = {}: store {} holds only {episodes} episodes",
                cfg.val_last,
                cfg.store.display()
            );
        }
        let first_val = episodes - cfg.val_last;
        let mut train: Vec<usize> = (0..first_val).collect();
        if let Some(k) = cfg.max_train_episodes {
            train.truncate(k);
        }
        (train, (first_val..episodes).collect())
    } else {
        split_episodes(episodes, cfg.val_ratio, seed, cfg.max_train_episodes)
    };
    if train_episodes.is_empty() {
        bail!(
            "store {}: no training episodes left after the validation split",
            cfg.store.display()
        );
    }
    let action = MinMax::fit(
        &dataset.rows_of(&dataset.actions, action_dim, &train_episodes),
        action_dim,
    );
    let low = (keep > 0).then(|| {
        MinMax::fit(
            &dataset.rows_of(&dataset.low_dim, keep, &train_episodes),
            keep,
        )
    });
    dataset.normalize(low.as_ref(), &action);
    let dims = Dims {
        cameras: cfg.cameras.len(),
        low_dim: keep,
        action: action_dim,
    };
    Ok(LoadedData {
        dataset,
        dims,
        normalizers: Normalizers {
            low_dim: low,
            action,
        },
        train_episodes,
        val_episodes,
    })
}

/// The rows of a run's `metrics.jsonl` (none when it does not exist).
pub fn read_metrics(path: &Path) -> Result<Vec<MetricsRow>> {
    if !path.exists() {
        return Ok(Vec::new());
    }
    let text = std::fs::read_to_string(path)?;
    // A process killed mid-write leaves at most one partial row, the last: it is dropped.
    let complete = match text.rfind('\n') {
        Some(i) => &text[..=i],
        None => "",
    };
    complete
        .lines()
        .filter(|l| !l.trim().is_empty())
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l)
                .with_context(|| format!("{} line {}: not a metrics row", path.display(), i + 1))
        })
        .collect()
}

/// Read a run's `metrics.jsonl`.
pub fn metrics(run_dir: &Path) -> Result<Vec<MetricsRow>> {
    read_metrics(&run_dir.join("metrics.jsonl"))
}

/// The model, EMA and optimiser state at some step.
struct State<M> {
    model: M,
    ema: M,
    adam: AdamState,
    step: usize,
}

fn resume_state<M: PolicyNet>(
    side_path: &Path,
    cfg: &RunConfig,
    data: &LoadedData,
    train_dev: &manirep_nn::Device,
) -> Result<State<M>> {
    let side = checkpoint::read_sidecar(side_path)?;
    if side.config.policy != cfg.policy
        || side.config.data != cfg.data
        || side.config.aux != cfg.aux
        || side.config.train.seed != cfg.train.seed
    {
        bail!(
            "checkpoint {}: its configuration differs from this run's; resume with the same config",
            side_path.display()
        );
    }
    if side.normalizers != data.normalizers || side.dims != data.dims {
        bail!(
            "checkpoint {}: the store's data differ from the data it was trained on",
            side_path.display()
        );
    }
    let tensors = checkpoint::read_safetensors(&side_path.with_file_name(&side.tensors))?;
    let inner = train_dev.clone().inner();
    // The initial values are overwritten by the checkpoint's; any seed does.
    let model = backend::seeded_module(train_dev, 0, || M::build(cfg, data.dims, train_dev));
    let model = checkpoint::load_module(model, &tensors, "model", train_dev, side_path)?;
    let ema = checkpoint::load_module(model.valid(), &tensors, "ema", &inner, side_path)?;
    let adam = checkpoint::load_adam(&tensors, side.adam_t, &inner);
    Ok(State {
        model,
        ema,
        adam,
        step: side.step,
    })
}

fn save_state<M: PolicyNet>(
    dir: &Path,
    cfg: &RunConfig,
    data: &LoadedData,
    st: &State<M>,
) -> Result<PathBuf> {
    let mut tensors = TensorMap::new();
    checkpoint::add_module(&mut tensors, "model", &st.model);
    checkpoint::add_module(&mut tensors, "ema", &st.ema);
    checkpoint::add_adam(&mut tensors, &st.adam);
    let mut side = Sidecar {
        format: checkpoint::FORMAT,
        manirep_version: env!("CARGO_PKG_VERSION").into(),
        step: st.step,
        config: cfg.clone(),
        dims: data.dims,
        normalizers: data.normalizers.clone(),
        adam_t: st.adam.t,
        tensors: String::new(),
        num_params: params::count(&st.model),
        train_episodes: data.train_episodes.clone(),
        val_episodes: data.val_episodes.clone(),
    };
    checkpoint::save(dir, &mut side, &tensors)
}

/// Windows of the held-out batch on which checkpoints score the auxiliary decoders (the
/// pictures show the first 8).
const HELD_OUT_WINDOWS: usize = 64;

/// A fixed batch of centred crops (validation windows when there are any) on which every
/// checkpoint draws and scores its auxiliary predictions, so successive checkpoints compare.
fn picture_batch(cfg: &RunConfig, data: &LoadedData, spec: &BatchSpec) -> Option<Batch> {
    if cfg.aux.tasks.is_empty() || !cfg.aux.pictures {
        return None;
    }
    let p = &cfg.policy;
    let window = |eps: &[usize]| {
        SequenceSampler::new(
            &data.dataset.episode_ends,
            eps,
            p.horizon,
            p.n_obs_steps - 1,
            p.n_action_steps - 1,
        )
    };
    let mut sampler = window(&data.val_episodes);
    if sampler.is_empty() {
        sampler = window(&data.train_episodes);
    }
    let n = HELD_OUT_WINDOWS.min(sampler.len());
    let mut order = BatchOrder::new(cfg.train.seed ^ 0x5ee_d1c7, sampler.len(), n);
    let spec = BatchSpec {
        batch_size: n,
        random_crop: false,
        ..spec.clone()
    };
    Some(make_batch(
        &data.dataset,
        &sampler,
        &mut order,
        &spec,
        cfg.train.seed,
        0,
    ))
}

/// The ground truth `tasks` read, for every camera (empty where none reads any).
fn load_aux(store: &EpisodeStore, cfg: &DataConfig, tasks: &[AuxTask]) -> Result<Vec<CameraAux>> {
    let kinds: BTreeSet<GroundTruth> = tasks.iter().filter_map(|t| t.ground_truth()).collect();
    if kinds.is_empty() {
        return Ok(Vec::new());
    }
    cfg.cameras
        .iter()
        .map(|cam| {
            kinds
                .iter()
                .map(|&k| Ok((k, k.load(store, cam)?)))
                .collect()
        })
        .collect()
}

/// The median of `v` (the upper one of an even count; 0 for none).
pub fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Train (or resume) a policy of the class `policy.kind` names.
pub fn train(cfg: &RunConfig, opts: &TrainOptions) -> Result<TrainSummary> {
    cfg.policy.kind.visit(Train { cfg, opts })
}

struct Train<'a> {
    cfg: &'a RunConfig,
    opts: &'a TrainOptions,
}

impl ClassVisitor for Train<'_> {
    type Output = Result<TrainSummary>;
    fn visit<M: PolicyNet>(self) -> Self::Output {
        train_net::<M>(self.cfg, self.opts)
    }
}

/// Whether `path` names a parameter that training leaves as it is.
/// Apply step `step`'s gradients (`step` counts from 0): AdamW with the clipping and the cosine
/// learning rate of that step on the raw weights, then the EMA toward them. Returns the model,
/// the EMA, the learning rate and the gradient norm before clipping.
pub fn apply_gradients<M: manirep_nn::burn::module::Module>(
    model: M,
    ema: M,
    grads: Vec<params::Named>,
    adam: &mut AdamState,
    cfg: &RunConfig,
    step: usize,
) -> (M, M, f64, f64) {
    let tc = &cfg.train;
    let lr = cosine_lr(&tc.optim, step, tc.steps);
    let (model, grad_norm) = adamw_step(model, grads, adam, &tc.optim, lr);
    let ema = ema_update_except(ema, &model, &tc.optim, step, |path| {
        fixed_parameter(cfg, path)
    });
    (model, ema, lr, grad_norm)
}

fn fixed_parameter(cfg: &RunConfig, path: &str) -> bool {
    cfg.policy.encoder.frozen && path.starts_with("obs_encoder.")
}

/// `model` with every camera's encoder replaced by the zoo encoder of `dir`, whose network
/// must be `policy.encoder`'s.
fn init_encoders<M: manirep_nn::burn::module::Module>(
    model: M,
    dir: &Path,
    cfg: &RunConfig,
    device: &manirep_nn::Device,
) -> Result<M> {
    use crate::zoo::{self, Architecture};
    let card = zoo::read_card(dir)?;
    let Architecture::Manirep { config } = &card.architecture else {
        bail!(
            "policy.encoder_init {}: a {:?} encoder; a policy's camera encoders are manirep networks",
            dir.display(),
            card.architecture
        );
    };
    let want = manirep_nn::vision::EncoderConfig {
        frozen: config.frozen,
        ..cfg.policy.encoder.clone()
    };
    if config != &want {
        bail!(
            "policy.encoder_init {}: its network {config:?} is not policy.encoder {want:?}",
            dir.display()
        );
    }
    let weights = dir.join(zoo::WEIGHTS);
    let tensors = checkpoint::read_safetensors(&weights)?;
    let mut missing = None;
    let model = params::replace(model, |path, current| {
        let Some((_, rest)) = path
            .strip_prefix("obs_encoder.cameras.")
            .and_then(|r| r.split_once('.'))
        else {
            return current;
        };
        match tensors.get(&format!("encoder/{rest}")) {
            Some((_, v)) if v.len() == current.dims()[0] => params::from_vec(v.clone(), device),
            _ => {
                missing.get_or_insert_with(|| rest.to_string());
                current
            }
        }
    });
    match missing {
        Some(k) => bail!(
            "policy.encoder_init {}: no tensor 'encoder/{k}' of the right size",
            weights.display()
        ),
        None => Ok(model),
    }
}

/// The training windows of `data` and how their batches are cut (Diffusion Policy's padding,
/// the configured crop), checked against the store's cameras.
pub fn training_windows(
    cfg: &RunConfig,
    data: &LoadedData,
) -> Result<(SequenceSampler, BatchSpec)> {
    let (p, tc) = (&cfg.policy, &cfg.train);
    let sampler = SequenceSampler::new(
        &data.dataset.episode_ends,
        &data.train_episodes,
        p.horizon,
        p.n_obs_steps - 1,
        p.n_action_steps - 1,
    );
    if sampler.is_empty() {
        bail!(
            "store {}: no training window fits horizon {}",
            cfg.data.store.display(),
            p.horizon
        );
    }
    let spec = BatchSpec {
        batch_size: tc.batch_size,
        n_obs_steps: p.n_obs_steps,
        crop: p.crop.map(|[h, w]| (h, w)),
        random_crop: true,
        crop_per_window: p.crop_per_window,
    };
    for (cam, frames) in cfg.data.cameras.iter().zip(&data.dataset.cameras) {
        if let Some((h, w)) = spec.crop
            && (h > frames.height || w > frames.width)
        {
            bail!(
                "policy.crop {h}x{w} is larger than camera '{cam}' ({}x{})",
                frames.height,
                frames.width
            );
        }
    }
    Ok((sampler, spec))
}

fn train_net<M: PolicyNet>(cfg: &RunConfig, opts: &TrainOptions) -> Result<TrainSummary> {
    let tc = &cfg.train;
    manirep_nn::conv::set_conv_precision(tc.precision)
        .map_err(|e| anyhow::anyhow!("train.precision = \"{}\": {e}", tc.precision.name()))?;
    let data = load_data(&cfg.data, &cfg.aux.tasks, tc.seed)?;
    if !cfg.aux.tasks.is_empty() && cfg.policy.crop.is_none() {
        bail!(
            "aux.tasks: joint training needs policy.crop (the decoders are built for the crop size)"
        );
    }
    let out = &opts.out_dir;
    let ckpt_dir = out.join("checkpoints");
    let existing = checkpoint::latest(&ckpt_dir)?;
    if existing.is_some() && !opts.resume {
        bail!(
            "run directory {} already holds checkpoints; pass --resume to continue it or choose another --out",
            out.display()
        );
    }
    let train_dev = backend::train_device(cfg.device).map_err(anyhow::Error::msg)?;
    let mut st = match existing.filter(|_| opts.resume) {
        Some(side) => resume_state(&side, cfg, &data, &train_dev)?,
        None => {
            let model = backend::seeded_module(&train_dev, tc.seed, || {
                M::build(cfg, data.dims, &train_dev)
            });
            let model = match &cfg.policy.encoder_init {
                Some(dir) => init_encoders(model, dir, cfg, &train_dev)?,
                None => model,
            };
            let ema = model.valid();
            State {
                model,
                ema,
                adam: AdamState::default(),
                step: 0,
            }
        }
    };
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    // The machine heads the resolved config as a comment: which CPU and kernels gave the run.
    let config = format!("# {}\n{}", manirep_nn::cpu::report(), cfg.to_toml());
    checkpoint::write_atomic(&out.join("config.toml"), config.as_bytes())?;
    let metrics_path = out.join("metrics.jsonl");
    // Rows past the checkpoint came from the interrupted part of the run: drop them.
    let kept: Vec<MetricsRow> = read_metrics(&metrics_path)?
        .into_iter()
        .filter(|r| r.step <= st.step)
        .collect();
    let mut text = String::new();
    for r in &kept {
        text.push_str(&serde_json::to_string(r)?);
        text.push('\n');
    }
    checkpoint::write_atomic(&metrics_path, text.as_bytes())?;
    let mut metrics_file = std::fs::OpenOptions::new()
        .append(true)
        .open(&metrics_path)?;
    if opts.checkpoint_initial && st.step == 0 {
        save_state(&ckpt_dir, cfg, &data, &st)?;
    }

    let p = &cfg.policy;
    let (sampler, spec) = training_windows(cfg, &data)?;
    let picture_batch = picture_batch(cfg, &data, &spec);
    let validation = ValidationSet::new(cfg, &data.dataset, &data.val_episodes);
    let inner = train_dev.clone().inner();
    let total = tc.steps;
    let end = opts.stop_after.map_or(total, |s| s.min(total));
    let mut loader = Loader::spawn(
        Arc::new(data.dataset.clone()),
        Arc::new(sampler),
        spec,
        tc.seed,
        st.step,
        tc.prefetch,
    );

    let bar = progress_bar(opts.progress, total, st.step, "steps");
    let (mut step_times, mut window_loss, mut window_ms, mut window_wait) =
        (Vec::new(), Vec::new(), 0.0, 0.0);
    let (mut total_wait, mut total_time) = (0.0, 0.0);
    let mut last = (0.0, 0.0, 0.0);
    let mut checkpoint_path = None;
    let mut last_interference: Option<(f64, f64, f64)> = None;
    while st.step < end {
        let (batch, wait) = loader.next_batch();
        let t0 = Instant::now();
        // A frozen encoder receives no gradient to measure.
        let measure = !cfg.aux.tasks.is_empty()
            && !p.encoder.frozen
            && cfg.aux.interference_every > 0
            && (st.step + 1) % cfg.aux.interference_every == 0;
        let (model, ema, done) = optimisation_step(
            st.model,
            st.ema,
            &mut st.adam,
            &batch,
            cfg,
            data.dims,
            &train_dev,
            st.step,
            measure,
        )?;
        (st.model, st.ema) = (model, ema);
        st.step += 1;
        if done.interference.is_some() {
            last_interference = done.interference;
        }
        let (loss_v, lr, norm) = (done.loss, done.lr, done.grad_norm);
        let (action_now, aux_now) = (done.action_loss, done.aux_losses);

        let ms = t0.elapsed().as_secs_f64() * 1e3;
        let wait_ms = wait.as_secs_f64() * 1e3;
        step_times.push(ms);
        total_time += ms + wait_ms;
        total_wait += wait_ms;
        window_loss.push(loss_v as f64);
        window_ms += ms + wait_ms;
        window_wait += wait_ms;
        last = (loss_v as f64, lr, norm);
        let checkpoint_now = st.step % tc.checkpoint_every == 0 || st.step == total;
        if st.step % tc.log_every == 0 || checkpoint_now {
            let val = validation.as_ref().filter(|_| checkpoint_now).map(|v| {
                let s = v.score(&st.ema, cfg, data.dims, &inner);
                ValRow {
                    val_loss: s.loss,
                    val_action_mse: s.action_mse,
                }
            });
            let k = window_loss.len() as f64;
            let row = MetricsRow {
                step: st.step,
                loss: last.0,
                loss_mean: window_loss.iter().sum::<f64>() / k,
                lr,
                grad_norm: norm,
                step_ms: window_ms / k,
                data_wait_ms: window_wait / k,
                action_loss: (!aux_now.is_empty()).then_some(action_now),
                aux_losses: aux_now.clone(),
                grad_cos: last_interference.map(|x| x.0),
                grad_norm_action: last_interference.map(|x| x.1),
                grad_norm_aux: last_interference.map(|x| x.2),
                val,
            };
            last_interference = None;
            writeln!(metrics_file, "{}", serde_json::to_string(&row)?)?;
            metrics_file.flush()?;
            (window_loss, window_ms, window_wait) = (Vec::new(), 0.0, 0.0);
        }
        if checkpoint_now {
            // Keep the checkpoint consistent with the metrics it follows.
            metrics_file.sync_data()?;
            checkpoint_path = Some(save_state(&ckpt_dir, cfg, &data, &st)?);
            if let Some(pb) = &picture_batch {
                crate::aux::write_checkpoint_report(
                    &st.model.valid(),
                    cfg,
                    pb,
                    data.dims,
                    &cfg.data.cameras,
                    8,
                    &out.join("aux"),
                    st.step,
                    &inner,
                )?;
            }
        }
        if let Some(b) = &bar {
            b.set_position(st.step as u64);
            b.set_message(format!("loss {:.4}", loss_v));
        }
    }
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    Ok(TrainSummary {
        steps: st.step,
        final_loss: last.0,
        checkpoint: checkpoint_path.or(checkpoint::latest(&ckpt_dir)?),
        median_step_ms: median(step_times),
        data_wait_fraction: if total_time > 0.0 {
            total_wait / total_time
        } else {
            0.0
        },
        num_params: params::count(&st.model),
    })
}

/// What one optimisation step reports.
pub struct StepDone {
    /// The step's (total) loss.
    pub loss: f32,
    /// Its action loss.
    pub action_loss: f64,
    /// Each auxiliary task's loss (unweighted).
    pub aux_losses: BTreeMap<String, f64>,
    /// The learning rate it used.
    pub lr: f64,
    /// The global gradient norm before clipping.
    pub grad_norm: f64,
    /// (cosine, |grad L_action|, |grad w L_aux|) on the encoders, when measured.
    pub interference: Option<(f64, f64, f64)>,
}

/// One optimisation step, the trainer's and the benchmarks': the joint loss of `batch` at
/// global step `step` (PCGrad when configured, the interference measurement with `measure`),
/// AdamW at the schedule's learning rate, the EMA. Refuses a non-finite loss.
#[allow(clippy::too_many_arguments)]
pub fn optimisation_step<M: PolicyNet>(
    model: M,
    ema: M,
    adam: &mut AdamState,
    batch: &Batch,
    cfg: &RunConfig,
    dims: Dims,
    device: &manirep_nn::Device,
    step: usize,
    measure: bool,
) -> Result<(M, M, StepDone)> {
    let joint = !cfg.aux.tasks.is_empty();
    // PCGrad computes both gradients anyway and measures on the way.
    let pc = joint && cfg.aux.gradients == GradientRule::Pcgrad;
    let pass = StepPass {
        model: &model,
        cfg,
        batch,
        dims,
        device,
    };
    // The interference passes run before the step's own forward pass: each backward pass
    // frees its graph, and the step's graph must not share nodes with theirs.
    // Without an action loss (pretraining) there is no interference to measure.
    let measure = measure && cfg.aux.action_weight > 0.0;
    let mut interference = (measure && !pc).then(|| pass.interference());
    let parts = pass.loss();
    let loss: f32 = parts.total.clone().into_scalar();
    if !loss.is_finite() {
        bail!("step {step}: loss is {loss}; lower train.optim.lr or set train.optim.grad_clip");
    }
    let action_loss = parts.action;
    let aux_losses = parts
        .aux
        .iter()
        .map(|(t, l)| (t.name().to_string(), *l))
        .collect();
    let grads = if pc {
        let (g, m) = pass.pcgrad(parts);
        interference = measure.then_some(m);
        g
    } else {
        params::collect_grads(&model, &parts.total.backward())
    };
    let (model, ema, lr, grad_norm) = apply_gradients(model, ema, grads, adam, cfg, step);
    Ok((
        model,
        ema,
        StepDone {
            loss,
            action_loss,
            aux_losses,
            lr,
            grad_norm,
            interference,
        },
    ))
}

/// A progress bar on stderr counting `unit`s up to `total` from `start` (none unless `show`).
pub fn progress_bar(
    show: bool,
    total: usize,
    start: usize,
    unit: &str,
) -> Option<indicatif::ProgressBar> {
    if !show {
        return None;
    }
    let bar = indicatif::ProgressBar::new(total as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{{elapsed_precise}} [{{bar:30}}] {{pos}}/{{len}} {unit}  {{per_sec}}  eta {{eta}}  {{msg}}"
        ))
        .expect("valid template")
        .progress_chars("=> "),
    );
    bar.set_position(start as u64);
    Some(bar)
}
