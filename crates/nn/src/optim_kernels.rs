//! A one-pass CPU kernel for the optimiser's per-parameter update, on flat tensors without
//! autodiff: AdamW's moments (in place) and parameter in one pass instead of about ten tensor
//! ops, each an allocation and a pass over memory. Where it does not apply (another device,
//! another dtype) the caller composes tensor ops. (The EMA blend is two burn ops that already
//! run in place; a fused version measured no faster.)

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
/// Takes the moments by value: when the caller holds no other reference they are updated in
/// place. Returns them unchanged in `Err` where the fused path does not apply.
#[allow(clippy::type_complexity, clippy::result_large_err)] // tensors are handles
pub fn adamw(
    p: &Tensor<1>,
    g: &Tensor<1>,
    m: Tensor<1>,
    v: Tensor<1>,
    s: AdamScalars,
) -> Result<(Tensor<1>, Tensor<1>, Tensor<1>), (Tensor<1>, Tensor<1>)> {
    if !applies(&[p, g, &m, &v]) {
        return Err((m, v));
    }
    use fused::FusedOptim;
    let s = [s.b1, s.b2, s.step_size, s.bc2_sqrt, s.eps, s.decay, s.clip];
    let (p2, m2, v2) = fused::Dispatch::fused_adamw(
        p.clone().into_dispatch(),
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

const CHUNK: usize = 1 << 15;

mod fused {
    use super::CHUNK;
    use crate::flex::{owned, tensor, values};
    use burn::backend::flex::FlexTensor;
    use burn::backend::tensor::FloatTensor;
    use burn::backend::{Flex, backend_extension};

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
    }

    impl FusedOptim for Flex {
        fn fused_adamw(
            p: FlexTensor,
            g: FlexTensor,
            m: FlexTensor,
            v: FlexTensor,
            s: [f32; 7],
        ) -> (FlexTensor, FlexTensor, FlexTensor) {
            use rayon::prelude::*;
            let [b1, b2, step_size, bc2_sqrt, eps, decay, clip] = s;
            let (mut m, mut v) = (owned(m), owned(v));
            let (pv, gv) = (values(&p), values(&g));
            let mut out = vec![0.0f32; pv.len()];
            type Item<'a> = (
                ((&'a mut [f32], &'a mut [f32]), &'a mut [f32]),
                (&'a [f32], &'a [f32]),
            );
            let chunk = |(((o, m), v), (p, g)): Item| {
                for i in 0..o.len() {
                    let gi = g[i] * clip;
                    m[i] = m[i] * b1 + gi * (1.0 - b1);
                    v[i] = v[i] * b2 + gi * gi * (1.0 - b2);
                    o[i] = p[i] * decay - m[i] / (v[i].sqrt() / bc2_sqrt + eps) * step_size;
                }
            };
            let (ms, vs) = (m.storage_mut::<f32>(), v.storage_mut::<f32>());
            if pv.len() < CHUNK {
                chunk((((&mut out[..], ms), vs), (&pv[..], &gv[..])));
            } else {
                out.par_chunks_mut(CHUNK)
                    .zip(ms.par_chunks_mut(CHUNK))
                    .zip(vs.par_chunks_mut(CHUNK))
                    .zip(pv.par_chunks(CHUNK).zip(gv.par_chunks(CHUNK)))
                    .for_each(chunk);
            }
            let n = out.len();
            (tensor(out, vec![n]), m, v)
        }
    }
}
