"""The prior probes (trivla_min.experiments.probes_prior): every row says its N, dimension and
penalty, carries an interval over held-out episodes, and the baselines and targets that can tell
a future from a readable present are there (issue 31, point 2)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.conftest import make_tiny_dataset
from trivla_min.experiments.probes_prior import video_probe
from trivla_min.system3.probes import attention_probe_predict, bootstrap_r2
from trivla_min.system3.video import VideoConfig, VideoModel


@pytest.fixture(scope="module")
def probe_set(tmp_path_factory):
    return make_tiny_dataset(tmp_path_factory.mktemp("probe") / "p", episodes=3, extra=["--probe-set"])


def test_probe_rows_have_intervals_baselines_and_knowable_targets(probe_set):
    torch.manual_seed(0)
    model = VideoModel(VideoConfig.preset("tiny")).eval()
    rows, meta = video_probe(model, probe_set, ks=(4,), every=4, n_boot=50)
    have = {(r["probe"], r["features"], r["target"], r["k"]) for r in rows}
    for feat in ("one_step", "clean_latent", "clean_task"):
        for target, k in (("hand_position", 0), ("hand", 4), ("action_chunk", 10), ("future_latent", 6)):
            assert ("ridge", feat, target, k) in have
    assert ("attention", "one_step", "action_chunk", 10) in have and (
        "attention",
        "clean_latent",
        "action_chunk",
        10,
    ) in have
    assert rows[0]["probe"] == "ridge"  # readers that take the first (features, target, k) match get the ridge
    for r in rows:
        lo, hi = r["ci95"]
        assert lo <= hi and np.isfinite(r["r2"])
        assert (r["lambda"] is not None) == (r["probe"] == "ridge")
    assert meta["n_train"] > 0 and meta["n_test"] > 0 and meta["test_episodes"] == 2  # one held-out slot x 2 tasks
    assert meta["dims"]["clean_task"] == meta["dims"]["clean_latent"] + 2  # + the task one-hot
    assert {(p["a"], p["b"]) for p in meta["paired"]} >= {("ridge:one_step", "ridge:clean_task")}


def test_bootstrap_resamples_episodes_and_pairs_the_draws():
    rng = np.random.default_rng(0)
    y = rng.normal(size=(200, 2))
    episodes = np.repeat(np.arange(20), 10)
    good, bad = y + 0.1 * rng.normal(size=y.shape), y + 2.0 * rng.normal(size=y.shape)
    ci = bootstrap_r2(y, {"good": good, "bad": bad}, episodes, n_boot=200)
    assert ci["good"][0] > 0.9 and ci["bad"][1] < 0.0
    assert ci["good - bad"][0] > 0  # the paired difference excludes zero


def test_attention_probe_reads_a_token_that_carries_the_answer():
    rng = np.random.default_rng(0)
    tok = rng.normal(size=(300, 6, 4)).astype(np.float32)
    y = tok[:, 2, :2].astype(np.float64) * 3.0  # the answer sits in one token
    pred = attention_probe_predict(tok[:200], y[:200], tok[200:], steps=300)
    assert 1 - ((pred - y[200:]) ** 2).sum() / ((y[200:] - y[200:].mean(0)) ** 2).sum() > 0.8
