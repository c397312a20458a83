"""Exact optical flow of a MuJoCo scene between two states, for any camera.

Each pixel's surface point (its depth, back-projected through the camera of the first state)
moves with the geom the segmentation puts there; pixels on no geom are static world points. The
camera may move too (eye-in-hand). Cameras follow OpenCV's axes (x right, y down, z forward):
K @ inv(pose) maps a world point to (column, row) of the top-down image.
"""

import numpy as np


def rigid_flow(seen, geoms_a, geoms_b, cameras_b, size):
    """(du, dv) per pixel in top-down pixel coordinates, float32 (H, W, 2) per camera.

    `seen[cam]` = (depth (H, W) in metres, geom id per pixel or -1, (K, pose)) in the first
    state; `geoms_a` / `geoms_b` = (geom_xpos (n, 3), geom_xmat (n, 3, 3)) in each state;
    `cameras_b[cam]` = (K, pose) in the second state.
    """
    (pos_a, rot_a), (pos_b, rot_b) = geoms_a, geoms_b
    h, w = size
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    out = {}
    for cam, (depth, geom, (k, pose_a)) in seen.items():
        k_b, pose_b = cameras_b[cam]
        rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(k).T
        x = (rays * depth[..., None]) @ pose_a[:3, :3].T + pose_a[:3, 3]
        g = geom.clip(0)
        local = np.einsum("hwji,hwj->hwi", rot_a[g], x - pos_a[g])
        moved = np.einsum("hwij,hwj->hwi", rot_b[g], local) + pos_b[g]
        x_b = np.where((geom >= 0)[..., None], moved, x)
        c = (x_b - pose_b[:3, 3]) @ pose_b[:3, :3]
        p = c @ k_b.T
        flow = np.stack([p[..., 0] / p[..., 2] - u, p[..., 1] / p[..., 2] - v], -1)
        out[f"flow/{cam}"] = np.ascontiguousarray(flow, dtype=np.float32)
    return out
