"""The LeRobot policy bridge: our evaluator's side (LeRobotPolicy) against the server's loop.

LeRobot itself is not installed in this environment (it needs Python 3.12), so the server's
``serve`` runs here in a thread over real OS pipes with a stand-in for what LeRobot's loader
returns: a policy whose chunk encodes its inputs, so the test sees that images, state and task
arrive intact and in order, that the queue re-plans every n_action_steps, that seeds reach the
server, and that errors on the far side come back as clear errors here. The real LeRobot run is
``bash scripts/lerobot_baseline.sh eval`` (docs/LEROBOT.md)."""

from __future__ import annotations

import json
import os
import threading

import numpy as np
import pytest
import torch

from trivla_min.experiments import evaluate as ev
from trivla_min.experiments import lerobot_policy as lp
from trivla_min.experiments import lerobot_server as srv

H, SIZE = 10, 64


def fake_model_dir(tmp, n_action_steps=10, size=SIZE):
    d = tmp / "pretrained_model"
    d.mkdir()
    feats = {"observation.images.static": {"type": "VISUAL", "shape": [3, size, size]},
             "observation.images.wrist": {"type": "VISUAL", "shape": [3, size, size]},
             "observation.state": {"type": "STATE", "shape": [4]}}  # fmt: skip
    cfg = {"type": "act", "chunk_size": H, "n_action_steps": n_action_steps, "input_features": feats}
    (d / "config.json").write_text(json.dumps(cfg))
    (d / "model.safetensors").write_bytes(b"weights")
    return d


class FakePolicy:
    """Chunk row k = (mean static pixel, mean wrist pixel, state[0], len(task)) / 255, + k * 1e-3;
    the last column carries a draw from torch's generator after reset (seeding check)."""

    config = type("C", (), {"type": "act"})()

    def __init__(self):
        self.resets = 0

    def reset(self):
        self.resets += 1

    def predict_action_chunk(self, batch):
        s, w = batch["observation.images.static"].mean(), batch["observation.images.wrist"].mean()
        row = torch.stack([s, w, batch["observation.state"][0, 0], torch.tensor(len(batch["task"][0]) / 255)])
        chunk = row[None].repeat(H, 1) + torch.arange(H)[:, None] * 1e-3
        chunk[:, 3] = torch.rand(())
        return chunk[None]


def pre(obs):
    return {k: (v[None] if torch.is_tensor(v) else [v]) for k, v in obs.items()}


@pytest.fixture
def bridge(tmp_path, monkeypatch):
    """A LeRobotPolicy wired to srv.serve in a thread through two OS pipes."""
    fake = FakePolicy()
    monkeypatch.setattr(srv, "load", lambda path: (fake, pre, lambda a: a))
    to_srv_r, to_srv_w = os.pipe()
    to_cli_r, to_cli_w = os.pipe()
    inp, out = os.fdopen(to_srv_r, "rb"), os.fdopen(to_cli_w, "wb")
    t = threading.Thread(target=srv.serve, args=("unused", inp, out), daemon=True)
    t.start()

    class Proc:  # what LeRobotPolicy uses of subprocess.Popen
        stdin, stdout, returncode = os.fdopen(to_srv_w, "wb"), os.fdopen(to_cli_r, "rb"), None

        def poll(self):
            return None if t.is_alive() else 0

        def wait(self, timeout=None):
            t.join(timeout)

        def kill(self):
            pass

    policy = lp.LeRobotPolicy(fake_model_dir(tmp_path), n_action_steps=5, python="/nonexistent/python")
    monkeypatch.setattr(policy, "_start", lambda: setattr(policy, "_proc", Proc()))
    yield policy, fake
    policy.close()
    t.join(5)
    for f in (inp, out, Proc.stdout):
        f.close()


def obs(static=10, wrist=20, state0=0.5):
    return {"static": np.full((SIZE, SIZE, 3), static, np.uint8), "wrist": np.full((SIZE, SIZE, 3), wrist, np.uint8),
            "state": np.array([state0, 0, 0, 0], np.float32)}  # fmt: skip


def test_observation_reaches_the_policy_intact_and_chunks_requeue(bridge):
    policy, fake = bridge
    policy.reset(seed=3)
    assert fake.resets == 1
    policy.timer.enabled = True
    first = [policy.select_action(obs(), "open the drawer") for _ in range(5)]
    np.testing.assert_allclose(first[0][:3], [10 / 255, 20 / 255, 0.5], atol=1e-6)
    np.testing.assert_allclose([a[0] - first[0][0] for a in first], np.arange(5) * 1e-3, atol=1e-6)
    assert len(policy.timer.samples["chunk"]) == 1  # 5 actions, one request
    sixth = policy.select_action(obs(static=200), "open the drawer")  # queue empty: re-plans on the new frame
    assert abs(sixth[0] - 200 / 255) < 1e-6 and len(policy.timer.samples["roundtrip"]) == 2


def test_seed_makes_the_flow_noise_repeatable(bridge):
    policy, _ = bridge
    draws = []
    for seed in (7, 7, 8):
        policy.reset(seed=seed)
        draws.append(policy.predict_action_chunk(obs(), "reach the goal")[0, 3])
    assert draws[0] == draws[1] != draws[2]


def test_actions_are_clipped_and_bad_input_is_refused(bridge):
    policy, _ = bridge
    policy.reset(seed=0)
    a = policy.predict_action_chunk(obs(state0=3.0), "reach the goal")
    assert a[:, 2].max() == 1.0  # state0 = 3 comes back as 3, clipped
    with pytest.raises(ValueError, match="'wrist': expected uint8"):
        policy.predict_action_chunk({**obs(), "wrist": np.zeros((32, 32, 3), np.uint8)}, "reach")
    with pytest.raises(ValueError, match="instruction"):
        policy.predict_action_chunk(obs(), "  ")


def test_bench_times_only_the_timed_calls(bridge):
    policy, _ = bridge
    got = lp.bench(policy, n=6, warmup=2)
    assert len(policy.timer.samples["chunk"]) == 6 and len(policy.timer.samples["roundtrip"]) == 6
    assert got["n"] == 6 and got["threads"] == 1 and got["policy"] == "act"
    assert 0 <= got["chunk_p50_ms"] <= got["chunk_p90_ms"] and got["chunk_p50_ms"] <= got["roundtrip_p90_ms"]
    with pytest.raises(ValueError, match="n >= 1"):
        lp.bench(policy, n=0)


def test_server_errors_come_back_and_the_server_stays_up(bridge, monkeypatch):
    policy, fake = bridge
    monkeypatch.setattr(fake, "predict_action_chunk", lambda b: (_ for _ in ()).throw(RuntimeError("boom")))
    with pytest.raises(RuntimeError, match="chunk: RuntimeError: boom"):
        policy.predict_action_chunk(obs(), "reach")
    policy.reset(seed=1)  # still answering


def test_directory_checks(tmp_path, monkeypatch):
    d = fake_model_dir(tmp_path)
    assert lp.is_lerobot_policy(d)
    (d / "model.json").write_text("{}")  # one of ours
    assert not lp.is_lerobot_policy(d)
    (d / "model.json").unlink()
    with pytest.raises(ValueError, match=r"n-action-steps must be in 1\.\.10"):
        lp.LeRobotPolicy(d, n_action_steps=11, python="/x")
    cfg = json.loads((d / "config.json").read_text())
    del cfg["input_features"]["observation.images.wrist"]
    (d / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="lack.*observation.images.wrist"):
        lp.LeRobotPolicy(d, python="/x")
    monkeypatch.setenv("LEROBOT_ENV", str(tmp_path / "no-env"))
    (tmp_path / "b").mkdir()
    with pytest.raises(FileNotFoundError, match="no LeRobot environment"):
        lp.LeRobotPolicy(fake_model_dir(tmp_path / "b"))


def test_evaluator_takes_a_lerobot_directory(tmp_path, monkeypatch):
    d = fake_model_dir(tmp_path)
    monkeypatch.setenv("LEROBOT_ENV", str(tmp_path / "env"))
    (tmp_path / "env" / "bin").mkdir(parents=True)
    (tmp_path / "env" / "bin" / "python").write_text("")
    ev._POLICY.clear()
    p = ev._load_policy(str(d), 5)
    assert isinstance(p, lp.LeRobotPolicy) and p.config.n_action_steps == 5 and p.config.image_size == SIZE
    with pytest.raises(ValueError, match="no --video/--vlm"):
        ev._POLICY.clear()
        ev._load_policy(str(d), 5, video="runs/v")
    assert ev._sources_used(d, None, None) == {} and ev._train_seed(d) is None
    (d / "train_config.json").write_text(json.dumps({"seed": 1000}))
    assert ev._train_seed(d) == 1000
    ev._POLICY.clear()


def test_wire_format_round_trip_carries_no_pickle():
    import io

    msg = {"op": "chunk", "task": "open the drawer", "state": np.arange(4, dtype=np.float32)}
    got = lp.read_message(io.BytesIO(lp.pack(msg)))
    assert str(got["op"]) == "chunk" and str(got["task"]) == "open the drawer" and got["state"].dtype == np.float32
    with pytest.raises(EOFError, match="closed its output"):
        lp.read_message(io.BytesIO(b"\x00\x00"))
    with pytest.raises(ValueError):  # an object array would need pickle: refused on read
        buf = io.BytesIO()
        np.savez(buf, x=np.array([{"a": 1}], dtype=object))
        data = buf.getvalue()
        lp.read_message(io.BytesIO(len(data).to_bytes(8, "big") + data))
