"""The main job's parallel schedule (``trivla-min ablation --workers 2``: the trainings and every
evaluation episode as jobs of one pool) against the one-process path (``--workers 1``): the same
weights, and the same episodes, action for action (``actions_sha256`` of each episode)."""

from __future__ import annotations

import json

import pytest

TASKS = "reach,button-press-topdown"
VARIANTS = ("policy_only", "s3", "s2s3")


@pytest.fixture(scope="module")
def sources(tiny_dataset, tmp_path_factory):
    """Tiny System 3 and System 2 runs (seconds)."""
    from trivla_min.core.utils import torch_threads
    from trivla_min.system2.train import train_or_load_vlm
    from trivla_min.system3.train import VideoTrainConfig, train_or_load_video

    root = tmp_path_factory.mktemp("sources")
    with torch_threads(1):
        train_or_load_video(tiny_dataset, VideoTrainConfig.preset("tiny", ae_steps=4, unet_steps=4),
                            root / "video", verbose=False)  # fmt: skip
        train_or_load_vlm(tiny_dataset, "tiny", root / "vlm", steps=3)
    return root / "video", root / "vlm"


def _ablation(data, sources, out, workers: int):
    from trivla_min.experiments.ablation import run

    video, vlm = sources
    return run(data, video, vlm, out, variants=VARIANTS, preset="tiny", steps=4, tasks=TASKS, episodes_per_task=3,
               max_steps=15, workers=workers)  # fmt: skip


def _episodes(out, v: str) -> list[dict]:
    from trivla_min.experiments.ablation import eval_dir, run_dir

    f = eval_dir(run_dir(out, v, 0), "reach-button-press-topdown", 3, 0, 5) / "episodes.jsonl"
    return [{k: x for k, x in json.loads(line).items() if k != "seconds"} for line in f.read_text().splitlines()]


@pytest.mark.slow
def test_parallel_ablation_gives_the_sequential_weights_and_episodes(tiny_dataset, sources, tmp_path, capfd):
    from trivla_min.experiments.ablation import eval_dir, run_dir

    seq, par = tmp_path / "seq", tmp_path / "par"
    _ablation(tiny_dataset, sources, seq, workers=1)
    capfd.readouterr()
    _ablation(tiny_dataset, sources, par, workers=2)
    out = capfd.readouterr().out
    assert "[s2s3 seed 0]" in out  # the trainings ran in the pool, their lines prefixed
    for v in VARIANTS:  # one line per finished episode, printed by the worker that ran it
        assert all(f"{v} seed 0: {t} episode {i}/3: " in out for t in TASKS.split(",") for i in (1, 2, 3)), v
    for v in VARIANTS:
        a, b = run_dir(seq, v, 0), run_dir(par, v, 0)
        assert (a / "model.safetensors").read_bytes() == (b / "model.safetensors").read_bytes(), v
        eps = _episodes(seq, v)
        assert [(e["task"], e["episode"]) for e in eps] == [(t, i) for t in TASKS.split(",") for i in range(3)]
        assert _episodes(par, v) == eps, v
        ra, rb = (json.loads((eval_dir(r, "reach-button-press-topdown", 3, 0, 5) / "results.json").read_text())
                  for r in (a, b))  # fmt: skip
        assert ra["per_task"] == rb["per_task"] and ra["overall"] == rb["overall"]
    # the comparison can fail: the digest tells the policies' actions apart
    digests = {v: [e["actions_sha256"] for e in _episodes(seq, v)] for v in VARIANTS}
    assert len({tuple(d) for d in digests.values()}) == len(VARIANTS)
    assert len(set(digests["policy_only"])) == 6  # and one episode from another

    # the per-task resume files of the pool are valid: a killed evaluation reruns only what is missing
    ev = eval_dir(run_dir(par, "s3", 0), "reach-button-press-topdown", 3, 0, 5)
    keep = json.loads((ev / "tasks" / "reach.json").read_text())
    (ev / "results.json").unlink()
    (ev / "tasks" / "button-press-topdown.json").unlink()
    _ablation(tiny_dataset, sources, par, workers=2)
    out = capfd.readouterr().out
    assert "resuming: 1 of 2 tasks" in out and "s3 seed 0: reach episode" not in out
    assert "s3 seed 0: button-press-topdown episode 3/3" in out
    assert json.loads((ev / "tasks" / "reach.json").read_text()) == keep
    assert _episodes(par, "s3") == _episodes(seq, "s3")
