//! Encoders as artefacts: a directory per encoder in a zoo, its weights
//! (`encoder.safetensors`) beside a card (`encoder.json`) that says what it is, where it came
//! from, what input it expects and its identity (a hash of the weights, which keys every
//! cache of its embeddings).
//!
//! Encoders enter the zoo by [`import`] (a torchvision-layout ResNet converted from PyTorch by
//! `tools/convert_encoder.py`: torchvision's own, R3M, VIP, MoCo-v3), [`extract`] (one
//! camera's encoder of any manirep policy checkpoint) or [`init_random`] (the random baseline). [`Encoder::open`] loads one and
//! [`Encoder::embed`] maps frames in [0, 1] to embeddings with the encoder's own
//! preprocessing: the centre crop the policy was trained with, or the resize to 224 x 224 and
//! ImageNet normalisation the ImageNet networks expect.

use crate::checkpoint::{self, TensorMap};
use anyhow::{Context, Result, bail};
use manirep_nn::burn;
use manirep_nn::burn::module::Module;
use manirep_nn::imagenet::{ImagenetResnet, ResnetDepth, fold_batch_norm};
use manirep_nn::vgg::Vgg16;
use manirep_nn::vision::{EncoderConfig, VisionEncoder};
use manirep_nn::vit::{Vit, VitAct, VitConfig, VitFlavour, VitPool};
use manirep_nn::{Device, Tensor, TensorData, params};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

/// The card's file name in an encoder's directory.
pub const CARD: &str = "encoder.json";
/// The weights' file name in an encoder's directory.
pub const WEIGHTS: &str = "encoder.safetensors";
/// The card format this build writes and reads.
const FORMAT: u32 = 1;
/// The prefix of every tensor in an encoder's weights.
const PREFIX: &str = "encoder";
/// torchvision's BatchNorm epsilon.
const BN_EPS: f64 = 1e-5;
/// ImageNet's channel means and standard deviations, as torchvision normalises.
const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// The network of an encoder.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum Architecture {
    /// A torchvision ResNet with BatchNorm folded ([`ImagenetResnet`]).
    Imagenet { depth: ResnetDepth },
    /// A Vision Transformer in timm's or CLIP's layout ([`Vit`]).
    Vit { config: VitConfig },
    /// torchvision's VGG-16 to `relu4_3` ([`Vgg16`]): the perceptual loss's network.
    Vgg16,
    /// A manirep camera encoder (trunk and pooling head of `policy.encoder`).
    Manirep { config: EncoderConfig },
}

/// What an encoder does to frames in [0, 1] before its network: centre crop, bilinear resize
/// (half-pixel centres, no antialiasing, as PyTorch's `interpolate`), then per-channel
/// `(x - mean) / std`.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Preprocess {
    /// Centre crop (height, width), before any resize.
    pub center_crop: Option<[usize; 2]>,
    /// Resize to (height, width).
    pub resize: Option<[usize; 2]>,
    /// Channel means subtracted.
    pub mean: [f32; 3],
    /// Channel standard deviations divided by.
    pub std: [f32; 3],
}

impl Preprocess {
    /// torchvision's ImageNet evaluation input for square frames: 224 x 224, normalised.
    pub fn imagenet() -> Self {
        Self {
            center_crop: None,
            resize: Some([224, 224]),
            mean: IMAGENET_MEAN,
            std: IMAGENET_STD,
        }
    }

    /// Frames (B, 3, H, W) in [0, 1] to the network's input, and its height and width.
    pub fn apply(
        &self,
        frames: &[f32],
        b: usize,
        h: usize,
        w: usize,
    ) -> Result<(Vec<f32>, [usize; 2])> {
        if frames.len() != b * 3 * h * w {
            bail!(
                "encoder input: {} values for {b} frames of 3 x {h} x {w}",
                frames.len()
            );
        }
        let (mut x, mut size) = (frames.to_vec(), [h, w]);
        if let Some([ch, cw]) = self.center_crop {
            if ch > h || cw > w {
                bail!(
                    "encoder input: {h} x {w} frames are smaller than the encoder's {ch} x {cw} crop"
                );
            }
            x = crop(&x, b * 3, size, [(h - ch) / 2, (w - cw) / 2], [ch, cw]);
            size = [ch, cw];
        }
        if let Some(out) = self.resize
            && out != size
        {
            x = resize_bilinear(&x, b * 3, size, out);
            size = out;
        }
        let plane = size[0] * size[1];
        for (i, v) in x.iter_mut().enumerate() {
            let c = (i / plane) % 3;
            *v = (*v - self.mean[c]) / self.std[c];
        }
        Ok((x, size))
    }
}

/// Cut `[top, left] + size` out of each of `planes` planes of `from`.
fn crop(
    x: &[f32],
    planes: usize,
    [h, w]: [usize; 2],
    [top, left]: [usize; 2],
    [ch, cw]: [usize; 2],
) -> Vec<f32> {
    let mut out = Vec::with_capacity(planes * ch * cw);
    for p in 0..planes {
        for y in 0..ch {
            let row = p * h * w + (top + y) * w + left;
            out.extend_from_slice(&x[row..row + cw]);
        }
    }
    out
}

/// Source index and weight of the next pixel for each output index, with half-pixel centres
/// and the top / left edge clamped (PyTorch's bilinear, `align_corners=False`).
fn taps(input: usize, output: usize) -> Vec<(usize, usize, f32)> {
    let scale = input as f64 / output as f64;
    (0..output)
        .map(|o| {
            let src = ((o as f64 + 0.5) * scale - 0.5).max(0.0);
            let i0 = (src.floor() as usize).min(input - 1);
            let i1 = (i0 + 1).min(input - 1);
            (i0, i1, (src - i0 as f64) as f32)
        })
        .collect()
}

/// Bilinear resize of each of `planes` planes from `[h, w]` to `[oh, ow]`.
fn resize_bilinear(x: &[f32], planes: usize, [h, w]: [usize; 2], [oh, ow]: [usize; 2]) -> Vec<f32> {
    let (ty, tx) = (taps(h, oh), taps(w, ow));
    let mut out = Vec::with_capacity(planes * oh * ow);
    for p in 0..planes {
        let plane = &x[p * h * w..(p + 1) * h * w];
        for &(y0, y1, ly) in &ty {
            for &(x0, x1, lx) in &tx {
                let top = plane[y0 * w + x0] * (1.0 - lx) + plane[y0 * w + x1] * lx;
                let bottom = plane[y1 * w + x0] * (1.0 - lx) + plane[y1 * w + x1] * lx;
                out.push(top * (1.0 - ly) + bottom * ly);
            }
        }
    }
    out
}

/// Where an encoder came from.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum Origin {
    /// Converted PyTorch weights.
    Import {
        /// The converted file, as given.
        file: String,
        /// The checkpoint family the converter named (torchvision, r3m, vip, mocov3).
        source: String,
    },
    /// Freshly drawn weights: the random-initialisation baseline.
    Random {
        /// The initialisation seed.
        seed: u64,
    },
    /// Fine-tuned by seed 001's Task Fusion Decoder (`manirep finetune`).
    Finetune {
        /// The encoder it started from: its name and id.
        base: String,
        base_id: String,
        /// The episode store whose clips it learned from.
        store: String,
        /// The perceptual tasks: oscc, pnr, scod.
        tasks: Vec<String>,
        /// Gradient steps, and the backbone units kept frozen of all.
        steps: usize,
        frozen_units: usize,
        units: usize,
    },
    /// One camera of a manirep policy checkpoint.
    Extract {
        /// The checkpoint's sidecar.
        checkpoint: String,
        /// Its training step.
        step: usize,
        /// The camera whose encoder this is.
        camera: String,
        /// "ema" or "model": which of the checkpoint's weights.
        weights: String,
    },
}

/// An encoder's card.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Card {
    /// Card format.
    pub format: u32,
    /// The encoder's name in its zoo (its directory's name).
    pub name: String,
    /// The network.
    pub architecture: Architecture,
    /// Its input.
    pub preprocess: Preprocess,
    /// Values per embedding.
    pub embedding_dim: usize,
    /// Where it came from.
    pub origin: Origin,
    /// The first 16 hex digits of the SHA-256 of its weights file: the identity caches use.
    pub id: String,
    /// manirep version that wrote it.
    pub manirep_version: String,
}

/// A zoo encoder's network.
// One per loaded encoder: the size difference costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Module, Debug)]
pub enum Net {
    Imagenet(ImagenetResnet),
    Vit(Vit),
    Vgg(Vgg16),
    Manirep(VisionEncoder),
}

/// A loaded encoder.
pub struct Encoder {
    /// Its card.
    pub card: Card,
    net: Net,
    device: Device,
}

impl Encoder {
    /// Load the encoder of directory `dir`.
    pub fn open(dir: &Path, device: &Device) -> Result<Self> {
        let card = read_card(dir)?;
        let weights = dir.join(WEIGHTS);
        let tensors = checkpoint::read_safetensors(&weights)?;
        let net = match &card.architecture {
            Architecture::Imagenet { depth } => Net::Imagenet(checkpoint::load_module(
                ImagenetResnet::new(*depth, device),
                &tensors,
                PREFIX,
                device,
                &weights,
            )?),
            Architecture::Vit { config } => Net::Vit(checkpoint::load_module(
                Vit::new(config, device),
                &tensors,
                PREFIX,
                device,
                &weights,
            )?),
            Architecture::Vgg16 => Net::Vgg(checkpoint::load_module(
                Vgg16::new(device),
                &tensors,
                PREFIX,
                device,
                &weights,
            )?),
            Architecture::Manirep { config } => Net::Manirep(checkpoint::load_module(
                config.init(device),
                &tensors,
                PREFIX,
                device,
                &weights,
            )?),
        };
        Ok(Self {
            card,
            net,
            device: device.clone(),
        })
    }

    /// Embeddings (B, embedding_dim), row-major, of frames (B, 3, H, W) in [0, 1].
    pub fn embed(&self, frames: &[f32], b: usize, h: usize, w: usize) -> Result<Vec<f32>> {
        let (x, [ih, iw]) = self.card.preprocess.apply(frames, b, h, w)?;
        let x = Tensor::<4>::from_data(TensorData::new(x, [b, 3, ih, iw]), &self.device);
        let e = match &self.net {
            Net::Imagenet(n) => n.forward(x),
            Net::Vit(n) => n.forward(x),
            Net::Vgg(n) => n.forward(x),
            Net::Manirep(n) => n.forward(x),
        };
        Ok(params::to_vec(&e))
    }
}

impl Encoder {
    /// The frames (B, 3, H, W) in [0, 1] as the network reads them, on its device.
    pub fn prepare(&self, frames: &[f32], b: usize, h: usize, w: usize) -> Result<Tensor<4>> {
        let (x, [ih, iw]) = self.card.preprocess.apply(frames, b, h, w)?;
        Ok(Tensor::<4>::from_data(
            TensorData::new(x, [b, 3, ih, iw]),
            &self.device,
        ))
    }

    /// The network, for training it further.
    pub fn into_net(self) -> Net {
        self.net
    }

    /// The network by reference.
    pub fn net(&self) -> &Net {
        &self.net
    }
}

impl Net {
    /// Units in order (see [`Net::features`]); `None` for a network fine-tuning does not
    /// train (VGG-16, a loss network).
    pub fn units(&self) -> Option<usize> {
        match self {
            Net::Imagenet(n) => Some(n.units()),
            Net::Vit(n) => Some(n.units()),
            Net::Manirep(n) => Some(n.units()),
            Net::Vgg(_) => None,
        }
    }

    /// A frame's global feature (B, Cg), its embedding, and its spatial tokens (B, P, Cs):
    /// the last feature map's cells of a convolutional network, the patch tokens of a ViT;
    /// the first `frozen` units outside the gradient.
    pub fn features(&self, x: Tensor<4>, frozen: usize) -> (Tensor<2>, Tensor<3>) {
        let tokens = |f: Tensor<4>| {
            let [b, c, h, w] = f.dims();
            f.reshape([b, c, h * w]).swap_dims(1, 2)
        };
        match self {
            Net::Imagenet(n) => {
                let f = n.feature_map_frozen(x, frozen);
                let [b, c, _, _] = f.dims();
                let g = tokens(f.clone()).mean_dim(1).reshape([b, c]);
                (g, tokens(f))
            }
            Net::Vit(n) => n.forward_with_patches(x, frozen),
            Net::Manirep(n) => {
                let f = n.feature_map_frozen(x, frozen);
                (n.pool(f.clone()), tokens(f))
            }
            Net::Vgg(_) => panic!("VGG-16 is not fine-tuned (Net::units is None)"),
        }
    }

    /// The last feature map (B, C, h, w) of a convolutional network; `None` for a ViT or VGG.
    pub fn last_map(&self, x: Tensor<4>) -> Option<Tensor<4>> {
        match self {
            Net::Imagenet(n) => Some(n.feature_map(x)),
            Net::Manirep(n) => Some(n.feature_map(x)),
            Net::Vit(_) | Net::Vgg(_) => None,
        }
    }

    /// A ViT's attention rollout over its patches (B, P) and the patch grid; `None` for
    /// other networks.
    pub fn attention_rollout(&self, x: Tensor<4>) -> Option<(Tensor<2>, [usize; 2])> {
        match self {
            Net::Vit(n) => Some(n.attention_rollout(x)),
            _ => None,
        }
    }

    /// The embedding of a convolutional network's last feature map (see [`Net::last_map`]).
    pub fn pool_map(&self, f: Tensor<4>) -> Tensor<2> {
        match self {
            Net::Imagenet(_) => {
                let [b, c, h, w] = f.dims();
                f.reshape([b, c, h * w]).mean_dim(2).reshape([b, c])
            }
            Net::Manirep(n) => n.pool(f),
            Net::Vit(_) | Net::Vgg(_) => panic!("pool_map of a network without a feature map"),
        }
    }

    /// Its weights as a zoo entry's tensors.
    pub fn tensors(&self) -> TensorMap {
        let mut t = TensorMap::new();
        match self {
            Net::Imagenet(n) => checkpoint::add_module(&mut t, PREFIX, n),
            Net::Vit(n) => checkpoint::add_module(&mut t, PREFIX, n),
            Net::Vgg(n) => checkpoint::add_module(&mut t, PREFIX, n),
            Net::Manirep(n) => checkpoint::add_module(&mut t, PREFIX, n),
        }
        t
    }
}

/// Write `net` as encoder `name` of `zoo`: `base`'s card with its new origin.
pub fn write_trained(
    zoo: &Path,
    name: &str,
    base: &Card,
    net: &Net,
    origin: Origin,
) -> Result<Card> {
    check_name(name)?;
    write_entry(
        zoo,
        Card {
            name: name.into(),
            origin,
            id: String::new(),
            manirep_version: env!("CARGO_PKG_VERSION").into(),
            ..base.clone()
        },
        &net.tensors(),
    )
}

/// Read and check the card of directory `dir`.
pub fn read_card(dir: &Path) -> Result<Card> {
    let path = dir.join(CARD);
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "encoder {}: no {CARD} (not an encoder directory?)",
            dir.display()
        )
    })?;
    let card: Card =
        serde_json::from_str(&text).with_context(|| format!("encoder card {}", path.display()))?;
    if card.format != FORMAT {
        bail!(
            "encoder card {}: format {} (this build reads {FORMAT})",
            path.display(),
            card.format
        );
    }
    Ok(card)
}

/// The directory of encoder `name` in `zoo`, or `name` itself when it is a directory path.
pub fn resolve(zoo: &Path, name: &str) -> PathBuf {
    let direct = Path::new(name);
    if direct.join(CARD).is_file() {
        direct.to_path_buf()
    } else {
        zoo.join(name)
    }
}

/// Every encoder of `zoo` by name; a directory without a readable card is an error naming it.
pub fn list(zoo: &Path) -> Result<Vec<Card>> {
    let mut cards = Vec::new();
    let Ok(entries) = std::fs::read_dir(zoo) else {
        return Ok(cards);
    };
    for e in entries {
        let path = e?.path();
        let hidden = path
            .file_name()
            .is_some_and(|n| n.to_string_lossy().starts_with('.'));
        if path.is_dir() && !hidden {
            cards.push(read_card(&path)?);
        }
    }
    cards.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(cards)
}

fn check_name(name: &str) -> Result<()> {
    let ok = !name.is_empty()
        && !name.starts_with('.')
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "._-".contains(c));
    if !ok {
        bail!("encoder name '{name}': use letters, digits, '.', '_' and '-'");
    }
    Ok(())
}

/// Write an encoder into `zoo/name` whole or not at all (a hidden staging directory renamed
/// into place); an existing encoder of that name is an error.
fn write_entry(zoo: &Path, card: Card, tensors: &TensorMap) -> Result<Card> {
    check_name(&card.name)?;
    let dest = zoo.join(&card.name);
    if dest.exists() {
        bail!(
            "encoder '{}' already exists in {} (pick another --name)",
            card.name,
            zoo.display()
        );
    }
    let staging = zoo.join(format!(".{}.tmp{}", card.name, std::process::id()));
    let _ = std::fs::remove_dir_all(&staging);
    std::fs::create_dir_all(&staging).with_context(|| format!("creating {}", staging.display()))?;
    let bytes = checkpoint::to_safetensors(tensors)?;
    let digest = Sha256::digest(&bytes);
    let card = Card {
        id: digest.iter().take(8).map(|b| format!("{b:02x}")).collect(),
        ..card
    };
    checkpoint::write_atomic(&staging.join(WEIGHTS), &bytes)?;
    checkpoint::write_atomic(
        &staging.join(CARD),
        serde_json::to_string_pretty(&card)?.as_bytes(),
    )?;
    std::fs::rename(&staging, &dest)
        .with_context(|| format!("moving {} to {}", staging.display(), dest.display()))?;
    Ok(card)
}

/// A converted file's metadata (what `tools/convert_encoder.py` wrote beside the tensors).
fn converted_metadata(file: &Path) -> Result<std::collections::HashMap<String, String>> {
    let bytes =
        std::fs::read(file).with_context(|| format!("encoder weights {}", file.display()))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
        .with_context(|| format!("encoder weights {}: not a safetensors file", file.display()))?;
    let meta = meta.metadata().clone().unwrap_or_default();
    if !meta.contains_key("arch") {
        bail!(
            "encoder weights {}: no 'arch' in its metadata (convert it with tools/convert_encoder.py)",
            file.display()
        );
    }
    Ok(meta)
}

/// Import an encoder converted by `tools/convert_encoder.py` (a torchvision-layout ResNet or
/// a timm / CLIP ViT) as encoder `name` of `zoo`.
pub fn import(file: &Path, zoo: &Path, name: &str, device: &Device) -> Result<Card> {
    check_name(name)?;
    let meta = converted_metadata(file)?;
    let torch = checkpoint::read_safetensors(file)?;
    let (architecture, preprocess, dim, tensors) = match meta["arch"].as_str() {
        "resnet18" => resnet_tensors(file, &torch, ResnetDepth::Resnet18, device)?,
        "resnet50" => resnet_tensors(file, &torch, ResnetDepth::Resnet50, device)?,
        "vit" => vit_tensors(file, &torch, &meta, device)?,
        "vgg16" => vgg_tensors(file, &torch, device)?,
        other => bail!(
            "encoder weights {}: architecture '{other}' is not one manirep imports (resnet18, resnet50, vit, vgg16)",
            file.display()
        ),
    };
    let card = Card {
        format: FORMAT,
        name: name.into(),
        architecture,
        preprocess,
        embedding_dim: dim,
        origin: Origin::Import {
            file: file.display().to_string(),
            source: meta
                .get("source")
                .cloned()
                .unwrap_or_else(|| "torchvision".into()),
        },
        id: String::new(),
        manirep_version: env!("CARGO_PKG_VERSION").into(),
    };
    write_entry(zoo, card, &tensors)
}

type Imported = (Architecture, Preprocess, usize, TensorMap);

fn tensor<'a>(file: &Path, torch: &'a TensorMap, key: &str) -> Result<&'a (Vec<usize>, Vec<f32>)> {
    torch
        .get(key)
        .with_context(|| format!("encoder weights {}: no tensor '{key}'", file.display()))
}

/// A ResNet's folded convolutions, checked by loading them.
fn resnet_tensors(
    file: &Path,
    torch: &TensorMap,
    depth: ResnetDepth,
    device: &Device,
) -> Result<Imported> {
    let mut tensors = TensorMap::new();
    for (path, kernel, bn) in ImagenetResnet::torch_names(depth) {
        let (shape, k) = tensor(file, torch, &kernel)?;
        let stats: Vec<&[f32]> = ["weight", "bias", "running_mean", "running_var"]
            .iter()
            .map(|s| tensor(file, torch, &format!("{bn}.{s}")).map(|t| t.1.as_slice()))
            .collect::<Result<_>>()?;
        if stats.iter().any(|s| s.len() != shape[0]) {
            bail!(
                "encoder weights {}: '{bn}' does not match '{kernel}' ({} channels)",
                file.display(),
                shape[0]
            );
        }
        let (w, b) = fold_batch_norm(k, [stats[0], stats[1], stats[2], stats[3]], BN_EPS);
        tensors.insert(format!("{PREFIX}/{path}.weight"), (shape.clone(), w));
        tensors.insert(format!("{PREFIX}/{path}.bias"), (vec![shape[0]], b));
    }
    checkpoint::load_module(
        ImagenetResnet::new(depth, device),
        &tensors,
        PREFIX,
        device,
        file,
    )?;
    let arch = Architecture::Imagenet { depth };
    Ok((arch, Preprocess::imagenet(), depth.features(), tensors))
}

/// VGG-16's ten convolutions, checked by loading them.
fn vgg_tensors(file: &Path, torch: &TensorMap, device: &Device) -> Result<Imported> {
    let mut tensors = TensorMap::new();
    for (here, name) in Vgg16::torch_names() {
        for part in ["weight", "bias"] {
            let t = tensor(file, torch, &format!("{name}.{part}"))?;
            tensors.insert(format!("{PREFIX}/{here}.{part}"), t.clone());
        }
    }
    checkpoint::load_module(Vgg16::new(device), &tensors, PREFIX, device, file)?;
    Ok((Architecture::Vgg16, Preprocess::imagenet(), 512, tensors))
}

/// The perceptual-loss network of encoder directory `dir` (a VGG-16 import), on `device`.
pub fn open_vgg(dir: &Path, device: &Device) -> Result<Vgg16> {
    let card = read_card(dir)?;
    if card.architecture != Architecture::Vgg16 {
        bail!(
            "encoder {}: a perceptual loss needs a VGG-16 (`tools/convert_encoder.py --arch vgg16`), not {:?}",
            dir.display(),
            card.architecture
        );
    }
    let weights = dir.join(WEIGHTS);
    let tensors = checkpoint::read_safetensors(&weights)?;
    checkpoint::load_module(Vgg16::new(device), &tensors, PREFIX, device, &weights)
}

/// A ViT's shape from its tensors and the converter's metadata, and its tensors under the
/// network's paths (linear weights transposed to burn's `[in, out]`), checked by loading them.
fn vit_tensors(
    file: &Path,
    torch: &TensorMap,
    meta: &std::collections::HashMap<String, String>,
    device: &Device,
) -> Result<Imported> {
    let bad = |what: &str| anyhow::anyhow!("encoder weights {}: {what}", file.display());
    let get = |k: &str| {
        meta.get(k)
            .ok_or_else(|| bad(&format!("no '{k}' in its metadata")))
    };
    let num = |k: &str| -> Result<f64> {
        get(k)?
            .parse()
            .map_err(|_| bad(&format!("metadata '{k}' is not a number")))
    };
    let triple = |k: &str| -> Result<[f32; 3]> {
        serde_json::from_str(get(k)?).map_err(|_| bad(&format!("metadata '{k}' is not 3 numbers")))
    };
    let shape = |k: &str| tensor(file, torch, k).map(|t| t.0.clone());
    let mut depth = 0;
    while torch.contains_key(&format!("blocks.{depth}.norm1.weight")) {
        depth += 1;
    }
    let config = VitConfig {
        flavour: match get("flavour")?.as_str() {
            "clip" => VitFlavour::Clip,
            _ => VitFlavour::Timm,
        },
        image: num("image")? as usize,
        patch: *shape("patch_embed.proj.weight")?.last().unwrap_or(&0),
        width: *shape("cls_token")?.last().unwrap_or(&0),
        depth,
        heads: num("heads")? as usize,
        mlp: shape("blocks.0.mlp.fc1.weight")?[0],
        act: match get("act")?.as_str() {
            "quick-gelu" => VitAct::QuickGelu,
            _ => VitAct::Gelu,
        },
        eps: num("eps")?,
        pool: match get("pool")?.as_str() {
            "mean" => VitPool::Mean,
            _ => VitPool::Cls,
        },
        layer_scale: torch.contains_key("blocks.0.ls1.gamma"),
        proj: torch.get("head.proj").map(|t| t.0[1]),
    };
    if config.heads == 0 || !config.width.is_multiple_of(config.heads) || config.patch == 0 {
        bail!(
            "encoder weights {}: {} heads do not divide width {}",
            file.display(),
            config.heads,
            config.width
        );
    }
    let mut tensors = TensorMap::new();
    for (here, name, linear) in Vit::torch_names(&config) {
        let (s, v) = tensor(file, torch, &name)?;
        let (s, v) = if linear {
            let (o, i) = (s[0], s[1]);
            let t = (0..i * o).map(|k| v[(k % o) * i + k / o]).collect();
            (vec![i, o], t)
        } else {
            (s.clone(), v.clone())
        };
        tensors.insert(format!("{PREFIX}/{here}"), (s, v));
    }
    let preprocess = Preprocess {
        center_crop: None,
        resize: Some([config.image, config.image]),
        mean: triple("mean")?,
        std: triple("std")?,
    };
    checkpoint::load_module(Vit::new(&config, device), &tensors, PREFIX, device, file)?;
    let dim = config.features();
    Ok((Architecture::Vit { config }, preprocess, dim, tensors))
}

/// A manirep camera encoder of `config` with weights drawn from `seed` (the random-init
/// encoder every diagnostics study compares against), reading the centre `crop` of a frame.
pub fn init_random(
    config: &EncoderConfig,
    crop: Option<[usize; 2]>,
    seed: u64,
    zoo: &Path,
    name: &str,
) -> Result<Card> {
    check_name(name)?;
    let device = Device::flex();
    let enc = manirep_nn::backend::seeded_module(&device, seed, || config.init(&device));
    let mut tensors = TensorMap::new();
    checkpoint::add_module(&mut tensors, PREFIX, &enc);
    write_entry(
        zoo,
        Card {
            format: FORMAT,
            name: name.into(),
            architecture: Architecture::Manirep {
                config: config.clone(),
            },
            preprocess: Preprocess {
                center_crop: crop,
                resize: None,
                mean: [0.0; 3],
                std: [1.0; 3],
            },
            embedding_dim: config.out_dim,
            origin: Origin::Random { seed },
            id: String::new(),
            manirep_version: env!("CARGO_PKG_VERSION").into(),
        },
        &tensors,
    )
}

/// Extract camera `camera` (`top` or `image_top`; default: the first) of a policy checkpoint as encoder `name` of
/// `zoo`, from its EMA weights unless `raw`.
pub fn extract(
    ckpt: &Path,
    camera: Option<&str>,
    raw: bool,
    zoo: &Path,
    name: &str,
) -> Result<Card> {
    check_name(name)?;
    let side_path = checkpoint::resolve(ckpt)?;
    let side = checkpoint::read_sidecar(&side_path)?;
    let cams = &side.config.data.cameras;
    let index = match camera {
        None => 0,
        // A camera by its frames key (`image_top`) or its name (`top`).
        Some(c) => cams
            .iter()
            .position(|n| n == c || n.strip_prefix("image_") == Some(c))
            .with_context(|| {
                format!(
                    "checkpoint {}: no camera '{c}' (it has {})",
                    side_path.display(),
                    cams.join(", ")
                )
            })?,
    };
    let camera = cams.get(index).cloned().unwrap_or_else(|| "camera0".into());
    let weights = if raw { "model" } else { "ema" };
    let all = checkpoint::read_safetensors(&side_path.with_file_name(&side.tensors))?;
    let from = format!("{weights}/obs_encoder.cameras.{index}.");
    let tensors: TensorMap = all
        .into_iter()
        .filter_map(|(k, v)| {
            k.strip_prefix(&from)
                .map(|rest| (format!("{PREFIX}/{rest}"), v))
        })
        .collect();
    if tensors.is_empty() {
        bail!(
            "checkpoint {}: no tensors under '{from}'",
            side_path.display()
        );
    }
    let mut config = side.config.policy.encoder.clone();
    // The card's network standardises as this camera's encoder did.
    config.standardise = config.standardisation(index).into_iter().collect();
    let out_dim = config.out_dim;
    write_entry(
        zoo,
        Card {
            format: FORMAT,
            name: name.into(),
            architecture: Architecture::Manirep { config },
            preprocess: Preprocess {
                center_crop: side.config.policy.crop,
                resize: None,
                mean: [0.0; 3],
                std: [1.0; 3],
            },
            embedding_dim: out_dim,
            origin: Origin::Extract {
                checkpoint: side_path.display().to_string(),
                step: side.step,
                camera,
                weights: weights.into(),
            },
            id: String::new(),
            manirep_version: env!("CARGO_PKG_VERSION").into(),
        },
        &tensors,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bilinear_matches_half_pixel_centres() {
        // 2 -> 4: PyTorch gives [a, 0.75a + 0.25b, 0.25a + 0.75b, b].
        let out = resize_bilinear(&[0.0, 1.0], 1, [1, 2], [1, 4]);
        assert_eq!(out, vec![0.0, 0.25, 0.75, 1.0]);
        let same = resize_bilinear(&[0.1, 0.2, 0.3, 0.4], 1, [2, 2], [2, 2]);
        assert_eq!(same, vec![0.1, 0.2, 0.3, 0.4]);
    }

    #[test]
    fn names_are_checked() {
        assert!(check_name("r3m-resnet50_v1.2").is_ok());
        for bad in ["", ".hidden", "a/b", "x y"] {
            assert!(check_name(bad).is_err(), "{bad}");
        }
    }
}
