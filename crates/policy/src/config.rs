//! Run configuration: TOML files with dotted command-line overrides.
//!
//! Every section denies unknown keys, so a typo is an error that names the key instead of a
//! silently ignored setting. A run writes its fully resolved configuration next to its outputs.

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
    /// Fraction of episodes held out for validation.
    #[serde(default = "d_val")]
    pub val_ratio: f64,
    /// Train on only the first k training episodes (sample-efficiency studies).
    #[serde(default)]
    pub max_train_episodes: Option<usize>,
}

fn d_action() -> String {
    "action".into()
}
fn d_val() -> f64 {
    0.02
}

/// The policy's shape.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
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
    /// Per-camera encoder.
    pub encoder: EncoderConfig,
    /// Noise-prediction network.
    pub unet: UnetConfig,
    /// Noise schedule.
    #[serde(default)]
    pub noise: NoiseConfig,
    /// Sampler used at inference.
    #[serde(default = "d_sampler")]
    pub inference: Sampler,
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
}

/// Configuration presets shipped inside the binary, by name.
pub const PRESETS: &[(&str, &str)] = &[
    ("paper", include_str!("../../../configs/paper.toml")),
    ("cpu-small", include_str!("../../../configs/cpu-small.toml")),
    ("reach", include_str!("../../../configs/reach.toml")),
];

/// Parse a TOML value given on the command line; bare words become strings.
fn parse_value(raw: &str) -> toml::Value {
    toml::from_str::<toml::Table>(&format!("v = {raw}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_string()))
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
    /// Parse TOML text (from `origin`, for messages) with overrides.
    pub fn from_toml(text: &str, origin: &str, overrides: &[String]) -> Result<Self, String> {
        let mut table: toml::Table = toml::from_str(text)
            .map_err(|e| format!("config {origin}: {}", one_line(&e.to_string())))?;
        apply_overrides(&mut table, overrides)?;
        let cfg: RunConfig =
            toml::Value::Table(table)
                .try_into()
                .map_err(|e: toml::de::Error| {
                    format!("config {origin}: {}", one_line(&e.to_string()))
                })?;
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
        let text =
            std::fs::read_to_string(path).map_err(|e| format!("config {}: {e}", path.display()))?;
        Self::from_toml(&text, &path.display().to_string(), overrides)
    }

    /// Consistency checks serde cannot express.
    pub fn validate(&self) -> Result<(), String> {
        let p = &self.policy;
        let levels = p.unet.down_dims.len();
        if levels == 0 {
            return Err("policy.unet.down_dims must not be empty".into());
        }
        let div = 1usize << (levels - 1);
        if !p.horizon.is_multiple_of(div) {
            return Err(format!(
                "policy.horizon = {} must be divisible by {div} for {levels} U-Net levels",
                p.horizon
            ));
        }
        if p.n_obs_steps == 0 || p.n_obs_steps + p.n_action_steps - 1 > p.horizon {
            return Err(
                "policy: need 1 <= n_obs_steps and n_obs_steps + n_action_steps - 1 <= horizon"
                    .into(),
            );
        }
        if p.unet.down_dims.iter().any(|d| d % p.unet.n_groups != 0) {
            return Err("policy.unet: every down_dims entry must be divisible by n_groups".into());
        }
        if self.data.cameras.is_empty() {
            return Err("data.cameras must name at least one image array".into());
        }
        let s = p.inference.steps();
        if s == 0 || s > p.noise.num_train_timesteps {
            return Err(format!(
                "policy.inference.steps = {s} must be in 1..={}",
                p.noise.num_train_timesteps
            ));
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

/// Collapse a multi-line parser message to one line.
pub fn one_line(s: &str) -> String {
    s.split_whitespace().collect::<Vec<_>>().join(" ")
}
