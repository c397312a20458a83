#!/usr/bin/env python3
"""Diffusion Policy checkpoints made by Diffusion Policy's own code, converted by
tools/convert_diffusion_policy.py, and what they compute: the fixtures of manirep's
`policy import diffusion-policy` test (crates/lerobot/tests/diffusion_policy.rs).

    .venv-tools/bin/pip install --target /tmp/dp-deps --no-deps robomimic==0.2.0 einops \\
        omegaconf antlr4-python3-runtime==4.9.3 dill six termcolor torchvision
    PYTHONPATH=DIFFUSION_POLICY_CHECKOUT:/tmp/dp-deps .venv-tools/bin/python \\
        tools/diffusion_policy_fixture.py crates/lerobot/tests/fixtures

(DIFFUSION_POLICY_CHECKOUT: a clone of github.com/real-stanford/diffusion_policy; its
`DiffusionUnetHybridImagePolicy`, the CNN image policy of the paper, is built here with
robomimic 0.2.0's encoder, as its environment pins.) Two policies, each saved as a workspace
checkpoint (`torch.save` of cfg and state dicts with dill, as `BaseWorkspace.save_checkpoint`
writes it) and converted by the converter's command line:

* `dp-pusht/`: the PushT image task's inputs (`image` 96 x 96 cropped to 84 x 84, `agent_pos`),
  a narrow U-Net;
* `dp-interleaved/`: two cameras and two low-dim keys in the order (agent_pos, top, eef,
  wrist), so that the condition is reordered on import; one state dimension constant.

The weights are the deterministic pattern of tools/lerobot_policy_fixture.py (the test fills the
same one): `model.safetensors` becomes `model.keys.json` (names and shapes of the filled
tensors) and `model.buffers.safetensors` (the rest: the normaliser's parameters and the spatial
softmax's buffers). `io.safetensors`: raw observations (images in [0, 1], low-dim in their
units), noisy action chunks and diffusion steps, and what the policy computes from them: the
global condition and the U-Net's noise prediction, and a normalised action chunk with its
unnormalised values.
"""

import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import dill
import torch
from diffusers.schedulers.scheduling_ddpm import DDPMScheduler
from omegaconf import OmegaConf
from safetensors.torch import load_file, save_file

from diffusion_policy.model.common.normalizer import LinearNormalizer
from diffusion_policy.common.normalize_util import get_image_range_normalizer
from diffusion_policy.policy.diffusion_unet_hybrid_image_policy import DiffusionUnetHybridImagePolicy

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import convert_diffusion_policy as convert  # noqa: E402
from convert_encoder import fill_pattern  # noqa: E402

BATCH, SIDE, TO = 2, 96, 2
BUFFERS = (".nets.1.temperature", ".nets.1.pos_x", ".nets.1.pos_y")


def config(shape_meta):
    """A workspace configuration as train_diffusion_unet_hybrid_workspace.yaml has it (the
    fields the policy reads), the action steps through Diffusion Policy's `eval` resolver."""
    return {
        "name": "train_diffusion_unet_hybrid",
        "_target_": "diffusion_policy.workspace.train_diffusion_unet_hybrid_workspace.TrainDiffusionUnetHybridWorkspace",
        "shape_meta": shape_meta,
        "horizon": 16,
        "n_obs_steps": TO,
        "n_action_steps": 8,
        "n_latency_steps": 0,
        "obs_as_global_cond": True,
        "policy": {
            "_target_": "diffusion_policy.policy.diffusion_unet_hybrid_image_policy.DiffusionUnetHybridImagePolicy",
            "shape_meta": "${shape_meta}",
            "noise_scheduler": {
                "_target_": "diffusers.schedulers.scheduling_ddpm.DDPMScheduler",
                "num_train_timesteps": 100, "beta_start": 0.0001, "beta_end": 0.02,
                "beta_schedule": "squaredcos_cap_v2", "variance_type": "fixed_small",
                "clip_sample": True, "prediction_type": "epsilon",
            },
            "horizon": "${horizon}",
            "n_action_steps": "${eval:'${n_action_steps}+${n_latency_steps}'}",
            "n_obs_steps": "${n_obs_steps}",
            "num_inference_steps": 100,
            "obs_as_global_cond": "${obs_as_global_cond}",
            "crop_shape": [84, 84],
            "diffusion_step_embed_dim": 32,
            "down_dims": [32, 64, 128],
            "kernel_size": 5,
            "n_groups": 8,
            "cond_predict_scale": True,
            "obs_encoder_group_norm": True,
            "eval_fixed_crop": True,
        },
        "optimizer": {"_target_": "torch.optim.AdamW", "lr": 1e-4, "betas": [0.95, 0.999], "eps": 1e-8, "weight_decay": 1e-6},
        "training": {"lr_scheduler": "cosine", "lr_warmup_steps": 500, "num_epochs": 3050, "use_ema": True},
    }


def build(cfg):
    p = {k: v for k, v in cfg["policy"].items() if k not in ("_target_", "noise_scheduler")}
    ns = {k: v for k, v in cfg["policy"]["noise_scheduler"].items() if k != "_target_"}
    return DiffusionUnetHybridImagePolicy(noise_scheduler=DDPMScheduler(**ns), **p)


def low_dim_keys(shape_meta):
    return [k for k, v in shape_meta["obs"].items() if v.get("type", "low_dim") == "low_dim"]


def rgb_keys(shape_meta):
    return [k for k, v in shape_meta["obs"].items() if v.get("type") == "rgb"]


def fit_normalizer(policy, shape_meta, g):
    """Limits normalisers of low-dim data like a dataset's (the first key's last dimension
    constant) and Diffusion Policy's image range normaliser."""
    data = {}
    for k in low_dim_keys(shape_meta):
        n = shape_meta["obs"][k]["shape"][0]
        x = 20.0 + 400.0 * torch.rand(500, n, generator=g)
        data[k] = x
    first = low_dim_keys(shape_meta)[0]
    data[first][:, -1] = 5.0
    data["action"] = -3.0 + 500.0 * torch.rand(500, shape_meta["action"]["shape"][0], generator=g)
    normalizer = LinearNormalizer()
    normalizer.fit(data, last_n_dims=1, mode="limits")
    for k in rgb_keys(shape_meta):
        normalizer[k] = get_image_range_normalizer()
    policy.set_normalizer(normalizer)
    return data


def filled_names(state):
    """The tensors the pattern fills, as the converter keeps them: without robomimic's
    aliases, the normaliser and the spatial softmax's buffers."""
    kept = convert.unique_tensors(state)
    return sorted(n for n in kept if not n.startswith("normalizer.") and not n.endswith(BUFFERS))


def write(out, shape_meta):
    cfg = config(shape_meta)
    resolved = OmegaConf.create(cfg)
    OmegaConf.register_new_resolver("eval", eval, replace=True)
    policy = build(OmegaConf.to_container(resolved, resolve=True))
    g = torch.Generator().manual_seed(5)
    fit_normalizer(policy, shape_meta, g)

    with tempfile.TemporaryDirectory() as tmp:
        ckpt = Path(tmp) / "latest.ckpt"
        raw = {k: v.clone() for k, v in policy.state_dict().items()}
        payload = {"cfg": resolved, "state_dicts": {"model": raw, "ema_model": None}, "pickles": {}}
        # The EMA copy gets the pattern, the raw model stays at its initialisation: the import
        # must read the EMA weights.
        fill_pattern(policy.state_dict(), filled_names(policy.state_dict()))
        payload["state_dicts"]["ema_model"] = {k: v.clone() for k, v in policy.state_dict().items()}
        torch.save(payload, ckpt.open("wb"), pickle_module=dill)
        shutil.rmtree(out, ignore_errors=True)
        subprocess.run([sys.executable, str(HERE / "convert_diffusion_policy.py"), str(ckpt), "--out", str(out)], check=True)

    saved = load_file(out / "model.safetensors")
    names = filled_names(saved)
    (out / "model.keys.json").write_text(json.dumps({n: list(saved[n].shape) for n in names}, indent=1, sort_keys=True) + "\n")
    save_file({n: t for n, t in saved.items() if n not in names}, out / "model.buffers.safetensors")
    (out / "model.safetensors").unlink()

    policy.eval()
    obs = {k: torch.randint(0, 256, (BATCH, TO, 3, SIDE, SIDE), generator=g).float() / 255.0 for k in rgb_keys(shape_meta)}
    for k in low_dim_keys(shape_meta):
        n = shape_meta["obs"][k]["shape"][0]
        obs[k] = 20.0 + 400.0 * torch.rand(BATCH, TO, n, generator=g)
    obs[low_dim_keys(shape_meta)[0]][..., -1] = 5.0
    noisy = torch.randn(BATCH, cfg["horizon"], shape_meta["action"]["shape"][0], generator=g)
    t = torch.tensor([3, 71])
    with torch.no_grad():
        nobs = policy.normalizer.normalize(obs)
        flat = {k: v[:, :TO].reshape(-1, *v.shape[2:]) for k, v in nobs.items()}
        cond = policy.obs_encoder(flat).reshape(BATCH, -1)
        eps = policy.model(noisy, t, global_cond=cond)
        action_norm = torch.rand(BATCH, 8, shape_meta["action"]["shape"][0], generator=g) * 2.0 - 1.0
        action_raw = policy.normalizer["action"].unnormalize(action_norm)
    io = {f"obs.{k}": v.contiguous() for k, v in obs.items()}
    io.update(noisy=noisy, timesteps=t.float(), global_cond=cond.contiguous(), eps=eps.contiguous(),
              action_norm=action_norm, action_raw=action_raw.contiguous())
    save_file(io, out / "io.safetensors")
    print(f"{out}: {len(names)} filled tensors, |eps| max {eps.abs().max():.3f}, cond {tuple(cond.shape)}")


def main():
    root = Path(sys.argv[1])
    image = lambda: {"shape": [3, SIDE, SIDE], "type": "rgb"}  # noqa: E731
    write(root / "dp-pusht", {"obs": {"image": image(), "agent_pos": {"shape": [2], "type": "low_dim"}},
                              "action": {"shape": [2]}})
    write(root / "dp-interleaved", {"obs": {"agent_pos": {"shape": [3], "type": "low_dim"}, "top": image(),
                                            "eef": {"shape": [2], "type": "low_dim"}, "wrist": image()},
                                    "action": {"shape": [3]}})


if __name__ == "__main__":
    main()
