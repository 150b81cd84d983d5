import subprocess
import sys

import mujoco
import numpy as np
import pytest

from trivla_min.sim.env import EnvConfig, MetaWorldEnv, camera_pixel, make_env
from trivla_min.sim.variations import EVAL_VARIATIONS, TRAIN_VARIATIONS


@pytest.fixture(scope="module")
def env():
    e = MetaWorldEnv("pick-place")
    yield e
    e.close()


def test_observation_contract(env):
    obs, info = env.reset(variation=0, instruction="pick up the puck")
    assert set(obs) == {"static", "wrist", "state", "instruction"}
    for view in ("static", "wrist"):
        assert obs[view].dtype == np.uint8 and obs[view].shape == (64, 64, 3)
        assert obs[view].flags["C_CONTIGUOUS"]
    assert obs["state"].dtype == np.float32 and obs["state"].shape == (4,)
    assert obs["instruction"] == "pick up the puck"
    assert info["success"] is False


@pytest.mark.parametrize("size", [96, 128])
def test_other_image_sizes(size):
    with make_env("reach", image_size=size) as e:
        obs, _ = e.reset(variation=1)
        assert obs["static"].shape == obs["wrist"].shape == (size, size, 3)


def test_bad_inputs_are_clear_errors(env):
    with pytest.raises(ValueError, match="unsupported image size 65"):
        EnvConfig(image_size=65)
    with pytest.raises(KeyError, match="unknown task"):
        MetaWorldEnv("open-the-fridge")
    with pytest.raises(ValueError, match="variation must be"):
        env.reset(variation=100)  # 0-49 MetaWorld, 50-99 fresh held-out scenes
    env.reset(variation=0)
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="non-finite"):
        env.step(np.array([0, 0, np.nan, 0]))


def test_state_is_proprioception_only(env):
    """q_t = hand xyz + gripper; moving the object or the goal changes nothing in it."""
    obs, _ = env.reset(variation=2)
    priv = env.privileged()
    np.testing.assert_allclose(obs["state"][:3], priv["raw_obs"][:3], atol=1e-6)
    # Teleport the puck (its free joint) and recompute: the state must not change.
    qpos = env.data.qpos.copy()
    env.data.qpos[9:12] += np.array([0.05, 0.05, 0.0])
    mujoco.mj_forward(env.model, env.data)
    env._raw_obs = env._env._get_obs()
    assert not np.allclose(env.privileged()["object_pos"], priv["object_pos"])
    np.testing.assert_array_equal(env.robot_state(), obs["state"])
    env.data.qpos[:] = qpos
    # No object or goal coordinate appears anywhere in the state vector.
    for v in np.concatenate([priv["object_pos"], priv["goal_pos"]]):
        assert not np.any(np.isclose(obs["state"], v, atol=1e-7))


def test_same_variation_same_episode_bit_for_bit():
    runs = []
    for _ in range(2):
        with MetaWorldEnv("push") as e:
            obs, _ = e.reset(variation=5, seed=1)
            frames = [obs["static"], obs["wrist"]]
            states = [obs["state"]]
            for _ in range(25):
                obs, *_ = e.step(e.expert_action())
                frames += [obs["static"], obs["wrist"]]
                states.append(obs["state"])
            runs.append((np.stack(frames), np.stack(states)))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])


def test_variations_differ_and_splits_are_disjoint(env):
    assert not set(TRAIN_VARIATIONS) & set(EVAL_VARIATIONS)
    assert len(TRAIN_VARIATIONS) + len(EVAL_VARIATIONS) == 50
    env.reset(variation=0)
    a = env.privileged()["object_pos"]
    env.reset(variation=41)
    b = env.privileged()["object_pos"]
    assert not np.allclose(a, b)


def test_static_camera_is_upright():
    """The gripper drawn in the static view sits where a pinhole projection of the hand puts it.

    The projection knows nothing of images; the 180-degree turn of the corner cameras is the
    only way the two can agree (un-turned, the hand would land at the mirrored pixel)."""
    size = 128
    with MetaWorldEnv("reach", image_size=size) as e:
        e.reset(variation=3)
        for _ in range(15):
            e.step(np.array([1.0, 0.0, 1.0, 0.0]))  # move the hand off the image centre
        seg = mujoco.Renderer(e.model, size, size)
        try:
            seg.enable_segmentation_rendering()
            seg.update_scene(e.data, camera="corner3")
            ids = seg.render()[..., 0][::-1, ::-1]  # the same turn render_view applies
        finally:
            seg.close()
        for body in ("leftpad", "rightpad"):  # the finger pads: small, and drawn in full
            bid = e.model.body(body).id
            geoms = [g for g in range(e.model.ngeom) if e.model.geom_bodyid[g] == bid]
            rows, cols = np.nonzero(np.isin(ids, geoms))
            assert len(rows) > 0, f"{body} not visible in the static view"
            col, row = camera_pixel(e.model, e.data, "corner3", e.data.body(body).xpos, size)[0]
            assert abs(cols.mean() - col) < 4 and abs(rows.mean() - row) < 4, (body, cols.mean(), rows.mean(), col, row)
            mirrored = np.array([size - col, size - row])
            assert np.hypot(cols.mean() - mirrored[0], rows.mean() - mirrored[1]) > 10
        # Up in the world is up in the image.
        p = e.data.body("hand").xpos
        up = camera_pixel(e.model, e.data, "corner3", np.stack([p, p + [0, 0, 0.1]]), size)
        assert up[1, 1] < up[0, 1]


@pytest.mark.parametrize("task", ["reach", "drawer-open", "button-press-topdown"])
def test_expert_succeeds_on_held_out_variations(task):
    with MetaWorldEnv(task, render=False) as e:
        e.reset(variation=EVAL_VARIATIONS[0])
        success = False
        for _ in range(200):
            _, _, success, _, _ = e.step(e.expert_action())
            if success:
                break
        assert success, f"{task} expert did not succeed within 200 steps"


def test_clean_exit_without_close():
    """An env left open at interpreter exit prints no EGL errors."""
    code = (
        "from trivla_min.sim.env import MetaWorldEnv\n"
        "e = MetaWorldEnv('reach'); e.reset(); e.step([0, 0, 0, 0])\n"
        "e2 = MetaWorldEnv('push'); e2.reset()\n"
        "print('done')\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "done" in r.stdout
    assert "EGL" not in r.stderr and "Exception ignored" not in r.stderr, r.stderr
