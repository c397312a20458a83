"""Check a PushT store's optical-flow ground truth against its own images, and say how much
of a camera's flow the two frames can show at all.

    .venv-ci/bin/python tools/flow_consistency.py STORE.zarr [--camera wrist] [--samples 3000]

1. Consistency: on steps where the goal region (static in the world) lies wholly inside the
   view in both frames, the shift of its centroid between frame t and t + 1 should equal the
   stored flow at frame t averaged over the goal's pixels; prints the correlation per axis.
2. Observability: the fraction of frames in which a static object (walls or goal) is in view.
   Without one, a camera that follows the agent sees only the agent (always at the centre), the
   floor (one flat colour) and the block it pushes, which moves with it: the flow of the floor
   is then not in the pictures.

Needs zarr >= 3 (the CI venv). Instance ids are PushT's: 1 walls, 2 goal, 3 block, 4 agent.
"""
import argparse

import numpy as np
import zarr

WALLS, GOAL = 1, 2


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("store")
    ap.add_argument("--camera", default="wrist")
    ap.add_argument("--samples", type=int, default=3000)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    g = zarr.open_group(a.store, mode="r")
    ids, flow = g[f"data/ids_{a.camera}"], g[f"data/flow_{a.camera}"]
    ends = set(np.asarray(g["meta/episode_ends"]).tolist())
    rng = np.random.default_rng(a.seed)
    steps = [t for t in rng.choice(ids.shape[0] - 1, a.samples, replace=False) if t + 1 not in ends]
    shifts, flows, static_in_view = [], [], 0
    for t in steps:
        i0, i1 = np.asarray(ids[t]), np.asarray(ids[t + 1])
        static_in_view += bool(np.isin(i0, [WALLS, GOAL]).any())
        g0, g1 = i0 == GOAL, i1 == GOAL
        if g0.sum() < 60 or g1.sum() < 60 or touches_border(g0) or touches_border(g1):
            continue
        (y0, x0), (y1, x1) = np.nonzero(g0), np.nonzero(g1)
        shifts.append([x1.mean() - x0.mean(), y1.mean() - y0.mean()])
        flows.append(np.asarray(flow[t])[g0].mean(0))
    s, f = np.array(shifts), np.array(flows)
    print(f"{a.store} camera {a.camera}: {len(steps)} steps sampled")
    print(f"static object (walls or goal) in view: {static_in_view / len(steps):.1%} of frames")
    if len(s) >= 3:
        cx, cy = (np.corrcoef(s[:, k], f[:, k])[0, 1] for k in (0, 1))
        err = np.abs(s - f).mean(0)
        print(f"goal wholly in view in {len(s)} steps: corr(centroid shift, flow) x {cx:.3f} y {cy:.3f}, "
              f"mean |difference| {err[0]:.2f} / {err[1]:.2f} px")
    else:
        print("goal wholly in view in fewer than 3 steps: no consistency figure")


def touches_border(m):
    return m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any()


if __name__ == "__main__":
    main()
