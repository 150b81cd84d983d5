"""The chain scene, its task registry, experts, chain sampling, metric and demonstration format."""

from __future__ import annotations

import json

import numpy as np
import pytest

from trivla_min.experiments.chain_eval import ExpertAgent, bootstrap_ci, run_chain, summarize
from trivla_min.sim import chain_tasks as ct
from trivla_min.sim.chain_layout import FIXTURES, INITIAL, PARTS
from trivla_min.sim.chain_scene import ChainEnv


@pytest.fixture(scope="module")
def env():
    e = ChainEnv(render=False)
    yield e
    e.close()


def _fixture_of_body(model, body_id: int) -> str | None:
    name = model.body(body_id).name
    for prefix in PARTS:
        if name.startswith(prefix + "/"):
            return prefix
    return "puck" if name == "obj" else None


@pytest.mark.parametrize("pick", [0, 1])
def test_reset_reads_back_the_state_and_fixtures_do_not_touch(env, pick):
    initial = {f: sorted(INITIAL[f])[pick % len(INITIAL[f])] for f in FIXTURES}
    for seed in (0, 1):
        _, info = env.reset(seed=seed, initial=initial)
        assert info["symbolic"] == initial
        m, d = env.model, env.data
        for i in range(d.ncon):
            a, b = (_fixture_of_body(m, m.geom_bodyid[g]) for g in (d.contact[i].geom1, d.contact[i].geom2))
            assert a is None or b is None or a == b, f"{a} touches {b} at reset (seed {seed}, {initial})"


def test_layout_jitter_is_seeded_and_small(env):
    _, a = env.reset(seed=5)
    _, b = env.reset(seed=5)
    _, c = env.reset(seed=6)
    assert a["layout"] == b["layout"] and a["layout"] != c["layout"]
    for prefix, (_, _, pos) in PARTS.items():
        assert np.max(np.abs(np.subtract(c["layout"][prefix][:2], pos[:2]))) <= 0.02 + 1e-9


def test_registry_preconditions_effects_and_instructions():
    assert len(ct.SUBTASKS) >= 8
    heldout = {t for s in ct.SUBTASK_NAMES for t in ct.heldout_instructions(s)}
    train = {t for s in ct.SUBTASK_NAMES for t in ct.train_instructions(s)}
    assert not heldout & train and len(heldout) == 2 * len(ct.SUBTASKS)
    for s in ct.SUBTASKS.values():
        assert s.effect not in s.pre and s.fixture in FIXTURES
        st = {f: sorted(INITIAL[f])[0] for f in FIXTURES} | {s.fixture: s.pre[0]}
        assert ct.valid(s.name, st) and ct.apply(s.name, st)[s.fixture] == s.effect
        assert not ct.valid(s.name, ct.apply(s.name, st))


def test_chains_are_valid_seeded_and_never_demonstrated():
    chains = ct.sample_chains(50, seed=0, split="eval")
    assert chains == ct.sample_chains(50, seed=0, split="eval")
    train = {c["scene_seed"] for c in ct.sample_chains(50, seed=0, split="train")}
    assert not train & {c["scene_seed"] for c in chains}
    assert len({tuple(c["subtasks"]) for c in chains}) > 20  # varied orders and directions
    for c in chains:
        st = dict(c["initial"])
        assert len({ct.SUBTASKS[s].fixture for s in c["subtasks"]}) == 5  # no two of one category
        for s in c["subtasks"]:
            assert ct.valid(s, st)
            st = ct.apply(s, st)


@pytest.mark.parametrize("subtask", ["turn-faucet-right", "move-puck-left"])
def test_expert_from_a_random_start(env, subtask):
    start = next(c for c in ct.subtask_starts(2, seed=3) if c["subtasks"] == [subtask])
    rec = run_chain(env, ExpertAgent(), start, budget=360)
    assert rec["completed"] == 1, rec["results"]
    assert env.symbolic()[ct.SUBTASKS[subtask].fixture] == ct.SUBTASKS[subtask].effect


def test_one_chain_with_the_expert(env):
    rec = run_chain(env, ExpertAgent(), ct.sample_chains(1, seed=0)[0], budget=360)
    assert rec["completed"] == 5, rec["results"]
    assert [r["reason"] for r in rec["results"]] == ["success"] * 5


def test_side_effect_is_failure_and_reported(env):
    initial = {"drawer": "closed", "window": "closed", "faucet": "left", "light": "off", "puck": "left"}
    env.reset(seed=0, initial=initial)
    start = env.symbolic()
    env.set_instruction("turn on the light", "turn-on-light")
    env.data.qpos[env._qadr["drawer"]] = -0.15  # the drawer "bumped" open
    env.data.userdata[0] = 1.0  # and the light on: the effect alone would be a success
    ok, side = ct.judge(env, "turn-on-light", start)
    assert not ok and side == ["drawer"]


def test_button_toggles_the_light_once_per_press_and_state_replays(env):
    import mujoco

    env.reset(
        seed=0, initial={"drawer": "closed", "window": "closed", "faucet": "left", "light": "off", "puck": "left"}
    )
    saved = env.sim_state()
    a = env._qadr["button"]

    def hold(q: float, times: int = 3):
        for _ in range(times):
            env.data.qpos[a] = q
            mujoco.mj_forward(env.model, env.data)
            env._update_button()

    hold(-0.072)  # pressed (MetaWorld's 0.024 of the hole) and held: one toggle
    assert env.symbolic()["light"] == "on"
    hold(0.0)  # released: the latch opens
    hold(-0.072)
    assert env.symbolic()["light"] == "off"
    hold(0.0)
    hold(-0.072)
    env.set_sim_state(saved)  # the light lives in the simulator state
    assert env.symbolic()["light"] == "off"
    assert np.allclose(env.model.geom_rgba[env._lamp_geom], (0.25, 0.25, 0.25, 1.0))


def test_summary_average_length_and_intervals():
    recs = [{"completed": k, "results": []} for k in (5, 5, 4, 2, 0)]
    s = summarize(recs)
    assert s["avg_len"] == pytest.approx(3.2)
    assert s["success_at"]["1"]["rate"] == pytest.approx(0.8) and s["success_at"]["5"]["rate"] == pytest.approx(0.4)
    lo, hi = s["avg_len_ci95"]
    assert lo < 3.2 < hi
    assert bootstrap_ci(np.ones(10)) == (1.0, 1.0)


def test_chain_demos_are_a_dataset_and_resume(tmp_path):
    from data_tools import make_chain_demos as mcd
    from trivla_min.data import dataset as ds

    out = tmp_path / "chains"
    argv = ["--out", str(out), "--chains", "1", "--length", "2"]
    assert mcd.main(argv) == 0
    index = ds.verify(out)
    assert index["num_episodes"] == 2
    table = json.loads((out / "chains.json").read_text())["chains"][0]
    assert table["starts"] == [0, table["lengths"][0]] and len(table["subtasks"]) == 2
    metas = [json.loads((out / ds.episode_dirname("chains", k) / "episode.json").read_text()) for k in range(2)]
    assert [m["position"] for m in metas] == [0, 1] and metas[0]["chain_subtasks"] == table["subtasks"]
    for m in metas:
        assert m["instruction"] in ct.train_instructions(m["subtask"])
    first = ds.DemoDataset(out).episode(1)
    assert first["success"][-1] and not first["success"][:-1].any()
    # the action history of the second subtask continues from the first's last actions
    w = ds.DemoWindows(out, ds.WindowConfig(with_video=False, normalize=False, history=3))
    seg0 = np.array(w.data.array(0, "action"))
    at_start = w[int(w.lengths[0])]  # step 0 of segment 1
    assert at_start["episode"] == 1 and at_start["t"] == 0 and at_start["past_mask"].all()
    np.testing.assert_array_equal(at_start["past_actions"].numpy(), seg0[-3:])
    assert not w[0]["past_mask"].any()  # the chain's first step has no past
    from trivla_min.data.episode_log import EpisodeLog
    from trivla_min.viz.viser_app import EpisodeScene

    seg1 = EpisodeLog.from_dataset(ds.DemoDataset(out), 1)  # data_tools.view rebuilds a segment's scene
    assert seg1.meta["layout"] == metas[1]["layout"] and seg1.meta["subtask"] == metas[1]["subtask"]
    assert EpisodeScene(seg1).pos.shape[0] == len(seg1)
    import shutil

    shutil.rmtree(out / ds.episode_dirname("chains", 1))  # as if killed between segments
    (out / "index.json").unlink()
    assert mcd.main([*argv, "--workers", "2"]) == 0  # resumed by a worker process: any count may resume
    again = json.loads((out / ds.episode_dirname("chains", 1) / "episode.json").read_text())
    assert again["sha256"] == metas[1]["sha256"]  # the same segment, bit for bit


def test_cli_registers_eval_chains():
    from trivla_min.cli import COMMANDS

    assert COMMANDS["eval-chains"][0] == "trivla_min.experiments.chain_eval"


@pytest.fixture(scope="module")
def recorded_chain():
    """The first evaluation chain cut to its first two subtasks (move the puck left, then turn the
    light on), run by the expert with rendering and recorded step by step."""
    from trivla_min.viz.chain import ChainRecorder

    chain = dict(ct.sample_chains(1, seed=0)[0])
    chain["subtasks"] = chain["subtasks"][:2]
    assert chain["subtasks"] == ["move-puck-left", "turn-on-light"]  # the light test below needs it
    steps = ChainRecorder()
    with ChainEnv(render=True, image_size=64) as env:
        rec = run_chain(env, ExpertAgent(), chain, budget=360, on_step=steps)
        steps.finish(env)
    assert rec["completed"] == 2
    return steps, rec


def test_chain_recording_shows_instruction_changes(recorded_chain, tmp_path):
    from trivla_min.viz.chain import record_rrd
    from trivla_min.viz.rerun_log import read_rrd_summary

    steps, rec = recorded_chain
    path = record_rrd(steps, rec, tmp_path / "chain.rrd")
    s = read_rrd_summary(path)
    second = steps.starts[1][0]
    assert sorted(s["/instruction"]["steps"]) == [0, second]  # the instruction changes on the timeline
    assert len(s["/camera/static"]["steps"]) == len(steps.state)


def test_chain_viser_scene_follows_the_chain(recorded_chain, tmp_path):
    """The viser page of a chain: the composed scene rebuilt from the recorded layout and states,
    the puck moving, the lamp recoloured when the light goes on, the label naming the subtask."""
    from trivla_min.viz.chain import chain_episode_log
    from trivla_min.viz.viser_app import EpisodeScene, SceneHandles, export_html, free_port

    steps, rec = recorded_chain
    log = chain_episode_log(steps, rec)
    second = steps.starts[1][0]
    assert len(log) == len(steps.state) == sum(r["steps"] for r in rec["results"]) + 1  # + the final scene
    assert [seg["start"] for seg in log.meta["segments"]] == [0, second]
    assert [t for t, ok in enumerate(log.success) if ok] == [second - 1, len(log) - 2]
    sc = EpisodeScene(log)
    names = [g.name for g in sc.geoms]
    puck = next(i for i, n in enumerate(names) if n.endswith("_objGeom") and "/" not in n)  # not the drawer's
    assert np.linalg.norm(sc.pos[second, puck] - sc.pos[0, puck]) > 0.05  # the puck went to the other slot
    lamp = names.index(next(n for n in names if n.endswith("_lamp_bulb")))
    assert sc.rgba is not None and not np.allclose(sc.rgba[0, lamp], sc.rgba[-1, lamp])  # light off -> on
    assert np.allclose(sc.rgba[:second, lamp], sc.rgba[0, lamp])  # unchanged while moving the puck

    import viser

    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        handles = SceneHandles(server, sc)
        handles.show(second + 3)
        assert tuple(handles.meshes[lamp].color) == handles._rgb(sc.rgba[second + 3, lamp])
        assert "subtask 2/2 turn-on-light" in handles.label.text and "running" in handles.label.text
        handles.show(len(log) - 1)
        assert handles.label.text.endswith("success")
    finally:
        server.stop()
    html = export_html(log, tmp_path / "chain.html")
    assert "__VISER_EMBED_DATA__" in html.read_text(encoding="utf-8")


def test_evaluation_scenes_reset_to_their_state(env):
    for c in ct.sample_chains(100, seed=0):  # all 1000 and 1000 training ones checked once: docs/CHAINS.md
        _, info = env.reset(seed=c["scene_seed"], initial=c["initial"])
        assert info["symbolic"] == c["initial"]


def test_the_evaluation_set_is_fixed():
    import hashlib

    # sha256 of the first 100 evaluation chains (all 1000: 5747032a3b520cf2, docs/CHAINS.md); a change
    # here changes the benchmark: bump it only on purpose and say so in docs/CHAINS.md
    first = ct.sample_chains(100, seed=0, split="eval")
    assert hashlib.sha256(json.dumps(first, sort_keys=True).encode()).hexdigest()[:16] == "47c492cd5064a740"


def test_chain_eval_record_pairs_two_agents(tmp_path):
    """``eval-chains --record``: a "chains" record with each chain's count, paired in the docs' table."""
    from figures.results_tables import chains_table
    from trivla_min.core.record import read_record
    from trivla_min.experiments import chain_eval

    res = tmp_path / "results"
    for name, noise in (("clean", "0.0"), ("noisy", "1.0")):
        argv = ["--expert", "--chains", "3", "--action-noise", noise, "--out", str(tmp_path / name),
                "--record", str(res / f"{name}.json")]  # fmt: skip
        assert chain_eval.main(argv) == 0
    rec = read_record(res / "clean.json", "chains")
    assert rec["figures"]["completed"] == [5, 5, 5] and rec["figures"]["chain_index"] == [0, 1, 2]
    noisy = read_record(res / "noisy.json", "chains")["figures"]
    table = chains_table("clean", "noisy", results=res)
    rows = [line for line in table.splitlines() if line.startswith("| clean") or line.startswith("| noisy")]
    assert "**5.00**" in rows[0] and rows[0].endswith("| - |")
    diff = sum(noisy["completed"]) / 3 - 5
    assert f"{diff:+.2f} (" in rows[1] and "on 3 chains" in rows[1]
    # two "seeds" of a row joined with +: their mean per chain, paired per chain
    joined = [
        r for r in chains_table("clean", "clean+noisy", results=res).splitlines() if r.startswith("| clean + noisy")
    ]
    assert len(joined) == 1 and "| 2 | 3 |" in joined[0]
    assert f"**{(5 + sum(noisy['completed']) / 3) / 2:.2f}**" in joined[0] and f"{diff / 2:+.2f} (" in joined[0]


def test_chain_eval_resumes_after_a_kill(tmp_path, monkeypatch):
    """A chain evaluation killed part way keeps its finished chains (OUT/chains.partial.jsonl) and,
    rerun with the same command, gives the result of an uninterrupted run; other settings refuse."""
    from trivla_min.experiments import chain_eval

    argv = ["--expert", "--chains", "3", "--action-noise", "0.5"]
    assert chain_eval.main([*argv, "--out", str(tmp_path / "clean")]) == 0
    clean = json.loads((tmp_path / "clean" / "results.json").read_text())

    real, calls = chain_eval.run_chain, []

    def dies_on_the_third(*a, **k):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt  # as if killed during chain 2
        return real(*a, **k)

    out = tmp_path / "killed"
    monkeypatch.setattr(chain_eval, "run_chain", dies_on_the_third)
    with pytest.raises(KeyboardInterrupt):
        chain_eval.main([*argv, "--out", str(out)])
    partial = out / chain_eval.PARTIAL
    assert len(partial.read_text().splitlines()) == 3 and not (out / "results.json").exists()  # settings + 2
    with open(partial, "a") as f:
        f.write('{"index": 2, "cut')  # a line cut by the kill
    other = ["--expert", "--chains", "3", "--action-noise", "0.4", "--out", str(out)]
    assert chain_eval.main(other) == 2  # other settings: refused, the partial file untouched
    monkeypatch.setattr(chain_eval, "run_chain", lambda *a, **k: calls.append(1) or real(*a, **k))
    calls.clear()
    assert chain_eval.main([*argv, "--out", str(out)]) == 0
    assert len(calls) == 1 and not partial.exists()  # only the missing chain was run
    again = json.loads((out / "results.json").read_text())
    for key in ("avg_len", "avg_len_ci95", "success_at", "per_subtask"):
        assert again[key] == clean[key]
