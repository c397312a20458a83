//! Inference: a trained policy of any class behind the [`Policy`] trait, with receding-horizon
//! execution (predict an action chunk from To observations, execute Ta of them, predict again).

use crate::checkpoint::{self, Normalizers, Sidecar};
use crate::class::{ClassVisitor, PolicyNet};
use crate::config::RunConfig;
use crate::model::{DiffusionModel, Dims};
use crate::scheduler::Sampler;
use anyhow::{Result, bail};
use manirep_data::Observation;
use manirep_data::keys::camera_name;
use manirep_data::loader::crop_to_planar;
use manirep_nn::{Device, Tensor, TensorData, backend};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// What an evaluator drives: observations in, one action out per step.
pub trait Policy: Send {
    /// Forget the episode (history and queued actions); `seed` fixes its sampling noise.
    fn reset(&mut self, seed: u64);
    /// The action to execute after observing `obs`.
    fn act(&mut self, obs: &Observation) -> Vec<f32>;
    /// Whether the policy is goal-conditioned: the evaluator then serves every observation
    /// with the scenario's goal frames (`Observation::goal`), where the task has them.
    fn wants_goal(&self) -> bool {
        false
    }
}

/// A trained policy of any class, shareable across evaluation threads: observation histories
/// in, the actions to execute out.
pub trait ChunkPolicy: Send + Sync {
    /// The run configuration it was trained with (inference settings as overridden).
    fn config(&self) -> &RunConfig;
    /// Action chunks for a batch of observation histories (each exactly To frames, oldest
    /// first): returns, per history, the Ta actions to execute (unnormalised).
    fn predict(
        &self,
        histories: &[Vec<Observation>],
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Vec<Vec<f32>>>>;
    /// Whether it reads the scenario's goal frames (`Observation::goal`).
    fn wants_goal(&self) -> bool {
        false
    }
}

/// A trained policy network with what inference needs besides its weights.
pub struct LoadedPolicy<M> {
    /// Network weights used for inference (the EMA weights of a checkpoint).
    pub model: M,
    /// Run configuration.
    pub config: RunConfig,
    /// Widths.
    pub dims: Dims,
    /// Normalisers.
    pub normalizers: Normalizers,
    /// Inference device.
    pub device: Device,
}

/// A trained Diffusion Policy.
pub type DiffusionPolicy = LoadedPolicy<DiffusionModel>;

impl<M: PolicyNet> LoadedPolicy<M> {
    /// Load the EMA weights (or the raw weights with `ema = false`) of a checkpoint of class `M`.
    pub fn load(path: &Path, ema: bool, device: &Device) -> Result<Self> {
        let side_path = checkpoint::resolve(path)?;
        let side = checkpoint::read_sidecar(&side_path)?;
        Self::load_sidecar(&side_path, side, ema, device)
    }

    fn load_sidecar(side_path: &Path, side: Sidecar, ema: bool, device: &Device) -> Result<Self> {
        let tensors = checkpoint::read_safetensors(&side_path.with_file_name(&side.tensors))?;
        // The initial values are overwritten by the checkpoint's; any seed does.
        let model = backend::seeded_module(device, 0, || {
            M::build_for_inference(&side.config, side.dims, device)
        });
        let prefix = if ema { "ema" } else { "model" };
        let model = checkpoint::load_module(model, &tensors, prefix, device, side_path)?;
        Ok(Self::from_parts(model, &side, device.clone()))
    }

    /// Assemble from a model and a sidecar.
    pub fn from_parts(model: M, side: &Sidecar, device: Device) -> Self {
        Self {
            model,
            config: side.config.clone(),
            dims: side.dims,
            normalizers: side.normalizers.clone(),
            device,
        }
    }

    /// Use `sampler` at inference instead of the configured one.
    pub fn set_sampler(&mut self, sampler: Sampler) -> Result<()> {
        if !M::SAMPLES {
            bail!(
                "a {} policy has no sampler to set",
                self.config.policy.kind.name()
            );
        }
        self.config.policy.inference = sampler;
        Ok(())
    }

    /// Execute `n` actions of each predicted chunk instead of the configured number.
    pub fn set_action_steps(&mut self, n: usize) -> Result<()> {
        let mut cfg = self.config.clone();
        cfg.policy.n_action_steps = n;
        cfg.validate()
            .map_err(|e| anyhow::anyhow!("{n} action steps: {e}"))?;
        self.config = cfg;
        Ok(())
    }

    /// The histories' images (one (B * To, 3, h, w) tensor per camera, centre-cropped) and
    /// normalised low-dim state (B * To, S).
    pub fn inputs(&self, histories: &[Vec<Observation>]) -> Result<(Vec<Tensor<4>>, Tensor<2>)> {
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
        Ok((images, low))
    }
}

impl<M: PolicyNet> ChunkPolicy for LoadedPolicy<M> {
    fn config(&self) -> &RunConfig {
        &self.config
    }

    fn predict(
        &self,
        histories: &[Vec<Observation>],
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Vec<Vec<f32>>>> {
        let (images, low) = self.inputs(histories)?;
        let (cfg, b, a) = (&self.config, histories.len(), self.dims.action);
        let feats = self.model.features(images, low);
        let chunk = self.model.act(feats, b, cfg, self.dims, rng);
        let len = chunk.dims()[1];
        let mut values = manirep_nn::params::to_vec(&chunk.reshape([b * len * a]));
        self.normalizers.action.unnormalize(&mut values);
        // Execute window positions To - 1 .. To - 1 + Ta of the chunk.
        let first = cfg.policy.n_obs_steps - 1 - M::chunk_start(cfg);
        Ok((0..b)
            .map(|i| {
                (first..first + cfg.policy.n_action_steps)
                    .map(|t| values[(i * len + t) * a..(i * len + t + 1) * a].to_vec())
                    .collect()
            })
            .collect())
    }
}

/// What evaluation may change of a trained policy without retraining it.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Inference {
    /// The sampler, instead of the configured one (classes that sample).
    pub sampler: Option<Sampler>,
    /// Actions executed per predicted chunk (`policy.n_action_steps`), instead of the
    /// configured number: re-planning more or less often.
    pub action_steps: Option<usize>,
}

impl Inference {
    /// The checkpoint's own settings.
    pub const AS_TRAINED: Inference = Inference {
        sampler: None,
        action_steps: None,
    };
}

struct Load<'a> {
    side_path: PathBuf,
    side: Sidecar,
    ema: bool,
    inference: Inference,
    device: &'a Device,
}

impl ClassVisitor for Load<'_> {
    type Output = Result<Arc<dyn ChunkPolicy>>;
    fn visit<M: PolicyNet>(self) -> Self::Output {
        let mut policy =
            LoadedPolicy::<M>::load_sidecar(&self.side_path, self.side, self.ema, self.device)?;
        if let Some(s) = self.inference.sampler {
            policy.set_sampler(s)?;
        }
        if let Some(n) = self.inference.action_steps {
            policy.set_action_steps(n)?;
        }
        Ok(Arc::new(policy))
    }
}

/// Load a checkpoint of any class: its EMA weights (raw with `ema = false`), with the
/// inference settings of `inference` replacing the configured ones where given.
pub fn load_policy(
    path: &Path,
    ema: bool,
    inference: Inference,
    device: &Device,
) -> Result<Arc<dyn ChunkPolicy>> {
    if crate::frozen_policy::is_frozen_policy(path) {
        if inference != Inference::AS_TRAINED {
            bail!(
                "{}: a frozen-encoder policy acts one step at a time and does not sample; --sampler and --action-steps apply to diffusion policies",
                path.display()
            );
        }
        return Ok(Arc::new(crate::frozen_policy::FrozenPolicy::load(
            path, device,
        )?));
    }
    let side_path = checkpoint::resolve(path)?;
    let side = checkpoint::read_sidecar(&side_path)?;
    side.config.policy.kind.visit(Load {
        side_path,
        side,
        ema,
        inference,
        device,
    })
}

/// Receding-horizon execution of a shared [`ChunkPolicy`] for one environment.
pub struct Runner {
    policy: Arc<dyn ChunkPolicy>,
    /// The observation's images the policy reads, in its order (`None`: all, as they come).
    cameras: Option<Vec<usize>>,
    history: VecDeque<Observation>,
    queue: VecDeque<Vec<f32>>,
    rng: ChaCha8Rng,
}

impl Runner {
    /// A runner over `policy`, fed every camera of the observations in their order.
    pub fn new(policy: Arc<dyn ChunkPolicy>) -> Self {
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
    pub fn for_cameras(policy: Arc<dyn ChunkPolicy>, env_cameras: &[String]) -> Result<Self> {
        let keys = &policy.config().data.cameras;
        let found: Option<Vec<usize>> = keys
            .iter()
            .map(|k| {
                let name = camera_name(k);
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
    fn wants_goal(&self) -> bool {
        self.policy.wants_goal()
    }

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
                    goal: idx
                        .iter()
                        .filter_map(|&i| obs.goal.get(i).cloned())
                        .collect(),
                };
                &picked
            }
            None => obs,
        };
        let to = self.policy.config().policy.n_obs_steps;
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
