"""Fetch's Push and PickAndPlace (gymnasium-robotics 1.4.2), rendered for manirep, with scripted
experts from privileged state.

Task names: `fetch:push`, `fetch:pick-and-place`, optionally `:<view>+<view>...`, the `ood-`
knobs ([`ood`]) and `:SIZE` (default 84). Scenarios: gymnasium-robotics' own seeding (`reset(seed=)` reproduces the object's
start and the goal). Views: the model's cameras and `default`, the free camera Fetch's own
`render()` shows; rendering, body ids, camera matrices and exact flow: [`Views`]. Episodes end
at success (the object within 5 cm of the goal) or after 50 steps, gymnasium-robotics' limit.
"""

import numpy as np

from . import package_versions
from .mujoco_views import SuiteCommands, Views, pack, unpack
from .ood import Compiling, Knobs, split_flags
from .task_names import choose_views

TASKS = {"push": "FetchPush-v4", "pick-and-place": "FetchPickAndPlace-v4"}
# The view of gymnasium-robotics' `render()` for Fetch (its DEFAULT_CAMERA_CONFIG).
FREE = {"default": {"lookat": [1.3, 0.75, 0.55], "distance": 2.5, "azimuth": 132.0, "elevation": -14.0}}
# The gripper camera of the model faces away from the table: not a default view.
DEFAULT_CAMERAS = ["default", "external_camera_0"]
MAX_STEPS = 50
# Where a nuisance object may stand: (x, y) bounds on the table, the table's height.
TABLE = ((1.05, 0.45), (1.55, 1.05), 0.4)


def make_fetch(gym_id, nuisance):
    """The unwrapped gymnasium-robotics environment, its model compiled with the nuisance object
    appended when asked (gymnasium-robotics loads its model through `self._mujoco`)."""
    import gymnasium as gym

    spec = gym.spec(gym_id)
    if not nuisance:
        return gym.make(gym_id).unwrapped
    cls = gym.envs.registration.load_env_creator(spec.entry_point)

    class WithNuisance(cls):
        def _initialize_simulation(self):
            real = self._mujoco
            self._mujoco = Compiling(real)
            try:
                super()._initialize_simulation()
            finally:
                self._mujoco = real

    return WithNuisance(**spec.kwargs)


class FetchEnv(SuiteCommands):
    family = "fetch"

    def __init__(self, task, options):
        import gymnasium as gym
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
        self.task = task
        family = task.split(":")[1] if ":" in task else ""
        gym_id = TASKS.get(family, "FetchPush-v4")
        flags = split_flags(task.split(":"))[1]
        self.env = make_fetch(gym_id, "ood-object" in flags)
        self.model, self.data = self.env.model, self.env.data
        family, self.cameras, self.size, flags = choose_views(
            task, "fetch", TASKS, self.model, self.data, FREE, options, DEFAULT_CAMERAS
        )
        gym_id = TASKS[family]
        self.pick = gym_id == TASKS["pick-and-place"]
        self.views = Views(self.model, self.data, self.size, free=FREE)
        self.bodies = self.views.bodies
        self.active = ["object0"]
        self.knobs = Knobs(self.model, flags, TABLE)
        self.seed = 0
        self.max_steps = min(int(options.get("max_steps", MAX_STEPS)), 200)
        self.expert = PickAndPlaceExpert() if self.pick else PushExpert()
        self.obs = None
        self.t = 0
        self.reset(0)

    # --- observation ---------------------------------------------------------------------

    def _privileged(self):
        o = self.obs
        return np.concatenate([o["observation"], o["desired_goal"]]).astype(np.float32)

    def observation(self, render=True):
        o = self.obs["observation"]
        if render:
            self.env._render_callback()  # places the goal marker
        # Gripper position and its two finger joints.
        return self.observed(np.concatenate([o[0:3], o[9:11]]), self._privileged(), render)

    def success(self):
        o = self.obs
        return bool(np.linalg.norm(o["achieved_goal"] - o["desired_goal"]) < self.env.distance_threshold)

    def spec(self):
        low = -np.ones(4)
        active = self.active
        return {
            "task": self.task,
            "cameras": self.cameras,
            "image_size": [self.size, self.size],
            "low_dim": 5,
            "action_dim": 4,
            "action_low": low.tolist(),
            "action_high": (-low).tolist(),
            "max_steps": self.max_steps,
            "describe": {
                "family": "fetch",
                "env": "FetchPickAndPlace-v4" if self.pick else "FetchPush-v4",
                "robot": "Fetch",
                "low_dim": ["grip_pos(3)", "finger_joints(2)"],
                "privileged": "Fetch's 25-D observation, then the goal (3)",
                "privileged_width": 28,
                "reward": "1 on success (object within 5 cm of the goal), else 0",
                "instances": self.bodies[1:],
                "active_instances": active,
                "active_ids": [self.bodies.index(n) for n in active],
                "cameras": {cam: {"model": "pinhole", "size": [self.size, self.size]} for cam in self.cameras},
                # Algorithm 2 on the finger joints (agent_pos[3:5]) at the gripper (agent_pos[0:3]).
                "keypoints": {
                    "trace": {"key": "agent_pos", "columns": [3, 5]},
                    "position": {"key": "agent_pos", "columns": [0, 3]},
                    "epsilon": 0.001,
                },
                "rendering": Views.SETTINGS + "; `default` is Fetch's own render view",
                # Episodes carry the expert's final frame of their scenario (goal-conditioned
                # policies and the frozen-encoder protocol).
                "goal_images": True,
                "ood": self.knobs.describe(),
                "versions": package_versions("gymnasium-robotics", "gymnasium", "mujoco", "numpy"),
            },
        }

    # --- commands ------------------------------------------------------------------------

    def reset(self, seed):
        self.seed = int(seed)
        self.knobs.apply(self.seed)
        self.obs, _ = self.env.reset(seed=self.seed)
        self.expert.reset()
        self.t = 0
        return self.observation()

    def step(self, action, render):
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self.obs, _, _, _, _ = self.env.step(a)
        self.t += 1
        success = self.success()
        done = success or self.t >= self.max_steps
        return self.observation(render), 1.0 if success else 0.0, success, done

    def get_state(self):
        """qpos, qvel, mocap pose, the goal, the step count and the scenario's seed (the knobs'
        draws)."""
        return pack(self._state_arrays(), [self.t, self.seed])

    def _state_arrays(self):
        d = self.data
        return [d.qpos, d.qvel, d.mocap_pos, d.mocap_quat, self.env.goal]

    def set_state(self, state, render):
        import mujoco

        self.t, self.seed = unpack(state, self._state_arrays(), 2, self.task)
        self.knobs.apply(self.seed)
        mujoco.mj_forward(self.model, self.data)
        self.obs = self.env._get_obs()
        return self.observation(render)

    def render(self, cameras, segmentation, depth):
        self.env._render_callback()  # places the goal marker
        return super().render(cameras, segmentation, depth)

    def expert_action(self):
        o = self.obs
        return np.asarray(self.expert.act(o["observation"], o["desired_goal"]), dtype=np.float32)

def toward(grip, target, gain=10.0):
    """A position action moving the gripper toward `target` (Fetch scales actions by 5 cm)."""
    return np.clip((np.asarray(target) - grip) * gain, -1.0, 1.0)


class PickAndPlaceExpert:
    """Above the object with the fingers open, down, close, then to the goal."""

    def reset(self):
        self.closed_for = 0

    def act(self, o, goal):
        grip, obj = o[0:3], o[3:6]
        above = obj + np.array([0.0, 0.0, 0.05])
        if self.closed_for == 0:
            if np.linalg.norm(grip[:2] - obj[:2]) > 0.01 and grip[2] < above[2] - 0.01:
                return np.append(toward(grip, [grip[0], grip[1], above[2]]), 1.0)
            if np.linalg.norm(grip[:2] - obj[:2]) > 0.01:
                return np.append(toward(grip, above), 1.0)
            if grip[2] - obj[2] > 0.01:
                return np.append(toward(grip, obj), 1.0)
        if self.closed_for < 3:
            self.closed_for += 1
            return np.array([0.0, 0.0, 0.0, -1.0])
        return np.append(toward(grip, goal), -1.0)


class PushExpert:
    """Behind the object (seen from the goal), down to its height, then through it to the goal."""

    def reset(self):
        self.pushing = False

    def act(self, o, goal):
        grip, obj = o[0:3], o[3:6]
        d = goal[:2] - obj[:2]
        n = np.linalg.norm(d)
        u = d / n if n > 1e-6 else np.array([1.0, 0.0])
        behind = np.array([*(obj[:2] - 0.06 * u), obj[2]])
        if not self.pushing:
            if np.linalg.norm(grip[:2] - behind[:2]) > 0.015:
                lift = max(grip[2], obj[2] + 0.08)
                if abs(grip[2] - lift) > 0.01 and np.linalg.norm(grip[:2] - behind[:2]) > 0.05:
                    return np.append(toward(grip, [grip[0], grip[1], lift]), -1.0)
                return np.append(toward(grip, [behind[0], behind[1], lift]), -1.0)
            if grip[2] - obj[2] > 0.01:
                return np.append(toward(grip, behind), -1.0)
            self.pushing = True
        target = np.array([*(goal[:2] - 0.02 * u), obj[2]])
        return np.append(toward(grip, target, gain=6.0), -1.0)
