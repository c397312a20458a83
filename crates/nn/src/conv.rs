//! 2-D convolutions: oneDNN's kernels on the CPU where the library is present, burn's otherwise.
//!
//! burn-flex runs convolutions as im2col + GEMM, its weight gradients 3-10x slower than
//! PyTorch's oneDNN path. This module routes a convolution on the `flex` device (with or without
//! autodiff) to oneDNN (`manirep-dnnl`) through a burn backend extension with a handwritten
//! backward pass (oneDNN's backward-data and backward-weights primitives); other devices, shapes
//! oneDNN rejects, and `MANIREP_CONV=burn` take burn's own `conv2d`. The bias is the
//! primitive's own (added in the forward pass, its gradient from the weight pass).

use burn::module::{Module, Param};
use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2dConfig;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Tensor};

/// Conv2d(cin, cout, k x k, stride, padding) with weight (cout, cin, k, k) and optional bias;
/// parameters named and initialised as burn's `Conv2d` (PyTorch's layout).
#[derive(Module, Debug)]
pub struct Conv2d {
    weight: Param<Tensor<4>>,
    bias: Option<Param<Tensor<1>>>,
    stride: usize,
    padding: usize,
}

impl Conv2d {
    /// Square kernel `k`, symmetric zero padding.
    pub fn new(
        [cin, cout]: [usize; 2],
        k: usize,
        stride: usize,
        padding: usize,
        bias: bool,
        device: &Device,
    ) -> Self {
        let c = Conv2dConfig::new([cin, cout], [k, k])
            .with_stride([stride, stride])
            .with_padding(PaddingConfig2d::Explicit(
                padding, padding, padding, padding,
            ))
            .with_bias(bias)
            .init(device);
        Self {
            weight: c.weight,
            bias: c.bias,
            stride,
            padding,
        }
    }

    /// (B, Cin, H, W) -> (B, Cout, Ho, Wo).
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        conv2d(
            x,
            self.weight.val(),
            self.bias.as_ref().map(|b| b.val()),
            self.stride,
            self.padding,
        )
    }
}

/// `conv2d(x, w) + b` with square stride and symmetric padding, on oneDNN where it can run.
pub fn conv2d(
    x: Tensor<4>,
    w: Tensor<4>,
    bias: Option<Tensor<1>>,
    stride: usize,
    padding: usize,
) -> Tensor<4> {
    crate::profile::note(|| crate::profile::OpShape::Conv2d {
        x: x.dims(),
        w: w.dims(),
        stride,
        padding,
    });
    match fast::plan(&x, &w, bias.is_some(), [stride; 2], [padding; 2]) {
        Some(geometry) => fast::conv2d(x, w, bias, geometry),
        None => burn::tensor::module::conv2d(
            x,
            w,
            bias,
            ConvOptions::new([stride; 2], [padding; 2], [1, 1], 1),
        ),
    }
}

static FORCE_BURN: crate::flex::Switch = crate::flex::Switch::off();

/// Route every later convolution to burn's kernels (`true`) or back to oneDNN where it can run;
/// for side-by-side measurements and tests in one process (`MANIREP_CONV=burn` does the same
/// for a whole run).
pub fn force_burn_kernels(on: bool) {
    FORCE_BURN.set(on);
}

fn burn_forced() -> bool {
    FORCE_BURN.is_on()
}

/// oneDNN, when convolutions run on it (loaded, and burn's kernels not forced).
#[cfg(feature = "dnnl")]
fn onednn() -> Option<&'static manirep_dnnl::Library> {
    manirep_dnnl::library().filter(|_| !burn_forced())
}

/// Which path convolutions take now: "onednn X.Y.Z" or "burn".
pub fn conv_path() -> String {
    #[cfg(feature = "dnnl")]
    if let Some(lib) = onednn() {
        let (a, b, c) = lib.version();
        return format!("onednn {a}.{b}.{c}");
    }
    "burn".into()
}

/// Output positions (batch x time) below which a temporal convolution keeps its GEMM kernel.
const MIN_POSITIONS_PER_WEIGHT: usize = 64;
/// Weights of at least this many elements (8 MB)...
const LARGE_WEIGHT: usize = 1 << 21;
/// ...with at most this many output positions also keep the GEMM kernel (stride 1 only).
const MAX_POSITIONS_LARGE_WEIGHT: usize = 512;

/// Whether a temporal convolution runs on oneDNN rather than the caller's GEMM kernel.
///
/// oneDNN reorders the weight into its blocked layout at every call and its kernels for a few
/// time steps over thousands of channels are slow, above all the weight gradient; the GEMM
/// reads the weight in place. With few output positions per weight the GEMM wins: batch-1
/// inference of the paper U-Net streams 1 GB of weights per denoising step (oneDNN made DDPM-100
/// 15.5 -> 28.5 s), and at training batch 64 the paper U-Net's 4- and 8-step layers with 8-84 MB
/// weights ran 1.5-4x faster as GEMMs (`manirep bench ops --preset paper`, the Intel machine
/// of docs/PERFORMANCE.md: 2048 x 4 steps, k 5: 136 / 194 / 393 ms forward / input / weight
/// gradient on oneDNN, 78 / 100 / 127 as a GEMM). Small weights (cpu-small's U-Net) are 2-5x faster on oneDNN at every
/// length, and strided layers would compute every stride-1 output as a GEMM.
fn temporal_on_onednn(positions: usize, weight: usize, stride: usize) -> bool {
    let large_and_short =
        weight >= LARGE_WEIGHT && positions <= MAX_POSITIONS_LARGE_WEIGHT && stride == 1;
    positions >= MIN_POSITIONS_PER_WEIGHT && !large_and_short
}

/// The U-Net's temporal convolution (B, Cin, T) * (Cout, Cin, K) on oneDNN, as a 2-D one of
/// height 1; `None` where the caller's GEMM kernel is the faster one or oneDNN cannot run it.
pub fn conv1d_onednn(
    x: &Tensor<3>,
    w: &Tensor<3>,
    bias: Option<Tensor<1>>,
    stride: usize,
    padding: usize,
) -> Option<Tensor<3>> {
    let [b, cin, t] = x.dims();
    let [cout, wcin, k] = w.dims();
    let t_out = (t + 2 * padding).saturating_sub(k) / stride + 1;
    if !temporal_on_onednn(b * t_out, cout * wcin * k, stride) {
        return None;
    }
    let x4 = x.clone().reshape([b, cin, 1, t]);
    let w4 = w.clone().reshape([cout, wcin, 1, k]);
    let g = fast::plan(&x4, &w4, bias.is_some(), [1, stride], [0, padding])?;
    let y = fast::conv2d(x4, w4, bias, g);
    let [_, _, _, to] = y.dims();
    Some(y.reshape([b, cout, to]))
}

/// The U-Net's transposed temporal convolution (B, Cin, T) with weight (Cin, Cout, K), stride
/// `stride`, padding `padding`, on oneDNN as the input gradient of the 2-D convolution (height 1)
/// it transposes; `None` where the caller's GEMM kernel is the faster one (the rule of
/// [`temporal_on_onednn`], over output positions) or oneDNN cannot run it.
pub fn conv_transpose1d_onednn(
    x: &Tensor<3>,
    w: &Tensor<3>,
    bias: Option<Tensor<1>>,
    stride: usize,
    padding: usize,
) -> Option<Tensor<3>> {
    let [b, _, t] = x.dims();
    let [cin, cout, k] = w.dims();
    let t_out = ((t - 1) * stride + k).checked_sub(2 * padding)?;
    // The GEMM kernel reads the weight in place at any stride, so only its size counts.
    if !temporal_on_onednn(b * t_out, cin * cout * k, 1) {
        return None;
    }
    let x4 = x.clone().reshape([b, cin, 1, t]);
    let w4 = w.clone().reshape([cin, cout, 1, k]);
    let g = fast::plan_transposed(
        &x4,
        &w4,
        [1, t_out],
        bias.is_some(),
        [1, stride],
        [0, padding],
    )?;
    let y = fast::conv_transpose2d(x4, w4, bias, g);
    Some(y.reshape([b, cout, t_out]))
}

/// Arithmetic of the oneDNN convolutions (burn's path is always f32).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ConvPrecision {
    /// f32 throughout.
    #[default]
    F32,
    /// f32 tensors and weights, products in bf16 on AMX / AVX-512-BF16 units, f32 accumulation.
    Bf16,
}

impl ConvPrecision {
    /// "f32" or "bf16", as configs spell it.
    pub fn name(self) -> &'static str {
        match self {
            ConvPrecision::F32 => "f32",
            ConvPrecision::Bf16 => "bf16",
        }
    }
}

static BF16: crate::flex::Switch = crate::flex::Switch::off();

/// Set the arithmetic of every later convolution in this process (a run-wide choice). bf16 is
/// refused, with the reason ([`bf16_support`]), where oneDNN cannot convolve in bf16: a run
/// that asked for it never silently trains in f32 on burn's kernels instead.
pub fn set_conv_precision(p: ConvPrecision) -> Result<(), String> {
    if p == ConvPrecision::Bf16 {
        bf16_support()?;
    }
    BF16.set(p == ConvPrecision::Bf16);
    Ok(())
}

/// Whether oneDNN can run bf16 convolutions here; otherwise why not, naming what is missing.
/// oneDNN 2.6 has them from AVX-512 (`avx512_core`) up: none on AVX2-only CPUs, nor under a
/// lower `ONEDNN_MAX_CPU_ISA`.
pub fn bf16_support() -> Result<(), String> {
    #[cfg(feature = "dnnl")]
    if let Some(lib) = onednn() {
        if lib.bf16_convolutions() {
            return Ok(());
        }
        let (a, b, c) = lib.version();
        let cap = match crate::cpu::isa_cap() {
            Ok(Some(cap)) => format!(", capped by ONEDNN_MAX_CPU_ISA={}", cap.name),
            _ => String::new(),
        };
        return Err(format!(
            "bf16 convolutions need AVX-512 (oneDNN's avx512_core); oneDNN {a}.{b}.{c} runs at {}{cap} on this CPU ({}); use f32",
            lib.effective_isa(),
            crate::cpu::model()
        ));
    }
    Err("bf16 convolutions need oneDNN, and convolutions run on burn's kernels here (libdnnl.so.2 not loaded: Debian's libdnnl-dev; or MANIREP_CONV=burn); use f32".into())
}

/// The widest instruction set oneDNN dispatches to, when convolutions run on it.
pub fn onednn_isa() -> Option<&'static str> {
    #[cfg(feature = "dnnl")]
    return onednn().map(|lib| lib.effective_isa());
    #[cfg(not(feature = "dnnl"))]
    None
}

/// The arithmetic set by [`set_conv_precision`].
pub fn conv_precision() -> ConvPrecision {
    if BF16.is_on() {
        ConvPrecision::Bf16
    } else {
        ConvPrecision::F32
    }
}

#[cfg(feature = "dnnl")]
mod fast {
    use super::ConvPrecision;
    use crate::flex::{on_flex, tensor, values};
    use burn::backend::autodiff::checkpoint::base::Checkpointer;
    use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
    use burn::backend::autodiff::grads::Gradients;
    use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
    use burn::backend::autodiff::{Autodiff, NodeId};
    use burn::backend::flex::FlexTensor;
    use burn::backend::tensor::FloatTensor;
    use burn::backend::{Dispatch, Flex, backend_extension};
    use burn::tensor::Tensor;
    use manirep_dnnl::{Conv2dShape, Precision, library};

    /// Stride, padding, bias and precision of one convolution (shapes come from the tensors).
    #[derive(Clone, Copy, Debug)]
    pub struct Geometry {
        stride: [usize; 2],
        padding: [usize; 2],
        bias: bool,
        precision: Precision,
    }

    impl Geometry {
        fn shape(&self, x: &[usize], w: &[usize]) -> Conv2dShape {
            Conv2dShape {
                n: x[0],
                cin: x[1],
                hw: [x[2], x[3]],
                cout: w[0],
                kernel: [w[2], w[3]],
                stride: self.stride,
                padding: self.padding,
                bias: self.bias,
                precision: self.precision,
            }
        }
    }

    /// The geometry when oneDNN can run this convolution, `None` for burn's path.
    pub fn plan(
        x: &Tensor<4>,
        w: &Tensor<4>,
        bias: bool,
        stride: [usize; 2],
        padding: [usize; 2],
    ) -> Option<Geometry> {
        let lib = library()?;
        if super::burn_forced()
            || !on_flex(&x.device(), x.dtype())
            || !on_flex(&w.device(), w.dtype())
        {
            return None;
        }
        let [_, cin, _, _] = x.dims();
        let [_, wcin, _, _] = w.dims();
        if cin != wcin {
            return None; // burn's path reports the mismatch
        }
        let g = plan_geometry(stride, padding, bias);
        lib.supports(&g.shape(&x.dims(), &w.dims())).then_some(g)
    }

    /// A geometry in the run's arithmetic.
    fn plan_geometry(stride: [usize; 2], padding: [usize; 2], bias: bool) -> Geometry {
        Geometry {
            stride,
            padding,
            bias,
            precision: match super::conv_precision() {
                ConvPrecision::F32 => Precision::F32,
                ConvPrecision::Bf16 => Precision::Bf16,
            },
        }
    }

    /// `conv(x, w) + b`.
    pub fn conv2d(x: Tensor<4>, w: Tensor<4>, b: Option<Tensor<1>>, g: Geometry) -> Tensor<4> {
        apply(x, w, b, Plan::Conv(g))
    }

    /// A transposed convolution as the bias-free convolution `conv` it transposes, which maps
    /// the transposed convolution's output (N, Cout, `out_hw`) back to its input; `bias`: whether
    /// the transposed convolution adds one.
    #[derive(Clone, Copy, Debug)]
    pub struct Transposed {
        conv: Geometry,
        out_hw: [usize; 2],
        bias: bool,
    }

    impl Transposed {
        /// The convolution's shape for input x (N, Cin, H, W) and weight w (Cin, Cout, Kh, Kw).
        fn shape(&self, x: &[usize], w: &[usize]) -> Conv2dShape {
            let src = [x[0], w[1], self.out_hw[0], self.out_hw[1]];
            self.conv.shape(&src, w)
        }
    }

    /// The plan of a transposed convolution when oneDNN can run it, `None` for the caller's path.
    pub fn plan_transposed(
        x: &Tensor<4>,
        w: &Tensor<4>,
        out_hw: [usize; 2],
        bias: bool,
        stride: [usize; 2],
        padding: [usize; 2],
    ) -> Option<Transposed> {
        let lib = library()?;
        if super::burn_forced() || !on_flex(&x.device(), x.dtype()) {
            return None;
        }
        let [_, cin, h, wd] = x.dims();
        if w.dims()[0] != cin {
            return None;
        }
        let conv = plan_geometry(stride, padding, false);
        let t = Transposed { conv, out_hw, bias };
        let shape = t.shape(&x.dims(), &w.dims());
        // The convolution must map the output size back onto the input's exactly.
        (shape.out_hw() == [h, wd] && lib.supports(&shape)).then_some(t)
    }

    /// The transposed convolution of x by w, plus b.
    pub fn conv_transpose2d(
        x: Tensor<4>,
        w: Tensor<4>,
        b: Option<Tensor<1>>,
        t: Transposed,
    ) -> Tensor<4> {
        apply(x, w, b, Plan::Transposed(t))
    }

    /// The backend operation of `plan`; without a bias a constant zero vector stands in (the
    /// extension takes tensors only) and the primitive has no bias argument.
    fn apply(x: Tensor<4>, w: Tensor<4>, b: Option<Tensor<1>>, plan: Plan) -> Tensor<4> {
        let channels = match plan {
            Plan::Conv(_) => w.dims()[0],
            Plan::Transposed(_) => w.dims()[1],
        };
        let b = b.unwrap_or_else(|| Tensor::zeros([channels], &x.device()));
        Tensor::from_dispatch(Dispatch::dnnl_conv(
            x.into_dispatch(),
            w.into_dispatch(),
            b.into_dispatch(),
            plan,
        ))
    }

    /// Which oneDNN convolution a backend operation runs.
    #[derive(Clone, Copy, Debug)]
    pub enum Plan {
        Conv(Geometry),
        Transposed(Transposed),
    }

    impl Plan {
        fn bias(&self) -> bool {
            match self {
                Plan::Conv(g) => g.bias,
                Plan::Transposed(t) => t.bias,
            }
        }
    }

    /// (dx, dw, db), each where asked for.
    type Grads<B> = (
        Option<FloatTensor<B>>,
        Option<FloatTensor<B>>,
        Option<FloatTensor<B>>,
    );

    /// The forward convolution as a backend operation, so that autodiff can carry its own
    /// backward pass.
    #[backend_extension(Flex, Autodiff)]
    pub trait DnnlConv: burn::backend::Backend {
        fn dnnl_conv(
            x: FloatTensor<Self>,
            w: FloatTensor<Self>,
            b: FloatTensor<Self>,
            plan: Plan,
        ) -> FloatTensor<Self>;
    }

    /// The gradient passes, on the backend that runs them.
    pub trait DnnlConvGrad: DnnlConv {
        /// dx when `want[0]`; dw, and db when the convolution has a bias, when `want[1]`.
        fn dnnl_conv_backward(
            x: FloatTensor<Self>,
            dy: FloatTensor<Self>,
            w: FloatTensor<Self>,
            want: [bool; 2],
            plan: Plan,
        ) -> Grads<Self>;
    }

    fn dims4(t: &FlexTensor) -> [usize; 4] {
        let s = t.layout().shape();
        [s[0], s[1], s[2], s[3]]
    }

    impl DnnlConv for Flex {
        fn dnnl_conv(x: FlexTensor, w: FlexTensor, b: FlexTensor, plan: Plan) -> FlexTensor {
            match plan {
                Plan::Conv(g) => conv_forward(x, w, b, g),
                Plan::Transposed(t) => transposed_forward(x, w, b, t),
            }
        }
    }

    impl DnnlConvGrad for Flex {
        fn dnnl_conv_backward(
            x: FlexTensor,
            dy: FlexTensor,
            w: FlexTensor,
            want: [bool; 2],
            plan: Plan,
        ) -> Grads<Flex> {
            match plan {
                Plan::Conv(g) => conv_backward(x, dy, w, want, g),
                Plan::Transposed(t) => transposed_backward(x, dy, w, want, t),
            }
        }
    }

    fn conv_forward(x: FlexTensor, w: FlexTensor, b: FlexTensor, g: Geometry) -> FlexTensor {
        let s = g.shape(&dims4(&x), &dims4(&w));
        let [ho, wo] = s.out_hw();
        let lib = library().expect("planned on oneDNN");
        let b = values(&b);
        let bias = g.bias.then_some(&b[..]);
        let y = lib.conv2d_forward(&s, &values(&x), &values(&w), bias);
        tensor(y, vec![s.n, s.cout, ho, wo])
    }

    fn transposed_forward(
        x: FlexTensor,
        w: FlexTensor,
        b: FlexTensor,
        t: Transposed,
    ) -> FlexTensor {
        // The output is the convolution's input gradient for "output gradient" x.
        let s = t.shape(&dims4(&x), &dims4(&w));
        let lib = library().expect("planned on oneDNN");
        let mut y = lib.conv2d_backward_data(&s, &values(&x), &values(&w));
        if t.bias {
            let b = values(&b);
            let plane = s.hw[0] * s.hw[1];
            for (i, row) in y.chunks_mut(plane).enumerate() {
                let bc = b[i % s.cin];
                row.iter_mut().for_each(|v| *v += bc);
            }
        }
        tensor(y, vec![s.n, s.cin, s.hw[0], s.hw[1]])
    }

    fn conv_backward(
        x: FlexTensor,
        dy: FlexTensor,
        w: FlexTensor,
        [want_dx, want_dw]: [bool; 2],
        g: Geometry,
    ) -> Grads<Flex> {
        let (x_shape, w_shape) = (dims4(&x), dims4(&w));
        let s = g.shape(&x_shape, &w_shape);
        let lib = library().expect("planned on oneDNN");
        let (dyv, wv) = (values(&dy), values(&w));
        let dx_tensor = |v| tensor(v, x_shape.to_vec());
        if !want_dw {
            let dx = want_dx.then(|| dx_tensor(lib.conv2d_backward_data(&s, &dyv, &wv)));
            return (dx, None, None);
        }
        let grads = lib.conv2d_backward(&s, &values(&x), &dyv, &wv, want_dx);
        (
            grads.dx.map(dx_tensor),
            Some(tensor(grads.dw, w_shape.to_vec())),
            grads.db.map(|v| tensor(v, vec![s.cout])),
        )
    }

    fn transposed_backward(
        x: FlexTensor,
        dy: FlexTensor,
        w: FlexTensor,
        [want_dx, want_dw]: [bool; 2],
        t: Transposed,
    ) -> Grads<Flex> {
        let (x_shape, w_shape) = (dims4(&x), dims4(&w));
        let s = t.shape(&x_shape, &w_shape);
        let lib = library().expect("planned on oneDNN");
        let (dyv, wv) = (values(&dy), values(&w));
        // The transposed convolution's input gradient is the convolution itself applied to
        // dy, its weight gradient the convolution's with dy as input and x as output gradient.
        let dx = want_dx.then(|| tensor(lib.conv2d_forward(&s, &dyv, &wv, None), x_shape.to_vec()));
        let (mut dw, mut db) = (None, None);
        if want_dw {
            let w_grad = lib.conv2d_backward(&s, &dyv, &values(&x), &wv, false).dw;
            dw = Some(tensor(w_grad, w_shape.to_vec()));
            let plane = s.hw[0] * s.hw[1];
            db = t
                .bias
                .then(|| tensor(channel_sums(&dyv, s.cin, plane), vec![s.cin]));
        }
        (dx, dw, db)
    }

    /// Per-channel sums of an (N, C, plane) tensor, in f64 and a fixed order.
    fn channel_sums(v: &[f32], c: usize, plane: usize) -> Vec<f32> {
        let mut sums = vec![0.0f64; c];
        for (i, row) in v.chunks(plane).enumerate() {
            sums[i % c] += row.iter().map(|&x| x as f64).sum::<f64>();
        }
        sums.into_iter().map(|x| x as f32).collect()
    }

    #[derive(Debug)]
    struct ConvBackward;

    impl<B: DnnlConvGrad> Backward<B, 3> for ConvBackward {
        type State = (NodeId, NodeId, Plan);

        fn backward(
            self,
            ops: Ops<Self::State, 3>,
            grads: &mut Gradients,
            checkpointer: &mut Checkpointer,
        ) {
            let [node_x, node_w, node_b] = ops.parents;
            let dy = grads.consume::<B>(&ops.node);
            let (x_id, w_id, plan) = ops.state;
            let x = checkpointer.retrieve_node_output::<FloatTensor<B>>(x_id);
            let w = checkpointer.retrieve_node_output::<FloatTensor<B>>(w_id);
            // The bias gradient comes out of the weight pass.
            let node_b = node_b.filter(|_| plan.bias());
            let want = [node_x.is_some(), node_w.is_some() || node_b.is_some()];
            let (dx, dw, db) = B::dnnl_conv_backward(x, dy, w, want, plan);
            for (node, grad) in [(node_x, dx), (node_w, dw), (node_b, db)] {
                if let (Some(node), Some(grad)) = (node, grad) {
                    grads.register::<B>(node.id, grad);
                }
            }
        }
    }

    impl<B: DnnlConvGrad, C: CheckpointStrategy> DnnlConv for Autodiff<B, C> {
        fn dnnl_conv(
            x: FloatTensor<Self>,
            w: FloatTensor<Self>,
            b: FloatTensor<Self>,
            plan: Plan,
        ) -> FloatTensor<Self> {
            match ConvBackward
                .prepare::<C>([x.node(), w.node(), b.node()])
                .compute_bound()
                .stateful()
            {
                OpsKind::Tracked(mut prep) => {
                    let state = (prep.checkpoint(&x), prep.checkpoint(&w), plan);
                    let y = B::dnnl_conv(
                        x.into_primitive(),
                        w.into_primitive(),
                        b.into_primitive(),
                        plan,
                    );
                    prep.finish(state, y)
                }
                OpsKind::UnTracked(prep) => prep.finish(B::dnnl_conv(
                    x.into_primitive(),
                    w.into_primitive(),
                    b.into_primitive(),
                    plan,
                )),
            }
        }
    }
}

#[cfg(not(feature = "dnnl"))]
mod fast {
    use burn::tensor::Tensor;

    pub enum Geometry {}

    pub fn plan(
        _: &Tensor<4>,
        _: &Tensor<4>,
        _: bool,
        _: [usize; 2],
        _: [usize; 2],
    ) -> Option<Geometry> {
        None
    }

    pub fn conv2d(_: Tensor<4>, _: Tensor<4>, _: Option<Tensor<1>>, g: Geometry) -> Tensor<4> {
        match g {}
    }

    pub enum Transposed {}

    pub fn plan_transposed(
        _: &Tensor<4>,
        _: &Tensor<4>,
        _: [usize; 2],
        _: bool,
        _: [usize; 2],
        _: [usize; 2],
    ) -> Option<Transposed> {
        None
    }

    pub fn conv_transpose2d(
        _: Tensor<4>,
        _: Tensor<4>,
        _: Option<Tensor<1>>,
        t: Transposed,
    ) -> Tensor<4> {
        match t {}
    }
}
