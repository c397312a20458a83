"""Read a rerun recording back with rerun's own SDK and print, as JSON, its entity paths (less
rerun's own bookkeeping under `/__`) and the number of distinct `frame` times: what
`crates/manirep/tests/view.rs` holds against `manirep view`'s own count."""

import json
import sys

import rerun as rr
from rerun.chunk import RrdReader


def main(path):
    entities, frames = set(), set()
    for chunk in RrdReader(path).stream():
        entity = chunk.entity_path
        if entity.startswith("/__"):
            continue
        entities.add(entity)
        if "frame" in chunk.timeline_names:
            frames.update(chunk.to_record_batch().column("frame").to_pylist())
    print(json.dumps({"entities": sorted(entities), "frames": len(frames), "version": rr.__version__}))


if __name__ == "__main__":
    main(sys.argv[1])
