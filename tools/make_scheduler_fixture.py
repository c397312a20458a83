#!/usr/bin/env python3
"""Generate the reference fixture for the Rust DDPM/DDIM scheduler tests.

Runs diffusers' real ``DDPMScheduler`` and ``DDIMScheduler``, configured the
way Diffusion Policy configures them (100 train timesteps, beta 1e-4..0.02,
"squaredcos_cap_v2" schedule, clip_sample=True with range 1.0, epsilon
prediction; DDPM variance "fixed_small"; DDIM set_alpha_to_one=True,
steps_offset=0, eta=0), and writes every intermediate result to
``crates/policy/tests/fixtures/schedulers.safetensors``.

Key layout (the contract with the Rust test). Floats are float32, integers
int64. Sample shape is (B, T, Da) = (2, 16, 3). ``betas`` (100,) and
``alphas_cumprod`` (100,) are the scheduler's training-schedule tensors.
DDPM with 100 inference steps: ``ddpm_timesteps`` (100,) is the output of
``set_timesteps(100)`` (i.e. 99, 98, ..., 0); ``ddpm_x_init`` (2,16,3) is the
initial sample; ``ddpm_model_outputs`` (100,2,16,3) holds the epsilon fed as the
model output at step i; ``ddpm_variance_noise`` (100,2,16,3) is the standard
normal noise that step i uses for its variance term (step i adds
``sqrt(variance(t_i)) * ddpm_variance_noise[i]``; at the last step, t=0, no
noise is added, and the stored slice is unused); ``ddpm_samples`` (101,2,16,3)
has the initial sample at index 0 and the ``prev_sample`` of step i at index
i+1; ``ddpm_pred_original`` (100,2,16,3) is the (clipped) ``pred_original_sample``
of step i. DDIM (eta=0, deterministic) with 16 and with 10 inference steps
uses the prefixes ``ddim16_`` and ``ddim10_``: ``<p>timesteps`` (N,),
``<p>model_outputs`` (N,2,16,3), ``<p>samples`` (N+1,2,16,3) with the initial
sample at index 0 and step i's ``prev_sample`` at i+1, ``<p>pred_original``
(N,2,16,3). The forward-noising check uses ``add_noise_clean`` (4,16,3),
``add_noise_noise`` (4,16,3), ``add_noise_timesteps`` (4,) = [0, 17, 50, 99],
and ``add_noise_out`` (4,16,3) = ``DDPMScheduler.add_noise(clean, noise,
timesteps)``. The file's metadata records the ``diffusers`` and ``torch``
versions used.

Usage: ``.venv-tools/bin/python tools/make_scheduler_fixture.py [--out PATH]``
"""

import argparse
import os
import sys

import diffusers
import torch
from diffusers import DDIMScheduler, DDPMScheduler
from diffusers.schedulers import scheduling_ddpm
from safetensors.torch import load_file, save_file

NUM_TRAIN_TIMESTEPS = 100
SHAPE = (2, 16, 3)

COMMON = dict(
    num_train_timesteps=NUM_TRAIN_TIMESTEPS,
    beta_start=1e-4,
    beta_end=0.02,
    beta_schedule="squaredcos_cap_v2",
    clip_sample=True,
    clip_sample_range=1.0,
    prediction_type="epsilon",
)

DEFAULT_OUT = os.path.join(
    os.path.dirname(os.path.abspath(__file__)),
    "..",
    "crates",
    "policy",
    "tests",
    "fixtures",
    "schedulers.safetensors",
)


def make_ddpm():
    return DDPMScheduler(variance_type="fixed_small", **COMMON)


def make_ddim():
    return DDIMScheduler(set_alpha_to_one=True, steps_offset=0, **COMMON)


def randn(shape, seed):
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(shape, generator=gen, dtype=torch.float32)


def run_ddpm(out):
    sched = make_ddpm()
    sched.set_timesteps(NUM_TRAIN_TIMESTEPS)
    timesteps = sched.timesteps.to(torch.int64).clone()
    n = len(timesteps)
    x = randn(SHAPE, 1)
    model_outputs = randn((n,) + SHAPE, 2)
    variance_noise = randn((n,) + SHAPE, 3)

    # Replace the randn_tensor used inside scheduling_ddpm so that the noise
    # of each step's variance term is exactly the tensor we store.
    calls = []
    current = {"i": None}

    def fake_randn_tensor(shape, generator=None, device=None, dtype=None, layout=None):
        i = current["i"]
        assert tuple(shape) == SHAPE, shape
        calls.append(i)
        return variance_noise[i].clone().to(dtype=dtype or torch.float32)

    original = scheduling_ddpm.randn_tensor
    scheduling_ddpm.randn_tensor = fake_randn_tensor
    samples = [x.clone()]
    preds = []
    try:
        for i, t in enumerate(sched.timesteps):
            current["i"] = i
            res = sched.step(model_outputs[i], t, x)
            x = res.prev_sample
            samples.append(x.clone())
            preds.append(res.pred_original_sample.clone())
    finally:
        scheduling_ddpm.randn_tensor = original

    # Every step with t > 0 must have drawn noise exactly once, t = 0 never.
    expected = [i for i, t in enumerate(timesteps.tolist()) if t > 0]
    if calls != expected:
        raise SystemExit(f"randn_tensor patch not hit as expected: {calls} vs {expected}")

    out["betas"] = sched.betas.to(torch.float32).clone()
    out["alphas_cumprod"] = sched.alphas_cumprod.to(torch.float32).clone()
    out["ddpm_timesteps"] = timesteps
    out["ddpm_x_init"] = samples[0]
    out["ddpm_model_outputs"] = model_outputs
    out["ddpm_variance_noise"] = variance_noise
    out["ddpm_samples"] = torch.stack(samples)
    out["ddpm_pred_original"] = torch.stack(preds)


def run_ddim(out, steps, seed):
    sched = make_ddim()
    sched.set_timesteps(steps)
    timesteps = sched.timesteps.to(torch.int64).clone()
    n = len(timesteps)
    x = randn(SHAPE, seed)
    model_outputs = randn((n,) + SHAPE, seed + 1)
    samples = [x.clone()]
    preds = []
    for i, t in enumerate(sched.timesteps):
        res = sched.step(model_outputs[i], t, x, eta=0.0)
        x = res.prev_sample
        samples.append(x.clone())
        preds.append(res.pred_original_sample.clone())
    p = f"ddim{steps}_"
    out[p + "timesteps"] = timesteps
    out[p + "model_outputs"] = model_outputs
    out[p + "samples"] = torch.stack(samples)
    out[p + "pred_original"] = torch.stack(preds)


def run_add_noise(out):
    sched = make_ddpm()
    clean = randn((4,) + SHAPE[1:], 30)
    noise = randn((4,) + SHAPE[1:], 31)
    timesteps = torch.tensor([0, 17, 50, 99], dtype=torch.int64)
    noisy = sched.add_noise(clean, noise, timesteps)
    out["add_noise_clean"] = clean
    out["add_noise_noise"] = noise
    out["add_noise_timesteps"] = timesteps
    out["add_noise_out"] = noisy.to(torch.float32)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=DEFAULT_OUT)
    args = ap.parse_args()

    tensors = {}
    run_ddpm(tensors)
    run_ddim(tensors, 16, 10)
    run_ddim(tensors, 10, 20)
    run_add_noise(tensors)

    for k, v in tensors.items():
        if v.is_floating_point():
            tensors[k] = v.to(torch.float32).contiguous()
        else:
            tensors[k] = v.to(torch.int64).contiguous()

    meta = {"diffusers": diffusers.__version__, "torch": torch.__version__}
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    save_file(tensors, args.out, metadata=meta)

    # Read back and compare.
    back = load_file(args.out)
    assert set(back) == set(tensors), set(back) ^ set(tensors)
    for k, v in tensors.items():
        assert back[k].dtype == v.dtype and back[k].shape == v.shape, k
        assert torch.equal(back[k], v), k
    size = os.path.getsize(args.out)
    print(f"wrote {os.path.normpath(args.out)} ({size} bytes), metadata {meta}")
    for k in sorted(back):
        print(f"  {k:24s} {str(back[k].dtype):14s} {tuple(back[k].shape)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
