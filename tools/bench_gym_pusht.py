#!/usr/bin/env python3
"""Throughput of the reference PushT environment (PyPI ``gym-pusht``, pymunk + pygame).

This gives the baseline for manirep's native Rust PushT. It measures environment steps
per second on this machine for:

* ``pixels_single``: ``gym.make("gym_pusht/PushT-v0", obs_type="pixels_agent_pos",
  observation_width=96, observation_height=96)`` in one process. Each step runs
  10 physics substeps, computes the shapely coverage, draws the 512x512 pygame
  canvas and resizes it to 96x96 with cv2;
* ``state_single``: the same env with ``obs_type="state"`` (no rendering), so the
  physics + coverage cost is visible on its own;
* ``pixels_parallel``: ``--procs`` processes, each with its own pixels env, started
  together behind a barrier. It reports the aggregate steps/s: all steps divided by
  (last end - first start).

Every run calls ``reset(seed=...)``, then draws uniformly random actions in [0, 512]^2
from a seeded numpy ``default_rng``. It resets (unseeded, so the env RNG continues)
when an episode is terminated or truncated (300 steps). Those resets happen inside the
timed region. ``--warmup`` untimed steps come first. The whole set is repeated ``--repeats``
times and the median of each measurement is reported (each result also lists the per-repeat values and
``cpu_s_per_step``, the process CPU time per step).

Usage:
    python3 -m venv .venv-pusht
    .venv-pusht/bin/pip install gym-pusht
    .venv-pusht/bin/python tools/bench_gym_pusht.py --steps 3000 --procs 2 --repeats 3 \
        --out docs/bench/gym_pusht.json

Other load on the machine (a cargo build) lowers the numbers. ``loadavg_start`` /
``loadavg_end`` are recorded so that a busy run can be recognised.
"""

import argparse
import importlib.metadata as md
import json
import multiprocessing as mp
import os
import platform
import statistics
import sys
import time

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

ENV_ID = "gym_pusht/PushT-v0"
OBS_W = OBS_H = 96


def make_env(obs_type):
    import gymnasium as gym
    import gym_pusht  # noqa: F401  (registers the env id)

    kwargs = dict(obs_type=obs_type)
    if obs_type.startswith("pixels"):
        kwargs.update(observation_width=OBS_W, observation_height=OBS_H)
    return gym.make(ENV_ID, **kwargs)


def run_env(obs_type, steps, warmup, seed):
    """Step one env; returns (t_start, t_end, cpu_s, episodes) for the timed part."""
    import numpy as np

    env = make_env(obs_type)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)

    def go(n):
        episodes = 0
        for _ in range(n):
            action = rng.uniform(0.0, 512.0, size=2)
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
                episodes += 1
        return episodes

    go(warmup)
    c0 = time.process_time()
    t0 = time.perf_counter()
    episodes = go(steps)
    t1 = time.perf_counter()
    c1 = time.process_time()
    env.close()
    return t0, t1, c1 - c0, episodes


def _worker(obs_type, steps, warmup, seed, barrier, queue):
    import numpy as np

    env = make_env(obs_type)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    for _ in range(warmup):
        _, _, te, tr, _ = env.step(rng.uniform(0.0, 512.0, size=2))
        if te or tr:
            env.reset()
    barrier.wait()
    c0 = time.process_time()
    t0 = time.time()  # wall clock comparable across processes
    for _ in range(steps):
        _, _, te, tr, _ = env.step(rng.uniform(0.0, 512.0, size=2))
        if te or tr:
            env.reset()
    t1 = time.time()
    c1 = time.process_time()
    env.close()
    queue.put((t0, t1, c1 - c0))


def run_parallel(obs_type, procs, steps, warmup, seed):
    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(procs)
    queue = ctx.Queue()
    ps = [
        ctx.Process(target=_worker, args=(obs_type, steps, warmup, seed + 1000 * i, barrier, queue))
        for i in range(procs)
    ]
    for p in ps:
        p.start()
    results = [queue.get() for _ in ps]
    for p in ps:
        p.join()
        if p.exitcode != 0:
            raise RuntimeError(f"worker exited with {p.exitcode}")
    start = min(r[0] for r in results)
    end = max(r[1] for r in results)
    cpu = sum(r[2] for r in results)
    return procs * steps / (end - start), cpu / (procs * steps)


def cpu_model():
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def cv2_threads():
    import cv2

    return cv2.getNumThreads()


def version(pkg):
    try:
        return md.version(pkg)
    except md.PackageNotFoundError:
        return None


def summarise(values, cpus):
    return {
        "steps_per_s_median": statistics.median(values),
        "steps_per_s_all": values,
        "cpu_s_per_step_median": statistics.median(cpus),
    }


def main():
    ap = argparse.ArgumentParser(description="steps/s of the reference gym-pusht PushT env")
    ap.add_argument("--steps", type=int, default=3000, help="timed steps per run (per process)")
    ap.add_argument("--warmup", type=int, default=50, help="untimed steps before each run")
    ap.add_argument("--procs", type=int, default=2, help="processes for the parallel measurement")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="docs/bench/gym_pusht.json", help="write the JSON here (also printed)")
    args = ap.parse_args()

    result = {
        "bench": "gym_pusht",
        "env_id": ENV_ID,
        "observation_size": [OBS_H, OBS_W],
        "steps": args.steps,
        "warmup": args.warmup,
        "procs": args.procs,
        "repeats": args.repeats,
        "seed": args.seed,
        "python": platform.python_version(),
        "gym_pusht": version("gym-pusht"),
        "gymnasium": version("gymnasium"),
        "pymunk": version("pymunk"),
        "pygame": version("pygame"),
        "opencv": version("opencv-python") or version("opencv-python-headless"),
        "shapely": version("shapely"),
        "numpy": version("numpy"),
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "cv2_threads": cv2_threads(),
        "command": " ".join([os.path.basename(sys.executable)] + sys.argv),
        "loadavg_start": os.getloadavg()[0],
    }

    px, px_cpu, st, st_cpu, par, par_cpu = [], [], [], [], [], []
    for r in range(args.repeats):
        seed = args.seed + r
        t0, t1, cpu, _ = run_env("pixels_agent_pos", args.steps, args.warmup, seed)
        px.append(args.steps / (t1 - t0))
        px_cpu.append(cpu / args.steps)
        t0, t1, cpu, _ = run_env("state", args.steps, args.warmup, seed)
        st.append(args.steps / (t1 - t0))
        st_cpu.append(cpu / args.steps)
        sps, cps = run_parallel("pixels_agent_pos", args.procs, args.steps, args.warmup, seed)
        par.append(sps)
        par_cpu.append(cps)
        print(
            f"repeat {r + 1}/{args.repeats}: pixels {px[-1]:.1f}/s  state {st[-1]:.1f}/s  "
            f"pixels x{args.procs} {par[-1]:.1f}/s",
            file=sys.stderr,
        )

    result["pixels_single"] = summarise(px, px_cpu)
    result["state_single"] = summarise(st, st_cpu)
    result["pixels_parallel"] = summarise(par, par_cpu)
    result["render_ms_per_step_median"] = 1000.0 * (
        1.0 / result["pixels_single"]["steps_per_s_median"] - 1.0 / result["state_single"]["steps_per_s_median"]
    )
    result["loadavg_end"] = os.getloadavg()[0]

    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
        with open(args.out, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
