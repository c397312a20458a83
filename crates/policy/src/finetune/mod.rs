//! Human-oriented multi-task fine-tuning (seed 001 §3, A.4): a zoo encoder reads clips of a
//! store's episodes, a Task Fusion Decoder answers object state change (OSCC), the point of
//! no return (PNR) and the boxes of the hand and the object of change (SCOD) from its
//! features, and the three losses, balanced by learnable uncertainties (eq. 5), train the
//! decoder and the last third of the encoder. The result is a new encoder in the zoo.
//!
//! Labels come from `manirep annotate --aux tfd` ([`manirep_data::annotate::annotate_tfd`]);
//! clips are drawn with a configurable share of clips that contain a state change. A run
//! writes `metrics.jsonl` (losses, the sigmas of eq. 5, held-out scores) and `scores.json`
//! into its directory, saves its state there every `checkpoint_every` steps and resumes from
//! it when rerun with the same settings.

pub mod analysis;
mod clips;
mod scores;

pub use clips::{Clip, ClipBatch, Clips};
pub use scores::{HeldOut, Scores, average_precision};

use crate::checkpoint::{self, TensorMap};
use crate::optim::{AdamState, OptimConfig, adamw_step, cosine_lr};
use crate::zoo::{self, Card, Encoder, Net, Origin};
use anyhow::{Context, Result, bail};
use manirep_data::store::EpisodeStore;
use manirep_nn::backend::seeded_module;
use manirep_nn::burn;
use manirep_nn::burn::module::Module;
use manirep_nn::decoders::UncertaintyWeights;
use manirep_nn::detection::set_loss;
use manirep_nn::tfd::{TaskFusionDecoder, TfdConfig, TfdOutput, pnr_loss, state_change_loss};
use manirep_nn::{Device, Int, Tensor, TensorData, params};
use serde::{Deserialize, Serialize};
use serde_json::json;
use std::io::Write;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};

/// Which perceptual tasks train (seed 001 Table 3's ablation).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TaskSet {
    /// OSCC and PNR.
    Time,
    /// SCOD.
    Space,
    /// All three.
    Both,
}

impl TaskSet {
    pub fn time(self) -> bool {
        self != TaskSet::Space
    }
    pub fn space(self) -> bool {
        self != TaskSet::Time
    }
    /// The tasks' names, in the order of their losses and sigmas.
    pub fn names(self) -> Vec<&'static str> {
        let mut v = Vec::new();
        if self.time() {
            v.extend(["oscc", "pnr"]);
        }
        if self.space() {
            v.push("scod");
        }
        v
    }
}

impl std::str::FromStr for TaskSet {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "time" => Ok(TaskSet::Time),
            "space" => Ok(TaskSet::Space),
            "both" => Ok(TaskSet::Both),
            other => Err(format!(
                "unknown task set '{other}' (expected time, space or both)"
            )),
        }
    }
}

/// How a fine-tuning run trains.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FinetuneConfig {
    /// The camera whose frames the encoder reads.
    pub camera: String,
    /// Frames per clip (T) and the step between them.
    pub frames: usize,
    pub stride: usize,
    /// Share of training clips that contain a state change.
    pub positive_ratio: f64,
    /// Clips per step.
    pub batch: usize,
    pub steps: usize,
    /// AdamW's peak learning rate (cosine schedule with warm-up) and weight decay.
    pub lr: f64,
    pub weight_decay: f64,
    pub warmup_steps: usize,
    /// Share of the backbone's units kept frozen (the seed: two thirds).
    pub freeze: f64,
    pub tasks: TaskSet,
    /// Decoder width, layers, heads and feed-forward width.
    pub dim: usize,
    pub layers: usize,
    pub heads: usize,
    pub ffn: usize,
    /// Share of episodes held out for the scores.
    pub val_ratio: f64,
    /// Held-out scores every this many steps (and at the end).
    pub eval_every: usize,
    /// Held-out clips scored (half with a state change where there are enough).
    pub eval_clips: usize,
    /// State saved every this many steps.
    pub checkpoint_every: usize,
    /// Algorithm 2's threshold on the gripper trace (default: the store's).
    pub epsilon: Option<f64>,
    pub seed: u64,
}

impl Default for FinetuneConfig {
    fn default() -> Self {
        Self {
            camera: "top".into(),
            frames: 8,
            stride: 2,
            positive_ratio: 0.5,
            batch: 16,
            steps: 2_000,
            lr: 3e-4,
            weight_decay: 1e-4,
            warmup_steps: 100,
            freeze: 2.0 / 3.0,
            tasks: TaskSet::Both,
            dim: 128,
            layers: 2,
            heads: 4,
            ffn: 256,
            val_ratio: 0.1,
            eval_every: 500,
            eval_clips: 256,
            checkpoint_every: 250,
            epsilon: None,
            seed: 0,
        }
    }
}

/// The encoder and the decoder trained together, with eq. 5's log-variances.
#[derive(Module, Debug)]
pub struct Tuned {
    pub net: Net,
    pub decoder: TaskFusionDecoder,
    pub weights: UncertaintyWeights,
}

impl Tuned {
    /// The decoder's answers for a batch of clips.
    pub fn forward(&self, batch: &ClipBatch, frozen: usize, device: &Device) -> TfdOutput {
        let (b, t) = (batch.labels.len(), batch.frames);
        let x = Tensor::<4>::from_data(TensorData::new(batch.pixels.clone(), batch.shape), device);
        let (global, spatial) = self.net.features(x, frozen);
        let [_, cg] = global.dims();
        let [_, p, cs] = spatial.dims();
        let keys: Vec<i64> = (0..b)
            .map(|i| (i * t + batch.labels[i].key) as i64)
            .collect();
        let rows = Tensor::<1, Int>::from_ints(keys.as_slice(), device);
        let key_frames = spatial.select(0, rows).reshape([b, p, cs]);
        self.decoder.forward(global.reshape([b, t, cg]), key_frames)
    }

    /// Each enabled task's loss, in [`TaskSet::names`] order.
    pub fn losses(&self, out: TfdOutput, batch: &ClipBatch) -> Vec<Tensor<1>> {
        let mut v = Vec::new();
        if let (Some(oscc), Some(pnr)) = (out.oscc, out.pnr) {
            let changed: Vec<bool> = batch.labels.iter().map(|l| l.changed).collect();
            let dist: Vec<f32> = batch
                .labels
                .iter()
                .flat_map(|l| l.pnr.iter().copied())
                .collect();
            v.push(state_change_loss(oscc, &changed));
            v.push(pnr_loss(pnr, &dist));
        }
        if let (Some(logits), Some(boxes)) = (out.det_logits, out.det_boxes) {
            v.push(set_loss(logits, boxes, &batch.targets).total());
        }
        v
    }
}

/// What a finished run reports.
#[derive(Clone, Debug, Serialize)]
pub struct FinetuneReport {
    pub encoder: Card,
    pub scores: Scores,
    /// Wall time of the steps this invocation ran.
    pub seconds: f64,
}

/// The units kept frozen: `freeze` of `units`, rounded down, leaving at least one to train.
pub fn frozen_units(units: usize, freeze: f64) -> usize {
    ((units as f64 * freeze.clamp(0.0, 1.0)).floor() as usize).min(units.saturating_sub(1))
}

/// Saved training state: the step it reached and Adam's step count, beside the tensors.
#[derive(Serialize, Deserialize, PartialEq)]
struct State {
    step: usize,
    adam_t: u64,
    config: FinetuneConfig,
    base_id: String,
}

const STATE: &str = "state.json";
const STATE_TENSORS: &str = "state.safetensors";
const METRICS: &str = "metrics.jsonl";

/// What a fine-tuning run reads and writes.
#[derive(Clone, Copy, Debug)]
pub struct Run<'a> {
    /// The episode store of the clips.
    pub store: &'a Path,
    /// The zoo holding the base encoder, which receives the fine-tuned one.
    pub zoo: &'a Path,
    /// The base encoder's name (or directory) and the new one's name.
    pub base: &'a str,
    pub name: &'a str,
    /// The run's directory.
    pub out: &'a Path,
}

/// Fine-tune encoder `run.base` on the clips of `run.store` into encoder `run.name`; the
/// run's files go to `run.out`. `progress(step, steps, loss)` is called after each step;
/// when it breaks, the run stops there as a kill would (a rerun resumes from the last saved
/// state) and this returns an error.
pub fn finetune(
    run: &Run,
    cfg: &FinetuneConfig,
    device: &Device,
    progress: &mut dyn FnMut(usize, usize, f64) -> ControlFlow<()>,
) -> Result<FinetuneReport> {
    check(cfg)?;
    let Run {
        store: store_path,
        zoo: zoo_dir,
        base,
        name,
        out,
    } = *run;
    let dest = zoo_dir.join(name);
    if dest.exists() {
        bail!(
            "encoder '{name}' already exists in {} (pick another --name)",
            zoo_dir.display()
        );
    }
    let store = EpisodeStore::open(store_path)?;
    let clips = Clips::load(&store, cfg)?;
    let dev = &device.clone().autodiff();
    let base_dir = zoo::resolve(zoo_dir, base);
    let encoder = Encoder::open(&base_dir, dev)?;
    let card = encoder.card.clone();
    let units = encoder.net().units().with_context(|| {
        format!(
            "encoder {}: {:?} is not fine-tuned (a loss network)",
            base_dir.display(),
            card.architecture
        )
    })?;
    let frozen = frozen_units(units, cfg.freeze);
    let probe = clips.batch(&clips.eval_set(cfg, 1), cfg, &card.preprocess)?;
    let (g, s) = encoder.net().features(
        Tensor::<4>::from_data(TensorData::new(probe.pixels.clone(), probe.shape), dev),
        0,
    );
    let (cg, [_, p, cs]) = (g.dims()[1], s.dims());
    let adapter = !matches!(card.architecture, zoo::Architecture::Vit { .. });
    let tfd = TfdConfig {
        dim: cfg.dim,
        layers: cfg.layers,
        heads: cfg.heads,
        ffn: cfg.ffn,
        adapter,
        time: cfg.tasks.time(),
        space: cfg.tasks.space(),
        ..TfdConfig::new(cfg.frames, p, cg, cs)
    };
    let net = encoder.into_net();
    let mut model = seeded_module(dev, cfg.seed, || Tuned {
        net,
        decoder: tfd.init(dev),
        weights: UncertaintyWeights::new(cfg.tasks.names().len(), dev),
    });
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut adam = AdamState::default();
    let mut start = 0;
    if let Some((state, tensors)) = read_state(out, cfg, &card.id)? {
        model = checkpoint::load_module(model, &tensors, "model", dev, &out.join(STATE_TENSORS))?;
        adam = checkpoint::load_adam(&tensors, state.adam_t, dev);
        start = state.step;
    }
    let mut metrics = open_metrics(out, start)?;
    let optim = OptimConfig {
        lr: cfg.lr,
        weight_decay: cfg.weight_decay,
        warmup_steps: cfg.warmup_steps,
        grad_clip: Some(1.0),
        ..OptimConfig::default()
    };
    let eval_set = clips.eval_set(cfg, cfg.eval_clips);
    let baselines = scores::Baselines::fit(&clips, cfg);
    let names = cfg.tasks.names();
    let held_out =
        |m: &Tuned| scores::score(m, &clips, &eval_set, cfg, frozen, &card.preprocess, dev);
    let clock = std::time::Instant::now();
    let mut last_held = None;
    for step in start + 1..=cfg.steps {
        let batch = clips.batch(&clips.sample(cfg, step), cfg, &card.preprocess)?;
        let parts = model.losses(model.forward(&batch, frozen, dev), &batch);
        let values: Vec<f32> = parts.iter().map(|l| params::to_vec(l)[0]).collect();
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            bail!(
                "fine-tuning step {step}: the {} loss is {}",
                names[i],
                values[i]
            );
        }
        let loss = model.weights.combine_halved(parts);
        let total = f64::from(params::to_vec(&loss)[0]);
        let grads = params::collect_grads(&model, &loss.backward());
        let lr = cosine_lr(&optim, step, cfg.steps);
        model = adamw_step(model, grads, &mut adam, &optim, lr).0;
        if step % 25 == 0 || step == cfg.steps {
            let sigmas = params::to_vec(&model.weights.sigmas());
            let mut line = json!({"step": step, "loss": total, "lr": lr});
            for (i, n) in names.iter().enumerate() {
                line[n] = json!(values[i]);
                line[format!("sigma_{n}")] = json!(sigmas[i]);
            }
            writeln!(metrics, "{line}")?;
        }
        if step % cfg.eval_every == 0 || step == cfg.steps {
            let held = held_out(&model)?;
            writeln!(metrics, "{}", json!({"step": step, "held_out": held}))?;
            last_held = Some(held);
        }
        metrics.flush()?;
        if step % cfg.checkpoint_every == 0 && step < cfg.steps {
            save_state(out, &model, &adam, step, cfg, &card.id)?;
        }
        if progress(step, cfg.steps, total).is_break() {
            bail!("fine-tuning stopped at step {step} (a rerun resumes from the last saved state)");
        }
    }
    // The last step evaluated (a saved state is never the last step's, so it ran here).
    let held = match last_held {
        Some(h) => h,
        None => held_out(&model)?,
    };
    let scores = Scores {
        held_out: held,
        baselines: baselines.score(&clips, &eval_set, cfg),
        train_clips_positive: cfg.positive_ratio,
        eval_clips: eval_set.len(),
        frozen_units: frozen,
        units,
    };
    checkpoint::write_atomic(
        &out.join("scores.json"),
        serde_json::to_string_pretty(&scores)?.as_bytes(),
    )?;
    let origin = Origin::Finetune {
        base: card.name.clone(),
        base_id: card.id.clone(),
        store: store_path.display().to_string(),
        tasks: names.iter().map(|s| s.to_string()).collect(),
        steps: cfg.steps,
        frozen_units: frozen,
        units,
    };
    let encoder = zoo::write_trained(zoo_dir, name, &card, &model.net, origin)?;
    let _ = std::fs::remove_file(out.join(STATE));
    let _ = std::fs::remove_file(out.join(STATE_TENSORS));
    Ok(FinetuneReport {
        encoder,
        scores,
        seconds: clock.elapsed().as_secs_f64(),
    })
}

fn check(cfg: &FinetuneConfig) -> Result<()> {
    let bad = |what: &str| bail!("finetune: {what}");
    if cfg.frames < 2 {
        return bad("frames must be at least 2");
    }
    if cfg.stride == 0
        || cfg.batch == 0
        || cfg.steps == 0
        || cfg.eval_every == 0
        || cfg.checkpoint_every == 0
    {
        return bad("stride, batch, steps, eval_every and checkpoint_every must be positive");
    }
    if !(0.0..=1.0).contains(&cfg.positive_ratio) || !(0.0..1.0).contains(&cfg.val_ratio) {
        return bad("positive_ratio must be in [0, 1] and val_ratio in [0, 1)");
    }
    if !(cfg.lr > 0.0 && cfg.lr.is_finite()) {
        return bad("lr must be a positive number");
    }
    if !cfg.dim.is_multiple_of(cfg.heads) {
        return bad("dim must be a multiple of heads");
    }
    Ok(())
}

/// The saved state of an unfinished run in `out`, when it was made with the same settings
/// from the same base encoder; another run's state is an error naming the file.
fn read_state(
    out: &Path,
    cfg: &FinetuneConfig,
    base_id: &str,
) -> Result<Option<(State, TensorMap)>> {
    let path = out.join(STATE);
    let Ok(text) = std::fs::read_to_string(&path) else {
        return Ok(None);
    };
    let state: State = serde_json::from_str(&text)
        .with_context(|| format!("fine-tuning state {}", path.display()))?;
    if &state.config != cfg || state.base_id != base_id {
        bail!(
            "{}: an unfinished run with other settings or another base encoder (remove the directory to start over)",
            path.display()
        );
    }
    let tensors = checkpoint::read_safetensors(&out.join(STATE_TENSORS))?;
    Ok(Some((state, tensors)))
}

/// Save the state: tensors first, then the pointer that names their step, each atomically.
fn save_state(
    out: &Path,
    model: &Tuned,
    adam: &AdamState,
    step: usize,
    cfg: &FinetuneConfig,
    base_id: &str,
) -> Result<()> {
    let mut tensors = TensorMap::new();
    checkpoint::add_module(&mut tensors, "model", model);
    checkpoint::add_adam(&mut tensors, adam);
    // The pointer goes first so that a crash between the two writes leaves no pointer to
    // tensors of another step: it is removed, the tensors replaced, then it is rewritten.
    let _ = std::fs::remove_file(out.join(STATE));
    checkpoint::write_atomic(
        &out.join(STATE_TENSORS),
        &checkpoint::to_safetensors(&tensors)?,
    )?;
    let state = State {
        step,
        adam_t: adam.t,
        config: cfg.clone(),
        base_id: base_id.into(),
    };
    checkpoint::write_atomic(
        &out.join(STATE),
        serde_json::to_string_pretty(&state)?.as_bytes(),
    )
}

/// `metrics.jsonl`, keeping only the lines of steps up to `start` (a resumed run rewrites
/// what came after its state).
fn open_metrics(out: &Path, start: usize) -> Result<std::fs::File> {
    let path: PathBuf = out.join(METRICS);
    let kept: Vec<String> = std::fs::read_to_string(&path)
        .unwrap_or_default()
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .ok()
                .and_then(|v| v["step"].as_u64())
                .is_some_and(|s| s as usize <= start)
        })
        .map(str::to_string)
        .collect();
    let mut text = kept.join("\n");
    if !text.is_empty() {
        text.push('\n');
    }
    checkpoint::write_atomic(&path, text.as_bytes())?;
    Ok(std::fs::OpenOptions::new().append(true).open(&path)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_thirds_of_the_units_freeze() {
        assert_eq!(frozen_units(12, 2.0 / 3.0), 8);
        assert_eq!(frozen_units(9, 2.0 / 3.0), 6);
        assert_eq!(frozen_units(4, 2.0 / 3.0), 2);
        assert_eq!(frozen_units(4, 1.0), 3);
        assert_eq!(frozen_units(4, 0.0), 0);
    }

    #[test]
    fn task_sets_name_their_losses() {
        assert_eq!(TaskSet::Both.names(), ["oscc", "pnr", "scod"]);
        assert_eq!(TaskSet::Time.names(), ["oscc", "pnr"]);
        assert_eq!(TaskSet::Space.names(), ["scod"]);
        assert!("all".parse::<TaskSet>().is_err());
    }
}
