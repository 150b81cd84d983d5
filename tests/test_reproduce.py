"""The README's main job end to end (its `tiny` preset: every stage, seconds of training), and
the `trivla-min ablation` command it runs: reuse of finished stages, clear errors."""

from __future__ import annotations

import json

import pytest


@pytest.fixture(scope="module")
def tiny_repro(tmp_path_factory):
    from trivla_min.experiments.reproduce import main

    run = tmp_path_factory.mktemp("repro") / "tiny"
    assert main(["--preset", "tiny", "--out", str(run), "--workers", "1"]) == 0
    return run


@pytest.mark.slow
def test_reproduce_runs_every_stage(tiny_repro):
    summary = json.loads((tiny_repro / "summary.json").read_text())
    assert summary["order"] == ["demos", "inspect", "contact_sheet", "vlm", "video", "video_figure",
                                       "ablation", "report"]  # fmt: skip
    assert summary["stages"]["inspect"]["episodes"] == 6
    for fig in ("contact_sheet.png", "video_one_step.png", "policy_eval.png"):
        assert (tiny_repro / "figures" / fig).stat().st_size > 10_000, fig
    table = json.loads((tiny_repro / "ablation" / "table4.json").read_text())
    rows = {r["variant"]: r for r in table["blocks"][0]["rows"]}
    assert set(rows) == {"policy_only", "s3", "s2s3"}
    assert rows["policy_only"]["frozen_params"] == 0 < rows["s3"]["frozen_params"] < rows["s2s3"]["frozen_params"]
    for r in rows.values():
        assert r["episodes"] == 2 and 0 <= r["success"] <= 1 and r["latency_p50_ms"] > 0
        assert r["ci95"][0] <= r["success"] <= r["ci95"][1]
    assert set(rows["s2s3"]["parts_p50_ms"]) >= {"system2", "system3", "video_former", "head"}
    report = (tiny_repro / "RESULTS.md").read_text()
    assert "| s2s3 | S1 + S2 + S3 |" in report and "142.69 ms" in report  # ours, then the paper's row
    # same settings, same evaluation protocol: the policy is loaded and nothing is re-evaluated
    res = tiny_repro / "ablation" / "s3" / "seed0" / "eval_reach-drawer-close_e1_s0_T5" / "results.json"
    before = res.stat().st_mtime_ns
    from trivla_min.experiments.reproduce import main

    assert main(["--preset", "tiny", "--out", str(tiny_repro), "--workers", "1"]) == 0
    assert res.stat().st_mtime_ns == before


@pytest.mark.slow
def test_report_states_the_runs_own_counts(tiny_repro, tmp_path):
    """RESULTS.md's note on the quick preset takes its episode counts from the run, not from text."""
    import shutil

    from trivla_min.experiments import reproduce

    run = tmp_path / "copy"
    shutil.copytree(tiny_repro, run, symlinks=True)
    summary = json.loads((run / "summary.json").read_text())
    reproduce.stage_report(reproduce.ReproPreset.preset("quick"), run, 1, summary)
    text = " ".join((run / "RESULTS.md").read_text().split())
    assert "trains every system for a few minutes on 2 tasks" in text
    assert "(1 held-out episodes and 3 demonstrations per task: wide intervals)" in text


@pytest.mark.slow
def test_ablation_rejects_other_settings_and_bad_variants(tiny_repro, capsys):
    from trivla_min.experiments.ablation import main

    base = ["--data", str(tiny_repro / "data"), "--video", str(tiny_repro / "video"), "--vlm", str(tiny_repro / "vlm"),
            "--out", str(tiny_repro / "ablation"), "--preset", "tiny", "--tasks", "reach,drawer-close",
            "--episodes-per-task", "1", "--max-steps", "10", "--workers", "1"]  # fmt: skip
    assert main([*base, "--steps", "5"]) == 2  # the tiny preset ran 4 steps
    assert "other settings" in capsys.readouterr().err
    assert main([*base, "--steps", "4", "--variants", "s4"]) == 2
    assert "unknown ['s4']" in capsys.readouterr().err
    assert main([*base[:2], "--video", "x", "--vlm", "y", "--out", "z", "--data", "/nonexistent"]) == 2
    assert "not a dataset" in capsys.readouterr().err


@pytest.mark.slow
def test_ablation_on_validation_scenes(tiny_repro, tmp_path):
    """--scenes validation evaluates on training variations no demonstration used, in ``_val`` dirs."""
    from trivla_min.experiments.ablation import main
    from trivla_min.experiments.evaluate import validation_scenes

    out = tmp_path / "sweep"
    assert main(["--data", str(tiny_repro / "data"), "--video", str(tiny_repro / "video"), "--vlm",
                 str(tiny_repro / "vlm"), "--out", str(out), "--preset", "tiny", "--tasks", "reach,drawer-close",
                 "--episodes-per-task", "1", "--max-steps", "6", "--workers", "1", "--variants", "policy_only",
                 "--scenes", "validation"]) == 0  # fmt: skip
    ev = out / "policy_only" / "seed0" / "eval_reach-drawer-close_e1_s0_T5_val"
    eps = [json.loads(line) for line in (ev / "episodes.jsonl").read_text().splitlines()]
    val = validation_scenes(tiny_repro / "data", ["reach", "drawer-close"])
    assert {e["task"]: e["variation"] for e in eps} == {t: v[0] for t, v in val.items()}
    assert json.loads((out / "ablation.json").read_text())["scenes"] == "validation"
    assert "| policy_only |" in (out / "table4.md").read_text()


def test_table_lists_missing_rows(tmp_path):
    from trivla_min.experiments.ablation import table

    (tmp_path / "ablation.json").write_text(json.dumps({"variants": ["policy_only"], "suite": "mt10",
                                                        "episodes_per_task": 20, "seeds": [0, 1], "eval_seed": 0,
                                                        "n_action_steps": 5, "data_label": "mt10_30n"}))  # fmt: skip
    md, js = table([tmp_path])
    assert "Not run yet" in md and "mt10_30n policy_only seed 0" in md and "mt10_30n policy_only seed 1" in md
    assert js["blocks"][0]["rows"] == [] and js["paper"]["s2s3"]["latency_ms"] == 142.69


@pytest.mark.slow
def test_moved_run_is_loaded_not_retrained(tiny_repro, tmp_path, capsys):
    """The condition cache's location is not part of what was trained: a moved run still loads."""
    import shutil

    from trivla_min.system1.train import TrainConfig, train_with_sources

    moved = tmp_path / "s3_moved"
    shutil.copytree(tiny_repro / "ablation" / "s3" / "seed0", moved)
    cfg = TrainConfig.preset("tiny", variant="s3", steps=4, lr=5e-4, seed=0)  # as reproduce --preset tiny ran it
    train_with_sources(tiny_repro / "data", moved, cfg, video=tiny_repro / "video")
    out = capsys.readouterr().out
    assert "reusing the condition cache" in out and "loading it, no training" in out


def test_policy_batches_both_views_through_system3(tiny_repro):
    """At inference the policy runs System 3 once on both views; same F_p as one view at a time."""
    import numpy as np
    import torch

    from trivla_min.system1.checkpoint import load_policy_with_sources

    policy = load_policy_with_sources(tiny_repro / "ablation" / "s3" / "seed0")
    video = policy.sources["video"]
    rng = np.random.default_rng(0)
    s, w = (torch.from_numpy(rng.integers(0, 256, (1, 3, 64, 64), dtype=np.uint8)) for _ in range(2))
    with torch.no_grad():
        both = video.features_views({"static": s, "wrist": w}, ["close the drawer"])
        one = video.features(s, ["close the drawer"]), video.features(w, ["close the drawer"])
    assert torch.allclose(both["static"], one[0], atol=1e-5) and torch.allclose(both["wrist"], one[1], atol=1e-5)
    obs = {"static": s[0].permute(1, 2, 0).numpy(), "wrist": w[0].permute(1, 2, 0).numpy(),
           "state": np.zeros(4, np.float32)}  # fmt: skip
    policy.timer.enabled = True
    assert policy.predict_action_chunk(obs, "close the drawer").shape == (10, 4)
    assert len(policy.timer.samples["system3"]) == 1  # one batched System 3 call per chunk


@pytest.mark.slow
def test_reproduce_uses_the_shipped_systems(tmp_path, monkeypatch):
    """With shipped checkpoints, the main job takes System 2/3 from checkpoints/ (hashes checked),
    trains no System 2/3 and never writes into a shipped folder."""

    from trivla_min.core import checkpoints as ck
    from trivla_min.experiments import reproduce

    root = ck.default_dir()
    if not all((root / n / "model.json").is_file() for n in ("system2", "system3")):
        pytest.skip("no shipped System 2/3 in this checkout")
    before = {n: dict(e["files"]) for n, e in ck.read_manifest(root)["checkpoints"].items()}
    preset = {**reproduce.ReproPreset.PRESETS["tiny"], "pretrained": True, "variants": ("full",)}
    monkeypatch.setitem(reproduce.ReproPreset.PRESETS, "tiny", preset)
    run = tmp_path / "repro"
    assert reproduce.main(["--preset", "tiny", "--out", str(run), "--workers", "1"]) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["stages"]["video"]["pretrained"] and summary["stages"]["vlm"]["pretrained"]
    assert not (run / "video").exists() and not (run / "vlm").exists()
    assert (run / "video_figure" / "fig_video_one_step.json").is_file()
    rows = json.loads((run / "ablation" / "table4.json").read_text())["blocks"][0]["rows"]
    assert [r["variant"] for r in rows] == ["full"]
    assert {n: dict(e["files"]) for n, e in ck.read_manifest(root)["checkpoints"].items()} == before
    ck.verify_all(root)


@pytest.mark.slow
def test_ablation_with_seeds_bootstraps_and_pairs_rows(tiny_repro, tmp_path):
    """Two training seeds per row: one run each, one distinct scene per episode, the row's interval
    over seeds and scenes, and the paired difference with policy_only on the same scenes."""
    from trivla_min.core.utils import read_json
    from trivla_min.experiments.ablation import main, run_dir

    out = tmp_path / "abl"
    argv = ["--data", str(tiny_repro / "data"), "--video", str(tiny_repro / "video"), "--vlm", str(tiny_repro / "vlm"),
            "--out", str(out), "--preset", "tiny", "--tasks", "reach,drawer-close", "--episodes-per-task", "2",
            "--max-steps", "10", "--workers", "1", "--steps", "4", "--variants", "policy_only,s3",
            "--seeds", "0,1"]  # fmt: skip
    rec = str(tmp_path / "results" / "eval_{variant}_s{seed}.json")
    assert main([*argv, "--record-evals", str(tmp_path / "one.json")]) == 2  # one path for four runs
    assert main([*argv, "--record-evals", str(tmp_path / "x_{row}.json")]) == 2  # unknown name
    assert main([*argv, "--record-evals", rec]) == 0
    from trivla_min.core.record import read_record
    from trivla_min.experiments import stats

    r = read_record(tmp_path / "results" / "eval_s3_s1.json", "eval")
    assert r["provenance"]["command"].startswith("trivla-min ablation") and r["figures"]["meta"]["train_seed"] == 1
    assert stats.load_run(tmp_path / "results" / "eval_s3_s1.json")["scenes"] == stats.load_run(
        run_dir(out, "s3", 1) / "eval_reach-drawer-close_e2_s0_T5")["scenes"]  # fmt: skip
    rows = {r["variant"]: r for r in json.loads((out / "table4.json").read_text())["blocks"][0]["rows"]}
    assert rows["policy_only"]["seeds"] == [0, 1] and len(rows["s3"]["per_seed"]) == 2
    assert rows["s3"]["scenes_per_task"] == {"drawer-close": 2, "reach": 2}
    pd = rows["s3"]["vs_policy_only"]
    assert pd["n_seeds"] == [2, 2] and pd["ci95"][0] <= pd["difference"] <= pd["ci95"][1]
    res = read_json(run_dir(out, "policy_only", 1) / "eval_reach-drawer-close_e2_s0_T5" / "results.json")
    assert res["meta"]["train_seed"] == 1
    w0 = (run_dir(out, "policy_only", 0) / "model.safetensors").read_bytes()
    assert w0 != (run_dir(out, "policy_only", 1) / "model.safetensors").read_bytes()  # two different trainings
    assert main([*argv[:-1], "0,1,2", "--variants", "policy_only"]) == 0  # adding a seed adds only its run
    spec = read_json(out / "ablation.json")
    assert spec["seeds"] == [0, 1, 2] and spec["variants"] == ["policy_only", "s3"]
    assert main([*argv[:-1], "1,1"]) == 2  # repeated seed refused


@pytest.mark.slow
def test_sweep_chooses_a_budget_on_validation_scenes(tiny_repro, tmp_path, capsys):
    """trivla-min sweep: one ablation per budget on validation scenes, a finished ablation's
    policies linked (not retrained) for its own budget, the choice rule, resumable, bad input."""
    import shutil

    from trivla_min.experiments.sweep import choose, main

    reused = tmp_path / "abl"
    shutil.copytree(tiny_repro / "ablation", reused)
    argv = ["--data", str(tiny_repro / "data"), "--video", str(tiny_repro / "video"), "--vlm", str(tiny_repro / "vlm"),
            "--out", str(tmp_path / "sweep"), "--preset", "tiny", "--tasks", "reach,drawer-close",
            "--episodes-per-task", "1", "--max-steps", "6", "--workers", "1", "--variants", "s3", "--seeds", "0",
            "--lr", "5e-4", "--budgets", "2,4", "--reference", "4", "--reuse", str(reused)]  # fmt: skip
    assert main(argv) == 0
    linked = tmp_path / "sweep" / "steps4" / "s3" / "seed0"
    assert linked.is_symlink() and linked.resolve() == (reused / "s3" / "seed0").resolve()
    assert (reused / "s3" / "seed0" / "eval_reach-drawer-close_e1_s0_T5_val" / "results.json").is_file()
    assert (tmp_path / "sweep" / "steps2" / "s3" / "seed0" / "model.json").is_file()  # trained at 2 steps
    js = json.loads((tmp_path / "sweep" / "sweep.json").read_text())
    (row,) = js["rows"]
    assert row["variant"] == "s3" and row["chosen"] in (2, 4) and "vs_reference" in row["budgets"]["2"]
    out = capsys.readouterr().out
    assert "reusing the trained policy" in out
    assert main(argv) == 0  # rerun: everything loaded, nothing trained or evaluated again
    again = capsys.readouterr().out
    assert "training s3" not in again and again.count("holds this evaluation: reusing it") == 2
    assert choose({1200: 0.4, 2400: 0.4, 4800: 0.3}, 2400) == 2400 and choose({1200: 0.5, 2400: 0.4}, 2400) == 1200
    assert choose({1200: 0.4, 4800: 0.4, 2400: 0.3}, 2400) == 1200
    assert main([*argv[:-4], "--budgets", "2,4", "--reference", "8"]) == 2  # reference not a budget
    assert main([*argv[:-4], "--budgets", "2,2"]) == 2
    # the chosen budget's held-out row: an ablation linking the sweep's policies, not training them
    from trivla_min.experiments import ablation

    held = tmp_path / "held"
    abl = [*argv[:-8], "--lr", "5e-4", "--out", str(held), "--steps", "2"]
    assert ablation.main([*abl, "--reuse", str(tmp_path / "sweep" / "steps2")]) == 0
    assert (held / "s3" / "seed0").resolve() == (tmp_path / "sweep" / "steps2" / "s3" / "seed0").resolve()
    out = capsys.readouterr().out
    assert "reusing the trained policy" in out and "training s3" not in out
    assert (held / "s3" / "seed0" / "eval_reach-drawer-close_e1_s0_T5" / "results.json").is_file()  # held out
    assert ablation.main([*abl, "--reuse", str(tmp_path / "nowhere")]) == 2  # not an ablation directory


@pytest.mark.slow
def test_ablation_with_condition_dropout(tiny_repro, tmp_path, capsys):
    """--condition-dropout trains the System 2/3 rows with it (recorded in the ablation and the run's
    config); a sweep with it never links an ablation's policies trained without it."""
    from trivla_min.core.utils import read_json
    from trivla_min.experiments import ablation, sweep

    common = ["--data", str(tiny_repro / "data"), "--video", str(tiny_repro / "video"), "--vlm",
              str(tiny_repro / "vlm"), "--preset", "tiny", "--tasks", "reach,drawer-close", "--episodes-per-task", "1",
              "--max-steps", "6", "--workers", "1", "--variants", "s3", "--lr", "5e-4",
              "--condition-dropout", "0.5"]  # fmt: skip
    out = tmp_path / "abl_cd"
    assert ablation.main([*common, "--out", str(out), "--steps", "2"]) == 0
    assert read_json(out / "ablation.json")["policy_overrides"] == {"condition_dropout": 0.5}
    assert read_json(out / "s3" / "seed0" / "config.json")["policy"]["condition_dropout"] == 0.5
    assert "cd0.5 | s3 |" in (out / "table4.md").read_text()
    capsys.readouterr()
    sw = tmp_path / "sweep_cd"
    assert sweep.main([*common, "--out", str(sw), "--budgets", "4", "--reference", "4",
                       "--reuse", str(tiny_repro / "ablation")]) == 0  # fmt: skip
    assert "reusing the trained policy" not in capsys.readouterr().out
    assert not (sw / "steps4" / "s3" / "seed0").is_symlink()
