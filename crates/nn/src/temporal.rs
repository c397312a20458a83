//! Temporal (1-D) convolutions of the U-Net written as one matrix product over the whole batch.
//!
//! burn-flex runs a 1-D convolution as a 3-D one, one GEMM per batch element; with the U-Net's
//! short sequences (16, 8, 4 steps) those GEMMs are a few columns wide and run far below the
//! CPU's speed. Stacking the K shifted copies of the input once ("unfold") turns the layer into
//! a single (B*T, Cin*K) x (Cin*K, Cout) product, forward and backward, with autodiff coming from
//! the tensor ops. Parameters keep PyTorch's layout, so weights stay interchangeable.

use crate::profile::{OpShape, note};
use burn::module::{Module, Param};
use burn::nn::PaddingConfig1d;
use burn::nn::conv::{Conv1dConfig, ConvTranspose1dConfig};
use burn::tensor::{Device, Tensor};

/// Conv1d(cin, cout, k, stride, padding = p) with weight (cout, cin, k) and bias (cout).
#[derive(Module, Debug)]
pub struct TemporalConv {
    weight: Param<Tensor<3>>,
    bias: Option<Param<Tensor<1>>>,
    stride: usize,
    padding: usize,
}

impl TemporalConv {
    /// Initialised like `torch.nn.Conv1d` (burn's Conv1d initialiser).
    pub fn new(
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        padding: usize,
        device: &Device,
    ) -> Self {
        let c = Conv1dConfig::new(cin, cout, k)
            .with_stride(stride)
            .with_padding(PaddingConfig1d::Explicit(padding, padding))
            .init(device);
        Self {
            weight: c.weight,
            bias: c.bias,
            stride,
            padding,
        }
    }

    /// (B, Cin, T) -> (B, Cout, T_out).
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let [b, cin, t] = x.dims();
        let w = self.weight.val();
        let [cout, _, k] = w.dims();
        let p = self.padding;
        note(|| OpShape::Conv1d {
            x: [b, cin, t],
            w: [cout, cin, k],
            stride: self.stride,
            padding: p,
        });
        let bias = self.bias.as_ref().map(|b| b.val());
        if let Some(y) = crate::conv::conv1d_onednn(&x, &w, bias, self.stride, p) {
            return y;
        }
        let x = if p > 0 {
            let z = Tensor::<3>::zeros([b, cin, p], &x.device());
            Tensor::cat(vec![z.clone(), x, z], 2)
        } else {
            x
        };
        let full = t + 2 * p + 1 - k; // stride-1 output length
        // Columns as (Cin * K, B * T) so that the weight is used in its stored layout
        // (Cout, Cin * K) without a copy: batch-1 inference of the paper U-Net reads 1 GB of
        // weights per step, and copying them would dominate.
        let cols = if k == 1 {
            x.swap_dims(0, 1).reshape([cin, b * full])
        } else {
            let shifted: Vec<Tensor<3>> = (0..k).map(|j| x.clone().narrow(2, j, full)).collect();
            Tensor::stack::<4>(shifted, 2)
                .permute([1, 2, 0, 3])
                .reshape([cin * k, b * full])
        };
        let mut y = w.reshape([cout, cin * k]).matmul(cols);
        if let Some(bias) = &self.bias {
            y = y + bias.val().unsqueeze_dim::<2>(1);
        }
        let mut y = y.reshape([cout, b, full]);
        let s = self.stride;
        if s > 1 {
            // Keep every s-th stride-1 output: positions 0, s, 2s, ...
            let out = (full - 1) / s + 1;
            if out * s != full {
                let z = Tensor::<3>::zeros([cout, b, out * s - full], &y.device());
                y = Tensor::cat(vec![y, z], 2);
            }
            y = y
                .reshape([cout, b, out, s])
                .narrow(3, 0, 1)
                .reshape([cout, b, out]);
        }
        y.swap_dims(0, 1)
    }
}

/// ConvTranspose1d(c, c, 4, stride 2, padding 1), the U-Net's x2 upsampling, weight
/// (cin, cout, 4) as in PyTorch. Output step 2m takes taps 1 and 3, step 2m+1 taps 0 and 2:
/// y[2m] = x[m] W1 + x[m-1] W3 and y[2m+1] = x[m+1] W0 + x[m] W2.
#[derive(Module, Debug)]
pub struct Upsample1d {
    weight: Param<Tensor<3>>,
    bias: Option<Param<Tensor<1>>>,
}

impl Upsample1d {
    /// Initialised like burn's (and PyTorch's) ConvTranspose1d.
    pub fn new(cin: usize, cout: usize, device: &Device) -> Self {
        let c = ConvTranspose1dConfig::new([cin, cout], 4)
            .with_stride(2)
            .with_padding(1)
            .init(device);
        Self {
            weight: c.weight,
            bias: c.bias,
        }
    }

    /// (B, Cin, T) -> (B, Cout, 2T).
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let [b, cin, t] = x.dims();
        let w = self.weight.val();
        let cout = w.dims()[1];
        note(|| OpShape::ConvTranspose1d {
            x: [b, cin, t],
            w: w.dims(),
        });
        let bias = self.bias.as_ref().map(|b| b.val());
        if let Some(y) = crate::conv::conv_transpose1d_onednn(&x, &w, bias, 2, 1) {
            return y;
        }
        // Every input step times every tap in one product, with the weight in its stored
        // layout (Cin, Cout * 4); the taps are then shifted into place.
        let z = x
            .swap_dims(1, 2)
            .reshape([b * t, cin])
            .matmul(w.reshape([cin, cout * 4]))
            .reshape([b, t, cout, 4]);
        let tap = |k: usize| z.clone().narrow(3, k, 1).reshape([b, t, cout]);
        let zero = Tensor::<3>::zeros([b, 1, cout], &z.device());
        let earlier = |v: Tensor<3>| {
            if t > 1 {
                Tensor::cat(vec![zero.clone(), v.narrow(1, 0, t - 1)], 1)
            } else {
                zero.clone()
            }
        };
        let later = |v: Tensor<3>| {
            if t > 1 {
                Tensor::cat(vec![v.narrow(1, 1, t - 1), zero.clone()], 1)
            } else {
                zero.clone()
            }
        };
        let even = tap(1) + earlier(tap(3));
        let odd = later(tap(0)) + tap(2);
        let mut y = Tensor::stack::<4>(vec![even, odd], 2).reshape([b, 2 * t, cout]);
        if let Some(bias) = &self.bias {
            y = y + bias.val().unsqueeze_dim::<2>(0).unsqueeze_dim::<3>(0);
        }
        y.swap_dims(1, 2)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;
    use burn::tensor::module::{conv_transpose1d, conv1d};
    use burn::tensor::ops::{ConvOptions, ConvTransposeOptions};

    fn max_abs(a: Tensor<3>, b: Tensor<3>) -> f32 {
        (a - b).abs().max().into_scalar()
    }

    /// Output, input gradient and weight gradient of ours vs burn's reference op, for a random
    /// cotangent r: loss = sum(y * r).
    fn compare(
        ours: impl Fn(Tensor<3>, Tensor<3>) -> Tensor<3>,
        reference: impl Fn(Tensor<3>, Tensor<3>) -> Tensor<3>,
        x_shape: [usize; 3],
        w_shape: [usize; 3],
    ) {
        let d = Device::flex().autodiff();
        let (x0, w0) = crate::backend::seeded(&d, 3, || {
            (
                Tensor::<3>::random(x_shape, Distribution::Normal(0.0, 1.0), &d),
                Tensor::<3>::random(w_shape, Distribution::Normal(0.0, 0.3), &d),
            )
        });
        let run = |f: &dyn Fn(Tensor<3>, Tensor<3>) -> Tensor<3>| {
            let (x, w) = (
                x0.clone().detach().require_grad(),
                w0.clone().detach().require_grad(),
            );
            let y = f(x.clone(), w.clone());
            let r = Tensor::<3>::ones(y.dims(), &d).mul_scalar(0.5)
                + y.clone().detach().mul_scalar(0.1);
            let g = (y.clone() * r).sum().backward();
            (y.inner(), x.grad(&g).unwrap(), w.grad(&g).unwrap())
        };
        let (y1, gx1, gw1) = run(&ours);
        let (y2, gx2, gw2) = run(&reference);
        assert_eq!(
            y1.dims(),
            y2.dims(),
            "output shape for x {x_shape:?} w {w_shape:?}"
        );
        for (name, a, b) in [
            ("output", y1, y2),
            ("input grad", gx1, gx2),
            ("weight grad", gw1, gw2),
        ] {
            let e = max_abs(a, b);
            assert!(
                e < 1e-4,
                "{name} differs by {e} for x {x_shape:?} w {w_shape:?}"
            );
        }
    }

    #[test]
    fn temporal_conv_matches_burn_conv1d() {
        let _turn = SWITCH.lock().unwrap();
        // Both kernels: oneDNN's (where the library is present) and the batch-wide GEMM.
        for gemm in [false, true] {
            crate::conv::force_burn_kernels(gemm);
            temporal_conv_cases();
        }
        crate::conv::force_burn_kernels(false);
    }

    fn temporal_conv_cases() {
        // (batch, cin, t), (cout, k, stride, padding)
        for (b, cin, t, cout, k, s, p) in [
            (2, 3, 16, 8, 5, 1, 2),
            (1, 8, 8, 8, 3, 2, 1),
            (3, 4, 7, 5, 1, 1, 0),
            (2, 6, 9, 4, 3, 2, 1),
            (1, 2, 4, 3, 5, 1, 2),
            // Enough output positions for oneDNN (conv::MIN_POSITIONS_PER_WEIGHT).
            (4, 6, 20, 5, 5, 1, 2),
            (8, 4, 17, 6, 3, 2, 1),
        ] {
            let layer = TemporalConv {
                weight: Param::from_tensor(Tensor::zeros([cout, cin, k], &Device::flex())),
                bias: None,
                stride: s,
                padding: p,
            };
            let ours = |x: Tensor<3>, w: Tensor<3>| {
                let l = TemporalConv {
                    weight: Param::from_tensor(w),
                    bias: None,
                    ..layer.clone()
                };
                l.forward(x)
            };
            let reference =
                |x: Tensor<3>, w: Tensor<3>| conv1d(x, w, None, ConvOptions::new([s], [p], [1], 1));
            compare(ours, reference, [b, cin, t], [cout, cin, k]);
        }
    }

    #[test]
    fn upsample_matches_burn_conv_transpose1d() {
        let _turn = SWITCH.lock().unwrap();
        // Both kernels: oneDNN's (where the library is present) and the batch-wide GEMM.
        for gemm in [false, true] {
            crate::conv::force_burn_kernels(gemm);
            upsample_cases();
        }
        crate::conv::force_burn_kernels(false);
    }

    fn upsample_cases() {
        // The last two have enough output positions for oneDNN (conv::MIN_POSITIONS_PER_WEIGHT).
        for (b, cin, cout, t) in [
            (2, 4, 4, 4),
            (1, 3, 5, 1),
            (3, 8, 8, 8),
            (9, 5, 7, 4),
            (5, 6, 6, 7),
        ] {
            let ours = |x: Tensor<3>, w: Tensor<3>| {
                Upsample1d {
                    weight: Param::from_tensor(w),
                    bias: None,
                }
                .forward(x)
            };
            let reference = |x: Tensor<3>, w: Tensor<3>| {
                conv_transpose1d(x, w, None, ConvTransposeOptions::new([2], [1], [0], [1], 1))
            };
            compare(ours, reference, [b, cin, t], [cin, cout, 4]);
        }
    }

    /// The kernel switch is process-wide: tests that flip it or need oneDNN take turns.
    static SWITCH: std::sync::Mutex<()> = std::sync::Mutex::new(());

    /// `n` numbers in [-scale, scale) from a fixed pattern (not the shared tensor RNG).
    fn pattern(n: usize, seed: usize, scale: f32) -> Vec<f32> {
        (0..n)
            .map(|i| (((i * 37 + seed * 101) % 97) as f32 / 48.5 - 1.0) * scale)
            .collect()
    }

    fn host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    /// <r, upsample(x)> with a bias, and its gradients (x, w, b), by our layer or burn's op.
    fn upsample_with_bias(reference: bool) -> [Vec<f32>; 4] {
        let d = Device::flex().autodiff();
        let t = |v: Vec<f32>, s: [usize; 3]| {
            Tensor::<3>::from_data(burn::tensor::TensorData::new(v, s), &d)
        };
        let x = t(pattern(180, 1, 1.0), [9, 5, 4]).require_grad();
        let w = t(pattern(140, 2, 0.3), [5, 7, 4]).require_grad();
        let bias =
            Tensor::<1>::from_data(burn::tensor::TensorData::new(pattern(7, 3, 1.0), [7]), &d)
                .require_grad();
        let y = if reference {
            let o = ConvTransposeOptions::new([2], [1], [0], [1], 1);
            conv_transpose1d(x.clone(), w.clone(), Some(bias.clone()), o)
        } else {
            Upsample1d {
                weight: Param::from_tensor(w.clone()),
                bias: Some(Param::from_tensor(bias.clone())),
            }
            .forward(x.clone())
        };
        let r = t(pattern(9 * 7 * 8, 4, 1.0), [9, 7, 8]);
        let loss = (y * r).sum();
        let v = host(loss.clone());
        let g = loss.backward();
        [
            v,
            host(x.grad(&g).unwrap()),
            host(w.grad(&g).unwrap()),
            host(bias.grad(&g).unwrap()),
        ]
    }

    #[test]
    fn upsample_bias_and_its_gradient_match_burn_on_onednn() {
        let _turn = SWITCH.lock().unwrap();
        assert!(crate::conv::conv_path().starts_with("onednn"));
        let (ours, theirs) = (upsample_with_bias(false), upsample_with_bias(true));
        for (k, name) in ["loss", "dx", "dw", "db"].iter().enumerate() {
            for (a, b) in ours[k].iter().zip(&theirs[k]) {
                assert!((a - b).abs() < 1e-4 * (1.0 + b.abs()), "{name}: {a} vs {b}");
            }
        }
    }

    #[test]
    fn upsample_gradients_on_onednn_match_finite_differences() {
        // 9 x 8 output positions take oneDNN. The loss <r, y> is linear in x and in w
        // separately, so a central difference with a large step is exact up to rounding.
        let _turn = SWITCH.lock().unwrap();
        assert!(crate::conv::conv_path().starts_with("onednn"));
        let d = Device::flex();
        let (xs, ws) = ([9, 5, 4], [5, 7, 4]);
        let (x0, w0, r) = (
            pattern(180, 5, 1.0),
            pattern(140, 6, 0.5),
            pattern(504, 7, 1.0),
        );
        let t = |v: &[f32], s: [usize; 3], d: &Device| {
            Tensor::<3>::from_data(burn::tensor::TensorData::new(v.to_vec(), s), d)
        };
        let loss = |x: &[f32], w: &[f32]| -> f64 {
            let layer = Upsample1d {
                weight: Param::from_tensor(t(w, ws, &d)),
                bias: None,
            };
            let y = host(layer.forward(t(x, xs, &d)));
            y.iter().zip(&r).map(|(a, b)| *a as f64 * *b as f64).sum()
        };
        let da = Device::flex().autodiff();
        let (x, w) = (
            t(&x0, xs, &da).require_grad(),
            t(&w0, ws, &da).require_grad(),
        );
        let layer = Upsample1d {
            weight: Param::from_tensor(w.clone()),
            bias: None,
        };
        let g = (layer.forward(x.clone()) * t(&r, [9, 7, 8], &da))
            .sum()
            .backward();
        let (gx, gw) = (host(x.grad(&g).unwrap()), host(w.grad(&g).unwrap()));
        let h = 0.5f32;
        for (which, grad) in [(0, &gx), (1, &gw)] {
            for j in [0, grad.len() / 3, grad.len() - 1] {
                let (mut x, mut w) = (x0.clone(), w0.clone());
                let v = if which == 0 { &mut x } else { &mut w };
                v[j] += h;
                let up = loss(&x, &w);
                let v = if which == 0 { &mut x } else { &mut w };
                v[j] -= 2.0 * h;
                let fd = (up - loss(&x, &w)) / (2.0 * h as f64);
                let e = (grad[j] as f64 - fd).abs();
                assert!(
                    e < 1e-3 * (1.0 + fd.abs()),
                    "grad {which}[{j}]: {} vs {fd}",
                    grad[j]
                );
            }
        }
    }

    #[test]
    fn bias_is_added_per_channel() {
        let d = Device::flex();
        let conv = TemporalConv::new(2, 3, 3, 1, 1, &d);
        let x = Tensor::<3>::zeros([1, 2, 5], &d);
        let y = conv.forward(x);
        let bias = conv.bias.as_ref().unwrap().val().reshape([1, 3, 1]);
        assert!(max_abs(y, bias.expand([1, 3, 5])) < 1e-7);
    }
}
