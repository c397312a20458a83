"""Compare the training-loss curves of two manirep runs step by step (e.g. f32 vs bf16
convolutions on the same seed and config, which see identical batches and noise).

    python3 tools/compare_loss_curves.py runs/f32 runs/bf16

Prints, for the rows both runs logged, the loss of each, their difference, and a summary:
mean loss over the first and last quarter of the rows and the largest relative difference.
"""
import json
import sys
from pathlib import Path


def rows(run):
    out = {}
    for line in (Path(run) / "metrics.jsonl").read_text().splitlines():
        r = json.loads(line)
        if "loss" in r and "step" in r:
            out[r["step"]] = r["loss"]
    return out


def main():
    a_dir, b_dir = sys.argv[1], sys.argv[2]
    a, b = rows(a_dir), rows(b_dir)
    steps = sorted(set(a) & set(b))
    if not steps:
        sys.exit("no common logged steps")
    print(f"| step | {Path(a_dir).name} | {Path(b_dir).name} | difference |")
    print("|---|---|---|---|")
    for s in steps:
        print(f"| {s} | {a[s]:.4f} | {b[s]:.4f} | {b[s] - a[s]:+.4f} |")
    q = max(1, len(steps) // 4)
    mean = lambda d, ss: sum(d[s] for s in ss) / len(ss)
    worst = max(abs(b[s] - a[s]) / max(abs(a[s]), 1e-12) for s in steps)
    print()
    print(f"first quarter mean: {mean(a, steps[:q]):.4f} vs {mean(b, steps[:q]):.4f}; "
          f"last quarter mean: {mean(a, steps[-q:]):.4f} vs {mean(b, steps[-q:]):.4f}; "
          f"largest relative difference {worst:.2%} over {len(steps)} rows")


if __name__ == "__main__":
    main()
