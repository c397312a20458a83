"""t-SNE of frame embeddings to two dimensions (scikit-learn's TSNE), for seed 001's Fig. 7.

Run as ``python -m manirep_worker.tsne DIR`` where DIR holds ``x.f32`` (row-major
little-endian float32) and ``meta.json`` (rows, dim, perplexity, seed); prints one JSON
object ``{"coords": [[x, y], ...]}``.
"""

import json
import sys

import numpy as np


def main(path):
    with open(f"{path}/meta.json") as f:
        meta = json.load(f)
    x = np.fromfile(f"{path}/x.f32", dtype="<f4").reshape(meta["rows"], meta["dim"])
    from sklearn.manifold import TSNE

    coords = TSNE(
        n_components=2,
        perplexity=min(meta["perplexity"], (meta["rows"] - 1) / 3),
        init="pca",
        random_state=meta["seed"],
    ).fit_transform(x.astype(np.float64))
    print(json.dumps({"coords": coords.tolist()}))


if __name__ == "__main__":
    main(sys.argv[1])
