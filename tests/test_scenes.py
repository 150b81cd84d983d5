"""Held-out evaluation scenes (trivla_min.sim.scenes) and the statistics of trivla_min.experiments.stats."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from trivla_min.experiments import stats
from trivla_min.sim import scenes as sc
from trivla_min.sim.env import MetaWorldEnv
from trivla_min.sim.variations import EVAL_VARIATIONS, TRAIN_VARIATIONS, mt1


@pytest.mark.parametrize("task", ["reach", "drawer-open"])
def test_eval_scenes_are_distinct_and_disjoint_from_training(task):
    ids = sc.eval_scenes(task)
    assert len(ids) == sc.N_EVAL_SCENES == len(set(ids))
    assert not set(ids) & set(TRAIN_VARIATIONS)
    assert all(i in EVAL_VARIATIONS or i >= sc.FIRST_FRESH for i in ids)
    train = np.stack([pickle.loads(mt1(task).train_tasks[v].data)["rand_vec"] for v in TRAIN_VARIATIONS])
    vecs = np.stack([pickle.loads(sc.scene_task(task, i).data)["rand_vec"] for i in ids])
    d_min = sc.min_distance(task)
    assert np.linalg.norm(vecs[:, None] - train[None], axis=-1).min() >= d_min
    pair = np.linalg.norm(vecs[:, None] - vecs[None], axis=-1)
    np.fill_diagonal(pair, np.inf)
    assert pair.min() >= d_min
    report = sc.scene_report(task)
    assert report["scenes"] == list(ids) and min(report["min_distance_to_training"]) >= d_min


def test_fresh_scenes_are_fixed_by_the_seed():
    """The same scenes in every process and every run (not the OS-seeded generator of a new env),
    pinned to the values drawn when the protocol was made."""
    first = [pickle.loads(t.data)["rand_vec"] for t in sc.fresh_tasks("reach")]
    sc.fresh_tasks.cache_clear()
    again = [pickle.loads(t.data)["rand_vec"] for t in sc.fresh_tasks("reach")]
    assert all(np.array_equal(a, b) for a, b in zip(first, again))
    assert np.allclose(first[0], [0.056518, 0.678606, 0.02, -0.054684, 0.805178, 0.291362], atol=1e-6)
    assert sc.eval_scenes("drawer-open")[:5] == (45, 46, 47, 50, 51)


def test_fresh_scene_is_a_real_placement_and_repeatable():
    env = MetaWorldEnv("reach", render=False)
    try:
        env.reset(variation=57)
        goal_a = env.privileged()["goal_pos"]
        vec = pickle.loads(sc.scene_task("reach", 57).data)["rand_vec"]
        assert np.allclose(goal_a, vec[3:], atol=1e-6)  # reach's rand_vec = object xyz, goal xyz
        env.reset(variation=3)
        assert not np.allclose(env.privileged()["goal_pos"], goal_a)
        env.reset(variation=57)
        assert np.allclose(env.privileged()["goal_pos"], goal_a)  # deterministic
        for _ in range(150):  # the scripted expert solves it: the scene is valid
            _, _, done, _, _ = env.step(env.expert_action())
            if done:
                break
        assert done
        with pytest.raises(ValueError, match="0..99"):
            env.reset(variation=100)
    finally:
        env.close()


def _run(seed, table, path="x"):
    return {"path": path, "ckpt": None, "train_seed": seed, "instructions": "canonical",
            "scenes": {t: dict(enumerate(v)) for t, v in table.items()}}  # fmt: skip


def test_bootstrap_interval_and_paired_difference():
    rng = np.random.default_rng(0)
    a = [_run(s, {"reach": rng.random(25) < 0.7, "push": rng.random(25) < 0.4}) for s in range(3)]
    b = [_run(s, {"reach": rng.random(25) < 0.5, "push": rng.random(25) < 0.4}) for s in range(3)]
    sa = stats.success(a, n_boot=500)
    assert sa["ci95"][0] <= sa["success"] <= sa["ci95"][1] and sa["n_seeds"] == 3
    assert sa["scenes_per_task"] == {"push": 25, "reach": 25}
    same = stats.paired_difference(a, a, n_boot=300)
    assert same["difference"] == 0.0
    d = stats.paired_difference(a, b, n_boot=500)
    assert d["difference"] == pytest.approx(sa["success"] - stats.success(b, n_boot=100)["success"])
    assert d["ci95"][0] <= d["difference"] <= d["ci95"][1]
    # pairing removes the scene-to-scene spread: A vs A shifted by one success per task is tight
    hi = [_run(0, {"reach": np.r_[np.ones(13), np.zeros(12)], "push": np.r_[np.ones(5), np.zeros(20)]})]
    lo = [_run(0, {"reach": np.r_[np.ones(12), np.zeros(13)], "push": np.r_[np.ones(4), np.zeros(21)]})]
    pd = stats.paired_difference(hi, lo, n_boot=500)
    assert pd["difference"] == pytest.approx(0.04) and pd["ci95"][0] >= 0.0


def test_stats_refuses_what_it_cannot_compare(tmp_path):
    a = [_run(0, {"reach": [1, 0, 1]})]
    with pytest.raises(ValueError, match="seed repeated"):
        stats.success(a + a)
    with pytest.raises(ValueError, match="different scenes"):
        stats.paired_difference(a, [_run(0, {"reach": [1, 0]})])
    with pytest.raises(ValueError, match="not evaluated"):
        stats.success([_run(0, {"reach": [1]}), _run(1, {"push": [1]})], tasks=["reach", "push"])


def test_load_run_averages_repeats_of_a_scene(tmp_path):
    eps = [{"task": "reach", "variation": 40, "success": s} for s in (True, False)]
    eps += [{"task": "reach", "variation": 41, "success": True}]
    (tmp_path / "results.json").write_text(json.dumps({"meta": {"train_seed": 2, "ckpt": "c"}}))
    (tmp_path / "episodes.jsonl").write_text("\n".join(json.dumps(e) for e in eps) + "\n")
    run = stats.load_run(tmp_path)
    assert run["train_seed"] == 2 and run["scenes"] == {"reach": {40: 0.5, 41: 1.0}}
    s = stats.success([run], n_boot=200)
    assert s["success"] == 0.75 and s["scenes_per_task"] == {"reach": 2}  # two scenes, not three episodes
    (tmp_path / "episodes.jsonl").write_text("{not json\n")
    with pytest.raises(ValueError, match="episodes.jsonl:1"):
        stats.load_run(tmp_path)


def test_compare_command_on_eval_records(tmp_path, capsys):
    """`trivla-min compare A --vs B --record R` from two eval records: prints and records A - B."""
    from trivla_min.core.record import read_record, write_record

    def rec(name, successes):
        eps = [{"task": "reach", "episode": i, "variation": 40 + i, "seed": i, "instruction": "x", "success": s,
                "steps": 10} for i, s in enumerate(successes)]  # fmt: skip
        return write_record(tmp_path / f"{name}.json", "eval", {"meta": {"train_seed": 0}, "episodes": eps})

    a, b = rec("a", [True, True, False, True]), rec("b", [True, False, False, True])
    assert stats.main([str(a), "--vs", str(b), "--n-boot", "200", "--record", str(tmp_path / "c.json")]) == 0
    out = capsys.readouterr().out
    assert "A - B, paired on the same scenes: +0.250" in out
    c = read_record(tmp_path / "c.json", "compare")["figures"]
    assert c["paired"]["difference"] == pytest.approx(0.25) and c["success_a"]["success"] == 0.75


def test_paired_difference_by_difficulty_group(tmp_path):
    """Table 3's columns: A - B within easy / middle / hard, reported only where each group holds
    enough tasks (50-task runs), and rendered by the docs' compare_groups table."""
    from figures import results_tables as rt
    from trivla_min.core.record import write_record
    from trivla_min.sim.tasks import DIFFICULTY, MT10, MT50

    rng = np.random.default_rng(1)
    a = [_run(0, {t: (rng.random(10) < (0.9 if DIFFICULTY[t] == "easy" else 0.3)) for t in MT50})]
    b = [_run(0, {t: (rng.random(10) < 0.3) for t in MT50})]
    g = stats.by_difficulty(a, b, n_boot=300)
    assert list(g) == ["easy", "middle", "hard"] and [g[k]["tasks"] for k in g] == [28, 11, 11]
    easy = [t for t in MT50 if DIFFICULTY[t] == "easy"]
    assert g["easy"]["difference"] == pytest.approx(stats.paired_difference(a, b, 300, tasks=easy)["difference"])
    assert g["easy"]["ci95"][0] > 0.3 and abs(g["middle"]["difference"]) < g["easy"]["difference"]
    assert stats.by_difficulty([_run(0, {t: [1] for t in MT10})], [_run(0, {t: [0] for t in MT10})], 100) == {}
    figures = {"a": ["results/eval_a_mt50.json"], "b": ["runs/b/eval_mt50_e10_s0_T5"],
               "paired": stats.paired_difference(a, b, 300),
               "paired_by_difficulty": g}  # fmt: skip
    write_record(tmp_path / "c.json", "compare", figures, command="trivla-min compare ...")
    md = rt.compare_groups("c", results=tmp_path)
    assert f"**{g['hard']['difference']:+.3f}**" in md and md.count("\n") == 3
    assert "| eval_a_mt50 | runs/b |" in md  # a record by its stem, an eval directory by its run
    write_record(tmp_path / "m.json", "compare", {**figures, "paired_by_difficulty": {}}, command="x")
    with pytest.raises(ValueError, match="no per-difficulty differences"):
        rt.compare_groups("m", results=tmp_path)
