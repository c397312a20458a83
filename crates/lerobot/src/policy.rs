//! LeRobot's Diffusion Policy (`lerobot.policies.diffusion`, saved by lerobot >= 0.4) as a
//! manirep checkpoint that `manirep eval` and `policy info` read like their own.
//!
//! A saved LeRobot policy is a directory: `config.json` (the `DiffusionConfig`),
//! `model.safetensors` (the weights), `policy_preprocessor.json` and
//! `policy_postprocessor.json` (processor pipelines whose normaliser steps name a safetensors
//! file of dataset statistics). The import reads all of it:
//!
//! * the network: LeRobot's ResNet-18 with GroupNorm and spatial softmax is manirep's
//!   `resnet18` trunk and `spatial-softmax` head with `keypoint_relu` (LeRobot adds a ReLU after
//!   the head's linear layer); its U-Net is manirep's. One encoder shared by the cameras
//!   becomes one copy per camera.
//! * the condition: LeRobot concatenates each observation step's features as (state, cameras,
//!   environment state), manirep as (cameras, low-dim); the U-Net's FiLM layers read the
//!   condition, so their input rows are permuted to manirep's order.
//! * the normalisation: images standardised per camera (`policy.encoder.standardise`; every
//!   LeRobot mode is an affine map of [0, 1] pixels), state and environment state as
//!   manirep's low-dim normaliser, actions as its action normaliser, with LeRobot's
//!   arithmetic (its `eps` where a range or deviation is zero).
//! * the sampler: DDPM or DDIM with LeRobot's inference steps (the training steps when unset).
//!
//! Names: cameras and state get the store keys the dataset import gives them
//! ([`crate::store_key_of_feature`], `ImportOptions::cameras` to rename a camera), so a
//! policy and its imported dataset agree, and a task whose camera is `top` evaluates a policy
//! whose camera feature was renamed `top`.

use crate::ImportOptions;
use crate::names::store_key_of_feature;
use anyhow::{Context, Result, bail};
use manirep_data::MinMax;
use manirep_nn::Device;
use manirep_nn::vision::Standardise;
use manirep_policy::checkpoint::{self, Normalizers, Sidecar, TensorMap};
use manirep_policy::model::{DiffusionModel, Dims};
use manirep_policy::{RunConfig, config::PolicyConfig};
use serde::Deserialize;
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// What a policy import wrote.
#[derive(Debug)]
pub struct PolicyImportSummary {
    /// The checkpoint's sidecar.
    pub sidecar: PathBuf,
    /// Parameters of the network.
    pub params: usize,
    /// Store keys of the cameras, in LeRobot's order.
    pub cameras: Vec<String>,
    /// Store keys of the low-dim inputs.
    pub low_dim: Vec<String>,
    /// The inference sampler, as configured.
    pub sampler: String,
}

/// The `DiffusionConfig` fields the import reads (the rest are training settings manirep
/// keeps its own defaults for).
#[derive(Deserialize)]
pub(crate) struct LeConfig {
    #[serde(rename = "type")]
    pub(crate) kind: String,
    pub(crate) n_obs_steps: usize,
    pub(crate) horizon: usize,
    pub(crate) n_action_steps: usize,
    pub(crate) input_features: serde_json::Map<String, Value>,
    pub(crate) output_features: serde_json::Map<String, Value>,
    pub(crate) vision_backbone: String,
    #[serde(default)]
    pub(crate) resize_shape: Option<Vec<usize>>,
    pub(crate) crop_shape: Option<[usize; 2]>,
    pub(crate) use_group_norm: bool,
    pub(crate) spatial_softmax_num_keypoints: usize,
    pub(crate) use_separate_rgb_encoder_per_camera: bool,
    pub(crate) down_dims: Vec<usize>,
    pub(crate) kernel_size: usize,
    pub(crate) n_groups: usize,
    pub(crate) diffusion_step_embed_dim: usize,
    pub(crate) use_film_scale_modulation: bool,
    pub(crate) noise_scheduler_type: String,
    pub(crate) num_train_timesteps: usize,
    pub(crate) beta_schedule: String,
    pub(crate) beta_start: f64,
    pub(crate) beta_end: f64,
    pub(crate) prediction_type: String,
    pub(crate) clip_sample: bool,
    pub(crate) clip_sample_range: f64,
    pub(crate) num_inference_steps: Option<usize>,
    pub(crate) optimizer_lr: f64,
    pub(crate) optimizer_betas: [f64; 2],
    pub(crate) optimizer_eps: f64,
    pub(crate) optimizer_weight_decay: f64,
    pub(crate) scheduler_warmup_steps: usize,
}

/// The policy's inputs and output by role, each a LeRobot feature name and its width.
struct Features {
    cameras: Vec<String>,
    state: (String, usize),
    env: Option<(String, usize)>,
    action: (String, usize),
}

/// A feature's normalisation as `x * scale + offset` per dimension, with the values that map
/// to -1 and 1.
pub(crate) struct Affine {
    scale: Vec<f32>,
    offset: Vec<f32>,
    low: Vec<f32>,
    high: Vec<f32>,
}

impl Affine {
    pub(crate) fn from_scale(scale: Vec<f32>, offset: Vec<f32>) -> Self {
        let pre = |y: f32| -> Vec<f32> {
            scale
                .iter()
                .zip(&offset)
                .map(|(s, o)| (y - o) / s)
                .collect()
        };
        let (low, high) = (pre(-1.0), pre(1.0));
        Self {
            scale,
            offset,
            low,
            high,
        }
    }

    pub(crate) fn min_max(self) -> MinMax {
        MinMax {
            min: self.low,
            max: self.high,
            scale: self.scale,
            offset: self.offset,
        }
    }

    /// The map of three channels' [0, 1] pixels as a standardisation (`None` where a channel's
    /// scale is zero).
    pub(crate) fn standardisation(&self) -> Option<Standardise> {
        if self.scale.len() != 3 || self.scale.contains(&0.0) {
            return None;
        }
        let mut s = Standardise {
            mean: [0.0; 3],
            std: [1.0; 3],
        };
        for c in 0..3 {
            s.std[c] = 1.0 / self.scale[c];
            s.mean[c] = -self.offset[c] * s.std[c];
        }
        Some(s)
    }

    pub(crate) fn concat(mut self, other: Affine) -> Affine {
        self.scale.extend(other.scale);
        self.offset.extend(other.offset);
        self.low.extend(other.low);
        self.high.extend(other.high);
        self
    }
}

/// Which way a normaliser runs: inputs are normalised, actions unnormalised.
#[derive(Clone, Copy, PartialEq)]
enum Direction {
    Input,
    Output,
}

/// Read the LeRobot Diffusion Policy saved in `dir` and write it as a manirep checkpoint
/// under `out/checkpoints/`. `out` must not hold anything yet; nothing is written unless the
/// whole policy converts.
pub fn import_policy(dir: &Path, out: &Path, opts: &ImportOptions) -> Result<PolicyImportSummary> {
    check_new_dir(out)?;
    let config_path = dir.join("config.json");
    let cfg: LeConfig = serde_json::from_str(
        &std::fs::read_to_string(&config_path)
            .with_context(|| format!("LeRobot policy {}", config_path.display()))?,
    )
    .with_context(|| {
        format!(
            "LeRobot policy {}: not a policy config",
            config_path.display()
        )
    })?;
    check_supported(&cfg, &config_path)?;
    let features = features(&cfg, &config_path)?;
    let norm = Normalisation::read(dir)?;

    let cameras: Vec<&str> = features.cameras.iter().map(String::as_str).collect();
    opts.check_renames(&cameras)?;
    let camera_keys: Vec<String> = cameras.iter().map(|f| opts.camera_key(f)).collect();
    let mut low_dim = vec![store_key_of_feature(&features.state.0, false)];
    low_dim.extend(
        features
            .env
            .iter()
            .map(|(f, _)| store_key_of_feature(f, false)),
    );
    let standardise = features
        .cameras
        .iter()
        .map(|f| norm.image(f))
        .collect::<Result<Vec<_>>>()?;
    let run = run_config(
        &cfg,
        &Names {
            run: "lerobot-diffusion",
            cameras: &camera_keys,
            low_dim: &low_dim,
        },
        true,
        &standardise,
        &config_path,
    )?;

    let dims = Dims {
        cameras: features.cameras.len(),
        low_dim: features.state.1 + features.env.as_ref().map_or(0, |e| e.1),
        action: features.action.1,
    };
    let mut low = norm.vector(&features.state.0, features.state.1)?;
    if let Some((f, n)) = &features.env {
        low = low.concat(norm.vector(f, *n)?);
    }
    let normalizers = Normalizers {
        low_dim: Some(low.min_max()),
        action: norm
            .output(&features.action.0, features.action.1)?
            .min_max(),
    };

    let weights_path = dir.join("model.safetensors");
    let weights = checkpoint::read_safetensors(&weights_path)?;
    let tensors = manirep_tensors(&weights, &cfg, &features, &weights_path)?;
    write_checkpoint(
        out,
        run,
        dims,
        normalizers,
        &tensors,
        "lerobot",
        &weights_path,
    )
}

/// Refuse an `out` that holds anything.
pub(crate) fn check_new_dir(out: &Path) -> Result<()> {
    if out.exists()
        && std::fs::read_dir(out)
            .with_context(|| format!("{}: not a directory", out.display()))?
            .next()
            .is_some()
    {
        bail!(
            "{}: exists and is not empty; give a new directory",
            out.display()
        );
    }
    Ok(())
}

/// Check that `tensors` (`ema/` names) make up the network `run` describes, and write them as
/// the step-0 checkpoint of `out`, its version marked as imported from `origin`.
pub(crate) fn write_checkpoint(
    out: &Path,
    run: RunConfig,
    dims: Dims,
    normalizers: Normalizers,
    tensors: &TensorMap,
    origin: &str,
    weights_path: &Path,
) -> Result<PolicyImportSummary> {
    let device = Device::flex();
    let model = DiffusionModel::new(&run.policy, dims, &device);
    let params = manirep_nn::params::count(&model);
    checkpoint::load_module(model, tensors, "ema", &device, weights_path)?;
    if tensors.values().map(|(_, v)| v.len()).sum::<usize>() != params {
        bail!(
            "policy {}: its tensors do not make up the network its configuration describes",
            weights_path.display()
        );
    }
    let ckpt_dir = out.join("checkpoints");
    std::fs::create_dir_all(&ckpt_dir).with_context(|| format!("{}", ckpt_dir.display()))?;
    let summary = PolicyImportSummary {
        sidecar: PathBuf::new(),
        params,
        cameras: run.data.cameras.clone(),
        low_dim: run.data.low_dim.clone(),
        sampler: format!("{:?}", run.policy.inference),
    };
    let mut side = Sidecar {
        format: checkpoint::FORMAT,
        manirep_version: format!("{}+{origin}", env!("CARGO_PKG_VERSION")),
        step: 0,
        config: run,
        dims,
        normalizers,
        adam_t: 0,
        tensors: String::new(),
        num_params: params,
        train_episodes: Vec::new(),
        val_episodes: Vec::new(),
    };
    Ok(PolicyImportSummary {
        sidecar: checkpoint::save(&ckpt_dir, &mut side, tensors)?,
        ..summary
    })
}

pub(crate) fn check_supported(cfg: &LeConfig, path: &Path) -> Result<()> {
    let q = |v: &str| format!("{v:?}");
    let refusals = [
        (
            cfg.kind != "diffusion",
            "type",
            q(&cfg.kind),
            "only Diffusion Policy imports",
        ),
        (
            cfg.vision_backbone != "resnet18",
            "vision_backbone",
            q(&cfg.vision_backbone),
            "manirep's policy encoder is ResNet-18",
        ),
        (
            !cfg.use_group_norm,
            "use_group_norm",
            "false".into(),
            "manirep's ResNet-18 has GroupNorm",
        ),
        (
            cfg.resize_shape.is_some(),
            "resize_shape",
            format!("{:?}", cfg.resize_shape),
            "render the task at the policy's input size instead",
        ),
        (
            !cfg.use_film_scale_modulation,
            "use_film_scale_modulation",
            "false".into(),
            "manirep's FiLM modulates scale and bias",
        ),
        (
            cfg.prediction_type != "epsilon",
            "prediction_type",
            q(&cfg.prediction_type),
            "manirep predicts the noise",
        ),
        (
            !matches!(cfg.noise_scheduler_type.as_str(), "DDPM" | "DDIM"),
            "noise_scheduler_type",
            q(&cfg.noise_scheduler_type),
            "DDPM or DDIM",
        ),
        (
            !matches!(cfg.beta_schedule.as_str(), "squaredcos_cap_v2" | "linear"),
            "beta_schedule",
            q(&cfg.beta_schedule),
            "squaredcos_cap_v2 or linear",
        ),
    ];
    match refusals.into_iter().find(|r| r.0) {
        Some((_, key, value, why)) => bail!(
            "policy {}: {key} = {value} is not supported ({why})",
            path.display()
        ),
        None => Ok(()),
    }
}

/// The policy's features by type, cameras in LeRobot's order (the config's).
fn features(cfg: &LeConfig, path: &Path) -> Result<Features> {
    let typed = |map: &serde_json::Map<String, Value>, want: &str| -> Vec<(String, Vec<usize>)> {
        map.iter()
            .filter(|(_, f)| f.get("type").and_then(Value::as_str) == Some(want))
            .map(|(k, f)| {
                let shape = f
                    .get("shape")
                    .and_then(Value::as_array)
                    .map(|a| {
                        a.iter()
                            .filter_map(Value::as_u64)
                            .map(|d| d as usize)
                            .collect()
                    })
                    .unwrap_or_default();
                (k.clone(), shape)
            })
            .collect()
    };
    let vector = |(name, shape): (String, Vec<usize>), what: &str| -> Result<(String, usize)> {
        match shape.as_slice() {
            [n] if *n > 0 => Ok((name, *n)),
            _ => bail!(
                "LeRobot policy {}: {what} feature '{name}' has shape {shape:?}, not (n,)",
                path.display()
            ),
        }
    };
    let one = |map: &serde_json::Map<String, Value>, want: &str, what: &str| {
        let mut all = typed(map, want);
        match all.len() {
            0 => Ok(None),
            1 => vector(all.remove(0), what).map(Some),
            n => bail!(
                "LeRobot policy {}: {n} {want} features; Diffusion Policy reads one",
                path.display()
            ),
        }
    };
    let cameras: Vec<String> = typed(&cfg.input_features, "VISUAL")
        .into_iter()
        .map(|(name, shape)| match shape.as_slice() {
            [3, _, _] => Ok(name),
            _ => bail!(
                "LeRobot policy {}: camera feature '{name}' has shape {shape:?}, not (3, h, w)",
                path.display()
            ),
        })
        .collect::<Result<_>>()?;
    if cameras.is_empty() {
        bail!(
            "LeRobot policy {}: no VISUAL input feature; manirep's Diffusion Policy reads images",
            path.display()
        );
    }
    let state = one(&cfg.input_features, "STATE", "state")?
        .with_context(|| format!("LeRobot policy {}: no STATE input feature", path.display()))?;
    let env = one(&cfg.input_features, "ENV", "environment state")?;
    let action = one(&cfg.output_features, "ACTION", "action")?.with_context(|| {
        format!(
            "LeRobot policy {}: no ACTION output feature",
            path.display()
        )
    })?;
    Ok(Features {
        cameras,
        state,
        env,
        action,
    })
}

/// What an imported run and its inputs are called.
pub(crate) struct Names<'a> {
    pub(crate) run: &'a str,
    pub(crate) cameras: &'a [String],
    pub(crate) low_dim: &'a [String],
}

/// The run configuration of an imported policy: its network (with a ReLU after the encoder
/// head's linear layer when `keypoint_relu`), horizons, crop, noise schedule, sampler and
/// optimiser; manirep's defaults for the rest.
pub(crate) fn run_config(
    cfg: &LeConfig,
    names: &Names,
    keypoint_relu: bool,
    standardise: &[Option<Standardise>],
    path: &Path,
) -> Result<RunConfig> {
    let list = |v: &[String]| {
        v.iter()
            .map(|s| format!("{s:?}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let crop = cfg
        .crop_shape
        .map_or(String::new(), |[h, w]| format!("crop = [{h}, {w}]\n"));
    let sampler = if cfg.noise_scheduler_type == "DDIM" {
        "ddim"
    } else {
        "ddpm"
    };
    let steps = cfg.num_inference_steps.unwrap_or(cfg.num_train_timesteps);
    let kp = cfg.spatial_softmax_num_keypoints;
    let schedule = &cfg.beta_schedule;
    let text = format!(
        r#"name = "{name}"

[data]
cameras = [{cameras}]
low_dim = [{low_dim}]
action = "action"

[policy]
horizon = {horizon}
n_obs_steps = {n_obs}
n_action_steps = {n_act}
{crop}encoder = {{ trunk = "resnet18", pool = "spatial-softmax", out_dim = {out}, keypoints = {kp}, keypoint_relu = {keypoint_relu} }}
unet = {{ down_dims = [{down}], kernel_size = {k}, n_groups = {g}, step_embed_dim = {d} }}
noise = {{ num_train_timesteps = {t}, beta_start = {b0:?}, beta_end = {b1:?}, beta_schedule = "{schedule}", clip_sample = {clip}, clip_range = {range:?} }}
inference = {{ sampler = "{sampler}", steps = {steps} }}

[train]
steps = 200000
optim = {{ lr = {lr:?}, betas = [{be0:?}, {be1:?}], eps = {eps:?}, weight_decay = {wd:?}, warmup_steps = {warm} }}
"#,
        name = names.run,
        cameras = list(names.cameras),
        low_dim = list(names.low_dim),
        horizon = cfg.horizon,
        n_obs = cfg.n_obs_steps,
        n_act = cfg.n_action_steps,
        out = 2 * kp,
        down = cfg
            .down_dims
            .iter()
            .map(|d| d.to_string())
            .collect::<Vec<_>>()
            .join(", "),
        k = cfg.kernel_size,
        g = cfg.n_groups,
        d = cfg.diffusion_step_embed_dim,
        t = cfg.num_train_timesteps,
        b0 = cfg.beta_start,
        b1 = cfg.beta_end,
        clip = cfg.clip_sample,
        range = cfg.clip_sample_range as f32,
        lr = cfg.optimizer_lr,
        be0 = cfg.optimizer_betas[0],
        be1 = cfg.optimizer_betas[1],
        eps = cfg.optimizer_eps,
        wd = cfg.optimizer_weight_decay,
        warm = cfg.scheduler_warmup_steps,
    );
    let mut run = RunConfig::from_toml(&text, &path.display().to_string(), &[])
        .map_err(|e| anyhow::anyhow!("policy {}: {e}", path.display()))?;
    set_standardise(&mut run.policy, standardise);
    run.validate()
        .map_err(|e| anyhow::anyhow!("policy {}: {e}", path.display()))?;
    Ok(run)
}

/// One standardisation per camera, or none when no camera has one; a camera without one
/// gets the identity.
fn set_standardise(policy: &mut PolicyConfig, per_camera: &[Option<Standardise>]) {
    if per_camera.iter().all(Option::is_none) {
        return;
    }
    let identity = Standardise {
        mean: [0.0; 3],
        std: [1.0; 3],
    };
    policy.encoder.standardise = per_camera.iter().map(|s| s.unwrap_or(identity)).collect();
}

/// The normaliser steps of the processor pipelines: each feature's mode and statistics.
struct Normalisation {
    modes: BTreeMap<String, String>,
    types: BTreeMap<String, String>,
    eps: f32,
    inputs: TensorMap,
    outputs: TensorMap,
    origin: PathBuf,
}

impl Normalisation {
    fn read(dir: &Path) -> Result<Self> {
        let (pre_cfg, inputs, origin) =
            normaliser_step(dir, "policy_preprocessor.json", "normalizer_processor")?;
        let (_, outputs, _) =
            normaliser_step(dir, "policy_postprocessor.json", "unnormalizer_processor")?;
        let modes = pre_cfg
            .get("norm_map")
            .and_then(Value::as_object)
            .map(|m| {
                m.iter()
                    .filter_map(|(k, v)| Some((k.clone(), v.as_str()?.to_string())))
                    .collect()
            })
            .unwrap_or_default();
        let types = pre_cfg
            .get("features")
            .and_then(Value::as_object)
            .map(|m| {
                m.iter()
                    .filter_map(|(k, v)| Some((k.clone(), v.get("type")?.as_str()?.to_string())))
                    .collect()
            })
            .unwrap_or_default();
        let eps = pre_cfg.get("eps").and_then(Value::as_f64).unwrap_or(1e-8) as f32;
        Ok(Self {
            modes,
            types,
            eps,
            inputs,
            outputs,
            origin,
        })
    }

    fn mode(&self, feature: &str) -> &str {
        self.types
            .get(feature)
            .and_then(|t| self.modes.get(t))
            .map_or("IDENTITY", String::as_str)
    }

    fn stat<'a>(
        &self,
        stats: &'a TensorMap,
        feature: &str,
        name: &str,
        n: usize,
    ) -> Result<&'a [f32]> {
        let key = format!("{feature}.{name}");
        match stats.get(&key) {
            Some((_, v)) if v.len() == n && v.iter().all(|x| x.is_finite()) => Ok(v),
            Some((shape, _)) => bail!(
                "LeRobot policy {}: statistic '{key}' has shape {shape:?} or non-finite values, not {n} finite values",
                self.origin.display()
            ),
            None => bail!(
                "LeRobot policy {}: no statistic '{key}' for the {} normalisation of '{feature}'",
                self.origin.display(),
                self.mode(feature)
            ),
        }
    }

    /// LeRobot's normalisation of an `n`-wide feature as an affine map.
    fn affine(&self, stats: &TensorMap, feature: &str, n: usize, way: Direction) -> Result<Affine> {
        let eps = self.eps;
        match self.mode(feature) {
            "IDENTITY" => Ok(Affine::from_scale(vec![1.0; n], vec![0.0; n])),
            // 2 (x - min) / (max - min) - 1, the range replaced by eps where it is zero.
            "MIN_MAX" => {
                let min = self.stat(stats, feature, "min", n)?;
                let max = self.stat(stats, feature, "max", n)?;
                let mut a = Affine::from_scale(Vec::new(), Vec::new());
                for (&lo, &hi) in min.iter().zip(max) {
                    let d = if hi - lo == 0.0 { eps } else { hi - lo };
                    if hi == lo && way == Direction::Input {
                        // LeRobot maps the one value seen to -1; as x * 2 / eps + offset in
                        // f32 the terms cancel catastrophically, so the map is the constant.
                        a.scale.push(0.0);
                        a.offset.push(-1.0);
                    } else {
                        a.scale.push(2.0 / d);
                        a.offset.push(-2.0 * lo / d - 1.0);
                    }
                    a.low.push(lo);
                    a.high.push(hi);
                }
                Ok(a)
            }
            // (x - mean) / (std + eps).
            "MEAN_STD" => {
                let mean = self.stat(stats, feature, "mean", n)?;
                let std = self.stat(stats, feature, "std", n)?;
                Ok(Affine::from_scale(
                    std.iter().map(|s| 1.0 / (s + eps)).collect(),
                    mean.iter().zip(std).map(|(m, s)| -m / (s + eps)).collect(),
                ))
            }
            other => bail!(
                "LeRobot policy {}: normalisation mode {other:?} of '{feature}' is not supported (IDENTITY, MIN_MAX, MEAN_STD)",
                self.origin.display()
            ),
        }
    }

    fn vector(&self, feature: &str, n: usize) -> Result<Affine> {
        self.affine(&self.inputs, feature, n, Direction::Input)
    }

    fn output(&self, feature: &str, n: usize) -> Result<Affine> {
        self.affine(&self.outputs, feature, n, Direction::Output)
    }

    /// A camera's normalisation (per channel, statistics of shape (3, 1, 1)) as a
    /// standardisation of [0, 1] pixels; `None` for the identity.
    fn image(&self, feature: &str) -> Result<Option<Standardise>> {
        if self.mode(feature) == "IDENTITY" {
            return Ok(None);
        }
        let a = self.affine(&self.inputs, feature, 3, Direction::Input)?;
        match a.standardisation() {
            Some(s) => Ok(Some(s)),
            None => bail!(
                "LeRobot policy {}: camera '{feature}' has a channel of zero range",
                self.origin.display()
            ),
        }
    }
}

/// The config and statistics of the step `registry` of the pipeline file `name` in `dir`.
fn normaliser_step(
    dir: &Path,
    name: &str,
    registry: &str,
) -> Result<(serde_json::Map<String, Value>, TensorMap, PathBuf)> {
    let path = dir.join(name);
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "LeRobot policy {}: a policy saved by lerobot < 0.4 keeps its statistics in model.safetensors; \
             convert it with lerobot's lerobot/processor/migrate_policy_normalization.py first",
            path.display()
        )
    })?;
    let pipeline: Value = serde_json::from_str(&text)
        .with_context(|| format!("LeRobot policy {}: not JSON", path.display()))?;
    let step = pipeline
        .get("steps")
        .and_then(Value::as_array)
        .and_then(|steps| {
            steps
                .iter()
                .find(|s| s.get("registry_name").and_then(Value::as_str) == Some(registry))
        })
        .with_context(|| format!("LeRobot policy {}: no '{registry}' step", path.display()))?;
    let config = step
        .get("config")
        .and_then(Value::as_object)
        .cloned()
        .unwrap_or_default();
    let file = step
        .get("state_file")
        .and_then(Value::as_str)
        .with_context(|| {
            format!(
                "LeRobot policy {}: the '{registry}' step has no state_file (statistics)",
                path.display()
            )
        })?;
    let stats_path = dir.join(file);
    let stats = checkpoint::read_safetensors(&stats_path)?;
    Ok((config, stats, stats_path))
}

/// LeRobot's tensors under manirep's `ema/` names and layouts.
fn manirep_tensors(
    weights: &TensorMap,
    cfg: &LeConfig,
    features: &Features,
    origin: &Path,
) -> Result<TensorMap> {
    let cameras = features.cameras.len();
    let order = CondOrder::lerobot(
        cfg.diffusion_step_embed_dim,
        cfg.n_obs_steps,
        features.state.1,
        cameras * 2 * cfg.spatial_softmax_num_keypoints,
        features.env.as_ref().map_or(0, |e| e.1),
    );
    let mut out = TensorMap::new();
    for (name, (shape, values)) in weights {
        let unexpected = || {
            anyhow::anyhow!(
                "LeRobot policy {}: unexpected tensor '{name}'",
                origin.display()
            )
        };
        let rest = name.strip_prefix("diffusion.").ok_or_else(unexpected)?;
        if rest.ends_with("pool.pos_grid") {
            continue; // the spatial softmax's coordinate buffer, rebuilt by manirep
        }
        // The manirep paths the tensor goes to (one per camera for a shared encoder).
        let (paths, layout) = if let Some(enc) = rest.strip_prefix("rgb_encoder.") {
            let (cams, path) = match (cfg.use_separate_rgb_encoder_per_camera, enc.split_once('.'))
            {
                (true, Some((cam, path))) => {
                    (vec![cam.parse::<usize>().map_err(|_| unexpected())?], path)
                }
                _ => ((0..cameras).collect(), enc),
            };
            let (here, layout) = encoder_name(path).ok_or_else(unexpected)?;
            let paths = cams
                .iter()
                .map(|c| format!("ema/obs_encoder.cameras.{c}.{here}"))
                .collect();
            (paths, layout)
        } else {
            let unet = rest.strip_prefix("unet.").ok_or_else(unexpected)?;
            let (here, layout) = unet_name(unet).ok_or_else(unexpected)?;
            (vec![format!("ema/unet.{here}")], layout)
        };
        let t = order.convert(layout, shape, values, origin, name)?;
        for path in paths {
            out.insert(path, t.clone());
        }
    }
    Ok(out)
}

/// How an imported tensor becomes manirep's.
pub(crate) enum Layout {
    Same,
    /// A Linear weight: PyTorch's (out, in) to manirep's (in, out).
    Linear,
    /// A FiLM Linear weight: transposed, and its condition rows in manirep's order.
    Film,
}

/// GroupNorm's weight and bias are manirep's gamma and beta.
fn norm_param(p: &str) -> Option<&'static str> {
    match p {
        "weight" => Some("gamma"),
        "bias" => Some("beta"),
        _ => None,
    }
}

/// An encoder tensor's manirep path below `obs_encoder.cameras.<c>.` and its layout.
/// LeRobot's backbone is torchvision's ResNet-18 children without the pool and classifier:
/// 0 conv1, 1 bn1 (a GroupNorm), 4-7 layer1-4.
pub(crate) fn encoder_name(path: &str) -> Option<(String, Layout)> {
    let parts: Vec<&str> = path.split('.').collect();
    let t = "trunk.Resnet18";
    let h = "head.SpatialSoftmax";
    Some(match parts.as_slice() {
        ["backbone", "0", "weight"] => (format!("{t}.stem.weight"), Layout::Same),
        ["backbone", "1", p] => (format!("{t}.stem_norm.{}", norm_param(p)?), Layout::Same),
        ["backbone", layer, block, rest @ ..] => {
            let layer: usize = layer.parse().ok()?;
            let block: usize = block.parse().ok()?;
            if !(4..=7).contains(&layer) || block > 1 {
                return None;
            }
            let b = format!("{t}.blocks.{}", 2 * (layer - 4) + block);
            match rest {
                [conv @ ("conv1" | "conv2"), "weight"] => {
                    (format!("{b}.{conv}.weight"), Layout::Same)
                }
                ["bn1", p] => (format!("{b}.norm1.{}", norm_param(p)?), Layout::Same),
                ["bn2", p] => (format!("{b}.norm2.{}", norm_param(p)?), Layout::Same),
                ["downsample", "0", "weight"] => {
                    (format!("{b}.downsample.conv.weight"), Layout::Same)
                }
                ["downsample", "1", p] => (
                    format!("{b}.downsample.norm.{}", norm_param(p)?),
                    Layout::Same,
                ),
                _ => return None,
            }
        }
        ["pool", "nets", p @ ("weight" | "bias")] => {
            (format!("{h}.keypoint_conv.{p}"), Layout::Same)
        }
        ["out", p @ ("weight" | "bias")] => (format!("{h}.linear.{p}"), linear_layout(p)),
        _ => return None,
    })
}

/// A U-Net tensor's manirep path below `unet.` and its layout.
pub(crate) fn unet_name(path: &str) -> Option<(String, Layout)> {
    let parts: Vec<&str> = path.split('.').collect();
    Some(match parts.as_slice() {
        ["diffusion_step_encoder", "1", p] => (format!("step_fc1.{p}"), linear_layout(p)),
        ["diffusion_step_encoder", "3", p] => (format!("step_fc2.{p}"), linear_layout(p)),
        [
            side @ ("down_modules" | "up_modules"),
            level,
            "2",
            p @ ("weight" | "bias"),
        ] => {
            let (here, op) = if *side == "down_modules" {
                ("down", "downsample")
            } else {
                ("up", "upsample")
            };
            (format!("{here}.{level}.{op}.{p}"), Layout::Same)
        }
        [
            side @ ("down_modules" | "up_modules"),
            level,
            res @ ("0" | "1"),
            rest @ ..,
        ] => {
            let here = if *side == "down_modules" {
                "down"
            } else {
                "up"
            };
            let res = if *res == "0" { "res1" } else { "res2" };
            let (inner, layout) = res_block_name(rest)?;
            (format!("{here}.{level}.{res}.{inner}"), layout)
        }
        ["mid_modules", i, rest @ ..] => {
            let (inner, layout) = res_block_name(rest)?;
            (format!("mid.{i}.{inner}"), layout)
        }
        ["final_conv", "0", "block", "0", p] => (format!("final_block.conv.{p}"), Layout::Same),
        ["final_conv", "0", "block", "1", p] => {
            (format!("final_block.norm.{}", norm_param(p)?), Layout::Same)
        }
        ["final_conv", "1", p] => (format!("final_conv.{p}"), Layout::Same),
        _ => return None,
    })
}

fn linear_layout(p: &str) -> Layout {
    if p == "weight" {
        Layout::Linear
    } else {
        Layout::Same
    }
}

/// Inside a conditional residual block: `conv1` / `conv2` (Conv1d, GroupNorm, Mish),
/// `cond_encoder` (Mish, Linear), `residual_conv`.
fn res_block_name(parts: &[&str]) -> Option<(String, Layout)> {
    Some(match parts {
        [conv @ ("conv1" | "conv2"), "block", "0", p] => {
            let block = if *conv == "conv1" { "block1" } else { "block2" };
            (format!("{block}.conv.{p}"), Layout::Same)
        }
        [conv @ ("conv1" | "conv2"), "block", "1", p] => {
            let block = if *conv == "conv1" { "block1" } else { "block2" };
            (format!("{block}.norm.{}", norm_param(p)?), Layout::Same)
        }
        ["cond_encoder", "1", "weight"] => ("film.weight".into(), Layout::Film),
        ["cond_encoder", "1", "bias"] => ("film.bias".into(), Layout::Same),
        ["residual_conv", p] => (format!("residual.{p}"), Layout::Same),
        _ => return None,
    })
}

/// A PyTorch Linear weight (out, in) as manirep's (in, out).
fn transposed(shape: &[usize], values: &[f32]) -> (Vec<usize>, Vec<f32>) {
    let (o, i) = (shape[0], shape[1]);
    let mut t = vec![0.0; values.len()];
    for r in 0..o {
        for c in 0..i {
            t[c * o + r] = values[r * i + c];
        }
    }
    (vec![i, o], t)
}

/// Where each value of manirep's U-Net condition sits in the imported policy's: both start
/// with the diffusion-step embedding, then per observation step the source concatenates its
/// inputs in its own order and manirep cameras first, low-dim state after.
pub(crate) struct CondOrder {
    pub(crate) step: usize,
    pub(crate) frames: usize,
    /// The source's inputs of one observation step in its order: (offset in manirep's
    /// step, width).
    pub(crate) segments: Vec<(usize, usize)>,
}

impl CondOrder {
    /// LeRobot's order: (state, cameras, environment state).
    fn lerobot(step: usize, frames: usize, state: usize, images: usize, env: usize) -> Self {
        Self {
            step,
            frames,
            segments: vec![(images, state), (0, images), (images + state, env)],
        }
    }

    fn per_frame(&self) -> usize {
        self.segments.iter().map(|s| s.1).sum()
    }

    fn width(&self) -> usize {
        self.step + self.frames * self.per_frame()
    }

    fn source_index(&self, r: usize) -> usize {
        if r < self.step {
            return r;
        }
        let per = self.per_frame();
        let (frame, q) = ((r - self.step) / per, (r - self.step) % per);
        let mut src = 0;
        for &(target, width) in &self.segments {
            if (target..target + width).contains(&q) {
                return self.step + frame * per + src + q - target;
            }
            src += width;
        }
        unreachable!("the segments cover manirep's step")
    }

    fn film(
        &self,
        shape: &[usize],
        values: &[f32],
        origin: &Path,
        name: &str,
    ) -> Result<(Vec<usize>, Vec<f32>)> {
        if shape.len() != 2 || shape[1] != self.width() {
            bail!(
                "policy {}: '{name}' has shape {shape:?}; the config's condition is {} wide",
                origin.display(),
                self.width()
            );
        }
        let (o, i) = (shape[0], shape[1]);
        let mut t = vec![0.0; values.len()];
        for r in 0..i {
            let src = self.source_index(r);
            for c in 0..o {
                t[r * o + c] = values[c * i + src];
            }
        }
        Ok((vec![i, o], t))
    }

    /// A source tensor in manirep's layout.
    pub(crate) fn convert(
        &self,
        layout: Layout,
        shape: &[usize],
        values: &[f32],
        origin: &Path,
        name: &str,
    ) -> Result<(Vec<usize>, Vec<f32>)> {
        Ok(match layout {
            Layout::Same => (shape.to_vec(), values.to_vec()),
            Layout::Linear => transposed(shape, values),
            Layout::Film => self.film(shape, values, origin, name)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_condition_permutation_is_a_bijection_that_moves_state_behind_the_cameras() {
        let o = CondOrder::lerobot(2, 2, 2, 3, 1);
        let all: Vec<usize> = (0..o.width()).map(|r| o.source_index(r)).collect();
        let mut sorted = all.clone();
        sorted.sort();
        assert_eq!(sorted, (0..o.width()).collect::<Vec<_>>());
        // manirep's frame 0: cameras 2..5, state 5..7, env 7; LeRobot's: state 2..4, cameras 4..7, env 7.
        assert_eq!(&all[..8], &[0, 1, 4, 5, 6, 2, 3, 7]);
        assert_eq!(&all[8..], &[10, 11, 12, 8, 9, 13]);
    }

    #[test]
    fn names_map_to_manirep_paths() {
        assert_eq!(
            encoder_name("backbone.5.0.downsample.1.weight").unwrap().0,
            "trunk.Resnet18.blocks.2.downsample.norm.gamma"
        );
        assert!(encoder_name("backbone.8.0.conv1.weight").is_none());
        let (p, l) = unet_name("up_modules.1.0.cond_encoder.1.weight").unwrap();
        assert_eq!(p, "up.1.res1.film.weight");
        assert!(matches!(l, Layout::Film));
        assert_eq!(
            unet_name("down_modules.0.2.weight").unwrap().0,
            "down.0.downsample.weight"
        );
        assert!(unet_name("down_modules.0.0.cond_encoder.0.weight").is_none());
    }
}
