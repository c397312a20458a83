//! GroupNorm, alone or followed by a ReLU, as one fused kernel per pass on the CPU.
//!
//! burn composes GroupNorm from a dozen tensor ops (reshape, mean, variance, broadcasts, affine),
//! each a pass over memory with its own allocation and autodiff node; on the decoders' 64 x 64
//! maps that is 8x PyTorch's time forward and 7x backward (`manirep bench ops`). Here the forward
//! is one pass for the statistics and one for the output, the backward two passes, parallel over
//! (sample, group) blocks, through a burn backend extension with a handwritten backward pass.
//! A following ReLU (every conv-GN-ReLU of the trunks and decoders) is applied in the output
//! pass and its mask in the backward passes. Other devices and non-affine norms take burn's
//! module.

use crate::act::{relu_gate, relu_value};
use crate::flex::filled;
use crate::profile::{OpShape, note};
use crate::simd;
use burn::nn::GroupNorm;
use burn::tensor::{DType, Device, Tensor};
use std::mem::MaybeUninit;

/// `norm.forward(x)` for x (N, C, ...), fused on the flex device.
pub fn group_norm<const D: usize>(norm: &GroupNorm, x: Tensor<D>) -> Tensor<D> {
    normalize(norm, x, false)
}

/// `relu(norm.forward(x))`, one kernel on the flex device: the ReLU and its gradient mask run
/// inside GroupNorm's passes instead of as two more single-threaded passes over the tensor.
pub fn group_norm_relu<const D: usize>(norm: &GroupNorm, x: Tensor<D>) -> Tensor<D> {
    normalize(norm, x, true)
}

fn normalize<const D: usize>(norm: &GroupNorm, x: Tensor<D>, relu: bool) -> Tensor<D> {
    note(|| OpShape::GroupNorm {
        x: x.dims().to_vec(),
        groups: norm.num_groups,
    });
    match (&norm.gamma, &norm.beta) {
        (Some(gamma), Some(beta)) if fused_applies(&x.device(), x.dtype()) => {
            use fused::FusedGroupNorm;
            Tensor::from_dispatch(fused::Dispatch::fused_group_norm(
                x.into_dispatch(),
                gamma.val().into_dispatch(),
                beta.val().into_dispatch(),
                Norm {
                    groups: norm.num_groups,
                    eps: norm.epsilon,
                    relu,
                },
            ))
        }
        _ if relu => burn::tensor::activation::relu(norm.forward(x)),
        _ => norm.forward(x),
    }
}

/// What a fused GroupNorm computes besides its tensors.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Norm {
    groups: usize,
    eps: f64,
    /// A ReLU on the output.
    relu: bool,
}

static FORCE_BURN: crate::flex::Switch = crate::flex::Switch::off();

/// Route later GroupNorms to burn's composed module (`true`) or back to the fused kernel; for
/// side-by-side measurements and tests in one process.
pub fn force_burn_group_norm(on: bool) {
    FORCE_BURN.set(on);
}

fn fused_applies(device: &Device, dtype: DType) -> bool {
    !FORCE_BURN.is_on() && crate::flex::on_flex(device, dtype)
}

/// Tensors smaller than this run on the calling thread: waking the thread pool costs more
/// than the work (GroupNorm runs ~35 times per U-Net call at batch 1 in inference).
pub(crate) const PARALLEL_FROM: usize = 1 << 15;

/// Block geometry: `n` samples of `c` channels of `s` values, `groups` groups per sample.
#[derive(Clone, Copy, Debug)]
struct Blocks {
    n: usize,
    c: usize,
    s: usize,
    groups: usize,
}

impl Blocks {
    fn of(dims: &[usize], groups: usize) -> Self {
        assert!(
            dims.len() >= 2,
            "group norm needs (N, C, ...), got {dims:?}"
        );
        let c = dims[1];
        assert!(
            groups > 0 && c.is_multiple_of(groups),
            "group norm: {c} channels in {groups} groups"
        );
        Self {
            n: dims[0],
            c,
            s: dims[2..].iter().product(),
            groups,
        }
    }
    /// Values per (sample, group) block.
    fn len(&self) -> usize {
        self.c / self.groups * self.s
    }
}

/// Mean and 1 / sqrt(variance + eps) of one block (biased variance, as PyTorch and burn), in
/// two passes (mean, then squared deviations) so that a large mean costs no precision.
/// (This and the helpers below inline into [`simd::wide`]'s vector code.)
#[inline(always)]
fn stats(block: &[f32], eps: f64) -> (f32, f32) {
    let m = block.len() as f64;
    let mean = lane_sum(block, |v| v) / m;
    let mf = mean as f32;
    let var = lane_sum(block, |v| (v - mf) * (v - mf)) / m;
    (mf, (1.0 / (var + eps).sqrt()) as f32)
}

/// Sum of `f(v)` over `v`: 16 f32 lanes (which the compiler vectorises) per run of 4096
/// values, runs added in f64.
#[inline(always)]
fn lane_sum(v: &[f32], f: impl Fn(f32) -> f32) -> f64 {
    let mut total = 0.0f64;
    for run in v.chunks(4096) {
        let mut lanes = [0.0f32; 16];
        let mut chunks = run.chunks_exact(16);
        for c in &mut chunks {
            for (l, &x) in lanes.iter_mut().zip(c) {
                *l += f(x);
            }
        }
        let tail: f32 = chunks.remainder().iter().map(|&x| f(x)).sum();
        total += lanes.iter().map(|&l| l as f64).sum::<f64>() + tail as f64;
    }
    total
}

/// (sum of dy, sum of dy * xhat) over one channel's values, dy passed through `gate(x, dy)`
/// first (the fused ReLU's mask, or the identity).
#[inline(always)]
fn channel_sums(
    x: &[f32],
    dy: &[f32],
    mean: f32,
    rstd: f32,
    gate: impl Fn(f32, f32) -> f32,
) -> (f64, f64) {
    if x.len() < 16 {
        // The U-Net's shortest maps (4 or 8 steps): lanes would cost more than the sums.
        let (mut d, mut dx) = (0.0f32, 0.0f32);
        for (&a, &b) in x.iter().zip(dy) {
            let b = gate(a, b);
            d += b;
            dx += b * ((a - mean) * rstd);
        }
        return (d as f64, dx as f64);
    }
    let (mut total_d, mut total_dx) = (0.0f64, 0.0f64);
    for (xr, dr) in x.chunks(4096).zip(dy.chunks(4096)) {
        let (mut ld, mut ldx) = ([0.0f32; 16], [0.0f32; 16]);
        let (mut xc, mut dc) = (xr.chunks_exact(16), dr.chunks_exact(16));
        for (a, b) in (&mut xc).zip(&mut dc) {
            for i in 0..16 {
                let g = gate(a[i], b[i]);
                ld[i] += g;
                ldx[i] += g * ((a[i] - mean) * rstd);
            }
        }
        for (&a, &b) in xc.remainder().iter().zip(dc.remainder()) {
            let b = gate(a, b);
            ld[0] += b;
            ldx[0] += b * ((a - mean) * rstd);
        }
        total_d += ld.iter().map(|&l| l as f64).sum::<f64>();
        total_dx += ldx.iter().map(|&l| l as f64).sum::<f64>();
    }
    (total_d, total_dx)
}

/// Mean and 1 / sqrt(variance + eps) of every (sample, group) block, in block order: the
/// forward pass keeps them for the backward pass, which then reads x twice instead of four times.
type Stats = Vec<[f32; 2]>;

/// The affine map of channel `c` of a block with statistics (mean, rstd): y = x * scale + shift.
/// The forward pass and the ReLU mask of the backward pass compute y from it alike, so the mask
/// sees the forward's values bit for bit.
#[inline(always)]
fn affine(gamma: &[f32], beta: &[f32], c: usize, mean: f32, rstd: f32) -> (f32, f32) {
    let scale = rstd * gamma[c];
    (scale, beta[c] - mean * scale)
}

fn forward(x: &[f32], gamma: &[f32], beta: &[f32], b: Blocks, norm: Norm) -> (Vec<f32>, Stats) {
    match norm.relu {
        true => forward_with::<true>(x, gamma, beta, b, norm.eps),
        false => forward_with::<false>(x, gamma, beta, b, norm.eps),
    }
}

fn forward_with<const RELU: bool>(
    x: &[f32],
    gamma: &[f32],
    beta: &[f32],
    b: Blocks,
    eps: f64,
) -> (Vec<f32>, Stats) {
    use rayon::prelude::*;
    let mut st = vec![[0.0f32; 2]; b.n * b.groups];
    let cg = b.c / b.groups;
    type Item<'a> = (
        usize,
        ((&'a mut [MaybeUninit<f32>], &'a [f32]), &'a mut [f32; 2]),
    );
    let block = |(i, ((yb, xb), sb)): Item| {
        simd::wide(
            #[inline(always)]
            || {
                let (mean, rstd) = stats(xb, eps);
                *sb = [mean, rstd];
                let c0 = (i % b.groups) * cg;
                for (k, (yc, xc)) in yb.chunks_mut(b.s).zip(xb.chunks(b.s)).enumerate() {
                    let (scale, shift) = affine(gamma, beta, c0 + k, mean, rstd);
                    for (o, &v) in yc.iter_mut().zip(xc) {
                        let y = v * scale + shift;
                        o.write(if RELU { relu_value(y) } else { y });
                    }
                }
            },
        )
    };
    let fill = |y: &mut [MaybeUninit<f32>]| {
        if x.len() < PARALLEL_FROM {
            y.chunks_mut(b.len())
                .zip(x.chunks(b.len()))
                .zip(st.iter_mut())
                .enumerate()
                .for_each(block);
        } else {
            y.par_chunks_mut(b.len())
                .zip(x.par_chunks(b.len()))
                .zip(st.par_iter_mut())
                .enumerate()
                .for_each(block);
        }
    };
    // SAFETY: the blocks cover y, and each block writes each of its values.
    let y = unsafe { filled(x.len(), fill) };
    (y, st)
}

/// (dx, dgamma, dbeta) of y = GroupNorm(x) * gamma + beta (and its ReLU where `norm.relu`) for
/// upstream gradient dy, with the forward pass's statistics.
fn backward(
    x: &[f32],
    [gamma, beta]: [&[f32]; 2],
    dy: &[f32],
    st: &[[f32; 2]],
    b: Blocks,
    norm: Norm,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    match norm.relu {
        true => backward_with::<true>(x, [gamma, beta], dy, st, b),
        false => backward_with::<false>(x, [gamma, beta], dy, st, b),
    }
}

fn backward_with<const RELU: bool>(
    x: &[f32],
    [gamma, beta]: [&[f32]; 2],
    dy: &[f32],
    st: &[[f32; 2]],
    b: Blocks,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    use rayon::prelude::*;
    let cg = b.c / b.groups;
    // Per block and channel: sum(dy) and sum(dy * xhat), reduced over samples afterwards.
    let mut partial = vec![[0.0f64; 2]; b.n * b.c];
    type Item<'a> = (
        usize,
        (
            ((&'a mut [MaybeUninit<f32>], &'a [f32]), &'a [f32]),
            &'a mut [[f64; 2]],
        ),
    );
    let block = |(i, (((dxb, xb), dyb), part)): Item| {
        simd::wide(
            #[inline(always)]
            || {
                let [mean, rstd] = st[i];
                let c0 = (i % b.groups) * cg;
                // dy through the ReLU's mask, from the output the forward pass computed.
                let gate = |c: usize| {
                    let (scale, shift) = affine(gamma, beta, c, mean, rstd);
                    move |v: f32, d: f32| {
                        if RELU {
                            relu_gate(v * scale + shift, d)
                        } else {
                            d
                        }
                    }
                };
                // With g = dy * gamma: dx = rstd * (g - mean(g) - xhat * mean(g * xhat)).
                let (mut sum_g, mut sum_gx) = (0.0f64, 0.0f64);
                for (k, (xc, dyc)) in xb.chunks(b.s).zip(dyb.chunks(b.s)).enumerate() {
                    let (sd, sdx) = channel_sums(xc, dyc, mean, rstd, gate(c0 + k));
                    part[k] = [sd, sdx];
                    let g = gamma[c0 + k] as f64;
                    sum_g += g * sd;
                    sum_gx += g * sdx;
                }
                let m = b.len() as f64;
                let (mean_g, mean_gx) = ((sum_g / m) as f32, (sum_gx / m) as f32);
                for (k, ((dxc, xc), dyc)) in dxb
                    .chunks_mut(b.s)
                    .zip(xb.chunks(b.s))
                    .zip(dyb.chunks(b.s))
                    .enumerate()
                {
                    let g = gamma[c0 + k];
                    let gate = gate(c0 + k);
                    for ((o, &v), &d) in dxc.iter_mut().zip(xc).zip(dyc) {
                        let xhat = (v - mean) * rstd;
                        o.write(rstd * (gate(v, d) * g - mean_g - xhat * mean_gx));
                    }
                }
            },
        )
    };
    let len = b.len();
    let fill = |dx: &mut [MaybeUninit<f32>]| {
        if x.len() < PARALLEL_FROM {
            dx.chunks_mut(len)
                .zip(x.chunks(len))
                .zip(dy.chunks(len))
                .zip(partial.chunks_mut(cg))
                .enumerate()
                .for_each(block);
        } else {
            dx.par_chunks_mut(len)
                .zip(x.par_chunks(len))
                .zip(dy.par_chunks(len))
                .zip(partial.par_chunks_mut(cg))
                .enumerate()
                .for_each(block);
        }
    };
    // SAFETY: the blocks cover dx, and each block writes each of its values.
    let dx = unsafe { filled(x.len(), fill) };
    let (mut dgamma, mut dbeta) = (vec![0.0f64; b.c], vec![0.0f64; b.c]);
    for (i, p) in partial.iter().enumerate() {
        dbeta[i % b.c] += p[0];
        dgamma[i % b.c] += p[1];
    }
    let f32s = |v: Vec<f64>| v.into_iter().map(|x| x as f32).collect();
    (dx, f32s(dgamma), f32s(dbeta))
}

mod fused {
    use super::{Blocks, Norm, Stats, backward, forward};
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
    pub trait FusedGroupNorm: burn::backend::Backend {
        fn fused_group_norm(
            x: FloatTensor<Self>,
            gamma: FloatTensor<Self>,
            beta: FloatTensor<Self>,
            norm: Norm,
        ) -> FloatTensor<Self>;
    }

    /// The passes autodiff runs on the backend underneath: the forward keeping its statistics,
    /// and the backward from them, (dx, dgamma, dbeta).
    pub trait FusedGroupNormGrad: FusedGroupNorm {
        fn fused_group_norm_with_stats(
            x: FloatTensor<Self>,
            gamma: FloatTensor<Self>,
            beta: FloatTensor<Self>,
            norm: Norm,
        ) -> (FloatTensor<Self>, Stats);
        fn fused_group_norm_backward(
            x: FloatTensor<Self>,
            affine: [FloatTensor<Self>; 2],
            dy: FloatTensor<Self>,
            stats: &[[f32; 2]],
            norm: Norm,
        ) -> [FloatTensor<Self>; 3];
    }

    impl FusedGroupNorm for Flex {
        fn fused_group_norm(
            x: FlexTensor,
            gamma: FlexTensor,
            beta: FlexTensor,
            norm: Norm,
        ) -> FlexTensor {
            Self::fused_group_norm_with_stats(x, gamma, beta, norm).0
        }
    }

    impl FusedGroupNormGrad for Flex {
        fn fused_group_norm_with_stats(
            x: FlexTensor,
            gamma: FlexTensor,
            beta: FlexTensor,
            norm: Norm,
        ) -> (FlexTensor, Stats) {
            let dims = x.layout().shape().to_vec();
            let b = Blocks::of(&dims, norm.groups);
            let (y, st) = forward(&values(&x), &values(&gamma), &values(&beta), b, norm);
            (tensor(y, dims), st)
        }

        fn fused_group_norm_backward(
            x: FlexTensor,
            [gamma, beta]: [FlexTensor; 2],
            dy: FlexTensor,
            stats: &[[f32; 2]],
            norm: Norm,
        ) -> [FlexTensor; 3] {
            let dims = x.layout().shape().to_vec();
            let b = Blocks::of(&dims, norm.groups);
            let affine = [&values(&gamma)[..], &values(&beta)[..]];
            let (dx, dg, db) = backward(&values(&x), affine, &values(&dy), stats, b, norm);
            [
                tensor(dx, dims),
                tensor(dg, vec![b.c]),
                tensor(db, vec![b.c]),
            ]
        }
    }

    #[derive(Debug)]
    struct GroupNormBackward;

    impl<B: FusedGroupNormGrad> Backward<B, 3> for GroupNormBackward {
        type State = ([NodeId; 3], Norm, Stats);

        fn backward(
            self,
            ops: Ops<Self::State, 3>,
            grads: &mut Gradients,
            checkpointer: &mut Checkpointer,
        ) {
            let [node_x, node_gamma, node_beta] = ops.parents;
            let dy = grads.consume::<B>(&ops.node);
            let ([x_id, gamma_id, beta_id], norm, stats) = ops.state;
            let x = checkpointer.retrieve_node_output::<FloatTensor<B>>(x_id);
            let gamma = checkpointer.retrieve_node_output::<FloatTensor<B>>(gamma_id);
            let beta = checkpointer.retrieve_node_output::<FloatTensor<B>>(beta_id);
            let [dx, dgamma, dbeta] =
                B::fused_group_norm_backward(x, [gamma, beta], dy, &stats, norm);
            for (node, g) in [(node_x, dx), (node_gamma, dgamma), (node_beta, dbeta)] {
                if let Some(node) = node {
                    grads.register::<B>(node.id, g);
                }
            }
        }
    }

    impl<B: FusedGroupNormGrad, C: CheckpointStrategy> FusedGroupNorm for Autodiff<B, C> {
        fn fused_group_norm(
            x: FloatTensor<Self>,
            gamma: FloatTensor<Self>,
            beta: FloatTensor<Self>,
            norm: Norm,
        ) -> FloatTensor<Self> {
            match GroupNormBackward
                .prepare::<C>([x.node(), gamma.node(), beta.node()])
                .compute_bound()
                .stateful()
            {
                OpsKind::Tracked(mut prep) => {
                    let ids = [
                        prep.checkpoint(&x),
                        prep.checkpoint(&gamma),
                        prep.checkpoint(&beta),
                    ];
                    let (y, stats) = B::fused_group_norm_with_stats(
                        x.into_primitive(),
                        gamma.into_primitive(),
                        beta.into_primitive(),
                        norm,
                    );
                    prep.finish((ids, norm, stats), y)
                }
                OpsKind::UnTracked(prep) => prep.finish(B::fused_group_norm(
                    x.into_primitive(),
                    gamma.into_primitive(),
                    beta.into_primitive(),
                    norm,
                )),
            }
        }
    }
}
