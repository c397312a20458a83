//! The representation objectives' decoders (seed 000's auxiliary tasks, seed 003's reconstruction
//! probe) and their losses.
//!
//! * [`MapDecoder`]: a DCGAN-style generator for dense maps (image reconstruction, mask logits,
//!   optical flow). The latent is projected by one linear layer to a `channels x H' x W'` map,
//!   where `H' x W'` is the encoder's output grid, then `stages` blocks of
//!   [x2 upsample, 3x3 conv, GroupNorm, ReLU] double the resolution and halve the width
//!   (512 -> 256 -> 128 -> 64 -> 32 -> 16 in the paper) and a 3x3 conv head gives the task's
//!   channels. Upsampling stops at the target size: a stage whose doubling would pass it
//!   resizes to it instead, so no stage runs above the resolution of the map it predicts
//!   (seed 000's five stages from ResNet-18's 3 x 3 grid at an 84 x 84 crop give 6, 12, 24, 48
//!   and 84 rather than 96 resized down). [`stages_to`] is the stage count that just reaches
//!   a target; with fewer stages a bilinear resize brings the head's output up to it.
//! * [`KeypointDecoder`]: an MLP latent -> 128 -> 64 -> 4 x 2.
//! * [`ReconDecoder`]: seed 003's reconstruction probe, four transposed convolutions.
//! * [`ProjectionHead`] and [`info_nce`]: contrastive objectives' head and loss.
//! * Losses: [`mse`], [`masked_mse`] (keypoints with a validity mask), [`bce_with_logits`]
//!   (the paper's sigmoid + BCE in its stable form) and [`UncertaintyWeights`], learnable
//!   homoscedastic-uncertainty weights over several task losses.
//!
//! One decoder per task and per camera; the trainer owns that bookkeeping.

use crate::conv::Conv2d;
use crate::norm::group_norm_relu;
use crate::profile::{OpShape, linear, note};
use burn::module::{Module, Param};
use burn::nn::conv::{ConvTranspose2d, ConvTranspose2dConfig};
use burn::nn::{GroupNorm, GroupNormConfig, Linear, LinearConfig};
use burn::tensor::activation::relu;
use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

/// How each decoder stage doubles its input's resolution (the final resize to the target size
/// is always bilinear, as the paper states).
///
/// Nearest is the default. The paper does not name the stages' upsampling; both modes are
/// followed by a learned 3x3 conv, which can itself do the smoothing that separates them (an
/// exact x2 bilinear with half-pixel centres is nearest followed by a fixed [1, 2, 1] / 4
/// blur), and burn-flex's bilinear kernel is several times slower than its nearest one.
/// Measured with `examples/decoder_speed.rs` (flex, 2 busy cores, batch 64, forward +
/// backward): the x2 resize alone of the last stage's input takes 90-97 ms bilinear against
/// 10-11 ms nearest at the cpu-small shape (16 x 32 x 32) and 470-520 ms against 120-160 ms at
/// the paper's (32 x 48 x 48); a whole decoder step takes 5.3 s against 4.0 s at the paper's
/// shape and 740 ms against 630 ms at cpu-small with 64 channels. Writing the bilinear x2 as
/// tensor ops (edge-clamped shifted copies weighted 0.25 / 0.75, interleaved) is exact but was
/// slower than burn's kernel.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum UpsampleKind {
    /// Bilinear interpolation, half-pixel centres (PyTorch's `align_corners=False`).
    Bilinear,
    /// Nearest neighbour: each pixel repeated 2 x 2.
    #[default]
    Nearest,
}

impl UpsampleKind {
    fn mode(self) -> InterpolateMode {
        match self {
            Self::Bilinear => InterpolateMode::Bilinear,
            Self::Nearest => InterpolateMode::Nearest,
        }
    }
}

/// Shape of a [`MapDecoder`].
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(deny_unknown_fields)]
pub struct MapDecoderConfig {
    /// Width of the latent vector it reads (256 in the paper).
    pub latent: usize,
    /// Channels of the projected map, the first stage's input (512 in the paper).
    pub channels: usize,
    /// Upsampling stages, each doubling the resolution (5 in the paper: 32x, undoing
    /// ResNet-18's downsampling).
    pub stages: usize,
    /// Floor of the channel halving (16 in the paper).
    pub min_channels: usize,
    /// The projected map's grid `[H', W']`: the encoder's output resolution,
    /// `[ceil(H / 32), ceil(W / 32)]` for ResNet-18 on an `H x W` image.
    pub grid: [usize; 2],
    /// Resolution doubling of each stage (default nearest; see [`UpsampleKind`]).
    #[serde(default)]
    pub upsample: UpsampleKind,
    /// GroupNorm after each stage's convolution (the seed's); off for an ablation.
    #[serde(default = "yes")]
    pub group_norm: bool,
}

fn yes() -> bool {
    true
}

impl MapDecoderConfig {
    /// The paper's decoder: latent 256, 512 channels, five stages down to 16 channels.
    pub fn paper(grid: [usize; 2]) -> Self {
        Self {
            latent: 256,
            channels: 512,
            stages: 5,
            min_channels: 16,
            grid,
            upsample: UpsampleKind::default(),
            group_norm: true,
        }
    }

    /// A CPU-sized decoder for the `cpu-small` encoder's 64-d latent: 64 channels, five stages
    /// (64 -> 32 -> 16 -> 16 -> 16 -> 16).
    pub fn cpu_small(grid: [usize; 2]) -> Self {
        Self {
            latent: 64,
            channels: 64,
            stages: 5,
            min_channels: 16,
            grid,
            upsample: UpsampleKind::default(),
            group_norm: true,
        }
    }

    /// Output channels of each stage: `max(channels / 2^(i+1), min_channels)`.
    pub fn stage_channels(&self) -> Vec<usize> {
        (0..self.stages)
            .map(|i| {
                self.channels
                    .checked_shr(i as u32 + 1)
                    .unwrap_or(0)
                    .max(self.min_channels)
            })
            .collect()
    }

    /// Resolution of the head's output for a `target`-sized map (before any final resize).
    pub fn head_hw(&self, target: [usize; 2]) -> [usize; 2] {
        head_hw(self.grid, self.stages, target)
    }

    /// Build a decoder whose head has `out_channels` channels (3 for an image, 2 for flow,
    /// 1 for a mask logit).
    pub fn init(&self, out_channels: usize, device: &Device) -> MapDecoder {
        assert!(
            self.latent > 0
                && self.channels > 0
                && self.min_channels > 0
                && out_channels > 0
                && self.grid[0] > 0
                && self.grid[1] > 0,
            "MapDecoderConfig has a zero size: {self:?}, out_channels {out_channels}"
        );
        let [gh, gw] = self.grid;
        let mut cin = self.channels;
        let mut stages = Vec::with_capacity(self.stages);
        for cout in self.stage_channels() {
            stages.push(UpStage {
                conv: conv3x3(cin, cout, device),
                norm: self
                    .group_norm
                    .then(|| GroupNormConfig::new(group_count(cout), cout).init(device)),
            });
            cin = cout;
        }
        MapDecoder {
            project: LinearConfig::new(self.latent, gh * gw * self.channels).init(device),
            stages,
            head: conv3x3(cin, out_channels, device),
            channels: self.channels,
            grid: self.grid,
            upsample: self.upsample,
        }
    }
}

/// Stages that take `grid` to at least `target` by doublings: `ceil(log2(target / grid))`,
/// the larger over the two axes (0 when the grid already covers the target).
pub fn stages_to(grid: [usize; 2], target: [usize; 2]) -> usize {
    let axis = |g: usize, t: usize| {
        let mut s = 0;
        while g << s < t {
            s += 1;
        }
        s
    };
    axis(grid[0], target[0]).max(axis(grid[1], target[1]))
}

/// The resolution after one stage: doubled, but not past the target.
fn stage_hw([h, w]: [usize; 2], [th, tw]: [usize; 2]) -> [usize; 2] {
    [(2 * h).min(th.max(h)), (2 * w).min(tw.max(w))]
}

fn head_hw(grid: [usize; 2], stages: usize, target: [usize; 2]) -> [usize; 2] {
    (0..stages).fold(grid, |hw, _| stage_hw(hw, target))
}

/// GroupNorm groups for `channels`: the largest count up to 8 that divides the channels and
/// leaves at least two channels per group (8 for 16 and more channels, 1 for 2 or fewer).
pub fn group_count(channels: usize) -> usize {
    (1..=8)
        .rev()
        .find(|&g| channels.is_multiple_of(g) && channels / g >= 2)
        .unwrap_or(1)
}

fn conv3x3(cin: usize, cout: usize, device: &Device) -> Conv2d {
    Conv2d::new([cin, cout], 3, 1, 1, true, device)
}

fn resize(x: Tensor<4>, hw: [usize; 2], mode: InterpolateMode) -> Tensor<4> {
    note(|| OpShape::Resize {
        x: x.dims(),
        out: hw,
        bilinear: matches!(mode, InterpolateMode::Bilinear),
    });
    interpolate(
        x,
        InterpolateOptions::new(mode)
            .with_align_corners(false)
            .with_output_size(hw),
    )
}

/// One [x2 upsample, conv 3x3, GroupNorm, ReLU] block.
#[derive(Module, Debug)]
pub struct UpStage {
    conv: Conv2d,
    norm: Option<GroupNorm>,
}

/// DCGAN-style decoder from a latent vector to a dense map; see the module docs.
#[derive(Module, Debug)]
pub struct MapDecoder {
    project: Linear,
    stages: Vec<UpStage>,
    head: Conv2d,
    #[module(skip)]
    channels: usize,
    #[module(skip)]
    grid: [usize; 2],
    #[module(skip)]
    upsample: UpsampleKind,
}

impl MapDecoder {
    /// Latent (B, latent) -> map (B, out_channels, H, W) with `[H, W] = out_hw`. Raw head
    /// outputs: apply a sigmoid to mask logits (or feed them to [`bce_with_logits`]).
    pub fn forward(&self, latent: Tensor<2>, out_hw: [usize; 2]) -> Tensor<4> {
        let [b, _] = latent.dims();
        let [gh, gw] = self.grid;
        let mut x = linear(&self.project, latent).reshape([b, self.channels, gh, gw]);
        for s in &self.stages {
            let [_, _, h, w] = x.dims();
            let next = stage_hw([h, w], out_hw);
            // An exact doubling uses the configured kernel; the step that lands on the
            // target (or a stage past it) resizes bilinearly.
            let mode = if next == [2 * h, 2 * w] {
                self.upsample.mode()
            } else {
                InterpolateMode::Bilinear
            };
            if next != [h, w] {
                x = resize(x, next, mode);
            }
            let y = s.conv.forward(x);
            x = match &s.norm {
                Some(norm) => group_norm_relu(norm, y),
                None => relu(y),
            };
        }
        let y = self.head.forward(x);
        let [_, _, h, w] = y.dims();
        if [h, w] == out_hw {
            y
        } else {
            resize(y, out_hw, InterpolateMode::Bilinear)
        }
    }

    /// Resolution of the head's output for a `target`-sized map (before any final resize).
    pub fn head_hw(&self, target: [usize; 2]) -> [usize; 2] {
        head_hw(self.grid, self.stages.len(), target)
    }
}

/// Seed 003's reconstruction probe (§5.2): the embedding projected by one linear layer to a
/// `channels x ceil(H / 16) x ceil(W / 16)` map, then four 4 x 4 transposed convolutions of
/// stride 2 (ReLU between, channels halving, 3 at the end), then a bilinear resize where 16
/// does not divide the frame. The output is linear (pixels in [0, 1] once clamped): a final
/// sigmoid saturates on the mostly white frames of the simulators and the probe then stalls on
/// a blank frame.
#[derive(Module, Debug)]
pub struct ReconDecoder {
    project: Linear,
    ups: Vec<ConvTranspose2d>,
    #[module(skip)]
    channels: usize,
}

/// Transposed-convolution layers of a [`ReconDecoder`].
pub const RECON_LAYERS: usize = 4;

impl ReconDecoder {
    /// A decoder from `latent` values to `out_hw` frames, starting at `channels`.
    pub fn new(latent: usize, channels: usize, out_hw: [usize; 2], device: &Device) -> Self {
        let [gh, gw] = out_hw.map(|v| v.div_ceil(1 << RECON_LAYERS));
        let widths: Vec<usize> = (0..RECON_LAYERS)
            .map(|i| (channels >> i).max(8))
            .chain(std::iter::once(3))
            .collect();
        Self {
            project: LinearConfig::new(latent, channels * gh * gw).init(device),
            ups: widths
                .windows(2)
                .map(|w| {
                    ConvTranspose2dConfig::new([w[0], w[1]], [4, 4])
                        .with_stride([2, 2])
                        .with_padding([1, 1])
                        .init(device)
                })
                .collect(),
            channels,
        }
    }

    /// Embeddings (B, latent) -> frames (B, 3, H, W), `[H, W] = out_hw`, unclamped.
    pub fn forward(&self, latent: Tensor<2>, out_hw: [usize; 2]) -> Tensor<4> {
        let [b, _] = latent.dims();
        let [gh, gw] = out_hw.map(|v| v.div_ceil(1 << RECON_LAYERS));
        let mut x = linear(&self.project, latent).reshape([b, self.channels, gh, gw]);
        let last = self.ups.len() - 1;
        for (i, up) in self.ups.iter().enumerate() {
            x = up.forward(x);
            if i < last {
                x = relu(x);
            }
        }
        let [_, _, h, w] = x.dims();
        if [h, w] != out_hw {
            x = resize(x, out_hw, InterpolateMode::Bilinear);
        }
        x
    }
}

/// A contrastive objective's projection head: latent -> 128 -> ReLU -> 64, L2-normalised
/// (SimCLR's and R3M's practice of comparing projections rather than the latents themselves).
#[derive(Module, Debug)]
pub struct ProjectionHead {
    hidden: Linear,
    out: Linear,
}

impl ProjectionHead {
    /// A head reading `latent` values.
    pub fn new(latent: usize, device: &Device) -> Self {
        Self {
            hidden: LinearConfig::new(latent, 128).init(device),
            out: LinearConfig::new(128, 64).init(device),
        }
    }

    /// Latents (B, latent) -> unit-length projections (B, 64).
    pub fn forward(&self, latent: Tensor<2>) -> Tensor<2> {
        let z = linear(&self.out, relu(linear(&self.hidden, latent)));
        let norm = z.clone().powi_scalar(2).sum_dim(1).sqrt().clamp_min(1e-8);
        z / norm
    }
}

/// InfoNCE between two batches of unit projections (B, d): row i of `a` and row i of `b` are a
/// positive pair, every other row of the other batch a negative; cross-entropy of the cosine
/// similarities over `temperature`, averaged over both directions.
pub fn info_nce(a: Tensor<2>, b: Tensor<2>, temperature: f64) -> Tensor<1> {
    let [n, _] = a.dims();
    let logits = a.matmul(b.transpose()).div_scalar(temperature);
    let eye = Tensor::<2>::eye(n, &logits.device());
    let ce = |l: Tensor<2>| {
        let logp = burn::tensor::activation::log_softmax(l, 1);
        (logp * eye.clone()).sum().div_scalar(n as f64).neg()
    };
    (ce(logits.clone()) + ce(logits.transpose())).div_scalar(2.0)
}

/// Keypoints predicted per image.
pub const KEYPOINTS: usize = 4;

/// Shape of a [`KeypointDecoder`].
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(deny_unknown_fields)]
pub struct KeypointDecoderConfig {
    /// Width of the latent vector it reads (256 in the paper).
    pub latent: usize,
    /// Hidden widths ([128, 64] in the paper).
    pub hidden: [usize; 2],
}

impl KeypointDecoderConfig {
    /// The paper's MLP: latent 256 -> 128 -> 64 -> 8.
    pub fn paper() -> Self {
        Self {
            latent: 256,
            hidden: [128, 64],
        }
    }

    /// Build the MLP.
    pub fn init(&self, device: &Device) -> KeypointDecoder {
        let [h1, h2] = self.hidden;
        KeypointDecoder {
            fc1: LinearConfig::new(self.latent, h1).init(device),
            fc2: LinearConfig::new(h1, h2).init(device),
            out: LinearConfig::new(h2, 2 * KEYPOINTS).init(device),
        }
    }
}

/// MLP regressing [`KEYPOINTS`] (x, y) pairs from the latent.
#[derive(Module, Debug)]
pub struct KeypointDecoder {
    fc1: Linear,
    fc2: Linear,
    out: Linear,
}

impl KeypointDecoder {
    /// Latent (B, latent) -> keypoints (B, 4, 2), x then y.
    pub fn forward(&self, latent: Tensor<2>) -> Tensor<3> {
        let [b, _] = latent.dims();
        let h = relu(linear(&self.fc1, latent));
        let h = relu(linear(&self.fc2, h));
        linear(&self.out, h).reshape([b, KEYPOINTS, 2])
    }
}

/// Mean squared error over all elements (the paper's L2 for images, flow and keypoints).
pub fn mse<const D: usize>(pred: Tensor<D>, target: Tensor<D>) -> Tensor<1> {
    (pred - target).powi_scalar(2).mean()
}

/// Mean squared error over the valid entries of `pred`/`target` (B, K, C): `mask` (B, K) marks
/// item k of sample b valid where it is above 0.5, and the mean runs over the valid items'
/// `C` coordinates. Invalid entries contribute neither value nor gradient, even if they hold
/// NaN; with no valid entry the loss is 0 (and its gradient zero), not NaN.
pub fn masked_mse(pred: Tensor<3>, target: Tensor<3>, mask: Tensor<2>) -> Tensor<1> {
    let [b, k, c] = pred.dims();
    assert_eq!(target.dims(), [b, k, c], "masked_mse: target shape");
    assert_eq!(mask.dims(), [b, k], "masked_mse: mask shape");
    let valid = mask.greater_elem(0.5);
    let invalid = valid
        .clone()
        .bool_not()
        .unsqueeze_dim::<3>(2)
        .expand([b, k, c]);
    let pred = pred.mask_fill(invalid.clone(), 0.0);
    let target = target.mask_fill(invalid, 0.0);
    let count = valid.float().sum().mul_scalar(c as f32).clamp_min(1.0);
    (pred - target).powi_scalar(2).sum() / count
}

/// Mean binary cross-entropy between `sigmoid(logits)` and `target` in [0, 1], computed as
/// `max(x, 0) - x t + ln(1 + exp(-|x|))`, which equals `-[t ln s + (1 - t) ln(1 - s)]` with
/// `s = sigmoid(x)` but neither overflows nor takes the log of 0 for large |x|.
pub fn bce_with_logits<const D: usize>(logits: Tensor<D>, target: Tensor<D>) -> Tensor<1> {
    let softplus_neg_abs = logits.clone().abs().neg().exp().log1p();
    (logits.clone().clamp_min(0.0) - logits * target + softplus_neg_abs).mean()
}

/// Learnable task weights from homoscedastic uncertainty (Kendall, Gal and Cipolla, "Multi-Task
/// Learning Using Uncertainty to Weigh Losses", CVPR 2018).
///
/// Each task i has a log-variance `s_i = ln sigma_i^2` (initialised to 0, i.e. weight 1) and
/// the combined loss is `sum_i exp(-s_i) L_i + s_i`. A task whose loss stays large gets a
/// larger s_i and so a smaller weight, and the `+ s_i` term keeps s_i from growing without
/// bound: at the optimum `exp(-s_i) = 1 / L_i`. The paper's Gaussian derivation has factors
/// 1/2 on both terms (and 1 for classification losses); the uniform form used here, common in
/// practice, differs from it by a constant factor per task and has the same optimum weights
/// up to that factor. The gradient with respect to s_i is `1 - exp(-s_i) L_i`.
#[derive(Module, Debug)]
pub struct UncertaintyWeights {
    log_vars: Param<Tensor<1>>,
}

impl UncertaintyWeights {
    /// `tasks` log-variances, all 0.
    pub fn new(tasks: usize, device: &Device) -> Self {
        assert!(tasks > 0, "UncertaintyWeights needs at least one task");
        Self {
            log_vars: Param::from_tensor(Tensor::zeros([tasks], device)),
        }
    }

    /// Number of tasks.
    pub fn tasks(&self) -> usize {
        self.log_vars.val().dims()[0]
    }

    /// The log-variances s_i (tasks,).
    pub fn log_vars(&self) -> Tensor<1> {
        self.log_vars.val()
    }

    /// The current weights exp(-s_i) (tasks,).
    pub fn weights(&self) -> Tensor<1> {
        self.log_vars.val().neg().exp()
    }

    /// `sum_i exp(-s_i) L_i + s_i` for one scalar loss (shape `[1]`) per task, in task order.
    pub fn combine(&self, losses: Vec<Tensor<1>>) -> Tensor<1> {
        assert_eq!(
            losses.len(),
            self.tasks(),
            "UncertaintyWeights::combine: one loss per task"
        );
        let l = Tensor::cat(losses, 0);
        let s = self.log_vars.val();
        (s.clone().neg().exp() * l + s).sum()
    }

    /// Seed 001's eq. (5), `sum_i L_i / (2 sigma_i^2) + log(sigma_1 ... sigma_n)`, which with
    /// `s_i = ln sigma_i^2` is `sum_i 0.5 exp(-s_i) L_i + 0.5 s_i`: the gradient with respect to
    /// s_i is `0.5 (1 - exp(-s_i) L_i)`.
    pub fn combine_halved(&self, losses: Vec<Tensor<1>>) -> Tensor<1> {
        self.combine(losses) * 0.5
    }

    /// The standard deviations sigma_i = exp(s_i / 2) (tasks,).
    pub fn sigmas(&self) -> Tensor<1> {
        (self.log_vars.val() * 0.5).exp()
    }
}
