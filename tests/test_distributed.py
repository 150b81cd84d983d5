"""Data-parallel training (DistributedDataParallel, gloo) with two CPU processes.

Two processes each train on half of every global batch; they must reach the weights one process
reaches on the whole batch (float tolerance: the all-reduce sums in another order), write the
run directory from rank 0 only, and resume a killed run to the same weights."""

from __future__ import annotations

import json
import os
import socket
import sys

import pytest
import torch

# The policy without the MiniLM instruction encoder: the same training code, and no 90 MB
# model to load in every process (keeps the two-process test at seconds on 2 cores).
OVERRIDES = {"encoders": ("images",)}


def _cfg():
    from trivla_min.system1.train import TrainConfig

    return TrainConfig.preset("tiny", steps=6, batch_size=8, save_every=3, log_every=2, warmup=2)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world: int, port: int, data: str, out: str) -> None:
    """One torchrun-like process: the environment torchrun would set, then the library calls."""
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))  # fmt: skip
    torch.set_num_threads(1)
    from pathlib import Path

    import trivla_min.system1.train as pt

    writes = []
    save = pt.save_checkpoint

    def recording_save(directory, *a, **k):
        writes.append(str(Path(directory).name) + "/" + k.get("name", "model"))
        return save(directory, *a, **k)

    pt.save_checkpoint = recording_save
    try:
        full = pt.train(data, Path(out) / "full", _cfg(), OVERRIDES, quiet=True)
        assert pt.train(data, Path(out) / "resumed", _cfg(), OVERRIDES, quiet=True, stop_at=4) is None
        resumed = pt.train(data, Path(out) / "resumed", _cfg(), OVERRIDES, quiet=True)
        same = all(torch.equal(v, resumed.state_dict()[k]) for k, v in full.state_dict().items())
        Path(out, f"rank{rank}.json").write_text(json.dumps({"writes": writes, "resume_identical": same}))
    finally:
        torch.distributed.destroy_process_group()


@pytest.mark.skipif(sys.platform == "win32", reason="gloo over TCP on localhost")
def test_two_gloo_processes_match_one_process(tiny_dataset, tmp_path):
    import torch.multiprocessing as mp

    from trivla_min.core.distributed import World
    from trivla_min.system1.checkpoint import policy_from_checkpoint
    from trivla_min.system1.policy import PolicyConfig, TriVLAPolicy
    from trivla_min.system1.train import train

    mp.spawn(_worker, args=(2, _free_port(), str(tiny_dataset), str(tmp_path / "ddp")), nprocs=2, join=True)
    one = train(tiny_dataset, tmp_path / "one", _cfg(), OVERRIDES, quiet=True)
    two = policy_from_checkpoint(tmp_path / "ddp" / "full")
    assert json.loads((tmp_path / "ddp" / "full" / "model.json").read_text())["extra"]["processes"] == 2
    for k, v in one.state_dict().items():  # same global batches and noise, gradients averaged by DDP
        torch.testing.assert_close(two.state_dict()[k], v, atol=1e-5, rtol=1e-4, msg=f"weight {k} differs")
    torch.manual_seed(0)
    init = TriVLAPolicy(PolicyConfig.preset("tiny", **OVERRIDES)).state_dict()
    moved = max(float((init[k] - v).abs().max()) for k, v in one.state_dict().items() if v.is_floating_point())
    assert moved > 1e-3  # the weights compared are trained ones, not two copies of the initialisation
    r0 = json.loads((tmp_path / "ddp" / "rank0.json").read_text())
    r1 = json.loads((tmp_path / "ddp" / "rank1.json").read_text())
    assert r1["writes"] == []  # rank 1 never writes a checkpoint
    assert "full/model" in r0["writes"] and "resumed/train_state" in r0["writes"]
    assert r0["resume_identical"] and r1["resume_identical"]  # a killed 2-process run resumes exactly
    rows = [json.loads(line) for line in (tmp_path / "ddp" / "full" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [2, 4, 6]  # one metrics file, written once per interval
    assert World(1, 2).shard(8) == slice(4, 8)
    with pytest.raises(ValueError, match="divisible by the number of processes"):
        World(0, 3).shard(8)


@pytest.mark.slow
def test_train_policy_command_under_torchrun(tiny_dataset, tmp_path):
    """The command line itself under torchrun (2 CPU processes, gloo): one run directory, written
    by rank 0, with the weights of the same command run as one process."""
    import subprocess

    from trivla_min.system1.checkpoint import policy_from_checkpoint

    args = ["--data", str(tiny_dataset), "--preset", "tiny", "--steps", "3", "--device", "cpu"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "trivla_min.system1.train", *args, "--out", str(tmp_path / "two")]  # fmt: skip
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.count("saved ") == 1  # rank 0 prints, rank 1 is quiet
    single = [sys.executable, "-m", "trivla_min.system1.train", *args, "--out", str(tmp_path / "one")]
    assert subprocess.run(single, env=env, capture_output=True, timeout=300).returncode == 0
    a, b = (policy_from_checkpoint(tmp_path / r).state_dict() for r in ("one", "two"))
    for k, v in a.items():
        torch.testing.assert_close(b[k], v, atol=1e-5, rtol=1e-4, msg=f"weight {k} differs")
