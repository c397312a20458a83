"""LeRobot v3 datasets written by the `lerobot` package itself, and what `lerobot` reads back.

    .venv-lerobot/bin/python tools/lerobot_fixture.py write crates/lerobot/tests/fixtures
    .venv-lerobot03/bin/python tools/lerobot_fixture.py write crates/lerobot/tests/fixtures
    .venv-lerobot/bin/python tools/lerobot_fixture.py check-export EXPORT_DIR --against DIR
    .venv-lerobot/bin/python tools/lerobot_fixture.py check-export EXPORT_DIR --store STORE

`write` records two small datasets with `LeRobotDataset.create` / `add_frame` /
`save_episode` / `finalize`: `video/` (two cameras as AV1 video, the library's default) and
`image/` (one camera as PNG images inside the Parquet files), in the format of the installed
lerobot: v3.0 with lerobot 0.4, v2.1 with lerobot 0.3 (then named `video-v21/`, `image-v21/`). Beside each it writes what
`LeRobotDataset` returns for every frame: `<name>.expected.json` (the numeric features, the
episode and frame indices, the task) and `<name>.<camera key>.png` (the decoded frames stacked
top to bottom, one PNG of N x H rows), which manirep's importer test compares against.

`bench` times manirep and lerobot side by side on one store (see `cmd_bench`). `unembed`
copies a dataset with its images moved out of the Parquet files into `images/` (the struct's
`path` set, its `bytes` null), which makes `image-paths/` from `image/`:

    .venv-tools/bin/python tools/lerobot_fixture.py unembed crates/lerobot/tests/fixtures/image crates/lerobot/tests/fixtures/image-paths

`check-export` loads a directory written by `manirep data export lerobot` with
`LeRobotDataset` and compares every frame with the dataset it came from: another LeRobot
dataset (`--against`, a round trip through manirep) or manirep's store (`--store`, read with
zarr). Then it deletes the first episode with lerobot's own dataset tool
(`dataset_tools.delete_episodes`, which aggregates the statistics again from the episodes'
`stats/*` columns; without them it writes an empty stats.json) and loads the result: its
frames must be the rest, and its statistics cover every feature and count those frames. It prints one JSON line per check and exits non-zero on a mismatch.

Environment: `python3 -m venv .venv-lerobot && .venv-lerobot/bin/pip install lerobot==0.4.4 zarr`;
for v2.1, `python3 -m venv .venv-lerobot03 && .venv-lerobot03/bin/pip install lerobot==0.3.3 numpy==2.2.6`
(lerobot 0.3.3 fails on numpy 2.4).
"""

import argparse
import inspect
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import PIL.Image

FPS = 10
# SVT-AV1, LeRobot's default encoder, takes frames of 64 x 64 pixels and more.
HEIGHT, WIDTH = 64, 80
LENGTHS = [5, 8, 6]
TASKS = ["push the block onto the target", "push the block back"]


def frame_image(episode, t, camera):
    """A picture that changes with the episode, the frame and the camera: a block moving over
    a gradient, smooth enough that the codec keeps it close."""
    y, x = np.mgrid[0:HEIGHT, 0:WIDTH]
    img = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    img[..., 0] = (x * 255 // (WIDTH - 1)).astype(np.uint8)
    img[..., 1] = (y * 255 // (HEIGHT - 1)).astype(np.uint8)
    img[..., 2] = 60 + 60 * camera + 20 * episode
    cy, cx = 4 + (t * 5) % (HEIGHT - 20), 3 + (t * 7 + 9 * episode) % (WIDTH - 20)
    img[cy : cy + 14, cx : cx + 14] = [250, 250 - 100 * camera, 30]
    return img


def features(use_videos, cameras):
    kind = "video" if use_videos else "image"
    f = {
        "observation.state": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
        "observation.environment_state": {"dtype": "float32", "shape": (5,), "names": None},
        "action": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
    }
    for c in cameras:
        f[c] = {"dtype": kind, "shape": (HEIGHT, WIDTH, 3), "names": ["height", "width", "channels"]}
    return f


def write_dataset(root, use_videos, cameras):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if root.exists():
        shutil.rmtree(root)
    ds = LeRobotDataset.create(
        repo_id=f"manirep/fixture-{root.name}",
        fps=FPS,
        features=features(use_videos, cameras),
        root=root,
        robot_type="pusht-like",
        use_videos=use_videos,
    )
    rng = np.random.default_rng(7)
    for e, n in enumerate(LENGTHS):
        for t in range(n):
            frame = {
                "observation.state": rng.normal(size=2).astype(np.float32),
                "observation.environment_state": rng.normal(size=5).astype(np.float32),
                "action": rng.uniform(0, 512, size=2).astype(np.float32),
                "next.reward": np.array([t / n], np.float32),
                "next.done": np.array([t == n - 1]),
                "task": TASKS[e % 2],
            }
            for i, c in enumerate(cameras):
                frame[c] = frame_image(e, t, i)
            if "task" in inspect.signature(ds.add_frame).parameters:  # lerobot 0.3
                ds.add_frame(frame, task=frame.pop("task"))
            else:
                ds.add_frame(frame)
        ds.save_episode()
    if hasattr(ds, "finalize"):  # v3 writes its files at the end; v2.1 per episode
        ds.finalize()
    # lerobot 0.3 leaves the recording's frames in images/; its Parquet files hold the bytes
    # and the Hub's copies have no such directory.
    shutil.rmtree(root / "images", ignore_errors=True)
    return root


def load(root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(repo_id=f"manirep/{root.name}", root=root)


def to_hwc_u8(t):
    """LeRobot's (3, H, W) float in [0, 1] as the (H, W, 3) uint8 it was recorded from."""
    a = t.numpy()
    return np.clip(np.rint(np.transpose(a, (1, 2, 0)) * 255.0), 0, 255).astype(np.uint8)


def frames_of(ds):
    """Every frame of a LeRobotDataset: numeric features as lists, cameras as uint8 HWC."""
    cams = list(ds.meta.camera_keys)
    numeric = [k for k, f in ds.features.items() if f["dtype"] not in ("image", "video", "string")]
    out = []
    for i in range(len(ds)):
        item = ds[i]
        row = {k: np.atleast_1d(item[k].numpy()).tolist() for k in numeric}
        row["task"] = item["task"]
        for c in cams:
            row[c] = to_hwc_u8(item[c])
        out.append(row)
    return out, cams, numeric


def write_expected(root, out_dir):
    ds = load(root)
    frames, cams, numeric = frames_of(ds)
    expected = {
        "lerobot": __import__("lerobot").__version__,
        "video_backend": ds.video_backend if ds.meta.video_keys else None,
        "fps": ds.fps,
        "cameras": cams,
        "numeric": numeric,
        "frames": [{k: v for k, v in f.items() if k not in cams} for f in frames],
    }
    (out_dir / f"{root.name}.expected.json").write_text(json.dumps(expected, indent=1) + "\n")
    for c in cams:
        strip = np.concatenate([f[c] for f in frames], axis=0)
        PIL.Image.fromarray(strip).save(out_dir / f"{root.name}.{c}.png")
    print(f"{root}: {len(frames)} frames, cameras {cams}, decoded by {expected['video_backend']}")


def cmd_write(args):
    from lerobot.datasets.lerobot_dataset import CODEBASE_VERSION

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    suffix = "-v21" if CODEBASE_VERSION == "v2.1" else ""
    video = write_dataset(out / f"video{suffix}", True, ["observation.images.top", "observation.images.wrist"])
    image = write_dataset(out / f"image{suffix}", False, ["observation.image"])
    for root in (video, image):
        write_expected(root, out)


def compare(name, a, b, image_tolerance):
    """One JSON line: the largest difference per key between two lists of frames."""
    if len(a) != len(b):
        return {"key": name, "ok": False, "error": f"{len(a)} frames against {len(b)}"}
    worst, mean = {}, {}
    for fa, fb in zip(a, b):
        for k in fa:
            if k not in fb:
                return {"key": k, "ok": False, "error": "missing in the export"}
            if isinstance(fa[k], str):
                d = 0.0 if fa[k] == fb[k] else float("inf")
            else:
                diff = np.abs(np.asarray(fa[k], np.float64) - np.asarray(fb[k], np.float64))
                d = float(np.max(diff))
                mean[k] = mean.get(k, 0.0) + float(np.mean(diff)) / len(a)
            worst[k] = max(worst.get(k, 0.0), d)
    ok = all(d <= (image_tolerance if np.ndim(a[0][k]) == 3 else 0.0) for k, d in worst.items())
    return {"key": name, "ok": ok, "frames": len(a), "max_abs_diff": worst, "mean_abs_diff": mean}


def store_frames(store_path, export):
    """The frames of a manirep store, under the LeRobot names the export gave them."""
    import zarr

    root = zarr.open_group(store_path, mode="r")
    keys = json.loads((export / "meta" / "info.json").read_text())["manirep"]["keys"]
    ends = np.asarray(root["meta/episode_ends"])
    arrays = {lk: np.asarray(root["data"][sk]) for lk, sk in keys.items()}
    out = []
    start = 0
    for e, end in enumerate(ends):
        for t in range(start, int(end)):
            row = {"episode_index": [e], "frame_index": [t - start], "index": [t]}
            for lk, a in arrays.items():
                v = a[t]
                row[lk] = v if v.ndim == 3 else np.atleast_1d(v).tolist()
            out.append(row)
        start = int(end)
    return out


def cmd_check_export(args):
    export = Path(args.export)
    mine, _, _ = frames_of(load(export))
    if args.against:
        theirs, _, _ = frames_of(load(Path(args.against)))
    else:
        theirs = store_frames(args.store, export)
    result = compare(str(export), theirs, mine, args.image_tolerance)
    print(json.dumps(result))
    deleted = check_delete_episode(export)
    print(json.dumps(deleted))
    sys.exit(0 if result["ok"] and deleted["ok"] is not False else 1)


def check_delete_episode(export):
    """lerobot's `delete_episodes` on the export: the frames left and the statistics it
    aggregates from the other episodes' `stats/*` columns."""
    import tempfile

    from lerobot.datasets.dataset_tools import delete_episodes

    src = load(export)
    nested = [k for k, f in src.meta.features.items() if f["dtype"] not in ("image", "video") and len(f["shape"]) > 1]
    if nested:
        # lerobot 0.4.4's delete_episodes fails on such features in its own datasets too.
        return {"key": f"{export} without episode 0", "ok": None,
                "skipped": f"lerobot's delete_episodes cannot copy features of 2 or more dimensions: {nested}"}
    first = int(src.meta.episodes[0]["length"])
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "deleted"
        delete_episodes(src, episode_indices=[0], output_dir=out, repo_id="local/deleted")
        left = load(out)
        counts = {k: int(np.asarray(v["count"]).ravel()[0]) for k, v in left.meta.stats.items()}
    want = len(src) - first
    # Without the episodes' statistics lerobot writes the new dataset's stats.json empty.
    ok = len(left) == want and set(counts) == set(src.meta.stats) and all(c == want for c in counts.values())
    return {"key": f"{export} without episode 0", "ok": ok, "frames": len(left), "expected_frames": want,
            "stats_counts": counts}


def cmd_bench(args):
    """Wall times, side by side, of manirep and lerobot moving one store's episodes through
    the format: manirep's export against lerobot recording the same frames (add_frame,
    save_episode; AV1 video both), then manirep's import against lerobot reading every frame
    (LeRobotDataset[i] for i in range(len))."""
    import subprocess
    import tempfile
    import time

    import zarr
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    keys = args.keys.split(",")
    out = {"store": args.store, "keys": keys}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t = time.perf_counter()
        subprocess.run([args.manirep, "data", "export", "lerobot", args.store, "--out", str(tmp / "m"),
                        "--fps", str(args.fps), "--keys", args.keys, "--quiet"], check=True, stdout=subprocess.DEVNULL)
        out["manirep_export_s"] = time.perf_counter() - t
        info = json.loads((tmp / "m" / "meta" / "info.json").read_text())
        names = {sk: lk for lk, sk in info["manirep"]["keys"].items()}

        root = zarr.open_group(args.store, mode="r")
        ends = np.asarray(root["meta/episode_ends"])
        arrays = {names[k]: np.asarray(root["data"][k]) for k in names}
        t = time.perf_counter()
        ds = LeRobotDataset.create(repo_id="manirep/bench", fps=args.fps, root=tmp / "l",
                                   features={k: {**v, "shape": tuple(v["shape"])} for k, v in info["features"].items()
                                             if k not in ("timestamp", "frame_index", "episode_index", "index", "task_index")},
                                   use_videos=True)
        start = 0
        for end in ends:
            for i in range(start, int(end)):
                frame = {k: (a[i] if a.ndim > 1 else a[i:i + 1]) for k, a in arrays.items()}
                frame["task"] = "bench"
                ds.add_frame(frame)
            ds.save_episode()
            start = int(end)
        ds.finalize()
        out["lerobot_record_s"] = time.perf_counter() - t

        t = time.perf_counter()
        subprocess.run([args.manirep, "data", "import", "lerobot", str(tmp / "m"), "--out", str(tmp / "s.zarr"),
                        "--quiet"], check=True, stdout=subprocess.DEVNULL)
        out["manirep_import_s"] = time.perf_counter() - t
        t = time.perf_counter()
        ds = load(tmp / "m")
        for i in range(len(ds)):
            ds[i]
        out["lerobot_read_s"] = time.perf_counter() - t
        out["frames"] = len(ds)
        out["lerobot_video_backend"] = ds.video_backend
    print(json.dumps(out))


def cmd_unembed(args):
    """A copy of a dataset whose image features keep their files outside the Parquet files:
    each image's bytes written to `images/<feature>/episode_<e>/frame_<i>.png` under the
    copy's root, and the Parquet struct left with that relative `path` and null `bytes`, as
    the Hugging Face `datasets` library stores images it did not embed."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    src, out = Path(args.dataset), Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    shutil.copytree(src, out)
    info = json.loads((src / "meta/info.json").read_text())
    images = [k for k, f in info["features"].items() if f["dtype"] == "image"]
    for path in sorted(out.glob("data/**/*.parquet")):
        table = pq.read_table(path)
        ep, fr = table.column("episode_index").to_pylist(), table.column("frame_index").to_pylist()
        for key in images:
            col = table.column(key).combine_chunks()
            rel = [f"images/{key}/episode_{e:06d}/frame_{i:06d}.png" for e, i in zip(ep, fr)]
            for r, blob in zip(rel, col.field("bytes").to_pylist()):
                (out / r).parent.mkdir(parents=True, exist_ok=True)
                (out / r).write_bytes(blob)
            unembedded = pa.StructArray.from_arrays(
                [pa.nulls(len(rel), pa.binary()), pa.array(rel, pa.string())], fields=list(col.type))
            table = table.set_column(table.schema.get_field_index(key), table.schema.field(key), unembedded)
        pq.write_table(table, path)
    print(f"{out}: {len(images)} image feature(s) moved to images/")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    w = sub.add_parser("write")
    w.add_argument("out")
    c = sub.add_parser("check-export")
    c.add_argument("export")
    g = c.add_mutually_exclusive_group(required=True)
    g.add_argument("--against")
    g.add_argument("--store")
    c.add_argument("--image-tolerance", type=float, default=0.0)
    b = sub.add_parser("bench")
    b.add_argument("store")
    b.add_argument("--manirep", default="target/debug/manirep")
    b.add_argument("--fps", type=int, default=10)
    b.add_argument("--keys", default="image_top,image_wrist,agent_pos,state")
    u = sub.add_parser("unembed")
    u.add_argument("dataset")
    u.add_argument("out")
    args = p.parse_args()
    {"write": cmd_write, "check-export": cmd_check_export, "bench": cmd_bench, "unembed": cmd_unembed}[args.cmd](args)


if __name__ == "__main__":
    main()
