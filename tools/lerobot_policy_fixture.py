"""LeRobot Diffusion Policies saved by `lerobot` itself, and what they compute: the fixtures of
manirep's `policy import lerobot` test (crates/lerobot/tests/policy.rs).

    .venv-lerobot/bin/python tools/lerobot_policy_fixture.py crates/lerobot/tests/fixtures

Writes two policies, each with `DiffusionPolicy.save_pretrained` and the processor pipelines'
`save_pretrained` (lerobot 0.4.4), for 96 x 96 cameras cropped to 84 x 84, a 2-D state and a
2-D action, two observation steps and a narrow U-Net:

* `policy-pusht/`: lerobot/diffusion_pusht's inputs, one camera `observation.image` through
  the encoder LeRobot shares between cameras by default, and the agent's position;
* `policy-separate/`: two cameras with an encoder each, plus an environment-state feature,
  one of whose dimensions is constant in the statistics.

The weights are a deterministic pattern (`fill_pattern` of convert_encoder.py; the test fills the same one), since
a ResNet-18 is 45 MB: `model.safetensors` is replaced by `model.keys.json` (each tensor's name
and shape). Beside them, `io.safetensors`: raw observations (images in [0, 1], state and
environment state in their units), diffusion steps and noisy action chunks, and what lerobot
computes from them in eval mode: the global condition and the U-Net's noise prediction (after
its preprocessor normalised the observations), and an action chunk in normalised units with
what its postprocessor makes of it.

Environment: `python3 -m venv .venv-lerobot && .venv-lerobot/bin/pip install lerobot==0.4.4`.
"""

import json
import sys
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.policies.diffusion.processor_diffusion import make_diffusion_pre_post_processors

sys.path.insert(0, str(Path(__file__).resolve().parent))
# Value i of tensor k: offset + scale * v, v in [-1, 1] from integer arithmetic, so that Rust
# reproduces it bit for bit (crates/lerobot/tests/pattern).
from convert_encoder import fill_pattern  # noqa: E402

BATCH, SIDE = 2, 96


def fill(policy):
    """The pattern weights; the spatial softmax's coordinate buffer kept."""
    names = sorted(k for k in policy.state_dict() if not k.endswith("pos_grid"))
    fill_pattern(policy.state_dict(), names)
    return names


def stats(cameras, with_env):
    g = torch.Generator().manual_seed(3)
    s = {}
    for c, cam in enumerate(cameras):
        s[cam] = {
            "mean": (0.3 + 0.2 * c + 0.1 * torch.rand(3, 1, 1, generator=g)),
            "std": (0.15 + 0.1 * torch.rand(3, 1, 1, generator=g)),
        }
    s["observation.state"] = {"min": torch.tensor([12.0, 30.0]), "max": torch.tensor([490.0, 470.0])}
    if with_env:
        s["observation.environment_state"] = {
            "min": torch.tensor([-1.0, 5.0, 0.0]),
            "max": torch.tensor([1.0, 5.0, 6.2832]),
        }
    s["action"] = {"min": torch.tensor([8.0, 3.0]), "max": torch.tensor([500.0, 3.0])}
    return s


def write(out, cameras, separate, with_env):
    inputs = {cam: PolicyFeature(FeatureType.VISUAL, (3, SIDE, SIDE)) for cam in cameras}
    inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (2,))
    mapping = {
        "VISUAL": NormalizationMode.MEAN_STD,
        "STATE": NormalizationMode.MIN_MAX,
        "ACTION": NormalizationMode.MIN_MAX,
    }
    if with_env:
        inputs["observation.environment_state"] = PolicyFeature(FeatureType.ENV, (3,))
        mapping["ENV"] = NormalizationMode.MIN_MAX
    cfg = DiffusionConfig(
        input_features=inputs,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))},
        normalization_mapping=mapping,
        crop_shape=(84, 84),
        down_dims=(32, 64, 128),
        diffusion_step_embed_dim=32,
        use_separate_rgb_encoder_per_camera=separate,
        num_inference_steps=10,
        noise_scheduler_type="DDIM",
        device="cpu",
    )
    policy = DiffusionPolicy(cfg)
    names = fill(policy)
    policy.eval()
    pre, post = make_diffusion_pre_post_processors(cfg, stats(cameras, with_env))

    g = torch.Generator().manual_seed(7)
    raw = {cam: torch.randint(0, 256, (BATCH, 2, 3, SIDE, SIDE), generator=g).float() / 255.0 for cam in cameras}
    raw["observation.state"] = 12.0 + 478.0 * torch.rand(BATCH, 2, 2, generator=g)
    if with_env:
        env = torch.rand(BATCH, 2, 3, generator=g) * 2.0 - 1.0
        env[..., 1] = 5.0  # the constant dimension, at its one value
        env[..., 2] = (env[..., 2] + 1.0) * 3.1416
        raw["observation.environment_state"] = env
    batch = pre(dict(raw))
    batch["observation.images"] = torch.stack([batch[c] for c in cameras], dim=-4)
    noisy = torch.randn(BATCH, cfg.horizon, 2, generator=g)
    t = torch.tensor([3, 71])
    with torch.no_grad():
        cond = policy.diffusion._prepare_global_conditioning(batch)
        eps = policy.diffusion.unet(noisy, t, global_cond=cond)
    action_norm = torch.rand(BATCH, cfg.n_action_steps, 2, generator=g) * 2.0 - 1.0
    action_raw = post(action_norm.clone())

    out.mkdir(parents=True, exist_ok=True)
    policy.save_pretrained(out)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    with safe_open(out / "model.safetensors", "pt") as f:
        keys = {k: list(f.get_slice(k).get_shape()) for k in f.keys() if k in names}
    assert sorted(keys) == names, "the saved tensors are the filled ones"
    (out / "model.safetensors").unlink()
    (out / "model.keys.json").write_text(json.dumps(keys, indent=1, sort_keys=True) + "\n")
    io = {f"image_{c.rsplit('.', 1)[1]}": raw[c].contiguous() for c in cameras}
    io["state"] = raw["observation.state"].contiguous()
    if with_env:
        io["env"] = raw["observation.environment_state"].contiguous()
    io.update(
        noisy=noisy,
        timesteps=t.float(),
        global_cond=cond.contiguous(),
        eps=eps.contiguous(),
        action_norm=action_norm,
        action_raw=action_raw.contiguous(),
    )
    save_file(io, out / "io.safetensors")
    print(f"{out}: {len(names)} tensors, |eps| max {eps.abs().max():.3f}, cond {tuple(cond.shape)}")


def main():
    root = Path(sys.argv[1])
    write(root / "policy-pusht", ["observation.image"], separate=False, with_env=False)
    two = ["observation.images.top", "observation.images.side"]
    write(root / "policy-separate", two, separate=True, with_env=True)


if __name__ == "__main__":
    main()
