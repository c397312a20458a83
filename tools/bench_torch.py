#!/usr/bin/env python3
"""PyTorch CPU baseline for the manirep Diffusion Policy model.

Builds the same model as the Rust crates (ConditionalUnet1D noise predictor
plus two camera encoders with spatial-softmax heads) and times, on CPU:

* one training step at batch 64 (``--batch``; encoders on To frames per camera, U-Net noise
  prediction, MSE loss, backward, AdamW, EMA update of a parameter copy);
* one action chunk at batch 1 with DDPM (100 U-Net evaluations + scheduler
  steps, encoders once);
* the same with DDIM, 16 steps.

Each measurement runs one untimed warm-up iteration, then ``--repeats`` timed
ones; the median wall time in ms is reported.

Usage:
    .venv-tools/bin/python tools/bench_torch.py --preset cpu-small --threads 2 \
        --repeats 5 --out tools/results/torch_cpu-small.json
"""

import argparse
import json
import math
import os
import platform
import resource
import statistics
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler

# ---------------------------------------------------------------- presets

PRESETS = {
    "paper": dict(
        down_dims=[512, 1024, 2048],
        encoder="resnet18",
        crop=76,
        state_dim=9,
        action_dim=10,
    ),
    "cpu-small": dict(
        down_dims=[48, 96, 192],
        encoder="small",
        crop=40,
        state_dim=2,
        action_dim=2,
    ),
}
N_OBS_STEPS = 2  # To
HORIZON = 16  # Tp
STEP_EMB_DIM = 128
KERNEL_SIZE = 5
N_GROUPS = 8
N_CAMERAS = 2
NUM_KEYPOINTS = 32
FEATURE_DIM = 64
TRAIN_BATCH = 64
NUM_TRAIN_TIMESTEPS = 100
EMA_DECAY = 0.999

SCHED_COMMON = dict(
    num_train_timesteps=NUM_TRAIN_TIMESTEPS,
    beta_start=1e-4,
    beta_end=0.02,
    beta_schedule="squaredcos_cap_v2",
    clip_sample=True,
    clip_sample_range=1.0,
    prediction_type="epsilon",
)


def make_ddpm():
    return DDPMScheduler(variance_type="fixed_small", **SCHED_COMMON)


def make_ddim():
    return DDIMScheduler(set_alpha_to_one=True, steps_offset=0, **SCHED_COMMON)


# ---------------------------------------------------------------- U-Net


class StepEmbedding(nn.Module):
    """Sinusoidal embedding -> Linear(d, 4d) -> Mish -> Linear(4d, d)."""

    def __init__(self, dim):
        super().__init__()
        self.dim = dim
        self.fc1 = nn.Linear(dim, 4 * dim)
        self.fc2 = nn.Linear(4 * dim, dim)

    def forward(self, t):
        half = self.dim // 2
        scale = math.log(10000.0) / (half - 1)
        freqs = torch.exp(torch.arange(half, dtype=torch.float32) * -scale)
        args = t.to(torch.float32)[:, None] * freqs[None, :]
        emb = torch.cat([torch.sin(args), torch.cos(args)], dim=-1)
        return self.fc2(F.mish(self.fc1(emb)))


class Conv1dBlock(nn.Module):
    def __init__(self, cin, cout, k):
        super().__init__()
        self.conv = nn.Conv1d(cin, cout, k, padding=k // 2)
        self.norm = nn.GroupNorm(N_GROUPS, cout)

    def forward(self, x):
        return F.mish(self.norm(self.conv(x)))


class CondResBlock1D(nn.Module):
    def __init__(self, cin, cout, cond_dim, k):
        super().__init__()
        self.block1 = Conv1dBlock(cin, cout, k)
        self.block2 = Conv1dBlock(cout, cout, k)
        self.film = nn.Linear(cond_dim, 2 * cout)
        self.residual = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()
        self.cout = cout

    def forward(self, x, cond):
        h = self.block1(x)
        film = self.film(F.mish(cond))
        scale, bias = film[:, : self.cout, None], film[:, self.cout :, None]
        h = scale * h + bias
        h = self.block2(h)
        return h + self.residual(x)


class ConditionalUnet1D(nn.Module):
    def __init__(self, action_dim, global_cond_dim, down_dims, k=KERNEL_SIZE, step_dim=STEP_EMB_DIM):
        super().__init__()
        self.step_emb = StepEmbedding(step_dim)
        cond_dim = step_dim + global_cond_dim
        dims = [action_dim] + list(down_dims)
        pairs = list(zip(dims[:-1], dims[1:]))
        n = len(pairs)

        self.down = nn.ModuleList()
        for i, (cin, cout) in enumerate(pairs):
            last = i >= n - 1
            self.down.append(
                nn.ModuleList(
                    [
                        CondResBlock1D(cin, cout, cond_dim, k),
                        CondResBlock1D(cout, cout, cond_dim, k),
                        nn.Conv1d(cout, cout, 3, stride=2, padding=1) if not last else nn.Identity(),
                    ]
                )
            )
        mid = down_dims[-1]
        self.mid = nn.ModuleList(
            [CondResBlock1D(mid, mid, cond_dim, k), CondResBlock1D(mid, mid, cond_dim, k)]
        )
        self.up = nn.ModuleList()
        for i, (cin, cout) in enumerate(reversed(pairs[1:])):
            # Same rule as Diffusion Policy's reference implementation: "last"
            # means i >= n - 1, which never holds here (the up path has n - 1
            # levels), so every up level upsamples and the output length
            # equals the input horizon.
            last = i >= n - 1
            self.up.append(
                nn.ModuleList(
                    [
                        CondResBlock1D(2 * cout, cin, cond_dim, k),
                        CondResBlock1D(cin, cin, cond_dim, k),
                        nn.ConvTranspose1d(cin, cin, 4, stride=2, padding=1) if not last else nn.Identity(),
                    ]
                )
            )
        start = down_dims[0]
        self.final_block = Conv1dBlock(start, start, k)
        self.final_conv = nn.Conv1d(start, action_dim, 1)

    def forward(self, sample, timestep, global_cond):
        # sample: (B, T, Da) -> (B, Da, T)
        x = sample.transpose(1, 2)
        b = x.shape[0]
        if timestep.dim() == 0:
            timestep = timestep[None]
        timestep = timestep.expand(b)
        cond = torch.cat([self.step_emb(timestep), global_cond], dim=-1)
        skips = []
        for res1, res2, down in self.down:
            x = res2(res1(x, cond), cond)
            skips.append(x)
            x = down(x)
        for res in self.mid:
            x = res(x, cond)
        for res1, res2, up in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = res2(res1(x, cond), cond)
            x = up(x)
        x = self.final_conv(self.final_block(x))
        return x.transpose(1, 2)


# ---------------------------------------------------------------- encoders


def group_norm(c):
    return nn.GroupNorm(c // 16, c)


class SpatialSoftmaxHead(nn.Module):
    """Conv2d(C, K, 1) -> per-keypoint softmax over H*W -> expected (x, y)
    in [-1, 1] -> 2K values -> Linear(2K, FEATURE_DIM)."""

    def __init__(self, cin, num_kp=NUM_KEYPOINTS, out_dim=FEATURE_DIM):
        super().__init__()
        self.kp = nn.Conv2d(cin, num_kp, 1)
        self.fc = nn.Linear(2 * num_kp, out_dim)
        self.num_kp = num_kp

    def forward(self, x):
        x = self.kp(x)
        b, k, h, w = x.shape
        attn = torch.softmax(x.reshape(b, k, h * w), dim=-1)
        ys = torch.linspace(-1.0, 1.0, h, dtype=x.dtype)
        xs = torch.linspace(-1.0, 1.0, w, dtype=x.dtype)
        pos_y = ys[:, None].expand(h, w).reshape(h * w)
        pos_x = xs[None, :].expand(h, w).reshape(h * w)
        ex = (attn * pos_x).sum(-1)
        ey = (attn * pos_y).sum(-1)
        kp = torch.stack([ex, ey], dim=-1).reshape(b, 2 * k)
        return self.fc(kp)


class BasicBlock(nn.Module):
    def __init__(self, cin, cout, stride):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)
        self.norm1 = group_norm(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, stride=1, padding=1, bias=False)
        self.norm2 = group_norm(cout)
        if stride != 1 or cin != cout:
            self.shortcut = nn.Sequential(
                nn.Conv2d(cin, cout, 1, stride=stride, bias=False), group_norm(cout)
            )
        else:
            self.shortcut = nn.Identity()

    def forward(self, x):
        h = F.relu(self.norm1(self.conv1(x)))
        h = self.norm2(self.conv2(h))
        return F.relu(h + self.shortcut(x))


class ResNet18Encoder(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.norm1 = group_norm(64)
        layers = []
        cin = 64
        for i, c in enumerate([64, 128, 256, 512]):
            stride = 1 if i == 0 else 2
            layers += [BasicBlock(cin, c, stride), BasicBlock(c, c, 1)]
            cin = c
        self.layers = nn.Sequential(*layers)
        self.head = SpatialSoftmaxHead(512)

    def forward(self, x):
        x = F.relu(self.norm1(self.conv1(x)))
        x = F.max_pool2d(x, 3, stride=2, padding=1)
        return self.head(self.layers(x))


def decoder_groups(c):
    """GroupNorm groups of seed 000's decoder (manirep_nn::decoders::group_count): the largest
    count up to 8 dividing c with at least two channels per group."""
    for g in range(8, 0, -1):
        if c % g == 0 and c // g >= 2:
            return g
    return 1


class MapDecoder(nn.Module):
    """Seed 000's decoder: Linear(latent -> C*g*g), then per stage [nearest x2, conv3x3, GN,
    ReLU] with channels halving to 16, a conv3x3 head, bilinear resize to the image."""

    def __init__(self, latent, grid, channels=512, stages=5, min_channels=16, out=3):
        super().__init__()
        self.grid, self.channels = grid, channels
        self.project = nn.Linear(latent, channels * grid * grid)
        layers, cin = [], channels
        for i in range(stages):
            cout = max(channels >> (i + 1), min_channels)
            layers.append(nn.ModuleList([nn.Conv2d(cin, cout, 3, padding=1),
                                         nn.GroupNorm(decoder_groups(cout), cout)]))
            cin = cout
        self.stages = nn.ModuleList(layers)
        self.head = nn.Conv2d(cin, out, 3, padding=1)

    def forward(self, z, size):
        x = self.project(z).reshape(z.shape[0], self.channels, self.grid, self.grid)
        for conv, norm in self.stages:
            x = F.relu(norm(conv(F.interpolate(x, scale_factor=2, mode="nearest"))))
        y = self.head(x)
        if y.shape[-1] != size:
            y = F.interpolate(y, size=(size, size), mode="bilinear", align_corners=False)
        return y


def bench_encdec(repeats, gen, batch, side):
    """One camera's ResNet-18-GN encoder (spatial softmax, 64-d) + image decoder, L2
    reconstruction, AdamW: manirep's `bench encdec`."""
    enc = ResNet18Encoder()
    dec = MapDecoder(FEATURE_DIM, -(-side // 32))
    params = list(enc.parameters()) + list(dec.parameters())
    opt = torch.optim.AdamW(params, lr=1e-4, betas=(0.95, 0.999), weight_decay=1e-6)
    images = torch.rand(batch, 3, side, side, generator=gen)
    target = images * 2 - 1

    def step():
        loss = F.mse_loss(dec(enc(images), side), target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return loss.item()

    return timed(step, repeats), sum(p.numel() for p in params)


class SmallCnnEncoder(nn.Module):
    def __init__(self):
        super().__init__()
        blocks = []
        cin = 3
        for c, s in [(16, 2), (32, 2), (64, 2), (64, 1)]:
            blocks += [nn.Conv2d(cin, c, 3, stride=s, padding=1), group_norm(c), nn.ReLU()]
            cin = c
        self.body = nn.Sequential(*blocks)
        self.head = SpatialSoftmaxHead(64)

    def forward(self, x):
        return self.head(self.body(x))


class DiffusionPolicy(nn.Module):
    def __init__(self, preset):
        super().__init__()
        cfg = PRESETS[preset]
        self.cfg = cfg
        enc_cls = ResNet18Encoder if cfg["encoder"] == "resnet18" else SmallCnnEncoder
        self.encoders = nn.ModuleList([enc_cls() for _ in range(N_CAMERAS)])
        obs_feat = N_CAMERAS * FEATURE_DIM + cfg["state_dim"]
        self.unet = ConditionalUnet1D(cfg["action_dim"], N_OBS_STEPS * obs_feat, cfg["down_dims"])

    def encode(self, images, state):
        """images: list of (B, To, 3, H, W) per camera; state: (B, To, Ds)
        -> global condition (B, To * (N_CAMERAS * 64 + Ds))."""
        b, to = state.shape[:2]
        feats = []
        for enc, img in zip(self.encoders, images):
            f = enc(img.reshape((b * to,) + img.shape[2:]))
            feats.append(f.reshape(b, to, -1))
        feats.append(state)
        return torch.cat(feats, dim=-1).reshape(b, -1)


def count(module):
    return sum(p.numel() for p in module.parameters())


# ---------------------------------------------------------------- benchmarks


def make_obs(cfg, batch, gen):
    crop = cfg["crop"]
    images = [
        torch.randn(batch, N_OBS_STEPS, 3, crop, crop, generator=gen) for _ in range(N_CAMERAS)
    ]
    state = torch.randn(batch, N_OBS_STEPS, cfg["state_dim"], generator=gen)
    return images, state


def timed(fn, repeats):
    fn()  # warm-up, not timed
    times, cpu = [], []
    for _ in range(repeats):
        c0 = time.process_time()
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000.0)
        cpu.append((time.process_time() - c0) * 1000.0)
    # cpu_median: process CPU time (all threads) per iteration; a hint of
    # how much other load on the machine inflated the wall times.
    return {
        "median": statistics.median(times),
        "min": min(times),
        "all": times,
        "cpu_median": statistics.median(cpu),
    }


def bench_train(model, cfg, repeats, gen, batch=TRAIN_BATCH):
    sched = make_ddpm()
    params = [p for p in model.parameters()]
    opt = torch.optim.AdamW(params, lr=1e-4, betas=(0.95, 0.999), weight_decay=1e-6)
    ema = [p.detach().clone() for p in params]
    images, state = make_obs(cfg, batch, gen)
    actions = torch.randn(batch, HORIZON, cfg["action_dim"], generator=gen)

    def step():
        noise = torch.randn(actions.shape, generator=gen)
        t = torch.randint(0, NUM_TRAIN_TIMESTEPS, (batch,), generator=gen, dtype=torch.int64)
        noisy = sched.add_noise(actions, noise, t)
        cond = model.encode(images, state)
        pred = model.unet(noisy, t, cond)
        loss = F.mse_loss(pred, noise)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        with torch.no_grad():
            torch._foreach_lerp_(ema, [p.detach() for p in params], 1.0 - EMA_DECAY)
        return loss.item()

    model.train()
    return timed(step, repeats)


def bench_infer(model, cfg, repeats, gen, sched, steps):
    images, state = make_obs(cfg, 1, gen)

    @torch.inference_mode()
    def chunk():
        cond = model.encode(images, state)
        x = torch.randn(1, HORIZON, cfg["action_dim"], generator=gen)
        sched.set_timesteps(steps)
        for t in sched.timesteps:
            eps = model.unet(x, t, cond)
            x = sched.step(eps, t, x, generator=gen).prev_sample
        return x

    model.eval()
    return timed(chunk, repeats)


def main():
    ap = argparse.ArgumentParser(description="PyTorch CPU baseline for manirep's Diffusion Policy")
    ap.add_argument("--preset", choices=sorted(PRESETS), default="cpu-small")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--what", default="train,infer", help="comma list of: train, infer, encdec")
    ap.add_argument("--side", type=int, default=84, help="encdec image side")
    ap.add_argument("--batch", type=int, default=TRAIN_BATCH, help="training-step batch size")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="write the JSON result here (also printed)")
    args = ap.parse_args()
    what = {w.strip() for w in args.what.split(",") if w.strip()}
    bad = what - {"train", "infer", "encdec"}
    if bad:
        ap.error(f"unknown --what entries: {sorted(bad)}")

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    cfg = PRESETS[args.preset]
    model = DiffusionPolicy(args.preset)

    result = {
        "preset": args.preset,
        "threads": args.threads,
        "torch": torch.__version__,
        "params_unet": count(model.unet),
        "params_encoders": count(model.encoders),
        "repeats": args.repeats,
        "warmup": 1,
        "train_batch": args.batch,
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "cpu_count": os.cpu_count(),
        # other load on the machine skews the timings: 1-min load average
        # before and after the measurements
        "loadavg_start": os.getloadavg()[0],
    }
    if "train" in what:
        result["train_step_ms"] = bench_train(model, cfg, args.repeats, gen, args.batch)
        print(f"train_step_ms median {result['train_step_ms']['median']:.1f}", file=sys.stderr)
    if "infer" in what:
        result["ddpm100_ms"] = bench_infer(model, cfg, args.repeats, gen, make_ddpm(), 100)
        print(f"ddpm100_ms median {result['ddpm100_ms']['median']:.1f}", file=sys.stderr)
        result["ddim16_ms"] = bench_infer(model, cfg, args.repeats, gen, make_ddim(), 16)
        print(f"ddim16_ms median {result['ddim16_ms']['median']:.1f}", file=sys.stderr)
    if "encdec" in what:
        result["encdec_step_ms"], result["encdec_params"] = bench_encdec(
            args.repeats, gen, args.batch, args.side)
        print(f"encdec_step_ms median {result['encdec_step_ms']['median']:.1f}", file=sys.stderr)
    result["loadavg_end"] = os.getloadavg()[0]
    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0

    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
