#!/usr/bin/env python3
"""Convert a checkpoint of Diffusion Policy's own training code (real-stanford/diffusion_policy,
a workspace's `.ckpt`) into a directory `manirep policy import diffusion-policy` reads.

    .venv-tools/bin/pip install dill omegaconf
    .venv-tools/bin/python tools/convert_diffusion_policy.py epoch=0550-test_mean_score=0.969.ckpt --out dp-pusht
    manirep policy import diffusion-policy dp-pusht --out runs/dp-pusht --camera image=top

A `.ckpt` is `torch.save` of {cfg: the Hydra config, state_dicts: {model, ema_model,
optimizer}, pickles} with dill; reading it runs the pickle, so convert only checkpoints you
trust. The directory gets:

* `config.json`: the configuration, resolved (Diffusion Policy's `${eval:...}` expressions
  computed as its training script does);
* `model.safetensors`: the policy's state dict (the EMA weights when the run kept them, as
  Diffusion Policy's own evaluation uses), float32, each tensor once (robomimic registers the
  encoder's backbone and pool under two names; the `nets.*` names are kept), the normaliser's
  parameters (`normalizer.params_dict.*`) included.

Only torch, dill and omegaconf are needed, not Diffusion Policy's code.
"""

import argparse
import json
import os
import re
import sys

import torch
from safetensors.torch import save_file


def arithmetic(expr):
    """Diffusion Policy's `eval` resolver, limited to expressions of numbers."""
    if not all(c in "0123456789+-*/(). " for c in str(expr)):
        raise ValueError(f"${{eval:{expr}}}: only arithmetic is computed")
    return eval(str(expr), {"__builtins__": {}}, {})  # noqa: S307 (digits and operators only)


def load(path):
    import dill
    from omegaconf import OmegaConf

    OmegaConf.register_new_resolver("eval", arithmetic, replace=True)
    payload = torch.load(open(path, "rb"), pickle_module=dill, map_location="cpu", weights_only=False)
    for key in ("cfg", "state_dicts"):
        if key not in payload:
            sys.exit(f"{path}: no '{key}'; not a Diffusion Policy workspace checkpoint")
    cfg = OmegaConf.to_container(payload["cfg"], resolve=True)
    return cfg, payload["state_dicts"]


# robomimic's VisualCore registers its backbone and pool twice: as `backbone` / `pool` and as
# `nets.0` / `nets.1` of its sequence.
ALIAS = re.compile(r"^(obs_encoder\.obs_nets\.[^.]+)\.(backbone|pool)\.(.+)$")


def unique_tensors(state):
    """Float32 copies of the state dict's tensors, each once: an alias of robomimic's encoder
    is dropped when its `nets.*` twin holds the same values (a checkpoint copied off a GPU
    holds the two as separate tensors); empty tensors dropped."""
    out = {}
    for name, t in state.items():
        m = ALIAS.match(name)
        if m:
            twin = f"{m[1]}.nets.{0 if m[2] == 'backbone' else 1}.{m[3]}"
            if twin in state:
                if not torch.equal(state[twin], t):
                    sys.exit(f"state dict: {name} and {twin} should be one tensor but differ")
                continue
        if torch.is_tensor(t) and t.numel() > 0:
            out[name] = t.detach().to(torch.float32).contiguous().clone()
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("ckpt", help="the workspace checkpoint (.ckpt)")
    ap.add_argument("--out", required=True, help="new directory")
    ap.add_argument("--raw", action="store_true", help="the raw weights (state_dicts.model), not the EMA's")
    a = ap.parse_args()
    if os.path.exists(a.out) and os.listdir(a.out):
        sys.exit(f"{a.out}: exists and is not empty; give a new directory")
    cfg, dicts = load(a.ckpt)
    which = "model" if a.raw or "ema_model" not in dicts else "ema_model"
    if which not in dicts:
        sys.exit(f"{a.ckpt}: no state dict '{which}' (has {sorted(dicts)})")
    tensors = unique_tensors(dicts[which])
    os.makedirs(a.out, exist_ok=True)
    save_file(tensors, os.path.join(a.out, "model.safetensors"), metadata={"state_dict": which})
    cfg["converted_from"] = {"checkpoint": os.path.basename(a.ckpt), "state_dict": which}
    with open(os.path.join(a.out, "config.json"), "w") as f:
        json.dump(cfg, f, indent=1)
    print(f"{a.out}: {len(tensors)} tensors of {which}, policy {cfg.get('policy', {}).get('_target_')}")


if __name__ == "__main__":
    main()
