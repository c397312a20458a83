//! Image encoders: a ResNet-18 trunk with GroupNorm(C/16) in place of BatchNorm (trained from
//! scratch, as Diffusion Policy does), a small CNN for CPU studies, and two pooling heads:
//! spatial softmax (robomimic's keypoint head, 32 keypoints -> 64 features) and global average
//! pooling (seed 000's 256-d latent that its decoders read).

use crate::act::add_relu;
use crate::conv::Conv2d;
use crate::norm::{group_norm, group_norm_relu};
use crate::profile::linear;
use burn::module::Module;
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::nn::{GroupNorm, GroupNormConfig, Linear, LinearConfig, PaddingConfig2d};
use burn::tensor::activation::{relu, softmax};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

/// Which convolutional trunk an encoder uses.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum TrunkKind {
    /// torchvision's ResNet-18 layout with GroupNorm; 32x downsampling, 512 channels.
    Resnet18,
    /// Four conv-GN-ReLU blocks (16, 32, 64, 64 channels; 8x downsampling) for CPU studies.
    SmallCnn,
    /// The same blocks with 4x downsampling (strides 2, 2, 1, 1): a 10 x 10 map at a 40 x 40
    /// crop instead of 5 x 5, so that the spatial softmax's expected coordinates move with a
    /// shift of a pixel or two (what optical flow from two frames' latents needs, docs/AUX.md);
    /// about 4x the last two blocks' cost.
    SmallCnnFine,
}

/// How the trunk's feature map becomes a vector.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum PoolKind {
    /// Spatial softmax over `keypoints` maps -> expected (x, y) -> Linear -> `out`.
    SpatialSoftmax,
    /// Global average pool -> Linear -> `out`.
    AvgPool,
}

/// One camera's encoder.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct EncoderConfig {
    /// Trunk architecture.
    pub trunk: TrunkKind,
    /// Pooling head.
    pub pool: PoolKind,
    /// Output features per camera (64 for spatial softmax in the reference, 256 for seed 000).
    pub out_dim: usize,
    /// Keypoints of the spatial-softmax head.
    #[serde(default = "default_keypoints")]
    pub keypoints: usize,
    /// Keep the encoder's weights fixed in training (no gradients, no optimiser state): a
    /// policy head, or a probe, learns on the features of a given encoder.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub frozen: bool,
    /// A ReLU after the spatial-softmax head's linear layer (LeRobot's Diffusion Policy
    /// encoder has one, and robomimic's `ObservationEncoder`, Diffusion Policy's CNN policy's,
    /// applies one to each camera's features).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub keypoint_relu: bool,
    /// Per-channel standardisation of the [0, 1] pixels before the trunk: empty (none), one
    /// for every camera, or one per camera in the data's camera order. LeRobot normalises
    /// its policies' images this way, with the dataset's statistics (its `MEAN_STD` mode).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub standardise: Vec<Standardise>,
}

/// `(x - mean) / std` per colour channel.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Standardise {
    /// Mean of each channel (R, G, B).
    pub mean: [f32; 3],
    /// Standard deviation of each channel, > 0.
    pub std: [f32; 3],
}

impl Standardise {
    fn apply(&self, images: Tensor<4>) -> Tensor<4> {
        let device = images.device();
        let mean = Tensor::<1>::from_floats(self.mean, &device).reshape([1, 3, 1, 1]);
        let std = Tensor::<1>::from_floats(self.std, &device).reshape([1, 3, 1, 1]);
        (images - mean) / std
    }
}

fn default_keypoints() -> usize {
    32
}

impl EncoderConfig {
    /// Diffusion Policy's encoder: ResNet-18-GN with spatial softmax -> 64, then robomimic's
    /// ReLU.
    pub fn reference() -> Self {
        Self {
            trunk: TrunkKind::Resnet18,
            pool: PoolKind::SpatialSoftmax,
            out_dim: 64,
            keypoints: 32,
            frozen: false,
            keypoint_relu: true,
            standardise: Vec::new(),
        }
    }

    /// Seed 000's encoder: ResNet-18-GN with average pooling -> 256-d latent.
    pub fn seed000() -> Self {
        Self {
            trunk: TrunkKind::Resnet18,
            pool: PoolKind::AvgPool,
            out_dim: 256,
            keypoints: 32,
            frozen: false,
            keypoint_relu: false,
            standardise: Vec::new(),
        }
    }

    /// The `cpu-small` encoder.
    pub fn cpu_small() -> Self {
        Self {
            trunk: TrunkKind::SmallCnn,
            pool: PoolKind::SpatialSoftmax,
            out_dim: 64,
            keypoints: 32,
            frozen: false,
            keypoint_relu: false,
            standardise: Vec::new(),
        }
    }

    /// How many input pixels one feature-map cell spans along each axis (the trunk's stride).
    pub fn downsampling(&self) -> usize {
        match self.trunk {
            TrunkKind::Resnet18 => 32,
            TrunkKind::SmallCnn => 8,
            TrunkKind::SmallCnnFine => 4,
        }
    }

    /// Channels of the trunk's feature map.
    pub fn feature_channels(&self) -> usize {
        match self.trunk {
            TrunkKind::Resnet18 => 512,
            TrunkKind::SmallCnn | TrunkKind::SmallCnnFine => 64,
        }
    }

    /// The standardisation of camera `camera`'s images, if any.
    pub fn standardisation(&self, camera: usize) -> Option<Standardise> {
        match self.standardise.as_slice() {
            [] => None,
            [one] => Some(*one),
            all => all.get(camera).copied(),
        }
    }

    /// Check the head's options and the standardisation against the number of cameras.
    pub fn validate(&self, cameras: usize) -> Result<(), String> {
        if self.keypoint_relu && self.pool != PoolKind::SpatialSoftmax {
            return Err("policy.encoder.keypoint_relu needs pool = \"spatial-softmax\"".into());
        }
        let n = self.standardise.len();
        if n > 1 && n != cameras {
            return Err(format!(
                "policy.encoder.standardise: {n} entries for {cameras} cameras (give one, or one per camera)"
            ));
        }
        for (i, s) in self.standardise.iter().enumerate() {
            if s.std.iter().chain(&s.mean).any(|v| !v.is_finite())
                || s.std.iter().any(|&v| v <= 0.0)
            {
                return Err(format!(
                    "policy.encoder.standardise[{i}]: std must be positive and finite, mean finite"
                ));
            }
        }
        Ok(())
    }

    /// Build the encoder of camera 0.
    pub fn init(&self, device: &Device) -> VisionEncoder {
        self.init_camera(0, device)
    }

    /// Build the encoder of camera `camera` (its standardisation).
    pub fn init_camera(&self, camera: usize, device: &Device) -> VisionEncoder {
        let trunk = match self.trunk {
            TrunkKind::Resnet18 => Trunk::Resnet18(Resnet18::new(device)),
            TrunkKind::SmallCnn => Trunk::Small(SmallCnn::new(2, device)),
            TrunkKind::SmallCnnFine => Trunk::Small(SmallCnn::new(1, device)),
        };
        let c = self.feature_channels();
        let head = match self.pool {
            PoolKind::SpatialSoftmax => Head::SpatialSoftmax(SpatialSoftmax {
                keypoint_conv: Conv2d::new([c, self.keypoints], 1, 1, 0, true, device),
                linear: LinearConfig::new(2 * self.keypoints, self.out_dim).init(device),
                relu: self.keypoint_relu,
            }),
            PoolKind::AvgPool => Head::AvgPool(AvgPoolHead {
                linear: LinearConfig::new(c, self.out_dim).init(device),
            }),
        };
        VisionEncoder {
            trunk,
            head,
            standardise: self.standardisation(camera),
        }
    }
}

fn gn(channels: usize, device: &Device) -> GroupNorm {
    GroupNormConfig::new((channels / 16).max(1), channels).init(device)
}

fn conv(cin: usize, cout: usize, k: usize, stride: usize, bias: bool, device: &Device) -> Conv2d {
    Conv2d::new([cin, cout], k, stride, k / 2, bias, device)
}

/// ResNet BasicBlock with GroupNorm.
#[derive(Module, Debug)]
pub struct BasicBlock {
    conv1: Conv2d,
    norm1: GroupNorm,
    conv2: Conv2d,
    norm2: GroupNorm,
    downsample: Option<Downsample>,
}

/// 1x1 strided projection of a BasicBlock's shortcut.
#[derive(Module, Debug)]
pub struct Downsample {
    conv: Conv2d,
    norm: GroupNorm,
}

impl BasicBlock {
    fn new(cin: usize, cout: usize, stride: usize, device: &Device) -> Self {
        Self {
            conv1: conv(cin, cout, 3, stride, false, device),
            norm1: gn(cout, device),
            conv2: conv(cout, cout, 3, 1, false, device),
            norm2: gn(cout, device),
            downsample: (stride != 1 || cin != cout).then(|| Downsample {
                conv: conv(cin, cout, 1, stride, false, device),
                norm: gn(cout, device),
            }),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let h = group_norm_relu(&self.norm1, self.conv1.forward(x.clone()));
        let h = group_norm(&self.norm2, self.conv2.forward(h));
        let skip = match &self.downsample {
            Some(d) => group_norm(&d.norm, d.conv.forward(x)),
            None => x,
        };
        add_relu(h, skip)
    }
}

/// ResNet-18 trunk (no pooling, no classifier).
#[derive(Module, Debug)]
pub struct Resnet18 {
    stem: Conv2d,
    stem_norm: GroupNorm,
    pool: MaxPool2d,
    blocks: Vec<BasicBlock>,
}

impl Resnet18 {
    fn new(device: &Device) -> Self {
        let mut blocks = Vec::new();
        let mut cin = 64;
        for (i, &c) in [64, 128, 256, 512].iter().enumerate() {
            let stride = if i == 0 { 1 } else { 2 };
            blocks.push(BasicBlock::new(cin, c, stride, device));
            blocks.push(BasicBlock::new(c, c, 1, device));
            cin = c;
        }
        Self {
            stem: conv(3, 64, 7, 2, false, device),
            stem_norm: gn(64, device),
            pool: MaxPool2dConfig::new([3, 3])
                .with_strides([2, 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(),
            blocks,
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.forward_frozen(x, 0)
    }

    /// The stem and each block are units.
    fn forward_frozen(&self, x: Tensor<4>, frozen: usize) -> Tensor<4> {
        let x = group_norm_relu(&self.stem_norm, self.stem.forward(x));
        let mut x = detach_after(self.pool.forward(x), 1, frozen);
        for (i, b) in self.blocks.iter().enumerate() {
            x = detach_after(b.forward(x), i + 2, frozen);
        }
        x
    }
}

/// `x`, the output of unit `unit` (counted from 1), cut from the graph when it is the last
/// frozen one: the units before it get no gradient and their backward pass is skipped.
pub fn detach_after<const D: usize>(x: Tensor<D>, unit: usize, frozen: usize) -> Tensor<D> {
    if unit == frozen { x.detach() } else { x }
}

/// conv-GN-ReLU stack for CPU studies.
#[derive(Module, Debug)]
pub struct SmallCnn {
    convs: Vec<Conv2d>,
    norms: Vec<GroupNorm>,
}

impl SmallCnn {
    /// `third_stride` 2 for 8x downsampling, 1 for 4x.
    fn new(third_stride: usize, device: &Device) -> Self {
        let spec = [(3, 16, 2), (16, 32, 2), (32, 64, third_stride), (64, 64, 1)];
        Self {
            convs: spec
                .iter()
                .map(|&(i, o, s)| conv(i, o, 3, s, true, device))
                .collect(),
            norms: spec.iter().map(|&(_, o, _)| gn(o, device)).collect(),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.forward_frozen(x, 0)
    }

    /// Each conv-GN-ReLU is a unit.
    fn forward_frozen(&self, mut x: Tensor<4>, frozen: usize) -> Tensor<4> {
        for (i, (c, n)) in self.convs.iter().zip(&self.norms).enumerate() {
            x = detach_after(group_norm_relu(n, c.forward(x)), i + 1, frozen);
        }
        x
    }
}

/// Convolutional trunk.
// One per camera, built once: the size difference between variants costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Module, Debug)]
pub enum Trunk {
    /// ResNet-18-GN.
    Resnet18(Resnet18),
    /// Small CNN.
    Small(SmallCnn),
}

/// Spatial softmax keypoint head.
#[derive(Module, Debug)]
pub struct SpatialSoftmax {
    keypoint_conv: Conv2d,
    linear: Linear,
    relu: bool,
}

impl SpatialSoftmax {
    /// Expected image coordinates (B, 2K), x then y per keypoint, in [-1, 1].
    pub fn keypoints(&self, features: Tensor<4>) -> Tensor<2> {
        let maps = self.keypoint_conv.forward(features);
        let [b, k, h, w] = maps.dims();
        let att = softmax(maps.reshape([b, k, h * w]), 2);
        let device = att.device();
        let lin = |n: usize| -> Vec<f32> {
            (0..n)
                .map(|i| {
                    if n == 1 {
                        0.0
                    } else {
                        -1.0 + 2.0 * i as f32 / (n - 1) as f32
                    }
                })
                .collect()
        };
        let (xs, ys) = (lin(w), lin(h));
        let pos_x: Vec<f32> = (0..h * w).map(|i| xs[i % w]).collect();
        let pos_y: Vec<f32> = (0..h * w).map(|i| ys[i / w]).collect();
        let px = Tensor::<1>::from_floats(pos_x.as_slice(), &device).reshape([1, 1, h * w]);
        let py = Tensor::<1>::from_floats(pos_y.as_slice(), &device).reshape([1, 1, h * w]);
        let ex = (att.clone() * px).sum_dim(2); // (B, K, 1)
        let ey = (att * py).sum_dim(2);
        Tensor::cat(vec![ex, ey], 2).reshape([b, 2 * k])
    }

    fn forward(&self, features: Tensor<4>) -> Tensor<2> {
        let out = linear(&self.linear, self.keypoints(features));
        if self.relu { relu(out) } else { out }
    }
}

/// Global-average-pool head.
#[derive(Module, Debug)]
pub struct AvgPoolHead {
    linear: Linear,
}

impl AvgPoolHead {
    fn forward(&self, features: Tensor<4>) -> Tensor<2> {
        let [b, c, h, w] = features.dims();
        let pooled = features.reshape([b, c, h * w]).mean_dim(2).reshape([b, c]);
        linear(&self.linear, pooled)
    }
}

/// Pooling head.
#[allow(clippy::large_enum_variant)]
#[derive(Module, Debug)]
pub enum Head {
    /// Spatial softmax.
    SpatialSoftmax(SpatialSoftmax),
    /// Average pool.
    AvgPool(AvgPoolHead),
}

/// Trunk + head for one camera.
#[derive(Module, Debug)]
pub struct VisionEncoder {
    trunk: Trunk,
    head: Head,
    #[module(skip)]
    standardise: Option<Standardise>,
}

impl VisionEncoder {
    /// The trunk's feature map (B, C, h, w), for decoders and probes.
    pub fn feature_map(&self, images: Tensor<4>) -> Tensor<4> {
        let images = self.standardised(images);
        match &self.trunk {
            Trunk::Resnet18(t) => t.forward(images),
            Trunk::Small(t) => t.forward(images),
        }
    }

    /// The trunk's units (ResNet-18: the stem and 8 blocks; the small CNN: 4 convolutions),
    /// the granularity at which fine-tuning freezes its first layers.
    pub fn units(&self) -> usize {
        match &self.trunk {
            Trunk::Resnet18(t) => 1 + t.blocks.len(),
            Trunk::Small(t) => t.convs.len(),
        }
    }

    /// [`Self::feature_map`] with the first `frozen` units outside the gradient.
    pub fn feature_map_frozen(&self, images: Tensor<4>, frozen: usize) -> Tensor<4> {
        let images = self.standardised(images);
        match &self.trunk {
            Trunk::Resnet18(t) => t.forward_frozen(images, frozen),
            Trunk::Small(t) => t.forward_frozen(images, frozen),
        }
    }

    fn standardised(&self, images: Tensor<4>) -> Tensor<4> {
        match &self.standardise {
            Some(s) => s.apply(images),
            None => images,
        }
    }

    /// Pool a feature map into the latent vector (B, out_dim).
    pub fn pool(&self, features: Tensor<4>) -> Tensor<2> {
        match &self.head {
            Head::SpatialSoftmax(h) => h.forward(features),
            Head::AvgPool(h) => h.forward(features),
        }
    }

    /// Images (B, 3, H, W) in [0, 1] -> (latent (B, out_dim), feature map).
    pub fn forward_with_features(&self, images: Tensor<4>) -> (Tensor<2>, Tensor<4>) {
        let f = self.feature_map(images);
        (self.pool(f.clone()), f)
    }

    /// Images (B, 3, H, W) in [0, 1] -> latent (B, out_dim).
    pub fn forward(&self, images: Tensor<4>) -> Tensor<2> {
        self.pool(self.feature_map(images))
    }
}
