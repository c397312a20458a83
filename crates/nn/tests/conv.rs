//! The oneDNN convolution path against burn's reference convolution and against finite
//! differences: forward, input gradient, weight gradient and bias gradient at odd shapes
//! (stride 2, padding, 1 x 1, 7 x 7, non-square inputs, batch 1).

use manirep_nn::burn::tensor::module::conv2d as burn_conv2d;
use manirep_nn::burn::tensor::ops::ConvOptions;
use manirep_nn::conv::{conv_path, conv2d};
use manirep_nn::{Device, Tensor};

mod common;
use common::{close, numbers, tensor, values};

/// (batch, cin, h, w, cout, k, stride, padding)
type Shape = (usize, usize, usize, usize, usize, usize, usize, usize);
const SHAPES: [Shape; 6] = [
    (2, 3, 13, 10, 5, 3, 1, 1),
    (1, 3, 17, 12, 8, 7, 2, 3),
    (3, 16, 7, 9, 8, 1, 2, 0),
    (1, 4, 8, 8, 4, 3, 2, 1),
    (2, 8, 5, 11, 6, 3, 1, 0),
    (1, 1, 9, 6, 2, 1, 1, 0),
];

struct Case {
    x: Vec<f32>,
    w: Vec<f32>,
    b: Vec<f32>,
    r: Vec<f32>,
    dims: ([usize; 4], [usize; 4]),
    stride: usize,
    padding: usize,
}

impl Case {
    fn new(i: usize) -> Self {
        let (n, cin, h, w, cout, k, stride, padding) = SHAPES[i];
        let ho = (h + 2 * padding - k) / stride + 1;
        let wo = (w + 2 * padding - k) / stride + 1;
        let seed = 10 * i as u64;
        Self {
            x: numbers(n * cin * h * w, seed, 1.0, 0.0),
            w: numbers(cout * cin * k * k, seed + 1, 1.0, 0.0),
            b: numbers(cout, seed + 2, 1.0, 0.0),
            r: numbers(n * cout * ho * wo, seed + 3, 1.0, 0.0),
            dims: ([n, cin, h, w], [cout, cin, k, k]),
            stride,
            padding,
        }
    }

    /// <r, conv(x, w) + b> and its gradients (x, w, b) by `conv`.
    fn run(
        &self,
        conv: impl Fn(Tensor<4>, Tensor<4>, Tensor<1>) -> Tensor<4>,
    ) -> (f32, Vec<f32>, Vec<f32>, Vec<f32>) {
        let d = Device::flex().autodiff();
        let x = tensor(self.x.clone(), self.dims.0, &d).require_grad();
        let w = tensor(self.w.clone(), self.dims.1, &d).require_grad();
        let b = tensor(self.b.clone(), [self.dims.1[0]], &d).require_grad();
        let y = conv(x.clone(), w.clone(), b.clone());
        let r = tensor(self.r.clone(), y.dims(), &d);
        let loss = (y * r).sum();
        let value = values(loss.clone())[0];
        let grads = loss.backward();
        let g = |t: &Tensor<4>| values(t.grad(&grads).unwrap());
        (value, g(&x), g(&w), values(b.grad(&grads).unwrap()))
    }

    fn fast(&self) -> (f32, Vec<f32>, Vec<f32>, Vec<f32>) {
        self.run(|x, w, b| conv2d(x, w, Some(b), self.stride, self.padding))
    }

    fn reference(&self) -> (f32, Vec<f32>, Vec<f32>, Vec<f32>) {
        let o = ConvOptions::new([self.stride; 2], [self.padding; 2], [1, 1], 1);
        self.run(|x, w, b| burn_conv2d(x, w, Some(b), o.clone()))
    }

    /// <r, conv(x, w) + b> on the inference device.
    fn loss(&self, x: &[f32], w: &[f32]) -> f64 {
        let d = Device::flex();
        let y = conv2d(
            tensor(x.to_vec(), self.dims.0, &d),
            tensor(w.to_vec(), self.dims.1, &d),
            Some(tensor(self.b.clone(), [self.dims.1[0]], &d)),
            self.stride,
            self.padding,
        );
        values(y)
            .iter()
            .zip(&self.r)
            .map(|(a, b)| *a as f64 * *b as f64)
            .sum()
    }
}

#[test]
fn the_fast_path_is_taken() {
    // CI installs Debian's libdnnl-dev (README); the comparisons below are meaningless without it.
    assert!(
        conv_path().starts_with("onednn 2."),
        "convolutions run on '{}'",
        conv_path()
    );
}

#[test]
fn forward_and_gradients_match_burns_convolution() {
    for (i, shape) in SHAPES.iter().enumerate() {
        let c = Case::new(i);
        let (fv, fx, fw, fb) = c.fast();
        let (rv, rx, rw, rb) = c.reference();
        let what = format!("shape {shape:?}");
        close(&[fv], &[rv], 1e-4, &format!("{what} loss"));
        close(&fx, &rx, 1e-4, &format!("{what} dx"));
        close(&fw, &rw, 1e-4, &format!("{what} dw"));
        close(&fb, &rb, 1e-4, &format!("{what} db"));
    }
}

#[test]
fn gradients_match_finite_differences() {
    // The loss is linear in x and in w separately, so a central difference with a large step
    // is exact up to rounding.
    let h = 0.5f32;
    for (i, shape) in SHAPES.iter().enumerate() {
        let c = Case::new(i);
        let (_, gx, gw, _) = c.fast();
        for (which, grad) in [(0, &gx), (1, &gw)] {
            let len = grad.len();
            for j in [0, len / 3, len / 2, len - 1] {
                let (mut x, mut w) = (c.x.clone(), c.w.clone());
                let v = if which == 0 { &mut x } else { &mut w };
                v[j] += h;
                let up = c.loss(&x, &w);
                let v = if which == 0 { &mut x } else { &mut w };
                v[j] -= 2.0 * h;
                let down = c.loss(&x, &w);
                let fd = ((up - down) / (2.0 * h as f64)) as f32;
                let name = if which == 0 { "dx" } else { "dw" };
                close(
                    &[grad[j]],
                    &[fd],
                    1e-3,
                    &format!("shape {shape:?} {name}[{j}]"),
                );
            }
        }
    }
}

#[test]
fn batch_one_inference_equals_the_batched_rows() {
    // Evaluation runs one observation at a time; its primitive is a different shape.
    let c = Case::new(0);
    let d = Device::flex();
    let [n, cin, h, w] = c.dims.0;
    let all = values(conv2d(
        tensor(c.x.clone(), c.dims.0, &d),
        tensor(c.w.clone(), c.dims.1, &d),
        None,
        1,
        1,
    ));
    let per = all.len() / n;
    for k in 0..n {
        let xk = c.x[k * cin * h * w..(k + 1) * cin * h * w].to_vec();
        let one = values(conv2d(
            tensor(xk, [1, cin, h, w], &d),
            tensor(c.w.clone(), c.dims.1, &d),
            None,
            1,
            1,
        ));
        close(
            &one,
            &all[k * per..(k + 1) * per],
            1e-5,
            &format!("row {k}"),
        );
    }
}
