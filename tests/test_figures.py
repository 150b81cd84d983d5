"""The architecture figure's shapes are the code's: a forward pass of the configuration trained
here gives every shape ``figures.architecture.tensor_shapes`` reads from the configs."""

from __future__ import annotations

import numpy as np
import torch

from figures.architecture import configs, draw, markdown, tensor_shapes
from trivla_min.core.utils import torch_threads
from trivla_min.data.dataset import Normalizer
from trivla_min.system1.policy import TriVLAPolicy, video_features
from trivla_min.system2.vlm import VLM
from trivla_min.system3.video import VideoModel


def test_architecture_shapes_match_a_forward_pass(tmp_path):
    torch.manual_seed(0)
    with torch_threads(1):
        p, vcfg, mcfg = configs("cpu", "fast")
        vlm, video = VLM(vcfg).eval(), VideoModel(mcfg).eval()
        policy = TriVLAPolicy(p).eval().attach_sources(video=video, vlm=vlm)
        unit = Normalizer(np.full(4, -1.0, np.float32), np.ones(4, np.float32))
        policy.set_normalizers(unit, unit)
        img = torch.zeros(1, 3, 64, 64, dtype=torch.uint8)
        text = ["open the drawer"]
        with torch.no_grad():
            fs, fw = video_features(video, img, img, text)
            q_s, cond, _ = policy.encode({"static": img, "wrist": img, "state": torch.zeros(1, 4), "instruction": text})
            got = {
                "static, wrist views": tuple(img.shape),
                "state": (1, 4),
                "image tokens per view": tuple(vlm.encode_images(img, img)[:, 0].shape),
                "Q_vl": tuple(vlm(img, img, text)[0].shape),
                "z(s_t)": tuple(video.autoencoder.encode(img).shape),
                "x_t' (frozen noise)": (1, *video.feature_noise.shape),
                "F_p per view": tuple(fs.shape),
                "Q_p": tuple(policy.video_former(fs, fw).shape),
                "Q_vl projected": tuple(policy.vl_proj(vlm(img, img, text)[0]).shape),
                "Q_s": tuple(q_s.shape),
                "conditioning [Q_p ; Q_vl]": tuple(cond.shape),
            }
            chunk = policy.predict_action_chunk(
                {"static": np.zeros((64, 64, 3), np.uint8), "wrist": np.zeros((64, 64, 3), np.uint8),
                 "state": np.zeros(4, np.float32)}, text[0])  # fmt: skip
        got["action chunk"] = (1, *chunk.shape)
    want = {tensor: shape for _, tensor, shape, _ in tensor_shapes("cpu", "fast")}
    assert got == want
    # the paper column resolves from the configs alone (nothing of 1B parameters is built)
    paper = {tensor: shape for _, tensor, shape, _ in tensor_shapes("paper", "paper")}
    assert paper["action chunk"] == (1, 10, 4) and paper["Q_p"] == (1, 16 * 14, 1536)
    png, md = draw(tmp_path)
    assert png.stat().st_size > 10_000 and md.read_text() == markdown()


def test_data_efficiency_cells_come_from_the_records(tmp_path):
    """Each cell of the data-efficiency rows is what the statistics give for its named records;
    a record that is absent is reported as not run, never filled in."""
    import shutil

    from figures import data_efficiency as de
    from trivla_min.experiments import stats

    for names in de.ROWS.values():
        for n in names:
            if (de.ROOT / "results" / f"{n}.json").is_file():
                shutil.copy(de.ROOT / "results" / f"{n}.json", tmp_path)
    cells, missing = de.cells(tmp_path)
    assert cells, "no data-efficiency record in results/"
    key, names = next((k, v) for k, v in de.ROWS.items() if k in cells)
    found = [n for n in names if (tmp_path / f"{n}.json").is_file()]  # seeds not run are left out
    expect = stats.success([stats.load_run(tmp_path / f"{n}.json") for n in found], n_boot=2000)
    assert cells[key]["success"] == expect["success"] and cells[key]["ci95"] == expect["ci95"]
    assert cells[key]["records"] == len(found)
    for n in found:
        (tmp_path / f"{n}.json").unlink()
    cells2, missing2 = de.cells(tmp_path)
    assert key not in cells2 and set(names) <= set(missing2)
    label = de.LABELS[key[0]]
    row = next(line for line in de.table(cells2).splitlines() if line.startswith(f"| {label} |"))
    assert "not run" in row
    assert de.draw(cells2 or cells, tmp_path / "de.png").stat().st_size > 1000


def test_table3_takes_only_50_task_records(tmp_path):
    """Table 3 sets ours beside the paper's only for records of all 50 tasks: an MT10 record is
    left out, a 50-task one (here an MT10 record relabelled, to test the drawing only) appears
    with its group means and intervals."""
    import copy
    import json

    from figures import table3_metaworld as t3

    src = json.loads((t3.ROOT / "results" / "eval25_policy_only_mt10.json").read_text())
    (tmp_path / "mt10.json").write_text(json.dumps(src))
    assert t3.ours(tmp_path) == {}
    assert "no 50-task evaluation record yet" in t3.table({})
    fake = copy.deepcopy(src)
    fake["figures"]["meta"]["tasks"] = [f"task-{i}" for i in range(50)]
    (tmp_path / "mt50_fake.json").write_text(json.dumps(fake))
    mine = t3.ours(tmp_path)
    assert list(mine) == ["mt50_fake"]
    easy = fake["figures"]["per_difficulty"]["easy"]["success_rate"]
    assert mine["mt50_fake"]["easy"][0] == easy and f"{easy:.3f}" in t3.table(mine)
    assert t3.draw(mine, tmp_path / "t3.png").stat().st_size > 1000


def test_table4_pairs_the_records_its_bars_show():
    """Each paired difference of the Table 4 figure comes from a compare record of exactly the
    evaluation records its success bars pool (the row's seeds against policy only's)."""
    from figures import table4

    d = table4.data(table4.ROOT / "results")
    assert d["paired"], "no Table 4 compare record in results/"
    for (v, f), p in d["paired"].items():
        assert p["a"] == d["success"][(v, f)]["records"], (v, f)
        assert p["b"] == d["success"][("policy_only", f)]["records"], (v, f)
    md = table4.table(d)
    assert "| + System 2 and 3 |" in md and "reference" in md


def test_legends_name_variants_in_words():
    from figures.style import variant_of, words

    assert words("eval_policy_full_mt50_e10_s0") == "the full system"
    assert words("eval_policy_only_mt50_e10_s0") == "policy only"
    assert [variant_of(n) for n in ("eval25_f10_s4800_s2s3_mt10_s1", "eval25_s3_mt10_s0", "eval25_full_mt10_s1",
                                    "eval25_lerobot_act_mt10", "eval25_policy_full_mt10")] == [
        "s2s3", "s3", "full", "lerobot_act", "full"]  # fmt: skip
    assert words("scenes_mt10") == "scenes_mt10"  # a record naming no variant keeps its name
