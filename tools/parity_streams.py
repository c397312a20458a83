#!/usr/bin/env python3
"""Whether a parity run's training loss tells its model or its random stream: every final
model of a `tools/parity.py --sides ...` work directory (raw weights, not the EMA: the
training loss is theirs) scored on the same steps of each random stream (torch's generator as
tools/train_torch.py draws it, manirep's `manirep policy draws` file, numpy's as
`--numpy-draws` draws it), the mean epsilon-prediction loss per model and stream, into one
JSON file and a table on stdout.

If the streams' columns differ, a stream measures a model differently (its windows, crops,
noise or steps differ in distribution); if the rows differ, the models do. Beside it, per
seed, manirep's initial weights (`manirep train --checkpoint-initial`, the work directory's
init-s<seed>) against PyTorch's for the same seed, tensor by tensor: the ratios of their
largest magnitude (the uniform's bound) and of their standard deviation.

Usage:
    .venv-tools/bin/python tools/parity_streams.py --work /tmp/rp/work --seeds 3 4 5 6 \\
        --steps 3000 --window 2700 3000 --out docs/bench/parity_pickplace_streams.json
"""

import argparse
import json
import os
import sys

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.numpy import load_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import train_torch as tt  # noqa: E402

SIDES = ["manirep", "pytorch-lockstep", "pytorch-replay", "pytorch-numpy", "pytorch"]


def torch_stream(data, sched, bs, seed, lo, hi):
    """Steps lo..hi of tools/train_torch.py's own draws for `seed` (its generator consumed
    in the trainer's order from step 0)."""
    own = tt.own_draws(data, torch.Generator().manual_seed(seed), bs, sched.config.num_train_timesteps)
    return [batch for step, batch in zip(range(hi), own) if step >= lo]


def file_stream(data, draws, lo, hi):
    """Steps lo..hi of a draws file's layout (manirep's, or numpy_draws')."""
    out = []
    for step in range(lo, hi):
        cams, low, act = data.replayed(draws, step)
        noise = torch.from_numpy(np.ascontiguousarray(draws["noise"][step]))
        out.append((cams, low, act, noise, torch.from_numpy(draws["timesteps"][step]).long()))
    return out


def mean_loss(model, sched, stream):
    losses = []
    with torch.no_grad():
        for cams, low, act, noise, t in stream:
            cond = model.condition(cams, low, act.shape[0])
            eps = model.unet(sched.add_noise(act, noise, t), t, cond)
            losses.append(float(F.mse_loss(eps, noise)))
    return float(np.mean(losses))


def init_ratios(a, seed, cfg, dims):
    """Per tensor of at least 200 values: manirep's initial largest |value| and standard
    deviation over PyTorch's at the same seed."""
    ck = os.path.join(a.work, f"init-s{seed}", "checkpoints", "step_00000000.safetensors")
    mine = {k[len("model/"):]: v.astype(np.float64) for k, v in load_file(ck).items() if k.startswith("model/")}
    torch.manual_seed(seed)
    theirs = {k[len("x/"):]: v.numpy().astype(np.float64) for k, v in tt.manirep_tensors(tt.Policy(cfg, dims), "x").items()}
    out = {}
    for k, m in mine.items():
        t = theirs[k]
        if m.size >= 200 and t.std() > 0:
            out[k] = {"max_abs": float(np.abs(m).max() / np.abs(t).max()), "std": float(m.std() / t.std()), "n": int(m.size)}
    return out


def one_seed(a, seed):
    template_path = os.path.join(a.work, f"manirep-s{seed}-of{a.steps}", "checkpoints", f"step_{a.steps:08d}.json")
    with open(template_path) as f:
        template = json.load(f)
    cfg = template["config"]
    bs = cfg["train"]["batch_size"]
    data = tt.Data(a.store or cfg["data"]["store"], cfg, template)
    sched = tt.scheduler(cfg["policy"]["noise"])
    lo, hi = a.window
    draws = os.path.join(a.work, f"draws-s{seed}-of{a.steps}.safetensors")
    streams = {
        "torch": torch_stream(data, sched, bs, seed, lo, hi),
        "manirep": file_stream(data, load_file(draws), lo, hi),
        "numpy": file_stream(data, tt.numpy_draws(hi, bs, data, cfg, seed), lo, hi),
    }
    rows = {}
    for side in SIDES:
        ck = os.path.join(a.work, f"{side}-s{seed}-of{a.steps}", "checkpoints", f"step_{a.steps:08d}.safetensors")
        if not os.path.exists(ck):
            sys.exit(f"{ck}: no final checkpoint; run tools/parity.py with --sides {' '.join(SIDES[1:])} first")
        model = tt.Policy(cfg, template["dims"])
        tt.load_manirep(model, ck, "model")
        model.eval()
        rows[side] = {name: mean_loss(model, sched, s) for name, s in streams.items()}
        print(seed, side, *(f"{v:.5f}" for v in rows[side].values()), flush=True)
    init = init_ratios(a, seed, cfg, template["dims"])
    for key in ("max_abs", "std"):
        v = [r[key] for r in init.values()]
        print(seed, f"initial weights, manirep / PyTorch {key} over {len(v)} tensors: {min(v):.4f}-{max(v):.4f}", flush=True)
    return rows, init


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", required=True, help="tools/parity.py's --work directory")
    ap.add_argument("--store", help="episode store (default: the runs' data.store)")
    ap.add_argument("--seeds", type=int, nargs="+", required=True)
    ap.add_argument("--steps", type=int, required=True, help="the runs' length (their names' of<N>)")
    ap.add_argument("--window", type=int, nargs=2, required=True, metavar=("FROM", "TO"), help="the steps scored")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    torch.set_num_threads(1)
    result = {"work": a.work, "steps": a.steps, "window": a.window, "sides": SIDES,
              "streams": ["torch", "manirep", "numpy"],
              "loss": {}, "init_ratio": {}}
    for s in a.seeds:
        result["loss"][str(s)], result["init_ratio"][str(s)] = one_seed(a, s)
    with open(a.out, "w") as f:
        json.dump(result, f, indent=1)
    print(f"{a.out}: mean loss per seed, model (raw weights at step {a.steps}) and stream")


if __name__ == "__main__":
    main()
