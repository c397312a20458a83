//! One-pass CPU kernels for the per-parameter updates of a step, on flat tensors without
//! autodiff: AdamW's moments and parameter, and the EMA blend, each in one pass over memory
//! and in place where the caller holds the only handle, instead of chains of tensor ops, each
//! an allocation and a pass. Allocation is what costs at the paper model's size: a fresh 1 GB
//! buffer is faulted in page by page (the composed EMA took 1.4 s a step there, PyTorch's
//! in-place one 0.2 s). Where a kernel does not apply (another device, another dtype) the
//! caller composes tensor ops.

use burn::tensor::Tensor;

/// Scalars of one AdamW step, PyTorch's update: p <- p * decay - step_size * m / (sqrt(v) /
/// bc2_sqrt + eps) after m <- b1 m + (1 - b1) g and v <- b2 v + (1 - b2) g^2, with g scaled by
/// `clip` first.
#[derive(Clone, Copy, Debug)]
pub struct AdamScalars {
    /// First-moment decay.
    pub b1: f32,
    /// Second-moment decay.
    pub b2: f32,
    /// lr / (1 - b1^t).
    pub step_size: f32,
    /// sqrt(1 - b2^t).
    pub bc2_sqrt: f32,
    /// Adam epsilon.
    pub eps: f32,
    /// 1 - lr * weight_decay.
    pub decay: f32,
    /// Gradient scale from global-norm clipping (1 when not clipping).
    pub clip: f32,
}

fn applies(ts: &[&Tensor<1>]) -> bool {
    ts.iter()
        .all(|t| !t.is_autodiff() && crate::flex::on_flex(&t.device(), t.dtype()))
}

/// (p', m', v') of one AdamW step; `m`, `v` are the moments before the step (zeros at the
/// first step).
///
/// Takes the parameter and the moments by value: when the caller holds no other reference
/// they are updated in place. Returns them unchanged in `Err` where the fused path does not
/// apply.
#[allow(clippy::type_complexity, clippy::result_large_err)] // tensors are handles
pub fn adamw(
    p: Tensor<1>,
    g: &Tensor<1>,
    m: Tensor<1>,
    v: Tensor<1>,
    s: AdamScalars,
) -> Result<(Tensor<1>, Tensor<1>, Tensor<1>), (Tensor<1>, Tensor<1>, Tensor<1>)> {
    if !applies(&[&p, g, &m, &v]) {
        return Err((p, m, v));
    }
    use fused::FusedOptim;
    let s = [s.b1, s.b2, s.step_size, s.bc2_sqrt, s.eps, s.decay, s.clip];
    let (p2, m2, v2) = fused::Dispatch::fused_adamw(
        p.into_dispatch(),
        g.clone().into_dispatch(),
        m.into_dispatch(),
        v.into_dispatch(),
        s,
    );
    Ok((
        Tensor::from_dispatch(p2),
        Tensor::from_dispatch(m2),
        Tensor::from_dispatch(v2),
    ))
}

/// `e * decay + p * (1 - decay)`, in place on `e` when the caller holds its only handle;
/// `e` back in `Err` where the fused path does not apply.
#[allow(clippy::result_large_err)] // tensors are handles
pub fn ema(e: Tensor<1>, p: &Tensor<1>, decay: f32) -> Result<Tensor<1>, Tensor<1>> {
    if !applies(&[&e, p]) {
        return Err(e);
    }
    use fused::FusedOptim;
    Ok(Tensor::from_dispatch(fused::Dispatch::fused_ema(
        e.into_dispatch(),
        p.clone().into_dispatch(),
        decay,
    )))
}

/// The sum of the squares of `t`'s values, without the squared copy that composed ops make;
/// `None` where the kernel does not apply. Chunks of a fixed size are summed in f64 and added
/// in order, so the result does not depend on the number of threads.
pub fn sum_squares(t: &Tensor<1>) -> Option<f64> {
    if !applies(&[t]) {
        return None;
    }
    use fused::FusedOptim;
    Some(fused::Dispatch::fused_sum_squares(
        t.clone().into_dispatch(),
    ))
}

const CHUNK: usize = 1 << 15;

mod fused {
    use super::CHUNK;
    use crate::flex::{owned, values};
    use burn::backend::flex::FlexTensor;
    use burn::backend::tensor::FloatTensor;
    use burn::backend::{Flex, backend_extension};
    use rayon::prelude::*;

    pub use burn::backend::Dispatch;

    #[backend_extension(Flex)]
    pub trait FusedOptim: burn::backend::Backend {
        fn fused_adamw(
            p: FloatTensor<Self>,
            g: FloatTensor<Self>,
            m: FloatTensor<Self>,
            v: FloatTensor<Self>,
            scalars: [f32; 7],
        ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
        fn fused_ema(e: FloatTensor<Self>, p: FloatTensor<Self>, decay: f32) -> FloatTensor<Self>;
        fn fused_sum_squares(t: FloatTensor<Self>) -> f64;
    }

    impl FusedOptim for Flex {
        fn fused_adamw(
            p: FlexTensor,
            g: FlexTensor,
            m: FlexTensor,
            v: FlexTensor,
            s: [f32; 7],
        ) -> (FlexTensor, FlexTensor, FlexTensor) {
            let [b1, b2, step_size, bc2_sqrt, eps, decay, clip] = s;
            let (mut p, mut m, mut v) = (owned(p), owned(m), owned(v));
            let gv = values(&g);
            let (ps, ms, vs) = (
                p.storage_mut::<f32>(),
                m.storage_mut::<f32>(),
                v.storage_mut::<f32>(),
            );
            // ((parameter, first moment), second moment), gradient: one chunk of each.
            type Chunk<'a> = (((&'a mut [f32], &'a mut [f32]), &'a mut [f32]), &'a [f32]);
            let chunk = |(((p, m), v), g): Chunk| {
                crate::simd::wide(
                    #[inline(always)]
                    || {
                        let it = p.iter_mut().zip(m.iter_mut()).zip(v.iter_mut()).zip(g);
                        for (((p, m), v), &g) in it {
                            let gi = g * clip;
                            *m = *m * b1 + gi * (1.0 - b1);
                            *v = *v * b2 + gi * gi * (1.0 - b2);
                            *p = *p * decay - *m / (v.sqrt() / bc2_sqrt + eps) * step_size;
                        }
                    },
                )
            };
            if ps.len() < CHUNK {
                chunk((((ps, ms), vs), &gv[..]));
            } else {
                ps.par_chunks_mut(CHUNK)
                    .zip(ms.par_chunks_mut(CHUNK))
                    .zip(vs.par_chunks_mut(CHUNK))
                    .zip(gv.par_chunks(CHUNK))
                    .for_each(chunk);
            }
            (p, m, v)
        }

        fn fused_ema(e: FlexTensor, p: FlexTensor, decay: f32) -> FlexTensor {
            let mut e = owned(e);
            let pv = values(&p);
            let es = e.storage_mut::<f32>();
            let chunk = |(e, p): (&mut [f32], &[f32])| {
                crate::simd::wide(
                    #[inline(always)]
                    || {
                        for (e, &p) in e.iter_mut().zip(p) {
                            *e = *e * decay + p * (1.0 - decay);
                        }
                    },
                )
            };
            if es.len() < CHUNK {
                chunk((es, &pv[..]));
            } else {
                es.par_chunks_mut(CHUNK)
                    .zip(pv.par_chunks(CHUNK))
                    .for_each(chunk);
            }
            e
        }

        fn fused_sum_squares(t: FlexTensor) -> f64 {
            let v = values(&t);
            let chunk = |c: &[f32]| c.iter().map(|&x| x as f64 * x as f64).sum::<f64>();
            let partial: Vec<f64> = if v.len() < CHUNK {
                vec![chunk(&v)]
            } else {
                v.par_chunks(CHUNK).map(chunk).collect()
            };
            partial.iter().sum()
        }
    }
}
