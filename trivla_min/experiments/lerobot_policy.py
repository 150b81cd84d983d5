"""A LeRobot policy in our closed-loop evaluator: a thin adapter over a pipe to LeRobot's own Python.

LeRobot 0.6.1 needs Python >= 3.12 and torch < 2.12; this package runs on Python 3.11 with torch
2.13 (CPU). The two cannot share a process, so the LeRobot policy runs in LeRobot's environment
(``bash scripts/lerobot_baseline.sh setup``), in a child process that :class:`LeRobotPolicy`
starts (``trivla_min/experiments/lerobot_server.py``, run by that environment's Python), and the
two talk over the child's stdin and stdout. Nothing listens on a port.

    policy = LeRobotPolicy("runs/lerobot_act/checkpoints/last/pretrained_model")
    policy.reset(seed=0)
    action = policy.select_action(obs, instruction)      # obs as MetaWorldEnv gives it
    policy.close()

The adapter does only what our own policy's ``select_action`` does around the network: it asks
for one chunk, executes its first ``n_action_steps`` actions, clips them to [-1, 1], and asks
again. Everything else (LeRobot's normalisation of images, state and action, the model, its
un-normalisation) runs in LeRobot's code exactly as ``lerobot-eval`` would run it. The feature
names are those ``data_tools.export_lerobot`` writes: ``observation.images.static``,
``observation.images.wrist``, ``observation.state``, ``action``, and the task string.

``trivla-min eval --ckpt DIR`` takes such a directory (a LeRobot ``pretrained_model`` folder:
``config.json`` with a policy ``type``, ``model.safetensors``) and runs the same held-out
scene protocol, resumable per task, with the same record, as for our own checkpoints.
Latency: the ``chunk`` time is measured inside the server around the policy's forward pass (one
torch thread), so it excludes the pipe; ``roundtrip`` is what the evaluator waited, pipe included.

Wire format, each way: an 8-byte big-endian length, then an ``.npz`` archive (``numpy.savez``,
read with ``allow_pickle=False``): strings travel as numpy unicode arrays, so nothing is unpickled.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections import deque
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from trivla_min.core.utils import percentiles_ms
from trivla_min.experiments.lerobot_server import pack, read
from trivla_min.system1.latency import Timer
from trivla_min.system1.policy import VIEWS

SERVER = Path(__file__).with_name("lerobot_server.py")
DEFAULT_ENV = Path.home() / ".cache" / "trivla-min" / "lerobot-env"
FEATURES = {"static": "observation.images.static", "wrist": "observation.images.wrist", "state": "observation.state"}


def is_lerobot_policy(path: str | Path) -> bool:
    """True for a LeRobot ``pretrained_model`` directory (config.json with a policy type and
    model.safetensors) that is not one of our checkpoints (model.json)."""
    p = Path(path)
    if (p / "model.json").is_file() or not (p / "config.json").is_file() or not (p / "model.safetensors").is_file():
        return False
    try:
        return "type" in json.loads((p / "config.json").read_text())
    except (OSError, ValueError):
        return False


def lerobot_python() -> Path:
    """The Python of LeRobot's environment: ``$LEROBOT_ENV/bin/python`` (default
    ~/.cache/trivla-min/lerobot-env, where ``scripts/lerobot_baseline.sh setup`` puts it)."""
    py = Path(os.environ.get("LEROBOT_ENV", DEFAULT_ENV)) / "bin" / "python"
    if not py.is_file():
        raise FileNotFoundError(f"no LeRobot environment at {py.parent.parent}: "
                                "run bash scripts/lerobot_baseline.sh setup (or set LEROBOT_ENV)")  # fmt: skip
    return py


def read_message(stream) -> dict:
    """The next message from the server; EOFError when it has gone."""
    msg = read(stream)
    if msg is None:
        raise EOFError("the LeRobot policy server closed its output (see its error above)")
    return msg


class LeRobotPolicy:
    """A LeRobot policy behind the interface our evaluator uses (``reset``, ``select_action``,
    ``predict_action_chunk``, ``timer``, ``config.image_size`` / ``n_action_steps``)."""

    def __init__(self, path: str | Path, n_action_steps: int | None = None, python: str | Path | None = None):
        self._proc = None
        self.path = Path(path).resolve()
        if not is_lerobot_policy(self.path):
            raise FileNotFoundError(f"{self.path} is not a LeRobot pretrained_model directory "
                                    "(config.json with a policy type, model.safetensors)")  # fmt: skip
        cfg = json.loads((self.path / "config.json").read_text())
        shapes = {k: v.get("shape") for k, v in (cfg.get("input_features") or {}).items()}
        missing = [f for f in FEATURES.values() if f not in shapes]
        if missing:
            raise ValueError(f"{self.path}: the policy's inputs {sorted(shapes)} lack {missing} "
                             "(train it on an export of data_tools.export_lerobot)")  # fmt: skip
        chunk = int(cfg.get("chunk_size") or cfg.get("horizon") or cfg.get("n_action_steps") or 1)
        steps = n_action_steps or int(cfg.get("n_action_steps") or chunk)
        if not 1 <= steps <= chunk:
            raise ValueError(f"--n-action-steps must be in 1..{chunk} (the policy's chunk), got {steps}")
        size = int(shapes[FEATURES["static"]][-1])
        self.config = SimpleNamespace(type=cfg["type"], image_size=size, encoders=(), head={"chunk": chunk},
                                      n_action_steps=steps, embodiment="sawyer")  # fmt: skip
        self.timer = Timer()
        self.compute_dtype = "float32"
        self._queue: deque = deque()
        self._python = Path(python) if python else lerobot_python()

    # -- the server ------------------------------------------------------------------------

    def _start(self) -> None:
        env = dict(os.environ, HF_HUB_OFFLINE="1", OMP_NUM_THREADS="1", PYTHONNOUSERSITE="1")
        env.pop("PYTHONPATH", None)  # LeRobot's Python must not see this package's environment
        self._proc = subprocess.Popen([str(self._python), str(SERVER), str(self.path)], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, env=env)  # fmt: skip
        hello = self._call({"op": "hello"})
        if str(hello.get("status")) != "ok":
            raise RuntimeError(f"LeRobot policy server: {hello.get('error', hello)}")

    def _call(self, msg: dict) -> dict:
        if self._proc is None:
            self._start()
        if self._proc.poll() is not None:
            raise RuntimeError(f"the LeRobot policy server exited with code {self._proc.returncode}")
        self._proc.stdin.write(pack(msg))
        self._proc.stdin.flush()
        reply = read_message(self._proc.stdout)
        if "error" in reply:
            raise RuntimeError(f"LeRobot policy server: {reply['error']}")
        return reply

    def close(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            try:
                self._proc.stdin.close()
                self._proc.wait(timeout=10)
            except (OSError, subprocess.TimeoutExpired):
                self._proc.kill()
        self._proc = None

    def __del__(self):
        if getattr(self, "_proc", None) is not None:
            self.close()

    # -- the policy interface --------------------------------------------------------------

    def eval(self) -> LeRobotPolicy:
        return self

    def reset(self, seed: int | None = None, new_episode: bool = True) -> None:
        """Start an episode: empty the queue, reset LeRobot's policy and seed its torch."""
        self._queue.clear()
        self._call({"op": "reset", "seed": -1 if seed is None else int(seed)})

    def predict_action_chunk(self, obs: dict, instruction: str | None = None) -> np.ndarray:
        """One chunk (H, 4) from LeRobot's policy, un-normalised by LeRobot, clipped to [-1, 1]."""
        s = self.config.image_size
        for key in VIEWS:
            a = obs.get(key)
            if not isinstance(a, np.ndarray) or a.dtype != np.uint8 or a.shape != (s, s, 3):
                raise ValueError(f"observation {key!r}: expected uint8 ({s}, {s}, 3), got "
                                 f"{getattr(a, 'dtype', type(a).__name__)} {getattr(a, 'shape', '')}")  # fmt: skip
        instruction = instruction if instruction is not None else obs.get("instruction")
        if not isinstance(instruction, str) or not instruction.strip():
            raise ValueError(f"instruction must be a non-empty string, got {instruction!r}")
        t0 = time.perf_counter()
        reply = self._call({"op": "chunk", "static": obs["static"], "wrist": obs["wrist"],
                            "state": np.asarray(obs["state"], np.float32), "task": instruction})  # fmt: skip
        if self.timer.enabled:
            self.timer.samples["chunk"].append(float(reply["seconds"]))
            self.timer.samples["roundtrip"].append(time.perf_counter() - t0)
        chunk = np.asarray(reply["action"], np.float32)
        if chunk.ndim != 2 or chunk.shape[1] != 4:
            raise RuntimeError(f"LeRobot policy server returned actions of shape {chunk.shape}, expected (H, 4)")
        return np.clip(chunk, -1.0, 1.0)

    def select_action(self, obs: dict, instruction: str | None = None) -> np.ndarray:
        """The next action (4,): pops the current chunk; re-plans every ``n_action_steps``."""
        if not self._queue:
            self._queue.extend(self.predict_action_chunk(obs, instruction)[: self.config.n_action_steps])
        return self._queue.popleft()


def bench(p: LeRobotPolicy, n: int = 100, warmup: int = 10, seed: int = 0) -> dict:
    """Latency of one chunk of ``p`` (p50/p90 ms): ``chunk`` inside LeRobot's process on one torch
    thread (pre-processor, predict_action_chunk, post-processor), ``roundtrip`` with the pipe too.
    Random images and state: the cost does not depend on their content."""
    if n < 1 or warmup < 0:
        raise ValueError(f"need n >= 1 timed calls and warmup >= 0, got n={n}, warmup={warmup}")
    rng = np.random.default_rng(seed)
    s = p.config.image_size
    p.reset(seed=seed)
    p.timer.clear()
    for i in range(warmup + n):
        p.timer.enabled = i >= warmup
        obs = {v: rng.integers(0, 256, (s, s, 3), dtype=np.uint8) for v in VIEWS}
        obs["state"] = rng.uniform(-1, 1, 4).astype(np.float32)
        p.predict_action_chunk(obs, "reach the goal")
    p.timer.enabled = False
    out = {"policy": p.config.type, "threads": 1, "n": n}
    for part in ("chunk", "roundtrip"):
        got = percentiles_ms(p.timer.samples[part])
        out[f"{part}_p50_ms"], out[f"{part}_p90_ms"] = round(got["p50_ms"], 1), round(got["p90_ms"], 1)
    return out


if __name__ == "__main__":  # python -m trivla_min.experiments.lerobot_policy DIR [N]: chunk latency
    policy = LeRobotPolicy(sys.argv[1])
    try:
        print(json.dumps(bench(policy, int(sys.argv[2]) if len(sys.argv) > 2 else 100)))
    finally:
        policy.close()
