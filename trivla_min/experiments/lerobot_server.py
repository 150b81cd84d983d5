"""The LeRobot side of :mod:`trivla_min.experiments.lerobot_policy`: runs in LeRobot's Python.

    $LEROBOT_ENV/bin/python trivla_min/experiments/lerobot_server.py PRETRAINED_MODEL_DIR

Started by ``LeRobotPolicy``, never by hand. It loads the policy and its pre/post-processors with
LeRobot's own functions (as ``lerobot-eval`` does), then answers messages on stdin until stdin
closes: ``hello``; ``reset`` (policy.reset(), torch seeded with ``seed``); ``chunk`` (one chunk of
actions for one observation, un-normalised by LeRobot's post-processor). The wire format is
written here once (``pack``, ``read``; lerobot_policy.py imports both): 8-byte big-endian length
+ ``.npz``, nothing pickled. This file imports nothing from trivla_min (that package is not
installed in LeRobot's environment), and numpy, torch and lerobot only inside its functions, so
that trivla_min's own tests can import it without LeRobot. Everything LeRobot prints goes to stderr: the protocol
owns stdout.
"""

from __future__ import annotations

import io
import os
import struct
import sys
import time


def read(stream):
    """The next message on ``stream`` as {name: array}; None when the stream ends between
    messages, EOFError when it ends inside one. The one reader of the wire format: the client
    (trivla_min.experiments.lerobot_policy) uses it too."""
    import numpy as np

    head = stream.read(8)
    if len(head) < 8:
        return None
    (n,) = struct.unpack(">Q", head)
    data = stream.read(n)
    if len(data) < n:
        raise EOFError(f"the other side sent {len(data)} of {n} bytes of a message and stopped")
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def pack(arrays: dict) -> bytes:
    """One message: length prefix + npz of the arrays (strings as unicode arrays). The one
    writer of the wire format, used by both sides."""
    import numpy as np

    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    data = buf.getvalue()
    return struct.pack(">Q", len(data)) + data


def _write(stream, arrays: dict) -> None:
    stream.write(pack(arrays))
    stream.flush()


def load(path: str):
    """(policy, preprocessor, postprocessor) of a LeRobot pretrained_model directory, on the CPU."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    cfg = PreTrainedConfig.from_pretrained(path)
    cfg.device = "cpu"
    policy = get_policy_class(cfg.type).from_pretrained(path, config=cfg)
    policy.eval()
    pre, post = make_pre_post_processors(policy_cfg=cfg, pretrained_path=path,
                                         preprocessor_overrides={"device_processor": {"device": "cpu"}})  # fmt: skip
    return policy, pre, post


def chunk(policy, pre, post, msg: dict):
    """One chunk (H, 4) for one observation: LeRobot's pre-processor (batching, normalisation),
    the policy's predict_action_chunk, LeRobot's post-processor (un-normalisation)."""
    import torch

    def image(a):  # uint8 (H, W, 3) -> float (3, H, W) in [0, 1], as LeRobotDataset gives frames
        return torch.from_numpy(a.copy()).permute(2, 0, 1).float() / 255.0

    obs = {"observation.images.static": image(msg["static"]), "observation.images.wrist": image(msg["wrist"]),
           "observation.state": torch.from_numpy(msg["state"].astype("float32")), "task": str(msg["task"])}  # fmt: skip
    with torch.inference_mode():
        t0 = time.perf_counter()
        batch = pre(obs)
        actions = policy.predict_action_chunk(batch)  # (1, H, 4), normalised
        actions = post(actions)
        seconds = time.perf_counter() - t0
    return actions[0].cpu().numpy(), seconds


def serve(path: str, inp, out) -> None:
    import torch

    torch.set_num_threads(1)
    try:
        policy, pre, post = load(path)
    except Exception as e:  # report why, then stop: the client raises with this message
        _write(out, {"error": f"could not load {path}: {type(e).__name__}: {e}"})
        return
    while (msg := read(inp)) is not None:
        op = str(msg.get("op"))
        try:
            if op == "hello":
                _write(out, {"status": "ok", "type": policy.config.type})
            elif op == "reset":
                policy.reset()
                if int(msg["seed"]) >= 0:
                    torch.manual_seed(int(msg["seed"]))
                _write(out, {"status": "ok"})
            elif op == "chunk":
                actions, seconds = chunk(policy, pre, post, msg)
                _write(out, {"action": actions, "seconds": seconds})
            else:
                _write(out, {"error": f"unknown op {op!r}"})
        except Exception as e:  # one bad request is reported, the server stays up
            _write(out, {"error": f"{op}: {type(e).__name__}: {e}"})


def main() -> int:
    if len(sys.argv) != 2:
        print("usage: lerobot_server.py PRETRAINED_MODEL_DIR (started by trivla_min's LeRobotPolicy)", file=sys.stderr)
        return 2
    out = os.fdopen(os.dup(1), "wb")  # the protocol's stdout; then fd 1 points at stderr
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    serve(sys.argv[1], sys.stdin.buffer, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
