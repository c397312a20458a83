"""MetaWorld v3's tasks (metaworld 3.1.1), one scenario per seed, rendered for manirep.

Task names: `metaworld:<task>[:<camera>+<camera>...][:ood-object][:ood-light][:SIZE]`
(`metaworld:button-press` is MetaWorld's `button-press-v3` seen by the default cameras at 84 x
84; `metaworld:pick-place:topview+gripperPOV:224` two other views at 224 x 224; the `ood-`
knobs: [`ood`]).

Seeding: MetaWorld's benchmarks pre-sample 50 goal and initial configurations and ignore
`reset(seed=)`. Here the task's own environment class draws its configuration from its reset
space with the environment's generator re-seeded by the scenario's seed, so every seed is a
scenario of its own and the same seed gives the same goal and initial state. The goal is
observable (39-D observations), as MetaWorld's scripted experts need.

Rendering, body ids, camera matrices and exact flow: [`Views`]. MetaWorld's corner, corner2 and
corner4 cameras look at the table upside down; they are served turned by 180 degrees (their
camera matrices with them), so every view is upright.
"""

import numpy as np

from . import package_versions
from .mujoco_views import SuiteCommands, Views, pack, unpack
from .ood import Knobs, compile_with_nuisance
from .task_names import parse_task as parse_names

CAMERAS = ["topview", "corner", "corner2", "corner3", "corner4", "behindGripper", "gripperPOV"]
# Rendered upside down by MuJoCo: served turned by 180 degrees.
TURNED = {"corner", "corner2", "corner4"}
# A fixed view of the table and one that moves with the gripper, like robosuite's pair.
DEFAULT_CAMERAS = ["corner2", "gripperPOV"]
# Where a nuisance object may stand: (x, y) bounds on the table, the table's height.
TABLE = ((-0.35, 0.45), (0.35, 0.85), 0.0)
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
    """(MetaWorld environment name, cameras or None for the default, render size, knobs) of
    `metaworld:<task>[:<camera>+...][:ood-...][:SIZE]`."""
    name, cameras, size, flags = parse_names(task, "metaworld", task_names(), CAMERAS)
    return name + "-v3", cameras, size, flags


def with_nuisance(cls):
    """`cls` compiling its model with the nuisance object appended."""
    import mujoco

    class WithNuisance(cls):
        def _initialize_simulation(self):
            model = compile_with_nuisance(self.fullpath)
            model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
            model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
            return model, mujoco.MjData(model)

    return WithNuisance


class MetaWorldEnv(SuiteCommands):
    family = "metaworld"

    def __init__(self, task, options):
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS
        from metaworld.policies import ENV_POLICY_MAP

        self.task = task
        self.name, named, self.size, flags = parse_task(task)
        self.cameras = list(named or options.get("cameras", DEFAULT_CAMERAS))
        unknown = [c for c in self.cameras if c not in CAMERAS]
        if unknown or not self.cameras:
            raise ValueError(f"metaworld: unknown cameras {unknown} (cameras: {', '.join(CAMERAS)})")
        self.max_steps = min(int(options.get("max_steps", MAX_STEPS)), MAX_STEPS)
        cls = ALL_V3_ENVIRONMENTS[self.name]
        env = (with_nuisance(cls) if "ood-object" in flags else cls)()
        env._partially_observable = False
        del env.sawyer_observation_space  # a cached property of the observability
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        env._set_task_called = True
        self.env = env
        self.model, self.data = env.model, env.data
        self.views = Views(self.model, self.data, self.size, turned=TURNED)
        self.knobs = Knobs(self.model, flags, TABLE)
        self.seed = 0
        self.bodies = self.views.bodies
        self.active = self.active_instances()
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

    # --- observation ---------------------------------------------------------------------

    def observation(self, render=True):
        # Hand position and gripper opening (MetaWorld's first four observation values).
        return self.observed(self.obs[:4], self.obs, render)

    def spec(self):
        low = -np.ones(4)
        active = self.active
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
                "rendering": Views.SETTINGS + "; corner, corner2, corner4 turned upright",
                # Episodes carry the expert's final frame of their scenario (goal-conditioned
                # policies and the frozen-encoder protocol).
                "goal_images": True,
                "ood": self.knobs.describe(),
                "versions": package_versions("metaworld", "mujoco", "numpy"),
            },
        }

    # --- commands ------------------------------------------------------------------------

    def reset(self, seed):
        self.seed = int(seed)
        self.knobs.apply(self.seed)
        self.env.seed(self.seed)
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
        """qpos, qvel, mocap pose, the model's body poses and site positions (tasks place
        fixtures and the goal there), the sites' world positions (MetaWorld writes its targets'
        after each step), the goal,
        the previous hand observation MetaWorld stacks, the step counts and the scenario's seed
        (the knobs' draws)."""
        return pack(self._state_arrays(), [self.env.curr_path_length, self.t, self.seed])

    def _state_arrays(self):
        env, d, m = self.env, self.data, self.model
        return [d.qpos, d.qvel, d.mocap_pos, d.mocap_quat, m.body_pos, m.body_quat, m.site_pos,
                d.site_xpos, env._target_pos, env._prev_obs]

    def set_state(self, state, render):
        import mujoco

        env = self.env
        env.curr_path_length, self.t, self.seed = unpack(state, self._state_arrays(), 3, self.name)
        self.knobs.apply(self.seed)
        # MetaWorld writes its target sites' world positions after each step: kept as saved
        # through the forward pass.
        sites = self.data.site_xpos.copy()
        mujoco.mj_forward(self.model, self.data)
        self.data.site_xpos[:] = sites
        self.obs = env._get_obs()
        return self.observation(render)

    def expert_action(self):
        return np.asarray(self.policy.get_action(self.obs), dtype=np.float32)

