"""Franka Kitchen's single subtasks (gymnasium-robotics 1.4.2, `FrankaKitchen-v1`), rendered for
manirep, with a scripted expert from privileged state.

Task names: `kitchen:<subtask>[:<view>+<view>...][:ood-object][:ood-light][:SIZE]` (default 84)
for five single subtasks, the multi-task fine-tuning paper's with the hinge cabinet's door in
place of its left door ([`SUBTASKS`]: the joints that decide success, their goals and the handle
the expert grasps). A subtask is done when its joints are
within 0.3 of their goals, gymnasium-robotics' test.

Scenarios: gymnasium-robotics starts every episode from one arm pose and kitchen; its seed only
draws observation noise. Here the scenario's seed also places the whole kitchen (every fixture
moves together) within +-SHIFT metres of its default in x and y, so scenarios differ in what
the cameras see and where the handles are. Views: free cameras looking at the
kitchen from the front (`default`, gymnasium-robotics' own `render()` view), the left and the
right, and the model's `left_cap` / `right_cap`.
"""

import numpy as np

from . import package_versions
from .mujoco_views import SuiteCommands, Views, pack, settle, unpack
from .ood import Knobs, gymnasium_make, split_flags
from .task_names import choose_views

# subtask: (the gymnasium-robotics task the environment is made for, the joints that decide
# success and their goals, the handle site, the grasp point's offset from the site). Goals are
# gymnasium-robotics', but for the left door's: R3M's kitchen (the papers') opens the hinge
# cabinet's left door to -1.25 rad, a task gymnasium-robotics does not have.
SUBTASKS = {
    "sliding-door": ("slide cabinet", {"slide_cabinet": 0.37}, "slide_site", (0.0, 0.0, -0.07)),
    "hinge-door": ("hinge cabinet", {"left_hinge_cabinet": 0.0, "right_hinge_cabinet": 1.45}, "hinge_site2",
                   (0.0, 0.0, -0.07)),
    "left-door": ("hinge cabinet", {"left_hinge_cabinet": -1.25, "right_hinge_cabinet": 0.0}, "hinge_site1",
                  (0.0, 0.0, -0.07)),
    "light": ("light switch", {"light_switch": -0.69, "light_joint": -0.05}, "light_site", (0.0, 0.0, 0.0)),
    "microwave": ("microwave", {"microwave": -0.75}, "microhandle_site", (0.0, 0.0, 0.0)),
    "knob": ("bottom burner", {"knob_Joint_2": -0.88, "bottom_left_burner": -0.01}, "knob2_site", (0.0, -0.025, 0.0)),
}
# A subtask is done when its joints are this close to their goals (gymnasium-robotics').
DONE_WITHIN = 0.3
LOOK = [-0.2, 0.5, 2.0]
FREE = {
    "default": {"lookat": LOOK, "distance": 2.2, "azimuth": 70.0, "elevation": -35.0},
    # From the robot's left (-x) and right (+x) of the front view.
    "left": {"lookat": LOOK, "distance": 2.2, "azimuth": 45.0, "elevation": -30.0},
    "right": {"lookat": LOOK, "distance": 2.2, "azimuth": 110.0, "elevation": -30.0},
}
DEFAULT_CAMERAS = ["left", "right"]
# gymnasium-robotics' episode limit for the kitchen.
MAX_STEPS = 280
# How far the kitchen moves per scenario (metres, x and y).
SHIFT = 0.02
# Where the kitchen stands for a subtask, relative to gymnasium-robotics' placement (metres, x
# and y): another robot placement, as R3M's kitchen has one per task. The left door's handle
# is out of the arm's reach in gymnasium-robotics' placement (the hand stops 10 cm short of it,
# the elbow at its limit) and its arc ends a metre to the robot's left; 40 cm toward +x brings
# the whole arc within reach.
PLACEMENT = {"left-door": (0.4, 0.0)}
# Where a nuisance object may stand: the counter in front of the robot.
COUNTER = ((-0.55, 0.25), (0.15, 0.4), 1.6)


class KitchenEnv(SuiteCommands):
    family = "kitchen"

    def __init__(self, task, options):
        import gymnasium as gym
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
        self.task = task
        parts, flags = split_flags(task.split(":"))
        sub = parts[1] if len(parts) > 1 and parts[1] in SUBTASKS else "microwave"
        self.env = gymnasium_make("FrankaKitchen-v1", "ood-object" in flags, tasks_to_complete=[SUBTASKS[sub][0]])
        self.robot = self.env.robot_env
        self.model, self.data = self.env.model, self.env.data
        self.subtask, self.cameras, self.size, flags = choose_views(
            task, "kitchen", SUBTASKS, self.model, self.data, FREE, options, DEFAULT_CAMERAS, unit="subtask"
        )
        self.gym_task, goals, site, grasp = SUBTASKS[self.subtask]
        m = self.model
        self.goal_qpos = [int(m.jnt_qposadr[m.joint(j).id]) for j in goals]
        self.goal = np.array(list(goals.values()))
        # The expert moves the joint whose goal is furthest from its start.
        joint = max(goals, key=lambda j: abs(goals[j] - m.qpos0[m.jnt_qposadr[m.joint(j).id]]))
        self.views = Views(self.model, self.data, self.size, free=FREE)
        self.bodies = self.views.bodies
        self.knobs = Knobs(self.model, flags, COUNTER)
        self.desk = self.bodies.index("desk")
        self.desk_home = np.array(self.model.body_pos[self.desk])
        self.max_steps = min(int(options.get("max_steps", MAX_STEPS)), MAX_STEPS)
        self.expert = ArticulationExpert(self.model, self.data, joint, site, grasp, goals[joint], self.robot)
        self.active = [self.bodies[self.model.jnt_bodyid[self.model.joint(joint).id]]]
        self.seed = 0
        self.t = 0
        self.obs = None
        self.reset(0)

    # --- observation ---------------------------------------------------------------------

    def _hand(self):
        return self.data.site_xpos[self.model.site("end_effector").id]

    def observation(self, render=True):
        q, v = self.data.qpos, self.data.qvel
        # End-effector position, the two finger joints, the seven arm joints.
        low = np.concatenate([self._hand(), q[7:9], q[:7]])
        # gymnasium-robotics' observation without its noise (drawing it here would move the
        # episode's noise and the joint positions the next action integrates from).
        privileged = np.concatenate([q[:9], v[:9], q[9:], v[9:]])
        return self.observed(low, privileged, render)

    def success(self):
        return bool(np.linalg.norm(self.data.qpos[self.goal_qpos] - self.goal) < DONE_WITHIN)

    def spec(self):
        low = -np.ones(9)
        return {
            "task": self.task,
            "cameras": self.cameras,
            "image_size": [self.size, self.size],
            "low_dim": 12,
            "action_dim": 9,
            "action_low": low.tolist(),
            "action_high": (-low).tolist(),
            "max_steps": self.max_steps,
            "describe": {
                "family": "kitchen",
                "env": "FrankaKitchen-v1",
                "goal_joints": dict(zip(SUBTASKS[self.subtask][1], self.goal.tolist())),
                "robot": "Franka Panda (joint velocities, 9-D: 7 arm joints and 2 fingers, scaled to [-1, 1])",
                "low_dim": ["hand_pos(3)", "finger_joints(2)", "arm_joints(7)"],
                "privileged": "gymnasium-robotics' 59-D kitchen observation without its noise (robot and object joint positions and velocities)",
                "privileged_width": 59,
                "reward": f"1 on success (the goal joints within {DONE_WITHIN} of their goals, Euclidean), else 0",
                "instances": self.bodies[1:],
                "active_instances": self.active,
                "active_ids": [self.bodies.index(n) for n in self.active],
                "cameras": {cam: {"model": "pinhole", "size": [self.size, self.size]} for cam in self.cameras},
                # Algorithm 2 on the finger joints (agent_pos[3:5]) at the hand (agent_pos[0:3]).
                "keypoints": {
                    "trace": {"key": "agent_pos", "columns": [3, 5]},
                    "position": {"key": "agent_pos", "columns": [0, 3]},
                    "epsilon": 0.001,
                },
                "scenario": f"the kitchen shifted by up to {SHIFT} m in x and y, drawn from the seed",
                "placement": "gymnasium-robotics' kitchen moved by (x, y) = {} m".format(
                    PLACEMENT.get(self.subtask, (0.0, 0.0))),
                "rendering": Views.SETTINGS + "; default, left, right are free cameras",
                # Episodes carry the expert's final frame of their scenario (goal-conditioned
                # policies and the frozen-encoder protocol).
                "goal_images": True,
                "ood": self.knobs.describe(),
                "versions": package_versions("gymnasium-robotics", "gymnasium", "mujoco", "numpy"),
            },
        }

    # --- commands ------------------------------------------------------------------------

    def place_kitchen(self):
        rng = np.random.default_rng([self.seed, 0x4B])
        shift = rng.uniform(-SHIFT, SHIFT, size=2) + PLACEMENT.get(self.subtask, (0.0, 0.0))
        self.model.body_pos[self.desk] = self.desk_home + [shift[0], shift[1], 0.0]

    def reset(self, seed):
        self.seed = int(seed)
        self.knobs.apply(self.seed)
        self.place_kitchen()
        self.env.reset(seed=self.seed)
        self.expert.reset()
        self.t = 0
        return self.observation()

    def step(self, action, render):
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self.env.step(a)
        # The expert and the renders read the state the step ended in, as after a restore.
        settle(self.model, self.data)
        self.t += 1
        success = self.success()
        done = success or self.t >= self.max_steps
        return self.observation(render), 1.0 if success else 0.0, success, done

    def get_state(self):
        """qpos, qvel, actuator targets, the constraint solver's warm start, the joint positions the next action integrates from
        (gymnasium-robotics' observed, noisy ones), the noise generator's state, the expert's
        memory, the step count and the scenario's seed (the kitchen's place and the knobs'
        draws)."""
        return pack(self._state_arrays() + [_generator_words(self.robot.np_random), self.expert.memory()],
                    [self.t, self.seed])

    def _state_arrays(self):
        d = self.data
        return [d.qpos, d.qvel, d.ctrl, d.qacc_warmstart, self.robot._last_robot_qpos]

    def set_state(self, state, render):
        words, memory = np.zeros(8), np.zeros(ArticulationExpert.MEMORY)
        self.t, self.seed = unpack(state, self._state_arrays() + [words, memory], 2, self.task)
        _set_generator_words(self.robot.np_random, words)
        self.expert.set_memory(memory)
        self.knobs.apply(self.seed)
        self.place_kitchen()
        settle(self.model, self.data)
        return self.observation(render)

    def expert_action(self):
        return np.asarray(self.expert.act(), dtype=np.float32)

def _generator_words(rng):
    """A PCG64 generator's 128-bit state and increment as eight 32-bit words (exact in f64)."""
    s = rng.bit_generator.state["state"]
    return np.array([(v >> (32 * i)) & 0xFFFFFFFF for v in (s["state"], s["inc"]) for i in range(4)], dtype=np.float64)


def _set_generator_words(rng, words):
    w = [int(x) for x in words]
    state, inc = (sum(w[j + 4 * k] << (32 * j) for j in range(4)) for k in (0, 1))
    full = rng.bit_generator.state
    full["state"] = {"state": state, "inc": inc}
    rng.bit_generator.state = full


def _skew(a):
    return np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])


class ArticulationExpert:
    """Grasps the subtask's handle and moves it along its joint until the goal.

    Phases: in front of the handle (8 cm toward the robot) with the fingers open, onto it,
    close, then move the hand with the handle (and from the start again when it slips): the
    handle's velocity for a chosen joint rate is the joint's column of the handle site's
    Jacobian (translation for doors, drawers and the switch; rotation for the knob), and the
    hand turns with a hinged handle. The hand's twist becomes joint velocities by damped least
    squares over the arm's joints that are not at a limit, with a pull toward a nominal pose in
    the null space; the action steps toward an integrated joint target, since the kitchen's
    position servos sag under gravity and a plain velocity command stalls.

    Its memory (phase, joint target, the grasp's pose) is part of the environment's state
    ([`memory`], [`set_memory`]), so that a restored episode continues as it went on.
    """

    APPROACH = np.array([0.0, -0.08, 0.0])
    SPEED = 0.25  # handle speed, m/s
    LOST = 0.04  # the hand this far from the handle has lost it, m
    # phase, closing, target, rest, start orientation, whether holding, the grasp's orientation and angle
    MEMORY = 2 + 7 + 7 + 9 + 1 + 9 + 1

    def __init__(self, model, data, joint, site, grasp, goal, robot):
        self.m, self.d, self.robot = model, data, robot
        j = model.joint(joint).id
        self.dof, self.qadr = model.jnt_dofadr[j], model.jnt_qposadr[j]
        self.site, self.hand = model.site(site).id, model.site("end_effector").id
        self.grasp, self.goal = np.asarray(grasp), goal
        self.lo, self.hi = model.jnt_range[:7, 0] + 0.05, model.jnt_range[:7, 1] - 0.05

    def reset(self):
        self.phase, self.closing = 0, 0
        self.rest = np.array(self.robot.init_qpos[:7])
        self.upright = self.d.site_xmat[self.hand].reshape(3, 3).copy()
        self.target = np.array(self.d.qpos[:7])
        self.held = None

    def memory(self):
        held, frame, angle = (1.0, *self.held) if self.held else (0.0, np.zeros((3, 3)), 0.0)
        return np.concatenate([[self.phase, self.closing], self.target, self.rest, self.upright.ravel(),
                               [held], frame.ravel(), [angle]])

    def set_memory(self, v):
        self.phase, self.closing = int(v[0]), int(v[1])
        self.target, self.rest = np.array(v[2:9]), np.array(v[9:16])
        self.upright = np.array(v[16:25]).reshape(3, 3)
        self.held = (np.array(v[26:35]).reshape(3, 3), float(v[35])) if v[25] else None

    def _jacobian(self, site):
        import mujoco

        jp, jr = np.zeros((3, self.m.nv)), np.zeros((3, self.m.nv))
        mujoco.mj_jacSite(self.m, self.d, jp, jr, site)
        return jp, jr

    @staticmethod
    def _rotation_error(want, have):
        import mujoco

        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, (want @ have.T).ravel())
        return 4.0 * q[1:] * np.sign(q[0])

    def act(self):
        d = self.d
        hand, frame = d.site_xpos[self.hand], d.site_xmat[self.hand].reshape(3, 3)
        handle = d.site_xpos[self.site] + self.grasp
        fingers, turn = 1.0, np.zeros(3)
        if self.phase == 0:
            v = 4.0 * (handle + self.APPROACH - hand)
            self.phase += np.linalg.norm(handle + self.APPROACH - hand) < 0.02
        elif self.phase == 1:
            v = 4.0 * (handle - hand)
            self.phase += np.linalg.norm(handle - hand) < 0.02
        elif self.phase == 2:
            v, fingers = 4.0 * (handle - hand), -1.0
            self.closing += 1
            self.phase += self.closing > 6
        elif np.linalg.norm(handle - hand) > self.LOST:
            # The handle slipped out of the fingers: open them and grasp it again.
            self.phase, self.closing, self.held = 0, 0, None
            v = 4.0 * (handle + self.APPROACH - hand)
        else:
            v, turn, fingers = self._follow(hand, frame, handle)
        free_axis = None
        if self.phase < 3:
            turn = self._rotation_error(self.upright, frame)
            # Free to pitch about the fingers' axis (they close the same way around a
            # vertical bar), which reaches the high handles.
            free_axis = frame[:, 1]
        action = np.zeros(9)
        action[:7] = self._joint_step(np.clip(v, -0.4, 0.4), turn, free_axis)
        action[7:] = fingers
        return action

    def _follow(self, hand, frame, handle):
        d = self.d
        if self.held is None:
            self.held = (frame.copy(), float(d.qpos[self.qadr]))
            self.rest = d.qpos[:7].copy()
        jp, jr = self._jacobian(self.site)
        move, spin = jp[:, self.dof], jr[:, self.dof]
        reach = np.linalg.norm(move)
        rate = np.sign(self.goal - d.qpos[self.qadr]) * (self.SPEED / reach if reach > 0.05 else 0.6)
        v = 4.0 * (handle - hand) + move * rate
        want = self.held[0]
        if np.linalg.norm(spin) > 1e-6:
            axis = _skew(spin / np.linalg.norm(spin))
            angle = d.qpos[self.qadr] - self.held[1]
            want = (np.eye(3) + np.sin(angle) * axis + (1 - np.cos(angle)) * axis @ axis) @ want
        return v, spin * rate + self._rotation_error(want, frame), -1.0

    def _joint_step(self, v, w, free_axis=None):
        d = self.d
        jp, jr = self._jacobian(self.hand)
        rot = np.eye(3) if free_axis is None else np.eye(3) - np.outer(free_axis, free_axis)
        full = np.vstack([jp[:, :7], rot @ jr[:, :7]])
        twist = np.concatenate([v, rot @ w])
        q = d.qpos[:7]
        free = np.ones(7, dtype=bool)
        for _ in range(3):
            jac = full * free
            qd = jac.T @ np.linalg.solve(jac @ jac.T + 1e-3 * np.eye(6), twist)
            stuck = ((q <= self.lo) & (qd < 0)) | ((q >= self.hi) & (qd > 0))
            if not stuck.any():
                break
            free &= ~stuck
        jac = full * free
        qd += (np.eye(7) - np.linalg.pinv(jac) @ jac) @ (self.rest - q)
        qd *= free
        dt = self.robot.dt
        self.target = np.clip(self.target + qd * dt, self.lo, self.hi)
        self.target = q + np.clip(self.target - q, -0.15, 0.15)
        # gymnasium-robotics scales actions by 2 rad/s.
        return np.clip((self.target - q) / dt / 2.0, -1.0, 1.0)
