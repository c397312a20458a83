#!/usr/bin/env python3
"""Learning curves of training runs: every checkpoint of a run scored by manirep (the held-out
signals of `manirep policy validate`, and success and mean max reward of `manirep eval` on the
same scenarios), against training steps and training wall time, with 95 % bootstrap intervals
over scenarios; and the plots of docs/LEARNING.md.

    # score every checkpoint of each run (reuses evaluations already done), then plot
    .venv-tools/bin/python tools/learning_curve.py score --manirep target/release/manirep \\
        --task pusht:48 --episodes 50 RUN [RUN ...]
    .venv-tools/bin/python tools/learning_curve.py plot --out docs/img/learning/recipes \\
        --label "cpu-small, lr 1e-3" --label "top camera only" RUN_A RUN_B
    .venv-tools/bin/python tools/learning_curve.py parity --out docs/img/learning/parity PARITY.json
    .venv-tools/bin/python tools/learning_curve.py table --label "cpu-small, lr 1e-3" RUN
    .venv-tools/bin/python tools/learning_curve.py table --parity PARITY.json

`score` writes RUN/curve.json: one entry per checkpoint (step, training seconds to it from the
run's metrics, validation loss, action error, success, mean max reward, intervals).
"""

import argparse
import json
import os
import random
import statistics
import subprocess


def bootstrap(values, resamples=2000, seed=0):
    rng = random.Random(seed)
    n = len(values)
    means = sorted(sum(rng.choice(values) for _ in range(n)) / n for _ in range(resamples))
    return means[int(0.025 * resamples)], means[int(0.975 * resamples) - 1]


def train_seconds(run):
    """Cumulative training wall time (s) at each logged step, from metrics.jsonl."""
    out, total, last = {}, 0.0, 0
    for line in open(os.path.join(run, "metrics.jsonl")):
        r = json.loads(line)
        total += r["step_ms"] * (r["step"] - last) / 1e3
        last = r["step"]
        out[r["step"]] = total
    return out


def score(a):
    for run in a.runs:
        ckpts = sorted(f for f in os.listdir(os.path.join(run, "checkpoints"))
                       if f.startswith("step_") and f.endswith(".json"))
        secs = train_seconds(run)
        curve = []
        for c in ckpts:
            step = int(c[5:13])
            if step == 0:
                continue
            side = os.path.join(run, "checkpoints", c)
            val = json.loads(subprocess.run([a.manirep, "policy", "validate", side], check=True,
                                            capture_output=True, text=True).stdout)
            ev = os.path.join(run, f"eval-{step:08d}")
            res = os.path.join(ev, "results.jsonl")
            if not os.path.exists(res) or sum(1 for _ in open(res)) != a.episodes:
                subprocess.run([a.manirep, "eval", "--checkpoint", side, "--task", a.task,
                                "--episodes", str(a.episodes), "--threads", str(a.threads),
                                "--out", ev], check=True, capture_output=True)
            eps = [json.loads(l) for l in open(res)]
            reward = [e["max_reward"] for e in eps]
            success = [float(e["success"]) for e in eps]
            curve.append(dict(
                step=step, train_seconds=secs.get(step), val_loss=val["loss"],
                val_action_mse=val["action_mse"], episodes=len(eps),
                mean_max_reward=statistics.mean(reward), reward_interval=bootstrap(reward),
                success=statistics.mean(success), success_interval=bootstrap(success, seed=1),
            ))
            print(f"{run} step {step}: reward {curve[-1]['mean_max_reward']:.3f} "
                  f"success {curve[-1]['success']:.2f} val {val['loss']:.4f} action {val['action_mse']:.4f}",
                  flush=True)
        json.dump(curve, open(os.path.join(run, "curve.json"), "w"), indent=1)


def plot(a):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 8))
    for label, run in zip(a.label, a.runs):
        c = json.load(open(os.path.join(run, "curve.json")))
        steps = [r["step"] for r in c]
        hours = [(r["train_seconds"] or 0) / 3600 for r in c]
        rew = [r["mean_max_reward"] for r in c]
        err = [[r["mean_max_reward"] - r["reward_interval"][0] for r in c],
               [r["reward_interval"][1] - r["mean_max_reward"] for r in c]]
        suc = [r["success"] for r in c]
        axes[0][0].errorbar(steps, rew, yerr=err, marker="o", capsize=3, label=label)
        axes[0][1].errorbar(hours, rew, yerr=err, marker="o", capsize=3, label=label)
        axes[1][0].plot(steps, suc, marker="o", label=label)
        axes[1][1].plot(steps, [r["val_action_mse"] for r in c], marker="o", label=f"{label}: action error")
        axes[1][1].plot(steps, [r["val_loss"] for r in c], marker="x", linestyle="--", label=f"{label}: validation loss")
    titles = [("training step", "mean max reward (95 % CI)"), ("training hours (1 core)", "mean max reward"),
              ("training step", "success rate"), ("training step", "held-out signal (lower is better)")]
    for ax, (x, y) in zip(sum(axes.tolist(), []), titles):
        ax.set(xlabel=x, ylabel=y)
    save(fig, sum(axes.tolist(), []), a.out)


def save(fig, axes, out):
    """Grid and legend on every axis; `out`.png and `out`.svg."""
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    for ext in ("png", "svg"):
        fig.savefig(f"{out}.{ext}", dpi=110)


def sides_of(res):
    """The sides of parity results, in the order they first appear (manirep first)."""
    return list(dict.fromkeys(r["side"] for r in res))


def parity(a):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = json.load(open(a.json))
    res = d["results"]
    budgets = sorted({r["budget"] for r in res})
    fig, axes = plt.subplots(1, 5, figsize=(20, 4))
    sides = sides_of(res)
    colours = dict(zip(sides, ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")))
    for k, side in enumerate(sides):
        for r in (r for r in res if r["side"] == side and r["budget"] == max(budgets)):
            xs, ys = zip(*r["train_curve"])
            axes[0].plot(xs, ys, color=colours[side], alpha=0.6,
                         label=f"{side}" if r["seed"] == min(x["seed"] for x in res) else None)
        for i, key in enumerate(("val_loss", "val_action_mse", "mean_max_reward", "success"), start=1):
            for j, b in enumerate(budgets):
                ys = [r[key] for r in res if r["side"] == side and r["budget"] == b]
                off = 0.2 * (k - (len(sides) - 1) / 2) / max(1, len(sides) - 1)
                axes[i].scatter([j + off] * len(ys), ys, color=colours[side],
                                label=side if j == 0 else None)
    axes[0].set(xlabel="training step", ylabel="training loss (mean per logged window)",
                title=f"training loss, {max(budgets)}-step runs", yscale="log")
    n = d.get("episodes", 50)
    for ax, t in zip(axes[1:], ("validation loss", "open-loop action error",
                                f"mean max reward ({n} scenarios)", f"success ({n} scenarios)")):
        ax.set(xticks=range(len(budgets)), xticklabels=[f"{b} steps" for b in budgets], title=t)
    save(fig, axes, a.out)


def table(a):
    """Markdown tables: each run's curve, or the parity results per budget and side."""
    if a.parity:
        res = json.load(open(a.parity))["results"]
        print("| budget | side | seeds | training loss (last 10 %) | validation loss | action error | mean max reward | success |")
        print("|---|---|---|---|---|---|---|---|")
        for b in sorted({r["budget"] for r in res}):
            for side in sides_of(res):
                rs = sorted((r for r in res if r["budget"] == b and r["side"] == side), key=lambda r: r["seed"])
                col = lambda k, f: ", ".join(format(r[k], f) for r in rs)  # noqa: E731
                mean = lambda k: statistics.mean(r[k] for r in rs)  # noqa: E731
                print(f"| {b} | {side} | {len(rs)} | {col('train_loss_last10pct', '.4f')} | "
                      f"{col('val_loss', '.4f')} | {col('val_action_mse', '.4f')} | "
                      f"{col('mean_max_reward', '.3f')} (mean {mean('mean_max_reward'):.3f}) | "
                      f"{col('success', '.2f')} (mean {mean('success'):.3f}) |")
        return
    for label, run in zip(a.label, a.runs):
        c = json.load(open(os.path.join(run, "curve.json")))
        print(f"\n{label} (`{run}`)\n")
        print("| step | training time (h, 1 core) | validation loss | action error | mean max reward (95 % CI) | success (95 % CI) |")
        print("|---|---|---|---|---|---|")
        for r in c:
            lo, hi = r["reward_interval"]
            slo, shi = r["success_interval"]
            hours = (r["train_seconds"] or 0) / 3600
            print(f"| {r['step']} | {hours:.2f} | {r['val_loss']:.4f} | {r['val_action_mse']:.4f} | "
                  f"{r['mean_max_reward']:.3f} [{lo:.3f}, {hi:.3f}] | {r['success']:.2f} [{slo:.2f}, {shi:.2f}] |")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("score")
    s.add_argument("--manirep", required=True)
    s.add_argument("--task", default="pusht:48")
    s.add_argument("--episodes", type=int, default=50)
    s.add_argument("--threads", type=int, default=1)
    s.add_argument("runs", nargs="+")
    p = sub.add_parser("plot")
    p.add_argument("--out", required=True)
    p.add_argument("--label", action="append", required=True)
    p.add_argument("runs", nargs="+")
    q = sub.add_parser("parity")
    q.add_argument("--out", required=True)
    q.add_argument("json")
    t = sub.add_parser("table")
    t.add_argument("--parity", help="parity JSON (tools/parity.py) instead of runs")
    t.add_argument("--label", action="append", default=[])
    t.add_argument("runs", nargs="*")
    a = ap.parse_args()
    if a.cmd in ("plot", "table") and len(a.label) != len(a.runs):
        ap.error("one --label per run")
    {"score": score, "plot": plot, "parity": parity, "table": table}[a.cmd](a)


if __name__ == "__main__":
    main()
