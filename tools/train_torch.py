#!/usr/bin/env python3
"""Train manirep's cpu-small Diffusion Policy in PyTorch, and write manirep checkpoints.

The reference side of the training-parity comparison (docs/LEARNING.md): the same network as
the Rust crates (the modules of tools/bench_torch.py: per-camera small CNN with GroupNorm and a
spatial-softmax head, Diffusion Policy's ConditionalUnet1D), trained the way Diffusion Policy's
training script trains it:

* data: the manirep episode store itself (zarr), the run's own episode split and min-max
  normalisers (read from a manirep checkpoint of the same configuration, the *template*, and
  checked against a fit of their own on the training episodes), windows padded at both ends
  like Diffusion Policy's SequenceSampler (To - 1 before, Ta - 1 after), random crops (one per
  window with `policy.crop_per_window`, else one per frame);
* objective: epsilon prediction under diffusers' DDPMScheduler (the configured schedule);
* optimisation: torch.optim.AdamW, diffusers' cosine schedule with warm-up, Diffusion Policy's
  EMAModel (power 0.75, inverse gamma 1, max decay 0.9999), PyTorch's default initialisation.

Every `--checkpoint-every` steps (and at the end) the EMA and raw weights are written as a
manirep checkpoint (safetensors + sidecar, the template's with this run's step) under
`<out>/checkpoints/`, so `manirep policy validate`, `manirep eval` and `manirep study` read it
like one of their own. `metrics.jsonl` logs the training loss in manirep's columns (`step_ms`
includes the batch assembly, which runs in the training thread; `data_wait_ms` is 0).
Baseline runs only (no auxiliary tasks); no resume.

Its random draws (windows, crops, noise, diffusion steps) come from a torch.Generator seeded
with --seed; `--replay DRAWS` takes them from a `manirep policy draws` file instead (the
windows, crops, noise and steps manirep's trainer uses for the same configuration and seed),
`--numpy-draws` from numpy's generator, and `--init SIDECAR` replaces PyTorch's initial weights
with a manirep checkpoint's (`manirep train --checkpoint-initial`). With both --replay and
--init, the run differs from manirep's in its arithmetic alone (docs/LEARNING.md).

Usage:
    .venv-tools/bin/python tools/train_torch.py --template RUN/checkpoints/step_00000001.json \\
        --steps 5000 --seed 0 --out runs/torch-seed0 [--store STORE] [--threads 1]
    .venv-tools/bin/python tools/train_torch.py --fixture crates/policy/tests/fixtures/torch_checkpoint \\
        --template RUN/checkpoints/step_00000001.json

`--fixture` writes a freshly initialised model as a manirep checkpoint with inputs and the noise
prediction PyTorch computes for them (`io.safetensors`); crates/policy/tests/torch_checkpoint.rs loads
it and must reproduce the prediction. `--lockstep` writes a freshly initialised model and six
training steps on given batches (`steps.safetensors`); crates/policy/tests/torch_lockstep.rs
must follow them:
    .venv-tools/bin/python tools/train_torch.py --lockstep crates/policy/tests/fixtures/torch_lockstep \
        --template crates/policy/tests/fixtures/torch_checkpoint/step_00000000.json
"""

import argparse
import json
import math
import os
import re
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F
from diffusers import DDPMScheduler
from safetensors.torch import save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import bench_torch as bt  # noqa: E402  (the shared model definitions)


# ---------------------------------------------------------------- the model from a config


class Policy(torch.nn.Module):
    """Per-camera encoders and the U-Net, built from a manirep run configuration."""

    def __init__(self, cfg, dims):
        super().__init__()
        p = cfg["policy"]
        enc = p["encoder"]
        supported = (enc["trunk"], enc["pool"], enc["out_dim"], enc["keypoints"])
        if supported != ("small-cnn", "spatial-softmax", bt.FEATURE_DIM, bt.NUM_KEYPOINTS):
            sys.exit(f"policy.encoder = {enc}: only cpu-small's encoder is implemented here")
        if p["unet"]["n_groups"] != bt.N_GROUPS:
            sys.exit(f"policy.unet.n_groups = {p['unet']['n_groups']}: only {bt.N_GROUPS} is")
        self.encoders = torch.nn.ModuleList(bt.SmallCnnEncoder() for _ in range(dims["cameras"]))
        obs = dims["cameras"] * bt.FEATURE_DIM + dims["low_dim"]
        self.unet = bt.ConditionalUnet1D(
            dims["action"],
            p["n_obs_steps"] * obs,
            p["unet"]["down_dims"],
            k=p["unet"]["kernel_size"],
            step_dim=p["unet"]["step_embed_dim"],
        )

    def condition(self, images, low_dim, b):
        """images: per camera (B * To, 3, h, w); low_dim: (B * To, S) -> (B, To * F)."""
        feats = [enc(img) for enc, img in zip(self.encoders, images)]
        return torch.cat(feats + [low_dim], dim=1).reshape(b, -1)


# PyTorch parameter names -> manirep's (`manirep_nn::params` paths), in order of application.
RENAMES = [
    (r"^encoders\.(\d+)\.body\.(\d+)\.", lambda m: f"obs_encoder.cameras.{m[1]}.trunk.Small.{'convs' if int(m[2]) % 3 == 0 else 'norms'}.{int(m[2]) // 3}."),
    (r"^encoders\.(\d+)\.head\.kp\.", r"obs_encoder.cameras.\1.head.SpatialSoftmax.keypoint_conv."),
    (r"^encoders\.(\d+)\.head\.fc\.", r"obs_encoder.cameras.\1.head.SpatialSoftmax.linear."),
    (r"^unet\.step_emb\.fc([12])\.", r"unet.step_fc\1."),
    (r"^unet\.(down|up)\.(\d+)\.0\.", r"unet.\1.\2.res1."),
    (r"^unet\.(down|up)\.(\d+)\.1\.", r"unet.\1.\2.res2."),
    (r"^unet\.down\.(\d+)\.2\.", r"unet.down.\1.downsample."),
    (r"^unet\.up\.(\d+)\.2\.", r"unet.up.\1.upsample."),
]
NORM = re.compile(r"(norms\.\d+|\.norm)\.(weight|bias)$")
LINEAR = re.compile(r"(\.linear|\.film|step_fc[12])\.weight$")


def manirep_tensors(model, prefix):
    """The model's parameters under manirep's names: GroupNorm's weight/bias are gamma/beta,
    and Linear weights are stored (in, out), transposed from PyTorch's (out, in)."""
    return manirep_names(model.state_dict().items(), prefix)


def manirep_names(named, prefix):
    """(PyTorch name, tensor) pairs of parameters, or of their gradients, under manirep's names
    and layouts."""
    out = {}
    for name, t in named:
        key = name
        for pat, rep in RENAMES:
            key = re.sub(pat, rep, key)
        key = NORM.sub(lambda m: f"{m[1]}.{'gamma' if m[2] == 'weight' else 'beta'}", key)
        t = t.detach().to(torch.float32)
        if LINEAR.search(key):
            t = t.t()
        out[f"{prefix}/{key}"] = t.contiguous().clone()
    return out


def load_manirep(model, path, prefix):
    """Set the model's parameters from the `prefix` tensors (model or ema) of a manirep
    checkpoint's safetensors file: the inverse of manirep_tensors."""
    from safetensors.torch import load_file

    saved = load_file(path)
    state = model.state_dict()
    for name, t in state.items():
        key = next(iter(manirep_names([(name, t)], prefix)))
        if key not in saved:
            sys.exit(f"checkpoint {path}: no tensor '{key}' for {name}")
        v = saved[key]
        if LINEAR.search(key):
            v = v.reshape(t.shape[::-1]).t()
        if v.numel() != t.numel():
            sys.exit(f"checkpoint {path}: '{key}' has {v.numel()} values, {name} needs {t.numel()}")
        state[name] = v.reshape(t.shape).contiguous()
    model.load_state_dict(state)


def write_checkpoint(out_dir, template, step, tensors, num_params):
    """manirep's checkpoint layout: step_<8 digits>.{safetensors,json} and latest.json, each
    written to a temporary file and renamed."""
    os.makedirs(out_dir, exist_ok=True)
    stem = f"step_{step:08d}"
    side = dict(template)
    side.update(step=step, tensors=f"{stem}.safetensors", num_params=num_params, adam_t=0)
    version = template["manirep_version"]
    side["manirep_version"] = version if version.endswith("+pytorch") else version + "+pytorch"

    def atomic(name, write):
        tmp = os.path.join(out_dir, name + ".tmp")
        write(tmp)
        os.replace(tmp, os.path.join(out_dir, name))

    atomic(side["tensors"], lambda p: save_file(tensors, p))
    atomic(f"{stem}.json", lambda p: open(p, "w").write(json.dumps(side, indent=2)))
    latest = {"step": step, "sidecar": f"{stem}.json"}
    atomic("latest.json", lambda p: open(p, "w").write(json.dumps(latest)))


# ---------------------------------------------------------------- data


class Data:
    """The store's arrays, normalised with the template's normalisers, and padded windows."""

    def __init__(self, store, cfg, template):
        import zarr

        g = zarr.open_group(store, mode="r")
        d = cfg["data"]
        ends = np.asarray(g["meta/episode_ends"][:], dtype=np.int64)
        self.starts = np.concatenate([[0], ends[:-1]])
        self.ends = ends
        self.images = [np.asarray(g[f"data/{k}"][:]) for k in d["cameras"]]
        low = np.concatenate([np.asarray(g[f"data/{k}"][:], np.float32) for k in d["low_dim"]], 1)
        if d.get("low_dim_width"):
            low = low[:, : d["low_dim_width"]]
        act = np.asarray(g[f"data/{d['action']}"][:], np.float32)
        self.train_eps = template["train_episodes"]
        if not self.train_eps:
            sys.exit("template: its sidecar records no train_episodes (written by an older manirep)")
        rows = np.concatenate([np.arange(self.starts[e], self.ends[e]) for e in self.train_eps])
        norms = template["normalizers"]
        for name, values in (("action", act), ("low_dim", low)):
            n = norms[name]
            lo, hi = values[rows].min(0), values[rows].max(0)
            if not (np.allclose(lo, n["min"], atol=1e-4) and np.allclose(hi, n["max"], atol=1e-4)):
                sys.exit(f"store {store}: its {name} range differs from the template's normalisers")
        self.low = low * np.float32(norms["low_dim"]["scale"]) + np.float32(norms["low_dim"]["offset"])
        self.act = act * np.float32(norms["action"]["scale"]) + np.float32(norms["action"]["offset"])
        p = cfg["policy"]
        self.horizon, self.to, self.ta = p["horizon"], p["n_obs_steps"], p["n_action_steps"]
        self.crop = p["crop"]
        self.crop_per_window = p["crop_per_window"]
        self.windows = self.padded_windows(self.train_eps)

    def padded_windows(self, episodes):
        """(episode, first index) of every window, Diffusion Policy's padding."""
        out = []
        before, after = self.to - 1, self.ta - 1
        for e in episodes:
            n = int(self.ends[e] - self.starts[e])
            for i in range(-before, n - self.horizon + after + 1):
                out.append((e, i))
        return out

    def frames(self, e, i):
        n = int(self.ends[e] - self.starts[e])
        return [int(self.starts[e]) + min(max(i + t, 0), n - 1) for t in range(self.horizon)]

    def batch(self, idx, gen):
        """The windows `idx` with crops drawn from `gen`: images per camera (B * To, 3, h, w)
        in [0, 1], low-dim (B * To, S), actions (B, T, A)."""

        def crop(c, j, t, h, w, ch, cw, shared):
            if shared is not None and self.crop_per_window:
                return shared
            top = int(torch.randint(0, h - ch + 1, (1,), generator=gen))
            left = int(torch.randint(0, w - cw + 1, (1,), generator=gen))
            return top, left

        return self.cut([self.frames(*self.windows[k]) for k in idx], crop)

    def replayed(self, draws, step):
        """Step `step`'s windows and crops of a `manirep policy draws` file."""
        frames = [self.frames(int(e), int(i)) for e, i in zip(draws["episode"][step], draws["first"][step])]
        tops = [draws[f"crop_top_{c}"][step] for c in range(len(self.images))]
        lefts = [draws[f"crop_left_{c}"][step] for c in range(len(self.images))]
        return self.cut(frames, lambda c, j, t, *_: (int(tops[c][j * self.to + t]), int(lefts[c][j * self.to + t])))

    def cut(self, frames, crop):
        """Images per camera (B * To, 3, h, w) in [0, 1], low-dim (B * To, S) and actions
        (B, T, A) of the windows' `frames`; `crop(camera, window, t, h, w, ch, cw, previous)`
        gives each frame's (top, left)."""
        b = len(frames)
        cams = []
        for c, imgs in enumerate(self.images):
            h, w = imgs.shape[1:3]
            ch, cw = self.crop if self.crop else (h, w)
            out = np.empty((b * self.to, ch, cw, 3), np.uint8)
            for j, fr in enumerate(frames):
                shared = None
                for t in range(self.to):
                    shared = top, left = crop(c, j, t, h, w, ch, cw, shared)
                    out[j * self.to + t] = imgs[fr[t], top : top + ch, left : left + cw]
            cams.append(torch.from_numpy(out).permute(0, 3, 1, 2).float() / 255.0)
        low = np.stack([self.low[fr[t]] for fr in frames for t in range(self.to)])
        act = np.stack([self.act[fr] for fr in frames])
        return cams, torch.from_numpy(low), torch.from_numpy(act)


# ---------------------------------------------------------------- training


def ema_decay(step, power, inv_gamma, max_decay):
    """Diffusion Policy's EMAModel.get_decay for its optimisation step counter."""
    step = max(0, step - 1)
    if step <= 0:
        return 0.0
    return max(0.0, min(1.0 - (1.0 + step / inv_gamma) ** -power, max_decay))


def scheduler(noise):
    return DDPMScheduler(
        num_train_timesteps=noise["num_train_timesteps"],
        beta_start=noise.get("beta_start", 1e-4),
        beta_end=noise.get("beta_end", 0.02),
        beta_schedule=noise["beta_schedule"],
        clip_sample=noise["clip_sample"],
        clip_sample_range=noise.get("clip_range", 1.0),
        prediction_type="epsilon",
    )


def optimiser(cfg, dims, total):
    """A fresh model, its EMA copy, AdamW and the cosine schedule with warm-up over `total`
    steps (LambdaLR: step s runs at the factor of s)."""
    oc = cfg["train"]["optim"]
    model = Policy(cfg, dims)
    ema = Policy(cfg, dims)
    ema.load_state_dict(model.state_dict())
    ema.requires_grad_(False)
    opt = torch.optim.AdamW(
        model.parameters(), lr=oc["lr"], betas=tuple(oc["betas"]), eps=oc["eps"],
        weight_decay=oc["weight_decay"],
    )
    warmup = oc["warmup_steps"]

    def lr_factor(step):
        if step < warmup:
            return step / max(1, warmup)
        progress = (step - warmup) / max(1, total - warmup)
        return max(0.0, 0.5 * (1.0 + math.cos(math.pi * progress)))

    return model, ema, opt, torch.optim.lr_scheduler.LambdaLR(opt, lr_factor)


def optimisation_step(model, ema, opt, lr_sched, sched, oc, step, batch, grads=None):
    """One step of Diffusion Policy's training loop on `batch` = (per-camera images, low-dim
    state, normalised actions, noise, diffusion steps): epsilon-prediction MSE, gradient
    clipping, AdamW, the schedule, then the EMA. Returns (loss, grad norm before clipping, lr);
    `grads`, a dict, receives the gradients before clipping."""
    cams, low, act, noise, t = batch
    cond = model.condition(cams, low, act.shape[0])
    noisy = sched.add_noise(act, noise, t)
    loss = F.mse_loss(model.unet(noisy, t, cond), noise)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    if grads is not None:
        grads.update((n, q.grad.detach().clone()) for n, q in model.named_parameters())
    clip = oc.get("grad_clip") or float("inf")
    grad_norm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), clip))
    lr_now = opt.param_groups[0]["lr"]
    opt.step()
    lr_sched.step()
    decay = ema_decay(step, oc["ema_power"], oc["ema_inv_gamma"], oc["ema_max_decay"])
    with torch.no_grad():
        for e, p in zip(ema.parameters(), model.parameters()):
            e.mul_(decay).add_(p, alpha=1.0 - decay)
    return loss, grad_norm, lr_now


def train(args, template):
    cfg = template["config"]
    if cfg["aux"]["tasks"]:
        sys.exit(f"template: auxiliary tasks {cfg['aux']['tasks']} are not implemented here; use a baseline run")
    tc = cfg["train"]
    oc = tc["optim"]
    torch.manual_seed(args.seed)
    data = Data(args.store or cfg["data"]["store"], cfg, template)
    total = args.steps
    model, ema, opt, lr_sched = optimiser(cfg, template["dims"], total)
    if args.init:
        init = json.load(open(args.init))
        weights = os.path.join(os.path.dirname(args.init), init["tensors"])
        load_manirep(model, weights, "model")
        ema.load_state_dict(model.state_dict())
    sched = scheduler(cfg["policy"]["noise"])
    gen = torch.Generator().manual_seed(args.seed)
    n_params = sum(p.numel() for p in model.parameters())
    ckpt_dir = os.path.join(args.out, "checkpoints")
    os.makedirs(args.out, exist_ok=True)
    metrics = open(os.path.join(args.out, "metrics.jsonl"), "w")
    bs = tc["batch_size"]
    draws = None
    if args.replay:
        draws = read_draws(args.replay, total, bs, data, cfg, template["dims"])
    elif args.numpy_draws:
        draws = numpy_draws(total, bs, data, cfg, args.seed)
    own = own_draws(data, gen, bs, sched.config.num_train_timesteps)
    window, t_window = [], time.perf_counter()
    for step in range(total):
        if draws is not None:
            cams, low, act = data.replayed(draws, step)
            noise = torch.from_numpy(draws["noise"][step])
            t = torch.from_numpy(draws["timesteps"][step]).long()
        else:
            cams, low, act, noise, t = next(own)
        loss, grad_norm, lr_now = optimisation_step(
            model, ema, opt, lr_sched, sched, oc, step, (cams, low, act, noise, t))
        window.append(loss.item())
        done = step + 1
        if done % tc["log_every"] == 0 or done == total:
            ms = (time.perf_counter() - t_window) * 1e3 / len(window)
            row = dict(step=done, loss=window[-1], loss_mean=sum(window) / len(window),
                       lr=lr_now, grad_norm=grad_norm, step_ms=ms, data_wait_ms=0.0)
            metrics.write(json.dumps(row) + "\n")
            metrics.flush()
            window, t_window = [], time.perf_counter()
        if done % args.checkpoint_every == 0 or done == total:
            tensors = manirep_tensors(ema, "ema") | manirep_tensors(model, "model")
            write_checkpoint(ckpt_dir, template, done, tensors, n_params)
    print(f"{args.out}: {total} steps, final loss {window[-1] if window else loss.item():.5f}")


def own_draws(data, gen, bs, num_train_timesteps):
    """This trainer's own batches, step after step from `gen`: an epoch permutation of the
    windows (the last partial batch dropped), each window's crops, then the noise and the
    diffusion steps; yields (per-camera images, low-dim, actions, noise, steps)."""
    perm, pos = torch.randperm(len(data.windows), generator=gen), 0
    while True:
        if pos + bs > len(perm):
            perm, pos = torch.randperm(len(data.windows), generator=gen), 0
        idx = perm[pos : pos + bs].tolist()
        pos += bs
        cams, low, act = data.batch(idx, gen)
        noise = torch.randn(act.shape, generator=gen)
        t = torch.randint(0, num_train_timesteps, (bs,), generator=gen)
        yield cams, low, act, noise, t


def numpy_draws(steps, bs, data, cfg, seed):
    """Draws in the layout of a `manirep policy draws` file from numpy's PCG64 (seeded with
    1000 + seed): the distributions manirep and this script draw from (an epoch permutation
    of the windows with the last partial batch dropped, uniform crop offsets, standard normal
    noise, uniform diffusion steps) from a third generator, drawn in that order."""
    rng = np.random.default_rng(1000 + seed)
    p = cfg["policy"]
    n, to = len(data.windows), data.to
    per_epoch = n // bs
    wins = np.array(data.windows, dtype=np.float32)
    episode, first = np.empty((steps, bs), np.float32), np.empty((steps, bs), np.float32)
    for s in range(steps):
        if s % per_epoch == 0:
            perm = rng.permutation(n)
        idx = perm[(s % per_epoch) * bs : (s % per_epoch + 1) * bs]
        episode[s], first[s] = wins[idx, 0], wins[idx, 1]
    out = {"episode": episode, "first": first}
    for c, imgs in enumerate(data.images):
        h, w = imgs.shape[1:3]
        ch, cw = data.crop if data.crop else (h, w)
        draws = (bs, 1) if data.crop_per_window else (bs, to)
        for key, size in (("top", h - ch + 1), ("left", w - cw + 1)):
            v = rng.integers(0, size, (steps, *draws))
            out[f"crop_{key}_{c}"] = np.broadcast_to(v, (steps, bs, to)).reshape(steps, bs * to).astype(np.float32)
    out["noise"] = rng.standard_normal((steps, bs, p["horizon"], data.act.shape[1]), dtype=np.float32)
    out["timesteps"] = rng.integers(0, p["noise"]["num_train_timesteps"], (steps, bs)).astype(np.float32)
    return out


def read_draws(path, steps, bs, data, cfg, dims):
    """A `manirep policy draws` file, checked against this run: enough steps, the batch size,
    the cameras, the action shape, windows of training episodes."""
    from safetensors.numpy import load_file

    d = load_file(path)
    p = cfg["policy"]
    want = {"episode": (bs,), "first": (bs,), "timesteps": (bs,),
            "noise": (bs, p["horizon"], dims["action"])}
    want |= {f"crop_{k}_{c}": (bs * p["n_obs_steps"],) for k in ("top", "left") for c in range(len(data.images))}
    for k, shape in want.items():
        if k not in d:
            sys.exit(f"draws {path}: no tensor '{k}'")
        if d[k].shape[1:] != shape or d[k].shape[0] < steps:
            sys.exit(f"draws {path}: '{k}' is {d[k].shape}, this run needs ({steps}+, {', '.join(map(str, shape))})")
    if not set(np.unique(d["episode"][:steps]).astype(int)) <= set(data.train_eps):
        sys.exit(f"draws {path}: windows of episodes outside the template's training episodes")
    return d


def fixture(args, template):
    """A fresh model as a manirep checkpoint, with inputs and PyTorch's noise prediction."""
    cfg, dims = template["config"], template["dims"]
    torch.manual_seed(args.seed)
    model = Policy(cfg, dims).eval()
    p = cfg["policy"]
    b, to = 3, p["n_obs_steps"]
    ch, cw = p["crop"]
    g = torch.Generator().manual_seed(args.seed + 1)
    cams = [torch.rand(b * to, 3, ch, cw, generator=g) for _ in range(dims["cameras"])]
    low = torch.rand(b * to, dims["low_dim"], generator=g) * 2 - 1
    sample = torch.randn(b, p["horizon"], dims["action"], generator=g)
    t = torch.tensor([0, 37, p["noise"]["num_train_timesteps"] - 1])
    with torch.no_grad():
        eps = model.unet(sample, t, model.condition(cams, low, b))
    n_params = sum(q.numel() for q in model.parameters())
    write_checkpoint(args.fixture, template, 0, manirep_tensors(model, "ema"), n_params)
    io = {f"images_{c}": x for c, x in enumerate(cams)}
    io.update(low_dim=low, sample=sample, timesteps=t.float(), eps=eps)
    save_file({k: v.contiguous() for k, v in io.items()}, os.path.join(args.fixture, "io.safetensors"),
              metadata={"torch": torch.__version__})
    print(f"{args.fixture}: {n_params} parameters, eps[0, 0] = {eps[0, 0].tolist()}")


# The lockstep fixture's optimiser: every term of the update large enough to show (weight decay,
# clipping on some steps and not on others, warm-up and the cosine, the EMA's first decays).
LOCKSTEP_STEPS = 6
LOCKSTEP_OPTIM = dict(lr=1e-3, weight_decay=0.05, warmup_steps=2, grad_clip=4.0)


def lockstep(args, template):
    """A fresh model and LOCKSTEP_STEPS training steps on given batches: the initial weights
    as a manirep checkpoint, and per step its inputs (images, low-dim state, normalised
    actions, noise, diffusion steps) with the loss, gradient norm and learning rate PyTorch
    computed, the first step's gradients, and the raw and EMA weights after the last step
    (`steps.safetensors`)."""
    side = json.loads(json.dumps(template))
    cfg, dims = side["config"], side["dims"]
    cfg["train"]["steps"] = LOCKSTEP_STEPS
    cfg["train"]["optim"].update(LOCKSTEP_OPTIM)
    oc, p = cfg["train"]["optim"], cfg["policy"]
    torch.manual_seed(args.seed)
    model, ema, opt, lr_sched = optimiser(cfg, dims, LOCKSTEP_STEPS)
    n_params = sum(q.numel() for q in model.parameters())
    write_checkpoint(args.lockstep, side, 0, manirep_tensors(model, "model"), n_params)
    sched = scheduler(p["noise"])
    b, to, (ch, cw) = cfg["train"]["batch_size"], p["n_obs_steps"], p["crop"]
    g = torch.Generator().manual_seed(args.seed + 1)
    out, clipped = {}, 0
    for step in range(LOCKSTEP_STEPS):
        cams = [torch.rand(b * to, 3, ch, cw, generator=g) for _ in range(dims["cameras"])]
        low = torch.rand(b * to, dims["low_dim"], generator=g) * 2 - 1
        act = torch.rand(b, p["horizon"], dims["action"], generator=g) * 2 - 1
        noise = torch.randn(act.shape, generator=g)
        t = torch.randint(0, p["noise"]["num_train_timesteps"], (b,), generator=g)
        grads = {}
        loss, grad_norm, lr_now = optimisation_step(
            model, ema, opt, lr_sched, sched, oc, step, (cams, low, act, noise, t), grads)
        clipped += grad_norm > oc["grad_clip"]
        k = f"step_{step}"
        if step == 0:
            out |= manirep_names(grads.items(), f"{k}/grad")
        out.update({f"{k}/images_{c}": x for c, x in enumerate(cams)})
        out.update({f"{k}/low_dim": low, f"{k}/actions": act, f"{k}/noise": noise,
                    f"{k}/timesteps": t.float(),
                    f"{k}/loss": loss.detach().reshape(1),
                    f"{k}/grad_norm": torch.tensor([grad_norm]),
                    f"{k}/lr": torch.tensor([lr_now])})
    if not 0 < clipped < LOCKSTEP_STEPS:
        sys.exit(f"lockstep: {clipped} of {LOCKSTEP_STEPS} steps clipped; move LOCKSTEP_OPTIM's grad_clip so that some are and some are not")
    out |= manirep_tensors(model, "after/model") | manirep_tensors(ema, "after/ema")
    save_file({k: v.to(torch.float32).contiguous() for k, v in out.items()},
              os.path.join(args.lockstep, "steps.safetensors"), metadata={"torch": torch.__version__})
    print(f"{args.lockstep}: {n_params} parameters, {LOCKSTEP_STEPS} steps ({clipped} clipped)")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--template", required=True, help="sidecar of a manirep checkpoint of the run's configuration")
    ap.add_argument("--store", help="episode store (default: the template's data.store)")
    ap.add_argument("--steps", type=int, help="optimisation steps (default: the template's train.steps)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", help="run directory")
    ap.add_argument("--checkpoint-every", type=int, help="default: the template's train.checkpoint_every")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--init", help="start from the raw weights of this manirep checkpoint sidecar (`manirep train --checkpoint-initial` writes step 0)")
    draw = ap.add_mutually_exclusive_group()
    draw.add_argument("--replay", help="train on the windows, crops, noise and diffusion steps of this `manirep policy draws` file instead of drawing them")
    draw.add_argument("--numpy-draws", action="store_true", help="draw them from numpy's generator instead of torch's (numpy_draws)")
    ap.add_argument("--fixture", help="write the conversion test fixture here instead of training")
    ap.add_argument("--lockstep", help="write the training-step test fixture here instead of training")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    with open(args.template) as f:
        template = json.load(f)
    if args.fixture:
        return fixture(args, template)
    if args.lockstep:
        return lockstep(args, template)
    if not args.out:
        ap.error("--out is required for training")
    tc = template["config"]["train"]
    args.steps = args.steps or tc["steps"]
    args.checkpoint_every = args.checkpoint_every or tc["checkpoint_every"]
    train(args, template)


if __name__ == "__main__":
    main()
