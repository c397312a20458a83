//! The Task Fusion Decoder (seed 001 §3.1, Fig. 15, A.1): learnable task tokens that read a
//! clip's features through attention and answer three perceptual tasks.
//!
//! - Token 1 answers object state change classification (OSCC: did the active object's state
//!   change inside the clip), token 2 the point of no return (PNR: a distribution over the
//!   clip's frames), tokens 3-10 are DETR-style detection queries for the hand and the object
//!   of change in the key frame (SCOD).
//! - Each layer is self-attention among the tokens (the fusion of tasks), then cross-attention
//!   of the time tokens (1-2) into the temporal feature `h_t` (one global feature per frame
//!   plus a learnable time embedding) and of the detection tokens into the spatial feature
//!   `h_s` (the key frame's feature-map or patch tokens plus a learnable positional encoding),
//!   then a feed-forward block; post-norm residuals as in DETR's decoder. The two groups are
//!   separate attention calls, so a time token never attends to `h_s` and a detection token
//!   never to `h_t`.
//! - An MLP head per token translates the last layer's tokens into the tasks' outputs.
//! - A convolutional backbone's feature map goes through a 2-layer transformer encoder first
//!   (A.1, Fig. 10) to adapt it to the token form a ViT gives directly.
//!
//! An ablation drops a group: without the time tasks there are no time tokens, without the
//! spatial task no detection tokens (seed 001 Table 3).

use burn::module::{Module, Param};
use burn::nn::attention::{MhaInput, MultiHeadAttention, MultiHeadAttentionConfig};
use burn::nn::transformer::{
    TransformerEncoder, TransformerEncoderConfig, TransformerEncoderInput,
};
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::{gelu, log_softmax, relu, sigmoid};
use burn::tensor::{Device, Distribution, Tensor, TensorData};
use serde::{Deserialize, Serialize};

/// Detection queries (tokens 3-10).
pub const QUERIES: usize = 8;
/// Detected classes: the hand (gripper / agent) and the object of change; a query may also
/// answer "no object" (class index [`CLASSES`]).
pub const CLASSES: usize = 2;

/// The decoder's shape.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TfdConfig {
    /// Width of the tokens.
    pub dim: usize,
    /// Decoder layers (N).
    pub layers: usize,
    /// Attention heads.
    pub heads: usize,
    /// Hidden width of the feed-forward blocks.
    pub ffn: usize,
    /// Frames per clip (T): the time embedding's length and the PNR head's output.
    pub frames: usize,
    /// Spatial tokens of the key frame (P): the positional encoding's length.
    pub positions: usize,
    /// Width of a frame's global feature.
    pub global_width: usize,
    /// Width of a spatial token.
    pub spatial_width: usize,
    /// Adapt the spatial tokens by a transformer encoder first (convolutional backbones).
    pub adapter: bool,
    /// Train the time tasks (OSCC, PNR).
    pub time: bool,
    /// Train the spatial task (SCOD).
    pub space: bool,
}

impl TfdConfig {
    /// The decoder for a backbone whose frames give `global_width` global features and
    /// `positions` spatial tokens of `spatial_width`, at the seed's 10 tokens.
    pub fn new(frames: usize, positions: usize, global_width: usize, spatial_width: usize) -> Self {
        Self {
            dim: 128,
            layers: 2,
            heads: 4,
            ffn: 256,
            frames,
            positions,
            global_width,
            spatial_width,
            adapter: true,
            time: true,
            space: true,
        }
    }

    /// Task tokens the decoder carries: 2 time tokens and [`QUERIES`] detection tokens, as
    /// the enabled tasks need.
    pub fn tokens(&self) -> usize {
        2 * usize::from(self.time) + QUERIES * usize::from(self.space)
    }

    pub fn init(&self, device: &Device) -> TaskFusionDecoder {
        assert!(
            self.time || self.space,
            "a decoder needs the time or the spatial tasks"
        );
        let d = self.dim;
        let param = |shape: [usize; 2]| {
            Param::from_tensor(Tensor::random(
                shape,
                Distribution::Normal(0.0, 0.02),
                device,
            ))
        };
        let mlp = |out: usize| Mlp::new(d, d, out, device);
        TaskFusionDecoder {
            tokens: param([self.tokens(), d]),
            time_embed: param([self.frames, d]),
            pos_embed: param([self.positions, d]),
            global_in: LinearConfig::new(self.global_width, d).init(device),
            spatial_in: LinearConfig::new(self.spatial_width, d).init(device),
            adapter: self.adapter.then(|| {
                TransformerEncoderConfig::new(d, self.ffn, self.heads, 2)
                    .with_dropout(0.0)
                    .init(device)
            }),
            layers: (0..self.layers)
                .map(|_| DecoderLayer::new(self, device))
                .collect(),
            oscc_head: self.time.then(|| mlp(2)),
            pnr_head: self.time.then(|| mlp(self.frames)),
            det_heads: if self.space {
                (0..QUERIES).map(|_| mlp(CLASSES + 1 + 4)).collect()
            } else {
                Vec::new()
            },
            time: self.time,
            space: self.space,
        }
    }
}

/// Two linear layers with a ReLU between.
#[derive(Module, Debug)]
pub struct Mlp {
    hidden: Linear,
    out: Linear,
}

impl Mlp {
    fn new(input: usize, hidden: usize, out: usize, device: &Device) -> Self {
        Self {
            hidden: LinearConfig::new(input, hidden).init(device),
            out: LinearConfig::new(hidden, out).init(device),
        }
    }

    fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        self.out.forward(relu(self.hidden.forward(x)))
    }
}

fn mha(cfg: &TfdConfig, device: &Device) -> MultiHeadAttention {
    MultiHeadAttentionConfig::new(cfg.dim, cfg.heads)
        .with_dropout(0.0)
        .init(device)
}

fn layer_norm(d: usize, device: &Device) -> LayerNorm {
    LayerNormConfig::new(d).init(device)
}

/// One decoder layer: eq. (1) self-attention, eqs. (2)-(3) cross-attention by group, then a
/// feed-forward block.
#[derive(Module, Debug)]
pub struct DecoderLayer {
    self_attn: MultiHeadAttention,
    norm_self: LayerNorm,
    cross_time: MultiHeadAttention,
    cross_space: MultiHeadAttention,
    norm_cross: LayerNorm,
    ffn_in: Linear,
    ffn_out: Linear,
    norm_ffn: LayerNorm,
}

impl DecoderLayer {
    fn new(cfg: &TfdConfig, device: &Device) -> Self {
        Self {
            self_attn: mha(cfg, device),
            norm_self: layer_norm(cfg.dim, device),
            cross_time: mha(cfg, device),
            cross_space: mha(cfg, device),
            norm_cross: layer_norm(cfg.dim, device),
            ffn_in: LinearConfig::new(cfg.dim, cfg.ffn).init(device),
            ffn_out: LinearConfig::new(cfg.ffn, cfg.dim).init(device),
            norm_ffn: layer_norm(cfg.dim, device),
        }
    }

    /// Tokens (B, K, D): the first `time_tokens` read `h_t` (B, T, D), the rest `h_s`
    /// (B, P, D).
    fn forward(
        &self,
        z: Tensor<3>,
        h_t: &Tensor<3>,
        h_s: &Tensor<3>,
        time_tokens: usize,
    ) -> Tensor<3> {
        let [b, k, d] = z.dims();
        let f = self
            .norm_self
            .forward(z.clone() + self.self_attn.forward(MhaInput::self_attn(z)).context);
        let cross = |attn: &MultiHeadAttention, q: Tensor<3>, kv: &Tensor<3>| {
            attn.forward(MhaInput::new(q, kv.clone(), kv.clone()))
                .context
        };
        let mut parts = Vec::new();
        if time_tokens > 0 {
            let q = f.clone().slice([0..b, 0..time_tokens, 0..d]);
            parts.push(cross(&self.cross_time, q, h_t));
        }
        if time_tokens < k {
            let q = f.clone().slice([0..b, time_tokens..k, 0..d]);
            parts.push(cross(&self.cross_space, q, h_s));
        }
        let g = self.norm_cross.forward(f + Tensor::cat(parts, 1));
        let ffn = self.ffn_out.forward(gelu(self.ffn_in.forward(g.clone())));
        self.norm_ffn.forward(g + ffn)
    }
}

/// The decoder.
#[derive(Module, Debug)]
pub struct TaskFusionDecoder {
    tokens: Param<Tensor<2>>,
    time_embed: Param<Tensor<2>>,
    pos_embed: Param<Tensor<2>>,
    global_in: Linear,
    spatial_in: Linear,
    adapter: Option<TransformerEncoder>,
    layers: Vec<DecoderLayer>,
    oscc_head: Option<Mlp>,
    pnr_head: Option<Mlp>,
    det_heads: Vec<Mlp>,
    #[module(skip)]
    time: bool,
    #[module(skip)]
    space: bool,
}

/// What the decoder answers for a batch of clips.
#[derive(Clone, Debug)]
pub struct TfdOutput {
    /// State-change logits (B, 2): index 1 is "changed".
    pub oscc: Option<Tensor<2>>,
    /// PNR logits over the clip's frames (B, T).
    pub pnr: Option<Tensor<2>>,
    /// Detection class logits (B, 8, 3): hand, object, no object.
    pub det_logits: Option<Tensor<3>>,
    /// Detection boxes (B, 8, 4), normalised (cx, cy, w, h) in [0, 1].
    pub det_boxes: Option<Tensor<3>>,
}

impl TaskFusionDecoder {
    /// Answers for clips whose frames' global features are `global` (B, T, Cg) and whose key
    /// frame's spatial tokens are `spatial` (B, P, Cs).
    pub fn forward(&self, global: Tensor<3>, spatial: Tensor<3>) -> TfdOutput {
        let [b, t, _] = global.dims();
        let [_, p, _] = spatial.dims();
        let d = self.tokens.val().dims()[1];
        let time = self.time_embed.val().slice([0..t, 0..d]).unsqueeze::<3>();
        let h_t = self.global_in.forward(global) + time;
        let pos = self.pos_embed.val().slice([0..p, 0..d]).unsqueeze::<3>();
        let mut h_s = self.spatial_in.forward(spatial) + pos;
        if let Some(a) = &self.adapter {
            h_s = a.forward(TransformerEncoderInput::new(h_s));
        }
        let tokens = self.tokens.val();
        let k = tokens.dims()[0];
        let mut z = tokens.unsqueeze::<3>().expand([b, k, d]);
        let time_tokens = if self.time { 2 } else { 0 };
        for layer in &self.layers {
            z = layer.forward(z, &h_t, &h_s, time_tokens);
        }
        let token = |i: usize| z.clone().slice([0..b, i..i + 1, 0..d]).reshape([b, d]);
        let (mut oscc, mut pnr) = (None, None);
        if let (Some(o), Some(p)) = (&self.oscc_head, &self.pnr_head) {
            oscc = Some(o.forward(token(0)));
            pnr = Some(p.forward(token(1)));
        }
        let (mut det_logits, mut det_boxes) = (None, None);
        if self.space {
            let outs: Vec<Tensor<3>> = self
                .det_heads
                .iter()
                .enumerate()
                .map(|(q, h)| h.forward(token(time_tokens + q)).unsqueeze_dim(1))
                .collect();
            let all = Tensor::cat(outs, 1);
            det_logits = Some(all.clone().slice([0..b, 0..QUERIES, 0..CLASSES + 1]));
            det_boxes = Some(sigmoid(all.slice([
                0..b,
                0..QUERIES,
                CLASSES + 1..CLASSES + 5,
            ])));
        }
        TfdOutput {
            oscc,
            pnr,
            det_logits,
            det_boxes,
        }
    }
}

/// OSCC's loss: the mean cross-entropy of logits (B, 2) against 0 / 1 labels.
pub fn state_change_loss(logits: Tensor<2>, changed: &[bool]) -> Tensor<1> {
    let [b, k] = logits.dims();
    let onehot: Vec<f32> = changed
        .iter()
        .flat_map(|&c| [f32::from(u8::from(!c)), f32::from(u8::from(c))])
        .collect();
    let t = Tensor::<2>::from_data(TensorData::new(onehot, [b, k]), &logits.device());
    (log_softmax(logits, 1) * t).sum().neg() / b as f32
}

/// PNR's loss, eq. (4): the KL divergence of the predicted distribution (the softmax of
/// logits (B, T)) from the label distribution `target` (B, T), averaged over the batch
/// (terms where the label is 0 contribute nothing).
pub fn pnr_loss(logits: Tensor<2>, target: &[f32]) -> Tensor<1> {
    let [b, t] = logits.dims();
    let entropy_part: f32 = target
        .iter()
        .filter(|&&p| p > 0.0)
        .map(|&p| p * p.ln())
        .sum();
    let q = Tensor::<2>::from_data(TensorData::new(target.to_vec(), [b, t]), &logits.device());
    ((log_softmax(logits, 1) * q).sum().neg() + entropy_part) / b as f32
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params;

    fn small(time: bool, space: bool) -> TfdConfig {
        TfdConfig {
            dim: 16,
            layers: 1,
            heads: 2,
            ffn: 32,
            time,
            space,
            ..TfdConfig::new(4, 9, 6, 5)
        }
    }

    fn inputs(device: &Device, seed: f32) -> (Tensor<3>, Tensor<3>) {
        let g: Vec<f32> = (0..2 * 4 * 6)
            .map(|i| (i as f32 * 0.37 + seed).sin())
            .collect();
        let s: Vec<f32> = (0..2 * 9 * 5)
            .map(|i| (i as f32 * 0.11 - seed).cos())
            .collect();
        (
            Tensor::<1>::from_floats(g.as_slice(), device).reshape([2, 4, 6]),
            Tensor::<1>::from_floats(s.as_slice(), device).reshape([2, 9, 5]),
        )
    }

    fn close(a: &Tensor<2>, b: &Tensor<2>) -> bool {
        params::to_vec(a)
            .iter()
            .zip(params::to_vec(b))
            .all(|(x, y)| (x - y).abs() < 1e-6)
    }

    #[test]
    fn outputs_have_the_tasks_shapes() {
        let device = Device::default();
        let dec = small(true, true).init(&device);
        let (g, s) = inputs(&device, 0.0);
        let out = dec.forward(g, s);
        assert_eq!(out.oscc.unwrap().dims(), [2, 2]);
        assert_eq!(out.pnr.unwrap().dims(), [2, 4]);
        assert_eq!(out.det_logits.unwrap().dims(), [2, QUERIES, 3]);
        let boxes = params::to_vec(&out.det_boxes.unwrap());
        assert!(boxes.iter().all(|&x| (0.0..=1.0).contains(&x)));
        let time_only = small(true, false)
            .init(&device)
            .forward(inputs(&device, 0.0).0, inputs(&device, 0.0).1);
        assert!(time_only.det_boxes.is_none() && time_only.pnr.is_some());
    }

    #[test]
    fn time_tokens_never_read_the_key_frame_and_queries_never_the_clip() {
        // One layer: a time token's output depends on h_s only through the self-attention of
        // the layer's input tokens, which are the learned tokens themselves; so changing h_s
        // must leave OSCC / PNR unchanged, and changing h_t the detections.
        let device = Device::default();
        let dec = small(true, true).init(&device);
        let (g, s) = inputs(&device, 0.0);
        let (g2, s2) = inputs(&device, 1.5);
        let base = dec.forward(g.clone(), s.clone());
        let new_space = dec.forward(g.clone(), s2);
        let new_time = dec.forward(g2, s);
        assert!(close(
            base.oscc.as_ref().unwrap(),
            new_space.oscc.as_ref().unwrap()
        ));
        assert!(close(
            base.pnr.as_ref().unwrap(),
            new_space.pnr.as_ref().unwrap()
        ));
        let boxes = |o: &TfdOutput| o.det_boxes.clone().unwrap().reshape([2, QUERIES * 4]);
        assert!(close(&boxes(&base), &boxes(&new_time)));
        // And each group does read its own input.
        assert!(!close(
            base.oscc.as_ref().unwrap(),
            new_time.oscc.as_ref().unwrap()
        ));
        assert!(!close(&boxes(&base), &boxes(&new_space)));
    }

    /// d loss / d logits by autodiff against central differences.
    fn check_gradient(loss: impl Fn(Tensor<2>) -> Tensor<1>, logits: &[f32], shape: [usize; 2]) {
        let d = Device::default().autodiff();
        let x = Tensor::<2>::from_data(TensorData::new(logits.to_vec(), shape), &d).require_grad();
        let g = loss(x.clone()).backward();
        let analytic = params::to_vec(&x.grad(&g).unwrap());
        let value = |v: Vec<f32>| {
            let t = Tensor::<2>::from_data(TensorData::new(v, shape), &Device::default());
            f64::from(params::to_vec(&loss(t))[0])
        };
        let h = 1e-2;
        for i in 0..logits.len() {
            let (mut up, mut down) = (logits.to_vec(), logits.to_vec());
            up[i] += h;
            down[i] -= h;
            let numeric = (value(up) - value(down)) / (2.0 * f64::from(h));
            assert!(
                (numeric - f64::from(analytic[i])).abs() < 2e-3,
                "logit {i}: autodiff {} vs numeric {numeric}",
                analytic[i]
            );
        }
    }

    #[test]
    fn state_change_gradient_matches_finite_differences() {
        let logits = [0.3, -1.2, 2.0, 0.5, -0.4, -0.1];
        check_gradient(
            |x| state_change_loss(x, &[true, false, true]),
            &logits,
            [3, 2],
        );
        // Its value: the mean of -log softmax at the label.
        let t =
            Tensor::<2>::from_data(TensorData::new(logits.to_vec(), [3, 2]), &Device::default());
        let ce = |a: f32, b: f32, label: usize| {
            let z = (a.exp() + b.exp()).ln();
            z - [a, b][label]
        };
        let want = (ce(0.3, -1.2, 1) + ce(2.0, 0.5, 0) + ce(-0.4, -0.1, 1)) / 3.0;
        assert!(
            (params::to_vec(&state_change_loss(t, &[true, false, true]))[0] - want).abs() < 1e-5
        );
    }

    #[test]
    fn pnr_gradient_matches_finite_differences() {
        let logits = [0.3, -1.2, 2.0, 0.5, -0.4, -0.1, 0.9, 0.0];
        // One clip with its transition at frame 2, one without (uniform label).
        let target = [0.0, 0.0, 1.0, 0.0, 0.25, 0.25, 0.25, 0.25];
        check_gradient(|x| pnr_loss(x, &target), &logits, [2, 4]);
        // A prediction equal to the label has zero divergence.
        let exact =
            Tensor::<2>::from_data(TensorData::new(vec![0.0f32; 4], [1, 4]), &Device::default());
        assert!(params::to_vec(&pnr_loss(exact, &target[4..]))[0].abs() < 1e-6);
    }

    #[test]
    fn uncertainty_weighting_gradient_on_sigma_is_eq_5s() {
        use crate::decoders::UncertaintyWeights;
        let d = Device::default().autodiff();
        let w = crate::backend::seeded_module(&d, 0, || UncertaintyWeights::new(3, &d));
        let losses = [0.7f32, 2.5, 1.0e3];
        let l: Vec<Tensor<1>> = losses
            .iter()
            .map(|&v| Tensor::<1>::from_floats([v], &d))
            .collect();
        let total = w.combine_halved(l);
        // At s = 0 (sigma = 1): eq. (5) is sum L_i / 2, its gradient on s_i 0.5 (1 - L_i).
        let want: f32 = losses.iter().sum::<f32>() / 2.0;
        assert!((params::to_vec(&total)[0] - want).abs() < 1e-3);
        let g = params::collect_grads(&w, &total.backward());
        let got = params::to_vec(&g[0].value);
        for (x, l) in got.iter().zip(losses) {
            assert!((x - 0.5 * (1.0 - l)).abs() < 1e-3, "{got:?}");
        }
        assert_eq!(params::to_vec(&w.sigmas()), vec![1.0; 3]);
    }
}
