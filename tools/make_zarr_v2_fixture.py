#!/usr/bin/env python3
"""Write the small Zarr v2 fixture that manirep's episode store must read.

The fixture copies the layout of Diffusion Policy's PushT replay buffer
(`pusht_cchi_v7_replay.zarr`): a root group holding `data/<key>` arrays whose
first dimension is the frame index and `meta/episode_ends` (int64, cumulative
exclusive ends), Blosc lz4 compressed. Images are 16x16 instead of 96x96 to keep
the fixture tiny; they stay float32 in 0..255 like the reference.

Every value is a simple formula of the global frame index `i` (see `VALUES`);
`crates/data/tests/store.rs` recomputes the same formulas, and the script also
writes `<fixture>.expected.json` with a few literal values to cross-check.

Needs zarr 2.x and numcodecs, e.g.:
    python3 -m venv .venv-zarr2 && .venv-zarr2/bin/pip install "zarr<3" numcodecs
    .venv-zarr2/bin/python tools/make_zarr_v2_fixture.py
"""

import json
import shutil
import sys
from pathlib import Path

import numcodecs
import numpy as np
import zarr

if not zarr.__version__.startswith("2."):
    sys.exit(f"needs zarr 2.x (found {zarr.__version__}): pip install 'zarr<3'")

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "crates" / "data" / "tests" / "fixtures" / "pusht_v2_small.zarr"
EXPECTED = OUT.with_name("pusht_v2_small.expected.json")
# A second, smaller store in the same layout with the other dtypes Diffusion Policy stores hold
# (uint8 images, float64 and int32 low-dim arrays), Blosc zstd and '/' chunk keys.
MIXED = OUT.with_name("dp_v2_mixed.zarr")

EPISODE_ENDS = np.array([5, 12, 20], dtype=np.int64)  # episode lengths 5, 7, 8
N = int(EPISODE_ENDS[-1])
IMG = 16


def values(n):
    """The fixture's arrays as functions of the global frame index i."""
    i = np.arange(n, dtype=np.int64)
    y = np.arange(IMG)[None, :, None, None]
    x = np.arange(IMG)[None, None, :, None]
    c = np.arange(3)[None, None, None, :]
    ii = i[:, None, None, None]
    # img[i, y, x, c] = (7i + 3y + 5x + 11c) mod 256, float32 in 0..255
    img = ((7 * ii + 3 * y + 5 * x + 11 * c) % 256).astype(np.float32)
    # state[i, j] = 10i + j + 0.5
    state = (10 * i[:, None] + np.arange(5)[None, :] + 0.5).astype(np.float32)
    # action[i, j] = i + 0.25 j
    action = (i[:, None] + 0.25 * np.arange(2)[None, :]).astype(np.float32)
    # keypoint[i, k, j] = 100i + 2k + j
    keypoint = (
        100 * i[:, None, None] + 2 * np.arange(9)[None, :, None] + np.arange(2)[None, None, :]
    ).astype(np.float32)
    # n_contacts[i, 0] = i mod 3
    n_contacts = (i[:, None] % 3).astype(np.float32)
    return {
        "img": img,
        "state": state,
        "action": action,
        "keypoint": keypoint,
        "n_contacts": n_contacts,
    }


# Chunk shapes: frame chunks that do not divide N, so readers meet a partial last chunk.
CHUNKS = {"img": 8, "state": 16, "action": 16, "keypoint": 16, "n_contacts": 16}


def main():
    if OUT.exists():
        shutil.rmtree(OUT)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    store = zarr.DirectoryStore(str(OUT))
    root = zarr.group(store=store)
    data = root.require_group("data")
    meta = root.require_group("meta")
    # The reference replay buffer's default compressor.
    lz4 = numcodecs.Blosc(cname="lz4", clevel=5, shuffle=numcodecs.Blosc.NOSHUFFLE)
    # One array byte-shuffled, to cover the shuffle path of a reader's Blosc too.
    lz4_shuffle = numcodecs.Blosc(cname="lz4", clevel=5, shuffle=numcodecs.Blosc.SHUFFLE)
    vals = values(N)
    for key, arr in vals.items():
        chunks = (CHUNKS[key],) + arr.shape[1:]
        comp = lz4_shuffle if key == "state" else lz4
        z = data.create_dataset(key, shape=arr.shape, chunks=chunks, dtype=arr.dtype, compressor=comp)
        z[:] = arr
    # The reference keeps episode_ends uncompressed.
    meta.create_dataset("episode_ends", data=EPISODE_ENDS, chunks=EPISODE_ENDS.shape, compressor=None)

    expected = {
        "episode_ends": EPISODE_ENDS.tolist(),
        "num_frames": N,
        "keys": {k: {"dtype": str(v.dtype), "shape": list(v.shape)} for k, v in vals.items()},
        "samples": {
            "img[13,4,9,2]": float(vals["img"][13, 4, 9, 2]),
            "img[19,15,15,1]": float(vals["img"][19, 15, 15, 1]),
            "state[6,3]": float(vals["state"][6, 3]),
            "action[19,1]": float(vals["action"][19, 1]),
            "keypoint[12,8,1]": float(vals["keypoint"][12, 8, 1]),
            "n_contacts[11,0]": float(vals["n_contacts"][11, 0]),
        },
    }
    EXPECTED.write_text(json.dumps(expected, indent=1) + "\n")
    write_mixed()
    size = sum(p.stat().st_size for p in OUT.rglob("*") if p.is_file())
    print(f"wrote {OUT} ({size} bytes) and {EXPECTED.name}")


def write_mixed():
    """dp_v2_mixed.zarr: episode_ends [2, 5]; values are formulas of the frame index i:
    img[i, y, x, c] = (i + y + x + c) as uint8 (4x4x3), action[i, j] = i + j / 8 as float64,
    step[i] = i - 2 as int32 (shape (N,))."""
    if MIXED.exists():
        shutil.rmtree(MIXED)
    ends = np.array([2, 5], dtype=np.int64)
    n = int(ends[-1])
    i = np.arange(n)
    img = (i[:, None, None, None] + np.arange(4)[None, :, None, None] + np.arange(4)[None, None, :, None]
           + np.arange(3)[None, None, None, :]).astype(np.uint8)
    action = (i[:, None] + np.arange(2)[None, :] / 8.0).astype(np.float64)
    step = (i - 2).astype(np.int32)
    store = zarr.DirectoryStore(str(MIXED), dimension_separator="/")
    root = zarr.group(store=store)
    zstd = numcodecs.Blosc(cname="zstd", clevel=3, shuffle=numcodecs.Blosc.BITSHUFFLE)
    data = root.require_group("data")
    for key, arr, c in [("img", img, 2), ("action", action, 4), ("step", step, 3)]:
        z = data.create_dataset(key, shape=arr.shape, chunks=(c,) + arr.shape[1:], dtype=arr.dtype, compressor=zstd)
        z[:] = arr
    root.require_group("meta").create_dataset("episode_ends", data=ends, compressor=zstd)


if __name__ == "__main__":
    main()
