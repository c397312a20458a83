"""Reading robomimic HDF5 datasets for `manirep data import robomimic` (h5py, no robomimic).

The layout (robomimic v0.3+): a `data` group with attributes `total` and `env_args` (JSON),
one group `data/demo_<i>` per demonstration holding `actions`, `states`, `rewards`, `dones`
and `obs/<key>` (attribute `num_samples`), and `mask/<filter>` arrays of demonstration names.
Errors name the file and the dataset path, so manirep can quote them as one line.
"""

import json
import re


def _demo_order(name):
    m = re.fullmatch(r"demo_(\d+)", name)
    return (0, int(m.group(1)), name) if m else (1, 0, name)


class RobomimicFile:
    def __init__(self, path):
        import h5py

        self.path = path
        try:
            self.file = h5py.File(path, "r")
        except OSError as exc:
            raise ValueError(f"{path}: not an HDF5 file ({exc})") from None
        if "data" not in self.file:
            raise ValueError(f"{path}: no 'data' group (not a robomimic dataset)")
        self.data = self.file["data"]
        self.demos = sorted(self.data.keys(), key=_demo_order)
        if not self.demos:
            raise ValueError(f"{path}: 'data' holds no demonstrations")

    def close(self):
        self.file.close()

    def info(self):
        env_args = self.data.attrs.get("env_args")
        if isinstance(env_args, bytes):
            env_args = env_args.decode()
        try:
            env_args = json.loads(env_args) if env_args is not None else None
        except ValueError:
            raise ValueError(f"{self.path}: data.attrs['env_args'] is not JSON") from None
        first = self.data[self.demos[0]]
        if "obs" not in first:
            raise ValueError(f"{self.path}: data/{self.demos[0]} has no 'obs' group")
        obs = {k: {"shape": list(v.shape[1:]), "dtype": str(v.dtype)} for k, v in first["obs"].items()}
        filters = {}
        if "mask" in self.file:
            for name, names in self.file["mask"].items():
                filters[name] = [n.decode() if isinstance(n, bytes) else str(n) for n in names[()]]
        return {
            "path": self.path,
            "demos": self.demos,
            "lengths": [int(self.data[d]["actions"].shape[0]) for d in self.demos],
            "env_args": env_args,
            "obs": obs,
            "filters": filters,
        }

    def read(self, demo, obs_keys):
        """Arrays of one demonstration: actions, states, rewards, dones and obs/<key>."""
        if demo not in self.data:
            raise ValueError(f"{self.path}: no demonstration data/{demo}")
        g = self.data[demo]
        out = {}
        for key in ["actions", "states", "rewards", "dones"] + [f"obs/{k}" for k in obs_keys]:
            if key not in g:
                raise ValueError(f"{self.path}: data/{demo}/{key} is missing")
            out[key] = g[key][()]
        return out
