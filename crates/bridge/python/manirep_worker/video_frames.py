"""Frames of a video file by index, resized for a manirep store (OpenCV's FFmpeg decoder).

Run as ``python -m manirep_worker.video_frames REQUEST.json`` where the request names
``video``, the ``frames`` (0-based indices, ascending or not), the output ``size`` and the
``out`` file; each frame's shorter side is resized to ``size`` and its centre cropped to
``size`` x ``size``, RGB, and the frames are written in request order to ``out`` as raw
uint8 (N, size, size, 3). Prints one JSON object: the source's width, height, frame count and
frame rate. A frame past the end is an error naming it.
"""

import json
import sys

import cv2
import numpy as np


def main(path):
    with open(path) as f:
        req = json.load(f)
    cap = cv2.VideoCapture(req["video"])
    if not cap.isOpened():
        raise SystemExit(f"cannot open video {req['video']}")
    width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
    height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    fps = float(cap.get(cv2.CAP_PROP_FPS))
    size = int(req["size"])
    scale = size / min(width, height)
    rw, rh = max(size, round(width * scale)), max(size, round(height * scale))
    x0, y0 = (rw - size) // 2, (rh - size) // 2
    wanted = sorted(set(req["frames"]))
    got = {}
    index = -1
    for target in wanted:
        # Decode forward; seek only for a jump (seeking lands on keyframes and is slower for
        # frames close together).
        if target > index + 30 or target <= index:
            cap.set(cv2.CAP_PROP_POS_FRAMES, target)
            index = target - 1
        frame = None
        while index < target:
            ok, frame = cap.read()
            if not ok:
                raise SystemExit(f"video {req['video']}: no frame {target} (it has {count})")
            index += 1
        rgb = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
        rgb = cv2.resize(rgb, (rw, rh), interpolation=cv2.INTER_AREA)
        got[target] = rgb[y0 : y0 + size, x0 : x0 + size]
    out = np.stack([got[i] for i in req["frames"]]).astype(np.uint8)
    out.tofile(req["out"])
    print(json.dumps({"width": width, "height": height, "frames": count, "fps": fps}))


if __name__ == "__main__":
    main(sys.argv[1])
