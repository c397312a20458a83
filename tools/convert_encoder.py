#!/usr/bin/env python3
"""Convert a PyTorch ResNet checkpoint into the safetensors file `manirep encoder import` reads.

Sources, each a torchvision ResNet under its own prefix:

  torchvision  a plain state dict (``torchvision.models.resnet50(weights=...).state_dict()``
               saved with ``torch.save``), keys ``conv1.weight``, ``layer1.0.bn1.running_mean``...
  r3m          R3M's ``model.pt``: ``ckpt["r3m"]``, keys ``module.convnet.<torchvision key>``
  vip          VIP's ``model.pt``: ``ckpt["vip"]``, keys ``module.convnet.<torchvision key>``
  mocov3       MoCo-v3's ResNet-50 ``r-50-*.pth.tar``: ``ckpt["state_dict"]``, keys
               ``module.base_encoder.<torchvision key>`` (the momentum encoder is dropped)

The output holds every convolution kernel and BatchNorm tensor (weight, bias, running_mean,
running_var) under its torchvision name as float32; the classifier / projection head
(``fc.*``) and ``num_batches_tracked`` are dropped. Its metadata names the architecture and
the source, which ``manirep encoder import`` records in the encoder's card. The script
refuses a checkpoint that lacks any tensor the architecture needs, naming the first.

``--fixture DIR`` instead writes the test fixture of ``crates/policy/tests/encoder_import.rs``
for ``--arch`` and ``--source``: a torchvision network of that architecture whose parameters
and BatchNorm statistics are filled with a deterministic pattern (so that the file
compresses to a few kilobytes with zstd while every tensor differs, no two transposes alike),
saved as the source's checkpoint and converted by this script's own path; then the embedding
(bilinear resize to 224 x 224 without antialiasing, ImageNet normalisation, global average
pool of the last stage) of two pattern images, pixel ``((7c + 13y + 29x + 31b) mod 256) /
255`` of image b at 64 x 80. Writes ``<arch>_<source>.safetensors.zst`` and
``<arch>_<source>.json``.

Usage:
  .venv-tools/bin/python tools/convert_encoder.py CHECKPOINT --arch resnet50 --source r3m --out r3m.safetensors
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


def architecture(arch):
    return getattr(torchvision.models, arch)(weights=None)


def needed_keys(arch):
    """The torchvision names manirep reads: every state-dict entry but the classifier."""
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


def embed(model, x):
    model.fc = torch.nn.Identity()
    model.eval()
    with torch.no_grad():
        x = F.interpolate(x, size=(224, 224), mode="bilinear", align_corners=False, antialias=False)
        return model((x - MEAN) / STD)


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
    e = embed(model, images())
    with open(stem + ".json", "w") as f:
        json.dump({"arch": arch, "source": source, "torch": torch.__version__,
                   "torchvision": torchvision.__version__, "shape": list(e.shape),
                   "embedding": e.flatten().tolist()}, f)
        f.write("\n")
    print(f"wrote {stem}.safetensors.zst ({os.path.getsize(stem + '.safetensors.zst')} bytes) and "
          f"{stem}.json (embedding std {e.std():.3f}, max |e| {e.abs().max():.3f})")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint", nargs="?")
    p.add_argument("--arch", choices=["resnet18", "resnet50"], required=True)
    p.add_argument("--source", choices=sorted(PREFIX), default="torchvision")
    p.add_argument("--out")
    p.add_argument("--fixture", metavar="DIR")
    a = p.parse_args()
    if a.fixture:
        fixture(a.fixture, a.arch, a.source)
    elif a.checkpoint and a.out:
        convert(a.checkpoint, a.arch, a.source, a.out)
        print(f"wrote {a.out}")
    else:
        p.error("give CHECKPOINT and --out, or --fixture DIR")


if __name__ == "__main__":
    main()
