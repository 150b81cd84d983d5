import json
import shutil

import numpy as np
import pytest
import torch

from data_tools import inspect as inspect_tool
from trivla_min.data import dataset as ds
from trivla_min.sim.env import MetaWorldEnv
from trivla_min.sim.variations import TRAIN_VARIATIONS


def test_index_counts_and_stats(tiny_dataset):
    index = ds.verify(tiny_dataset, checksums=True)
    assert index["num_episodes"] == 4
    assert {e["task"] for e in index["episodes"]} == {"reach", "button-press-topdown"}
    assert all(e["variation"] in TRAIN_VARIATIONS for e in index["episodes"])
    st = index["stats"]["state"]
    assert len(st["min"]) == 4 and all(lo <= hi for lo, hi in zip(st["min"], st["max"]))
    assert 0 < index["expert_success"] <= 1


def test_round_trip_replays_bit_for_bit(tiny_dataset):
    """Replaying an episode's stored actions from its stored variation reproduces every stored
    frame and state exactly: the dataset holds what the simulator showed."""
    data = ds.DemoDataset(tiny_dataset)
    ep = data.episode(0)
    with MetaWorldEnv(ep["task"], image_size=data.image_size) as env:
        obs, _ = env.reset(variation=ep["variation"], seed=ep["seed"], instruction=ep["instruction"])
        for t in range(ep["length"]):
            np.testing.assert_array_equal(obs["static"], ep["static"][t])
            np.testing.assert_array_equal(obs["wrist"], ep["wrist"][t])
            np.testing.assert_array_equal(obs["state"], ep["state"][t])
            np.testing.assert_array_equal(env.sim_state(), ep["sim_state"][t])
            obs, _, success, _, _ = env.step(ep["action"][t])
            assert success == ep["success"][t]
    assert ep["success"].any()


def test_windows_shapes_padding_and_normalisation(tiny_dataset):
    w = ds.DemoWindows(tiny_dataset, ds.WindowConfig(chunk=10, video_frames=4, video_stride=3))
    assert len(w) == sum(w.lengths)
    item = w[0]
    assert item["static"].shape == item["wrist"].shape == (3, 64, 64) and item["static"].dtype == torch.uint8
    assert item["state"].shape == (4,) and item["actions"].shape == (10, 4)
    assert item["future_static"].shape == (4, 3, 64, 64)
    assert item["action_mask"].all() and item["future_mask"].all()
    # The last step of the first episode: one real action, nine padded copies of it.
    last = w[int(w.lengths[0]) - 1]
    assert last["t"] == w.lengths[0] - 1 and last["episode"] == 0
    assert last["action_mask"].tolist() == [True] + [False] * 9
    assert torch.equal(last["actions"][1:], last["actions"][:1].expand(9, 4))
    assert not last["future_mask"].any()
    assert torch.equal(last["future_static"][0], last["static"])
    # Normalised values lie in [-1, 1] and invert exactly.
    acts = torch.stack([w[i]["actions"] for i in range(0, len(w), 7)])
    assert acts.min() >= -1 - 1e-6 and acts.max() <= 1 + 1e-6
    raw = ds.DemoWindows(tiny_dataset, ds.WindowConfig(normalize=False, with_video=False))[5]
    back = w.state_norm.unnormalize(w[5]["state"])
    torch.testing.assert_close(back, raw["state"])
    # The window's frames are the dataset's frames.
    data = w.data
    np.testing.assert_array_equal(w[3]["static"].numpy().transpose(1, 2, 0), data.array(0, "static")[3])


def test_window_loader_batches(tiny_dataset):
    w = ds.DemoWindows(tiny_dataset, ds.WindowConfig(with_video=False, with_privileged=True))
    batch = next(iter(torch.utils.data.DataLoader(w, batch_size=8, shuffle=True)))
    assert batch["static"].shape == (8, 3, 64, 64) and batch["privileged"].shape == (8, 39)
    assert len(batch["instruction"]) == 8


def test_subsets_for_data_efficiency(tiny_dataset):
    assert len(ds.DemoDataset(tiny_dataset, episodes_per_task=1)) == 2
    assert len(ds.DemoDataset(tiny_dataset, fraction=0.5)) == 2
    assert len(ds.DemoDataset(tiny_dataset, tasks=["reach"])) == 2
    with pytest.raises(ValueError, match="not in dataset"):
        ds.DemoDataset(tiny_dataset, tasks=["push"])
    with pytest.raises(ValueError, match="fraction"):
        ds.DemoDataset(tiny_dataset, fraction=0)


def _copy(src, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(src, dst)
    return dst


def _inspect_fails(root, capsys, pattern):
    rc = inspect_tool.main([str(root)])
    err = capsys.readouterr().err
    assert rc != 0, "inspect accepted a bad dataset"
    assert pattern in err, err
    return err


def test_inspect_passes_on_a_good_dataset(tiny_dataset, capsys):
    assert inspect_tool.main([str(tiny_dataset)]) == 0
    out = capsys.readouterr().out
    assert "integrity: OK" in out and "reach" in out and "expert success" in out


def test_truncated_array_is_reported(tiny_dataset, tmp_path, capsys):
    root = _copy(tiny_dataset, tmp_path)
    p = root / ds.episode_dirname("reach", 1) / "static.npy"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    _inspect_fails(root, capsys, "static.npy")


def test_corrupt_bytes_fail_the_checksum(tiny_dataset, tmp_path, capsys):
    root = _copy(tiny_dataset, tmp_path)
    p = root / ds.episode_dirname("button-press-topdown", 0) / "action.npy"
    b = bytearray(p.read_bytes())
    b[-3] ^= 0xFF
    p.write_bytes(bytes(b))
    _inspect_fails(root, capsys, "sha256")


def test_incomplete_and_foreign_datasets(tiny_dataset, tmp_path, capsys):
    root = _copy(tiny_dataset, tmp_path)
    (root / "index.json").unlink()
    _inspect_fails(root, capsys, "incomplete")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "dataset.json").write_text(json.dumps({"format": "lerobot"}))
    _inspect_fails(foreign, capsys, "not a trivla-min-demos")
    _inspect_fails(tmp_path / "nothing-here", capsys, "does not exist")
    (foreign / "dataset.json").write_text('{"format": "trivla-min-de')
    _inspect_fails(foreign, capsys, "not valid JSON")
    with pytest.raises(ds.DatasetError, match="incomplete"):
        ds.DemoDataset(root)
