//! torchvision's VGG-16 up to `relu4_3`: the network of the perceptual loss (the squared
//! distance between feature maps of two images at `relu1_2`, `relu2_2`, `relu3_3` and
//! `relu4_3`, after Johnson et al.) and, pooled, an ImageNet encoder of the zoo.
//!
//! [`Vgg16::torch_names`] maps each convolution to its index in torchvision's
//! `vgg16().features`, the contract with `tools/convert_encoder.py`.

use crate::conv::Conv2d;
use burn::module::Module;
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

/// Output channels of each convolution, a pool after the 2nd, 4th and 7th.
const CHANNELS: [usize; 10] = [64, 64, 128, 128, 256, 256, 256, 512, 512, 512];
/// torchvision's index of each convolution in `features`.
const TORCH_INDEX: [usize; 10] = [0, 2, 5, 7, 10, 12, 14, 17, 19, 21];
/// The convolutions whose ReLU output is a perceptual feature (relu1_2, 2_2, 3_3, 4_3).
const TAPS: [usize; 4] = [1, 3, 6, 9];

/// VGG-16's first ten convolutions.
#[derive(Module, Debug)]
pub struct Vgg16 {
    convs: Vec<Conv2d>,
    pool: MaxPool2d,
}

impl Vgg16 {
    /// A network with placeholder weights (to receive imported ones).
    pub fn new(device: &Device) -> Self {
        let mut cin = 3;
        let convs = CHANNELS
            .iter()
            .map(|&c| {
                let conv = Conv2d::new([cin, c], 3, 1, 1, true, device);
                cin = c;
                conv
            })
            .collect();
        Self {
            convs,
            pool: MaxPool2dConfig::new([2, 2]).with_strides([2, 2]).init(),
        }
    }

    /// (path here, torchvision name) of each convolution, without `.weight` / `.bias`.
    pub fn torch_names() -> Vec<(String, String)> {
        TORCH_INDEX
            .iter()
            .enumerate()
            .map(|(i, t)| (format!("convs.{i}"), format!("features.{t}")))
            .collect()
    }

    /// The four perceptual feature maps of ImageNet-normalised images (B, 3, H, W).
    pub fn features(&self, x: Tensor<4>) -> Vec<Tensor<4>> {
        let mut out = Vec::with_capacity(TAPS.len());
        let mut x = x;
        for (i, conv) in self.convs.iter().enumerate() {
            x = relu(conv.forward(x));
            if TAPS.contains(&i) {
                out.push(x.clone());
                if i != 9 {
                    x = self.pool.forward(x);
                }
            }
        }
        out
    }

    /// The embedding (B, 512): `relu4_3` averaged over its positions.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<2> {
        let f = self.features(x).pop().expect("four taps");
        let [b, c, h, w] = f.dims();
        f.reshape([b, c, h * w]).mean_dim(2).reshape([b, c])
    }

    /// The perceptual loss between two batches of normalised images: the mean over the four
    /// taps of each tap's mean squared difference.
    pub fn perceptual_loss(&self, a: Tensor<4>, b: Tensor<4>) -> Tensor<1> {
        let n = a.dims()[0];
        let both = self.features(Tensor::cat(vec![a, b], 0));
        let taps = both.len() as f64;
        both.into_iter()
            .map(|f| {
                let [m, c, h, w] = f.dims();
                let fa = f.clone().slice([0..n, 0..c, 0..h, 0..w]);
                let fb = f.slice([n..m, 0..c, 0..h, 0..w]);
                (fa - fb).powi_scalar(2).mean()
            })
            .reduce(|x, y| x + y)
            .expect("four taps")
            / taps
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params;

    #[test]
    fn every_convolution_has_a_torch_name_and_the_loss_is_a_distance() {
        let device = Default::default();
        let net = Vgg16::new(&device);
        let mut paths: Vec<String> = params::collect(&net).into_iter().map(|p| p.path).collect();
        let mut named: Vec<String> = Vgg16::torch_names()
            .into_iter()
            .flat_map(|(p, _)| [format!("{p}.weight"), format!("{p}.bias")])
            .collect();
        paths.sort();
        named.sort();
        assert_eq!(paths, named);
        let a = Tensor::<4>::random([2, 3, 16, 16], burn::tensor::Distribution::Default, &device);
        let b = a.clone() * 0.5;
        let same: f32 = net.perceptual_loss(a.clone(), a.clone()).into_scalar();
        let apart: f32 = net.perceptual_loss(a.clone(), b).into_scalar();
        assert_eq!(same, 0.0);
        assert!(apart > 0.0, "{apart}");
        let f = net.features(a);
        let sides: Vec<usize> = f.iter().map(|t| t.dims()[2]).collect();
        assert_eq!(sides, vec![16, 8, 4, 2]);
        assert_eq!(f[3].dims()[1], 512);
    }
}
