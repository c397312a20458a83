//! Inference: a trained Diffusion Policy behind the [`Policy`] trait, with receding-horizon
//! execution (predict Tp actions from To observations, execute Ta of them, predict again).

use crate::checkpoint::{self, Normalizers, Sidecar};
use crate::config::RunConfig;
use crate::model::{DiffusionModel, Dims, sample_actions};
use crate::scheduler::{NoiseSchedule, Sampler};
use anyhow::{Result, bail};
use manirep_data::Observation;
use manirep_data::loader::crop_to_planar;
use manirep_nn::{Device, Tensor, TensorData, backend};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::collections::VecDeque;
use std::path::Path;
use std::sync::Arc;

/// What an evaluator drives: observations in, one action out per step.
pub trait Policy: Send {
    /// Forget the episode (history and queued actions); `seed` fixes its sampling noise.
    fn reset(&mut self, seed: u64);
    /// The action to execute after observing `obs`.
    fn act(&mut self, obs: &Observation) -> Vec<f32>;
}

/// A trained Diffusion Policy, shareable across evaluation threads.
pub struct DiffusionPolicy {
    /// Network weights used for inference (the EMA weights of a checkpoint).
    pub model: DiffusionModel,
    /// Run configuration.
    pub config: RunConfig,
    /// Widths.
    pub dims: Dims,
    /// Normalisers.
    pub normalizers: Normalizers,
    /// Noise schedule.
    pub schedule: NoiseSchedule,
    /// Sampler for action chunks.
    pub sampler: Sampler,
    /// Inference device.
    pub device: Device,
}

impl DiffusionPolicy {
    /// Load the EMA weights (or the raw weights with `ema = false`) of a checkpoint.
    pub fn load(path: &Path, ema: bool, device: &Device) -> Result<Self> {
        let side_path = checkpoint::resolve(path)?;
        let side = checkpoint::read_sidecar(&side_path)?;
        let tensors = checkpoint::read_safetensors(&side_path.with_file_name(&side.tensors))?;
        // The initial values are overwritten by the checkpoint's; any seed does.
        let model = backend::seeded_module(device, 0, || {
            DiffusionModel::new(&side.config.policy, side.dims, device)
        });
        let model = checkpoint::load_module(
            model,
            &tensors,
            if ema { "ema" } else { "model" },
            device,
            &side_path,
        )?;
        Ok(Self::from_parts(model, &side, device.clone()))
    }

    /// Assemble from a model and a sidecar.
    pub fn from_parts(model: DiffusionModel, side: &Sidecar, device: Device) -> Self {
        Self {
            model,
            config: side.config.clone(),
            dims: side.dims,
            normalizers: side.normalizers.clone(),
            schedule: NoiseSchedule::new(side.config.policy.noise.clone()),
            sampler: side.config.policy.inference,
            device,
        }
    }

    /// Action chunks for a batch of observation histories (each exactly To frames, oldest
    /// first): returns, per history, the Ta actions to execute (unnormalised).
    pub fn predict(
        &self,
        histories: &[Vec<Observation>],
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Vec<Vec<f32>>>> {
        let p = &self.config.policy;
        let (b, to) = (histories.len(), p.n_obs_steps);
        let mut cams: Vec<Vec<f32>> = vec![Vec::new(); self.dims.cameras];
        let mut low = Vec::with_capacity(b * to * self.dims.low_dim);
        let mut crop_hw = vec![(0, 0); self.dims.cameras];
        for h in histories {
            if h.len() != to {
                bail!("policy needs {to} observation frames, got {}", h.len());
            }
            for obs in h {
                if obs.images.len() != self.dims.cameras {
                    bail!(
                        "observation has {} images, the policy expects {}",
                        obs.images.len(),
                        self.dims.cameras
                    );
                }
                for (c, img) in obs.images.iter().enumerate() {
                    let (ch, cw) = p
                        .crop
                        .map(|[a, b]| (a, b))
                        .unwrap_or((img.height, img.width));
                    if ch > img.height || cw > img.width {
                        bail!(
                            "camera {c}: image {}x{} is smaller than the crop {ch}x{cw}",
                            img.height,
                            img.width
                        );
                    }
                    crop_hw[c] = (ch, cw);
                    crop_to_planar(
                        &img.data,
                        img.width,
                        (img.height - ch) / 2,
                        (img.width - cw) / 2,
                        ch,
                        cw,
                        &mut cams[c],
                    );
                }
                let mut ld: Vec<f32> = obs
                    .low_dim
                    .iter()
                    .take(self.dims.low_dim)
                    .copied()
                    .collect();
                if ld.len() != self.dims.low_dim {
                    bail!(
                        "observation low-dim has {} values, the policy expects {}",
                        obs.low_dim.len(),
                        self.dims.low_dim
                    );
                }
                if let Some(n) = &self.normalizers.low_dim {
                    n.normalize(&mut ld);
                }
                low.extend(ld);
            }
        }
        let d = &self.device;
        let images = cams
            .into_iter()
            .zip(&crop_hw)
            .map(|(v, &(h, w))| Tensor::<4>::from_data(TensorData::new(v, [b * to, 3, h, w]), d))
            .collect();
        let low = Tensor::<2>::from_data(TensorData::new(low, [b * to, self.dims.low_dim]), d);
        let cond = self.model.condition(images, low, b);
        let x = sample_actions(
            &self.model,
            &self.schedule,
            cond,
            self.sampler,
            p.horizon,
            self.dims.action,
            rng,
        );
        let mut values = manirep_nn::params::to_vec(&x.reshape([b * p.horizon * self.dims.action]));
        self.normalizers.action.unnormalize(&mut values);
        let a = self.dims.action;
        Ok((0..b)
            .map(|i| {
                (to - 1..to - 1 + p.n_action_steps)
                    .map(|t| values[(i * p.horizon + t) * a..(i * p.horizon + t + 1) * a].to_vec())
                    .collect()
            })
            .collect())
    }
}

/// Receding-horizon execution of a shared [`DiffusionPolicy`] for one environment.
pub struct Runner {
    policy: Arc<DiffusionPolicy>,
    /// The observation's images the policy reads, in its order (`None`: all, as they come).
    cameras: Option<Vec<usize>>,
    history: VecDeque<Observation>,
    queue: VecDeque<Vec<f32>>,
    rng: ChaCha8Rng,
}

impl Runner {
    /// A runner over `policy`, fed every camera of the observations in their order.
    pub fn new(policy: Arc<DiffusionPolicy>) -> Self {
        Self {
            policy,
            cameras: None,
            history: VecDeque::new(),
            queue: VecDeque::new(),
            rng: ChaCha8Rng::seed_from_u64(0),
        }
    }

    /// A runner that passes the policy the cameras it was trained on, picked by name from an
    /// environment whose observations hold `env_cameras` in that order (a store key
    /// `image_<name>` or `<name>` names camera `<name>`): a policy trained on the top camera
    /// alone runs in a task that renders two.
    pub fn for_cameras(policy: Arc<DiffusionPolicy>, env_cameras: &[String]) -> Result<Self> {
        let keys = &policy.config.data.cameras;
        let found: Option<Vec<usize>> = keys
            .iter()
            .map(|k| {
                let name = k.strip_prefix("image_").unwrap_or(k);
                env_cameras.iter().position(|c| c == name || c == k)
            })
            .collect();
        let cameras = match found {
            Some(idx) => Some(idx),
            // Keys that do not name the task's cameras (another naming scheme): in order,
            // when there are as many.
            None if keys.len() == env_cameras.len() => None,
            None => bail!(
                "the policy's cameras {keys:?} are not among the task's cameras {env_cameras:?}"
            ),
        };
        Ok(Self {
            cameras,
            ..Self::new(policy)
        })
    }
}

impl Policy for Runner {
    fn reset(&mut self, seed: u64) {
        self.history.clear();
        self.queue.clear();
        self.rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5EED);
    }

    fn act(&mut self, obs: &Observation) -> Vec<f32> {
        let picked;
        let obs = match &self.cameras {
            Some(idx) => {
                picked = Observation {
                    images: idx.iter().map(|&i| obs.images[i].clone()).collect(),
                    low_dim: obs.low_dim.clone(),
                };
                &picked
            }
            None => obs,
        };
        let to = self.policy.config.policy.n_obs_steps;
        // Before To frames exist the first one is repeated, as the sampler's padding does.
        while self.history.len() < to {
            self.history.push_back(obs.clone());
        }
        self.history.push_back(obs.clone());
        while self.history.len() > to {
            self.history.pop_front();
        }
        if self.queue.is_empty() {
            let h: Vec<Observation> = self.history.iter().cloned().collect();
            let chunk = self
                .policy
                .predict(&[h], &mut self.rng)
                .expect("observation matches the policy");
            self.queue
                .extend(chunk.into_iter().next().expect("one history"));
        }
        self.queue.pop_front().expect("chunk has Ta >= 1 actions")
    }
}
