//! Run configuration: TOML files with dotted command-line overrides.
//!
//! Every section denies unknown keys, so a typo is an error that names the key instead of a
//! silently ignored setting. A run writes its fully resolved configuration next to its outputs.

use crate::bc_mlp::MlpConfig;
use crate::class::PolicyKind;
use crate::optim::OptimConfig;
use crate::scheduler::{NoiseConfig, Sampler};
use manirep_nn::backend::DeviceKind;
use manirep_nn::unet::UnetConfig;
use manirep_nn::vision::EncoderConfig;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Which arrays of the episode store feed the policy.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// Episode store path.
    #[serde(default)]
    pub store: PathBuf,
    /// Image arrays, one per camera (store keys without the `data/` prefix).
    pub cameras: Vec<String>,
    /// Low-dim arrays concatenated into the proprioception vector.
    #[serde(default)]
    pub low_dim: Vec<String>,
    /// Keep only the first `low_dim_width` columns of the concatenation (PushT: agent x, y).
    #[serde(default)]
    pub low_dim_width: Option<usize>,
    /// Action array.
    #[serde(default = "d_action")]
    pub action: String,
    /// Fraction of episodes held out for validation, chosen at random with the run's seed.
    #[serde(default = "d_val")]
    pub val_ratio: f64,
    /// Hold out the store's last n episodes for validation instead (needs `val_ratio = 0`):
    /// the same held-out demonstrations for every run on the store, whatever its seed or
    /// `max_train_episodes` (a study's cells).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub val_last: usize,
    /// Train on only the first k training episodes (sample-efficiency studies).
    #[serde(default)]
    pub max_train_episodes: Option<usize>,
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

fn d_action() -> String {
    manirep_data::keys::ACTION.into()
}
fn d_val() -> f64 {
    0.02
}

/// The policy's shape.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    /// The policy class ([`PolicyKind`]), default `diffusion`.
    #[serde(default, skip_serializing_if = "PolicyKind::is_default")]
    pub kind: PolicyKind,
    /// Prediction horizon Tp.
    #[serde(default = "d_horizon")]
    pub horizon: usize,
    /// Observation steps To.
    #[serde(default = "d_obs")]
    pub n_obs_steps: usize,
    /// Executed action steps Ta.
    #[serde(default = "d_act")]
    pub n_action_steps: usize,
    /// Crop (height, width) of every camera; random in training, centred in evaluation.
    pub crop: Option<[usize; 2]>,
    /// One random crop per window, shared by its frames (default: one per frame, as
    /// Diffusion Policy crops).
    #[serde(default)]
    pub crop_per_window: bool,
    /// Per-camera encoder.
    pub encoder: EncoderConfig,
    /// A zoo encoder (its directory) whose weights every camera's encoder starts from: a
    /// pretrained or fine-tuned encoder of the same network (with `encoder.frozen = true`,
    /// Diffusion Policy on a frozen encoder, seed 001's downstream protocol).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub encoder_init: Option<std::path::PathBuf>,
    /// Noise-prediction network.
    pub unet: UnetConfig,
    /// Noise schedule.
    #[serde(default)]
    pub noise: NoiseConfig,
    /// Sampler used at inference.
    #[serde(default = "d_sampler")]
    pub inference: Sampler,
    /// The MLP head of a `bc-mlp` policy (its defaults when absent).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mlp: Option<MlpConfig>,
}

fn d_horizon() -> usize {
    16
}
fn d_obs() -> usize {
    2
}
fn d_act() -> usize {
    8
}
fn d_sampler() -> Sampler {
    Sampler::Ddpm { steps: 100 }
}

/// Training loop settings.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Optimisation steps.
    pub steps: usize,
    /// Windows per batch.
    #[serde(default = "d_batch")]
    pub batch_size: usize,
    /// Seed of initialisation, batch order, crops and noise.
    #[serde(default = "d_seed")]
    pub seed: u64,
    /// Write a metrics row every this many steps.
    #[serde(default = "d_log")]
    pub log_every: usize,
    /// Write a checkpoint every this many steps (and at the end).
    #[serde(default = "d_ckpt")]
    pub checkpoint_every: usize,
    /// Batches the loader keeps ready.
    #[serde(default = "d_prefetch")]
    pub prefetch: usize,
    /// Optimiser, schedule, EMA, clipping.
    #[serde(default)]
    pub optim: OptimConfig,
    /// Convolution arithmetic: `f32`, or `bf16` (oneDNN reads inputs in bf16 on AMX /
    /// AVX-512-BF16 units; weights, optimiser state and everything else stay f32). bf16 needs
    /// AVX-512; training refuses it on a CPU without (`manirep_nn::conv::bf16_support`).
    #[serde(default)]
    pub precision: manirep_nn::conv::ConvPrecision,
}

fn d_batch() -> usize {
    64
}
fn d_seed() -> u64 {
    42
}
fn d_log() -> usize {
    10
}
fn d_ckpt() -> usize {
    1000
}
fn d_prefetch() -> usize {
    4
}

pub use crate::objective::AuxTask;

/// How the auxiliary losses are combined with each other.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AuxWeighting {
    /// L_aux = the sum of the task losses.
    #[default]
    Sum,
    /// L_aux = sum_i exp(-s_i) L_i + s_i with learnable log-variances s_i (Kendall et al.).
    Uncertainty,
}

/// What the flow decoder reads from the two frames' latents.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FlowInput {
    /// [z_{t-1}, z_t]: the two latents side by side.
    Pair,
    /// [z_t, z_t - z_{t-1}]: the same information, with the change between the frames as
    /// inputs of its own; from a pair the decoder's first layer must learn W_1 = -W_2 to see
    /// it. In 1,500-step PushT runs (docs/AUX.md) only this one beat the constant prediction.
    #[default]
    Delta,
}

/// How the two objectives' gradients are combined.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GradientRule {
    /// The gradient of L_total (the seed's joint training).
    #[default]
    Sum,
    /// PCGrad (Yu et al. 2020): where the auxiliary gradient on the encoders conflicts with
    /// the action gradient (negative dot product), its component along the action gradient is
    /// removed before the two are added. Costs a second forward and backward pass per step.
    Pcgrad,
}

/// Auxiliary-task joint training: L_total = weight * L_aux + L_action.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct AuxConfig {
    /// Tasks trained with the policy; empty = the baseline. On the command line a list may be
    /// written `--set aux.tasks=[mask,flow]`.
    #[serde(default, deserialize_with = "tasks_list")]
    pub tasks: Vec<AuxTask>,
    /// w in L_total = w * L_aux + L_action (the seed uses 0.2, and 0.5 where 0.2 learns poorly).
    #[serde(default = "d_aux_weight")]
    pub weight: f64,
    /// The action loss's weight in L_total (1); 0 trains the encoder by the tasks alone, the
    /// in-house pretraining of `manirep pretrain`.
    #[serde(default = "d_one", skip_serializing_if = "is_one")]
    pub action_weight: f64,
    /// Fraction of each frame's `mask_patch` x `mask_patch` cells zeroed before the encoder
    /// (MAE-style masked input, 0.75 in MAE; 0 = off); the objectives' targets stay whole, so
    /// `image` then reconstructs what it cannot see.
    #[serde(default, skip_serializing_if = "is_zero_f64")]
    pub mask_input: f64,
    /// Side of the masked cells in pixels.
    #[serde(default = "d_mask_patch")]
    pub mask_patch: usize,
    /// How several task losses are combined.
    #[serde(default)]
    pub weighting: AuxWeighting,
    /// How the action and auxiliary gradients are combined on the shared encoders.
    #[serde(default)]
    pub gradients: GradientRule,
    /// First-stage width of the map decoders (the seed: 512; halved at each stage).
    #[serde(default = "d_dec_channels")]
    pub decoder_channels: usize,
    /// Upsampling stages of the map decoders; by default as many as take the encoder's grid
    /// to the crop by doublings (the seed's ResNet-18 at 84 x 84: 5; cpu-small at 40 x 40: 3).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub decoder_stages: Option<usize>,
    /// Narrowest decoder stage (the seed: 16).
    #[serde(default = "d_dec_min")]
    pub decoder_min_channels: usize,
    /// GroupNorm after each map-decoder stage (the seed's); `false` for an ablation.
    #[serde(default = "d_true")]
    pub decoder_group_norm: bool,
    /// What the flow decoder reads from the two frames' latents.
    #[serde(default)]
    pub flow_input: FlowInput,
    /// Log the cosine between the action and auxiliary gradients on the encoders every this
    /// many steps (0 = never); costs one extra forward and backward pass each time.
    #[serde(default = "d_interference")]
    pub interference_every: usize,
    /// Write ground truth vs prediction pictures with every checkpoint.
    #[serde(default = "d_true")]
    pub pictures: bool,
}

impl Default for AuxConfig {
    fn default() -> Self {
        Self {
            tasks: Vec::new(),
            weight: d_aux_weight(),
            action_weight: 1.0,
            mask_input: 0.0,
            mask_patch: d_mask_patch(),
            weighting: AuxWeighting::default(),
            gradients: GradientRule::default(),
            decoder_channels: d_dec_channels(),
            decoder_stages: None,
            decoder_min_channels: d_dec_min(),
            decoder_group_norm: true,
            flow_input: FlowInput::default(),
            interference_every: d_interference(),
            pictures: true,
        }
    }
}

fn d_aux_weight() -> f64 {
    0.2
}
fn d_one() -> f64 {
    1.0
}
fn is_one(v: &f64) -> bool {
    *v == 1.0
}
fn is_zero_f64(v: &f64) -> bool {
    *v == 0.0
}
fn d_mask_patch() -> usize {
    8
}
fn d_dec_channels() -> usize {
    512
}
fn d_dec_min() -> usize {
    16
}
fn d_interference() -> usize {
    100
}
fn d_true() -> bool {
    true
}

/// Accept a list of task names, or one string of comma-separated names (optionally in
/// brackets), which is what a bare `--set aux.tasks=[mask,flow]` parses to.
fn tasks_list<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<AuxTask>, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Raw {
        List(Vec<String>),
        One(String),
    }
    let names = match Raw::deserialize(d)? {
        Raw::List(v) => v,
        Raw::One(s) => s
            .trim_matches(|c| c == '[' || c == ']')
            .split(',')
            .map(|t| t.trim().trim_matches('"').to_string())
            .filter(|t| !t.is_empty())
            .collect(),
    };
    let mut tasks = Vec::new();
    for n in names {
        let t: AuxTask = n
            .parse()
            .map_err(|e| serde::de::Error::custom(format!("aux.tasks: {e}")))?;
        if !tasks.contains(&t) {
            tasks.push(t);
        }
    }
    Ok(tasks)
}

/// A whole run.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// Free-form name.
    #[serde(default)]
    pub name: String,
    /// Compute device.
    #[serde(default)]
    pub device: DeviceKind,
    /// Data.
    pub data: DataConfig,
    /// Model.
    pub policy: PolicyConfig,
    /// Training.
    pub train: TrainConfig,
    /// Auxiliary tasks trained with the policy (none by default).
    #[serde(default)]
    pub aux: AuxConfig,
}

/// Configuration presets shipped inside the binary, by name.
pub const PRESETS: &[(&str, &str)] = &[
    ("paper", include_str!("../../../configs/paper.toml")),
    ("cpu-small", include_str!("../../../configs/cpu-small.toml")),
    ("reach", include_str!("../../../configs/reach.toml")),
    (
        "pusht-baseline",
        include_str!("../../../configs/pusht-baseline.toml"),
    ),
    (
        "pusht-image",
        include_str!("../../../configs/pusht-image.toml"),
    ),
    (
        "pusht-mask",
        include_str!("../../../configs/pusht-mask.toml"),
    ),
    (
        "pusht-keypoints",
        include_str!("../../../configs/pusht-keypoints.toml"),
    ),
    (
        "pusht-flow",
        include_str!("../../../configs/pusht-flow.toml"),
    ),
    ("pusht-gpu", include_str!("../../../configs/pusht-gpu.toml")),
    ("pusht-2h", include_str!("../../../configs/pusht-2h.toml")),
    (
        "pickplace-baseline",
        include_str!("../../../configs/pickplace-baseline.toml"),
    ),
    (
        "pickplace-image",
        include_str!("../../../configs/pickplace-image.toml"),
    ),
    (
        "pickplace-mask",
        include_str!("../../../configs/pickplace-mask.toml"),
    ),
    (
        "pickplace-keypoints",
        include_str!("../../../configs/pickplace-keypoints.toml"),
    ),
    (
        "pickplace-flow",
        include_str!("../../../configs/pickplace-flow.toml"),
    ),
    (
        "pusht-bc-mlp",
        include_str!("../../../configs/pusht-bc-mlp.toml"),
    ),
    (
        "pickplace-bc-mlp",
        include_str!("../../../configs/pickplace-bc-mlp.toml"),
    ),
];

/// Parse a TOML value given on the command line; bare words become strings.
fn parse_value(raw: &str) -> toml::Value {
    toml::from_str::<toml::Table>(&format!("v = {raw}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_string()))
}

/// The TOML table of `text` with its `extends` chain merged in (at most 8 levels).
fn resolve_extends(text: &str, origin: &str, depth: usize) -> Result<toml::Table, String> {
    let mut table: toml::Table =
        toml::from_str(text).map_err(|e| format!("config {origin}: {}", one_line(&e)))?;
    let Some(base) = table.remove("extends") else {
        return Ok(table);
    };
    let name = base
        .as_str()
        .ok_or_else(|| format!("config {origin}: 'extends' must be a preset name or a path"))?;
    if depth >= 8 {
        return Err(format!(
            "config {origin}: 'extends' nests more than 8 levels"
        ));
    }
    let (base_text, base_origin) = match PRESETS.iter().find(|(n, _)| *n == name) {
        Some((_, t)) => (t.to_string(), format!("preset '{name}'")),
        None => {
            let dir = Path::new(origin).parent().unwrap_or(Path::new("."));
            let path = dir.join(name);
            let t = read_config_file(&path)
                .map_err(|e| format!("config {origin}: extends {}: {e}", path.display()))?;
            (t, path.display().to_string())
        }
    };
    let mut merged = resolve_extends(&base_text, &base_origin, depth + 1)?;
    merge(&mut merged, table);
    Ok(merged)
}

/// Largest configuration file read (a device or a huge file is refused, not read forever).
const MAX_CONFIG_BYTES: u64 = 1 << 20;

/// The text of a configuration file: a regular file of at most [`MAX_CONFIG_BYTES`].
fn read_config_file(path: &Path) -> Result<String, String> {
    let meta = std::fs::metadata(path).map_err(|e| e.to_string())?;
    if !meta.is_file() {
        return Err("not a regular file".into());
    }
    if meta.len() > MAX_CONFIG_BYTES {
        return Err(format!("{} bytes, more than a configuration", meta.len()));
    }
    std::fs::read_to_string(path).map_err(|e| e.to_string())
}

/// Overlay `top` onto `base`: tables merge key by key, anything else replaces.
fn merge(base: &mut toml::Table, top: toml::Table) {
    for (k, v) in top {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(t)) => merge(b, t),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// Apply `a.b.c=value` overrides to a TOML table.
pub fn apply_overrides(table: &mut toml::Table, overrides: &[String]) -> Result<(), String> {
    for o in overrides {
        let (key, raw) = o
            .split_once('=')
            .ok_or_else(|| format!("override '{o}': expected key=value"))?;
        let parts: Vec<&str> = key.trim().split('.').collect();
        let mut cur = &mut *table;
        for p in &parts[..parts.len() - 1] {
            let entry = cur
                .entry(p.to_string())
                .or_insert_with(|| toml::Value::Table(Default::default()));
            cur = entry
                .as_table_mut()
                .ok_or_else(|| format!("override '{o}': '{p}' is not a table"))?;
        }
        cur.insert(parts[parts.len() - 1].to_string(), parse_value(raw.trim()));
    }
    Ok(())
}

impl RunConfig {
    /// Parse TOML text (from `origin`, for messages) with overrides. A top-level
    /// `extends = "NAME"` (a preset, or a file relative to `origin`'s directory) starts from that
    /// configuration and overrides it table by table.
    pub fn from_toml(text: &str, origin: &str, overrides: &[String]) -> Result<Self, String> {
        let mut table = resolve_extends(text, origin, 0)?;
        apply_overrides(&mut table, overrides)?;
        let cfg: RunConfig = toml::Value::Table(table)
            .try_into()
            .map_err(|e: toml::de::Error| format!("config {origin}: {}", one_line(&e)))?;
        cfg.validate()
            .map_err(|e| format!("config {origin}: {e}"))?;
        Ok(cfg)
    }

    /// Load a file, or a preset by name (`paper`, `cpu-small`, `reach`).
    pub fn load(path_or_preset: &str, overrides: &[String]) -> Result<Self, String> {
        if let Some((_, text)) = PRESETS.iter().find(|(n, _)| *n == path_or_preset) {
            return Self::from_toml(text, &format!("preset '{path_or_preset}'"), overrides);
        }
        let path = Path::new(path_or_preset);
        let text = read_config_file(path).map_err(|e| format!("config {}: {e}", path.display()))?;
        Self::from_toml(&text, &path.display().to_string(), overrides)
    }

    /// Consistency checks serde cannot express.
    pub fn validate(&self) -> Result<(), String> {
        let p = &self.policy;
        let levels = p.unet.down_dims.len();
        if levels == 0 || levels > 8 {
            return Err(format!(
                "policy.unet.down_dims has {levels} levels; 1 to 8 are supported"
            ));
        }
        let div = 1usize << (levels - 1);
        if !p.horizon.is_multiple_of(div) {
            return Err(format!(
                "policy.horizon = {} must be divisible by {div} for {levels} U-Net levels",
                p.horizon
            ));
        }
        if p.n_obs_steps == 0
            || p.n_action_steps == 0
            || p.n_obs_steps.saturating_add(p.n_action_steps) - 1 > p.horizon
        {
            return Err(
                "policy: need 1 <= n_obs_steps, 1 <= n_action_steps and n_obs_steps + n_action_steps - 1 <= horizon"
                    .into(),
            );
        }
        if p.unet.n_groups == 0
            || p.unet
                .down_dims
                .iter()
                .any(|d| *d == 0 || d % p.unet.n_groups != 0)
        {
            return Err(
                "policy.unet: every down_dims entry must be a positive multiple of n_groups".into(),
            );
        }
        if self.data.cameras.is_empty() {
            return Err("data.cameras must name at least one image array".into());
        }
        p.encoder.validate(self.data.cameras.len())?;
        let s = p.inference.steps();
        if s == 0 || s > p.noise.num_train_timesteps {
            return Err(format!(
                "policy.inference.steps = {s} must be in 1..={}",
                p.noise.num_train_timesteps
            ));
        }
        if self.data.val_last > 0 && self.data.val_ratio > 0.0 {
            return Err(format!(
                "data.val_last = {} and data.val_ratio = {}: hold out one way (set data.val_ratio = 0)",
                self.data.val_last, self.data.val_ratio
            ));
        }
        let a = &self.aux;
        if !a.weight.is_finite() || a.weight < 0.0 {
            return Err(format!("aux.weight = {} must be finite and >= 0", a.weight));
        }
        if let Some(t) = a.tasks.iter().find(|t| p.n_obs_steps < t.min_obs_steps()) {
            return Err(format!(
                "aux.tasks: {t} needs policy.n_obs_steps >= {} (it reads that many observations per window)",
                t.min_obs_steps()
            ));
        }
        if !a.tasks.is_empty()
            && (a.decoder_stages == Some(0)
                || a.decoder_min_channels == 0
                || a.decoder_channels < a.decoder_min_channels)
        {
            return Err("aux: decoder_stages and decoder_min_channels must be positive and decoder_channels >= decoder_min_channels".into());
        }
        p.kind.check_config(self)?;
        if !(0.0..1.0).contains(&a.mask_input) || a.mask_patch == 0 {
            return Err(format!(
                "aux.mask_input = {} must be in [0, 1) and aux.mask_patch ({}) positive",
                a.mask_input, a.mask_patch
            ));
        }
        if !a.action_weight.is_finite() || a.action_weight < 0.0 {
            return Err(format!(
                "aux.action_weight = {} must be finite and >= 0",
                a.action_weight
            ));
        }
        if a.action_weight == 0.0 && (a.tasks.is_empty() || a.gradients == GradientRule::Pcgrad) {
            return Err("aux.action_weight = 0 trains the encoder by the auxiliary tasks alone: give aux.tasks, with aux.gradients = \"sum\"".into());
        }
        if p.encoder.frozen && !a.tasks.is_empty() && a.gradients == GradientRule::Pcgrad {
            return Err("policy.encoder.frozen: PCGrad acts on the encoder's gradients, a frozen one has none; set aux.gradients = \"sum\"".into());
        }
        if self.train.batch_size == 0 || self.train.steps == 0 {
            return Err("train.batch_size and train.steps must be positive".into());
        }
        Ok(())
    }

    /// TOML text of the resolved configuration.
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("config serialises")
    }
}

pub use manirep_data::one_line;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_preset_loads() {
        for (name, _) in PRESETS {
            RunConfig::load(name, &[]).unwrap_or_else(|e| panic!("{name}: {e}"));
        }
        let mask = RunConfig::load("pusht-mask", &[]).unwrap();
        let base = RunConfig::load("cpu-small", &[]).unwrap();
        // The PushT presets are cpu-small with one crop per window, baseline included.
        let pusht_base = RunConfig::load("pusht-baseline", &[]).unwrap();
        assert!(mask.policy.crop_per_window && !base.policy.crop_per_window);
        assert_eq!(mask.policy, pusht_base.policy);
        let per_window = PolicyConfig {
            crop_per_window: true,
            ..base.policy.clone()
        };
        assert_eq!(mask.policy, per_window);
        assert_eq!(mask.aux.tasks, vec![AuxTask::Mask]);
        assert_eq!(mask.name, "pusht-mask");
    }

    #[test]
    fn extends_merges_tables_and_names_a_missing_base() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("mine.toml");
        std::fs::write(&path, "extends = \"cpu-small\"\n[train]\nbatch_size = 8\n[aux]\ntasks = [\"flow\", \"mask\"]\n").unwrap();
        let cfg = RunConfig::load(path.to_str().unwrap(), &["aux.weight=0.5".into()]).unwrap();
        assert_eq!(cfg.train.batch_size, 8);
        assert_eq!(
            cfg.train.steps,
            RunConfig::load("cpu-small", &[]).unwrap().train.steps
        );
        assert_eq!(cfg.aux.tasks, vec![AuxTask::Flow, AuxTask::Mask]);
        assert_eq!(cfg.aux.weight, 0.5);
        let child = dir.path().join("child.toml");
        std::fs::write(&child, "extends = \"mine.toml\"\n[aux]\nweight = 0.3\n").unwrap();
        let c = RunConfig::load(child.to_str().unwrap(), &[]).unwrap();
        assert_eq!((c.train.batch_size, c.aux.weight), (8, 0.3));
        std::fs::write(&child, "extends = \"nowhere.toml\"\n").unwrap();
        let e = RunConfig::load(child.to_str().unwrap(), &[]).unwrap_err();
        assert!(e.contains("nowhere.toml"), "{e}");
        let e = RunConfig::load(
            "cpu-small",
            &["aux.tasks=[flow]".into(), "policy.n_obs_steps=1".into()],
        )
        .unwrap_err();
        assert!(e.contains("n_obs_steps"), "{e}");
    }
}
