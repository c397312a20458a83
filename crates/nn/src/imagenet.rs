//! torchvision's ImageNet ResNets (18 and 50) as frozen feature extractors, for encoders
//! trained elsewhere: torchvision's own weights and those that keep its layout (R3M, VIP,
//! MoCo-v3's ResNet-50).
//!
//! Each BatchNorm is folded into the convolution before it (inference statistics: the scale
//! gamma / sqrt(var + eps) multiplies the kernel, the shift becomes its bias), so that the
//! network is convolutions, ReLUs, one max pool and the global average pool whose 512 or
//! 2048 values are the embedding. Fine-tuning such an encoder trains the folded kernels,
//! which is BatchNorm with its statistics frozen.
//!
//! [`ImagenetResnet::torch_names`] maps each folded convolution to the torchvision names of
//! its kernel and BatchNorm, the contract with `tools/convert_encoder.py`.

use crate::act::add_relu;
use crate::conv::Conv2d;
use crate::vision::detach_after;
use burn::module::Module;
use burn::nn::PaddingConfig2d;
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

/// Which ResNet.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ResnetDepth {
    /// BasicBlocks [2, 2, 2, 2], 512 features.
    Resnet18,
    /// Bottlenecks [3, 4, 6, 3] (torchvision's v1.5: the stride on the 3 x 3), 2048 features.
    Resnet50,
}

impl ResnetDepth {
    /// Blocks per stage.
    fn blocks(self) -> [usize; 4] {
        match self {
            Self::Resnet18 => [2, 2, 2, 2],
            Self::Resnet50 => [3, 4, 6, 3],
        }
    }

    /// Output channels of a block of stage `s` (its input for the next).
    fn width(self, s: usize) -> usize {
        let base = 64 << s;
        match self {
            Self::Resnet18 => base,
            Self::Resnet50 => 4 * base,
        }
    }

    /// Features of the embedding.
    pub fn features(self) -> usize {
        self.width(3)
    }

    /// The name torchvision and configs use.
    pub fn name(self) -> &'static str {
        match self {
            Self::Resnet18 => "resnet18",
            Self::Resnet50 => "resnet50",
        }
    }
}

/// One residual block with folded BatchNorms: two 3 x 3 convolutions (basic) or 1 x 1, 3 x 3,
/// 1 x 1 (bottleneck), and the strided 1 x 1 projection where the shape changes.
#[derive(Module, Debug)]
pub struct Block {
    conv1: Conv2d,
    conv2: Conv2d,
    conv3: Option<Conv2d>,
    downsample: Option<Conv2d>,
}

impl Block {
    fn new(depth: ResnetDepth, cin: usize, cout: usize, stride: usize, device: &Device) -> Self {
        let conv = |i, o, k, s| Conv2d::new([i, o], k, s, k / 2, true, device);
        let downsample = (stride != 1 || cin != cout).then(|| conv(cin, cout, 1, stride));
        match depth {
            ResnetDepth::Resnet18 => Self {
                conv1: conv(cin, cout, 3, stride),
                conv2: conv(cout, cout, 3, 1),
                conv3: None,
                downsample,
            },
            ResnetDepth::Resnet50 => {
                let mid = cout / 4;
                Self {
                    conv1: conv(cin, mid, 1, 1),
                    conv2: conv(mid, mid, 3, stride),
                    conv3: Some(conv(mid, cout, 1, 1)),
                    downsample,
                }
            }
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let h = relu(self.conv1.forward(x.clone()));
        let h = self.conv2.forward(h);
        let h = match &self.conv3 {
            Some(c) => c.forward(relu(h)),
            None => h,
        };
        let skip = match &self.downsample {
            Some(d) => d.forward(x),
            None => x,
        };
        add_relu(h, skip)
    }
}

/// A torchvision ResNet without its classifier.
#[derive(Module, Debug)]
pub struct ImagenetResnet {
    conv1: Conv2d,
    pool: MaxPool2d,
    layers: Vec<Vec<Block>>,
}

impl ImagenetResnet {
    /// A network of `depth` with freshly drawn weights (to receive imported ones).
    pub fn new(depth: ResnetDepth, device: &Device) -> Self {
        let mut cin = 64;
        let layers = (0..4)
            .map(|s| {
                let cout = depth.width(s);
                (0..depth.blocks()[s])
                    .map(|b| {
                        let stride = if s > 0 && b == 0 { 2 } else { 1 };
                        let block = Block::new(depth, cin, cout, stride, device);
                        cin = cout;
                        block
                    })
                    .collect()
            })
            .collect();
        Self {
            conv1: Conv2d::new([3, 64], 7, 2, 3, true, device),
            pool: MaxPool2dConfig::new([3, 3])
                .with_strides([2, 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(),
            layers,
        }
    }

    /// Each folded convolution: (its parameter path here without `.weight` / `.bias`, the
    /// torchvision name of its kernel, the torchvision prefix of its BatchNorm).
    pub fn torch_names(depth: ResnetDepth) -> Vec<(String, String, String)> {
        let mut out = vec![("conv1".into(), "conv1.weight".into(), "bn1".into())];
        let convs = match depth {
            ResnetDepth::Resnet18 => 2,
            ResnetDepth::Resnet50 => 3,
        };
        for (s, &n) in depth.blocks().iter().enumerate() {
            for b in 0..n {
                let (here, torch) = (format!("layers.{s}.{b}"), format!("layer{}.{b}", s + 1));
                for c in 1..=convs {
                    out.push((
                        format!("{here}.conv{c}"),
                        format!("{torch}.conv{c}.weight"),
                        format!("{torch}.bn{c}"),
                    ));
                }
                if b == 0 && (s > 0 || depth == ResnetDepth::Resnet50) {
                    out.push((
                        format!("{here}.downsample"),
                        format!("{torch}.downsample.0.weight"),
                        format!("{torch}.downsample.1"),
                    ));
                }
            }
        }
        out
    }

    /// The last stage's feature map (B, C, H/32, W/32) of normalised images (B, 3, H, W).
    pub fn feature_map(&self, x: Tensor<4>) -> Tensor<4> {
        self.feature_map_frozen(x, 0)
    }

    /// The stem and each block, the units fine-tuning freezes the first of.
    pub fn units(&self) -> usize {
        1 + self.layers.iter().map(Vec::len).sum::<usize>()
    }

    /// [`Self::feature_map`] with the first `frozen` units outside the gradient.
    pub fn feature_map_frozen(&self, x: Tensor<4>, frozen: usize) -> Tensor<4> {
        let mut x = detach_after(self.pool.forward(relu(self.conv1.forward(x))), 1, frozen);
        let mut unit = 1;
        for stage in &self.layers {
            for block in stage {
                unit += 1;
                x = detach_after(block.forward(x), unit, frozen);
            }
        }
        x
    }

    /// The global-average-pooled embedding (B, C) of normalised images.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<2> {
        let f = self.feature_map(x);
        let [b, c, h, w] = f.dims();
        f.reshape([b, c, h * w]).mean_dim(2).reshape([b, c])
    }
}

/// Fold an inference-mode BatchNorm into the convolution before it: the kernel (Cout, ...)
/// flattened and the norm's per-channel gamma, beta, running mean and variance give the
/// folded kernel and bias.
pub fn fold_batch_norm(
    kernel: &[f32],
    [gamma, beta, mean, var]: [&[f32]; 4],
    eps: f64,
) -> (Vec<f32>, Vec<f32>) {
    let cout = gamma.len();
    let per = kernel.len() / cout;
    let scale: Vec<f64> = (0..cout)
        .map(|o| gamma[o] as f64 / (var[o] as f64 + eps).sqrt())
        .collect();
    let w = kernel
        .iter()
        .enumerate()
        .map(|(i, &k)| (k as f64 * scale[i / per]) as f32)
        .collect();
    let b = (0..cout)
        .map(|o| (beta[o] as f64 - mean[o] as f64 * scale[o]) as f32)
        .collect();
    (w, b)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params;

    #[test]
    fn every_parameter_has_a_torch_name() {
        let device = Default::default();
        for depth in [ResnetDepth::Resnet18, ResnetDepth::Resnet50] {
            let net = ImagenetResnet::new(depth, &device);
            let mut paths: Vec<String> =
                params::collect(&net).into_iter().map(|p| p.path).collect();
            let mut named: Vec<String> = ImagenetResnet::torch_names(depth)
                .into_iter()
                .flat_map(|(p, _, _)| [format!("{p}.weight"), format!("{p}.bias")])
                .collect();
            paths.sort();
            named.sort();
            assert_eq!(paths, named, "{depth:?}");
        }
    }

    #[test]
    fn folding_matches_conv_then_norm() {
        // One output channel of a 1 x 1 kernel: x * k, then (v - mean) / sqrt(var + eps) * g + b.
        let (w, b) = fold_batch_norm(&[2.0], [&[3.0], &[0.5], &[1.0], &[3.0]], 1.0);
        let x = 1.5f32;
        let direct = (x * 2.0 - 1.0) / 2.0 * 3.0 + 0.5;
        assert!((x * w[0] + b[0] - direct).abs() < 1e-6);
    }
}
