"""Run manirep's and PyTorch's benchmarks of the same Diffusion Policy model in one session on
one machine, one after the other, and print a Markdown table with the ratios.

    .venv-tools/bin/python tools/bench_compare.py --presets cpu-small paper --repeats 5 \
        --manirep target/release/manirep --out docs/bench

Each measurement is the median of `--repeats` timed runs after one warm-up. PyTorch's OpenMP
threads busy-wait, so run this on an otherwise quiet machine; `loadavg` is recorded.
"""
import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def run_json(cmd):
    print("+", " ".join(cmd), file=sys.stderr, flush=True)
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    start = out.index("{")
    return json.loads(out[start:])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--presets", nargs="+", default=["cpu-small", "paper"])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--manirep", default="target/release/manirep")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="docs/bench")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for preset in a.presets:
        reps = a.repeats if preset != "paper" else max(2, a.repeats // 2)
        torch_res = run_json([sys.executable, str(HERE / "bench_torch.py"), "--preset", preset,
                              "--threads", str(a.threads), "--repeats", str(reps),
                              "--out", str(out / f"torch_{preset}.json")])
        ours_train = run_json([a.manirep, "bench", "train", "--preset", preset, "--repeats", str(reps),
                               "--out", str(out / f"manirep_train_{preset}.json")])
        ours_infer = run_json([a.manirep, "bench", "infer", "--preset", preset, "--repeats", str(reps),
                               "--out", str(out / f"manirep_infer_{preset}.json")])
        for name, ours, theirs in [
            ("train step, batch 64", ours_train["train_step_ms"]["median"], torch_res["train_step_ms"]["median"]),
            ("DDPM-100 chunk, batch 1", ours_infer["ddpm100_ms"]["median"], torch_res["ddpm100_ms"]["median"]),
            ("DDIM-16 chunk, batch 1", ours_infer["ddim16_ms"]["median"], torch_res["ddim16_ms"]["median"]),
        ]:
            rows.append((preset, name, ours, theirs))
        rows.append((preset, "peak RSS MB (train / infer | whole run)",
                     f'{ours_train["peak_rss_mb"]:.0f} / {ours_infer["peak_rss_mb"]:.0f}',
                     f'{torch_res["peak_rss_mb"]:.0f}'))
    print(f"machine: {os.uname().machine}, {os.cpu_count()} CPUs, loadavg {os.getloadavg()}")
    print("| preset | measurement | manirep (ms) | PyTorch (ms) | PyTorch / manirep |")
    print("|---|---|---|---|---|")
    for preset, name, ours, theirs in rows:
        if isinstance(ours, str):
            print(f"| {preset} | {name} | {ours} | {theirs} | |")
        else:
            print(f"| {preset} | {name} | {ours:.0f} | {theirs:.0f} | {theirs / ours:.2f} |")


if __name__ == "__main__":
    main()
