"""Views of a MuJoCo scene for a worker environment: RGB, body ids, depth, camera matrices and
exact flow, by camera name, with MuJoCo's `Renderer` with shadows, multisampling, reflections
and the skybox off: shadows are most of the cost, reflections (which draw the scene twice) and
the skybox most of the rest (`docs/SUITES.md`). The background is then black.

A view is a named camera of the model, or a free camera given by its look-at point, distance,
azimuth and elevation (the view a suite's own `render()` shows). Views listed as turned are
served rotated by 180 degrees, their camera matrices with them. Camera matrices follow OpenCV's
axes (x right, y down, z forward): K @ inv(pose) maps a world point to (column, row) of the
image as served. Body ids: MuJoCo's segmentation, each geom or site mapped to its body (0 =
world and background).
"""

import numpy as np

from .rigid_flow import rigid_flow


def pack(arrays, tail):
    """A simulator state vector: the values of `arrays` in order, then the numbers of `tail`."""
    parts = [np.asarray(a, dtype=np.float64).ravel() for a in arrays]
    return np.concatenate(parts + [np.asarray(tail, dtype=np.float64)])


def unpack(state, arrays, tail, what):
    """Write a [`pack`]ed `state` back into `arrays` (in place, in order) and return its `tail`
    numbers as integers; a state of another length is refused naming `what`."""
    s = np.asarray(state.numpy() if hasattr(state, "numpy") else state, dtype=np.float64)
    sizes = [np.size(a) for a in arrays]
    if len(s) != sum(sizes) + tail:
        raise ValueError(f"{what}: state of {len(s)} values, expected {sum(sizes) + tail}")
    at = 0
    for a, n in zip(arrays, sizes):
        a[...] = s[at : at + n].reshape(np.shape(a))
        at += n
    return [int(v) for v in s[at:]]


def settle(model, data):
    """Positions, Jacobians and renders of the state `data` holds (MuJoCo's step leaves them one
    substep behind; a restored state needs them computed): a forward pass that keeps the
    constraint solver's warm start, so the dynamics that follow are unchanged."""
    import mujoco

    warm = np.array(data.qacc_warmstart)
    mujoco.mj_forward(model, data)
    data.qacc_warmstart[:] = warm


class Views:
    # What a suite's description says of its rendering.
    SETTINGS = "MuJoCo Renderer; shadows, multisampling, reflections and the skybox off"

    def __init__(self, model, data, size, free=None, turned=()):
        import mujoco

        self.model, self.data, self.size = model, data, size
        self.free = dict(free or {})
        self.turned = set(turned)
        model.light_castshadow[:] = 0
        model.vis.quality.offsamples = 0
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, size)
        model.vis.global_.offheight = max(model.vis.global_.offheight, size)
        self.renderer = mujoco.Renderer(model, size, size)
        for flag in (mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_SKYBOX):
            self.renderer.scene.flags[flag] = 0
        self.bodies = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, i) or f"body{i}" for i in range(model.nbody)]

    def names(self):
        """The model's named cameras, then the free views."""
        import mujoco

        m = self.model
        named = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(m.ncam)]
        return [n for n in named if n] + list(self.free)

    def _scene_camera(self, cam):
        import mujoco

        if cam not in self.free:
            return cam
        c = mujoco.MjvCamera()
        c.type = mujoco.mjtCamera.mjCAMERA_FREE
        f = self.free[cam]
        c.lookat[:], c.distance, c.azimuth, c.elevation = f["lookat"], f["distance"], f["azimuth"], f["elevation"]
        return c

    def render(self, cam, kind="rgb"):
        """RGB (H, W, 3) uint8, raw segmentation (H, W, 2) int32 or depth (H, W) in metres."""
        r = self.renderer
        if kind == "segmentation":
            r.enable_segmentation_rendering()
        elif kind == "depth":
            r.enable_depth_rendering()
        try:
            r.update_scene(self.data, camera=self._scene_camera(cam))
            out = r.render()
        finally:
            r.disable_segmentation_rendering()
            r.disable_depth_rendering()
        return np.ascontiguousarray(out[::-1, ::-1] if cam in self.turned else out)

    def instances(self, cam):
        """Body id per pixel (0 background) and geom id per pixel (-1 where none)."""
        import mujoco

        m = self.model
        seg = self.render(cam, "segmentation")
        obj, typ = seg[..., 0], seg[..., 1]
        geom = typ == int(mujoco.mjtObj.mjOBJ_GEOM)
        site = typ == int(mujoco.mjtObj.mjOBJ_SITE)
        body = np.zeros(obj.shape, dtype=np.int32)
        body[geom] = m.geom_bodyid[obj[geom]]
        body[site] = m.site_bodyid[obj[site]]
        return body, np.where(geom, obj, -1).astype(np.int32)

    def camera(self, cam):
        """(intrinsics, camera pose in the world with OpenCV axes) of the view as served."""
        import mujoco

        m, d = self.model, self.data
        if cam in self.free:
            f = self.free[cam]
            fovy = m.vis.global_.fovy
            az, el = np.deg2rad(f["azimuth"]), np.deg2rad(f["elevation"])
            forward = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
            up = np.array([-np.sin(el) * np.cos(az), -np.sin(el) * np.sin(az), np.cos(el)])
            right = np.cross(forward, up)
            # MuJoCo's camera frame: x right, y up, z backward.
            rot = np.stack([right, up, -forward], axis=1)
            pos = np.asarray(f["lookat"], dtype=np.float64) - f["distance"] * forward
        else:
            i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, cam)
            fovy = m.cam_fovy[i]
            rot, pos = d.cam_xmat[i].reshape(3, 3), d.cam_xpos[i]
        f_px = 0.5 * self.size / np.tan(np.deg2rad(fovy) / 2)
        k = np.array([[f_px, 0, self.size / 2], [0, f_px, self.size / 2], [0, 0, 1.0]])
        # To OpenCV's axes (y down, z forward); a turned image also turns x and y.
        axes = np.diag([-1.0, 1.0, -1.0]) if cam in self.turned else np.diag([1.0, -1.0, -1.0])
        pose = np.eye(4)
        pose[:3, :3] = rot @ axes
        pose[:3, 3] = pos
        return k, pose

    def matrices(self, cams):
        out = {}
        for cam in cams:
            out[f"intrinsics/{cam}"], out[f"extrinsics/{cam}"] = self.camera(cam)
        return out

    def served(self, cams, segmentation, depth):
        """The worker's `render` reply for `cams`."""
        out = {}
        for cam in cams:
            out[f"image/{cam}"] = self.render(cam)
            if segmentation:
                out[f"segmentation/{cam}"], out[f"geoms/{cam}"] = self.instances(cam)
            if depth:
                out[f"depth/{cam}"] = self.render(cam, "depth").astype(np.float32)
        return out

    def rigid_flow(self, set_state, state_from, state_to, cams):
        """Exact optical flow from state `from` to state `to` ([`rigid_flow`]); `set_state`
        brings the scene to a state without rendering."""
        d = self.data
        set_state(state_from)
        seen = {}
        for cam in cams:
            _, geom = self.instances(cam)
            seen[cam] = (self.render(cam, "depth").astype(np.float64), geom, self.camera(cam))
        geoms_a = (np.array(d.geom_xpos), np.array(d.geom_xmat).reshape(-1, 3, 3))
        set_state(state_to)
        geoms_b = (np.array(d.geom_xpos), np.array(d.geom_xmat).reshape(-1, 3, 3))
        cameras_b = {cam: self.camera(cam) for cam in cams}
        return rigid_flow(seen, geoms_a, geoms_b, cameras_b, (self.size, self.size))

    def close(self):
        self.renderer.close()


class SuiteCommands:
    """The worker commands every MuJoCo suite answers alike, for an environment with `family`,
    `views`, `cameras`, `bodies`, `active` (the active objects' body names), `env`,
    `get_state` and `set_state`."""

    def observed(self, low_dim, privileged, render):
        """The worker's observation: `low_dim`, `privileged`, the simulator state and, when
        asked, every camera's image."""
        out = {
            "low_dim": np.asarray(low_dim, dtype=np.float32),
            "privileged": np.asarray(privileged, dtype=np.float32),
            "extra/sim_state": self.get_state(),
        }
        if render:
            for cam in self.cameras:
                out[f"image/{cam}"] = self.views.render(cam)
        return out

    def render(self, cameras, segmentation, depth):
        return self.views.served(cameras or self.cameras, segmentation, depth)

    def camera_matrices(self, cameras):
        return self.views.matrices(cameras or self.cameras)

    def call(self, name, args, arrays):
        if name == "active_ids":
            return {"ids": [self.bodies.index(n) for n in self.active], "names": self.active}, {}
        if name == "flow":
            cams = args.get("cameras") or self.cameras
            return {}, self.views.rigid_flow(lambda s: self.set_state(s, False), arrays["from"], arrays["to"], cams)
        raise ValueError(f"{self.family}: unknown call '{name}'")

    def close(self):
        self.views.close()
        self.env.close()
