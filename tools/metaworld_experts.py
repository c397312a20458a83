"""Success of MetaWorld's shipped scripted experts through manirep's worker environment
(the same seeding, observation and success test as `manirep demos --task metaworld:<task>`),
without rendering.

    MUJOCO_GL=egl .venv-robosuite/bin/python tools/metaworld_experts.py --seeds 50 TASK ...
"""

import argparse
import json
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "crates", "bridge", "python"))

from manirep_worker.metaworld_env import MetaWorldEnv, task_names  # noqa: E402


def main():
    p = argparse.ArgumentParser()
    p.add_argument("tasks", nargs="*", help="task names without metaworld: (default: all 50)")
    p.add_argument("--seeds", type=int, default=50)
    a = p.parse_args()
    rows = []
    for name in a.tasks or task_names():
        env = MetaWorldEnv(f"metaworld:{name}", {})
        solved, lengths = 0, []
        for seed in range(a.seeds):
            env.reset(seed)
            for t in range(env.max_steps):
                _, _, success, done = env.step(env.expert_action(), False)
                if done:
                    break
            solved += success
            if success:
                lengths.append(t + 1)
        env.close()
        lengths.sort()
        row = dict(task=name, seeds=a.seeds, solved=solved,
                   median_steps=lengths[len(lengths) // 2] if lengths else None)
        rows.append(row)
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
