//! Reconstruction probes (seed 003 §5.2): a decoder of four transposed convolutions
//! ([`ReconDecoder`]) learns to draw the current frame, and the frames 5 and 20 steps later,
//! from a frozen embedding; scored on held-out episodes by pixel MSE, and by the MSE and SSIM
//! of the Sobel edge maps ([`manirep_data::image_metrics`]).
//!
//! Its picture is the seed's Fig. 9: frames, reconstructions, error maps and Sobel edges.
//!
//! The loss is pixel MSE. The seed trains these probes with a VGG perceptual loss as well; that
//! needs VGG-16 weights a user imports, which manirep does not read yet, so scores here are
//! the MSE-trained probe's.

use crate::embedding::read_embeddings;
use crate::frozen::{Standardizer, adam, pick, split_frames};
use crate::optim::{AdamState, adamw_step};
use anyhow::{Result, bail};
use manirep_data::Image;
use manirep_data::image_metrics::edge_scores;
use manirep_data::keys::CameraArray;
use manirep_data::store::{EpisodeStore, Values};
use manirep_nn::backend::seeded_module;
use manirep_nn::decoders::ReconDecoder;
use manirep_nn::{Device, Tensor, TensorData, params};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// How a reconstruction probe trains.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ReconConfig {
    /// Frames ahead it draws (0: the current frame).
    pub offset: usize,
    /// Channels of the projected map (halved by each layer).
    pub channels: usize,
    /// Gradient steps.
    pub steps: usize,
    /// Frames per step.
    pub batch: usize,
    /// Adam's learning rate.
    pub lr: f64,
    /// Held-out frames scored (spread evenly over the validation episodes).
    pub scored: usize,
    /// Initialisation and batch order.
    pub seed: u64,
    /// A VGG-16 encoder directory (`encoder import` of `tools/convert_encoder.py --arch
    /// vgg16`) whose perceptual loss is added to the pixel MSE (seed 003's recipe).
    #[serde(default)]
    pub perceptual: Option<std::path::PathBuf>,
    /// The perceptual term's weight.
    #[serde(default = "one")]
    pub perceptual_weight: f64,
}

fn one() -> f64 {
    1.0
}

impl Default for ReconConfig {
    fn default() -> Self {
        Self {
            offset: 0,
            channels: 128,
            steps: 3_000,
            batch: 64,
            lr: 1e-3,
            scored: 256,
            seed: 0,
            perceptual: None,
            perceptual_weight: one(),
        }
    }
}

/// Mean edge scores over scored frames.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct MeanScores {
    /// Mean pixel MSE.
    pub pixel_mse: f64,
    /// Mean MSE of the Sobel edge maps.
    pub edge_mse: f64,
    /// Mean SSIM of the Sobel edge maps.
    pub edge_ssim: f64,
}

impl MeanScores {
    fn add(&mut self, s: manirep_data::image_metrics::EdgeScores, n: usize) {
        self.pixel_mse += s.pixel_mse / n as f64;
        self.edge_mse += s.edge_mse / n as f64;
        self.edge_ssim += s.edge_ssim / n as f64;
    }
}

/// A reconstruction probe's held-out scores, beside those of the training frames' mean image
/// (what a decoder that ignores the embedding converges to).
#[derive(Clone, Debug, Serialize)]
pub struct ReconScore {
    /// Frames ahead.
    pub offset: usize,
    /// The probe's scores.
    #[serde(flatten)]
    pub probe: MeanScores,
    /// The mean image's scores on the same frames.
    pub mean_image: MeanScores,
    /// The last training loss.
    pub train_loss: f64,
    /// Frames scored.
    pub frames: usize,
}

/// Images (B, 3, H, W) in [0, 1] normalised as ImageNet networks expect.
fn imagenet_normalized(x: Tensor<4>, device: &Device) -> Tensor<4> {
    let p = crate::zoo::Preprocess::imagenet();
    let v = |a: [f32; 3]| Tensor::<4>::from_data(TensorData::new(a.to_vec(), [1, 3, 1, 1]), device);
    (x - v(p.mean)) / v(p.std)
}

/// The frame `offset` steps after each frame, clamped to its episode's last.
fn ahead(store: &EpisodeStore, offset: usize) -> Vec<usize> {
    (0..store.num_episodes())
        .flat_map(|e| {
            let r = store.episode_range(e);
            r.clone().map(move |f| (f + offset).min(r.end - 1))
        })
        .collect()
}

/// Frames `idx` of all frames `px` (N, H, W, 3) as planar (B, 3, H, W) in [0, 1].
fn frames(px: &[u8], idx: &[usize], [h, w]: [usize; 2]) -> Vec<f32> {
    let size = h * w * 3;
    let mut out = Vec::with_capacity(idx.len() * size);
    for &f in idx {
        manirep_data::loader::crop_to_planar(
            &px[f * size..(f + 1) * size],
            w,
            0,
            0,
            h,
            w,
            &mut out,
        );
    }
    out
}

/// The mean of frames `idx` (up to 4,096 of them, evenly spread), planar.
fn mean_frame(px: &[u8], idx: &[usize], hw: [usize; 2]) -> Vec<f32> {
    let n = idx.len().clamp(1, 4096);
    let picked: Vec<usize> = (0..n).map(|i| idx[i * idx.len() / n]).collect();
    let plane = 3 * hw[0] * hw[1];
    let mut sum = vec![0f64; plane];
    for chunk in picked.chunks(256) {
        for (i, v) in frames(px, chunk, hw).into_iter().enumerate() {
            sum[i % plane] += v as f64;
        }
    }
    sum.iter().map(|s| (s / n as f64) as f32).collect()
}

/// Labelled rows of a picture ([`manirep_viz::grid`] draws them).
pub type PictureRows = Vec<(String, Vec<Image>)>;

/// Frames shown in a probe's picture.
const SHOWN: usize = 8;

/// Seed 003's Fig. 9 for the first held-out frames scored: each frame, its reconstruction,
/// the absolute error (x4, gray) and both Sobel edge maps (x2, gray); planar frames.
fn picture_rows(truth: &[f32], pred: &[f32], [h, w]: [usize; 2]) -> PictureRows {
    use crate::objective::picture::{gray as gray_picture, rgb};
    use manirep_data::image_metrics::{gray, sobel};
    let plane = 3 * h * w;
    let n = (truth.len() / plane).min(SHOWN);
    let frame = |v: &[f32], i: usize| v[i * plane..(i + 1) * plane].to_vec();
    let edges = |v: &[f32]| -> Vec<f32> {
        sobel(&gray(v, h, w), h, w)
            .iter()
            .map(|e| (2.0 * e).min(1.0))
            .collect()
    };
    let row = |f: &dyn Fn(usize) -> Image| (0..n).map(f).collect::<Vec<_>>();
    vec![
        ("frame".into(), row(&|i| rgb(&frame(truth, i), h, w, |x| x))),
        (
            "reconstruction".into(),
            row(&|i| rgb(&frame(pred, i), h, w, |x| x)),
        ),
        (
            "error x4".into(),
            row(&|i| {
                let (t, p) = (frame(truth, i), frame(pred, i));
                let err: Vec<f32> = (0..h * w)
                    .map(|k| {
                        (0..3)
                            .map(|c| (t[c * h * w + k] - p[c * h * w + k]).abs())
                            .sum::<f32>()
                            / 3.0
                            * 4.0
                    })
                    .collect();
                gray_picture(&err, h, w)
            }),
        ),
        (
            "edges".into(),
            row(&|i| gray_picture(&edges(&frame(truth, i)), h, w)),
        ),
        (
            "edges (recon.)".into(),
            row(&|i| gray_picture(&edges(&frame(pred, i)), h, w)),
        ),
    ]
}

/// Train and score a reconstruction probe of camera `camera`'s embeddings by `encoder_id`;
/// also the rows of its picture ([`picture_rows`]).
pub fn reconstruction_probe(
    store: &EpisodeStore,
    encoder_id: &str,
    camera: &str,
    val_ratio: f64,
    cfg: &ReconConfig,
    device: &Device,
) -> Result<(ReconScore, PictureRows)> {
    let key = CameraArray::Image.key(camera);
    let info = store
        .key(&key)
        .ok_or_else(|| anyhow::anyhow!("store {}: no '{key}'", store.path().display()))?;
    let hw = [info.shape[1], info.shape[2]];
    let (x, din) = read_embeddings(store, encoder_id, &key)?;
    // Every frame in memory once: probes draw random batches from the whole store.
    let Values::U8(px) = store.read(&key, 0..store.num_frames())?.values else {
        bail!("store {}: '{key}' is not u8 frames", store.path().display());
    };
    let (tf, vf) = split_frames(store, val_ratio, cfg.seed, None);
    if vf.is_empty() {
        bail!(
            "store {}: a probe needs at least two episodes (one held out)",
            store.path().display()
        );
    }
    let std = Standardizer::fit(&pick(&x, din, &tf), din);
    let target = ahead(store, cfg.offset);
    let dev = &device.clone().autodiff();
    let mut decoder = seeded_module(dev, cfg.seed, || {
        ReconDecoder::new(din, cfg.channels, hw, dev)
    });
    let optim = adam(cfg.lr);
    let mut adam = AdamState::default();
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x8EC0);
    let vgg = match &cfg.perceptual {
        Some(dir) => Some(crate::zoo::open_vgg(dir, dev)?),
        None => None,
    };
    let embed = |idx: &[usize], d: &Device| {
        let mut e = pick(&x, din, idx);
        std.apply(&mut e);
        Tensor::<2>::from_data(TensorData::new(e, [idx.len(), din]), d)
    };
    let mut last_loss = f64::NAN;
    for step in 1..=cfg.steps {
        let idx: Vec<usize> = (0..cfg.batch)
            .map(|_| tf[rng.random_range(0..tf.len())])
            .collect();
        let goal: Vec<usize> = idx.iter().map(|&f| target[f]).collect();
        let y = frames(&px, &goal, hw);
        let y = Tensor::<4>::from_data(TensorData::new(y, [idx.len(), 3, hw[0], hw[1]]), dev);
        let pred = decoder.forward(embed(&idx, dev), hw);
        let mut loss = (pred.clone() - y.clone()).powi_scalar(2).mean();
        if let Some(vgg) = &vgg {
            let (pn, yn) = (imagenet_normalized(pred, dev), imagenet_normalized(y, dev));
            loss = loss + vgg.perceptual_loss(pn, yn) * cfg.perceptual_weight;
        }
        let value: f32 = loss.clone().into_scalar();
        if !value.is_finite() {
            bail!("reconstruction probe step {step}: loss is {value}");
        }
        let grads = params::collect_grads(&decoder, &loss.backward());
        decoder = adamw_step(decoder, grads, &mut adam, &optim, cfg.lr).0;
        last_loss = value as f64;
    }
    // Score held-out frames spread evenly over the validation episodes.
    let n = cfg.scored.min(vf.len()).max(1);
    let scored: Vec<usize> = (0..n).map(|i| vf[i * vf.len() / n]).collect();
    let plane = 3 * hw[0] * hw[1];
    let mean = mean_frame(&px, &tf, hw);
    let (mut probe, mut mean_image) = (MeanScores::default(), MeanScores::default());
    let mut rows = Vec::new();
    for chunk in scored.chunks(64) {
        let pred = params::to_vec(&decoder.forward(embed(chunk, dev), hw).clamp(0.0, 1.0));
        let goal: Vec<usize> = chunk.iter().map(|&f| target[f]).collect();
        let truth = frames(&px, &goal, hw);
        for i in 0..chunk.len() {
            let t = &truth[i * plane..(i + 1) * plane];
            let p = &pred[i * plane..(i + 1) * plane];
            probe.add(edge_scores(t, p, hw[0], hw[1]), n);
            mean_image.add(edge_scores(t, &mean, hw[0], hw[1]), n);
        }
        if rows.is_empty() {
            rows = picture_rows(&truth, &pred, hw);
        }
    }
    let score = ReconScore {
        offset: cfg.offset,
        probe,
        mean_image,
        train_loss: last_loss,
        frames: n,
    };
    Ok((score, rows))
}
