"""Closed-loop evaluation: the protocol, the statistics, and a tiny untrained policy end to end."""

from __future__ import annotations

import importlib.util
import json

import pytest

from trivla_min.experiments import evaluate as ev
from trivla_min.sim.variations import EVAL_VARIATIONS


def test_wilson_interval_known_values():
    lo, hi = ev.wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = ev.wilson_interval(5, 10)
    assert (lo, hi) == (pytest.approx(0.2366, abs=1e-4), pytest.approx(0.7634, abs=1e-4))
    lo, hi = ev.wilson_interval(10, 10)
    assert lo == pytest.approx(0.7225, abs=1e-4) and hi == 1.0


def test_plan_walks_distinct_held_out_scenes_and_cycles_phrasings():
    from trivla_min.sim.scenes import N_EVAL_SCENES, eval_scenes

    plan = ev.plan_episodes("reach", 12, seed=3, phrasings=["a", "b", "c"])
    # reach's 10 MetaWorld held-out variations are all disjoint from training: they come first
    assert [p["variation"] for p in plan] == list(EVAL_VARIATIONS) + [50, 51]
    assert all(p["variation"] >= 40 for p in plan)  # never a training variation
    assert len({p["seed"] for p in plan}) == 12
    long = ev.plan_episodes("reach", N_EVAL_SCENES + 2, seed=3)
    assert [p["variation"] for p in long] == list(eval_scenes("reach")) + list(eval_scenes("reach")[:2])
    assert len({p["seed"] for p in long}) == N_EVAL_SCENES + 2  # repeats of a scene get new seeds
    assert [p["instruction"] for p in plan[:4]] == ["a", "b", "c", "a"]
    assert plan == ev.plan_episodes("reach", 12, seed=3, phrasings=["a", "b", "c"])  # a pure function
    assert ev.plan_episodes("reach", 1, seed=0)[0]["instruction"]  # canonical by default


def test_summary_groups_and_means():
    eps = [{"task": "reach", "success": s, "steps": 50 if s else 500} for s in (True, True, False, True)]
    eps += [{"task": "push", "success": s, "steps": 80 if s else 500} for s in (False, False, True, False)]
    s = ev.summarize(eps, {"head": [0.004, 0.006], "chunk": [0.01, 0.02]})
    assert s["per_task"]["reach"]["success_rate"] == 0.75
    assert s["per_task"]["reach"]["mean_steps_success"] == 50
    assert s["per_difficulty"]["easy"]["successes"] == 3 and s["per_difficulty"]["hard"]["successes"] == 1
    assert s["overall"]["mean_over_tasks"] == 0.5
    assert s["latency_ms"]["head"]["p50_ms"] == pytest.approx(5.0)
    md = ev.markdown(s, {"ckpt": "x", "command": "c", "episodes_per_task": 4, "seed": 0, "n_action_steps": 8,
                         "max_steps": 500, "note": "n"})  # fmt: skip
    assert "| reach | easy | 3/4 = 0.75 |" in md and "mean over tasks" in md


@pytest.fixture(scope="module")
def tiny_ckpt(tiny_dataset, tmp_path_factory):
    from trivla_min.core.utils import torch_threads
    from trivla_min.system1.train import TrainConfig, train

    out = tmp_path_factory.mktemp("runs") / "tiny"
    with torch_threads(1):
        train(tiny_dataset, out, TrainConfig.preset("tiny", steps=4), quiet=True)
    return out


def test_eval_end_to_end_two_workers(tiny_ckpt, tmp_path, capfd):
    """Two workers run one job per episode (each printing a line when it ends): the episodes are
    those of one process, action for action, in task and episode order."""
    phr = tmp_path / "phr.json"
    phr.write_text(json.dumps({"reach": ["move the gripper to the goal", "reach the target"]}))
    out = tmp_path / "eval"
    rc = ev.main(["--ckpt", str(tiny_ckpt), "--tasks", "reach,button-press-topdown", "--episodes-per-task", "2",
                  "--seed", "0", "--max-steps", "12", "--instructions", str(phr), "--out", str(out),
                  "--n-action-steps", "5"])  # fmt: skip
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    assert set(res["per_task"]) == {"reach", "button-press-topdown"}
    assert res["overall"]["episodes"] == 4
    assert res["meta"]["instructions"] == f"{phr} (canonical for ['button-press-topdown'])"  # what ran, per task
    eps = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    reach = [e for e in eps if e["task"] == "reach"]
    assert [e["instruction"] for e in reach] == ["move the gripper to the goal", "reach the target"]
    assert all(e["steps"] <= 12 for e in eps)
    assert all(e["chunks"] == -(-e["steps"] // 5) for e in eps)  # re-plans every 5 steps
    for part in ("image_encoder", "instruction", "head", "chunk"):
        assert res["latency_ms"][part]["p50_ms"] > 0
    assert "success" in (out / "results.md").read_text()
    printed = capfd.readouterr().out
    assert "mean over tasks" in printed
    assert all(f"{t} episode {i}/2: " in printed for t in ("reach", "button-press-topdown") for i in (1, 2))
    _, one, _ = ev.evaluate(tiny_ckpt, ["reach", "button-press-topdown"], 2, seed=0, max_steps=12, workers=1,
                            n_action_steps=5, instructions=json.loads(phr.read_text()))  # fmt: skip
    assert [{k: v for k, v in e.items() if k != "seconds"} for e in eps] == \
        [{k: v for k, v in json.loads(json.dumps(e)).items() if k != "seconds"} for e in one]  # fmt: skip


def test_validation_scenes_are_the_training_variations_no_demonstration_used(tiny_dataset, tiny_ckpt, tmp_path):
    from trivla_min.data.dataset import demo_variations
    from trivla_min.sim.scenes import eval_scenes
    from trivla_min.sim.variations import TRAIN_VARIATIONS

    used = demo_variations(tiny_dataset)
    val = ev.validation_scenes(tiny_dataset, ["reach"])
    assert used["reach"] and not set(val["reach"]) & set(used["reach"])
    assert set(val["reach"]) | set(used["reach"]) == set(TRAIN_VARIATIONS)
    assert not set(val["reach"]) & set(eval_scenes("reach"))  # never a held-out scene
    with pytest.raises(ValueError, match="no demonstrations of"):
        ev.validation_scenes(tiny_dataset, ["drawer-open"])
    out = tmp_path / "val"
    args = ["--ckpt", str(tiny_ckpt), "--tasks", "reach", "--episodes-per-task", "3", "--max-steps", "4"]
    rc = ev.main([*args, "--workers", "1", "--scenes", "validation", "--data", str(tiny_dataset), "--out", str(out)])
    assert rc == 0
    eps = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert [e["variation"] for e in eps] == val["reach"][:3]
    meta = json.loads((out / "results.json").read_text())["meta"]
    assert meta["scenes"].startswith("validation") and "validation scenes" in meta["note"]
    assert ev.main(["--ckpt", str(tiny_ckpt), "--tasks", "reach", "--scenes", "validation"]) == 2  # no --data


def test_eval_is_deterministic_in_process(tiny_ckpt):
    a, eps_a, _ = ev.evaluate(tiny_ckpt, ["reach"], 1, seed=4, max_steps=8, workers=1)
    b, eps_b, _ = ev.evaluate(tiny_ckpt, ["reach"], 1, seed=4, max_steps=8, workers=1)
    strip = [{k: v for k, v in e.items() if k != "seconds"} for e in eps_a]
    assert strip == [{k: v for k, v in e.items() if k != "seconds"} for e in eps_b]


def test_views_are_rendered_only_where_the_policy_replans(tiny_ckpt):
    """run_episode renders the two views only for the steps after which the policy re-plans (the
    others' are never looked at); the actions are those of an episode with every frame rendered."""
    from pathlib import Path

    from trivla_min.sim.env import MetaWorldEnv

    policy = ev._load_policy(str(Path(tiny_ckpt).resolve()), 3)
    plan = ev.plan_episodes("reach", 1, seed=2)[0]
    env = MetaWorldEnv("reach", image_size=policy.config.image_size, max_steps=13)
    real, asked = env.step, []
    try:
        env.step = lambda a, render=True: asked.append(render) or real(a, render)
        lazy = ev.run_episode(env, policy, plan, 13)
        env.step = lambda a, render=True: real(a, True)
        full = ev.run_episode(env, policy, plan, 13)
    finally:
        env.close()
    assert asked == [t % 3 == 2 for t in range(13)]  # a chunk of 3 actions, then the views for the next
    assert lazy["steps"] == full["steps"] == 13 and lazy["chunks"] == full["chunks"] == 5
    assert lazy["actions_sha256"] == full["actions_sha256"]


def test_an_episode_does_not_depend_on_what_its_env_ran_before(tiny_ckpt):
    """Pool workers keep one env per task and get its episodes in any order: an episode run after
    others, in reverse order, is the episode run in a fresh env (the same actions)."""
    from pathlib import Path

    from trivla_min.sim.env import MetaWorldEnv

    policy = ev._load_policy(str(Path(tiny_ckpt).resolve()), 3)
    plans = ev.plan_episodes("drawer-open", 3, seed=1)
    fresh = []
    for plan in plans:
        with MetaWorldEnv("drawer-open", image_size=policy.config.image_size, max_steps=12) as env:
            fresh.append(ev.run_episode(env, policy, plan, 12)["actions_sha256"])
    with MetaWorldEnv("drawer-open", image_size=policy.config.image_size, max_steps=12) as env:
        kept = [ev.run_episode(env, policy, plan, 12)["actions_sha256"] for plan in reversed(plans)]
    assert kept[::-1] == fresh and len(set(fresh)) == 3


def test_a_killed_evaluation_resumes_the_tasks_it_had_not_finished(tiny_ckpt, tmp_path, capsys, monkeypatch):
    tasks, resume = ["reach", "button-press-topdown"], tmp_path / "tasks"
    full, eps_full, _ = ev.evaluate(tiny_ckpt, tasks, 2, seed=3, max_steps=8, workers=1, resume=resume)
    assert sorted(f.name for f in resume.iterdir()) == ["button-press-topdown.json", "reach.json"]
    (resume / "button-press-topdown.json").unlink()  # killed while the second task ran
    ran = []
    real = ev._worker
    monkeypatch.setattr(ev, "_worker", lambda job: ran.append(job["task"]) or real(job))
    again, eps_again, _ = ev.evaluate(tiny_ckpt, tasks, 2, seed=3, max_steps=8, workers=1, resume=resume)
    assert ran == ["button-press-topdown"]
    assert "resuming: 1 of 2 tasks" in capsys.readouterr().out
    strip = lambda eps: [{k: v for k, v in e.items() if k != "seconds"} for e in eps]  # noqa: E731
    assert strip(eps_again) == strip(eps_full) and again["overall"] == full["overall"]
    # another evaluation seed is another set of plans: nothing is reused
    ran.clear()
    ev.evaluate(tiny_ckpt, tasks, 2, seed=4, max_steps=8, workers=1, resume=resume)
    assert ran == tasks
    assert "holds another evaluation of reach" in capsys.readouterr().out
    # a damaged file is run again, not trusted
    (resume / "reach.json").write_text("{not json")
    ran.clear()
    ev.evaluate(tiny_ckpt, tasks, 2, seed=4, max_steps=8, workers=1, resume=resume)
    assert ran == ["reach"]


def test_bad_inputs_give_clear_errors(tiny_ckpt, tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"push": ["x"]}))
    assert ev.main(["--ckpt", str(tiny_ckpt), "--tasks", "reach", "--instructions", str(bad)]) == 2
    assert "not being evaluated" in capsys.readouterr().err
    assert ev.main(["--ckpt", str(tiny_ckpt), "--tasks", "reachh"]) == 2
    assert "did you mean reach" in capsys.readouterr().err
    with pytest.raises(FileNotFoundError, match="no finished policy"):
        ev.evaluate(tmp_path, ["reach"], 1)


def test_record_flags(tiny_ckpt, tmp_path, capsys):
    have = importlib.util.find_spec("trivla_min.viz.rerun_log") and importlib.util.find_spec("trivla_min.viz.viser_app")
    rrd = tmp_path / "ep.rrd"
    args = ["--ckpt", str(tiny_ckpt), "--tasks", "reach", "--episodes-per-task", "1", "--max-steps", "6",
            "--record-rrd", str(rrd), "--out", str(tmp_path / "e"), "--workers", "1"]  # fmt: skip
    rc = ev.main(args)
    if have:
        assert rc == 0 and rrd.is_file() and rrd.stat().st_size > 0
    else:
        assert rc == 2 and "viewers not installed" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# s2s3 end to end: tiny System 2/3 runs -> train-policy CLI -> eval CLI re-attaches them
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_sources(tiny_dataset, tmp_path_factory):
    """Tiny System 3 and System 2 runs trained here for a few steps (seconds)."""

    from trivla_min.core.utils import torch_threads
    from trivla_min.system2.train import train_or_load_vlm
    from trivla_min.system3.train import VideoTrainConfig, train_or_load_video

    root = tmp_path_factory.mktemp("sources")
    with torch_threads(1):
        train_or_load_video(tiny_dataset, VideoTrainConfig.preset("tiny", ae_steps=4, unet_steps=4),
                            root / "video", verbose=False)  # fmt: skip
        train_or_load_vlm(tiny_dataset, "tiny", root / "vlm", steps=3)
    return root / "video", root / "vlm"


def test_s2s3_train_and_eval_reattach_sources(tiny_dataset, tiny_sources, tmp_path, capsys):
    from trivla_min.core.checkpoints import load_checkpoint
    from trivla_min.system1.checkpoint import load_policy_with_sources
    from trivla_min.system1.train import main as train_main

    video, vlm = tiny_sources
    run = tmp_path / "s2s3"
    args = ["--data", str(tiny_dataset), "--variant", "s2s3", "--video", str(video), "--vlm", str(vlm),
            "--preset", "tiny", "--steps", "3", "--out", str(run)]  # fmt: skip
    assert train_main(args) == 0
    assert "building the condition cache" in capsys.readouterr().out
    info = json.loads((run / "condition_cache" / "cache.json").read_text())
    assert set(info["keys"]) == {"F_p_static", "F_p_wrist", "Q_vl", "Q_vl_mask"}
    _, cfg, extra = load_checkpoint(run, "trivla-policy")
    assert extra["sources"]["video"]["path"] == str(video.resolve())
    assert extra["sources"]["vlm"]["path"] == str(vlm.resolve())
    vs = json.loads((video / "model.json").read_text())["config"]["unet"]
    assert cfg["video_former"]["frames"] == vs["frames"] and cfg["video_former"]["feature_size"] == vs["feature_size"]
    assert cfg["vl_dim"] == 32  # tiny VLM's LM width, inferred from the loaded module
    assert train_main(args) == 0  # finished: cache reused, nothing trained
    out = capsys.readouterr().out
    assert "reusing the condition cache" in out and "loading it, no training" in out

    policy = load_policy_with_sources(run)
    assert set(policy.sources) == {"video", "vlm"}
    res_dir = tmp_path / "eval"
    rc = ev.main(["--ckpt", str(run), "--tasks", "reach", "--episodes-per-task", "1", "--max-steps", "6",
                  "--workers", "1", "--out", str(res_dir)])  # fmt: skip
    assert rc == 0
    res = json.loads((res_dir / "results.json").read_text())
    assert res["meta"]["sources"] == {"video": str(video.resolve()), "vlm": str(vlm.resolve())}
    for part in ("system3", "system2", "video_former", "head"):
        assert res["latency_ms"][part]["n"] >= 1, part

    moved = tmp_path / "vlm_moved"
    vlm.rename(moved)
    try:
        assert ev.main(["--ckpt", str(run), "--tasks", "reach", "--episodes-per-task", "1", "--max-steps", "2",
                        "--workers", "1", "--out", str(tmp_path / "e2")]) == 2  # fmt: skip
        assert "missing now" in capsys.readouterr().err
        rc = ev.main(["--ckpt", str(run), "--tasks", "reach", "--episodes-per-task", "1", "--max-steps", "2",
                      "--workers", "1", "--vlm", str(moved), "--out", str(tmp_path / "e3")])  # fmt: skip
        assert rc == 0  # --vlm override
    finally:
        moved.rename(vlm)


@pytest.mark.slow
def test_eval_suite_chains_runs_a_policy_on_the_chain_set(tiny_ckpt, tmp_path):
    """`trivla-min eval --suite chains`: the first N evaluation chains of the long-horizon set,
    the policy acting in the chain scene, scored by average length (trivla_min.experiments.chain_eval)."""
    out = tmp_path / "chains"
    assert ev.main(["--ckpt", str(tiny_ckpt), "--suite", "chains", "--episodes-per-task", "1", "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["chains"] == 1 and 0.0 <= res["avg_len"] <= 5.0 and res["meta"]["instructions"] == "canonical"
    assert res["meta"]["command"].startswith("trivla-min eval --ckpt")
