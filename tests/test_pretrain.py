"""The pretraining corpus, corpus pretraining of System 2/3, shipped checkpoints, the full variant."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from trivla_min.core import checkpoints as ck
from trivla_min.data import dataset as ds


@pytest.fixture(scope="module")
def tiny_corpus(tmp_path_factory):
    """One task, 8 slots (every behaviour once), short episodes: about 10 s."""
    from data_tools.make_corpus import main

    root = tmp_path_factory.mktemp("corpus") / "c"
    rc = main(["--out", str(root), "--tasks", "reach", "--episodes-per-task", "8", "--max-steps", "40",
               "--workers", "1"])  # fmt: skip
    assert rc == 0
    return root


def test_corpus_records_behaviour_success_and_training_variations_only(tiny_corpus):
    from data_tools.make_corpus import BEHAVIOURS
    from trivla_min.sim.variations import TRAIN_VARIATIONS

    index = ds.verify(tiny_corpus, checksums=True)
    assert [e["behaviour"] for e in index["episodes"]] == list(BEHAVIOURS)
    assert all(e["variation"] in TRAIN_VARIATIONS for e in index["episodes"])
    assert not index["episodes"][-1]["succeeded"] or index["episodes"][-1]["behaviour"] != "explore"
    spec = ds.read_spec(tiny_corpus)
    assert spec["kind"] == "corpus" and "dial-turn" in spec["transfer_tasks_kept_out"]
    explore = ds.DemoDataset(tiny_corpus).array(7, "action")
    assert len(explore) == 40 and np.abs(explore).max() <= 1  # executed actions, clipped


def test_corpus_refuses_transfer_tasks_and_subsets_link(tiny_corpus, tmp_path):
    from data_tools.make_corpus import main

    assert main(["--out", str(tmp_path / "x"), "--tasks", "hammer"]) == 2
    assert main(["--out", str(tmp_path / "sub"), "--subset-of", str(tiny_corpus), "--episodes-per-task", "3"]) == 0
    sub = ds.verify(tmp_path / "sub", checksums=True)
    assert sub["num_episodes"] == 3
    a = tmp_path / "sub" / sub["episodes"][0]["path"] / "action.npy"
    b = tiny_corpus / sub["episodes"][0]["path"] / "action.npy"
    assert a.stat().st_ino == b.stat().st_ino  # hard links, no copy
    assert main(["--out", str(tmp_path / "sub2"), "--subset-of", str(tiny_corpus), "--episodes-per-task", "9"]) == 2


def test_probe_set_uses_heldout_variations_and_trainers_refuse_it(tmp_path):
    from conftest import make_tiny_dataset

    from trivla_min.sim.variations import EVAL_VARIATIONS
    from trivla_min.system1.train import TrainConfig, train

    root = make_tiny_dataset(tmp_path / "probe", tasks="reach", episodes=1, extra=("--probe-set",))
    index = ds.verify(root)
    assert all(e["variation"] in EVAL_VARIATIONS for e in index["episodes"])
    with pytest.raises(ds.DatasetError, match="probe set"):
        train(root, tmp_path / "run", TrainConfig.preset("tiny"))


def test_full_variant_is_the_papers_figure():
    from trivla_min.system1.policy import PolicyConfig

    cfg = PolicyConfig.preset("tiny", variant="full")
    assert cfg.encoders == ("video", "vlm")  # no image CNN, no sentence token: Q_s, Q_vl, Q_p only


def _tiny_sources():
    from trivla_min.system2.vlm import VLM, VLMConfig
    from trivla_min.system3 import video

    torch.manual_seed(0)
    vm = video.VideoModel(video.VideoConfig.preset("tiny")).eval()
    return {"video": vm, "vlm": VLM(VLMConfig.preset("tiny")).eval()}


def test_cache_draws_differ_draw0_is_inference_and_batches_match_items(tiny_dataset, tmp_path):
    from types import SimpleNamespace

    from trivla_min.data.dataset import DemoWindows, WindowConfig
    from trivla_min.system1.policy import video_features
    from trivla_min.system1.train import CachedWindows, build_condition_cache

    src = _tiny_sources()
    windows = DemoWindows(tiny_dataset, WindowConfig(with_video=False), episodes_per_task=1)
    build_condition_cache(windows, SimpleNamespace(sources=src), tmp_path / "c", batch_size=16, draws=3)
    cached = CachedWindows(windows, tmp_path / "c")
    assert cached.draws == 3 and cached.arrays["F_p_static"].shape[:2] == (len(windows), 3)
    item = windows[5]
    live, _ = video_features(src["video"], item["static"][None], item["wrist"][None], [item["instruction"]])
    torch.testing.assert_close(cached.__getitem__(5, draw=0)["F_p_static"], live[0], atol=2e-2, rtol=2e-2)
    d1, d2 = (cached.__getitem__(5, draw=d)["F_p_static"] for d in (1, 2))
    assert (d1 - live[0]).abs().max() > 1e-3 and (d1 - d2).abs().max() > 1e-3  # augmented draws differ
    idx, picks = np.array([7, 2, 7, 0]), np.array([2, 0, 1, 1])
    batch = cached.batch(idx, picks)
    for j, (i, d) in enumerate(zip(idx, picks)):
        one = cached.__getitem__(int(i), draw=int(d))
        for k in ("F_p_static", "F_p_wrist", "Q_vl", "Q_vl_mask", "actions", "state"):
            torch.testing.assert_close(batch[k][j], one[k])


def test_full_variant_trains_on_a_cache_with_draws(tiny_dataset, tmp_path):
    from trivla_min.system1.train import TrainConfig, train_with_sources

    runs = _pretrain_tiny(tiny_dataset, tmp_path)
    cfg = TrainConfig.preset("tiny", variant="full", steps=4, cache_draws=2)
    policy = train_with_sources(tiny_dataset, tmp_path / "full", cfg, video=runs["video"], vlm=runs["vlm"], quiet=True)
    assert not hasattr(policy, "image_encoder") and not hasattr(policy, "instruction_proj")
    obs = {"static": np.zeros((64, 64, 3), np.uint8), "wrist": np.zeros((64, 64, 3), np.uint8),
           "state": np.zeros(4, np.float32)}  # fmt: skip
    assert policy.predict_action_chunk(obs, "reach the goal").shape == (10, 4)
    info = json.loads((tmp_path / "full" / "condition_cache" / "cache.json").read_text())
    assert info["draws"] == 2 and info["meta"]["draws"] == 2


def _pretrain_tiny(data, tmp_path) -> dict:
    """Tiny System 3 / System 2 runs of the test presets (seconds)."""

    from trivla_min.system2.train import train_or_load_vlm
    from trivla_min.system3.train import VideoTrainConfig, train_or_load_video

    cfg = VideoTrainConfig.preset("tiny", ae_steps=2, unet_steps=2)
    train_or_load_video(data, cfg, tmp_path / "v", verbose=False)
    train_or_load_vlm(str(data), "tiny", tmp_path / "l")
    return {"video": tmp_path / "v", "vlm": tmp_path / "l"}


@pytest.mark.slow
def test_pretrain_ships_verified_checkpoints_and_refuses_tampering(tiny_corpus, tmp_path):
    from trivla_min.experiments.pretrain import main
    from trivla_min.system2.train import load_vlm
    from trivla_min.system3.train import load_video_model

    ship = tmp_path / "checkpoints"
    argv = ["--corpus", str(tiny_corpus), "--out", str(tmp_path / "runs"), "--ae-steps", "2", "--unet-steps", "2",
            "--vlm-steps", "2", "--ship", str(ship)]  # fmt: skip
    assert main(argv) == 0
    manifest = ck.read_manifest(ship)
    assert set(manifest["checkpoints"]) == {"system2", "system3"}
    entry = manifest["checkpoints"]["system3"]
    assert entry["data"]["fingerprint"] == ck.dataset_fingerprint(tiny_corpus)
    assert "trivla-min pretrain" in entry["command"] and entry["files"]["model.safetensors"]
    sizes = ck.verify_all(ship)
    assert sum(sizes.values()) < ck.LIMIT_BYTES
    assert load_video_model(ship / "system3").cfg.autoencoder.latent_size == 8  # the fast preset
    load_vlm(ship / "system2")
    assert main(argv) == 0  # train-or-load: a finished run is loaded and re-shipped unchanged
    assert ck.read_manifest(ship)["checkpoints"]["system3"]["files"] == entry["files"]
    # one flipped byte in the weights: refused, naming the file
    w = ship / "system3" / "model.safetensors"
    blob = bytearray(w.read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    w.write_bytes(bytes(blob))
    with pytest.raises(ck.CheckpointError, match="system3/model.safetensors"):
        load_video_model(ship / "system3")
    # an extra file and a missing one are refused too
    (ship / "system2" / "notes.txt").write_text("x")
    with pytest.raises(ck.CheckpointError, match="notes.txt"):
        load_vlm(ship / "system2")
    (ship / "system2" / "notes.txt").unlink()
    (ship / "system2" / "retrieval.json").unlink()
    with pytest.raises(ck.CheckpointError, match="missing"):
        load_vlm(ship / "system2")


def test_shipped_policy_finds_its_shipped_sources_after_the_folder_moves(tiny_dataset, tmp_path):
    import shutil

    from trivla_min.experiments.pretrain import VIDEO_FILES, VLM_FILES
    from trivla_min.system1.checkpoint import load_policy_with_sources
    from trivla_min.system1.train import TrainConfig, train_with_sources

    runs = _pretrain_tiny(tiny_dataset, tmp_path)
    root = tmp_path / "checkpoints"
    for name, run, files in (("system3", runs["video"], VIDEO_FILES), ("system2", runs["vlm"], VLM_FILES)):
        ck.ship(run, name, [f for f in files if (run / f).is_file()], "test", data=tiny_dataset, root=root)
    cfg = TrainConfig.preset("tiny", variant="full", steps=2)
    train_with_sources(tiny_dataset, tmp_path / "pol", cfg, video=root / "system3", vlm=root / "system2", quiet=True)
    files = [f for f in ck.POLICY_FILES if (tmp_path / "pol" / f).is_file()]
    ck.ship(tmp_path / "pol", "policy_full", files, "test", root=root, rewrite=ck.relative_sources(root, "policy_full"))
    recorded = json.loads((root / "policy_full" / "model.json").read_text())["extra"]["sources"]
    assert {s["path"] for s in recorded.values()} == {"../system3", "../system2"}
    moved = tmp_path / "elsewhere" / "checkpoints"
    shutil.move(str(root), str(moved))  # a clone in another folder
    assert set(ck.verify_all(moved)) == {"system2", "system3", "policy_full"}
    policy = load_policy_with_sources(moved / "policy_full")
    assert set(policy.sources) == {"video", "vlm"}


def test_every_shipped_checkpoint_verifies_and_loads():
    """The repository's own checkpoints/: every file's sha256, the 40 MB limit, and each model loads."""
    from trivla_min.core.utils import repo_root
    from trivla_min.system1.checkpoint import load_policy_with_sources
    from trivla_min.system2.train import load_vlm
    from trivla_min.system3.train import load_video_model

    root = ck.default_dir()
    if not (repo_root() / "pyproject.toml").is_file():
        pytest.skip("an installed package, not a checkout: no checkpoints/ beside it")
    assert root == repo_root() / "checkpoints" and (root / ck.MANIFEST).is_file(), f"no shipped checkpoints in {root}"
    sizes = ck.verify_all(root)
    assert sum(sizes.values()) <= ck.LIMIT_BYTES
    loaders = {"trivla-video": load_video_model, "system2-vlm": load_vlm, "trivla-policy": load_policy_with_sources}
    for name, entry in ck.read_manifest(root)["checkpoints"].items():
        assert entry["kind"] in loaders, f"{name}: unknown kind {entry['kind']!r}"
        assert entry["command"] and entry["commit"] and entry["data"]["fingerprint"]
        assert loaders[entry["kind"]](root / name) is not None
