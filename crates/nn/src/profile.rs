//! Which operations, at which shapes, one forward pass runs: `manirep bench ops` records a
//! training step's forward with [`record`] and times every distinct shape on its own, so that
//! its table always describes the model as built rather than a hand-kept list.
//!
//! Modules of this crate call [`note`] (free when nothing records), [`linear`] or
//! [`crate::norm::group_norm`].

use burn::nn::Linear;
use burn::tensor::Tensor;
use std::cell::RefCell;

/// One operation and the shapes it ran at.
#[derive(Clone, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(tag = "op", rename_all = "snake_case")]
pub enum OpShape {
    /// 2-D convolution, input (N, Cin, H, W), weight (Cout, Cin, K, K).
    Conv2d {
        /// Input dims.
        x: [usize; 4],
        /// Weight dims.
        w: [usize; 4],
        /// Stride.
        stride: usize,
        /// Padding (both sides).
        padding: usize,
    },
    /// The U-Net's temporal convolution, input (N, Cin, T), weight (Cout, Cin, K).
    Conv1d {
        /// Input dims.
        x: [usize; 3],
        /// Weight dims.
        w: [usize; 3],
        /// Stride.
        stride: usize,
        /// Padding (both sides).
        padding: usize,
    },
    /// The U-Net's x2 transposed convolution (kernel 4, stride 2, padding 1), weight
    /// (Cin, Cout, 4).
    ConvTranspose1d {
        /// Input dims.
        x: [usize; 3],
        /// Weight dims.
        w: [usize; 3],
    },
    /// GroupNorm over (N, C, ...).
    GroupNorm {
        /// Input dims.
        x: Vec<usize>,
        /// Groups.
        groups: usize,
    },
    /// Resize of (N, C, H, W) to `out`.
    Resize {
        /// Input dims.
        x: [usize; 4],
        /// Output rows, columns.
        out: [usize; 2],
        /// Bilinear (else nearest).
        bilinear: bool,
    },
    /// Linear layer, input (..., d_in), weight (d_in, d_out).
    Linear {
        /// Input dims.
        x: Vec<usize>,
        /// Weight dims.
        w: [usize; 2],
    },
}

impl OpShape {
    /// Multiply-adds times two of one forward pass (each gradient pass costs the same), or 0
    /// for operations that are not products.
    pub fn flops(&self) -> f64 {
        let p = |v: &[usize]| v.iter().product::<usize>() as f64;
        match self {
            Self::Conv2d {
                x,
                w,
                stride,
                padding,
            } => {
                let out = |i: usize| (x[i] + 2 * padding - w[i]) / stride + 1;
                2.0 * (x[0] * w[0] * out(2) * out(3)) as f64 * p(&w[1..])
            }
            Self::Conv1d {
                x,
                w,
                stride,
                padding,
            } => {
                let out = (x[2] + 2 * padding - w[2]) / stride + 1;
                2.0 * (x[0] * w[0] * out) as f64 * p(&w[1..])
            }
            Self::ConvTranspose1d { x, w } => 2.0 * p(x) * (w[1] * w[2]) as f64,
            Self::Linear { x, w } => 2.0 * p(x) * w[1] as f64,
            Self::GroupNorm { .. } | Self::Resize { .. } => 0.0,
        }
    }
}

thread_local! {
    static RECORDED: RefCell<Option<Vec<OpShape>>> = const { RefCell::new(None) };
}

/// Record `op()` if this thread is recording; builds nothing otherwise.
pub fn note(op: impl FnOnce() -> OpShape) {
    RECORDED.with(|r| {
        if let Some(v) = r.borrow_mut().as_mut() {
            v.push(op());
        }
    });
}

/// Run `f`, returning what it returned and every operation it noted, in call order.
pub fn record<R>(f: impl FnOnce() -> R) -> (R, Vec<OpShape>) {
    let previous = RECORDED.with(|r| r.borrow_mut().replace(Vec::new()));
    let out = f();
    let ops = RECORDED.with(|r| std::mem::replace(&mut *r.borrow_mut(), previous));
    (out, ops.unwrap_or_default())
}

/// `linear.forward(x)`, noted.
pub fn linear<const D: usize>(linear: &Linear, x: Tensor<D>) -> Tensor<D> {
    note(|| {
        let [i, o] = linear.weight.dims();
        OpShape::Linear {
            x: x.dims().to_vec(),
            w: [i, o],
        }
    });
    linear.forward(x)
}
