//! ConditionalUnet1D, the noise-prediction network of Diffusion Policy (CNN variant).
//!
//! Layout follows REFERENCE.md §1: FiLM-conditioned residual blocks over the action sequence,
//! a sinusoidal diffusion-step embedding, GroupNorm and Mish, a down path with skip connections,
//! two mid blocks and an up path. Tensors are (B, T, Da) outside and (B, Da, T) inside.

use crate::act::mish;
use crate::norm::group_norm;
use crate::profile::linear;
use crate::temporal::{TemporalConv, Upsample1d};
use burn::module::Module;
use burn::nn::{GroupNorm, GroupNormConfig, Linear, LinearConfig};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

/// Shape of a ConditionalUnet1D.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct UnetConfig {
    /// Channels of each resolution level (the paper: [512, 1024, 2048]).
    pub down_dims: Vec<usize>,
    /// Temporal convolution kernel size.
    #[serde(default = "default_kernel")]
    pub kernel_size: usize,
    /// Groups of every GroupNorm.
    #[serde(default = "default_groups")]
    pub n_groups: usize,
    /// Width of the diffusion-step embedding.
    #[serde(default = "default_step_dim")]
    pub step_embed_dim: usize,
}

fn default_kernel() -> usize {
    5
}
fn default_groups() -> usize {
    8
}
fn default_step_dim() -> usize {
    128
}

impl UnetConfig {
    /// Diffusion Policy's paper configuration.
    pub fn paper() -> Self {
        Self {
            down_dims: vec![512, 1024, 2048],
            kernel_size: 5,
            n_groups: 8,
            step_embed_dim: 128,
        }
    }

    /// The narrow U-Net of the `cpu-small` preset.
    pub fn cpu_small() -> Self {
        Self {
            down_dims: vec![48, 96, 192],
            ..Self::paper()
        }
    }

    /// Build the network for `action_dim` actions and a global condition of `cond_dim` values.
    pub fn init(&self, action_dim: usize, cond_dim: usize, device: &Device) -> ConditionalUnet1d {
        let d = self.step_embed_dim;
        let cond = d + cond_dim;
        let k = self.kernel_size;
        let g = self.n_groups;
        let mut dims = vec![action_dim];
        dims.extend(&self.down_dims);
        let pairs: Vec<(usize, usize)> = dims.windows(2).map(|w| (w[0], w[1])).collect();
        let n = pairs.len();
        let down = pairs
            .iter()
            .enumerate()
            .map(|(i, &(cin, cout))| DownLevel {
                res1: ResBlock::new(cin, cout, cond, k, g, device),
                res2: ResBlock::new(cout, cout, cond, k, g, device),
                downsample: (i + 1 < n).then(|| TemporalConv::new(cout, cout, 3, 2, 1, device)),
            })
            .collect();
        let last = *self.down_dims.last().expect("down_dims is empty");
        let mid = vec![
            ResBlock::new(last, last, cond, k, g, device),
            ResBlock::new(last, last, cond, k, g, device),
        ];
        let up_pairs: Vec<_> = pairs[1..].iter().rev().collect();
        // Every up level upsamples: the down path has one downsample fewer than levels, and
        // the up path has exactly that many levels.
        let up = up_pairs
            .iter()
            .map(|&&(cin, cout)| UpLevel {
                res1: ResBlock::new(cout * 2, cin, cond, k, g, device),
                res2: ResBlock::new(cin, cin, cond, k, g, device),
                upsample: Upsample1d::new(cin, cin, device),
            })
            .collect();
        let start = self.down_dims[0];
        ConditionalUnet1d {
            step_fc1: LinearConfig::new(d, 4 * d).init(device),
            step_fc2: LinearConfig::new(4 * d, d).init(device),
            down,
            mid,
            up,
            final_block: ConvBlock::new(start, start, k, g, device),
            final_conv: TemporalConv::new(start, action_dim, 1, 1, 0, device),
            step_embed_dim: d,
        }
    }
}

/// Conv1d -> GroupNorm -> Mish.
#[derive(Module, Debug)]
pub struct ConvBlock {
    conv: TemporalConv,
    norm: GroupNorm,
}

impl ConvBlock {
    fn new(cin: usize, cout: usize, k: usize, groups: usize, device: &Device) -> Self {
        Self {
            conv: TemporalConv::new(cin, cout, k, 1, k / 2, device),
            norm: GroupNormConfig::new(groups, cout).init(device),
        }
    }

    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        mish(group_norm(&self.norm, self.conv.forward(x)))
    }
}

/// ConditionalResidualBlock1D: two conv blocks with FiLM (scale and bias) between them.
#[derive(Module, Debug)]
pub struct ResBlock {
    block1: ConvBlock,
    block2: ConvBlock,
    film: Linear,
    residual: Option<TemporalConv>,
    out_channels: usize,
}

impl ResBlock {
    fn new(cin: usize, cout: usize, cond: usize, k: usize, g: usize, device: &Device) -> Self {
        Self {
            block1: ConvBlock::new(cin, cout, k, g, device),
            block2: ConvBlock::new(cout, cout, k, g, device),
            film: LinearConfig::new(cond, 2 * cout).init(device),
            residual: (cin != cout).then(|| TemporalConv::new(cin, cout, 1, 1, 0, device)),
            out_channels: cout,
        }
    }

    fn forward(&self, x: Tensor<3>, cond: Tensor<2>) -> Tensor<3> {
        let c = self.out_channels;
        let h = self.block1.forward(x.clone());
        let film = linear(&self.film, mish(cond)); // (B, 2C): scale first, then bias
        let scale = film.clone().narrow(1, 0, c).unsqueeze_dim::<3>(2);
        let bias = film.narrow(1, c, c).unsqueeze_dim::<3>(2);
        let h = self.block2.forward(h * scale + bias);
        let skip = match &self.residual {
            Some(conv) => conv.forward(x),
            None => x,
        };
        h + skip
    }
}

/// One level of the down path.
#[derive(Module, Debug)]
pub struct DownLevel {
    res1: ResBlock,
    res2: ResBlock,
    downsample: Option<TemporalConv>,
}

/// One level of the up path.
#[derive(Module, Debug)]
pub struct UpLevel {
    res1: ResBlock,
    res2: ResBlock,
    upsample: Upsample1d,
}

/// The noise-prediction network.
#[derive(Module, Debug)]
pub struct ConditionalUnet1d {
    step_fc1: Linear,
    step_fc2: Linear,
    down: Vec<DownLevel>,
    mid: Vec<ResBlock>,
    up: Vec<UpLevel>,
    final_block: ConvBlock,
    final_conv: TemporalConv,
    step_embed_dim: usize,
}

/// Sinusoidal embedding of diffusion steps `t` (B,) -> (B, dim): concat(sin, cos).
pub fn sinusoidal_embedding(t: Tensor<1>, dim: usize) -> Tensor<2> {
    let half = dim / 2;
    let scale = (10000f64).ln() / (half as f64 - 1.0);
    let freqs: Vec<f32> = (0..half)
        .map(|i| (-(i as f64) * scale).exp() as f32)
        .collect();
    let freqs = Tensor::<1>::from_floats(freqs.as_slice(), &t.device()).unsqueeze_dim::<2>(0);
    let args = t.unsqueeze_dim::<2>(1) * freqs;
    Tensor::cat(vec![args.clone().sin(), args.cos()], 1)
}

impl ConditionalUnet1d {
    /// Predict the noise in `sample` (B, T, Da) at diffusion steps `timesteps` (B,), given the
    /// global condition (B, cond_dim). T must be divisible by 2^(levels-1).
    pub fn forward(
        &self,
        sample: Tensor<3>,
        timesteps: Tensor<1>,
        global_cond: Tensor<2>,
    ) -> Tensor<3> {
        let x = sample.swap_dims(1, 2);
        let emb = sinusoidal_embedding(timesteps, self.step_embed_dim);
        let emb = linear(&self.step_fc2, mish(linear(&self.step_fc1, emb)));
        let cond = Tensor::cat(vec![emb, global_cond], 1);

        let mut x = x;
        let mut skips = Vec::with_capacity(self.down.len());
        for level in &self.down {
            x = level.res1.forward(x, cond.clone());
            x = level.res2.forward(x, cond.clone());
            skips.push(x.clone());
            if let Some(down) = &level.downsample {
                x = down.forward(x);
            }
        }
        for block in &self.mid {
            x = block.forward(x, cond.clone());
        }
        for level in &self.up {
            let skip = skips.pop().expect("one skip per level");
            x = Tensor::cat(vec![x, skip], 1);
            x = level.res1.forward(x, cond.clone());
            x = level.res2.forward(x, cond.clone());
            x = level.upsample.forward(x);
        }
        let x = self.final_conv.forward(self.final_block.forward(x));
        x.swap_dims(1, 2)
    }
}
