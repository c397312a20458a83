"""The worker's request loop: one environment per process, driven over stdin/stdout.

The protocol stream is a duplicate of the original stdout; file descriptor 1 is then pointed at
stderr, so anything a simulator prints (Python or C) lands in the log manirep keeps, never in
the middle of a message.
"""

import os
import platform
import sys
import time
import traceback

from . import protocol

WORKER_VERSION = "0.1.0"

# Commands that need an environment made first.
ENV_COMMANDS = {"reset", "step", "get_state", "set_state", "render", "camera_matrices", "expert", "call"}


class Faults:
    """Fault injection for tests of manirep's recovery, in any environment's options: exit the
    process (`crash_at_step`) or hang (`hang_at_step`) before the step of that index in an
    episode; with a `marker` file, only the first time (the marker is created then), so that a
    restarted worker goes on."""

    def __init__(self, options):
        self.crash_at = options.get("crash_at_step")
        self.hang_at = options.get("hang_at_step")
        self.marker = options.get("marker")
        self.t = 0

    def _first_time(self):
        if self.marker is None:
            return True
        if os.path.exists(self.marker):
            return False
        open(self.marker, "w").close()
        return True

    def before_step(self):
        if self.crash_at is not None and self.t == int(self.crash_at) and self._first_time():
            sys.stderr.write(f"manirep_worker: crash_at_step {self.t}\n")
            sys.stderr.flush()
            os._exit(7)
        if self.hang_at is not None and self.t == int(self.hang_at) and self._first_time():
            time.sleep(3600)
        self.t += 1


def _make(task, options):
    family = task.split(":", 1)[0]
    if family == "toy":
        from .toy import ToyEnv

        return ToyEnv(task, options)
    if family == "robosuite":
        from .robosuite_env import RobosuiteEnv

        return RobosuiteEnv(task, options)
    if family == "fetch":
        from .fetch_env import FetchEnv

        return FetchEnv(task, options)
    if family == "adroit":
        from .adroit_env import AdroitEnv

        return AdroitEnv(task, options)
    if family == "kitchen":
        from .kitchen_env import KitchenEnv

        return KitchenEnv(task, options)
    if family == "metaworld":
        from .metaworld_env import MetaWorldEnv

        return MetaWorldEnv(task, options)
    raise ValueError(f"unknown worker task '{task}' (worker tasks: toy, robosuite:square, robosuite:square:shadow, robosuite:can:clutter-shadow, metaworld:<task>, fetch:push, fetch:pick-and-place, kitchen:<subtask>, adroit:<task>)")


class Server:
    def __init__(self, out):
        self.out = out
        self.env = None
        self.faults = Faults({})
        self.hdf5 = None

    def robomimic(self, path):
        """The robomimic file at `path`, kept open between requests."""
        if self.hdf5 is None or self.hdf5.path != path:
            from .robomimic_file import RobomimicFile

            if self.hdf5 is not None:
                self.hdf5.close()
            self.hdf5 = RobomimicFile(path)
        return self.hdf5

    def need_env(self):
        if self.env is None:
            raise RuntimeError("no environment: send 'make' first")
        return self.env

    def handle(self, cmd, header, arrays):
        """Returns (reply header, reply arrays)."""
        if cmd == "echo":
            reply = {k: v for k, v in header.items() if k != "cmd"}
            reply["ok"] = True
            return reply, arrays
        if cmd == "sleep":
            time.sleep(float(header.get("seconds", 1.0)))
            return {"ok": True}, {}
        if cmd == "crash":
            sys.stderr.write("manirep_worker: crashing on request\n")
            sys.stderr.flush()
            os._exit(int(header.get("code", 3)))
        if cmd == "make":
            if self.env is not None:
                self.env.close()
            self.env = _make(header["task"], header.get("options", {}))
            self.faults = Faults(header.get("options", {}))
            return {"ok": True, "spec": self.env.spec()}, {}
        if cmd == "robomimic_info":
            return {"ok": True, "info": self.robomimic(header["path"]).info()}, {}
        if cmd == "robomimic_read":
            return {"ok": True}, self.robomimic(header["path"]).read(header["demo"], header.get("obs", []))
        if cmd not in ENV_COMMANDS:
            raise ValueError(f"unknown command '{cmd}'")
        env = self.need_env()
        if cmd == "reset":
            obs = env.reset(int(header["seed"]))
            self.faults.t = 0
            return {"ok": True}, obs
        if cmd == "step":
            self.faults.before_step()
            action = arrays["action"]
            obs, reward, success, done = env.step(action.values(), bool(header.get("render", True)))
            return {"ok": True, "reward": reward, "success": success, "done": done}, obs
        if cmd == "get_state":
            return {"ok": True}, {"state": env.get_state()}
        if cmd == "set_state":
            return {"ok": True}, env.set_state(arrays["state"], bool(header.get("render", True)))
        if cmd == "render":
            return {"ok": True}, env.render(
                header.get("cameras"),
                bool(header.get("segmentation", False)),
                bool(header.get("depth", False)),
            )
        if cmd == "camera_matrices":
            return {"ok": True}, env.camera_matrices(header.get("cameras"))
        if cmd == "expert":
            return {"ok": True}, {"action": env.expert_action()}
        if cmd == "call":
            # Task-specific queries (e.g. the ids of active objects for masks).
            result, out = env.call(header["name"], header.get("args", {}), arrays)
            return {"ok": True, "result": result}, out

    def serve(self, inp):
        protocol.write_message(
            self.out,
            {
                "ok": True,
                "hello": "manirep_worker",
                "protocol": protocol.VERSION,
                "worker": WORKER_VERSION,
                "python": platform.python_version(),
            },
        )
        while True:
            try:
                header, arrays = protocol.read_message(inp)
            except EOFError:
                return 0
            cmd = header.get("cmd")
            if cmd == "close":
                if self.env is not None:
                    self.env.close()
                protocol.write_message(self.out, {"ok": True})
                return 0
            try:
                reply, out = self.handle(cmd, header, arrays)
            except Exception as exc:  # reported to manirep, the worker lives on
                reply = {
                    "ok": False,
                    "error": f"{type(exc).__name__}: {exc}",
                    "traceback": traceback.format_exc(),
                }
                out = {}
            protocol.write_message(self.out, reply, out)


def main():
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    inp = os.fdopen(os.dup(0), "rb")
    return Server(out).serve(inp)
