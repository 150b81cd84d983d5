"""The oracle bounds (trivla_min.experiments.oracle): a privileged look-ahead that leaves the
episode untouched, features of the true future in each mode, and one tiny train + evaluate run
whose record ``compare`` pairs like an eval record."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trivla_min.experiments.oracle import FutureOracle, main
from trivla_min.experiments.stats import load_run
from trivla_min.sim.env import MetaWorldEnv
from trivla_min.system3.video import VideoConfig, VideoModel


def test_lookahead_leaves_the_episode_bit_exact_and_shows_the_experts_future():
    env, twin, probe = (MetaWorldEnv("drawer-open") for _ in range(3))
    try:
        for e in (env, twin, probe):
            e.reset(variation=55, seed=1)
        rng = np.random.default_rng(0)
        for t in range(30):
            if t % 5 == 0:
                ahead = env.expert_lookahead((2, 4))
                probe.set_sim_state(env.sim_state())  # the expert rolled by hand from the same state
                probe._raw_obs, probe.steps = env._raw_obs.copy(), env.steps
                probe._env._prev_obs = env._env._prev_obs.copy()
                for _ in range(4):
                    obs, *_ = probe.step(probe.expert_action())
                assert ahead["static"].shape == (2, 64, 64, 3) and ahead["static"].dtype == np.uint8
                assert np.abs(ahead["static"][1].astype(int) - obs["static"]).max() <= 1, t
            a = rng.uniform(-1, 1, 4).astype(np.float32)
            o1, *_ = env.step(a)
            o2, *_ = twin.step(a)
            np.testing.assert_array_equal(env._raw_obs, twin._raw_obs, err_msg=f"step {t}: the look-ahead changed it")
            np.testing.assert_array_equal(o1["static"], o2["static"])
            assert env.steps == twin.steps and env._env.curr_path_length == twin._env.curr_path_length
    finally:
        for e in (env, twin, probe):
            e.close()


def test_lookahead_checks_its_offsets():
    env = MetaWorldEnv("reach")
    try:
        with pytest.raises(RuntimeError, match="reset"):
            env.expert_lookahead((4,))
        env.reset(variation=0)
        for bad in ((), (0, 4), (8, 4)):
            with pytest.raises(ValueError, match="increasing positive"):
                env.expert_lookahead(bad)
    finally:
        env.close()


@pytest.mark.parametrize("mode", ["o1", "o2", "o3"])
def test_oracle_features_in_each_mode(mode):
    torch.manual_seed(0)
    video = VideoModel(VideoConfig.preset("tiny"))
    oracle = FutureOracle(video, mode, blend=0.5 if mode == "o3" else 1.0)
    t = video.cfg.unet.frames
    cur = torch.randint(0, 255, (2, 3, 64, 64), dtype=torch.uint8)
    fut = torch.randint(0, 255, (2, t, 3, 64, 64), dtype=torch.uint8)
    f = oracle.features_future(cur, fut, ["open the drawer", "reach the goal"])
    dims = oracle.feature_dims()
    assert f.shape == (2, dims["frames"], dims["feature_channels"], dims["feature_size"], dims["feature_size"])
    z_future = video.autoencoder.encode(fut.flatten(0, 1)).view(2, t, *f.shape[2:]) if mode != "o2" else None
    if mode == "o1":
        torch.testing.assert_close(f, z_future)
    if mode == "o3":  # halfway between copying the current frame and the truth
        z0 = video.autoencoder.encode(cur)[:, None].expand_as(z_future)
        torch.testing.assert_close(f, 0.5 * z0 + 0.5 * z_future)
    if mode == "o2":  # the future enters: another future, other features
        assert not torch.allclose(f, oracle.features_future(cur, fut.flip(0), ["open the drawer", "reach the goal"]))
    with pytest.raises(RuntimeError, match="bind_env"):
        oracle.features_views({"static": cur[:1], "wrist": cur[:1]}, ["x"])


def test_oracle_trains_evaluates_and_records_a_pairable_run(tiny_dataset, tmp_path):
    rec = tmp_path / "oracle.json"
    argv = ["--mode", "o1", "--data", str(tiny_dataset), "--video", "checkpoints/system3", "--preset", "tiny",
            "--steps", "4", "--out", str(tmp_path / "run"), "--tasks", "reach", "--episodes-per-task", "2",
            "--max-steps", "12", "--record", str(rec)]  # fmt: skip
    assert main(argv) == 0
    run = load_run(rec)
    assert set(run["scenes"]) == {"reach"} and len(run["scenes"]["reach"]) == 2
    assert (tmp_path / "run" / "condition_cache" / "cache.json").is_file()
    assert main(argv) == 0  # rerun: the trained policy and the finished task are reused
    with pytest.raises(ValueError, match="--blend"):
        main([*argv, "--blend", "0.5"])
