//! Diffusion Policy's own checkpoints (github.com/real-stanford/diffusion_policy, the CNN image
//! policy `DiffusionUnetHybridImagePolicy`) as manirep checkpoints.
//!
//! A workspace `.ckpt` is a pickle; tools/convert_diffusion_policy.py turns it into a
//! directory of `config.json` (the resolved Hydra configuration) and `model.safetensors` (the
//! policy's state dict, EMA weights by default). The import reads that directory:
//!
//! * the network: robomimic's `VisualCore` per camera (ResNet-18 with GroupNorm, spatial
//!   softmax, a linear layer; its `ObservationEncoder` applies a ReLU to each camera's
//!   features) is manirep's `resnet18` trunk and `spatial-softmax` head with `keypoint_relu`;
//!   the U-Net is the one LeRobot ported, under Diffusion Policy's original names;
//! * the condition: robomimic concatenates each observation step's inputs in `shape_meta`
//!   order, manirep cameras first, so the FiLM layers' condition rows are permuted;
//! * the normalisation: the state dict's `LinearNormalizer` (`normalizer.params_dict.<key>`:
//!   `scale`, `offset`) gives each low-dim input's and the action's affine map, and each
//!   camera's (Diffusion Policy maps pixels in [0, 1] to [-1, 1]) its standardisation.
//!
//! Names: camera `k` of `shape_meta` is the store key `image_k` unless `ImportOptions::cameras`
//! renames it (`--camera image=top` gives `image_top`, PushT's camera); low-dim inputs keep
//! their keys.

use crate::ImportOptions;
use crate::names::store_key_of_feature;
use crate::policy::{
    Affine, CondOrder, LeConfig, Names, PolicyImportSummary, check_new_dir, check_supported,
    encoder_name, run_config, unet_name, write_checkpoint,
};
use anyhow::{Context, Result, bail};
use manirep_policy::checkpoint::{self, Normalizers, TensorMap};
use manirep_policy::model::Dims;
use serde_json::{Map, Value};
use std::path::Path;

/// The policy class the import reads.
const POLICY: &str = "DiffusionUnetHybridImagePolicy";

/// The inputs of `shape_meta.obs` in its order.
struct Inputs {
    /// (key, kind, width): cameras have width 0 here.
    all: Vec<(String, Kind, usize)>,
    action: usize,
}

#[derive(Clone, Copy, PartialEq)]
enum Kind {
    Camera,
    LowDim,
}

impl Inputs {
    fn keys(&self, kind: Kind) -> Vec<&str> {
        self.all
            .iter()
            .filter(|i| i.1 == kind)
            .map(|i| i.0.as_str())
            .collect()
    }
}

/// Read the converted Diffusion Policy checkpoint in `dir` and write it as a manirep
/// checkpoint under `out/checkpoints/`; nothing is written unless the whole policy converts.
pub fn import_diffusion_policy(
    dir: &Path,
    out: &Path,
    opts: &ImportOptions,
) -> Result<PolicyImportSummary> {
    check_new_dir(out)?;
    let config_path = dir.join("config.json");
    let cfg: Value = serde_json::from_str(
        &std::fs::read_to_string(&config_path)
            .with_context(|| format!("Diffusion Policy checkpoint {}", config_path.display()))?,
    )
    .with_context(|| format!("{}: not JSON", config_path.display()))?;
    let at = Config {
        root: &cfg,
        path: &config_path,
    };
    let le = network(&at)?;
    check_supported(&le, &config_path)?;
    let inputs = inputs(&at)?;

    let weights_path = dir.join("model.safetensors");
    let weights = checkpoint::read_safetensors(&weights_path)?;
    let cameras = inputs.keys(Kind::Camera);
    let low = inputs.keys(Kind::LowDim);
    opts.check_renames(&cameras)?;
    let camera_keys: Vec<String> = cameras.iter().map(|k| opts.camera_key(k)).collect();
    let low_dim: Vec<String> = low.iter().map(|k| store_key_of_feature(k, false)).collect();
    let norm = |key: &str, n: usize| affine(&weights, key, n, &weights_path);
    let standardise = cameras
        .iter()
        .map(|k| match norm(k, 3)?.standardisation() {
            Some(s) => Ok(Some(s)),
            None => bail!(
                "policy {}: camera '{k}' has a normaliser of zero scale",
                weights_path.display()
            ),
        })
        .collect::<Result<Vec<_>>>()?;
    let names = Names {
        run: "diffusion-policy",
        cameras: &camera_keys,
        low_dim: &low_dim,
    };
    let run = run_config(&le, &names, true, &standardise, &config_path)?;

    let dims = Dims {
        cameras: cameras.len(),
        low_dim: inputs.all.iter().map(|i| i.2).sum(),
        action: inputs.action,
    };
    let mut low_norm = Affine::from_scale(Vec::new(), Vec::new());
    for (k, kind, n) in &inputs.all {
        if *kind == Kind::LowDim {
            low_norm = low_norm.concat(norm(k, *n)?);
        }
    }
    let normalizers = Normalizers {
        low_dim: (dims.low_dim > 0).then(|| low_norm.min_max()),
        action: norm("action", inputs.action)?.min_max(),
    };
    let feature = 2 * le.spatial_softmax_num_keypoints;
    let order = cond_order(
        &inputs,
        le.diffusion_step_embed_dim,
        le.n_obs_steps,
        feature,
    );
    let tensors = manirep_tensors(&weights, &cameras, &order, &weights_path)?;
    write_checkpoint(
        out,
        run,
        dims,
        normalizers,
        &tensors,
        "diffusion-policy",
        &weights_path,
    )
}

/// The configuration, with errors that name the file and the key.
struct Config<'a> {
    root: &'a Value,
    path: &'a Path,
}

impl Config<'_> {
    fn get(&self, key: &str) -> Result<&Value> {
        key.split('.')
            .try_fold(self.root, |v, k| v.get(k))
            .with_context(|| format!("{}: no key '{key}'", self.path.display()))
    }

    fn usize(&self, key: &str) -> Result<usize> {
        self.get(key)?
            .as_u64()
            .map(|v| v as usize)
            .with_context(|| format!("{}: '{key}' is not a whole number", self.path.display()))
    }

    fn f64(&self, key: &str) -> Result<f64> {
        self.get(key)?
            .as_f64()
            .with_context(|| format!("{}: '{key}' is not a number", self.path.display()))
    }

    fn bool(&self, key: &str) -> Result<bool> {
        self.get(key)?
            .as_bool()
            .with_context(|| format!("{}: '{key}' is not true or false", self.path.display()))
    }

    fn str(&self, key: &str) -> Result<&str> {
        self.get(key)?
            .as_str()
            .with_context(|| format!("{}: '{key}' is not a string", self.path.display()))
    }

    fn usizes(&self, key: &str) -> Result<Vec<usize>> {
        self.get(key)?
            .as_array()
            .and_then(|a| a.iter().map(|v| v.as_u64().map(|v| v as usize)).collect())
            .with_context(|| {
                format!(
                    "{}: '{key}' is not a list of whole numbers",
                    self.path.display()
                )
            })
    }

    fn refuse(&self, key: &str, why: &str) -> anyhow::Error {
        let value = self.get(key).map_or("absent".into(), |v| v.to_string());
        anyhow::anyhow!(
            "policy {}: {key} = {value} is not supported ({why})",
            self.path.display()
        )
    }
}

/// Diffusion Policy's hybrid image policy settings as the fields LeRobot's port names them
/// (the network is the same), after the checks only Diffusion Policy's configuration needs.
fn network(c: &Config) -> Result<LeConfig> {
    if !c.str("policy._target_")?.ends_with(POLICY) {
        return Err(c.refuse(
            "policy._target_",
            "the CNN image policy, DiffusionUnetHybridImagePolicy, imports",
        ));
    }
    if !c.bool("policy.obs_as_global_cond")? {
        return Err(c.refuse(
            "policy.obs_as_global_cond",
            "manirep conditions the U-Net globally",
        ));
    }
    if !c.bool("policy.obs_encoder_group_norm")? {
        return Err(c.refuse(
            "policy.obs_encoder_group_norm",
            "manirep's ResNet-18 has GroupNorm",
        ));
    }
    if !c.bool("policy.cond_predict_scale")? {
        return Err(c.refuse(
            "policy.cond_predict_scale",
            "manirep's FiLM modulates scale and bias",
        ));
    }
    let scheduler = c.str("policy.noise_scheduler._target_")?;
    let kind = match scheduler.rsplit('.').next() {
        Some("DDPMScheduler") => "DDPM",
        Some("DDIMScheduler") => "DDIM",
        _ => {
            return Err(c.refuse(
                "policy.noise_scheduler._target_",
                "DDPMScheduler or DDIMScheduler",
            ));
        }
    };
    let variance = c
        .get("policy.noise_scheduler.variance_type")
        .ok()
        .and_then(Value::as_str);
    if kind == "DDPM" && variance.is_some_and(|v| v != "fixed_small") {
        return Err(c.refuse(
            "policy.noise_scheduler.variance_type",
            "manirep's DDPM step is fixed_small",
        ));
    }
    let ddim = |k: &str| c.get(&format!("policy.noise_scheduler.{k}")).ok();
    if kind == "DDIM" && ddim("set_alpha_to_one").is_some_and(|v| v != &Value::Bool(true)) {
        return Err(c.refuse(
            "policy.noise_scheduler.set_alpha_to_one",
            "manirep's DDIM sets the final alpha to one",
        ));
    }
    if kind == "DDIM" && ddim("steps_offset").is_some_and(|v| v.as_u64() != Some(0)) {
        return Err(c.refuse(
            "policy.noise_scheduler.steps_offset",
            "manirep's DDIM has no step offset",
        ));
    }
    let crop = match c.get("policy.crop_shape")? {
        Value::Null => None,
        _ => match c.usizes("policy.crop_shape")?.as_slice() {
            [h, w] => Some([*h, *w]),
            _ => return Err(c.refuse("policy.crop_shape", "[height, width] or null")),
        },
    };
    let opt = |k: &str, default: f64| c.f64(&format!("optimizer.{k}")).unwrap_or(default);
    let betas = c.get("optimizer.betas").ok().and_then(Value::as_array);
    let beta = |i: usize, d: f64| {
        betas
            .and_then(|b| b.get(i))
            .and_then(Value::as_f64)
            .unwrap_or(d)
    };
    let ns = |k: &str| format!("policy.noise_scheduler.{k}");
    Ok(LeConfig {
        kind: "diffusion".into(),
        n_obs_steps: c.usize("n_obs_steps")?,
        horizon: c.usize("horizon")?,
        n_action_steps: c.usize("policy.n_action_steps")?,
        input_features: Map::new(),
        output_features: Map::new(),
        vision_backbone: "resnet18".into(),
        resize_shape: None,
        crop_shape: crop,
        use_group_norm: true,
        spatial_softmax_num_keypoints: 32,
        use_separate_rgb_encoder_per_camera: true,
        down_dims: c.usizes("policy.down_dims")?,
        kernel_size: c.usize("policy.kernel_size")?,
        n_groups: c.usize("policy.n_groups")?,
        diffusion_step_embed_dim: c.usize("policy.diffusion_step_embed_dim")?,
        use_film_scale_modulation: true,
        noise_scheduler_type: kind.into(),
        num_train_timesteps: c.usize(&ns("num_train_timesteps"))?,
        beta_schedule: c.str(&ns("beta_schedule"))?.into(),
        beta_start: c.f64(&ns("beta_start"))?,
        beta_end: c.f64(&ns("beta_end"))?,
        prediction_type: c.str(&ns("prediction_type"))?.into(),
        clip_sample: c.bool(&ns("clip_sample"))?,
        clip_sample_range: c.f64(&ns("clip_sample_range")).unwrap_or(1.0),
        num_inference_steps: c.usize("policy.num_inference_steps").ok(),
        optimizer_lr: opt("lr", 1e-4),
        optimizer_betas: [beta(0, 0.95), beta(1, 0.999)],
        optimizer_eps: opt("eps", 1e-8),
        optimizer_weight_decay: opt("weight_decay", 1e-6),
        scheduler_warmup_steps: c.usize("training.lr_warmup_steps").unwrap_or(500),
    })
}

/// `shape_meta`'s observation keys in order and the action's width.
fn inputs(c: &Config) -> Result<Inputs> {
    let obs = c
        .get("shape_meta.obs")?
        .as_object()
        .with_context(|| format!("{}: 'shape_meta.obs' is not a mapping", c.path.display()))?;
    let mut all = Vec::new();
    for key in obs.keys() {
        let at = format!("shape_meta.obs.{key}");
        let shape = c.usizes(&format!("{at}.shape"))?;
        let kind = c
            .get(&format!("{at}.type"))
            .ok()
            .and_then(Value::as_str)
            .unwrap_or("low_dim");
        match (kind, shape.as_slice()) {
            ("rgb", [3, _, _]) => all.push((key.clone(), Kind::Camera, 0)),
            ("low_dim", [n]) if *n > 0 => all.push((key.clone(), Kind::LowDim, *n)),
            _ => return Err(c.refuse(&at, "rgb of shape (3, h, w) or low_dim of shape (n,)")),
        }
    }
    if !all.iter().any(|i| i.1 == Kind::Camera) {
        return Err(c.refuse("shape_meta.obs", "manirep's Diffusion Policy reads images"));
    }
    let action = match c.usizes("shape_meta.action.shape")?.as_slice() {
        [n] if *n > 0 => *n,
        _ => return Err(c.refuse("shape_meta.action.shape", "(n,)")),
    };
    Ok(Inputs { all, action })
}

/// The condition's order: robomimic's is `shape_meta`'s (each camera `feature` wide),
/// manirep's cameras then low-dim inputs, each in that order.
fn cond_order(inputs: &Inputs, step: usize, frames: usize, feature: usize) -> CondOrder {
    let images = feature * inputs.keys(Kind::Camera).len();
    let (mut cam, mut low) = (0, images);
    let segments = inputs
        .all
        .iter()
        .map(|(_, kind, n)| match kind {
            Kind::Camera => {
                cam += feature;
                (cam - feature, feature)
            }
            Kind::LowDim => {
                low += n;
                (low - n, *n)
            }
        })
        .collect();
    CondOrder {
        step,
        frames,
        segments,
    }
}

/// The normaliser of `key` (`normalizer.params_dict.<key>.scale` / `offset`, broadcast to `n`
/// values where stored as one).
fn affine(weights: &TensorMap, key: &str, n: usize, path: &Path) -> Result<Affine> {
    let get = |p: &str| -> Result<Vec<f32>> {
        let name = format!("normalizer.params_dict.{key}.{p}");
        match weights.get(&name) {
            Some((_, v)) if v.iter().all(|x| x.is_finite()) && (v.len() == n || v.len() == 1) => {
                Ok(if v.len() == n {
                    v.clone()
                } else {
                    vec![v[0]; n]
                })
            }
            Some((shape, _)) => bail!(
                "policy {}: '{name}' has shape {shape:?} or non-finite values, not {n} finite values",
                path.display()
            ),
            None => bail!("policy {}: no normaliser tensor '{name}'", path.display()),
        }
    };
    Ok(Affine::from_scale(get("scale")?, get("offset")?))
}

/// Diffusion Policy's tensors under manirep's `ema/` names and layouts.
fn manirep_tensors(
    weights: &TensorMap,
    cameras: &[&str],
    order: &CondOrder,
    origin: &Path,
) -> Result<TensorMap> {
    let mut out = TensorMap::new();
    for (name, (shape, values)) in weights {
        let unexpected =
            || anyhow::anyhow!("policy {}: unexpected tensor '{name}'", origin.display());
        if name.starts_with("normalizer.") {
            continue; // read as the normalisers
        }
        let (path, layout) = if let Some(enc) = name.strip_prefix("obs_encoder.obs_nets.") {
            let (c, rest) = cameras
                .iter()
                .enumerate()
                .find_map(|(c, k)| Some((c, enc.strip_prefix(k)?.strip_prefix('.')?)))
                .ok_or_else(unexpected)?;
            let lerobot = match rest.split_once('.') {
                Some(("nets", r)) => match r.split_once('.') {
                    Some(("0", r)) => r.strip_prefix("nets.").map(|r| format!("backbone.{r}")),
                    Some(("1", "temperature")) => {
                        if values != &[1.0] {
                            bail!(
                                "policy {}: '{name}' is {values:?}; manirep's spatial softmax has temperature 1",
                                origin.display()
                            );
                        }
                        continue;
                    }
                    Some(("1", "pos_x" | "pos_y")) => continue, // rebuilt by manirep
                    Some(("1", r)) => r.strip_prefix("nets.").map(|p| format!("pool.nets.{p}")),
                    Some(("3", p)) => Some(format!("out.{p}")),
                    _ => None,
                },
                _ => None,
            }
            .ok_or_else(unexpected)?;
            let (here, layout) = encoder_name(&lerobot).ok_or_else(unexpected)?;
            (format!("ema/obs_encoder.cameras.{c}.{here}"), layout)
        } else if let Some(unet) = name.strip_prefix("model.") {
            let (here, layout) = unet_name(&lerobot_unet_name(unet)).ok_or_else(unexpected)?;
            (format!("ema/unet.{here}"), layout)
        } else if name == "mask_generator._dummy_variable" {
            continue;
        } else {
            return Err(unexpected());
        };
        out.insert(path, order.convert(layout, shape, values, origin, name)?);
    }
    Ok(out)
}

/// Diffusion Policy's U-Net names as LeRobot's port has them: a residual block's
/// `blocks.0` / `blocks.1` are `conv1` / `conv2`, and the down- and upsampling convolutions
/// are not wrapped (`down_modules.<i>.2.conv.weight` is `down_modules.<i>.2.weight`).
fn lerobot_unet_name(name: &str) -> String {
    let parts: Vec<&str> = name.split('.').collect();
    let mut out: Vec<&str> = Vec::with_capacity(parts.len());
    let mut i = 0;
    while i < parts.len() {
        match (parts[i], parts.get(i + 1)) {
            ("blocks", Some(&"0")) => {
                out.push("conv1");
                i += 2;
            }
            ("blocks", Some(&"1")) => {
                out.push("conv2");
                i += 2;
            }
            ("2", Some(&"conv")) if i == 2 && matches!(parts[0], "down_modules" | "up_modules") => {
                out.push("2");
                i += 2;
            }
            (p, _) => {
                out.push(p);
                i += 1;
            }
        }
    }
    out.join(".")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unet_names_are_lerobots() {
        assert_eq!(
            lerobot_unet_name("down_modules.1.0.blocks.1.block.0.weight"),
            "down_modules.1.0.conv2.block.0.weight"
        );
        assert_eq!(
            lerobot_unet_name("up_modules.0.2.conv.bias"),
            "up_modules.0.2.bias"
        );
        assert_eq!(
            lerobot_unet_name("mid_modules.0.blocks.0.block.1.weight"),
            "mid_modules.0.conv1.block.1.weight"
        );
        assert_eq!(
            lerobot_unet_name("final_conv.1.weight"),
            "final_conv.1.weight"
        );
    }

    #[test]
    fn the_condition_moves_low_dim_inputs_behind_the_cameras() {
        // shape_meta order (agent_pos 3, top, eef 2, wrist), cameras 4 wide.
        let inputs = Inputs {
            all: vec![
                ("agent_pos".into(), Kind::LowDim, 3),
                ("top".into(), Kind::Camera, 0),
                ("eef".into(), Kind::LowDim, 2),
                ("wrist".into(), Kind::Camera, 0),
            ],
            action: 2,
        };
        let o = cond_order(&inputs, 1, 1, 4);
        // manirep: step, top 0..4, wrist 4..8, agent_pos 8..11, eef 11..13.
        assert_eq!(o.segments, vec![(8, 3), (0, 4), (11, 2), (4, 4)]);
    }
}
