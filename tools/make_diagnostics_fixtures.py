#!/usr/bin/env python3
"""Reference values for the frozen-encoder diagnostics' statistics and image metrics.

Writes two JSON fixtures that Rust tests must reproduce:

``crates/lab/tests/fixtures/correlations.json``: a list of cases, each with paired
``x``/``y``, scipy's ``pearsonr`` and ``spearmanr`` (``r``, two-sided ``p``), the
least-squares line (``numpy.polyfit``), and per point the correlations without it and
DFBETA / DFBETAS of (intercept, slope). DFBETAS here comes from the closed form through the
hat matrix (statsmodels' definition: the change of each coefficient over its standard error
with the residual variance estimated without the point), so the Rust side, which refits
without each point, is checked against an independent computation. The cases include ties,
a negative association, five points (the fewest the seed's per-suite tables have) and a
constructed outlier whose DFBETAS must dominate.

``crates/data/tests/fixtures/image_metrics.json``: a random (3, 18, 22) image in [0, 1] and
a blurred, noisy copy (the "reconstruction"), with scikit-image's ``rgb2gray`` of each,
``filters.sobel`` of the grays, ``structural_similarity`` of the grays (data range 1) and of
the edge maps (data range 1), and the MSE of pixels and of edge maps.

Usage: ``.venv-tools/bin/python tools/make_diagnostics_fixtures.py`` (needs numpy, scipy,
scikit-image).
"""

import json
import os

import numpy as np
import scipy
import skimage
from scipy import ndimage, stats
from skimage.color import rgb2gray
from skimage.filters import sobel
from skimage.metrics import structural_similarity

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def influence(x, y):
    """DFBETA and DFBETAS of (intercept, slope) per point, through the hat matrix."""
    n = len(x)
    X = np.column_stack([np.ones(n), x])
    xtx_inv = np.linalg.inv(X.T @ X)
    beta = xtx_inv @ X.T @ y
    resid = y - X @ beta
    hat = np.einsum("ij,jk,ik->i", X, xtx_inv, X)
    rss = resid @ resid
    dfbeta, dfbetas = [], []
    for i in range(n):
        change = xtx_inv @ X[i] * resid[i] / (1.0 - hat[i])
        sigma2_i = (rss - resid[i] ** 2 / (1.0 - hat[i])) / (n - 3)
        dfbeta.append(change.tolist())
        dfbetas.append((change / np.sqrt(sigma2_i * np.diag(xtx_inv))).tolist())
    return dfbeta, dfbetas


def case(name, x, y):
    x, y = np.asarray(x, float), np.asarray(y, float)
    pr, sr = stats.pearsonr(x, y), stats.spearmanr(x, y)
    slope, intercept = np.polyfit(x, y, 1)
    keep = [np.arange(len(x)) != i for i in range(len(x))]
    dfbeta, dfbetas = influence(x, y)
    return {
        "name": name,
        "x": x.tolist(),
        "y": y.tolist(),
        "pearson": {"r": float(pr.statistic), "p": float(pr.pvalue)},
        "spearman": {"r": float(sr.statistic), "p": float(sr.pvalue)},
        "line": {"intercept": float(intercept), "slope": float(slope)},
        "r_without": [float(stats.pearsonr(x[k], y[k]).statistic) for k in keep],
        "rho_without": [float(stats.spearmanr(x[k], y[k]).statistic) for k in keep],
        "dfbeta": dfbeta,
        "dfbetas": dfbetas,
    }


def correlations():
    rng = np.random.default_rng(3)
    x11 = rng.uniform(0, 1, 11)
    return [
        case("eleven encoders, noisy positive", x11, 0.8 * x11 + rng.normal(0, 0.15, 11)),
        case("negative with ties", [0.1, 0.2, 0.2, 0.4, 0.5, 0.5, 0.9],
             [0.9, 0.7, 0.8, 0.5, 0.5, 0.3, 0.2]),
        case("five points, weak", [0.3, 0.1, 0.4, 0.15, 0.9], [0.2, 0.5, 0.1, 0.4, 0.35]),
        case("constructed outlier", [0, 1, 2, 3, 4, 5], [0.1, 0.9, 2.1, 2.9, 4.1, 15]),
    ]


def image_metrics():
    rng = np.random.default_rng(11)
    h, w = 18, 22
    frame = ndimage.gaussian_filter(rng.uniform(0, 1, (h, w, 3)), sigma=(1.2, 1.2, 0))
    frame = (frame - frame.min()) / (frame.max() - frame.min())
    frame[5:12, 8:15, :] = [0.9, 0.2, 0.1]  # a block with sharp edges
    recon = ndimage.gaussian_filter(frame, sigma=(0.8, 0.8, 0)) + rng.normal(0, 0.03, frame.shape)
    recon = np.clip(recon, 0, 1)
    frame, recon = frame.astype(np.float32), recon.astype(np.float32)
    gf, gr = rgb2gray(frame), rgb2gray(recon)
    ef, er = sobel(gf), sobel(gr)
    planar = lambda im: np.transpose(im, (2, 0, 1)).astype(np.float32).ravel().tolist()
    return {
        "h": h,
        "w": w,
        "frame": planar(frame),
        "recon": planar(recon),
        "gray_frame": gf.astype(np.float64).ravel().tolist(),
        "sobel_frame": ef.astype(np.float64).ravel().tolist(),
        "ssim_gray": float(structural_similarity(gf, gr, data_range=1.0)),
        "pixel_mse": float(np.mean((frame.astype(np.float64) - recon) ** 2)),
        "edge_mse": float(np.mean((ef.astype(np.float64) - er) ** 2)),
        "edge_ssim": float(structural_similarity(ef, er, data_range=1.0)),
    }


def write(rel, value, versions):
    path = os.path.join(ROOT, rel)
    with open(path, "w") as f:
        json.dump({"versions": versions, "value": value}, f)
        f.write("\n")
    print(f"wrote {rel}")


def main():
    versions = {"numpy": np.__version__, "scipy": scipy.__version__, "scikit-image": skimage.__version__}
    write("crates/lab/tests/fixtures/correlations.json", correlations(), versions)
    write("crates/data/tests/fixtures/image_metrics.json", image_metrics(), versions)


if __name__ == "__main__":
    main()
