#!/usr/bin/env python3
"""Record reference PushT trajectories from gym-pusht (pymunk / Chipmunk 2D) for manirep's
physics to be held against.

Each case resets gym-pusht to a state, then applies a sequence of agent targets and records,
after the reset and after every step, the agent's position and velocity, the block's pose
(body origin and angle), the coverage and the contact count that gym-pusht reports. Three
kinds of case, every one drawn from its own seeded NumPy generator:

* ``push`` (seeded reset, ``reset(seed=s)``): most targets lie near the block's centre of
  gravity, so the agent drives into it again and again from changing sides; one in five is
  uniform in the arena, so that contacts start and end.
* ``wall``: the block placed next to a wall and the agent on its far side, targets past the
  wall through the block, so that the agent pins the block against the wall (the case where
  Chipmunk lets the block pass through).
* ``sweep``: seeded reset, then straight strokes: the agent is sent to a point behind the
  block and then through it along the line to the goal, the way a scripted expert pushes.
* ``expert`` (with ``--expert-store``): whole demonstrations of manirep's scripted expert,
  replayed: each episode's scenario seed is found by matching its first recorded state with
  gym-pusht's seeded resets over the store's seed range, and its recorded actions are applied
  (``pip install "zarr>=3"`` in the venv for this).

Usage (the venv of tools/bench_gym_pusht.py):

    manirep demos --task pusht --episodes 4 --seed 0 --out /tmp/expert4.zarr
    .venv-pusht/bin/python tools/record_gym_pusht.py --expert-store /tmp/expert4.zarr \
        --out crates/sim/tests/fixtures/gym_pusht_trajectories.json

The file holds the package versions, the command, and per case its kind, seed, the state
given to reset, the targets, and the per-step records. Targets are rounded to 1/64 px, so that
they are exact in f32 as well as in f64.
"""

import argparse
import importlib.metadata as md
import json
import os
import sys

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import gymnasium as gym  # noqa: E402
import gym_pusht  # noqa: E402,F401  (registers the environment)
import numpy as np  # noqa: E402

ENV_ID = "gym_pusht/PushT-v0"


def snap(v):
    """Round to 1/64 px inside the arena: exact in f32 and f64 alike."""
    return [float(np.round(np.clip(x, 0.0, 512.0) * 64.0) / 64.0) for x in v]


def record(env):
    u = env.unwrapped
    return {
        "agent": [float(u.agent.position.x), float(u.agent.position.y)],
        "agent_vel": [float(u.agent.velocity.x), float(u.agent.velocity.y)],
        "block": [float(u.block.position.x), float(u.block.position.y), float(u.block.angle)],
        "coverage": float(u._get_coverage()),
        "n_contacts": int(u._get_info()["n_contacts"]),
    }


def block_cog(env):
    b = env.unwrapped.block
    p = b.local_to_world(b.center_of_gravity)
    return np.array([p.x, p.y])


def push_targets(env, rng, steps):
    for _ in range(steps):
        if rng.random() < 0.2:
            yield snap(rng.uniform(0.0, 512.0, 2))
        else:
            yield snap(block_cog(env) + rng.normal(0.0, 35.0, 2))


def sweep_targets(env, rng, steps):
    goal = np.array([256.0, 256.0])
    done = 0
    while done < steps:
        cog = block_cog(env)
        d = goal - cog
        d = d / max(np.linalg.norm(d), 1e-9)
        side = rng.normal(0.0, 12.0) * np.array([-d[1], d[0]])
        behind = cog - d * rng.uniform(70.0, 110.0) + side
        for t in [behind] * 3 + [cog + d * rng.uniform(40.0, 90.0) + side] * 4:
            if done == steps:
                return
            done += 1
            yield snap(t)


def wall_case(rng):
    """A reset state with the block next to a wall and the agent beyond it, and the push
    direction (a target far past the wall, through the block)."""
    wall = rng.integers(4)
    along = rng.uniform(150.0, 360.0)
    gap = rng.uniform(50.0, 70.0)  # block origin from the wall's inner face
    angle = rng.uniform(-np.pi, np.pi)
    depth = gap + rng.uniform(80.0, 110.0)
    if wall == 0:  # x = 5
        block, agent, target = [7 + gap, along], [7 + depth, along], [-200.0, along]
    elif wall == 1:  # y = 5
        block, agent, target = [along, 7 + gap], [along, 7 + depth], [along, -200.0]
    elif wall == 2:  # x = 506
        block, agent, target = [504 - gap, along], [504 - depth, along], [712.0, along]
    else:  # y = 506
        block, agent, target = [along, 504 - gap], [along, 504 - depth], [along, 712.0]
    return [*agent, *block, angle], np.array(target)


def run_case(env, kind, seed, steps):
    rng = np.random.default_rng([seed, {"push": 0, "wall": 1, "sweep": 2}[kind]])
    if kind == "wall":
        state, far = wall_case(rng)
        env.reset(seed=seed, options={"reset_to_state": state})
        targets = (snap(far + rng.normal(0.0, 6.0, 2)) for _ in range(steps))
    else:
        env.reset(seed=seed)
        state = None
        targets = (push_targets if kind == "push" else sweep_targets)(env, rng, steps)
    case = {"kind": kind, "seed": seed, "reset_to_state": state, "targets": [], "steps": []}
    case["reset"] = record(env)
    for t in targets:
        env.step(np.array(t))
        case["targets"].append(t)
        case["steps"].append(record(env))
    return case


def expert_cases(env, store_path):
    import zarr

    store = zarr.open(store_path, mode="r")
    ends = list(store["meta/episode_ends"][:])
    states, actions = store["data/state"][:], store["data/action"][:]
    first, last = int(store.attrs["seed"]), int(store.attrs["next_seed"])
    cases, start = [], 0
    for end in ends:
        s0 = states[start]
        seed = next(
            s for s in range(first, last)
            if np.allclose(gym_reset_state(env, s), s0, atol=1e-3)
        )
        env.reset(seed=seed)
        case = {"kind": "expert", "seed": seed, "reset_to_state": None, "targets": [], "steps": []}
        case["reset"] = record(env)
        for a in actions[start:end]:
            t = [float(x) for x in a]  # f32 values, exact in f64
            env.step(np.array(t))
            case["targets"].append(t)
            case["steps"].append(record(env))
        cases.append(case)
        start = end
    return cases


def gym_reset_state(env, seed):
    env.reset(seed=seed)
    u = env.unwrapped
    angle = float(u.block.angle) % (2 * np.pi)
    return np.array([u.agent.position.x, u.agent.position.y, u.block.position.x,
                     u.block.position.y, angle], dtype=np.float32)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--push", type=int, default=40, help="push cases (seeds 7000..)")
    ap.add_argument("--wall", type=int, default=12, help="wall cases (seeds 8000..)")
    ap.add_argument("--sweep", type=int, default=12, help="sweep cases (seeds 9000..)")
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--expert-store", default=None,
                    help="a manirep PushT demonstration store whose episodes to replay")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    env = gym.make(ENV_ID, obs_type="state")
    cases = []
    for kind, n, first in [("push", a.push, 7000), ("wall", a.wall, 8000), ("sweep", a.sweep, 9000)]:
        for i in range(n):
            cases.append(run_case(env, kind, first + i, a.steps))
    if a.expert_store:
        cases += expert_cases(env, a.expert_store)
    versions = {p: md.version(p) for p in ["gym-pusht", "pymunk", "gymnasium", "numpy"]}
    out = {
        "env": ENV_ID,
        "versions": versions,
        "python": sys.version.split()[0],
        "command": " ".join(["python", "tools/record_gym_pusht.py", *sys.argv[1:]]),
        "cases": cases,
    }
    with open(a.out, "w") as f:
        json.dump(out, f, separators=(",", ":"))
        f.write("\n")
    contact = sum(s["n_contacts"] > 0 for c in cases for s in c["steps"])
    total = sum(len(c["steps"]) for c in cases)
    print(f"{len(cases)} cases, {total} steps, {contact} with contacts -> {a.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
