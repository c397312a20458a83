//! Heads on frozen embeddings (seed 003 §3, Appendix B): behaviour cloning, an MLP
//! [256, 128, 64] from the concatenated scene and goal embeddings to the action (MSE, 10,000
//! steps of 256 frames, Adam at 8e-4), and the linear probes, the same trainer with no hidden
//! layer from the scene embedding to simulator state, scored by validation loss.
//!
//! Inputs are the store's cached embeddings ([`crate::embedding`]), standardised per dimension
//! with the training frames' mean and deviation (encoders' scales differ by orders of
//! magnitude; the standardisation is part of the head, so it applies at evaluation too).
//! Actions are min-max normalised to [-1, 1] like every manirep policy's; probe targets are
//! standardised, so a probe's validation loss is a fraction of its target's variance (1: no
//! better than the mean).

use crate::checkpoint::{self, TensorMap};
use crate::embedding::{embedding_key, read_embeddings};
use crate::optim::{AdamState, OptimConfig, adamw_step};
use anyhow::{Context, Result, bail};
use manirep_data::keys::CameraArray;
use manirep_data::sampler::split_episodes;
use manirep_data::store::{EpisodeStore, Values};
use manirep_nn::burn;
use manirep_nn::burn::module::Module;
use manirep_nn::burn::nn::{Linear, LinearConfig};
use manirep_nn::burn::tensor::activation::relu;
use manirep_nn::{Device, Tensor, TensorData, params};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// A ReLU MLP (no hidden layer: a linear map).
#[derive(Module, Debug)]
pub struct Mlp {
    layers: Vec<Linear>,
}

impl Mlp {
    /// `din` -> `hidden`... -> `dout`.
    pub fn new(din: usize, hidden: &[usize], dout: usize, device: &Device) -> Self {
        let widths: Vec<usize> = std::iter::once(din)
            .chain(hidden.iter().copied())
            .chain(std::iter::once(dout))
            .collect();
        Self {
            layers: widths
                .windows(2)
                .map(|w| LinearConfig::new(w[0], w[1]).init(device))
                .collect(),
        }
    }

    /// (B, din) -> (B, dout).
    pub fn forward(&self, mut x: Tensor<2>) -> Tensor<2> {
        let last = self.layers.len() - 1;
        for (i, l) in self.layers.iter().enumerate() {
            x = l.forward(x);
            if i < last {
                x = relu(x);
            }
        }
        x
    }
}

/// Per-dimension standardisation fitted on training rows.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Standardizer {
    /// Mean per dimension.
    pub mean: Vec<f32>,
    /// Standard deviation per dimension (1 where a dimension is constant).
    pub std: Vec<f32>,
}

impl Standardizer {
    /// Fit on row-major (n, dim) values.
    pub fn fit(values: &[f32], dim: usize) -> Self {
        let n = (values.len() / dim).max(1) as f64;
        let mut mean = vec![0f64; dim];
        let mut sq = vec![0f64; dim];
        for row in values.chunks_exact(dim) {
            for (d, &v) in row.iter().enumerate() {
                mean[d] += v as f64;
                sq[d] += (v as f64) * (v as f64);
            }
        }
        let mean: Vec<f64> = mean.iter().map(|m| m / n).collect();
        let std = sq
            .iter()
            .zip(&mean)
            .map(|(s, m)| {
                let sd = (s / n - m * m).max(0.0).sqrt();
                if sd > 1e-8 { sd as f32 } else { 1.0 }
            })
            .collect();
        Self {
            mean: mean.iter().map(|&m| m as f32).collect(),
            std,
        }
    }

    /// Standardise rows in place.
    pub fn apply(&self, values: &mut [f32]) {
        let dim = self.mean.len();
        for (i, v) in values.iter_mut().enumerate() {
            *v = (*v - self.mean[i % dim]) / self.std[i % dim];
        }
    }

    /// Undo [`Standardizer::apply`].
    pub fn invert(&self, values: &mut [f32]) {
        let dim = self.mean.len();
        for (i, v) in values.iter_mut().enumerate() {
            *v = *v * self.std[i % dim] + self.mean[i % dim];
        }
    }
}

/// How a head trains.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct HeadConfig {
    /// Hidden widths ([256, 128, 64] for BC; none for a linear probe).
    pub hidden: Vec<usize>,
    /// Gradient steps.
    pub steps: usize,
    /// Rows per step.
    pub batch: usize,
    /// Adam's learning rate (constant).
    pub lr: f64,
    /// Initialisation and batch order.
    pub seed: u64,
    /// Validation loss every this many steps (and at the end).
    pub eval_every: usize,
}

impl HeadConfig {
    /// Seed 003's behaviour cloning.
    pub fn bc() -> Self {
        Self {
            hidden: vec![256, 128, 64],
            steps: 10_000,
            batch: 256,
            lr: 8e-4,
            seed: 0,
            eval_every: 1_000,
        }
    }

    /// A linear probe (the same batches and steps as BC).
    pub fn linear_probe() -> Self {
        Self {
            hidden: Vec::new(),
            ..Self::bc()
        }
    }
}

/// Rows of inputs and targets.
#[derive(Clone, Debug, Default)]
pub struct Rows {
    /// (n, din).
    pub x: Vec<f32>,
    /// (n, dout).
    pub y: Vec<f32>,
}

impl Rows {
    fn len(&self, din: usize) -> usize {
        self.x.len() / din
    }
}

/// A point of a head's learning curve.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
pub struct CurvePoint {
    /// Steps done.
    pub step: usize,
    /// Mean training loss since the previous point.
    pub train_loss: f64,
    /// Mean squared error per target value on the validation rows (NaN without any).
    pub val_loss: f64,
}

/// Mean squared error per value of `head` on `rows`.
pub fn mse(head: &Mlp, rows: &Rows, din: usize, dout: usize, device: &Device) -> f64 {
    let n = rows.len(din);
    if n == 0 {
        return f64::NAN;
    }
    let mut total = 0.0f64;
    for start in (0..n).step_by(4096) {
        let end = (start + 4096).min(n);
        let x = Tensor::<2>::from_data(
            TensorData::new(rows.x[start * din..end * din].to_vec(), [end - start, din]),
            device,
        );
        let pred = params::to_vec(&head.forward(x));
        total += pred
            .iter()
            .zip(&rows.y[start * dout..end * dout])
            .map(|(p, t)| ((p - t) as f64).powi(2))
            .sum::<f64>();
    }
    total / (n * dout) as f64
}

/// Plain Adam at a constant `lr` (no weight decay), as the heads and probes on frozen
/// embeddings train.
pub fn adam(lr: f64) -> OptimConfig {
    OptimConfig {
        lr,
        weight_decay: 0.0,
        ..OptimConfig::default()
    }
}

/// Train a head on `train`, tracking the loss on `val`.
pub fn fit(
    train: &Rows,
    val: &Rows,
    [din, dout]: [usize; 2],
    cfg: &HeadConfig,
    device: &Device,
) -> Result<(Mlp, Vec<CurvePoint>)> {
    let n = train.len(din);
    if n == 0 {
        bail!("a head needs training rows");
    }
    // Gradients are recorded on the autodiff view of the device.
    let device = &device.clone().autodiff();
    let mut head = manirep_nn::backend::seeded_module(device, cfg.seed, || {
        Mlp::new(din, &cfg.hidden, dout, device)
    });
    let optim = adam(cfg.lr);
    let mut adam = AdamState::default();
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xB47C);
    let (mut curve, mut running, mut since) = (Vec::new(), 0.0f64, 0usize);
    let batch = cfg.batch.min(n);
    for step in 1..=cfg.steps {
        let idx: Vec<usize> = (0..batch).map(|_| rng.random_range(0..n)).collect();
        let x: Vec<f32> = idx
            .iter()
            .flat_map(|&i| train.x[i * din..(i + 1) * din].iter().copied())
            .collect();
        let y: Vec<f32> = idx
            .iter()
            .flat_map(|&i| train.y[i * dout..(i + 1) * dout].iter().copied())
            .collect();
        let x = Tensor::<2>::from_data(TensorData::new(x, [batch, din]), device);
        let y = Tensor::<2>::from_data(TensorData::new(y, [batch, dout]), device);
        let loss = (head.forward(x) - y).powi_scalar(2).mean();
        let value: f32 = loss.clone().into_scalar();
        if !value.is_finite() {
            bail!("head step {step}: loss is {value}");
        }
        let grads = params::collect_grads(&head, &loss.backward());
        head = adamw_step(head, grads, &mut adam, &optim, cfg.lr).0;
        running += value as f64;
        since += 1;
        if step % cfg.eval_every.max(1) == 0 || step == cfg.steps {
            curve.push(CurvePoint {
                step,
                train_loss: running / since as f64,
                val_loss: mse(&head, val, din, dout, device),
            });
            (running, since) = (0.0, 0);
        }
    }
    Ok((head, curve))
}

/// The frames of a store a head learns from: which cameras' embeddings, with or without the
/// goal frames', by which encoder.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Inputs {
    /// The encoder's identity (its card's `id`).
    pub encoder_id: String,
    /// Cameras whose frame embeddings are concatenated, in order.
    pub cameras: Vec<String>,
    /// Whether each camera's goal-frame embedding follows (seed 003's goal conditioning).
    pub goal: bool,
}

impl Inputs {
    /// The cached arrays read, in concatenation order.
    pub fn keys(&self) -> Vec<String> {
        let mut keys: Vec<String> = self
            .cameras
            .iter()
            .map(|c| CameraArray::Image.key(c))
            .collect();
        if self.goal {
            keys.extend(self.cameras.iter().map(|c| CameraArray::Goal.key(c)));
        }
        keys
    }

    /// Per frame, the concatenated embeddings (frames, width).
    pub fn read(&self, store: &EpisodeStore) -> Result<(Vec<f32>, usize)> {
        let parts: Vec<(Vec<f32>, usize)> = self
            .keys()
            .iter()
            .map(|k| read_embeddings(store, &self.encoder_id, k))
            .collect::<Result<_>>()?;
        let width = parts.iter().map(|p| p.1).sum();
        let n = store.num_frames();
        let mut out = Vec::with_capacity(n * width);
        for f in 0..n {
            for (v, d) in &parts {
                out.extend_from_slice(&v[f * d..(f + 1) * d]);
            }
        }
        Ok((out, width))
    }

    /// Whether the store has every array these inputs need.
    pub fn missing(&self, store: &EpisodeStore) -> Option<String> {
        self.keys()
            .into_iter()
            .map(|k| embedding_key(&self.encoder_id, &k))
            .find(|k| store.key(k).is_none())
    }
}

/// A store's frames split by episode: (train frames, validation frames).
pub fn split_frames(
    store: &EpisodeStore,
    val_ratio: f64,
    seed: u64,
    max_train: Option<usize>,
) -> (Vec<usize>, Vec<usize>) {
    let (train, val) = split_episodes(store.num_episodes(), val_ratio, seed, max_train);
    let frames = |eps: &[usize]| eps.iter().flat_map(|&e| store.episode_range(e)).collect();
    (frames(&train), frames(&val))
}

/// Rows `frames` of (n, width) values.
pub fn pick(values: &[f32], width: usize, frames: &[usize]) -> Vec<f32> {
    frames
        .iter()
        .flat_map(|&f| values[f * width..(f + 1) * width].iter().copied())
        .collect()
}

/// A store's f32 array (frames, width), whatever its stored float type.
pub fn read_f32(store: &EpisodeStore, key: &str) -> Result<(Vec<f32>, usize)> {
    let info = store
        .key(key)
        .with_context(|| format!("store {}: no '{key}'", store.path().display()))?;
    let width: usize = info.shape[1..].iter().product();
    let data = store.read(key, 0..store.num_frames())?;
    let v = match data.values {
        Values::F32(v) => v,
        Values::F64(v) => v.into_iter().map(|x| x as f32).collect(),
        _ => bail!(
            "store {}: '{key}' is not a float array",
            store.path().display()
        ),
    };
    Ok((v, width))
}

/// A head's weights under `head/` in a tensor map.
pub fn head_tensors(head: &Mlp) -> TensorMap {
    let mut t = TensorMap::new();
    checkpoint::add_module(&mut t, "head", head);
    t
}
