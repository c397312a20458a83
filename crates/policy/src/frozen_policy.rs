//! Policies on a frozen encoder (seed 003): behaviour cloning ([`crate::frozen`]) or
//! reward-free IQL ([`crate::iql`]), trained from a store's cached embeddings, saved as a
//! directory (`frozen_policy.json` + `head.safetensors`, the actor) that names its encoder by
//! zoo directory and identity, and evaluated like any policy: `manirep eval --checkpoint DIR`
//! embeds each observation (and the scenario's goal frames) with that encoder and maps it to
//! the next action.

use crate::checkpoint::{self, write_atomic};
use crate::config::RunConfig;
use crate::frozen::{
    self, CurvePoint, HeadConfig, Inputs, Mlp, Rows, Standardizer, pick, read_f32,
};
use crate::iql::{self, IqlConfig, Transitions};
use crate::runner::ChunkPolicy;
use crate::zoo::{self, Encoder};
use anyhow::{Context, Result, bail};
use manirep_data::keys::{ACTION, CameraArray};
use manirep_data::normalizer::MinMax;
use manirep_data::store::EpisodeStore;
use manirep_data::{Image, Observation};
use manirep_nn::{Device, Tensor, TensorData, params};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// The card of a frozen-encoder policy.
pub const CARD: &str = "frozen_policy.json";
const HEAD: &str = "head.safetensors";

/// How the actor learns from the embeddings.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum Method {
    /// Behaviour cloning.
    Bc(HeadConfig),
    /// Reward-free implicit Q-learning.
    Iql(IqlConfig),
}

impl Method {
    /// Its name in reports.
    pub fn name(&self) -> &'static str {
        match self {
            Method::Bc(_) => "bc",
            Method::Iql(_) => "iql",
        }
    }

    /// The actor's hidden widths.
    fn hidden(&self) -> &[usize] {
        match self {
            Method::Bc(h) => &h.hidden,
            Method::Iql(c) => &c.hidden,
        }
    }

    /// The seed of the split, the initialisation and the batches.
    pub fn seed(&self) -> u64 {
        match self {
            Method::Bc(h) => h.seed,
            Method::Iql(c) => c.seed,
        }
    }
}

/// What `manirep frozen bc` / `frozen iql` was asked to do.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct TrainSpec {
    /// Cameras (default: every camera whose frames the encoder embedded).
    pub cameras: Option<Vec<String>>,
    /// Condition on goal frames (default: when the store has them).
    pub goal: Option<bool>,
    /// Training episodes kept (the sample-efficiency counts), after the validation split.
    pub demos: Option<usize>,
    /// Episodes held out for the validation loss.
    pub val_ratio: f64,
    /// How the actor learns.
    pub method: Method,
}

impl Default for TrainSpec {
    fn default() -> Self {
        Self {
            cameras: None,
            goal: None,
            demos: None,
            val_ratio: 0.1,
            method: Method::Bc(HeadConfig::bc()),
        }
    }
}

/// A trained frozen-encoder policy's card.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Card {
    /// The encoder's directory (a zoo entry).
    pub encoder_dir: PathBuf,
    /// The encoder's name and identity when trained.
    pub encoder_name: String,
    /// What it reads.
    pub inputs: Inputs,
    /// Input standardisation.
    pub input_std: Standardizer,
    /// Action normalisation.
    pub actions: MinMax,
    /// How the actor learned.
    pub method: Method,
    /// The store it trained on.
    pub store: PathBuf,
    /// Training episodes.
    pub train_episodes: usize,
    /// Validation episodes.
    pub val_episodes: usize,
    /// The learning curve (validation loss in normalised action units).
    pub curve: Vec<CurvePoint>,
}

fn cameras_with_embeddings(store: &EpisodeStore, id: &str) -> Vec<String> {
    store
        .keys()
        .into_iter()
        .filter_map(|k| {
            let (kind, cam) = CameraArray::parse(&k.name)?;
            (kind == CameraArray::Image
                && store
                    .key(&crate::embedding::embedding_key(id, &k.name))
                    .is_some())
            .then(|| cam.to_string())
        })
        .collect()
}

/// What a policy of `spec` reads from `store`'s embeddings by encoder `enc`: the cameras asked
/// for (default: every camera it embedded), with goal frames where asked (default: where the
/// store has them); every array must be cached.
fn inputs_for(store: &EpisodeStore, enc: &zoo::Card, spec: &TrainSpec) -> Result<Inputs> {
    let path = store.path().display();
    let cameras = match &spec.cameras {
        Some(c) => c.clone(),
        None => cameras_with_embeddings(store, &enc.id),
    };
    if cameras.is_empty() {
        bail!(
            "store {path}: no embeddings by encoder '{}' (run `manirep encoder embed {path} --encoder {}`)",
            enc.name,
            enc.name
        );
    }
    let has_goals = cameras
        .iter()
        .all(|c| store.key(&CameraArray::Goal.key(c)).is_some());
    let inputs = Inputs {
        encoder_id: enc.id.clone(),
        cameras,
        goal: spec.goal.unwrap_or(has_goals),
    };
    if let Some(key) = inputs.missing(store) {
        bail!(
            "store {path}: no '{key}' (run `manirep encoder embed` with encoder '{}')",
            enc.name
        );
    }
    Ok(inputs)
}

/// Train on the cached embeddings of `store` by the encoder at `encoder_dir`; write the policy
/// to `out` (which must not exist).
pub fn train(
    store_path: &Path,
    encoder_dir: &Path,
    out: &Path,
    spec: &TrainSpec,
    device: &Device,
) -> Result<Card> {
    if out.join(CARD).exists() {
        bail!(
            "{}: a frozen-encoder policy is already there",
            out.display()
        );
    }
    let enc = zoo::read_card(encoder_dir)?;
    let store = EpisodeStore::open(store_path)?;
    let inputs = inputs_for(&store, &enc, spec)?;
    let (x, din) = inputs.read(&store)?;
    let (a, dout) = read_f32(&store, ACTION)?;
    let (train_eps, val_eps) = manirep_data::sampler::split_episodes(
        store.num_episodes(),
        spec.val_ratio,
        spec.method.seed(),
        spec.demos,
    );
    let frames = |eps: &[usize]| -> Vec<usize> {
        eps.iter().flat_map(|&e| store.episode_range(e)).collect()
    };
    let (tf, vf) = (frames(&train_eps), frames(&val_eps));
    let mut train_rows = Rows {
        x: pick(&x, din, &tf),
        y: pick(&a, dout, &tf),
    };
    let mut val_rows = Rows {
        x: pick(&x, din, &vf),
        y: pick(&a, dout, &vf),
    };
    let input_std = Standardizer::fit(&train_rows.x, din);
    let actions = MinMax::fit(&train_rows.y, dout);
    for rows in [&mut train_rows, &mut val_rows] {
        input_std.apply(&mut rows.x);
        actions.normalize(&mut rows.y);
    }
    let (head, curve) = match &spec.method {
        Method::Bc(cfg) => frozen::fit(&train_rows, &val_rows, [din, dout], cfg, device)?,
        Method::Iql(cfg) => {
            let next = transitions(&store, &train_eps, &x, din, &input_std);
            let tr = Transitions {
                rows: train_rows,
                next: next.0,
                done: next.1,
            };
            iql::fit(&tr, &val_rows, [din, dout], cfg, device)?
        }
    };
    let card = Card {
        encoder_dir: std::fs::canonicalize(encoder_dir)
            .unwrap_or_else(|_| encoder_dir.to_path_buf()),
        encoder_name: enc.name,
        inputs,
        input_std,
        actions,
        method: spec.method.clone(),
        store: store_path.to_path_buf(),
        train_episodes: train_eps.len(),
        val_episodes: val_eps.len(),
        curve,
    };
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    write_atomic(
        &out.join(HEAD),
        &checkpoint::to_safetensors(&frozen::head_tensors(&head))?,
    )?;
    // The card last: a directory with a card is a whole policy.
    write_atomic(
        &out.join(CARD),
        serde_json::to_string_pretty(&card)?.as_bytes(),
    )?;
    Ok(card)
}

/// The standardised next state of every frame of `episodes` (in their frame order) and
/// whether it is its episode's last (whose next state is itself).
fn transitions(
    store: &EpisodeStore,
    episodes: &[usize],
    x: &[f32],
    din: usize,
    std: &Standardizer,
) -> (Vec<f32>, Vec<f32>) {
    let (mut next, mut done) = (Vec::new(), Vec::new());
    for &e in episodes {
        let r = store.episode_range(e);
        for f in r.clone() {
            let last = f + 1 == r.end;
            let g = if last { f } else { f + 1 };
            next.extend_from_slice(&x[g * din..(g + 1) * din]);
            done.push(if last { 1.0 } else { 0.0 });
        }
    }
    std.apply(&mut next);
    (next, done)
}

/// Whether `path` is a frozen-encoder BC policy directory.
pub fn is_frozen_policy(path: &Path) -> bool {
    path.join(CARD).is_file()
}

/// A loaded frozen-encoder BC policy.
pub struct FrozenPolicy {
    card: Card,
    config: RunConfig,
    encoder: Encoder,
    head: Mlp,
    device: Device,
    /// Goal embeddings by the goal frame's bytes' hash: a scenario's goal is the same on every
    /// step, so it is encoded once.
    goals: Mutex<HashMap<u64, Vec<f32>>>,
}

impl FrozenPolicy {
    /// Load the policy of directory `dir`.
    pub fn load(dir: &Path, device: &Device) -> Result<Self> {
        let card_path = dir.join(CARD);
        let card: Card = serde_json::from_str(
            &std::fs::read_to_string(&card_path)
                .with_context(|| format!("policy {}", card_path.display()))?,
        )
        .with_context(|| format!("policy card {}", card_path.display()))?;
        let encoder = Encoder::open(&card.encoder_dir, device)?;
        if encoder.card.id != card.inputs.encoder_id {
            bail!(
                "policy {}: its encoder {} now has identity {}, not the {} it was trained with",
                dir.display(),
                card.encoder_dir.display(),
                encoder.card.id,
                card.inputs.encoder_id
            );
        }
        let din = card.input_std.mean.len();
        let tensors = checkpoint::read_safetensors(&dir.join(HEAD))?;
        let head = checkpoint::load_module(
            Mlp::new(din, card.method.hidden(), card.actions.dim(), device),
            &tensors,
            "head",
            device,
            &dir.join(HEAD),
        )?;
        let mut config = RunConfig::load("cpu-small", &[]).map_err(anyhow::Error::msg)?;
        config.name = format!("frozen-{}", card.method.name());
        config.data.cameras = card
            .inputs
            .cameras
            .iter()
            .map(|c| CameraArray::Image.key(c))
            .collect();
        config.policy.n_obs_steps = 1;
        config.policy.n_action_steps = 1;
        config.policy.horizon = 1;
        Ok(Self {
            card,
            config,
            encoder,
            head,
            device: device.clone(),
            goals: Mutex::new(HashMap::new()),
        })
    }

    fn embed(&self, img: &Image) -> Result<Vec<f32>> {
        let (h, w) = (img.height, img.width);
        let mut planar = Vec::with_capacity(3 * h * w);
        manirep_data::loader::crop_to_planar(&img.data, w, 0, 0, h, w, &mut planar);
        self.encoder.embed(&planar, 1, h, w)
    }

    fn goal_embedding(&self, img: &Image) -> Result<Vec<f32>> {
        use std::hash::{Hash, Hasher};
        let mut hasher = std::collections::hash_map::DefaultHasher::new();
        img.data.hash(&mut hasher);
        let key = hasher.finish();
        if let Some(e) = self.goals.lock().expect("goal cache").get(&key) {
            return Ok(e.clone());
        }
        let e = self.embed(img)?;
        self.goals
            .lock()
            .expect("goal cache")
            .insert(key, e.clone());
        Ok(e)
    }

    fn action(&self, obs: &Observation) -> Result<Vec<f32>> {
        let mut x = Vec::new();
        for img in &obs.images {
            x.extend(self.embed(img)?);
        }
        if self.card.inputs.goal {
            if obs.goal.len() != obs.images.len() {
                bail!(
                    "this policy is goal-conditioned, but the observation carries no goal frames (a task without goal images?)"
                );
            }
            for g in &obs.goal {
                x.extend(self.goal_embedding(g)?);
            }
        }
        let din = self.card.input_std.mean.len();
        if x.len() != din {
            bail!(
                "observation embeds to {} values, the policy reads {din}",
                x.len()
            );
        }
        self.card.input_std.apply(&mut x);
        let t = Tensor::<2>::from_data(TensorData::new(x, [1, din]), &self.device);
        let mut a = params::to_vec(&self.head.forward(t));
        self.card.actions.unnormalize(&mut a);
        Ok(a)
    }
}

impl ChunkPolicy for FrozenPolicy {
    fn config(&self) -> &RunConfig {
        &self.config
    }

    fn wants_goal(&self) -> bool {
        self.card.inputs.goal
    }

    fn predict(
        &self,
        histories: &[Vec<Observation>],
        _rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Vec<Vec<f32>>>> {
        histories
            .iter()
            .map(|h| {
                let obs = h.last().context("an empty observation history")?;
                Ok(vec![self.action(obs)?])
            })
            .collect()
    }
}
