"""Compare the oneDNN primitive times of two runs from their DNNL_VERBOSE logs: per convolution
pass and shape, and the reorders, as milliseconds per step.

    DNNL_VERBOSE=1 target/release/manirep bench encdec --repeats 2 > ours.log 2>/dev/null
    ONEDNN_VERBOSE=1 .venv-tools/bin/python tools/bench_torch.py --preset cpu-small \\
        --what encdec --repeats 2 --batch 32 > torch.log 2>/dev/null
    python3 tools/dnnl_verbose_compare.py ours.log torch.log --steps 3

Both benchmarks run one warm-up step and then the timed ones, so `--steps` is repeats + 1.
Reads oneDNN 2.x lines (`onednn_verbose,exec,...`) and 3.x lines
(`onednn_verbose,v1,primitive,exec,...`). Prints a Markdown table.
"""
import argparse
import collections


def load(path):
    """{(primitive, pass, problem): total ms}, the library version and the implementations."""
    times = collections.defaultdict(float)
    version, impls = "?", collections.Counter()
    for line in open(path, errors="replace"):
        f = line.strip().split(",")
        if "info" in f and any(x.startswith("oneDNN v") for x in f):
            version = next(x for x in f if x.startswith("oneDNN v")).split(" ")[1]
        if "exec" not in f:
            continue
        f = f[f.index("exec") + 1:]  # engine, primitive, implementation, pass, ...
        prim, impl, kind, problem, ms = f[1], f[2], f[3], f[-2], float(f[-1])
        key = (prim, kind, problem) if prim == "convolution" else ("reorder", "", "")
        times[key] += ms
        if prim == "convolution":
            impls[impl] += 1
    return times, version, impls


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("first")
    ap.add_argument("second")
    ap.add_argument("--steps", type=int, default=3, help="steps each log covers")
    ap.add_argument("--top", type=int, default=15)
    a = ap.parse_args()
    (t1, v1, i1), (t2, v2, i2) = load(a.first), load(a.second)
    s = a.steps
    print(f"first: oneDNN {v1} ({', '.join(i1)}); second: oneDNN {v2} ({', '.join(i2)}); "
          f"ms per step\n")
    print(f"| pass | problem | {a.first} | {a.second} | second / first |")
    print("|---|---|---|---|---|")
    convs = sorted((k for k in t1 if k[0] == "convolution"), key=lambda k: -t1[k])
    for k in convs[: a.top]:
        ratio = t2.get(k, 0) / t1[k]
        print(f"| {k[1]} | {k[2]} | {t1[k] / s:.1f} | {t2.get(k, 0) / s:.1f} | {ratio:.2f} |")
    c1 = sum(v for k, v in t1.items() if k[0] == "convolution") / s
    c2 = sum(v for k, v in t2.items() if k[0] == "convolution") / s
    r = ("reorder", "", "")
    print(f"| all convolutions | | {c1:.1f} | {c2:.1f} | {c2 / c1:.2f} |")
    print(f"| all reorders | | {t1.get(r, 0) / s:.1f} | {t2.get(r, 0) / s:.1f} | |")


if __name__ == "__main__":
    main()
