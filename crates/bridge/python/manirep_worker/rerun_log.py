"""Log an episode that manirep laid out as rerun entities (`crates/manirep/src/view.rs`) with
rerun's SDK: `python -m manirep_worker.rerun_log DIR`, DIR holding manifest.json and one raw
file per entity. Writes the .rrd named by `out`, or streams to the viewer at `connect`; prints
{"entities": n, "frames": n} as JSON."""

import json
import os
import sys

import numpy as np
import rerun as rr

DTYPES = {"uint8": np.uint8, "float32": np.float32}


def load(directory, entity):
    path = os.path.join(directory, entity["file"])
    return np.fromfile(path, dtype=DTYPES[entity["dtype"]]).reshape(entity["shape"])


def archetype(kind, frame):
    if kind == "rgb":
        return rr.Image(frame, color_model="RGB")
    if kind == "gray":
        return rr.Image(frame, color_model="L")
    if kind == "segmentation":
        return rr.SegmentationImage(frame)
    if kind == "points":
        shown = frame[~np.isnan(frame).any(axis=1)]
        return rr.Points2D(shown, radii=2.0)
    if kind == "scalars":
        return rr.Scalars(frame.astype(np.float64))
    raise SystemExit(f"rerun_log: unknown entity kind {kind!r}")


def main(directory):
    with open(os.path.join(directory, "manifest.json")) as f:
        m = json.load(f)
    rec = rr.RecordingStream("manirep", recording_id=None)
    rec.send_recording_name(m["recording"])
    if m.get("out"):
        rec.save(m["out"])
    else:
        rec.connect_grpc(m["connect"])
    classes = [rr.AnnotationInfo(id=i, label=name, color=tuple(color)) for i, name, color in m["classes"]]
    rec.log("/", rr.AnnotationContext(classes), static=True)
    arrays = [(e, load(directory, e)) for e in m["entities"]]
    for t in range(m["frames"]):
        rec.set_time("frame", sequence=t)
        for entity, values in arrays:
            rec.log(entity["path"], archetype(entity["kind"], values[t]))
    rec.flush()
    rec.disconnect()
    print(json.dumps({"entities": len(arrays), "frames": m["frames"]}))


if __name__ == "__main__":
    main(sys.argv[1])
