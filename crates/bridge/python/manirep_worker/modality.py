"""Action modality of expert data on an embedding (seed 003, Appendix F, Algorithm 1).

States (frame embeddings) are clustered, by UMAP to a few dimensions then HDBSCAN, or by
OPTICS on the embeddings themselves; the actions of each state cluster are clustered again
with the same algorithm (without reduction: actions are low-dimensional), and the number of
action clusters is that state cluster's count of modes. Maintained implementations only:
umap-learn, scikit-learn's HDBSCAN and OPTICS.

Run as ``python -m manirep_worker.modality DIR`` where DIR holds ``states.f32`` and
``actions.f32`` (row-major little-endian float32) and ``meta.json`` (rows, state and action
widths, and the parameters); prints one JSON object.
"""

import json
import sys

import numpy as np


def clusters(x, method, min_size, seed, reduce_to=None, neighbors=16):
    """Labels (-1: noise) of the rows of x."""
    from sklearn.cluster import HDBSCAN, OPTICS

    if method == "umap-hdbscan":
        if reduce_to is not None and x.shape[1] > reduce_to:
            import umap

            x = umap.UMAP(n_neighbors=neighbors, n_components=reduce_to, random_state=seed).fit_transform(x)
        return HDBSCAN(min_cluster_size=min_size).fit_predict(x), x
    if method == "optics":
        return OPTICS(min_samples=min_size).fit_predict(x), x
    raise SystemExit(f"unknown method '{method}' (umap-hdbscan or optics)")


def silhouette(x, labels):
    from sklearn.metrics import silhouette_score

    keep = labels >= 0
    if len(set(labels[keep])) < 2:
        return None
    return float(silhouette_score(x[keep], labels[keep]))


def main(dirname):
    with open(f"{dirname}/meta.json") as f:
        meta = json.load(f)
    n, ds, da = meta["rows"], meta["state_dim"], meta["action_dim"]
    states = np.fromfile(f"{dirname}/states.f32", dtype="<f4").reshape(n, ds).astype(np.float64)
    actions = np.fromfile(f"{dirname}/actions.f32", dtype="<f4").reshape(n, da).astype(np.float64)
    method, seed = meta["method"], meta["seed"]
    labels, reduced = clusters(states, method, meta["state_min_size"], seed, meta["dims"], meta["neighbors"])
    modes = []
    for c in sorted(set(labels) - {-1}):
        a = actions[labels == c]
        a_labels, _ = clusters(a, method, max(meta["action_min_size"], 2), seed)
        modes.append(max(1, len(set(a_labels) - {-1})))
    out = {
        "method": method,
        "frames": n,
        "state_clusters": len(modes),
        "noise_fraction": float(np.mean(labels < 0)),
        "silhouette": silhouette(reduced, labels),
        "modes_per_cluster": modes,
        "mean_modes": float(np.mean(modes)) if modes else None,
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main(sys.argv[1])
