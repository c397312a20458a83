"""Out-of-distribution knobs for the MuJoCo suites (the frozen-encoder paper's §4.1), as task
suffixes: `:ood-object` adds a nuisance object to the model before it is compiled and puts it at
a random place on the table each episode; `:ood-light` scales every light (and the headlight)
by a random factor each episode; both together are allowed. Both draws depend on the scenario's
seed only, so a scenario looks the same every time it is played.

The nuisance object is a box that touches nothing (no collisions: the task's physics and its
expert are unchanged), a static body appended to the world, so every other body, geom and joint
keeps its id and the state its layout.
"""

import numpy as np

NUISANCE = "manirep_nuisance"
FLAGS = ("ood-object", "ood-light")


def split_flags(parts):
    """The task name's segments without the knobs, and the knobs asked for."""
    return [p for p in parts if p not in FLAGS], {p for p in parts if p in FLAGS}


def add_nuisance(spec):
    """Append the nuisance body to a model specification (`mujoco.MjSpec`)."""
    import mujoco

    body = spec.worldbody.add_body(name=NUISANCE, pos=[0.0, 0.0, -10.0])
    body.add_geom(
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.03, 0.03, 0.03],
        rgba=[0.2, 0.5, 0.9, 1.0],
        contype=0,
        conaffinity=0,
    )


def compile_with_nuisance(path):
    """The model at `path` with the nuisance body appended."""
    import mujoco

    spec = mujoco.MjSpec.from_file(path)
    add_nuisance(spec)
    return spec.compile()


class Compiling:
    """The mujoco module, but loading models with the nuisance object appended: for simulators
    that load their model through a module reference."""

    def __init__(self, mujoco):
        self._mujoco = mujoco

    class MjModel:
        from_xml_path = staticmethod(compile_with_nuisance)

    def __getattr__(self, name):
        return getattr(self._mujoco, name)


def gymnasium_make(gym_id, nuisance, **kwargs):
    """The unwrapped gymnasium environment `gym_id`, its model compiled with the nuisance object
    appended when asked (gymnasium's MuJoCo base class loads its model through its module's
    `mujoco`)."""
    import gymnasium as gym
    import gymnasium.envs.mujoco.mujoco_env as base

    real = base.mujoco
    if nuisance:
        base.mujoco = Compiling(real)
    try:
        return gym.make(gym_id, **kwargs).unwrapped
    finally:
        base.mujoco = real


class Knobs:
    """The knobs of one environment: `region` = ((x, y) low, (x, y) high, table height) where the
    nuisance object may stand."""

    def __init__(self, model, flags, region):
        import mujoco

        self.model, self.flags, self.region = model, set(flags), region
        self.light = (np.array(model.light_diffuse), np.array(model.vis.headlight.diffuse))
        self.body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, NUISANCE) if "ood-object" in flags else -1
        if "ood-object" in self.flags and self.body < 0:
            raise ValueError("ood-object: the model was compiled without the nuisance object")
        self.geom = int(np.nonzero(model.geom_bodyid == self.body)[0][0]) if self.body >= 0 else -1

    def describe(self):
        return {
            "knobs": sorted(self.flags),
            "nuisance": NUISANCE if self.body >= 0 else None,
            "light_factor_range": [0.35, 1.6] if "ood-light" in self.flags else None,
        }

    def apply(self, seed):
        """Set the episode's nuisance pose and colour and its light, from the scenario's seed."""
        rng = np.random.default_rng([int(seed), 0x0D])
        if self.body >= 0:
            (lo, hi, z) = self.region
            xy = rng.uniform(lo, hi)
            self.model.body_pos[self.body] = [xy[0], xy[1], z + 0.03]
            self.model.geom_rgba[self.geom, :3] = rng.uniform(0.1, 0.9, size=3)
        if "ood-light" in self.flags:
            f = rng.uniform(0.35, 1.6)
            light, head = self.light
            self.model.light_diffuse[:] = np.clip(light * f, 0.0, 1.0)
            self.model.vis.headlight.diffuse[:] = np.clip(head * f, 0.0, 1.0)
