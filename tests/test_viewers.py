"""Episode viewers: EpisodeLog, chunk_to_ee_path, rerun recordings, viser server and HTML export.

The rerun CLI comes with rerun-sdk and must always be there. Chromium (Debian's ``chromium``,
installed by .ci/run) is needed for the HTML screenshot: without it the test skips, except under
CI=true where it fails, so CI can never pass by skipping.
"""

from __future__ import annotations

import os
import pickle
import shutil
import socket
import subprocess
import sys
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from trivla_min.data.episode_log import EpisodeLog, FeaturePCA, chunk_to_ee_path

IN_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")


def _rerun_cli() -> str:
    exe = Path(sys.executable).with_name("rerun")
    found = str(exe) if exe.exists() else shutil.which("rerun")
    assert found, "the rerun CLI is missing: it ships with rerun-sdk (pip install 'rerun-sdk>=0.41,<0.42')"
    return found


def _demo_log(root, episode: int = 0, chunk_every: int = 10) -> EpisodeLog:
    """A dataset episode with the expert's own future actions as 'predicted' chunks and a
    synthetic feature map, so every optional stream of the viewers is exercised."""
    from trivla_min.data.dataset import DemoDataset

    log = EpisodeLog.from_dataset(DemoDataset(root), episode)
    actions = np.stack(log.action)
    rng = np.random.default_rng(0)
    for t in range(0, len(log), chunk_every):
        log.chunks[t] = actions[t : t + 10]
        log.predicted_paths[t] = chunk_to_ee_path(log.state[t][:3], actions[t : t + 10])
        log.feature_images[t] = FeaturePCA()(rng.normal(size=(16, 8, 8)))
    log.predicted_frames[0] = {"static": np.stack([log.static[min(k, len(log) - 1)] for k in (0, 2, 4, 6)])}
    return log


# -- chunk_to_ee_path ---------------------------------------------------------------------------


def test_chunk_to_ee_path_is_a_clipped_cumulative_sum():
    a = np.array([[1, 0, 0, 1], [2, 0, 0, 0], [0, -0.5, 0.25, 0]], np.float32)  # 2 is clipped to 1
    path = chunk_to_ee_path([0.0, 0.6, 0.2], a)
    assert path.shape == (4, 3)
    np.testing.assert_allclose(path[0], [0.0, 0.6, 0.2], atol=1e-7)
    np.testing.assert_allclose(path[-1], [0.02, 0.595, 0.2025], atol=1e-6)
    clipped = chunk_to_ee_path([0.0, 0.6, 0.2], a, high=[0.015, 1, 1])
    assert clipped[:, 0].max() == pytest.approx(0.015)


@pytest.mark.parametrize(
    "state, actions, match",
    [
        ([0, 0], np.zeros((3, 4)), "3 values"),
        ([0, 0, 0], np.zeros(4), r"\(H, 3\)"),
        ([0, 0, 0], [[np.nan] * 4], "finite"),
    ],
)
def test_chunk_to_ee_path_rejects_bad_input(state, actions, match):
    with pytest.raises(ValueError, match=match):
        chunk_to_ee_path(state, actions)


def test_chunk_to_ee_path_against_the_simulator():
    """MetaWorld moves a mocap target by a * 1 cm; the hand follows it through a weld and lags.
    So the tolerance is loose while the chunk runs (the hand trails by up to ~4 cm after 10 steps
    at full speed) and tight once the hand has settled on the commanded end point."""
    from trivla_min.sim.env import MetaWorldEnv

    rng = np.random.default_rng(0)
    with MetaWorldEnv("reach", render=False) as env:
        obs, _ = env.reset(variation=1)
        for _ in range(3):
            for _ in range(15):  # settle: the mocap target sits on the hand
                obs, *_ = env.step(np.zeros(4, np.float32))
            d = rng.normal(size=3)
            chunk = np.zeros((10, 4), np.float32)
            chunk[:, :3] = d / np.linalg.norm(d) * rng.uniform(0.3, 1.0)
            pred = chunk_to_ee_path(obs["state"][:3], chunk)
            real = [obs["state"][:3]]
            for a in chunk:
                obs, *_ = env.step(a)
                real.append(obs["state"][:3])
            real = np.array(real)
            assert np.linalg.norm(pred - real, axis=1).max() < 0.045  # lag, loose on purpose
            dp, dr = pred[-1] - pred[0], real[-1] - real[0]
            assert dp @ dr / (np.linalg.norm(dp) * np.linalg.norm(dr)) > 0.98  # same direction
            for _ in range(20):
                obs, *_ = env.step(np.zeros(4, np.float32))
            assert np.linalg.norm(obs["state"][:3] - pred[-1]) < 0.005  # settles on the target


# -- EpisodeLog ---------------------------------------------------------------------------------


def test_episode_log_from_dataset_matches_the_arrays(tiny_dataset):
    from trivla_min.data.dataset import DemoDataset

    data = DemoDataset(tiny_dataset)
    log = EpisodeLog.from_dataset(data, 1)
    n = data.episodes[1]["length"]
    assert len(log) == n and len(log.sim_state) == n
    np.testing.assert_array_equal(log.static[3], data.array(1, "static")[3])
    np.testing.assert_array_equal(np.stack(log.action), data.array(1, "action"))
    assert log.task == data.episodes[1]["task"] and log.variation == data.episodes[1]["variation"]
    assert log.succeeded and log.first_success == int(np.argmax(data.array(1, "success")))
    with pytest.raises(IndexError, match="out of range"):
        EpisodeLog.from_dataset(data, len(data))


def test_episode_log_append_contract():
    img = np.zeros((8, 8, 3), np.uint8)
    log = EpisodeLog(task="reach", instruction="reach the goal", variation=0)
    chunk = np.tile([[1.0, 0, 0, 0]], (10, 1))
    obs = {"static": img, "wrist": img, "state": np.array([0, 0.6, 0.2, 1], np.float32)}
    t = log.append(obs, np.zeros(4), sim_state=np.zeros(5), chunk=chunk, features=np.ones((4, 2, 2)))
    assert t == 0 and log.predicted_paths[0].shape == (11, 3) and log.feature_images[0].shape == (2, 2, 3)
    np.testing.assert_allclose(log.predicted_paths[0][-1], [0.1, 0.6, 0.2], atol=1e-6)
    log.append(obs, np.zeros(4), sim_state=np.zeros(5), success=True)
    assert log.latest(log.predicted_paths, 1) is log.predicted_paths[0]  # the plan stays shown
    assert log.succeeded and log.first_success == 1
    with pytest.raises(ValueError, match="sim_state"):
        log.append(obs, np.zeros(4))  # sim_state for some steps only
    with pytest.raises(ValueError, match="uint8"):
        log.append(dict(obs, static=img.astype(np.float32)), np.zeros(4), sim_state=np.zeros(5))
    with pytest.raises(ValueError, match="action"):
        log.append(obs, sim_state=np.zeros(5))
    # Evaluation workers return their log to the parent process: it must pickle.
    back = pickle.loads(pickle.dumps(log))
    assert len(back) == 2 and np.array_equal(back.predicted_paths[0], log.predicted_paths[0])


def test_feature_pca_keeps_its_basis():
    rng = np.random.default_rng(0)
    pca = FeaturePCA()
    f = rng.normal(size=(3, 16, 4, 5))  # (T, C, h, w)
    img = pca(f)
    assert img.shape == (4, 15, 3) and img.dtype == np.uint8 and img.max() > 200
    np.testing.assert_array_equal(pca(f), img)  # same basis, same colours
    with pytest.raises(ValueError, match="channels"):
        pca(rng.normal(size=(8, 4, 4)))


# -- rerun ---------------------------------------------------------------------------------------


def test_rrd_verifies_and_reads_back(tiny_dataset, tmp_path):
    from trivla_min.viz.rerun_log import entity_paths, read_rrd_summary, record_rrd

    log = _demo_log(tiny_dataset)
    path = record_rrd(log, tmp_path / "ep.rrd")
    cli = _rerun_cli()
    r = subprocess.run([cli, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    summary = read_rrd_summary(path)
    expected = entity_paths(log)
    assert {"/camera/static", "/camera/wrist", "/state/hand_x", "/action/grip", "/ee/executed", "/ee/predicted"} <= set(
        expected
    )
    missing = set(expected) - set(summary)
    assert not missing, f"entities missing from the recording: {sorted(missing)}"
    n = len(log)
    for e in ("/camera/static", "/camera/wrist", "/state/hand_z", "/action/dx", "/ee/executed", "/success"):
        assert summary[e]["steps"] == set(range(n)), e
    assert summary["/ee/predicted"]["steps"] == set(log.predicted_paths)
    assert summary["/features/system3"]["steps"] == set(log.feature_images)
    assert any(e.startswith("/scene/geom_") for e in summary)  # the MuJoCo meshes
    # A truncated file must fail verification (the check can fail).
    bad = tmp_path / "truncated.rrd"
    bad.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    r = subprocess.run([cli, "rrd", "verify", str(bad)], capture_output=True, text=True, timeout=60)
    assert r.returncode != 0


def test_view_cli(tiny_dataset, tmp_path, capsys):
    from data_tools.view import main

    out = tmp_path / "ep.rrd"
    assert main([str(tiny_dataset), "--task", "reach", "--episode", "1", "--rrd", str(out), "--no-scene"]) == 0
    assert out.stat().st_size > 10_000 and not any(e.startswith("/scene/") for e in _summary(out))
    assert main([str(tiny_dataset), "--episode", "99", "--rrd", str(out)]) == 2
    assert "out of range" in capsys.readouterr().err
    assert main([str(tiny_dataset)]) == 2  # nothing to do


def _summary(path):
    from trivla_min.viz.rerun_log import read_rrd_summary

    return read_rrd_summary(path)


# -- viser ---------------------------------------------------------------------------------------


def _port_is_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def test_viser_server_answers_and_frees_its_port(tiny_dataset):
    from trivla_min.viz.viser_app import free_port, serve

    log = _demo_log(tiny_dataset)
    port = free_port()
    viewer = serve(log, port=port)
    try:
        assert viewer.server.get_host() == "127.0.0.1"
        with urllib.request.urlopen(f"http://127.0.0.1:{viewer.port}/", timeout=10) as r:
            assert r.status == 200 and b"<html" in r.read(2000).lower()
        assert not _port_is_free(viewer.port)
        viewer.show(len(log) - 1)  # the slider poses the scene at the last step
        assert viewer.handles.t == len(log) - 1
    finally:
        viewer.stop()
    assert _port_is_free(viewer.port), "the viser port is still bound after stop()"


def test_scene_covers_the_model(tiny_dataset):
    """Every geom the renderer draws is a mesh, and the hand geoms move with the robot state."""
    from trivla_min.viz.viser_app import EpisodeScene

    log = _demo_log(tiny_dataset)
    sc = EpisodeScene(log)
    assert sc.pos.shape == (len(log), len(sc.geoms), 3) and sc.wxyz.shape[-1] == 4
    assert all(len(g.faces) and g.faces.max() < len(g.vertices) for g in sc.geoms)
    assert any(g.name.startswith("geom_") for g in sc.geoms) and sc.moving().any() and not sc.moving().all()
    # The wrist camera rides on the hand: its path follows the hand path within a few cm.
    cam = np.stack([p for p, _ in sc.cam_pose["wrist"]])
    hand = np.stack(log.state)[:, :3]
    motion = np.linalg.norm(np.diff(hand, axis=0), axis=1).sum()
    assert motion > 0.02 and np.linalg.norm(np.diff(cam - hand, axis=0), axis=1).max() < 0.01


def test_html_export_renders_in_headless_chromium(tiny_dataset, tmp_path):
    from PIL import Image

    from trivla_min.viz.screenshot import find_chromium, screenshot_html
    from trivla_min.viz.viser_app import export_html

    log = _demo_log(tiny_dataset)
    html = export_html(log, tmp_path / "ep.html")
    text = html.read_text(encoding="utf-8")
    assert "__VISER_EMBED_DATA__" in text and "<script" in text
    assert "http://" not in text.split("__VISER_EMBED_DATA__")[1][:100]  # the scene is inlined
    if find_chromium() is None:
        if IN_CI:
            pytest.fail("chromium is missing under CI: .ci/run must apt-get install chromium")
        pytest.skip("chromium is not installed (apt-get install chromium); CI runs this test")
    # Software WebGL on a loaded 2-core machine can be slow to draw: one retry with a longer wait.
    for attempt, wait in enumerate((6.0, 20.0)):
        png = screenshot_html(html, tmp_path / f"shot{attempt}.png", size=(480, 360), wait_s=wait)
        img = np.asarray(Image.open(png).convert("RGB")).astype(int)
        assert img.shape == (360, 480, 3)
        background = img[5, 5]  # a corner: the page background
        differs = np.abs(img - background).sum(-1) > 30
        # The red Sawyer arm is drawn: strongly red pixels exist.
        red = (img[..., 0] > 120) & (img[..., 0] > img[..., 1] + 40) & (img[..., 0] > img[..., 2] + 40)
        if differs.mean() > 0.05 and red.mean() > 0.002:
            break
    assert differs.mean() > 0.05, f"the screenshot is blank: only {differs.mean():.1%} of pixels differ"
    assert red.mean() > 0.002, f"no robot in the screenshot ({red.mean():.2%} red pixels)"
