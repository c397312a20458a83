"""A tiny pure-Python environment (no numpy) for testing the protocol and the Rust side.

A point in the unit square moves by the action (clipped to [-0.1, 0.1] per axis) towards a
target drawn from the seed; success when within 0.05. One camera, `top`, draws the point
white and the target red on a black SIZE x SIZE image; segmentation marks the point 1 and
the target 2.
"""

import random

from .protocol import Array


class ToyEnv:
    def __init__(self, task, options):
        self.task = task
        self.size = int(options.get("size", 8))
        self.max_steps = int(options.get("max_steps", 50))
        self.pos = [0.5, 0.5]
        self.target = [0.5, 0.5]
        self.t = 0

    def spec(self):
        return {
            "task": self.task,
            "cameras": ["top"],
            "image_size": [self.size, self.size],
            "low_dim": 2,
            "action_dim": 2,
            "action_low": [-0.1, -0.1],
            "action_high": [0.1, 0.1],
            "max_steps": self.max_steps,
            "describe": {"family": "toy"},
        }

    def _pixel(self, p):
        return min(self.size - 1, int(p[1] * self.size)), min(self.size - 1, int(p[0] * self.size))

    def _image(self):
        data = bytearray(self.size * self.size * 3)
        r, c = self._pixel(self.target)
        data[(r * self.size + c) * 3] = 255
        r, c = self._pixel(self.pos)
        for k in range(3):
            data[(r * self.size + c) * 3 + k] = 255
        return Array("u8", (self.size, self.size, 3), data)

    def _segmentation(self):
        ids = [0] * (self.size * self.size)
        r, c = self._pixel(self.target)
        ids[r * self.size + c] = 2
        r, c = self._pixel(self.pos)
        ids[r * self.size + c] = 1
        return Array.from_values("i32", (self.size, self.size), ids)

    def _distance(self):
        return ((self.pos[0] - self.target[0]) ** 2 + (self.pos[1] - self.target[1]) ** 2) ** 0.5

    def observation(self, render=True):
        obs = {
            "low_dim": Array.from_values("f32", (2,), self.pos),
            "privileged": Array.from_values("f32", (4,), self.pos + self.target),
            "extra/sim_state": self.get_state(),
        }
        if render:
            obs["image/top"] = self._image()
        return obs

    def reset(self, seed):
        rng = random.Random(seed)
        self.pos = [rng.random(), rng.random()]
        self.target = [rng.random(), rng.random()]
        self.t = 0
        return self.observation()

    def step(self, action, render):
        for i in range(2):
            a = max(-0.1, min(0.1, float(action[i])))
            self.pos[i] = max(0.0, min(1.0, self.pos[i] + a))
        self.t += 1
        success = self._distance() < 0.05
        done = success or self.t >= self.max_steps
        return self.observation(render), -self._distance(), success, done

    def get_state(self):
        return Array.from_values("f64", (5,), self.pos + self.target + [float(self.t)])

    def set_state(self, state, render):
        v = state.values()
        self.pos, self.target, self.t = v[0:2], v[2:4], int(v[4])
        return self.observation(render)

    def render(self, cameras, segmentation, depth):
        out = {"image/top": self._image()}
        if segmentation:
            out["segmentation/top"] = self._segmentation()
        if depth:
            out["depth/top"] = Array.from_values("f32", (self.size, self.size), [1.0] * (self.size * self.size))
        return out

    def camera_matrices(self, cameras):
        s = float(self.size)
        return {
            "intrinsics/top": Array.from_values("f64", (3, 3), [s, 0, 0, 0, s, 0, 0, 0, 1]),
            "extrinsics/top": Array.from_values("f64", (4, 4), [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]),
        }

    def expert_action(self):
        return Array.from_values("f32", (2,), [self.target[i] - self.pos[i] for i in range(2)])

    def call(self, name, args, arrays):
        if name == "active_ids":
            return {"ids": [2]}, {}
        raise ValueError(f"toy: unknown call '{name}'")

    def close(self):
        pass
