"""Adroit's hand tasks (gymnasium-robotics 1.4.2: `AdroitHandDoor-v1`, `-Hammer-v1`, `-Pen-v1`,
`-Relocate-v1`), rendered for manirep.

Task names: `adroit:<task>[:<view>+<view>...][:ood-object][:ood-light][:SIZE]` (default 84).
Scenarios: gymnasium-robotics' own seeding (`reset(seed=)` places the door, the nail board, the
pen's goal orientation or the ball and its target). Views: the model's cameras (`fixed`,
`vil_camera`; the pen's `view_1`..`view_5`) and `default`, the free camera of
gymnasium-robotics' own `render()`. Observations: `low_dim` the positions of the actuated joints
(the hand's proprioception, as Adroit's policies use it), `privileged` gymnasium-robotics'
observation. Success is gymnasium-robotics' `info["success"]`; episodes end at it or at
gymnasium-robotics' step limit.

There is no expert yet: no scripted controller of a 24-30 joint hand is practical, and the
experts of the frozen-encoder protocol are trained on state (`docs/SUITES.md`).
"""

import numpy as np

from . import package_versions
from .mujoco_views import SuiteCommands, Views, pack, settle, unpack
from .ood import Knobs, gymnasium_make, split_flags
from .task_names import choose_views

TASKS = {"door": "Door", "hammer": "Hammer", "pen": "Pen", "relocate": "Relocate"}
DEFAULT_CAMERAS = ["fixed", "vil_camera"]
# Where a nuisance object may stand: the table in front of the hand.
TABLE = ((-0.3, -0.25), (0.3, 0.1), 0.0)


def gym_id(task):
    return f"AdroitHand{TASKS[task]}-v1"


def free_view(env):
    """gymnasium-robotics' render camera for this task, as a free view."""
    cfg = dict(env.mujoco_renderer.default_cam_config or {})
    look = cfg.get("lookat", np.zeros(3))
    return {"default": {"lookat": list(np.asarray(look, dtype=float)), "distance": float(cfg.get("distance", 1.5)),
                        "azimuth": float(cfg.get("azimuth", 90.0)), "elevation": float(cfg.get("elevation", -45.0))}}


class AdroitEnv(SuiteCommands):
    family = "adroit"

    def __init__(self, task, options):
        import gymnasium as gym
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
        self.task = task
        parts, flags = split_flags(task.split(":"))
        name = parts[1] if len(parts) > 1 and parts[1] in TASKS else "door"
        self.env = gymnasium_make(gym_id(name), "ood-object" in flags)
        self.model, self.data = self.env.model, self.env.data
        self.free = free_view(self.env)
        self.name, self.cameras, self.size, flags = choose_views(
            task, "adroit", TASKS, self.model, self.data, self.free, options, DEFAULT_CAMERAS
        )
        self.views = Views(self.model, self.data, self.size, free=self.free)
        self.bodies = self.views.bodies
        self.knobs = Knobs(self.model, flags, TABLE)
        limit = gym.spec(gym_id(self.name)).max_episode_steps
        self.max_steps = min(int(options.get("max_steps", limit)), limit)
        m = self.model
        self.actuated = [int(m.jnt_qposadr[m.actuator_trnid[i, 0]]) for i in range(m.nu)]
        hand = {m.body(m.jnt_bodyid[m.actuator_trnid[i, 0]]).name for i in range(m.nu)}
        self.active = [self.bodies[b] for b in range(1, m.nbody) if m.body_jntnum[b] > 0 and self.bodies[b] not in hand]
        self.seed = 0
        self.t = 0
        self.obs = None
        self.success_now = False
        self.reset(0)

    # --- observation ---------------------------------------------------------------------

    def observation(self, render=True):
        return self.observed(self.data.qpos[self.actuated], self.obs, render)

    def spec(self):
        m = self.model
        return {
            "task": self.task,
            "cameras": self.cameras,
            "image_size": [self.size, self.size],
            "low_dim": len(self.actuated),
            "action_dim": int(m.nu),
            "action_low": (-np.ones(m.nu)).tolist(),
            "action_high": np.ones(m.nu).tolist(),
            "max_steps": self.max_steps,
            "describe": {
                "family": "adroit",
                "env": gym_id(self.name),
                "robot": "Adroit (ShadowHand), actuator targets scaled to [-1, 1]",
                "low_dim": [f"{m.joint(m.actuator_trnid[i, 0]).name}" for i in range(m.nu)],
                "privileged": f"gymnasium-robotics' {len(self.obs)}-D observation",
                "privileged_width": int(len(self.obs)),
                "reward": "1 on success (gymnasium-robotics' info['success']), else 0",
                "instances": self.bodies[1:],
                "active_instances": self.active,
                "active_ids": [self.bodies.index(n) for n in self.active],
                "cameras": {cam: {"model": "pinhole", "size": [self.size, self.size]} for cam in self.cameras},
                "rendering": Views.SETTINGS + "; `default` is gymnasium-robotics' render view",
                "goal_images": False,
                # No expert yet: `manirep demos` refuses the task before it writes anything.
                "expert": False,
                "ood": self.knobs.describe(),
                "versions": package_versions("gymnasium-robotics", "gymnasium", "mujoco", "numpy"),
            },
        }

    # --- commands ------------------------------------------------------------------------

    def reset(self, seed):
        self.seed = int(seed)
        self.knobs.apply(self.seed)
        self.obs, _ = self.env.reset(seed=self.seed)
        self.t = 0
        return self.observation()

    def step(self, action, render):
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self.obs, _, _, _, info = self.env.step(a)
        settle(self.model, self.data)
        self.t += 1
        success = bool(info.get("success", False))
        done = success or self.t >= self.max_steps
        return self.observation(render), 1.0 if success else 0.0, success, done

    def get_state(self):
        """qpos, qvel, the constraint solver's warm start, the model's body poses and site
        positions (the scenario's placements), the pen's lengths, the step count and the
        scenario's seed (the knobs' draws)."""
        return pack(self._state_arrays(), [self.t, self.seed])

    def _state_arrays(self):
        d, m, e = self.data, self.model, self.env
        lengths = np.array([getattr(e, "pen_length", 0.0), getattr(e, "tar_length", 0.0)])
        self._lengths = lengths
        return [d.qpos, d.qvel, d.qacc_warmstart, m.body_pos, m.body_quat, m.site_pos, lengths]

    def set_state(self, state, render):
        arrays = self._state_arrays()
        self.t, self.seed = unpack(state, arrays, 2, self.task)
        if hasattr(self.env, "pen_length"):
            self.env.pen_length, self.env.tar_length = float(self._lengths[0]), float(self._lengths[1])
        self.knobs.apply(self.seed)
        settle(self.model, self.data)
        self.obs = self.env._get_obs()
        return self.observation(render)

    def expert_action(self):
        raise ValueError(
            f"{self.task}: no expert for Adroit yet (a hand controller must be trained on state; docs/SUITES.md)"
        )

