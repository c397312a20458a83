//! Vision Transformers as frozen feature extractors, for encoders trained elsewhere: timm's
//! `VisionTransformer` (the layout of DINOv2, MAE, MVP, VC-1 and iBOT checkpoints, with
//! DINOv2's LayerScale where the weights have it) and CLIP's visual tower (a LayerNorm
//! before the blocks, OpenAI's QuickGELU, the class token projected to the joint embedding).
//!
//! Patches of `patch` x `patch` pixels become tokens by a strided convolution; a class token
//! and learned absolute positions are added; each block is pre-norm multi-head
//! self-attention then a pre-norm MLP, each a residual. The embedding is the class token (or
//! the mean of the patch tokens) after the final LayerNorm, then CLIP's projection.
//!
//! [`Vit::torch_names`] maps each parameter to the name `tools/convert_encoder.py` writes (timm's,
//! into which the converter renames CLIP's), and says which are linear weights stored
//! transposed here (burn's `Linear` is `[in, out]`, PyTorch's `[out, in]`).

use crate::conv::Conv2d;
use crate::vision::detach_after;
use burn::module::{Module, Param};
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::{gelu, sigmoid, softmax};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

/// Which family's stem and head.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum VitFlavour {
    /// timm: a patch convolution with bias, no LayerNorm before the blocks, no projection.
    Timm,
    /// CLIP: a patch convolution without bias, `ln_pre`, the output projection.
    Clip,
}

/// The MLP's activation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum VitAct {
    /// GELU with erf (timm, open_clip's own models).
    Gelu,
    /// QuickGELU, x sigmoid(1.702 x) (OpenAI's CLIP).
    QuickGelu,
}

/// How the tokens become one embedding.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum VitPool {
    /// The class token, after the final norm (timm's `global_pool="token"`, CLIP).
    Cls,
    /// The mean of the patch tokens, then the final norm (timm's `global_pool="avg"` with
    /// `fc_norm`, as MAE's fine-tuning recipe).
    Mean,
}

/// A ViT's shape.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VitConfig {
    /// Family.
    pub flavour: VitFlavour,
    /// Square input side in pixels (the positions are learned for this size).
    pub image: usize,
    /// Patch side.
    pub patch: usize,
    /// Token width.
    pub width: usize,
    /// Blocks.
    pub depth: usize,
    /// Attention heads.
    pub heads: usize,
    /// Hidden width of each MLP.
    pub mlp: usize,
    /// Its activation.
    pub act: VitAct,
    /// LayerNorm epsilon (timm 1e-6, CLIP 1e-5).
    pub eps: f64,
    /// Pooling.
    pub pool: VitPool,
    /// DINOv2's per-channel LayerScale on each residual branch.
    pub layer_scale: bool,
    /// CLIP's projection width (None: the embedding is `width` wide).
    pub proj: Option<usize>,
}

impl VitConfig {
    /// ViT-B/16 at 224 x 224 in timm's layout.
    pub fn base16() -> Self {
        Self {
            flavour: VitFlavour::Timm,
            image: 224,
            patch: 16,
            width: 768,
            depth: 12,
            heads: 12,
            mlp: 3072,
            act: VitAct::Gelu,
            eps: 1e-6,
            pool: VitPool::Cls,
            layer_scale: false,
            proj: None,
        }
    }

    /// Values per embedding.
    pub fn features(&self) -> usize {
        self.proj.unwrap_or(self.width)
    }

    fn tokens(&self) -> usize {
        (self.image / self.patch).pow(2) + 1
    }
}

/// Pre-norm self-attention and MLP, each a residual.
#[derive(Module, Debug)]
pub struct VitBlock {
    norm1: LayerNorm,
    qkv: Linear,
    proj: Linear,
    ls1: Option<Param<Tensor<1>>>,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    ls2: Option<Param<Tensor<1>>>,
    #[module(skip)]
    heads: usize,
    #[module(skip)]
    quick_gelu: bool,
}

fn scale(x: Tensor<3>, ls: &Option<Param<Tensor<1>>>) -> Tensor<3> {
    match ls {
        Some(g) => {
            let w = g.dims()[0];
            x * g.val().reshape([1, 1, w])
        }
        None => x,
    }
}

impl VitBlock {
    fn new(c: &VitConfig, device: &Device) -> Self {
        let norm = || {
            LayerNormConfig::new(c.width)
                .with_epsilon(c.eps)
                .init(device)
        };
        let linear = |i, o| LinearConfig::new(i, o).init(device);
        let ls = || {
            c.layer_scale
                .then(|| Param::from_tensor(Tensor::ones([c.width], device)))
        };
        Self {
            norm1: norm(),
            qkv: linear(c.width, 3 * c.width),
            proj: linear(c.width, c.width),
            ls1: ls(),
            norm2: norm(),
            fc1: linear(c.width, c.mlp),
            fc2: linear(c.mlp, c.width),
            ls2: ls(),
            heads: c.heads,
            quick_gelu: c.act == VitAct::QuickGelu,
        }
    }

    fn attention(&self, x: Tensor<3>) -> Tensor<3> {
        self.attention_with_weights(x).0
    }

    /// The attention's output and its weights (B, heads, T, T).
    fn attention_with_weights(&self, x: Tensor<3>) -> (Tensor<3>, Tensor<4>) {
        let [b, t, w] = x.dims();
        let (h, d) = (self.heads, w / self.heads);
        // (B, T, 3W) -> (3, B, H, T, D): q, k, v per head.
        let qkv = self
            .qkv
            .forward(x)
            .reshape([b, t, 3, h, d])
            .permute([2, 0, 3, 1, 4]);
        let part = |i: usize| {
            qkv.clone()
                .slice([i..i + 1, 0..b, 0..h, 0..t, 0..d])
                .reshape([b, h, t, d])
        };
        let (q, k, v) = (part(0), part(1), part(2));
        let att = softmax(q.matmul(k.swap_dims(2, 3)) * (d as f64).powf(-0.5), 3);
        let out = att.clone().matmul(v).swap_dims(1, 2).reshape([b, t, w]);
        (self.proj.forward(out), att)
    }

    fn mlp(&self, x: Tensor<3>) -> Tensor<3> {
        let h = self.fc1.forward(x);
        let h = if self.quick_gelu {
            h.clone() * sigmoid(h * 1.702)
        } else {
            gelu(h)
        };
        self.fc2.forward(h)
    }

    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let x = x.clone() + scale(self.attention(self.norm1.forward(x)), &self.ls1);
        x.clone() + scale(self.mlp(self.norm2.forward(x)), &self.ls2)
    }

    /// [`Self::forward`] and the block's attention weights averaged over heads (B, T, T).
    fn forward_with_attention(&self, x: Tensor<3>) -> (Tensor<3>, Tensor<3>) {
        let (a, att) = self.attention_with_weights(self.norm1.forward(x.clone()));
        let x = x + scale(a, &self.ls1);
        let [b, _, t, _] = att.dims();
        let mean = att.mean_dim(1).reshape([b, t, t]);
        (
            x.clone() + scale(self.mlp(self.norm2.forward(x)), &self.ls2),
            mean,
        )
    }
}

/// A Vision Transformer without its classifier.
#[derive(Module, Debug)]
pub struct Vit {
    patch_embed: Conv2d,
    cls_token: Param<Tensor<3>>,
    pos_embed: Param<Tensor<3>>,
    norm_pre: Option<LayerNorm>,
    blocks: Vec<VitBlock>,
    norm: LayerNorm,
    head: Option<Param<Tensor<2>>>,
    #[module(skip)]
    pool: VitPool,
    #[module(skip)]
    image: usize,
}

impl Vit {
    /// A network of `c` with placeholder weights (to receive imported ones).
    pub fn new(c: &VitConfig, device: &Device) -> Self {
        let norm = || {
            LayerNormConfig::new(c.width)
                .with_epsilon(c.eps)
                .init(device)
        };
        let clip = c.flavour == VitFlavour::Clip;
        Self {
            patch_embed: Conv2d::new([3, c.width], c.patch, c.patch, 0, !clip, device),
            cls_token: Param::from_tensor(Tensor::zeros([1, 1, c.width], device)),
            pos_embed: Param::from_tensor(Tensor::zeros([1, c.tokens(), c.width], device)),
            norm_pre: clip.then(norm),
            blocks: (0..c.depth).map(|_| VitBlock::new(c, device)).collect(),
            norm: norm(),
            head: c
                .proj
                .map(|p| Param::from_tensor(Tensor::zeros([c.width, p], device))),
            pool: c.pool,
            image: c.image,
        }
    }

    /// Each parameter's path here, the name the converter writes, and whether it is a
    /// linear weight (stored `[in, out]` here, `[out, in]` in the file).
    pub fn torch_names(c: &VitConfig) -> Vec<(String, String, bool)> {
        let mut v: Vec<(String, String, bool)> = Vec::new();
        let mut put = |here: &str, torch: &str, linear: bool| {
            v.push((here.into(), torch.into(), linear));
        };
        put("patch_embed.weight", "patch_embed.proj.weight", false);
        if c.flavour != VitFlavour::Clip {
            put("patch_embed.bias", "patch_embed.proj.bias", false);
        }
        put("cls_token", "cls_token", false);
        put("pos_embed", "pos_embed", false);
        let norm = |put: &mut dyn FnMut(&str, &str, bool), here: &str, torch: &str| {
            put(&format!("{here}.gamma"), &format!("{torch}.weight"), false);
            put(&format!("{here}.beta"), &format!("{torch}.bias"), false);
        };
        if c.flavour == VitFlavour::Clip {
            norm(&mut put, "norm_pre", "norm_pre");
        }
        for i in 0..c.depth {
            let (h, t) = (format!("blocks.{i}"), format!("blocks.{i}"));
            norm(&mut put, &format!("{h}.norm1"), &format!("{t}.norm1"));
            norm(&mut put, &format!("{h}.norm2"), &format!("{t}.norm2"));
            for (here, torch) in [
                ("qkv", "attn.qkv"),
                ("proj", "attn.proj"),
                ("fc1", "mlp.fc1"),
                ("fc2", "mlp.fc2"),
            ] {
                put(
                    &format!("{h}.{here}.weight"),
                    &format!("{t}.{torch}.weight"),
                    true,
                );
                put(
                    &format!("{h}.{here}.bias"),
                    &format!("{t}.{torch}.bias"),
                    false,
                );
            }
            if c.layer_scale {
                put(&format!("{h}.ls1"), &format!("{t}.ls1.gamma"), false);
                put(&format!("{h}.ls2"), &format!("{t}.ls2.gamma"), false);
            }
        }
        norm(&mut put, "norm", "norm");
        if c.proj.is_some() {
            put("head", "head.proj", false);
        }
        v
    }

    /// The class token and the patch tokens with their positions (B, 1 + P, width), before
    /// the blocks, and the patch grid.
    fn tokens(&self, x: Tensor<4>) -> (Tensor<3>, [usize; 2]) {
        let [b, _, ih, iw] = x.dims();
        assert!(
            ih == self.image && iw == self.image,
            "ViT input {ih} x {iw}: its positions are learned for {0} x {0}",
            self.image
        );
        let p = self.patch_embed.forward(x);
        let [_, w, gh, gw] = p.dims();
        let tokens = p.reshape([b, w, gh * gw]).swap_dims(1, 2);
        let cls = self.cls_token.val().expand([b, 1, w]);
        let mut x = Tensor::cat(vec![cls, tokens], 1) + self.pos_embed.val();
        if let Some(n) = &self.norm_pre {
            x = n.forward(x);
        }
        (x, [gh, gw])
    }

    /// The embedding (B, features) of normalised images (B, 3, image, image).
    pub fn forward(&self, x: Tensor<4>) -> Tensor<2> {
        self.forward_with_patches(x, 0).0
    }

    /// Attention rollout (Abnar and Zuidema, 2020) of normalised images: each block's
    /// head-averaged attention with the residual added (`0.5 A + 0.5 I`, rows renormalised),
    /// multiplied through the blocks; the class token's row over the patches, (B, grid h *
    /// grid w), and the grid.
    pub fn attention_rollout(&self, x: Tensor<4>) -> (Tensor<2>, [usize; 2]) {
        let [b, _, _, _] = x.dims();
        let (mut x, [gh, gw]) = self.tokens(x);
        let t = gh * gw + 1;
        let device = x.device();
        let eye = Tensor::<2>::eye(t, &device).unsqueeze::<3>();
        let mut rollout = eye.clone().expand([b, t, t]);
        for blk in &self.blocks {
            let (next, att) = blk.forward_with_attention(x);
            x = next;
            let a = att * 0.5 + eye.clone() * 0.5;
            let a = a.clone() / a.sum_dim(2);
            rollout = a.matmul(rollout);
        }
        let row = rollout.slice([0..b, 0..1, 1..t]).reshape([b, t - 1]);
        (row, [gh, gw])
    }

    /// The patch embedding and each block, the units fine-tuning freezes the first of.
    pub fn units(&self) -> usize {
        1 + self.blocks.len()
    }

    /// The embedding (B, features) and the patch tokens after the final LayerNorm (B, P,
    /// width), with the first `frozen` units outside the gradient.
    pub fn forward_with_patches(&self, x: Tensor<4>, frozen: usize) -> (Tensor<2>, Tensor<3>) {
        let [b, _, _, _] = x.dims();
        let (x, [gh, gw]) = self.tokens(x);
        let w = x.dims()[2];
        let mut x = detach_after(x, 1, frozen);
        for (i, blk) in self.blocks.iter().enumerate() {
            x = detach_after(blk.forward(x), i + 2, frozen);
        }
        let t = gh * gw + 1;
        let patches = x.clone().slice([0..b, 1..t, 0..w]);
        let pooled = match self.pool {
            VitPool::Cls => x.slice([0..b, 0..1, 0..w]),
            VitPool::Mean => patches.clone().mean_dim(1),
        };
        let e = self.norm.forward(pooled).reshape([b, w]);
        let e = match &self.head {
            Some(h) => e.matmul(h.val()),
            None => e,
        };
        (e, self.norm.forward(patches))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params;

    #[test]
    fn every_parameter_has_a_torch_name() {
        let device = Default::default();
        let mut small = VitConfig {
            image: 32,
            width: 24,
            depth: 2,
            heads: 3,
            mlp: 48,
            ..VitConfig::base16()
        };
        for (flavour, layer_scale, proj) in [
            (VitFlavour::Timm, false, None),
            (VitFlavour::Timm, true, None),
            (VitFlavour::Clip, false, Some(16)),
        ] {
            (small.flavour, small.layer_scale, small.proj) = (flavour, layer_scale, proj);
            let net = Vit::new(&small, &device);
            let mut paths: Vec<String> =
                params::collect(&net).into_iter().map(|p| p.path).collect();
            let mut named: Vec<String> = Vit::torch_names(&small)
                .into_iter()
                .map(|(p, _, _)| p)
                .collect();
            paths.sort();
            named.sort();
            assert_eq!(paths, named, "{flavour:?}");
            let x = Tensor::<4>::zeros([2, 3, 32, 32], &device);
            assert_eq!(net.forward(x).dims(), [2, small.features()]);
        }
    }
}
