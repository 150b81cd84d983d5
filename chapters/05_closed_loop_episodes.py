# %% [markdown]
# # Chapter 05: closed-loop episodes, seen in rerun and viser
#
# **What this reproduces from the paper.** The paper's success rates come from closed-loop
# rollouts: the policy sees a frame, predicts a 10-step action chunk, executes part of it, sees
# again. This chapter runs such rollouts on *held-out* scenes (MetaWorld's variations 40-49 and fresh
# seeded placements checked disjoint from training, docs/EVALUATION.md; never in a
# demonstration) and looks at them the way people in this field debug policies: both camera
# views, every predicted chunk drawn as an end-effector path next to the path the arm really took.
#
# **Goals.**
# 1. Run the shipped policy closed-loop with `trivla_min.experiments.evaluate`.
# 2. Read the result the way the evaluation reports it: success with a 95% interval, lengths,
#    per-system latency.
# 3. Record an episode for rerun (`.rrd`) and as a self-contained viser page (`.html`), and check
#    both files.
# 4. Run a long-horizon chain (five instructions in one scene, the paper's CALVIN-style metric)
#    and see the instruction change in both viewers.
#
# **Prerequisites.** Chapters 00 and 03. The chapter runs the policy that ships with the
# repository, `checkpoints/policy_only_mt10` (the cpu preset, 2,400 steps on MT10 with 30
# demonstrations per task; hashes checked on load). Set `POLICY` in section 1 to
# `checkpoints/policy_full_mt10` for the paper's full system on the shipped System 2/3 (about
# 3-4x slower per chunk), or to any trained run directory.
#
# **Runtime on a 2-core CPU.** Default: about 2 minutes (30 episodes on three tasks, the viewers'
# files, a chain of five subtasks with the scripted expert): 126 s of CPU, 160 s of wall time at a
# load average of 6 (measured from an empty `TRIVLA_OUT`, one torch thread, AMD EPYC, 2026-12-20,
# `results/chapter_runtimes_amd.json`). `TRIVLA_RETRAIN=1` trains the policy here with the shipped
# one's recipe (MT10 x 30 demonstrations, 2,400 steps; no DART noise) instead: about 6.5 minutes for
# the demonstrations (docs/EVALUATION.md) and 31 minutes of training
# (`checkpoints/policy_only_mt10/metrics.jsonl`, Intel Xeon) before the rest. Quick mode
# (`TRIVLA_QUICK=1`, what CI runs, 36 s of CPU) is only a smoke test: one short episode per task and
# a chain of two subtasks.
#
# **What you should see.** A success table, a figure of executed and predicted hand paths, an
# `.rrd` file that `rerun rrd verify` accepts and an HTML page you can open in any browser; then
# a chain of subtasks in one scene, recorded the same two ways.

# %%
import os
import subprocess
import sys
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from data_tools.make_demos import chapter_dataset
from trivla_min.core import checkpoints as ck
from trivla_min.core.utils import chapter_setup, exercise_solution, read_json, save_figure
from trivla_min.experiments.chain_eval import ExpertAgent, chain_instructions, run_chain
from trivla_min.experiments.evaluate import evaluate, markdown
from trivla_min.sim.chain_scene import ChainEnv
from trivla_min.sim.chain_tasks import sample_chains
from trivla_min.system1.train import TrainConfig, train
from trivla_min.viz.chain import ChainRecorder, chain_episode_log
from trivla_min.viz.chain import record_rrd as record_chain_rrd
from trivla_min.viz.rerun_log import read_rrd_summary, record_rrd
from trivla_min.viz.viser_app import export_html

QUICK, OUT, FIG = chapter_setup()  # TRIVLA_QUICK, TRIVLA_OUT, seeds, 1 torch thread, MUJOCO_GL=egl, Agg outside IPython

# %% [markdown]
# ## 1. The policy
#
# A trained policy is a run directory: weights (safetensors), its config and the normalisation
# statistics of its data. Evaluation loads it in each worker process.

# %%
POLICY = ck.default_dir() / "policy_only_mt10"  # or "policy_full_mt10", or any run directory
if os.environ.get("TRIVLA_RETRAIN") == "1":  # train it here instead (see the header)
    POLICY = OUT / "ch05_policy"
    train(chapter_dataset("mt10", 30, OUT), POLICY, TrainConfig.preset("cpu", steps=2400, lr=5e-4))
TASKS = ["drawer-open", "button-press-topdown", "push"]
print("policy:", POLICY, "| tasks:", TASKS)

# %% [markdown]
# ## 2. Closed-loop evaluation on held-out variations
#
# `evaluate` runs each task in its own worker process (both cores), plans episodes on the
# held-out variations with seeded flow noise, and returns a summary. Success is counted at the
# first step MetaWorld reports it.

# %%
episodes, max_steps = (1, 150) if QUICK else (10, 300)  # the shipped policy needs 70-120 steps here
summary, records, log = evaluate(POLICY, TASKS, episodes, seed=0, max_steps=max_steps, workers=2,
                                 record_first=True)  # fmt: skip
meta = {"ckpt": str(POLICY), "episodes_per_task": episodes, "seed": 0, "n_action_steps": "default",
        "max_steps": max_steps, "command": "evaluate(...) in chapter 05", "note": "chapter 05 run"}  # fmt: skip
print(markdown(summary, meta))

# %% [markdown]
# **Question:** with 10 episodes per task, how much can a success rate be trusted?
# **Answer:** little. A task that succeeds 7 times in 10 has a 95% Wilson interval of about
# 0.40-0.89: the evaluation prints intervals so that nobody reads a 0.1 difference as a result.

# %%
for r in records[:5]:
    print(f"{r['task']:<22} variation {r['variation']}  {r['instruction']!r:<45} "
          f"success={r['success']}  steps={r['steps']}  chunks={r['chunks']}")  # fmt: skip

# %% [markdown]
# The shipped policy's own record (`results/eval25_policy_only_mt10.json`: 25 held-out scenes per
# task, up to 500 steps) says how far ten scenes are from the truth:

# %%
record = read_json("results/eval25_policy_only_mt10.json")["figures"]["per_task"]
for t in TASKS:
    r, lo, hi = record[t]["success_rate"], *record[t]["ci95"]
    print(f"{t:<22} here {summary['per_task'][t]['success_rate']:.2f} of {episodes} | "
          f"record {r:.2f} of {record[t]['episodes']} (95% CI {lo:.2f}-{hi:.2f})")  # fmt: skip

# %% [markdown]
# ## 3. What the policy predicted, against what the arm did
#
# The first episode was recorded step by step into an `EpisodeLog`: frames, state, actions, the
# MuJoCo state, and every predicted chunk converted to a hand path (q_t + 1 cm x cumulative
# actions, MetaWorld's action scale). Drawn from above and from the side:

# %%
ee = log.ee_path()  # (L, 3) executed hand positions
fig, axes = plt.subplots(1, 3, figsize=(12, 3.6), gridspec_kw={"width_ratios": [1, 1, 1.2]})
for ax, (i, j, name) in zip(axes[:2], [(0, 1, "top (x, y)"), (1, 2, "side (y, z)")]):
    ax.plot(ee[:, i], ee[:, j], "-", color="tab:blue", lw=2, label="executed")
    for k, (_t, path) in enumerate(sorted(log.predicted_paths.items())):
        ax.plot(path[:, i], path[:, j], "-", color="tab:orange", alpha=0.8, lw=1, label="predicted" if k == 0 else None)
        ax.plot(path[0, i], path[0, j], "o", color="tab:orange", ms=3)
    ax.set_title(name, fontsize=9), ax.set_aspect("equal", adjustable="datalim"), ax.legend(fontsize=7)
t_mid = len(log) // 2
axes[2].imshow(np.concatenate([log.static[t_mid], log.wrist[t_mid]], axis=1))
axes[2].set_title(f"step {t_mid}: static | wrist", fontsize=9), axes[2].axis("off")
fig.suptitle(f"{log.task}, held-out variation {log.variation}: '{log.instruction}' "
             f"({'success' if log.succeeded else 'failure'} in {len(log)} steps)", fontsize=9)  # fmt: skip
fig.tight_layout()
save_figure(fig, FIG / "05_paths.png", dpi=110)
print(len(log.predicted_paths), "chunks predicted over", len(log), "steps")

# %% [markdown]
# ## 4. rerun: a recording to scrub through
#
# `record_rrd` logs the episode on a `step` timeline (camera views, state and action plots, the
# 3-D scene, executed and predicted paths) with a default layout, and saves it without opening a
# viewer. Open it later with `rerun FILE.rrd`.

# %%
rrd = record_rrd(log, OUT / "ch05_episode.rrd")
ok = subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify", str(rrd)], capture_output=True)
print(rrd, f"{rrd.stat().st_size / 1e6:.1f} MB", "| rerun rrd verify:", "ok" if ok.returncode == 0 else "FAILED")
assert ok.returncode == 0
entities = read_rrd_summary(rrd)
print(len(entities), "entity paths, e.g.", sorted(entities)[:6])

# %% [markdown]
# ## 5. viser: the 3-D scene in a page that needs no Python
#
# `export_html` rebuilds the MuJoCo scene (every geom as a mesh), poses it at every step from the
# recorded simulator state, draws the paths and the camera frustums with their images, and writes
# one self-contained page: open it in any browser. For a live server instead (on 127.0.0.1
# unless you say otherwise): `from trivla_min.viz.viser_app import serve; serve(log, port=8080,
# block=True)`. `trivla_min.viz.screenshot.screenshot_html(html, "page.png")` photographs the
# page with headless Chromium (about 30 s), as `figures/viewer_screenshots.py` does for the docs.

# %%
html = export_html(log, OUT / "ch05_episode.html")
print(html, f"{html.stat().st_size / 1e6:.1f} MB")

# %% [markdown]
# ## 6. A chain of instructions in one scene (CALVIN's protocol)
#
# The paper's headline metric is CALVIN's: five instructions in a row in one scene, scored by how
# many consecutive subtasks succeed (the "average length"). `trivla_min.sim.chain_scene` composes
# MetaWorld's drawer, window, faucet, button-with-lamp and a puck into one scene
# (docs/CHAINS.md); `run_chain` switches the instruction the step after a subtask succeeds and
# stops at the first failure or side effect. Here the scripted expert runs evaluation chain 0
# (quick mode: its first two subtasks), recorded step by step. A trained policy runs the same
# loop: `trivla-min eval-chains --ckpt RUN --chains 100 --record-rrd F.rrd --record-html F.html`.

# %%
chain = dict(sample_chains(1, seed=0, split="eval")[0])
chain["subtasks"] = chain["subtasks"][: 2 if QUICK else 5]  # quick mode: two subtasks
steps = ChainRecorder()
with ChainEnv(render=True, image_size=64) as chain_env:
    chain_record = run_chain(chain_env, ExpertAgent(), chain, instructions=chain_instructions(chain), on_step=steps)
    steps.finish(chain_env)  # the scene after the last action, so the last outcome shows
print("initial state:", chain_record["initial"])
for k, res in enumerate(chain_record["results"]):
    print(f"  {k + 1}. {res['subtask']:18s} '{res['instruction']}': {res['reason']} after {res['steps']} steps")
print(f"completed {chain_record['completed']} of {len(chain['subtasks'])} subtasks")
chain_rrd = record_chain_rrd(steps, chain_record, OUT / "ch05_chain.rrd")
chain_html = export_html(chain_episode_log(steps, chain_record), OUT / "ch05_chain.html", fps=20)
print(chain_rrd, "and", chain_html, "(rerun: the instruction and the subtask index on the timeline)")

# %% [markdown]
# ## Summary
#
# - Evaluation is closed-loop on held-out variations, with seeded noise, intervals, lengths and
#   per-system latency; a few episodes per task give wide intervals.
# - Every predicted chunk can be drawn as a hand path: where the prediction and the executed path
#   part, the policy was surprised by the world (or the world by the policy).
# - rerun recordings and viser pages are files: they travel with a bug report.
# - A chain is one episode with several instructions: the viewers show which one is in force.
#
# ## Exercises
#
# 1. Rerun the evaluation with `n_action_steps=5` (re-plan twice per chunk). Does success change?
#    What does it cost in latency per executed action?
# 2. Evaluate with held-out phrasings: `evaluate(..., instructions={t: list(heldout_instructions(t))
#    for t in TASKS})` (`trivla_min.sim.language`). Which tasks does a rephrasing break?
# 3. Fill in `path_error` below: the mean distance (m) between each predicted path's *second*
#    point and the executed hand position one step later. The cell checks your answer.


# %%
def path_error(log) -> float:
    # YOUR CODE HERE replaces the next line; None skips the check (TRIVLA_SOLUTIONS=1: the solution)
    return exercise_solution("path_error", log)


answer = path_error(log)
if answer is not None:
    ee = log.ee_path()
    expected = float(np.mean([np.linalg.norm(p[1] - ee[t + 1]) for t, p in log.predicted_paths.items()
                              if t + 1 < len(ee)]))  # fmt: skip
    assert abs(answer - expected) < 1e-6, f"got {answer}, expected {expected}"
    print("correct:", answer)
else:
    print("exercise 3 not attempted")
