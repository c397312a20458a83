"""PyTorch's side of `manirep bench ops`: the same operations at the same shapes, timed the same
way (median of --repeats after one warm-up; gradients as the extra time of forward + backward
of `y.sum()` over the forward alone, with only the input or only the weight requiring grad),
plus AdamW and EMA over as many parameters as manirep's model. Reads the shapes manirep
recorded (its JSON) and prints JSON. Run by `manirep bench ops --reference PYTHON`.
"""
import argparse
import json
import statistics
import sys
import time

import torch
import torch.nn.functional as F


def median_ms(fn, repeats):
    fn()
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t) * 1e3)
    return statistics.median(out)


def passes(make, run, repeats, has_weight):
    with torch.no_grad():
        args = make(False, False)
        fwd = median_ms(lambda: run(*args), repeats)

    def with_grad(tx, tw):
        args = make(tx, tw)
        return median_ms(lambda: run(*args).sum().backward(), repeats)

    out = {"fwd_ms": fwd, "dx_ms": max(with_grad(True, False) - fwd, 0.0)}
    out["dw_ms"] = max(with_grad(False, True) - fwd, 0.0) if has_weight else None
    return out


def rand(shape, grad):
    return (torch.rand(shape) * 2 - 1).requires_grad_(grad)


def op_passes(s, repeats):
    op = s["op"]
    if op == "conv2d":
        x, w, st, p = s["x"], s["w"], s["stride"], s["padding"]
        return passes(lambda tx, tw: (rand(x, tx), rand(w, tw)),
                      lambda a, b: F.conv2d(a, b, None, st, p), repeats, True)
    if op == "conv1d":
        x, w, st, p = s["x"], s["w"], s["stride"], s["padding"]
        return passes(lambda tx, tw: (rand(x, tx), rand(w, tw), rand([w[0]], tw)),
                      lambda a, b, c: F.conv1d(a, b, c, st, p), repeats, True)
    if op == "conv_transpose1d":
        x, w = s["x"], s["w"]
        return passes(lambda tx, tw: (rand(x, tx), rand(w, tw), rand([w[1]], tw)),
                      lambda a, b, c: F.conv_transpose1d(a, b, c, 2, 1), repeats, True)
    if op == "group_norm":
        x, g = s["x"], s["groups"]
        c = x[1]
        return passes(lambda tx, tw: (rand(x, tx), torch.ones(c), torch.zeros(c)),
                      lambda a, gamma, beta: F.group_norm(a, g, gamma, beta), repeats, False)
    if op == "resize":
        mode = "bilinear" if s["bilinear"] else "nearest"
        kw = {"align_corners": False} if s["bilinear"] else {}
        return passes(lambda tx, tw: (rand(s["x"], tx),),
                      lambda a: F.interpolate(a, size=tuple(s["out"]), mode=mode, **kw), repeats, False)
    if op == "linear":
        rows = 1
        for d in s["x"][:-1]:
            rows *= d
        din, dout = s["w"]
        # PyTorch stores (out, in); burn (in, out): the same product.
        return passes(lambda tx, tw: (rand([rows, din], tx), rand([dout, din], tw), rand([dout], tw)),
                      lambda a, b, c: F.linear(a, b, c), repeats, True)
    raise SystemExit(f"unknown op {op}")


def optimiser_ms(n_params, repeats):
    # One flat parameter per million values keeps the per-tensor overhead realistic for a
    # model of a few hundred tensors without reproducing its exact layout.
    chunks = [min(1_000_000, n_params - i) for i in range(0, n_params, 1_000_000)]
    ps = [torch.nn.Parameter(torch.randn(c)) for c in chunks]
    for p in ps:
        p.grad = torch.randn_like(p)
    opt = torch.optim.AdamW(ps, lr=1e-4, weight_decay=1e-6)
    adamw = median_ms(opt.step, repeats)
    ema = [p.detach().clone() for p in ps]

    def ema_step():
        with torch.no_grad():
            for e, p in zip(ema, ps):
                e.mul_(0.999).add_(p, alpha=0.001)

    return adamw, median_ms(ema_step, repeats)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--shapes", required=True)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    ours = json.load(open(a.shapes))
    ops = []
    for row in ours["ops"]:
        print(row["shape"], file=sys.stderr, flush=True)
        ops.append(op_passes(row["shape"], a.repeats))
    adamw, ema = optimiser_ms(ours["params"], a.repeats)
    print(json.dumps({"torch": torch.__version__, "threads": a.threads, "ops": ops,
                      "adamw_ms": adamw, "ema_ms": ema, "data_batch_ms": None}))


if __name__ == "__main__":
    main()
