"""Scripted experts for the robosuite tasks, from privileged state (object, target and
end-effector poses). Each is a short sequence of waypoints driven by a proportional OSC_POSE
delta controller; a stage ends when its waypoint is reached or its step budget is spent.
"""

import math

import numpy as np

# OSC_POSE maps an action of 1 to 5 cm of position and 0.5 rad of rotation per step.
POS_SCALE = 0.05
ROT_SCALE = 0.5
OPEN, CLOSE = -1.0, 1.0
# Levelling a held object turns at most this fraction of full rate (0.075 rad per step): faster
# turns shake the square nut out of the fingers (Square seeds 2, 39, 45, 46 at full rate).
LEVEL_RATE = 0.15


def _yaw_of_matrix(m):
    return math.atan2(m[1, 0], m[0, 0])


def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


class _Waypoints:
    def __init__(self, task):
        self.task = task
        self.stage = 0
        self.count = 0

    def reset(self):
        self.stage = 0
        self.count = 0

    def eef(self):
        env = self.task.env
        return np.array(self.task.sim.data.site_xpos[env.robots[0].eef_site_id["right"]])

    def eef_yaw(self):
        env = self.task.env
        m = np.array(self.task.sim.data.site_xmat[env.robots[0].eef_site_id["right"]]).reshape(3, 3)
        return _yaw_of_matrix(m)

    def move(self, goal, grip, yaw=None, gain=1.0, tol=0.01, xy_gain=None, level=None):
        """Action towards `goal`; (action, reached)."""
        delta = np.asarray(goal) - self.eef()
        gains = np.array([xy_gain or gain, xy_gain or gain, gain])
        pos = np.clip(delta / POS_SCALE * gains, -1.0, 1.0)
        rot = np.zeros(3)
        yaw_err = 0.0
        if yaw is not None:
            yaw_err = _wrap(yaw - self.eef_yaw())
            rot[2] = np.clip(yaw_err / ROT_SCALE, -1.0, 1.0)
        if level is not None:
            # Rotate about the horizontal axis that turns `level` (a body's z axis) upright.
            err = np.cross(level, [0.0, 0.0, 1.0])
            rot[:2] = np.clip(err[:2] / ROT_SCALE * 1.5, -LEVEL_RATE, LEVEL_RATE)
        reached = np.linalg.norm(delta) < tol and abs(yaw_err) < 0.05
        return np.concatenate([pos, rot, [grip]]), reached

    # Stages during which the object must be in the hand; losing it there starts over.
    CARRY = range(0)

    def act(self):
        stages = self.stages()
        if self.stage in self.CARRY and not self.task.grasped():
            self.stage, self.count = 0, 0
        if self.stage >= len(stages):
            return np.concatenate([np.zeros(6), [OPEN]])
        fn, budget = stages[self.stage]
        action, done = fn()
        self.count += 1
        if done or self.count >= budget:
            self.stage += 1
            self.count = 0
        return action

    def hold(self, grip, steps):
        """A stage that keeps still with the gripper at `grip` for `steps` steps."""
        return (lambda: (np.concatenate([np.zeros(6), [grip]]), False), steps)


class CanExpert(_Waypoints):
    """Approach, descend, close, lift, carry over the can's compartment, lower, release."""

    CARRY = range(3, 6)

    def __init__(self, task):
        super().__init__(task)
        self.yaw = None

    def reset(self):
        super().reset()
        self.yaw = None

    def clear_yaw(self):
        """In clutter, open the fingers along the side away from the nearest other object."""
        if self.yaw is None:
            env, t = self.task.env, self.task
            can = t.object_pos()
            others = [
                np.array(t.sim.data.body_xpos[env.obj_body_id[o.name]])
                for o in env.objects
                if o.name != "Can"
            ]
            if others:
                near = min(others, key=lambda p: np.linalg.norm(p[:2] - can[:2]))
                d = near - can
                # The fingers close along the gripper's x axis: keep them off the nearest neighbour.
                self.yaw = math.atan2(d[1], d[0]) + math.pi / 2
                cur = self.eef_yaw()
                self.yaw = min((self.yaw, self.yaw + math.pi, self.yaw - math.pi), key=lambda y: abs(_wrap(y - cur)))
            else:
                self.yaw = self.eef_yaw()
        return self.yaw

    def stages(self):
        t = self.task
        can = t.object_pos()
        target = t.target_pos()
        high = 1.05
        return [
            (lambda: self.move([can[0], can[1], can[2] + 0.10], OPEN, yaw=self.clear_yaw()), 60),
            (lambda: self.move([can[0], can[1], can[2] - 0.005], OPEN, yaw=self.clear_yaw(), gain=0.6, tol=0.006), 40),
            self.hold(CLOSE, 12),
            (lambda: self.move([self.eef()[0], self.eef()[1], high], CLOSE, tol=0.02), 40),
            (lambda: self.move([target[0], target[1], high], CLOSE, tol=0.015), 80),
            (lambda: self.move([target[0], target[1], target[2] + 0.08], CLOSE, gain=0.6, tol=0.015), 40),
            self.hold(OPEN, 10),
            # Robosuite counts the can as placed only once the gripper is away from it.
            (lambda: self.move([target[0], target[1], high], OPEN, tol=0.02), 30),
        ]


class SquareExpert(_Waypoints):
    """Yaw the fingers across the handle, grasp it, lift, servo the nut's centre over the square
    peg while squaring its yaw, lower slowly, release."""

    CARRY = range(3, 6)

    # Grasp this far beyond the handle's site, away from the nut: the hand's palm then clears
    # the peg's top (at the site it lands on the top in some seeds and the nut stops 5 cm down).
    OUTWARD = 0.015

    def handle(self):
        sid = self.task.model.site_name2id("SquareNut_handle_site")
        return np.array(self.task.sim.data.site_xpos[sid])

    def grasp_point(self):
        h, c = self.handle(), self.task.object_pos()
        out = (h - c) * np.array([1.0, 1.0, 0.0])
        return h + self.OUTWARD * out / max(np.linalg.norm(out), 1e-9)

    def nut_yaw(self):
        c, h = self.task.object_pos(), self.handle()
        return math.atan2(h[1] - c[1], h[0] - c[0])

    def finger_yaw(self):
        # The fingers close along the gripper's x axis (the yaw `eef_yaw` measures): turn it
        # across the handle bar, choosing the one of the two equivalent yaws nearest now.
        want = self.nut_yaw() + math.pi / 2
        cur = self.eef_yaw()
        return min((want, want + math.pi, want - math.pi), key=lambda y: abs(_wrap(y - cur)))

    def squared_yaw(self):
        """Gripper yaw that turns the nut's yaw onto the nearest multiple of 90 degrees."""
        nut = self.nut_yaw()
        snap = round(nut / (math.pi / 2)) * (math.pi / 2)
        return self.eef_yaw() + _wrap(snap - nut)

    def over_peg(self, center_z, gain=1.0, tol=0.004, level=True):
        """Servo the nut's centre to (peg x, peg y, center_z), squaring its yaw."""
        peg = self.task.target_pos()
        offset = self.eef() - self.task.object_pos()
        goal = [peg[0] + offset[0], peg[1] + offset[1], center_z + offset[2]]
        # The nut hangs tilted from its handle; level it so its hole fits over the peg.
        body = self.task.env.obj_body_id["SquareNut"]
        up = np.array(self.task.sim.data.body_xmat[body]).reshape(3, 3)[:, 2]
        return self.move(
            goal, CLOSE, yaw=self.squared_yaw(), gain=gain, tol=tol, xy_gain=2.0, level=up if level else None
        )

    def stages(self):
        t = self.task
        table = t.env.table_offset[2]
        # The peg's top, from its box geom (half-height above its body).
        peg_top = t.target_pos()[2] + 0.1
        return [
            (lambda: self.move(self.grasp_point() + [0, 0, 0.08], OPEN, yaw=self.finger_yaw()), 80),
            (lambda: self.move(self.grasp_point() + [0, 0, -0.01], OPEN, yaw=self.finger_yaw(), gain=0.6, tol=0.005), 40),
            self.hold(CLOSE, 15),
            (lambda: self.move([self.eef()[0], self.eef()[1], table + 0.25], CLOSE, gain=0.5, tol=0.02), 50),
            # Travel without levelling: rotating while carrying slows the arm to a crawl.
            (lambda: self.over_peg(peg_top + 0.07, tol=0.01, level=False), 100),
            (lambda: self.over_peg(peg_top + 0.02, gain=0.5, tol=0.003), 60),
            (lambda: self.over_peg(table + 0.01, gain=0.25, tol=0.01), 80),
            self.hold(OPEN, 10),
            (lambda: self.move(self.eef() + [0, 0, 0.05], OPEN, tol=0.02), 30),
        ]


def make_expert(task):
    return CanExpert(task) if task.conf["env"] == "PickPlace" else SquareExpert(task)
