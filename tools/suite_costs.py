"""Step and render cost of a suite's task in manirep's worker environment (`metaworld:<task>`,
`fetch:<task>`): milliseconds per step without rendering and with one view rendered at each
size (median of rounds), in-process; `--with-reflections` also times MuJoCo's reflections and
skybox (off in the worker) on the same environment.

    MUJOCO_GL=egl .venv-robosuite/bin/python tools/suite_costs.py TASK ... --sizes 84 224 --camera VIEW
"""

import argparse
import json
import os
import statistics
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "crates", "bridge", "python"))

import mujoco  # noqa: E402

from manirep_worker.server import _make  # noqa: E402


def per_step(env, render, steps):
    env.reset(0)
    t = time.perf_counter()
    for _ in range(steps):
        env.step(env.expert_action(), render)
    return (time.perf_counter() - t) * 1e3 / steps


def main():
    p = argparse.ArgumentParser()
    p.add_argument("tasks", nargs="+", help="full task names without views or size (metaworld:button-press)")
    p.add_argument("--sizes", type=int, nargs="+", default=[84, 224])
    p.add_argument("--camera", default="corner2")
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--with-reflections", action="store_true",
                   help="also time each size with MuJoCo's reflections and skybox on")
    a = p.parse_args()
    for name in a.tasks:
        row = dict(task=name, camera=a.camera)
        for size in a.sizes:
            env = _make(f"{name}:{a.camera}:{size}", {})
            if size == a.sizes[0]:
                row["no_render_ms"] = statistics.median(per_step(env, False, a.steps) for _ in range(a.rounds))
            row[f"render_{size}_ms"] = statistics.median(per_step(env, True, a.steps) for _ in range(a.rounds))
            if a.with_reflections:
                # MuJoCo's defaults, which the worker turns off, measured beside them.
                flags = env.views.renderer.scene.flags
                for f in (mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_SKYBOX):
                    flags[f] = 1
                row[f"render_{size}_ms_with_reflections_and_skybox"] = statistics.median(
                    per_step(env, True, a.steps) for _ in range(a.rounds))
            env.close()
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
