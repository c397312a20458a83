"""MetaWorld v3's tasks (metaworld 3.1.1), one scenario per seed, rendered for manirep.

Task names: `metaworld:<task>[:<camera>+<camera>...][:SIZE]` (`metaworld:button-press` is
MetaWorld's `button-press-v3` seen by the default cameras at 84 x 84;
`metaworld:pick-place:topview+gripperPOV:224` two other views at 224 x 224).

Seeding: MetaWorld's benchmarks pre-sample 50 goal and initial configurations and ignore
`reset(seed=)`. Here the task's own environment class draws its configuration from its reset
space with the environment's generator re-seeded by the scenario's seed, so every seed is a
scenario of its own and the same seed gives the same goal and initial state. The goal is
observable (39-D observations), as MetaWorld's scripted experts need.

Rendering: MuJoCo's `Renderer` on the task's model, shadows and multisampling off (shadows are
most of the cost). MetaWorld's corner, corner2 and corner4 cameras look at the table upside
down; their images are turned by 180 degrees (and their camera matrices with them), so every
view is upright. Camera matrices follow OpenCV's axes: K @ inv(pose) maps a world point to
(column, row) of the image as served. Instance ids: MuJoCo's segmentation, each geom (or site)
mapped to its body, ids = body index (0 = world and background).
"""

import numpy as np

from . import package_versions
from .rigid_flow import rigid_flow

CAMERAS = ["topview", "corner", "corner2", "corner3", "corner4", "behindGripper", "gripperPOV"]
# Rendered upside down by MuJoCo: served turned by 180 degrees.
TURNED = {"corner", "corner2", "corner4"}
# A fixed view of the table and one that moves with the gripper, like robosuite's pair.
DEFAULT_CAMERAS = ["corner2", "gripperPOV"]
SIZE = 84
# MetaWorld truncates every episode at 500 steps (stepping past it raises).
MAX_STEPS = 500
# The robot's bodies (Sawyer) and fixtures; every other body with a joint is a task object.
ROBOT_PREFIXES = ("right_", "head", "torso", "pedestal", "base", "controller_box", "screen",
                  "hand", "rightclaw", "rightpad", "leftclaw", "leftpad", "mocap")


def task_names():
    """MetaWorld v3's task names without the version suffix."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    return [k[: -len("-v3")] for k in ALL_V3_ENVIRONMENTS]


def parse_task(task):
    """(MetaWorld environment name, cameras or None for the default, render size) of
    `metaworld:<task>[:<camera>+...][:SIZE]`."""
    parts = task.split(":")
    size, cameras = SIZE, None
    if len(parts) > 2 and parts[-1].isdigit():
        size = int(parts.pop())
    if len(parts) == 3:
        cameras = parts.pop().split("+")
    bad_cameras = cameras is not None and not all(c in CAMERAS for c in cameras)
    if len(parts) != 2 or parts[0] != "metaworld" or parts[1] not in task_names() or bad_cameras or not 16 <= size <= 512:
        raise ValueError(
            f"unknown metaworld task '{task}' (metaworld:<task>[:<camera>+...][:SIZE], SIZE 16-512; "
            f"cameras: {', '.join(CAMERAS)}; tasks: {', '.join(task_names())})"
        )
    return parts[1] + "-v3", cameras, size


class MetaWorldEnv:
    def __init__(self, task, options):
        import mujoco
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS
        from metaworld.policies import ENV_POLICY_MAP

        self.task = task
        self.name, named, self.size = parse_task(task)
        self.cameras = list(named or options.get("cameras", DEFAULT_CAMERAS))
        unknown = [c for c in self.cameras if c not in CAMERAS]
        if unknown or not self.cameras:
            raise ValueError(f"metaworld: unknown cameras {unknown} (cameras: {', '.join(CAMERAS)})")
        self.max_steps = min(int(options.get("max_steps", MAX_STEPS)), MAX_STEPS)
        env = ALL_V3_ENVIRONMENTS[self.name]()
        env._partially_observable = False
        del env.sawyer_observation_space  # a cached property of the observability
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        env._set_task_called = True
        self.env = env
        self.model, self.data = env.model, env.data
        m = self.model
        m.light_castshadow[:] = 0
        m.vis.quality.offsamples = 0
        m.vis.global_.offwidth = max(m.vis.global_.offwidth, self.size)
        m.vis.global_.offheight = max(m.vis.global_.offheight, self.size)
        self.renderer = mujoco.Renderer(m, self.size, self.size)
        self.bodies = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, i) or f"body{i}" for i in range(m.nbody)]
        self.policy = ENV_POLICY_MAP[self.name]()
        self.obs = None
        self.t = 0
        self.reset(0)

    # --- scene ---------------------------------------------------------------------------

    def active_instances(self):
        """The task's objects: bodies with a joint that are not the robot's."""
        m = self.model
        out = []
        for b in range(1, m.nbody):
            name = self.bodies[b]
            if m.body_jntnum[b] > 0 and not name.startswith(ROBOT_PREFIXES):
                out.append(name)
        return out

    def _camera(self, cam):
        """(intrinsics, camera pose in the world with OpenCV axes) of the image as served."""
        import mujoco

        m, d = self.model, self.data
        i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, cam)
        f = 0.5 * self.size / np.tan(np.deg2rad(m.cam_fovy[i]) / 2)
        k = np.array([[f, 0, self.size / 2], [0, f, self.size / 2], [0, 0, 1.0]])
        # MuJoCo's camera looks down -z with y up; OpenCV's down +z with y down. A turned
        # image also turns the camera's x and y.
        axes = np.diag([-1.0, 1.0, -1.0]) if cam in TURNED else np.diag([1.0, -1.0, -1.0])
        pose = np.eye(4)
        pose[:3, :3] = d.cam_xmat[i].reshape(3, 3) @ axes
        pose[:3, 3] = d.cam_xpos[i]
        return k, pose

    def _served(self, img, cam):
        return np.ascontiguousarray(img[::-1, ::-1] if cam in TURNED else img)

    def _render(self, cam, kind="rgb"):
        r = self.renderer
        if kind == "segmentation":
            r.enable_segmentation_rendering()
        elif kind == "depth":
            r.enable_depth_rendering()
        try:
            r.update_scene(self.data, camera=cam)
            out = r.render()
        finally:
            r.disable_segmentation_rendering()
            r.disable_depth_rendering()
        return self._served(out, cam)

    def _instances(self, seg):
        """Body index per pixel (0 background) and geom id per pixel (-1 where none)."""
        import mujoco

        m = self.model
        obj, typ = seg[..., 0], seg[..., 1]
        geom = typ == int(mujoco.mjtObj.mjOBJ_GEOM)
        site = typ == int(mujoco.mjtObj.mjOBJ_SITE)
        body = np.zeros(obj.shape, dtype=np.int32)
        body[geom] = m.geom_bodyid[obj[geom]]
        body[site] = m.site_bodyid[obj[site]]
        return body, np.where(geom, obj, -1).astype(np.int32)

    # --- observation ---------------------------------------------------------------------

    def observation(self, render=True):
        o = self.obs
        out = {
            # Hand position and gripper opening (MetaWorld's first four observation values).
            "low_dim": np.asarray(o[:4], dtype=np.float32),
            "privileged": np.asarray(o, dtype=np.float32),
            "extra/sim_state": self.get_state(),
        }
        if render:
            for cam in self.cameras:
                out[f"image/{cam}"] = self._render(cam)
        return out

    def spec(self):
        low = -np.ones(4)
        active = self.active_instances()
        return {
            "task": self.task,
            "cameras": self.cameras,
            "image_size": [self.size, self.size],
            "low_dim": 4,
            "action_dim": 4,
            "action_low": low.tolist(),
            "action_high": (-low).tolist(),
            "max_steps": self.max_steps,
            "describe": {
                "family": "metaworld",
                "env": self.name,
                "robot": "Sawyer",
                "low_dim": ["hand_pos(3)", "gripper_opening(1)"],
                "privileged": "MetaWorld's 39-D observation (goal observable)",
                "privileged_width": 39,
                "reward": "1 on success, else 0 (MetaWorld's shaped reward is not used)",
                "instances": self.bodies[1:],
                "active_instances": active,
                "active_ids": [self.bodies.index(n) for n in active],
                "cameras": {cam: {"model": "pinhole", "size": [self.size, self.size]} for cam in self.cameras},
                # Algorithm 2 on the gripper opening (agent_pos[3]) at the hand (agent_pos[0:3]).
                "keypoints": {
                    "trace": {"key": "agent_pos", "columns": [3, 4]},
                    "position": {"key": "agent_pos", "columns": [0, 3]},
                    "epsilon": 0.02,
                },
                "rendering": "MuJoCo Renderer, shadows off, no multisampling; corner, corner2, corner4 turned upright",
                "versions": package_versions("metaworld", "mujoco", "numpy"),
            },
        }

    # --- commands ------------------------------------------------------------------------

    def reset(self, seed):
        self.env.seed(int(seed))
        self.obs, _ = self.env.reset()
        self.t = 0
        return self.observation()

    def step(self, action, render):
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self.obs, _, _, _, info = self.env.step(a)
        self.t += 1
        success = bool(info["success"])
        done = success or self.t >= self.max_steps
        return self.observation(render), 1.0 if success else 0.0, success, done

    def get_state(self):
        """qpos, qvel, mocap pose, the model's site positions (the goal is a site), the goal,
        the previous hand observation MetaWorld stacks, and the step count."""
        env, d, m = self.env, self.data, self.model
        return np.concatenate([
            d.qpos, d.qvel, d.mocap_pos.ravel(), d.mocap_quat.ravel(), m.site_pos.ravel(),
            env._target_pos, env._prev_obs, [float(env.curr_path_length), float(self.t)],
        ]).astype(np.float64)

    def set_state(self, state, render):
        import mujoco

        s = state.numpy() if hasattr(state, "numpy") else np.asarray(state)
        s = np.asarray(s, dtype=np.float64)
        env, d, m = self.env, self.data, self.model
        cut = np.cumsum([m.nq, m.nv, d.mocap_pos.size, d.mocap_quat.size, m.site_pos.size, 3, 18])
        if len(s) != cut[-1] + 2:
            raise ValueError(f"metaworld: state of {len(s)} values, {self.name} has {cut[-1] + 2}")
        qpos, qvel, mpos, mquat, sites, goal, prev = np.split(s[: cut[-1]], cut[:-1])
        d.qpos[:], d.qvel[:] = qpos, qvel
        d.mocap_pos[:] = mpos.reshape(d.mocap_pos.shape)
        d.mocap_quat[:] = mquat.reshape(d.mocap_quat.shape)
        m.site_pos[:] = sites.reshape(m.site_pos.shape)
        env._target_pos = goal
        env._prev_obs = prev
        env.curr_path_length, self.t = int(s[-2]), int(s[-1])
        mujoco.mj_forward(m, d)
        self.obs = env._get_obs()
        return self.observation(render)

    def render(self, cameras, segmentation, depth):
        out = {}
        for cam in cameras or self.cameras:
            out[f"image/{cam}"] = self._render(cam)
            if segmentation:
                body, geom = self._instances(self._render(cam, "segmentation"))
                out[f"segmentation/{cam}"] = np.ascontiguousarray(body)
                out[f"geoms/{cam}"] = np.ascontiguousarray(geom)
            if depth:
                out[f"depth/{cam}"] = self._render(cam, "depth").astype(np.float32)
        return out

    def camera_matrices(self, cameras):
        out = {}
        for cam in cameras or self.cameras:
            k, pose = self._camera(cam)
            out[f"intrinsics/{cam}"], out[f"extrinsics/{cam}"] = k, pose
        return out

    def expert_action(self):
        return np.asarray(self.policy.get_action(self.obs), dtype=np.float32)

    def call(self, name, args, arrays):
        if name == "active_ids":
            names = self.active_instances()
            return {"ids": [self.bodies.index(n) for n in names], "names": names}, {}
        if name == "flow":
            return {}, self.rigid_flow(arrays["from"], arrays["to"], args.get("cameras"))
        raise ValueError(f"metaworld: unknown call '{name}'")

    def rigid_flow(self, state_from, state_to, cameras):
        """Exact optical flow from state `from` to state `to` ([`rigid_flow`])."""
        cams = cameras or self.cameras
        d = self.data
        self.set_state(state_from, False)
        seen = {}
        for cam in cams:
            _, geom = self._instances(self._render(cam, "segmentation"))
            seen[cam] = (self._render(cam, "depth").astype(np.float64), geom, self._camera(cam))
        geoms_a = (np.array(d.geom_xpos), np.array(d.geom_xmat).reshape(-1, 3, 3))
        self.set_state(state_to, False)
        geoms_b = (np.array(d.geom_xpos), np.array(d.geom_xmat).reshape(-1, 3, 3))
        cameras_b = {cam: self._camera(cam) for cam in cams}
        return rigid_flow(seen, geoms_a, geoms_b, cameras_b, (self.size, self.size))

    def close(self):
        self.renderer.close()
        self.env.close()

