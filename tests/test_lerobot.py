"""LeRobot v3.0 export and import, checked by an independent reader.

The reader is ``lerobot-dataset`` (import name ``ledataset``): LeRobot's own LeRobotDataset code,
packaged standalone. It parses meta/, the parquet files and the episode/video indexing itself;
only its frame decoder is swapped: its two backends need torchcodec or torchvision's VideoReader,
and neither has a build for CPU torch 2.13 on PyPI. Frames are decoded instead with OpenCV,
whose wheel carries its own FFmpeg (not the PyAV one our exporter encodes with).
"""

from __future__ import annotations

import functools
import importlib.machinery
import json
import os
import shutil
import sys
import types

import numpy as np
import pytest
import torch

from trivla_min.core.utils import atomic_write_json
from trivla_min.data import dataset as ds
from trivla_min.data import lerobot_format as lf

if os.environ.get("CI") != "true":  # CI installs the lerobot extra: a missing package fails there
    pytest.importorskip("av")
    pytest.importorskip("pyarrow")

TASKS = ("reach", "drawer-open")


def make_tiny(root, per_task=2, size=64, seed=0):
    """A synthetic dataset in our format (2 tasks x ``per_task`` episodes of 20-39 steps)."""
    root.mkdir(parents=True)
    spec = {"format": ds.FORMAT, "version": ds.VERSION, "family": "metaworld", "embodiment": "sawyer",
            "tasks": list(TASKS), "episodes_per_task": per_task, "image_size": size, "seed": seed}  # fmt: skip
    atomic_write_json(root / "dataset.json", spec)
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size]
    for ti, task in enumerate(TASKS):
        for slot in range(per_task):
            n = int(rng.integers(20, 40))
            phase = np.arange(n)[:, None, None] * 0.2 + ti
            smooth = [np.sin(xx / 9 + phase + c) + np.cos(yy / 7 - phase * c) for c in range(3)]
            static = np.stack(smooth, -1) * 60 + 128  # smooth (lossy codecs do well); wrist: noise
            arrays = {
                "static": np.clip(static, 0, 255).astype(np.uint8),
                "wrist": rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8),
                "state": rng.normal(size=(n, 4)).astype(np.float32),
                "action": rng.uniform(-1, 1, (n, 4)).astype(np.float32),
                "success": np.arange(n) >= n - 3,
                "privileged": rng.normal(size=(n, 39)).astype(np.float32),
                "sim_state": rng.normal(size=(n, 7 + 2 * ti)),  # MuJoCo state sizes differ by task
            }
            meta = {"instruction": f"{task}: phrasing {slot}", "variation": slot, "seed": 100 + slot,
                    "failed_attempts": [], "embodiment": "sawyer", "family": "metaworld"}  # fmt: skip
            ds.write_episode(root, task, slot, arrays, meta)
    ds.build_index(root)
    return root


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return make_tiny(tmp_path_factory.mktemp("lerobot") / "src")


@pytest.fixture(scope="module")
def exported(tiny):
    out = tiny.parent / "export"
    lf.export(tiny, out, episodes_per_file=3, log=lambda *a: None)  # 4 episodes -> 2 files
    return out


@functools.lru_cache(maxsize=4)
def _opencv_frames(video_path: str) -> tuple[float, np.ndarray]:
    import cv2

    cap = cv2.VideoCapture(video_path)
    fps = cap.get(cv2.CAP_PROP_FPS)
    frames = []
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        frames.append(bgr[..., ::-1])
    cap.release()
    return fps, np.stack(frames)


def _opencv_decode(video_path, timestamps, tolerance_s, backend=None):
    """Stand-in for ledataset's decode_video_frames: same signature and output, (N, 3, H, W)
    float32 in [0, 1], frames chosen by timestamp, decoded by OpenCV's own FFmpeg."""
    fps, frames = _opencv_frames(str(video_path))
    idx = [int(round(ts * fps)) for ts in timestamps]
    assert all(abs(i / fps - ts) <= tolerance_s for i, ts in zip(idx, timestamps, strict=True))
    x = np.stack([frames[i] for i in idx]).transpose(0, 3, 1, 2).astype(np.float32) / 255.0
    return torch.from_numpy(x)


@pytest.fixture(scope="module")
def reader(exported, tmp_path_factory):
    """ledataset's LeRobotDataset over the export (offline, caches in a temporary folder)."""
    home = tmp_path_factory.mktemp("hf_home")
    mp = pytest.MonkeyPatch()
    try:
        mp.setenv("HF_HOME", str(home))
        mp.setenv("HF_DATASETS_CACHE", str(home / "datasets"))
        mp.setenv("HF_HUB_OFFLINE", "1")
        pytest.importorskip("cv2")
        with pytest.MonkeyPatch.context() as import_only:
            if "torchvision" not in sys.modules:
                try:
                    import torchvision  # noqa: F401
                except Exception:  # absent, or a CUDA build that cannot load beside CPU torch
                    # ledataset imports torchvision at module level for image transforms and its
                    # VideoReader backend; neither is used here (videos go through _opencv_decode).
                    # The stub is in sys.modules only while ledataset is imported.
                    stub = types.ModuleType("torchvision")
                    stub.__spec__ = importlib.machinery.ModuleSpec("torchvision", None)
                    stub.transforms = types.ModuleType("torchvision.transforms")
                    stub.transforms.__spec__ = importlib.machinery.ModuleSpec("torchvision.transforms", None)
                    import_only.setitem(sys.modules, "torchvision", stub)
                    import_only.setitem(sys.modules, "torchvision.transforms", stub.transforms)
            if os.environ.get("CI") == "true":  # CI installs the reader (scripts/setup.sh): never skip there
                import ledataset.datasets.lerobot_dataset as lrd
            else:
                lrd = pytest.importorskip("ledataset.datasets.lerobot_dataset")
        mp.setattr(lrd, "decode_video_frames", _opencv_decode)
        yield lrd.LeRobotDataset("local/trivla-tiny", root=exported, video_backend="pyav")
    finally:
        mp.undo()


def test_layout_and_info(exported, tiny):
    info = json.loads((exported / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == lf.FPS and info["robot_type"] == "sawyer"
    assert set(info) == {  # exactly LeRobot's DatasetInfo fields (ours go to meta/trivla_min.json)
        "codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks", "chunks_size",
        "data_files_size_in_mb", "video_files_size_in_mb", "fps", "splits", "data_path", "video_path", "features",
    }  # fmt: skip
    src = ds.DemoDataset(tiny)
    assert info["total_episodes"] == len(src) == 4
    assert info["total_frames"] == sum(e["length"] for e in src.episodes)
    for rel in ("meta/stats.json", "meta/tasks.parquet", "meta/episodes/chunk-000/file-000.parquet",
                "data/chunk-000/file-000.parquet", "data/chunk-000/file-001.parquet",
                "videos/observation.images.static/chunk-000/file-001.mp4",
                "videos/observation.images.wrist/chunk-000/file-000.mp4"):  # fmt: skip
        assert (exported / rel).is_file(), rel
    assert info["features"]["observation.images.static"]["info"]["video.pix_fmt"] == "gbrp"
    stats = json.loads((exported / "meta/stats.json").read_text())
    actions = np.concatenate([src.array(i, "action") for i in range(len(src))])
    np.testing.assert_allclose(stats["action"]["mean"], actions.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(stats["action"]["std"], actions.std(0), rtol=1e-5, atol=1e-6)
    assert np.asarray(stats["observation.images.wrist"]["mean"]).shape == (3, 1, 1)


def test_independent_reader_sees_every_frame_action_and_task(reader, tiny):
    src = ds.DemoDataset(tiny)
    assert reader.meta.total_episodes == len(src) and reader.fps == lf.FPS
    assert set(reader.meta.video_keys) == set(lf.CAMERA_KEYS.values())
    assert len(reader) == sum(e["length"] for e in src.episodes)
    i = 0
    for e, rec in enumerate(src.episodes):
        for t in range(rec["length"]):
            item = reader[i]
            assert int(item["episode_index"]) == e and int(item["frame_index"]) == t and int(item["index"]) == i
            assert item["task"] == rec["instruction"]
            np.testing.assert_array_equal(item["action"].numpy(), src.array(e, "action")[t])
            np.testing.assert_array_equal(item["observation.state"].numpy(), src.array(e, "state")[t])
            for view, key in lf.CAMERA_KEYS.items():
                frame = np.rint(item[key].numpy() * 255).astype(np.uint8).transpose(1, 2, 0)
                np.testing.assert_array_equal(frame, src.array(e, view)[t], err_msg=f"{key} ep {e} t {t}")
            i += 1


def test_export_import_gives_identical_windows(exported, tiny, tmp_path):
    back = tmp_path / "back"
    lf.import_dataset(exported, back, log=lambda *a: None)
    ds.verify(back)
    a, b = ds.DemoWindows(tiny), ds.DemoWindows(back)
    assert len(a) == len(b) and a.task_names == b.task_names
    for i in range(len(a)):
        x, y = a[i], b[i]
        assert x.keys() == y.keys()
        for k in x:
            if isinstance(x[k], torch.Tensor):
                assert torch.equal(x[k], y[k]), (i, k)
            else:
                assert x[k] == y[k], (i, k)
    for e in range(len(a.data)):  # arrays no window holds come back too
        for name in ("privileged", "sim_state", "success"):
            np.testing.assert_array_equal(a.data.array(e, name), b.data.array(e, name))


def test_export_resumes_and_refuses_other_settings(exported, tiny, tmp_path):
    out = tmp_path / "again"
    lf.export(tiny, out, episodes_per_file=3, log=lambda *a: None)
    # an interrupted run: the second file and the final metadata never got written
    (out / "meta/info.json").unlink()
    (out / lf.EXPORT_DIR / "unit-00001.json").unlink()
    (out / "data/chunk-000/file-001.parquet").unlink()
    written = []
    lf.export(tiny, out, episodes_per_file=3, log=written.append)
    assert len(written) == 1 and "file 2/2" in written[0]  # only the missing file was redone
    for rel in ("data/chunk-000/file-001.parquet", "meta/episodes/chunk-000/file-000.parquet"):
        assert (out / rel).read_bytes() == (exported / rel).read_bytes(), rel
    with pytest.raises(SystemExit, match="other settings"):
        lf.export(tiny, out, codec="h264", episodes_per_file=3, log=lambda *a: None)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(SystemExit, match="not an export of ours"):
        lf.export(tiny, foreign, episodes_per_file=3, log=lambda *a: None)
    assert [p.name for p in foreign.iterdir()] == ["notes.txt"]  # refused before the export's lock is written


def test_lossy_codecs_stay_close(tiny, tmp_path):
    src = ds.DemoDataset(tiny)
    for codec in ("h264", "av1"):
        out = tmp_path / codec
        lf.export(tiny, out, codec=codec, episodes_per_file=4, log=lambda *a: None)
        frames = lf.decode_video(out / "videos/observation.images.static/chunk-000/file-000.mp4", lf.FPS)
        ref = np.concatenate([src.array(i, "static") for i in range(len(src))])
        err = np.abs(frames.astype(np.int16) - ref).mean()
        # measured: h264 4.2, av1 3.0 (yuv420p chroma alone costs 1.9 on these colourful frames)
        assert frames.shape == ref.shape and err < 6, (codec, err)


def test_foreign_dataset_through_mapping(exported, tmp_path):
    """A LeRobot dataset that is not ours: no trivla_min metadata, no privileged arrays."""
    import pyarrow.parquet as pq

    foreign = tmp_path / "foreign"
    shutil.copytree(exported, foreign, ignore=shutil.ignore_patterns(lf.EXPORT_DIR))
    info = json.loads((foreign / "meta/info.json").read_text())
    for key in ("privileged.metaworld_obs", "privileged.sim_state", "next.success"):
        del info["features"][key]
    (foreign / "meta/info.json").write_text(json.dumps(info))
    (foreign / lf.OURS_PATH).unlink()
    for p in (foreign / "data").rglob("*.parquet"):
        t = pq.read_table(p)
        pq.write_table(t.drop(["privileged.metaworld_obs", "privileged.sim_state", "next.success"]), p)
    p = foreign / "meta/episodes/chunk-000/file-000.parquet"
    t = pq.read_table(p)
    pq.write_table(t.drop([c for c in t.column_names if c.startswith("trivla.")]), p)
    mapping = {"static": "observation.images.wrist", "wrist": "observation.images.static",
               "task_names": {"reach: phrasing 0": "reach", "reach: phrasing 1": "reach"}}  # fmt: skip
    out = tmp_path / "imported"
    index = lf.import_dataset(foreign, out, dict(lf.DEFAULT_MAPPING, **mapping), log=lambda *a: None)
    assert index["num_episodes"] == 3 and sorted(index["per_task"]) == [
        "drawer-open-phrasing-0",
        "drawer-open-phrasing-1",
        "reach",
    ]
    # unequal counts per task: reach has 2 episodes, the slugs 1 each -> 1 episode per task kept
    assert ds.read_spec(out)["episodes_per_task"] == 1
    d = ds.DemoDataset(out)
    meta = json.loads((out / d.episodes[0]["path"] / "episode.json").read_text())
    assert meta["absent"] == ["success", "privileged", "sim_state"]
    assert not d.array(0, "privileged").any() and d.array(0, "privileged").shape[1] == 39
    src = ds.DemoDataset(exported.parent / "src")
    np.testing.assert_array_equal(d.array(0, "static"), src.array(0, "wrist"))  # swapped by the mapping
    small = lf.import_dataset(foreign, tmp_path / "small", dict(lf.DEFAULT_MAPPING, image_size=32), log=print)
    assert small["num_episodes"] == 4 and ds.DemoDataset(tmp_path / "small").array(0, "wrist").shape[1:] == (32, 32, 3)


def test_resolve_dataset_converts_once(exported, tiny, tmp_path, monkeypatch):
    assert lf.resolve_dataset(tiny) == tiny  # our own format passes through
    monkeypatch.setenv("TRIVLA_LEROBOT_CACHE", str(tmp_path / "cache"))
    first = lf.resolve_dataset(exported)
    assert first == tmp_path / "cache" / exported.name and (first / "index.json").is_file()
    stamp = (first / "index.json").stat().st_mtime_ns
    assert lf.resolve_dataset(exported) == first and (first / "index.json").stat().st_mtime_ns == stamp
    assert len(ds.DemoWindows(first)) == len(ds.DemoWindows(tiny))


def test_not_lerobot_v3_is_refused(tmp_path):
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta/info.json").write_text(json.dumps({"codebase_version": "v2.1", "features": {}}))
    with pytest.raises(lf.LeRobotFormatError, match="v2.1"):
        lf.import_dataset(tmp_path, tmp_path / "out")


def test_import_resumes_after_a_kill(exported, tmp_path):
    out = tmp_path / "back"
    lf.import_dataset(exported, out, log=lambda *a: None)
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*.npy")}
    # killed before the last episode and the index were written, with a half-written episode left
    shutil.rmtree(out / ds.episode_dirname("drawer-open", 1))
    (out / "index.json").unlink()
    (out / ".staging" / "drawer-open-0001-1").mkdir(parents=True)
    lf.import_dataset(exported, out, log=lambda *a: None)
    assert {p.relative_to(out): p.read_bytes() for p in out.rglob("*.npy")} == before
    with pytest.raises(lf.LeRobotFormatError, match="another mapping"):
        lf.import_dataset(exported, out, dict(lf.DEFAULT_MAPPING, image_size=32), log=lambda *a: None)


def test_resolve_dataset_refuses_a_stale_cache(exported, tmp_path, monkeypatch):
    monkeypatch.delenv("TRIVLA_LEROBOT_CACHE", raising=False)
    src = tmp_path / "lr"
    shutil.copytree(exported, src)
    first = lf.resolve_dataset(src)
    assert first == tmp_path / "lr.trivla-min"  # next to the LeRobot directory
    info = json.loads((src / "meta/info.json").read_text())
    (src / "meta/info.json").write_text(json.dumps(dict(info, robot_type="other")))
    with pytest.raises(ds.DatasetError, match="remove it"):
        lf.resolve_dataset(src)
