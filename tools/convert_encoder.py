#!/usr/bin/env python3
"""Convert a PyTorch encoder checkpoint into the safetensors file `manirep encoder import` reads.

ResNets (``--arch resnet18 | resnet50``), each a torchvision ResNet under its own prefix:

  torchvision  a plain state dict (``torchvision.models.resnet50(weights=...).state_dict()``
               saved with ``torch.save``), keys ``conv1.weight``, ``layer1.0.bn1.running_mean``...
  r3m          R3M's ``model.pt``: ``ckpt["r3m"]``, keys ``module.convnet.<torchvision key>``
  vip          VIP's ``model.pt``: ``ckpt["vip"]``, keys ``module.convnet.<torchvision key>``
  mocov3       MoCo-v3's ResNet-50 ``r-50-*.pth.tar``: ``ckpt["state_dict"]``, keys
               ``module.base_encoder.<torchvision key>`` (the momentum encoder is dropped)

VGG-16 (``--arch vgg16 --source torchvision``): torchvision's ``vgg16`` state dict; the ten
convolutions up to ``relu4_3`` (``features.0`` ... ``features.21``), the network of the
reconstruction probes' perceptual loss (``manirep frozen recon --perceptual``).

Vision Transformers (``--arch vit``; the width, depth, patch and input size are read from the
weights, the heads are width / 64 unless ``--heads`` says otherwise):

  timm         timm's ``VisionTransformer`` state dict (``vit_base_patch16_224`` etc.), also
               under ``model`` / ``state_dict`` / ``teacher`` and behind ``module.`` /
               ``backbone.`` / ``encoder.`` prefixes: the layout of MAE
               (``mae_pretrain_vit_base.pth``), MVP, VC-1 and iBOT checkpoints
  dinov2       DINOv2's ``dinov2_vitb14_pretrain.pth`` (timm's layout with LayerScale,
               patch 14 at 518 x 518; ``mask_token`` is dropped)
  clip         CLIP's visual tower: OpenAI's ``ViT-B-16.pt`` (a TorchScript archive) or an
               open_clip state dict, keys ``visual.*``; renamed into timm's layout (``ln_pre``
               -> ``norm_pre``, ``in_proj_weight`` -> ``attn.qkv.weight``, ``ln_post`` ->
               ``norm``, ``proj`` -> ``head.proj``). OpenAI's weights use QuickGELU
               (``--act quick-gelu``, the default for this source); open_clip's LAION models GELU.

``--image N`` resamples a ViT's learned positions to an N x N input (bicubic, antialiased, as
timm's ``resample_abs_pos_embed``), e.g. DINOv2's 518 x 518 to 224 x 224.

``--pool mean`` embeds by the mean of the patch tokens and the final norm (timm's
``global_pool="avg"`` with ``fc_norm``, which is then the norm converted), instead of the
class token.

For a ResNet the output holds every convolution kernel and BatchNorm tensor (weight, bias,
running_mean, running_var) under its torchvision name as float32; the classifier /
projection head (``fc.*``) and ``num_batches_tracked`` are dropped. For a ViT it holds every
tensor of the patch embedding, positions, blocks and final norm under timm's names (and
CLIP's projection as ``head.proj``), with the classifier dropped. The metadata names the
architecture, the source and (ViT) the heads, activation, pooling, LayerNorm epsilon and the
normalisation the family expects (ImageNet's; CLIP's own), which ``manirep encoder import``
records in the encoder's card. The script refuses a checkpoint that lacks any tensor the
architecture needs, naming the first.

``--fixture DIR`` instead writes the test fixture of ``crates/policy/tests/encoder_zoo.rs``
for ``--arch`` and ``--source``: a network of that architecture (torchvision's ResNet;
timm's ``vit_base_patch16_224``; open_clip's ``ViT-B-16-quickgelu`` visual tower) whose
parameters (and BatchNorm statistics) are filled with a deterministic pattern (so that the
file compresses to kilobytes with zstd while every tensor differs, no two transposes alike),
saved as the source's checkpoint and converted by this script's own path; then the embedding
(bilinear resize to 224 x 224 without antialiasing, the family's normalisation, the network's
own pooling) of two pattern images, pixel ``((7c + 13y + 29x + 31b) mod 256) / 255`` of image
b at 64 x 80. Writes ``<arch>_<source>.safetensors.zst`` and ``<arch>_<source>.json``.

Usage:
  .venv-tools/bin/python tools/convert_encoder.py CHECKPOINT --arch resnet50 --source r3m --out r3m.safetensors
  .venv-tools/bin/python tools/convert_encoder.py mae_pretrain_vit_base.pth --arch vit --source timm --out mae.safetensors
  .venv-tools/bin/python tools/convert_encoder.py ViT-B-16.pt --arch vit --source clip --out clip.safetensors
  .venv-tools/bin/python tools/convert_encoder.py --fixture crates/policy/tests/fixtures/encoders --arch resnet18 --source torchvision
"""

import argparse
import json
import os
import sys
import tempfile

import torch
import torch.nn.functional as F
import torchvision
from safetensors.torch import save_file

PREFIX = {
    "torchvision": (None, ""),
    "r3m": ("r3m", "module.convnet."),
    "vip": ("vip", "module.convnet."),
    "mocov3": ("state_dict", "module.base_encoder."),
}
MEAN = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
STD = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)


IMAGENET = ([0.485, 0.456, 0.406], [0.229, 0.224, 0.225])
CLIP_NORM = ([0.48145466, 0.4578275, 0.40821073], [0.26862954, 0.26130258, 0.27577711])
VIT_SOURCES = ("timm", "dinov2", "clip")
ENTRIES = ("model", "state_dict", "teacher")
PREFIXES = ("module.", "backbone.", "encoder.")


def vit_state(checkpoint, source):
    """The checkpoint's ViT state dict, unwrapped from its entry and prefixes."""
    if source == "clip":
        try:
            state = torch.jit.load(checkpoint, map_location="cpu").state_dict()
        except RuntimeError:
            state = torch.load(checkpoint, map_location="cpu", weights_only=True)
        vis = {k[len("visual."):]: v for k, v in state.items() if k.startswith("visual.")}
        return vis or state
    state = torch.load(checkpoint, map_location="cpu", weights_only=True)
    for e in ENTRIES:
        if isinstance(state, dict) and e in state and isinstance(state[e], dict):
            state = state[e]
            break
    changed = True
    while changed:
        changed = False
        for p in PREFIXES:
            if state and all(k.startswith(p) for k in state):
                state = {k[len(p):]: v for k, v in state.items()}
                changed = True
    return state


def clip_to_timm(vis):
    """CLIP's visual tower under timm's names (no classifier)."""
    out = {
        "patch_embed.proj.weight": vis["conv1.weight"],
        "cls_token": vis["class_embedding"].reshape(1, 1, -1),
        "pos_embed": vis["positional_embedding"].unsqueeze(0),
        "norm_pre.weight": vis["ln_pre.weight"], "norm_pre.bias": vis["ln_pre.bias"],
        "norm.weight": vis["ln_post.weight"], "norm.bias": vis["ln_post.bias"],
        "head.proj": vis["proj"],
    }
    i = 0
    while f"transformer.resblocks.{i}.ln_1.weight" in vis:
        r, b = f"transformer.resblocks.{i}.", f"blocks.{i}."
        for here, there in [("norm1", "ln_1"), ("norm2", "ln_2"), ("attn.proj", "attn.out_proj"),
                            ("mlp.fc1", "mlp.c_fc"), ("mlp.fc2", "mlp.c_proj")]:
            for s in ("weight", "bias"):
                out[f"{b}{here}.{s}"] = vis[f"{r}{there}.{s}"]
        out[f"{b}attn.qkv.weight"] = vis[f"{r}attn.in_proj_weight"]
        out[f"{b}attn.qkv.bias"] = vis[f"{r}attn.in_proj_bias"]
        i += 1
    return out


def resample_positions(pos, side, new_side):
    """The learned positions (1, 1 + side^2, w) of a side x side patch grid resampled to
    new_side x new_side (bicubic, antialiased, as timm's resample_abs_pos_embed), the class
    token's kept."""
    cls, grid = pos[:, :1], pos[:, 1:]
    w = grid.shape[-1]
    grid = grid.reshape(1, side, side, w).permute(0, 3, 1, 2).to(torch.float32)
    grid = F.interpolate(grid, size=(new_side, new_side), mode="bicubic", align_corners=False, antialias=True)
    return torch.cat([cls, grid.permute(0, 2, 3, 1).reshape(1, new_side * new_side, w)], dim=1)


def convert_vit(checkpoint, source, out, heads=None, act=None, pool="cls", image=None):
    state = vit_state(checkpoint, source)
    clip = source == "clip"
    if clip:
        missing = [k for k in ("conv1.weight", "class_embedding", "positional_embedding", "ln_pre.weight",
                               "ln_post.weight", "proj", "transformer.resblocks.0.ln_1.weight") if k not in state]
        if missing:
            sys.exit(f"{checkpoint}: no tensor '{missing[0]}' (is it a CLIP ViT checkpoint?)")
        state = clip_to_timm(state)
    if pool == "mean" and "fc_norm.weight" in state:
        state = dict(state, **{"norm.weight": state["fc_norm.weight"], "norm.bias": state["fc_norm.bias"]})
    depth = 0
    while f"blocks.{depth}.norm1.weight" in state:
        depth += 1
    if depth == 0 or "pos_embed" not in state:
        sys.exit(f"{checkpoint}: no 'blocks.0.norm1.weight' / 'pos_embed' (is it a {source} ViT checkpoint?)")
    width = state["cls_token"].shape[-1]
    patch = state["patch_embed.proj.weight"].shape[-1]
    tokens = state["pos_embed"].shape[1]
    side = int(round((tokens - 1) ** 0.5))
    if side * side != tokens - 1:
        sys.exit(f"{checkpoint}: pos_embed has {tokens} tokens, not a class token and a square grid")
    if image and image != side * patch:
        if image % patch:
            sys.exit(f"--image {image} is not a multiple of the patch size {patch}")
        state = dict(state, pos_embed=resample_positions(state["pos_embed"], side, image // patch))
        side = image // patch
    layer_scale = "blocks.0.ls1.gamma" in state
    keys = ["patch_embed.proj.weight", "cls_token", "pos_embed", "norm.weight", "norm.bias"]
    keys += [] if clip else ["patch_embed.proj.bias"]
    keys += ["norm_pre.weight", "norm_pre.bias", "head.proj"] if clip else []
    for i in range(depth):
        for n in ("norm1", "norm2", "attn.qkv", "attn.proj", "mlp.fc1", "mlp.fc2"):
            keys += [f"blocks.{i}.{n}.weight", f"blocks.{i}.{n}.bias"]
        keys += [f"blocks.{i}.ls1.gamma", f"blocks.{i}.ls2.gamma"] if layer_scale else []
    tensors = {}
    for k in keys:
        if k not in state:
            sys.exit(f"{checkpoint}: no tensor '{k}' (is it a {source} ViT checkpoint?)")
        tensors[k] = state[k].detach().to(torch.float32).contiguous()
    mean, std = CLIP_NORM if clip else IMAGENET
    act = act or ("quick-gelu" if clip else "gelu")
    meta = {"arch": "vit", "source": source, "layout": "timm", "flavour": "clip" if clip else "timm",
            "image": str(side * patch), "heads": str(heads or width // 64), "act": act, "pool": pool,
            "eps": "1e-5" if clip else "1e-6", "mean": json.dumps(mean), "std": json.dumps(std)}
    save_file(tensors, out, metadata=meta)
    return tensors


def architecture(arch):
    return getattr(torchvision.models, arch)(weights=None)


VGG_CONVS = (0, 2, 5, 7, 10, 12, 14, 17, 19, 21)


def needed_keys(arch):
    """The torchvision names manirep reads: every state-dict entry but the classifier (VGG:
    the convolutions up to relu4_3)."""
    if arch == "vgg16":
        return [f"features.{i}.{p}" for i in VGG_CONVS for p in ("weight", "bias")]
    return [k for k in architecture(arch).state_dict()
            if not k.startswith("fc.") and not k.endswith("num_batches_tracked")]


def convert(checkpoint, arch, source, out):
    ckpt = torch.load(checkpoint, map_location="cpu", weights_only=True)
    entry, prefix = PREFIX[source]
    state = ckpt[entry] if entry else ckpt
    tensors = {}
    for key in needed_keys(arch):
        full = prefix + key
        if full not in state:
            sys.exit(f"{checkpoint}: no tensor '{full}' (is it a {source} {arch} checkpoint?)")
        tensors[key] = state[full].detach().to(torch.float32).contiguous()
    save_file(tensors, out, metadata={"arch": arch, "source": source, "layout": "torchvision"})
    return tensors


def pattern(shape, k, scale, offset=0.0):
    n = 1
    for d in shape:
        n *= d
    i = torch.arange(n, dtype=torch.int64)
    v = ((i * 7919 + k * 104729) % 23 - 11).to(torch.float64) / 11.0
    return (offset + scale * v).to(torch.float32).view(shape)


def fill_pattern(state, names):
    """The policy fixtures' weights (tools/lerobot_policy_fixture.py,
    tools/diffusion_policy_fixture.py): tensor k of `names` of the state dict filled with
    `pattern`, kernels and Linear weights scaled by their fan-in, 1-D weights (norm gains)
    about 0.5, biases small."""
    with torch.no_grad():
        for k, name in enumerate(names):
            t = state[name]
            if t.dim() >= 2:
                fan_in = 1
                for d in t.shape[1:]:
                    fan_in *= d
                t.copy_(pattern(t.shape, k, (3.0 / fan_in) ** 0.5))
            elif name.endswith(".weight"):
                t.copy_(pattern(t.shape, k, 0.2, 0.5))
            else:
                t.copy_(pattern(t.shape, k, 0.1))


def fill(model):
    """Deterministic parameters with unit-scale activations: He-scaled kernels, BatchNorm
    statistics of about the right size, the last norm of each block damped so that the
    residual sums stay O(1) down 16 blocks."""
    with torch.no_grad():
        for k, (name, t) in enumerate(sorted(model.state_dict().items())):
            if name.endswith("num_batches_tracked"):
                continue
            if t.dim() == 4:
                fan_in = t.shape[1] * t.shape[2] * t.shape[3]
                t.copy_(pattern(t.shape, k, (3.0 / fan_in) ** 0.5))
            elif name.endswith("running_var"):
                t.copy_(pattern(t.shape, k, 0.4, 1.0))
            elif name.endswith("running_mean") or name.endswith(".bias"):
                t.copy_(pattern(t.shape, k, 0.1))
            elif name.endswith(".weight"):
                last = any(name.endswith(s) for s in ("bn2.weight", "bn3.weight", "downsample.1.weight"))
                t.copy_(pattern(t.shape, k, 0.1 if last else 0.2, 0.15 if last else 0.5))


def images():
    b, c, y, x = torch.meshgrid(torch.arange(2), torch.arange(3), torch.arange(64), torch.arange(80), indexing="ij")
    return ((7 * c + 13 * y + 29 * x + 31 * b) % 256).to(torch.float32) / 255.0


def embed(model, x, arch):
    model.eval()
    with torch.no_grad():
        x = F.interpolate(x, size=(224, 224), mode="bilinear", align_corners=False, antialias=False)
        x = (x - MEAN) / STD
        if arch == "vgg16":  # relu4_3 averaged over its positions
            return model.features[:23](x).mean(dim=(2, 3))
        model.fc = torch.nn.Identity()
        return model(x)


def fill_vit(model):
    """Deterministic ViT parameters with O(1) activations: fan-in-scaled weights, norms near
    one, small biases and LayerScales."""
    with torch.no_grad():
        for k, (name, t) in enumerate(sorted(model.state_dict().items())):
            leaf = name.split(".")[-1]
            if leaf in ("cls_token", "class_embedding", "pos_embed", "positional_embedding"):
                t.copy_(pattern(t.shape, k, 0.5))
            elif name == "proj":  # CLIP's output projection, applied as x @ proj
                t.copy_(pattern(t.shape, k, (3.0 / t.shape[0]) ** 0.5))
            elif t.dim() >= 2:  # convolution and linear weights, (out, in, ...)
                # The pattern repeats every 23 values, so query and key rows are nearly
                # parallel: damped, the attention logits stay O(1) instead of saturating
                # the softmax (where float rounding would decide the argmax).
                damp = 0.03 if name.endswith(("qkv.weight", "in_proj_weight")) else 1.0
                t.copy_(pattern(t.shape, k, damp * (3.0 / t[0].numel()) ** 0.5))
            elif ("norm" in name or "ln_" in name) and leaf == "weight":
                t.copy_(pattern(t.shape, k, 0.2, 1.0))
            elif leaf == "gamma":  # LayerScale
                t.copy_(pattern(t.shape, k, 0.05, 0.2))
            else:
                t.copy_(pattern(t.shape, k, 0.05))


def vit_fixture(out_dir, source):
    """timm's ViT-B/16 (saved as MAE saves it), open_clip's ViT-B/16 with QuickGELU (saved
    under ``visual.``), or timm's DINOv2 ViT-S/14 with LayerScale at 518 x 518, converted with
    its positions resampled to 224 x 224 and compared with timm's own model at 224."""
    import zstandard

    os.makedirs(out_dir, exist_ok=True)
    image = None
    if source == "clip":
        import open_clip
        model = open_clip.create_model("ViT-B-16-quickgelu", pretrained=None).visual
    elif source == "dinov2":
        import timm
        model = timm.create_model("vit_small_patch14_dinov2", pretrained=False, num_classes=0, img_size=518)
        image = 224
    else:
        import timm
        model = timm.create_model("vit_base_patch16_224", pretrained=False, num_classes=0)
    fill_vit(model)
    model.eval()
    stem = os.path.join(out_dir, f"vit_{source}")
    with tempfile.TemporaryDirectory() as tmp:
        pt, st = os.path.join(tmp, "model.pt"), os.path.join(tmp, "model.safetensors")
        state = model.state_dict()
        saved = {"visual." + k: v for k, v in state.items()} if source == "clip" else state
        torch.save(saved if source != "timm" else {"model": state}, pt)
        convert_vit(pt, source, st, image=image)
        with open(st, "rb") as f, open(stem + ".safetensors.zst", "wb") as g:
            g.write(zstandard.ZstdCompressor(level=9, threads=2).compress(f.read()))
    if image:
        import timm
        at = timm.create_model("vit_small_patch14_dinov2", pretrained=False, num_classes=0, img_size=image)
        state = dict(state, pos_embed=resample_positions(state["pos_embed"], 37, image // 14))
        at.load_state_dict(state)
        model = at.eval()
    mean, std = CLIP_NORM if source == "clip" else IMAGENET
    mean, std = torch.tensor(mean).view(1, 3, 1, 1), torch.tensor(std).view(1, 3, 1, 1)
    with torch.no_grad():
        x = F.interpolate(images(), size=(224, 224), mode="bilinear", align_corners=False, antialias=False)
        e = model((x - mean) / std)
    write_fixture_json(stem, "vit", source, e)


def write_fixture_json(stem, arch, source, e):
    versions = {"torch": torch.__version__, "torchvision": torchvision.__version__}
    try:
        import timm, open_clip
        versions.update(timm=timm.__version__, open_clip=open_clip.__version__)
    except ImportError:
        pass
    with open(stem + ".json", "w") as f:
        json.dump({"arch": arch, "source": source, **versions, "shape": list(e.shape),
                   "embedding": e.flatten().tolist()}, f)
        f.write("\n")
    print(f"wrote {stem}.safetensors.zst ({os.path.getsize(stem + '.safetensors.zst')} bytes) and "
          f"{stem}.json (embedding std {e.std():.3f}, max |e| {e.abs().max():.3f})")


def fixture(out_dir, arch, source):
    import zstandard

    os.makedirs(out_dir, exist_ok=True)
    model = architecture(arch)
    fill(model)
    entry, prefix = PREFIX[source]
    state = {prefix + k: v for k, v in model.state_dict().items()}
    ckpt = {entry: state} if entry else state
    stem = os.path.join(out_dir, f"{arch}_{source}")
    with tempfile.TemporaryDirectory() as tmp:
        pt, st = os.path.join(tmp, "model.pt"), os.path.join(tmp, "model.safetensors")
        torch.save(ckpt, pt)
        convert(pt, arch, source, st)
        with open(st, "rb") as f, open(stem + ".safetensors.zst", "wb") as g:
            g.write(zstandard.ZstdCompressor(level=19).compress(f.read()))
    write_fixture_json(stem, arch, source, embed(model, images(), arch))


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint", nargs="?")
    p.add_argument("--arch", choices=["resnet18", "resnet50", "vgg16", "vit"], required=True)
    p.add_argument("--source", choices=sorted(PREFIX) + list(VIT_SOURCES))
    p.add_argument("--heads", type=int, help="ViT attention heads (default: width / 64)")
    p.add_argument("--act", choices=["gelu", "quick-gelu"], help="ViT MLP activation (default: quick-gelu for clip, else gelu)")
    p.add_argument("--pool", choices=["cls", "mean"], default="cls", help="ViT embedding: class token or mean patch token")
    p.add_argument("--image", type=int, help="ViT input side: resample the learned positions to it (e.g. DINOv2's 518 to 224)")
    p.add_argument("--out")
    p.add_argument("--fixture", metavar="DIR")
    a = p.parse_args()
    vit = a.arch == "vit"
    source = a.source or ("timm" if vit else "torchvision")
    if (source in VIT_SOURCES) != vit:
        p.error(f"--source {source} is not a source of --arch {a.arch}")
    if a.fixture:
        vit_fixture(a.fixture, source) if vit else fixture(a.fixture, a.arch, source)
    elif a.checkpoint and a.out:
        if vit:
            convert_vit(a.checkpoint, source, a.out, a.heads, a.act, a.pool, a.image)
        else:
            convert(a.checkpoint, a.arch, source, a.out)
        print(f"wrote {a.out}")
    else:
        p.error("give CHECKPOINT and --out, or --fixture DIR")


if __name__ == "__main__":
    main()
