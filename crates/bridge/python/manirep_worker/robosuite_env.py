"""robosuite's tasks for seed 000, rendered the way manirep needs them.

Physics and control are robosuite's (Panda, OSC_POSE, 20 Hz). Cameras are rendered here rather
than through robosuite's observables, so that a step renders only what was asked for: RGB for
the policy, instance segmentation and depth only when ground truth is wanted. Render settings
for speed on CPU: no multisampling, an 84 x 84 offscreen buffer. Images are flipped to
top-down rows; camera matrices follow OpenCV's axes (x right, y down, z forward), so that
K @ inv(extrinsic) maps a world point to (column, row) of the top-down image.
"""

import numpy as np

from . import package_versions
from .protocol import Array
from .rigid_flow import rigid_flow

CAMERAS = ["agentview", "robot0_eye_in_hand"]
# Seed 000's render size; a task name may end in another (`robosuite:square:48`), rendered
# natively at that size (cheaper than 84 x 84 and resizing).
SIZE = 84

TASKS = {
    "robosuite:square": {"env": "NutAssemblySquare", "shadows": False, "clutter": False},
    "robosuite:square:shadow": {"env": "NutAssemblySquare", "shadows": True, "clutter": False},
    # PickPlace with every object on the table; only the can counts (PickPlaceCan removes the rest).
    "robosuite:can:clutter-shadow": {"env": "PickPlace", "shadows": True, "clutter": True},
}

# Layout of the privileged vector (manirep's failure classification reads it by position).
PRIVILEGED = [
    "eef_x", "eef_y", "eef_z", "gripper_opening",
    "object_x", "object_y", "object_z",
    "target_x", "target_y", "target_z",
    "grasped",
]


class RobosuiteEnv:
    def __init__(self, task, options):
        import mujoco  # noqa: F401  (before any OpenGL module, as robosuite asks)
        import robosuite

        base, _, last = task.rpartition(":")
        self.size = SIZE
        if last.isdigit() and base in TASKS:
            task_key, self.size = base, int(last)
        else:
            task_key = task
        if task_key not in TASKS or not 16 <= self.size <= 512:
            raise ValueError(f"unknown robosuite task '{task}' (tasks: {', '.join(TASKS)}, each optionally :SIZE, 16-512)")
        self.task = task
        self.conf = TASKS[task_key]
        self.max_steps = int(options.get("max_steps", 400))
        kwargs = dict(
            robots="Panda",
            has_renderer=False,
            has_offscreen_renderer=True,
            use_camera_obs=False,
            use_object_obs=True,
            control_freq=20,
            horizon=self.max_steps,
            ignore_done=True,
            hard_reset=False,  # keeps the shadow setting and costs 0.13 s instead of 1-2 s
            reward_shaping=False,
        )
        if self.conf["clutter"]:
            kwargs["single_object_mode"] = 0
        self.env = robosuite.make(self.conf["env"], **kwargs)
        self.sim = self.env.sim
        self.model = self.sim.model
        self.env.reset()
        self._tune_renderer()
        self.model._model.light_castshadow[:] = 1 if self.conf["shadows"] else 0
        names = list(self.env.model.instances_to_ids.keys())
        self.instance_names = names
        # geom id -> instance index + 1 (0 background), robosuite's "instance" convention.
        lut = np.zeros(self.model.ngeom + 1, dtype=np.int32)
        for gid, inst in self.env.model.geom_ids_to_instances.items():
            lut[gid + 1] = names.index(inst) + 1
        self.geom_to_instance = lut
        from .robosuite_expert import make_expert

        self.expert = make_expert(self)
        self.t = 0

    def _tune_renderer(self):
        ctx = self.sim._render_context_offscreen
        self.model.vis.quality.offsamples = 0
        self.model.vis.global_.offwidth = self.size
        self.model.vis.global_.offheight = self.size
        ctx.con.free()
        ctx._set_mujoco_context_and_buffers()

    # --- objects and targets -------------------------------------------------------------

    def object_name(self):
        return "Can" if self.conf["env"] == "PickPlace" else "SquareNut"

    def object_pos(self):
        env = self.env
        if self.conf["env"] == "PickPlace":
            return np.array(self.sim.data.body_xpos[env.obj_body_id["Can"]])
        sid = self.model.site_name2id("SquareNut_center_site")
        return np.array(self.sim.data.site_xpos[sid])

    def target_pos(self):
        env = self.env
        if self.conf["env"] == "PickPlace":
            return np.array(env.target_bin_placements[env.object_to_id["can"]])
        return np.array(self.sim.data.body_xpos[env.peg1_body_id])

    def active_instances(self):
        """Instance names of seed 000's active objects: the object and its target."""
        if self.conf["env"] == "PickPlace":
            return ["Can", "VisualCan"] if "VisualCan" in self.instance_names else ["Can"]
        return ["SquareNut", "peg1"]

    def grasped(self):
        env = self.env
        obj = env.objects[env.object_to_id["can"]] if self.conf["env"] == "PickPlace" else env.nuts[env.nut_to_id["square"]]
        return bool(env._check_grasp(gripper=env.robots[0].gripper, object_geoms=obj.contact_geoms))

    def success(self):
        env = self.env
        if self.conf["env"] == "PickPlace":
            env._check_success()
            return bool(env.objects_in_bins[env.object_to_id["can"]])
        return bool(env._check_success())

    # --- observation ---------------------------------------------------------------------

    def _render_rgb(self, cam):
        img = self.sim.render(camera_name=cam, width=self.size, height=self.size)
        return np.ascontiguousarray(img[::-1])

    def low_dim(self):
        obs = self.env._get_observations(force_update=True)
        return np.concatenate(
            [obs["robot0_eef_pos"], obs["robot0_eef_quat"], obs["robot0_gripper_qpos"]]
        ).astype(np.float32), obs

    def privileged(self, obs):
        q = obs["robot0_gripper_qpos"]
        return np.concatenate(
            [
                obs["robot0_eef_pos"],
                [q[0] - q[1]],
                self.object_pos(),
                self.target_pos(),
                [1.0 if self.grasped() else 0.0],
            ]
        ).astype(np.float32)

    def observation(self, render=True):
        low, obs = self.low_dim()
        # The full state rides along, so that a recorded frame can be re-rendered by replay.
        out = {"low_dim": low, "privileged": self.privileged(obs), "extra/sim_state": self.get_state()}
        if render:
            for cam in CAMERAS:
                out[f"image/{cam}"] = self._render_rgb(cam)
        return out

    def spec(self):
        low = -np.ones(7)
        return {
            "task": self.task,
            "cameras": CAMERAS,
            "image_size": [self.size, self.size],
            "low_dim": 9,
            "action_dim": 7,
            "action_low": low.tolist(),
            "action_high": (-low).tolist(),
            "max_steps": self.max_steps,
            "describe": {
                "family": "robosuite",
                "env": self.conf["env"],
                "shadows": self.conf["shadows"],
                "clutter": self.conf["clutter"],
                "robot": "Panda",
                "controller": "OSC_POSE",
                "control_freq": 20,
                "low_dim": ["eef_pos(3)", "eef_quat_xyzw(4)", "gripper_qpos(2)"],
                "privileged": PRIVILEGED,
                "privileged_width": len(PRIVILEGED),
                "instances": self.instance_names,
                "active_instances": self.active_instances(),
                # What `manirep annotate` reads: Algorithm 1's ids, and the cameras (pinhole,
                # moving with the robot for the wrist camera: matrices come per state from
                # the worker's camera_matrices, not as a fixed model here).
                "active_ids": [self.instance_names.index(n) + 1 for n in self.active_instances()],
                "cameras": {cam: {"model": "pinhole", "size": [self.size, self.size]} for cam in CAMERAS},
                # Algorithm 2 on robot0_gripper_qpos (agent_pos[7:9]) at the end effector
                # (agent_pos[0:3]); the fingers move 0.002-0.004 per step and rest below 1e-4.
                "keypoints": {
                    "trace": {"key": "agent_pos", "columns": [7, 9]},
                    "position": {"key": "agent_pos", "columns": [0, 3]},
                    "epsilon": 0.001,
                },
                "versions": package_versions("robosuite", "mujoco", "numpy"),
            },
        }

    # --- commands ------------------------------------------------------------------------

    def reset(self, seed):
        # Re-seed in place: robosuite's placement samplers hold this same generator.
        self.env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
        self.env.reset()
        self.expert.reset()
        self.t = 0
        return self.observation()

    def step(self, action, render):
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self.env.step(a)
        # mj_step leaves positions computed before its last integration; recompute them so the
        # observation (and a later set_state of this state) shows exactly the current state.
        self.sim.forward()
        self.t += 1
        success = self.success()
        done = success or self.t >= self.max_steps
        return self.observation(render), 1.0 if success else 0.0, success, done

    def get_state(self):
        return np.concatenate([self.sim.get_state().flatten(), [float(self.t)]])

    def set_state(self, state, render):
        s = state.numpy() if hasattr(state, "numpy") else np.asarray(state)
        self.sim.set_state_from_flattened(np.asarray(s[:-1], dtype=np.float64))
        self.sim.forward()
        self.t = int(s[-1])
        return self.observation(render)

    def render(self, cameras, segmentation, depth):
        from robosuite.utils import camera_utils

        out = {}
        for cam in cameras or CAMERAS:
            if segmentation or depth:
                rgb, dep = self.sim.render(camera_name=cam, width=self.size, height=self.size, depth=True)
                out[f"image/{cam}"] = np.ascontiguousarray(rgb[::-1])
                if depth:
                    real = camera_utils.get_real_depth_map(self.sim, dep)
                    out[f"depth/{cam}"] = np.ascontiguousarray(real[::-1]).astype(np.float32)
            else:
                out[f"image/{cam}"] = self._render_rgb(cam)
            if segmentation:
                seg = self.sim.render(camera_name=cam, width=self.size, height=self.size, segmentation=True)
                geoms = seg[::-1, :, 1].astype(np.int64)
                inst = self.geom_to_instance[np.clip(geoms + 1, 0, len(self.geom_to_instance) - 1)]
                out[f"segmentation/{cam}"] = np.ascontiguousarray(inst, dtype=np.int32)
                out[f"geoms/{cam}"] = np.ascontiguousarray(geoms, dtype=np.int32)
        return out

    def camera_matrices(self, cameras):
        from robosuite.utils import camera_utils

        out = {}
        for cam in cameras or CAMERAS:
            out[f"intrinsics/{cam}"] = camera_utils.get_camera_intrinsic_matrix(self.sim, cam, self.size, self.size)
            out[f"extrinsics/{cam}"] = camera_utils.get_camera_extrinsic_matrix(self.sim, cam)
        return out

    def expert_action(self):
        return np.asarray(self.expert.act(), dtype=np.float32)

    def call(self, name, args, arrays):
        if name == "active_ids":
            ids = [self.instance_names.index(n) + 1 for n in self.active_instances()]
            return {"ids": ids, "names": self.active_instances()}, {}
        if name == "poses":
            # Every body's world pose (for exact rigid flow between two states).
            d = self.sim.data
            return {"bodies": [self.model.body_id2name(i) for i in range(self.model.nbody)]}, {
                "xpos": np.array(d.xpos),
                "xquat": np.array(d.xquat),
                "geom_body": np.array(self.model.geom_bodyid, dtype=np.int32),
            }
        if name == "flow":
            return {}, self.rigid_flow(arrays["from"], arrays["to"], args.get("cameras"))
        raise ValueError(f"robosuite: unknown call '{name}'")

    def rigid_flow(self, state_from, state_to, cameras):
        """Exact optical flow of every pixel from state `from` to state `to` (the next frame),
        (du, dv) in top-down pixel coordinates ([`rigid_flow`])."""
        from robosuite.utils import camera_utils
        import mujoco

        cams = cameras or CAMERAS
        self.set_state(state_from, False)
        seen = {}
        # Shadows change no depth or geom id and double the render cost: off while measuring.
        shadows = self.model._model.light_castshadow.copy()
        self.model._model.light_castshadow[:] = 0
        for cam in cams:
            rgb, dep = self.sim.render(camera_name=cam, width=self.size, height=self.size, depth=True)
            depth = camera_utils.get_real_depth_map(self.sim, dep)[::-1].astype(np.float64)
            seg = self.sim.render(camera_name=cam, width=self.size, height=self.size, segmentation=True)[::-1]
            geom = np.where(seg[..., 0] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 1], -1)
            seen[cam] = (depth, geom, self._camera(cam))
        self.model._model.light_castshadow[:] = shadows
        d = self.sim.data
        geoms_a = (np.array(d.geom_xpos), np.array(d.geom_xmat).reshape(-1, 3, 3))
        self.set_state(state_to, False)
        geoms_b = (np.array(d.geom_xpos), np.array(d.geom_xmat).reshape(-1, 3, 3))
        cameras_b = {cam: self._camera(cam) for cam in cams}
        return rigid_flow(seen, geoms_a, geoms_b, cameras_b, (self.size, self.size))

    def _camera(self, cam):
        """(intrinsics, camera pose in the world with OpenCV axes) as camera_matrices sends."""
        from robosuite.utils import camera_utils

        return (
            camera_utils.get_camera_intrinsic_matrix(self.sim, cam, self.size, self.size),
            camera_utils.get_camera_extrinsic_matrix(self.sim, cam),
        )

    def close(self):
        self.env.close()

