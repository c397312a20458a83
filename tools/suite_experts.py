"""Success of a suite's experts through manirep's worker environment (the same seeding,
observation and success test as `manirep demos --task <task>`), without rendering, in-process.
Without task names: every MetaWorld task.

    MUJOCO_GL=egl .venv-robosuite/bin/python tools/suite_experts.py --seeds 50 [metaworld:button-press fetch:push ...]
"""

import argparse
import json
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "crates", "bridge", "python"))

from manirep_worker.metaworld_env import task_names  # noqa: E402
from manirep_worker.server import _make  # noqa: E402


def main():
    p = argparse.ArgumentParser()
    p.add_argument("tasks", nargs="*", help="full task names (default: the 50 MetaWorld tasks)")
    p.add_argument("--seeds", type=int, default=50)
    a = p.parse_args()
    rows = []
    for name in a.tasks or [f"metaworld:{t}" for t in task_names()]:
        env = _make(name, {})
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
