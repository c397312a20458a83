#!/usr/bin/env python3
"""Training parity, manirep against PyTorch: the same configuration trained by `manirep train`
and by tools/train_torch.py for several seeds at several budgets, every final EMA checkpoint
scored by the same manirep code (`manirep policy validate`: validation loss and open-loop
action error; `manirep eval`: the same scenarios), into one JSON file and a plot.

For seed s the PyTorch run takes manirep's seed-s run as its template, so both sides train on
the same episodes with the same normalisers. Runs already finished in --work are reused.

--sides picks the PyTorch runs beside manirep's: `pytorch` draws its own initial weights,
windows, crops, noise and diffusion steps; `pytorch-replay` trains on manirep's draws
(`manirep policy draws`) from its own initial weights; `pytorch-lockstep` on manirep's draws
from manirep's initial weights (`manirep train --checkpoint-initial`), so that it differs from
manirep's run in its arithmetic alone; `pytorch-numpy` draws them from numpy's generator (a
third random stream of the same distributions) from its own initial weights.

Without --steps every budget is a run of its own (its cosine schedule ends at the budget); with
--steps N one run of N steps per seed and side is scored at each budget's checkpoint (every
budget must divide N, and the checkpoints are written every gcd of the budgets).

Usage:
    .venv-tools/bin/python tools/parity.py --manirep target/release/manirep --store STORE \\
        --config pusht-baseline --set train.optim.lr=1e-3 --seeds 0 1 2 --budgets 500 2000 \\
        --episodes 50 --work /tmp/parity --out docs/bench/parity.json
    .venv-tools/bin/python tools/parity.py --manirep target/release/manirep --store STORE \
        --config pickplace-baseline --task pickplace:48 --steps 3000 --budgets 1500 3000 ...
"""

import argparse
import json
import math
import os
import statistics
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


def run(cmd, env=None):
    print("+", " ".join(cmd), flush=True)
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env)
    return out.stdout


def one_thread():
    env = dict(os.environ)
    env.update(RAYON_NUM_THREADS="1", OMP_NUM_THREADS="1")
    return env


def schedule(a, budget):
    """(run length, checkpoint interval, run name suffix) of the run that holds `budget`."""
    if a.steps is None:
        return budget, budget, f"{budget}"
    return a.steps, math.gcd(*a.budgets), f"of{a.steps}"


def manirep_train(a, out, steps, seed, every, *extra):
    sets = sum((["--set", s] for s in a.set), [])
    run([a.manirep, "train", "--config", a.config, "--store", a.store, "--out", out, "--quiet",
         "--set", f"train.steps={steps}", "--set", f"train.seed={seed}",
         "--set", f"train.checkpoint_every={every}", *sets, *extra]
        + (["--resume"] if os.path.exists(out) else []), env=one_thread())


def initial_weights(a, seed):
    """The sidecar of manirep's initial weights for `seed` (one step's run: the weights depend
    on the seed and the network alone)."""
    out = os.path.join(a.work, f"init-s{seed}")
    side = os.path.join(out, "checkpoints/step_00000000.json")
    if not os.path.exists(side):
        manirep_train(a, out, 1, seed, 1, "--checkpoint-initial")
    return side


def train_pair(a, seed, budget):
    """Every side's run of one (seed, budget); returns their run directories by side."""
    steps, every, name = schedule(a, budget)
    mine = os.path.join(a.work, f"manirep-s{seed}-{name}")
    final = f"checkpoints/step_{steps:08d}.json"
    if not os.path.exists(os.path.join(mine, final)):
        manirep_train(a, mine, steps, seed, every)
    dirs = {"manirep": mine}
    for side in a.sides:
        torch_dir = os.path.join(a.work, f"{side}-s{seed}-{name}")
        dirs[side] = torch_dir
        if os.path.exists(os.path.join(torch_dir, final)):
            continue
        extra = ["--numpy-draws"] if side == "pytorch-numpy" else []
        if side in ("pytorch-replay", "pytorch-lockstep"):
            draws = os.path.join(a.work, f"draws-s{seed}-{name}.safetensors")
            if not os.path.exists(draws):
                run([a.manirep, "policy", "draws", os.path.join(mine, final), "--out", draws])
            extra += ["--replay", draws]
        if side == "pytorch-lockstep":
            extra += ["--init", initial_weights(a, seed)]
        run([sys.executable, os.path.join(HERE, "train_torch.py"), "--template", os.path.join(mine, final),
             "--store", a.store, "--steps", str(steps), "--seed", str(seed), "--out", torch_dir,
             "--checkpoint-every", str(every), "--threads", "1", *extra])
    return dirs


def score(a, run_dir, budget):
    ckpt = os.path.join(run_dir, f"checkpoints/step_{budget:08d}.json")
    val = json.loads(run([a.manirep, "policy", "validate", ckpt]))
    ev = os.path.join(run_dir, f"eval-{budget}")
    results = os.path.join(ev, "results.jsonl")
    if not os.path.exists(results) or sum(1 for _ in open(results)) != a.episodes:
        run([a.manirep, "eval", "--checkpoint", ckpt, "--task", a.task, "--episodes", str(a.episodes),
             "--threads", str(a.eval_threads), "--out", ev])
    episodes = [json.loads(l) for l in open(results)]
    rows = [json.loads(l) for l in open(os.path.join(run_dir, "metrics.jsonl"))]
    rows = [r for r in rows if r["step"] <= budget]
    last = rows[-max(1, len(rows) // 10):]
    return {
        "train_loss_last10pct": statistics.mean(r["loss_mean"] for r in last),
        "train_curve": [[r["step"], r["loss_mean"]] for r in rows],
        "val_loss": val["loss"],
        "val_action_mse": val["action_mse"],
        "success": statistics.mean(float(e["success"]) for e in episodes),
        "mean_max_reward": statistics.mean(e["max_reward"] for e in episodes),
        "max_rewards": [e["max_reward"] for e in episodes],
        "median_step_ms": statistics.median(r["step_ms"] for r in rows),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--manirep", required=True)
    ap.add_argument("--store", required=True)
    ap.add_argument("--config", default="pusht-baseline")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--task", default="pusht:48")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--budgets", type=int, nargs="+", default=[500, 2000])
    ap.add_argument("--steps", type=int, help="one run of this length per seed, scored at every budget")
    ap.add_argument("--sides", nargs="+", default=["pytorch"],
                    choices=["pytorch", "pytorch-replay", "pytorch-lockstep", "pytorch-numpy"])
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--eval-threads", type=int, default=1)
    ap.add_argument("--work", required=True)
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    if a.steps is not None and any(a.steps % b for b in a.budgets):
        sys.exit(f"--steps {a.steps}: every budget must divide it (budgets {a.budgets})")
    os.makedirs(a.work, exist_ok=True)
    results = []
    for budget in a.budgets:
        for seed in a.seeds:
            dirs = train_pair(a, seed, budget)
            for side, d in dirs.items():
                r = score(a, d, budget)
                r.update(side=side, seed=seed, budget=budget)
                results.append(r)
                json.dump({"config": a.config, "set": a.set, "store": a.store, "task": a.task,
                           "steps": a.steps, "episodes": a.episodes, "results": results}, open(a.out, "w"), indent=1)
    for budget in a.budgets:
        for side in ("manirep", *a.sides):
            rs = [r for r in results if r["budget"] == budget and r["side"] == side]
            fmt = lambda k: " ".join(f"{r[k]:.4f}" for r in rs)  # noqa: E731
            print(f"{budget:6d} {side:8s} train {fmt('train_loss_last10pct')} | val {fmt('val_loss')} "
                  f"| action {fmt('val_action_mse')} | reward {fmt('mean_max_reward')}")


if __name__ == "__main__":
    main()
