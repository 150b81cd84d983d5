"""Data-parallel training of System 3 (``train-video``) and System 2 (``train-vlm``) with two CPU
processes on gloo, as tests/test_distributed.py does for the policy.

Two processes each train on half of every global batch; they must reach the weights one process
reaches (float tolerance: the all-reduce sums in another order), write nothing from rank 1, and
resume an interrupted run to identical weights."""

from __future__ import annotations

import json
import os
import socket
import sys

import pytest
import torch

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="gloo over TCP on localhost")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _StubText:
    """MiniLM's place in System 3 (no 90 MB model per process): fixed random states per text."""

    def token_states(self, texts):
        from trivla_min.core.utils import derive_seed

        g = torch.Generator().manual_seed(derive_seed("stub-text", texts[0]) % 2**31)
        return torch.randn(1, 5, 384, generator=g), torch.ones(1, 5, dtype=torch.bool)


def _stub_minilm() -> None:
    import trivla_min.system3.video as video

    video.shared_text_encoder = lambda max_length: _StubText()


def _video_cfg():
    from trivla_min.system3.train import VideoTrainConfig

    return VideoTrainConfig.preset("tiny", ae_steps=4, unet_steps=4, save_every=3)  # batches 8 and 4


def _vlm_cfg():
    from trivla_min.system2.train import VLMTrainConfig

    return VLMTrainConfig.preset("tiny")  # 6 steps of batch 8, partial checkpoints at 3


def _record_writes(module, writes: list) -> None:
    """Record every file-writing call the trainer makes (checkpoints, JSON, metrics, the lock)."""
    for name in ("save_checkpoint", "atomic_write_json", "training.ResumedLog", "DirLock"):
        owner, name = (module.training, name.split(".")[1]) if name.startswith("training.") else (module, name)
        fn = getattr(owner, name)

        def recording(*a, _fn=fn, _name=name, **k):
            writes.append(_name + ":" + str(a[0]))
            return _fn(*a, **k)

        setattr(owner, name, recording)


def _worker(rank: int, world: int, port: int, which: str, data: str, out: str) -> None:
    """One torchrun-like process: the environment torchrun would set, then the library calls."""
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))  # fmt: skip
    torch.set_num_threads(1)
    from pathlib import Path

    writes: list[str] = []
    try:
        if which == "video":
            _stub_minilm()
            import trivla_min.system3.train as vt

            _record_writes(vt, writes)
            full = vt.train_video(data, _video_cfg(), Path(out) / "full", verbose=False, log_every=1).state_dict()
            # stopped in the UNet stage (4 autoencoder + 2 UNet steps), then resumed
            assert vt.train_video(data, _video_cfg(), Path(out) / "resumed", verbose=False, stop_at=6) is None
            resumed = vt.train_video(data, _video_cfg(), Path(out) / "resumed", verbose=False).state_dict()
        else:
            import trivla_min.system2.train as vt

            _record_writes(vt, writes)
            full = vt._state(*vt.train(data, _vlm_cfg(), Path(out) / "full", log_every=2)[:2])
            assert vt.train(data, _vlm_cfg(), Path(out) / "resumed", stop_at=4) is None  # partial at 3
            resumed = vt._state(*vt.train(data, _vlm_cfg(), Path(out) / "resumed")[:2])
        same = all(torch.equal(v, resumed[k]) for k, v in full.items())
        Path(out, f"rank{rank}.json").write_text(json.dumps({"writes": writes, "resume_identical": same}))
    finally:
        torch.distributed.destroy_process_group()


def _spawn(which: str, data, out) -> tuple[dict, dict]:
    import torch.multiprocessing as mp

    mp.spawn(_worker, args=(2, _free_port(), which, str(data), str(out)), nprocs=2, join=True)
    return tuple(json.loads((out / f"rank{r}.json").read_text()) for r in (0, 1))


def _assert_same_trained_weights(one: dict, two: dict, init: dict) -> None:
    """Same global batches and noise, gradients averaged by DDP. Tolerance 1e-4, not 1e-5: a few
    parameters have a (near-)zero true gradient (attention's key bias, zero-initialised output
    convolutions), and Adam's normalised step turns the all-reduce's rounding there into a step
    of up to lr (<= 1e-4 in these runs); every other weight agrees to about 1e-6."""
    assert one.keys() == two.keys()
    for k, v in one.items():
        torch.testing.assert_close(two[k], v, atol=1e-4, rtol=1e-3, msg=f"weight {k} differs")
    close = sum(int(((two[k] - v).abs() <= 1e-5).sum()) for k, v in one.items() if v.is_floating_point())
    assert close >= 0.99 * sum(v.numel() for v in one.values() if v.is_floating_point())
    moved = max(float((init[k] - v).abs().max()) for k, v in one.items() if v.is_floating_point() and k in init)
    assert moved > 1e-3  # the weights compared are trained ones, not two copies of the initialisation


def _assert_same_losses(one, two) -> None:
    """The global batch's loss logged by rank 0 equals the one-process loss at every logged step."""

    def losses(run):
        rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
        return [r["loss"] for r in rows if "loss" in r]

    a, b = losses(one), losses(two)
    assert len(a) == len(b) >= 3
    torch.testing.assert_close(torch.tensor(b), torch.tensor(a), rtol=1e-5, atol=0)


def test_train_video_two_gloo_processes_match_one_process(tiny_dataset, tmp_path, monkeypatch):
    from trivla_min.system3.train import load_video_model, train_video
    from trivla_min.system3.video import VideoModel

    r0, r1 = _spawn("video", tiny_dataset, tmp_path / "ddp")
    monkeypatch.setattr("trivla_min.system3.video.shared_text_encoder", lambda max_length: _StubText())
    one = train_video(tiny_dataset, _video_cfg(), tmp_path / "one", verbose=False, log_every=1).state_dict()
    two = load_video_model(tmp_path / "ddp" / "full").state_dict()
    torch.manual_seed(_video_cfg().seed)
    _assert_same_trained_weights(one, two, VideoModel(_video_cfg().model).state_dict())
    _assert_same_losses(tmp_path / "one", tmp_path / "ddp" / "full")
    meta = json.loads((tmp_path / "ddp" / "full" / "model.json").read_text())
    assert meta["extra"]["processes"] == 2
    assert r1["writes"] == []  # rank 1 never writes: no checkpoint, config, metrics or lock
    assert any(w.startswith("save_checkpoint:") and w.endswith("resumed") for w in r0["writes"])
    assert r0["resume_identical"] and r1["resume_identical"]  # an interrupted 2-process run resumes exactly
    rows = [json.loads(line) for line in (tmp_path / "ddp" / "full" / "metrics.jsonl").read_text().splitlines()]
    logged = [(r["stage"], r.get("step")) for r in rows]  # log_every 1: every step of both stages, then done
    assert logged == [*(("autoencoder", i) for i in range(4)), *(("unet", i) for i in range(4)), ("done", None)]


def test_train_vlm_two_gloo_processes_match_one_process(tiny_dataset, tmp_path):
    from trivla_min.system2.train import SigLIPHead, _state, load_vlm, train
    from trivla_min.system2.vlm import VLM

    r0, r1 = _spawn("vlm", tiny_dataset, tmp_path / "ddp")
    vlm, head, metrics = train(tiny_dataset, _vlm_cfg(), tmp_path / "one", log_every=2)
    one = _state(vlm, head)
    two = _state(*load_vlm(tmp_path / "ddp" / "full")[:2])
    torch.manual_seed(_vlm_cfg().seed)
    vcfg = _vlm_cfg().vlm_config()
    _assert_same_trained_weights(one, two, _state(VLM(vcfg), SigLIPHead(vcfg.lm_width)))
    _assert_same_losses(tmp_path / "one", tmp_path / "ddp" / "full")
    assert r1["writes"] == []  # rank 1 never writes: no checkpoint, config, metrics or lock
    assert any(w.startswith("save_checkpoint:") and w.endswith("resumed") for w in r0["writes"])
    assert r0["resume_identical"] and r1["resume_identical"]  # a killed 2-process run resumes exactly
    assert not (tmp_path / "ddp" / "resumed" / "partial.json").exists()  # finished: the partial is gone
    held = json.loads((tmp_path / "ddp" / "full" / "retrieval.json").read_text())
    assert held["frames"] == metrics["frames"]  # rank 0 evaluated on the whole held-out split


def test_train_vlm_resume_is_exact_in_one_process(tiny_dataset, tmp_path):
    """A partial checkpoint keeps the batch and shift streams: a stopped one-process run resumes
    to the weights of an uninterrupted one. A partial written before that (no streams) cannot
    resume exactly, so it is refused with a clear error rather than reseeded."""
    from trivla_min.core.utils import read_json, read_jsonl
    from trivla_min.system2.train import _state, train

    full = _state(*train(tiny_dataset, _vlm_cfg(), tmp_path / "full", log_every=1)[:2])
    assert train(tiny_dataset, _vlm_cfg(), tmp_path / "resumed", stop_at=4, log_every=1) is None
    assert read_json(tmp_path / "resumed" / "partial.json")["extra"]["step"] == 3
    resumed = _state(*train(tiny_dataset, _vlm_cfg(), tmp_path / "resumed", log_every=1)[:2])
    assert all(torch.equal(v, resumed[k]) for k, v in full.items())
    logged = lambda run: [(r["step"], r.get("split")) for r in read_jsonl(tmp_path / run / "metrics.jsonl")]  # noqa: E731
    assert logged("resumed") == logged("full")  # killed after step 4 (partial at 3): each step logged once
    assert train(tiny_dataset, _vlm_cfg(), tmp_path / "old", stop_at=4) is None
    meta = read_json(tmp_path / "old" / "partial.json")
    del meta["extra"]["rng"]  # as written before the streams were saved (and before the metadata's hash)
    meta.pop("meta_sha256", None)
    (tmp_path / "old" / "partial.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="without its random streams"):
        train(tiny_dataset, _vlm_cfg(), tmp_path / "old")


def test_benches_of_system2_and_system3_take_device_and_dtype(monkeypatch, capsys):
    from trivla_min.bench import system2 as bench_system2
    from trivla_min.bench import system3 as bench_system3

    monkeypatch.setattr("trivla_min.system3.video.shared_text_encoder", lambda max_length: _StubText())
    for device, dtype in (("meta", "float32"), ("cpu", "bfloat16")):  # meta: any CPU-only tensor would raise
        argv = ["--preset", "tiny", "--n", "1", "--run", "/nonexistent", "--device", device, "--dtype", dtype]
        assert bench_system3.main(argv) == 0
        out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert (out["device"], out["dtype"]) == (device, dtype) and out["feature_shape"] == [1, 3, 32, 4, 4]
    assert bench_system2.main(["--presets", "tiny", "--layers", "1", "--n", "1", "--device", "cpu",
                               "--dtype", "bfloat16"]) == 0  # fmt: skip
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["device"] == "cpu" and {(r["dtype"], r["device"]) for r in out["rows"]} == {("bfloat16", "cpu")}
    with pytest.raises(SystemExit, match="--device"):
        bench_system3.main(["--preset", "tiny", "--device", "nonsense"])


@pytest.mark.slow
@pytest.mark.parametrize("module", ["system3.train", "system2.train"])
def test_train_video_and_vlm_commands_under_torchrun(module, tiny_dataset, tmp_path):
    """The command lines themselves under torchrun (2 CPU processes, gloo): rank 0 alone prints
    and writes, with the weights of the same command run as one process."""
    import subprocess

    from safetensors.torch import load_file

    args = ["--data", str(tiny_dataset), "--preset", "tiny", "--device", "cpu"]
    args += ["--ae-steps", "4", "--unet-steps", "4", "--eval-windows", "4"] if module == "system3.train" else []
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", f"trivla_min.{module}", *args, "--out", str(tmp_path / "two")]  # fmt: skip
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    final = "trained in" if module == "system3.train" else "held-out retrieval"
    assert done.stdout.count(final) == 1  # rank 0 prints, rank 1 is quiet
    assert (tmp_path / "two" / ("eval.json" if module == "system3.train" else "retrieval.json")).is_file()
    single = [sys.executable, "-m", f"trivla_min.{module}", *args, "--out", str(tmp_path / "one")]
    assert subprocess.run(single, env=env, capture_output=True, timeout=300).returncode == 0
    a, b = (load_file(tmp_path / r / "model.safetensors") for r in ("one", "two"))
    assert a.keys() == b.keys()
    for k, v in a.items():
        torch.testing.assert_close(b[k], v, atol=1e-4, rtol=1e-3, msg=f"weight {k} differs")
