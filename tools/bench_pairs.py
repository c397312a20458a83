"""Alternate manirep's and PyTorch's training-step benchmarks, one right after the other, for
several rounds, and report every pair's ratio and the median ratio.

On a shared machine the speed of both sides drifts by tens of percent within minutes; a ratio
taken from two runs that follow each other closely drifts much less, and the median over rounds
is the figure to report.

    .venv-tools/bin/python tools/bench_pairs.py --what train --preset cpu-small --rounds 5
    .venv-tools/bin/python tools/bench_pairs.py --what encdec --rounds 5
    .venv-tools/bin/python tools/bench_pairs.py --what train --preset paper --rounds 3 --repeats 3
    .venv-tools/bin/python tools/bench_pairs.py --what infer --preset cpu-small --rounds 3

`--what infer` pairs the batch-1 DDIM-16 action chunk (DDPM-100 is recorded beside it).
Prints a Markdown table naming the CPU (manirep's `cpu` report of the last round); `--out FILE`
also writes the raw numbers as JSON.
"""
import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def run_json(cmd):
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return json.loads(out[out.index("{"):])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--what", choices=["train", "encdec", "infer"], default="train")
    ap.add_argument("--preset", default="cpu-small", help="train, infer: cpu-small or paper")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=7, help="timed steps per run (median)")
    ap.add_argument("--manirep", default="target/release/manirep")
    ap.add_argument("--precision", choices=["f32", "bf16"], default="f32",
                    help="manirep's convolution arithmetic (PyTorch's side is always f32)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    reps = str(a.repeats)
    if a.what == "train":
        ours = [a.manirep, "bench", "train", "--preset", a.preset, "--repeats", reps,
                "--precision", a.precision]
        theirs = [sys.executable, str(HERE / "bench_torch.py"), "--preset", a.preset,
                  "--what", "train", "--repeats", reps]
        keys, name = ("train_step_ms", "train_step_ms"), f"{a.preset} train step, batch 64"
        name += f", {a.precision}"
    elif a.what == "infer":
        ours = [a.manirep, "bench", "infer", "--preset", a.preset, "--repeats", reps]
        theirs = [sys.executable, str(HERE / "bench_torch.py"), "--preset", a.preset,
                  "--what", "infer", "--repeats", reps]
        keys, name = ("ddim16_ms", "ddim16_ms"), f"{a.preset} DDIM-16 chunk, batch 1"
    else:
        ours = [a.manirep, "bench", "encdec", "--repeats", reps, "--precision", a.precision]
        theirs = [sys.executable, str(HERE / "bench_torch.py"), "--preset", "cpu-small",
                  "--what", "encdec", "--repeats", reps, "--batch", "32"]
        keys, name = ("train_step_ms", "encdec_step_ms"), f"encdec train step, batch 32, {a.precision}"
    rounds, cpu = [], {}
    for r in range(a.rounds):
        # Alternate which side goes first so that a drift within a round favours neither.
        order = [("manirep", ours, keys[0]), ("pytorch", theirs, keys[1])]
        if r % 2:
            order.reverse()
        res = {"utc": time.strftime("%H:%M:%S", time.gmtime())}
        for side, cmd, k in order:
            out = run_json(cmd)
            res[side] = out[k]["median"]
            if "ddpm100_ms" in out:
                res[side + "_ddpm100"] = out["ddpm100_ms"]["median"]
            if side == "manirep":
                cpu = out.get("cpu", {})
        res["ratio"] = res["pytorch"] / res["manirep"]
        print(f"round {r + 1}: manirep {res['manirep']:.1f} ms, PyTorch {res['pytorch']:.1f} ms, "
              f"ratio {res['ratio']:.2f}", file=sys.stderr, flush=True)
        rounds.append(res)
    ratios = [x["ratio"] for x in rounds]
    print(f"CPU: {cpu.get('model', 'unknown')} [{' '.join(cpu.get('features', []))}], "
          f"manirep kernels {cpu.get('kernels')}, conv {cpu.get('conv')} ({cpu.get('onednn_isa')})"
          + (f", capped at {cpu['max_isa']}" if cpu.get("max_isa") else ""))
    print(f"| measurement | rounds (UTC) | manirep ms, median | PyTorch ms, median | "
          f"PyTorch / manirep per round | median ratio |")
    print("|---|---|---|---|---|---|")
    print(f"| {name} | {len(rounds)} ({rounds[0]['utc']}-{rounds[-1]['utc']}) | "
          f"{statistics.median(x['manirep'] for x in rounds):.0f} | "
          f"{statistics.median(x['pytorch'] for x in rounds):.0f} | "
          f"{', '.join(f'{x:.2f}' for x in ratios)} | **{statistics.median(ratios):.2f}** |")
    if a.out:
        Path(a.out).write_text(json.dumps({"what": name, "cpu": cpu, "rounds": rounds}, indent=2) + "\n")


if __name__ == "__main__":
    main()
