//! Activations as one fused, parallel kernel per pass on the CPU: Mish, and the ReLU of a
//! residual sum.
//!
//! burn builds `x * tanh(softplus(x))` from four element-wise ops, each a pass over memory with
//! its own allocation and autodiff node, and the U-Net applies it some 35 times per step on
//! small tensors, where that overhead is most of the cost. Here the forward is one pass and the
//! backward one pass, through a burn backend extension with a handwritten backward pass; other
//! devices take burn's composition. `relu(a + b)` closes every ResNet block; burn runs the sum,
//! the ReLU and the ReLU's gradient as three single-threaded passes, here one parallel pass each
//! way.
//!
//! With e = exp(x) and n = e^2 + 2e, tanh(softplus(x)) = n / (n + 2), so
//! mish(x) = x n / (n + 2) and mish'(x) = t + x (1 - t^2) sigmoid(x) with t = n / (n + 2).

use crate::flex::filled;
use burn::tensor::Tensor;
use std::mem::MaybeUninit;

/// Mish(x) = x tanh(ln(1 + e^x)), fused on the flex device.
pub fn mish<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    if !FORCE_BURN.is_on() && crate::flex::on_flex(&x.device(), x.dtype()) {
        use fused::FusedMish;
        Tensor::from_dispatch(fused::Dispatch::fused_mish(x.into_dispatch()))
    } else {
        burn::tensor::activation::mish(x)
    }
}

/// `relu(a + b)` (a residual block's output), fused on the flex device.
pub fn add_relu<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> Tensor<D> {
    let fused = !FORCE_BURN.is_on()
        && a.dims() == b.dims()
        && crate::flex::on_flex(&a.device(), a.dtype())
        && crate::flex::on_flex(&b.device(), b.dtype());
    if fused {
        use fused::FusedAddRelu;
        Tensor::from_dispatch(fused::Dispatch::fused_add_relu(
            a.into_dispatch(),
            b.into_dispatch(),
        ))
    } else {
        burn::tensor::activation::relu(a + b)
    }
}

static FORCE_BURN: crate::flex::Switch = crate::flex::Switch::off();

/// Route later Mish and [`add_relu`] calls to burn's composition (`true`) or back to the fused
/// kernels; for side-by-side measurements and tests in one process.
pub fn force_burn_activations(on: bool) {
    FORCE_BURN.set(on);
}

/// burn's ReLU, NaN kept (as PyTorch): the output where it is positive or NaN, else 0.
#[inline(always)]
pub(crate) fn relu_value(y: f32) -> f32 {
    relu_gate(y, y)
}

/// The gradient through that ReLU: `d` where `y`, its input or its output (positive or NaN at
/// the same places), is positive or NaN, else 0.
#[inline(always)]
pub(crate) fn relu_gate(y: f32, d: f32) -> f32 {
    if y.is_nan() || y > 0.0 { d } else { 0.0 }
}

/// Above this, mish(x) = x and mish'(x) = 1 to f32 precision (and exp(2x) would overflow).
const LINEAR_ABOVE: f32 = 20.0;

#[inline(always)]
fn tanh_softplus(x: f32) -> f32 {
    let e = crate::simd::exp(x);
    let n = e * (e + 2.0);
    n / (n + 2.0)
}

#[inline(always)]
fn forward_value(x: f32) -> f32 {
    if x > LINEAR_ABOVE {
        x
    } else {
        x * tanh_softplus(x)
    }
}

#[inline(always)]
fn derivative(x: f32) -> f32 {
    if x > LINEAR_ABOVE {
        return 1.0;
    }
    let e = crate::simd::exp(x);
    let n = e * (e + 2.0);
    let t = n / (n + 2.0);
    t + x * (1.0 - t * t) * (e / (1.0 + e))
}

/// `f(a[i], b[i])` for every i, in parallel chunks, each compiled for the CPU's vector width
/// ([`crate::simd`]); `f` must inline (a small closure).
#[inline(always)]
fn map(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32 + Sync) -> Vec<f32> {
    use rayon::prelude::*;
    const CHUNK: usize = 1 << 14;
    assert_eq!(a.len(), b.len(), "element-wise operands' lengths");
    type Item<'a> = ((&'a mut [MaybeUninit<f32>], &'a [f32]), &'a [f32]);
    let chunk = |((o, a), b): Item| {
        crate::simd::wide(
            #[inline(always)]
            || {
                for ((o, &a), &b) in o.iter_mut().zip(a).zip(b) {
                    o.write(f(a, b));
                }
            },
        )
    };
    let fill = |out: &mut [MaybeUninit<f32>]| {
        if a.len() < crate::norm::PARALLEL_FROM {
            chunk(((out, a), b));
        } else {
            out.par_chunks_mut(CHUNK)
                .zip(a.par_chunks(CHUNK))
                .zip(b.par_chunks(CHUNK))
                .for_each(chunk);
        }
    };
    // SAFETY: the chunks of `out`, as long as `a` and `b`, are each written in full.
    unsafe { filled(a.len(), fill) }
}

mod fused {
    use super::{derivative, forward_value, map, relu_gate, relu_value};
    use crate::flex::{tensor, values};
    use burn::backend::autodiff::checkpoint::base::Checkpointer;
    use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
    use burn::backend::autodiff::grads::Gradients;
    use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
    use burn::backend::autodiff::{Autodiff, NodeId};
    use burn::backend::flex::FlexTensor;
    use burn::backend::tensor::FloatTensor;
    use burn::backend::{Flex, backend_extension};

    pub use burn::backend::Dispatch;

    #[backend_extension(Flex, Autodiff)]
    pub trait FusedMish: burn::backend::Backend {
        fn fused_mish(x: FloatTensor<Self>) -> FloatTensor<Self>;
    }

    /// dx = dy * mish'(x), on the backend that runs it.
    pub trait FusedMishGrad: FusedMish {
        fn fused_mish_backward(x: FloatTensor<Self>, dy: FloatTensor<Self>) -> FloatTensor<Self>;
    }

    impl FusedMish for Flex {
        fn fused_mish(x: FlexTensor) -> FlexTensor {
            let shape = x.layout().shape().to_vec();
            let x = values(&x);
            let y = map(&x, &x, |v, _| forward_value(v));
            tensor(y, shape)
        }
    }

    impl FusedMishGrad for Flex {
        fn fused_mish_backward(x: FlexTensor, dy: FlexTensor) -> FlexTensor {
            let d = values(&dy);
            let dx = map(&values(&x), &d, |v, d| d * derivative(v));
            tensor(dx, x.layout().shape().to_vec())
        }
    }

    #[derive(Debug)]
    struct MishBackward;

    impl<B: FusedMishGrad> Backward<B, 1> for MishBackward {
        type State = NodeId;

        fn backward(
            self,
            ops: Ops<Self::State, 1>,
            grads: &mut Gradients,
            checkpointer: &mut Checkpointer,
        ) {
            let [node_x] = ops.parents;
            let dy = grads.consume::<B>(&ops.node);
            let x = checkpointer.retrieve_node_output::<FloatTensor<B>>(ops.state);
            if let Some(node) = node_x {
                grads.register::<B>(node.id, B::fused_mish_backward(x, dy));
            }
        }
    }

    impl<B: FusedMishGrad, C: CheckpointStrategy> FusedMish for Autodiff<B, C> {
        fn fused_mish(x: FloatTensor<Self>) -> FloatTensor<Self> {
            match MishBackward
                .prepare::<C>([x.node()])
                .compute_bound()
                .stateful()
            {
                OpsKind::Tracked(mut prep) => {
                    let state = prep.checkpoint(&x);
                    prep.finish(state, B::fused_mish(x.into_primitive()))
                }
                OpsKind::UnTracked(prep) => prep.finish(B::fused_mish(x.into_primitive())),
            }
        }
    }

    #[backend_extension(Flex, Autodiff)]
    pub trait FusedAddRelu: burn::backend::Backend {
        fn fused_add_relu(a: FloatTensor<Self>, b: FloatTensor<Self>) -> FloatTensor<Self>;
    }

    /// The gradient of both summands: dy where the output is positive (or NaN), else 0.
    pub trait FusedAddReluGrad: FusedAddRelu {
        fn fused_add_relu_backward(
            y: FloatTensor<Self>,
            dy: FloatTensor<Self>,
        ) -> FloatTensor<Self>;
    }

    impl FusedAddRelu for Flex {
        fn fused_add_relu(a: FlexTensor, b: FlexTensor) -> FlexTensor {
            let shape = a.layout().shape().to_vec();
            let y = map(&values(&a), &values(&b), |a, b| relu_value(a + b));
            tensor(y, shape)
        }
    }

    impl FusedAddReluGrad for Flex {
        fn fused_add_relu_backward(y: FlexTensor, dy: FlexTensor) -> FlexTensor {
            let d = map(&values(&y), &values(&dy), relu_gate);
            tensor(d, y.layout().shape().to_vec())
        }
    }

    #[derive(Debug)]
    struct AddReluBackward;

    impl<B: FusedAddReluGrad> Backward<B, 2> for AddReluBackward {
        /// The output (shared with the next layer, which keeps it anyway).
        type State = FloatTensor<B>;

        fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
            let dy = grads.consume::<B>(&ops.node);
            let d = B::fused_add_relu_backward(ops.state, dy);
            for node in ops.parents.into_iter().flatten() {
                grads.register::<B>(node.id, d.clone());
            }
        }
    }

    impl<B: FusedAddReluGrad, C: CheckpointStrategy> FusedAddRelu for Autodiff<B, C> {
        fn fused_add_relu(a: FloatTensor<Self>, b: FloatTensor<Self>) -> FloatTensor<Self> {
            match AddReluBackward
                .prepare::<C>([a.node(), b.node()])
                .compute_bound()
                .stateful()
            {
                OpsKind::Tracked(prep) => {
                    let y = B::fused_add_relu(a.into_primitive(), b.into_primitive());
                    prep.finish(y.clone(), y)
                }
                OpsKind::UnTracked(prep) => {
                    prep.finish(B::fused_add_relu(a.into_primitive(), b.into_primitive()))
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, TensorData};

    fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data()
            .convert::<f32>()
            .as_slice::<f32>()
            .unwrap()
            .to_vec()
    }

    #[test]
    fn fused_mish_matches_burns_composition_and_its_gradient() {
        let d = Device::flex().autodiff();
        let xs: Vec<f32> = (0..301).map(|i| (i as f32 - 150.0) * 0.2).collect(); // -30 .. 30
        let run = |burn: bool| {
            let x = Tensor::<2>::from_data(TensorData::new(xs.clone(), [7, 43]), &d).require_grad();
            let y = if burn {
                burn::tensor::activation::mish(x.clone())
            } else {
                mish(x.clone())
            };
            let r = Tensor::<2>::from_data(
                TensorData::new(
                    (0..301).map(|i| (i % 7) as f32 - 3.0).collect::<Vec<_>>(),
                    [7, 43],
                ),
                &d,
            );
            let g = (y.clone() * r).sum().backward();
            (values(y), values(x.grad(&g).unwrap()))
        };
        let ((y, gx), (ry, rgx)) = (run(false), run(true));
        for i in 0..xs.len() {
            let tol = 1e-5 * (1.0 + ry[i].abs());
            assert!(
                (y[i] - ry[i]).abs() <= tol,
                "mish({}) {} vs {}",
                xs[i],
                y[i],
                ry[i]
            );
            let tol = 1e-4 * (1.0 + rgx[i].abs());
            assert!(
                (gx[i] - rgx[i]).abs() <= tol,
                "mish'({}) {} vs {}",
                xs[i],
                gx[i],
                rgx[i]
            );
        }
    }

    /// The fused residual ReLU against burn's `relu(a + b)`: output and both gradients, on sums
    /// of either sign, exact zeros and a NaN (kept by both), at a length above the parallel
    /// threshold so that the chunked path runs too.
    #[test]
    fn fused_add_relu_matches_burns_composition_and_its_gradient() {
        let d = Device::flex().autodiff();
        for n in [37, 3 * crate::norm::PARALLEL_FROM + 5] {
            let a: Vec<f32> = (0..n)
                .map(|i| ((i * 37) % 101) as f32 / 10.0 - 5.0)
                .collect();
            let mut b: Vec<f32> = (0..n)
                .map(|i| ((i * 53) % 89) as f32 / 10.0 - 4.4)
                .collect();
            b[3] = -a[3]; // a sum of exactly zero: no gradient
            b[5] = f32::NAN;
            let r: Vec<f32> = (0..n).map(|i| (i % 7) as f32 - 3.0).collect();
            let run = |burn: bool| {
                let t = |v: &[f32]| Tensor::<1>::from_data(TensorData::new(v.to_vec(), [n]), &d);
                let (ta, tb) = (t(&a).require_grad(), t(&b).require_grad());
                let y = match burn {
                    true => burn::tensor::activation::relu(ta.clone() + tb.clone()),
                    false => add_relu(ta.clone(), tb.clone()),
                };
                let g = (y.clone() * t(&r)).sum().backward();
                [
                    values(y),
                    values(ta.grad(&g).unwrap()),
                    values(tb.grad(&g).unwrap()),
                ]
            };
            let (fused, reference) = (run(false), run(true));
            for (k, what) in ["y", "da", "db"].iter().enumerate() {
                for i in 0..n {
                    let (x, y) = (fused[k][i], reference[k][i]);
                    assert!(
                        x == y || (x.is_nan() && y.is_nan()),
                        "n {n} {what}[{i}]: {x} vs {y}"
                    );
                }
            }
            assert_eq!(fused[0][3], 0.0);
            assert_eq!(fused[1][3], 0.0);
            assert!(fused[0][5].is_nan());
            assert!(fused[0].iter().filter(|&&v| v == 0.0).count() > n / 4);
        }
    }

    #[test]
    fn add_relu_gradient_matches_finite_differences() {
        let d = Device::flex().autodiff();
        let a = [0.7f32, -1.2, 0.3, 2.0, -0.4];
        let b = [0.5f32, 0.4, -0.9, -0.6, 1.1];
        let r = [1.5f64, -0.5, 2.0, 0.25, -1.0];
        let loss =
            |a: &[f64], b: &[f64]| -> f64 { (0..5).map(|i| r[i] * (a[i] + b[i]).max(0.0)).sum() };
        let t = |v: &[f32]| Tensor::<1>::from_data(TensorData::new(v.to_vec(), [5]), &d);
        let (ta, tb) = (t(&a).require_grad(), t(&b).require_grad());
        let rt = Tensor::<1>::from_data(TensorData::new(r.map(|v| v as f32).to_vec(), [5]), &d);
        let g = (add_relu(ta.clone(), tb.clone()) * rt).sum().backward();
        let (ga, gb) = (values(ta.grad(&g).unwrap()), values(tb.grad(&g).unwrap()));
        let (a0, b0) = (a.map(|v| v as f64), b.map(|v| v as f64));
        let h = 1e-3;
        for j in 0..5 {
            let (mut up, mut down) = (a0, a0);
            up[j] += h;
            down[j] -= h;
            let fd_a = (loss(&up, &b0) - loss(&down, &b0)) / (2.0 * h);
            let (mut up, mut down) = (b0, b0);
            up[j] += h;
            down[j] -= h;
            let fd_b = (loss(&a0, &up) - loss(&a0, &down)) / (2.0 * h);
            assert!(
                (ga[j] as f64 - fd_a).abs() < 1e-3,
                "da[{j}]: {} vs {fd_a}",
                ga[j]
            );
            assert!(
                (gb[j] as f64 - fd_b).abs() < 1e-3,
                "db[{j}]: {} vs {fd_b}",
                gb[j]
            );
        }
    }

    #[test]
    fn derivative_matches_finite_differences() {
        for x in [-8.0f32, -1.3, -0.2, 0.0, 0.4, 1.1, 3.7, 19.0, 25.0] {
            let h = 1e-2f64;
            let f = |v: f64| v * (v.exp().ln_1p()).tanh();
            let fd = (f(x as f64 + h) - f(x as f64 - h)) / (2.0 * h);
            assert!(
                (derivative(x) as f64 - fd).abs() < 1e-3,
                "mish'({x}) {} vs {fd}",
                derivative(x)
            );
            assert!((forward_value(x) as f64 - f(x as f64)).abs() < 1e-5 * (1.0 + x.abs() as f64));
        }
    }
}
