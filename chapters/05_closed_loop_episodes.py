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
# 1. Load (or train) a policy and run it closed-loop with `trivla_min.experiments.evaluate`.
# 2. Read the result the way the evaluation reports it: success with a 95% interval, lengths,
#    per-system latency.
# 3. Record an episode for rerun (`.rrd`) and as a self-contained viser page (`.html`), and check
#    both files.
# 4. Run a long-horizon chain (five instructions in one scene, the paper's CALVIN-style metric)
#    and see the instruction change in both viewers.
#
# **Prerequisites.** Chapters 00 and 03. By default the chapter runs the policy that ships with
# the repository, `checkpoints/policy_only_mt10` (trained on MT10, 30 demonstrations per task;
# `TRIVLA_POLICY=checkpoints/policy_full_mt10` runs the paper's full system on the shipped
# System 2/3 instead, about 4x slower per chunk). `TRIVLA_POLICY` takes any trained run
# directory; `TRIVLA_RETRAIN=1` ignores the shipped policy, and then the chapter uses the full
# system of `trivla-min ablation` (`runs/ablation_mt10_30n/s2s3/seed0`) if it exists, or trains a small
# policy itself (quick mode: a few seconds, untrained in all but name).
#
# **Runtime on a 2-core CPU.** About 1 minute in quick mode; about 10 minutes otherwise (a
# small policy is trained on three tasks unless `TRIVLA_POLICY` is set).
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

from trivla_min.core.utils import chapter_setup, exercise_solution, save_figure

QUICK, OUT, FIG = chapter_setup()  # TRIVLA_QUICK, TRIVLA_OUT, seeds, 1 torch thread, MUJOCO_GL=egl, Agg outside IPython

# %% [markdown]
# ## 1. A policy: load one, or train a small one
#
# `train` is train-or-load: if the run directory already holds a finished policy with the same
# configuration, it is loaded and nothing is trained.

# %%
from data_tools.make_demos import chapter_dataset  # noqa: E402
from trivla_min.core import checkpoints as ck  # noqa: E402
from trivla_min.system1.train import TrainConfig, train  # noqa: E402

TASKS = ["reach"] if QUICK else ["reach", "drawer-open", "button-press-topdown"]
policy_dir = os.environ.get("TRIVLA_POLICY")
shipped = ck.default_dir() / "policy_only_mt10"  # ships with the repository (hashes checked on load)
full_system = OUT / "ablation_mt10_30n" / "s2s3" / "seed0"  # trivla-min ablation's s2s3 row, if it has been run
if not policy_dir and os.environ.get("TRIVLA_RETRAIN") != "1" and (shipped / "model.json").is_file():
    policy_dir = str(shipped)
    TASKS = ["drawer-close", "window-close"] if QUICK else ["drawer-open", "button-press-topdown", "push"]
elif not policy_dir and not QUICK and (full_system / "model.json").is_file():
    policy_dir = str(full_system)
    TASKS = ["drawer-open", "button-press-topdown", "push"]
if policy_dir and (Path(policy_dir) / "model.json").is_file():
    print("using the trained policy in", policy_dir)
else:
    data_dir = chapter_dataset(TASKS, 2 if QUICK else 15, OUT)  # or $TRIVLA_DATA
    cfg = TrainConfig.preset("tiny", steps=30) if QUICK else TrainConfig.preset("cpu", steps=1500)
    policy_dir = OUT / ("ch05_policy_quick" if QUICK else "ch05_policy")
    train(data_dir, policy_dir, cfg)
    print("policy in", policy_dir, "(quick mode: barely trained, expect failures)" if QUICK else "")

# %% [markdown]
# ## 2. Closed-loop evaluation on held-out variations
#
# `evaluate` runs each task in its own worker process (both cores), plans episodes on the
# held-out variations with seeded flow noise, and returns a summary. Success is counted at the
# first step MetaWorld reports it.

# %%
from trivla_min.experiments.evaluate import evaluate, markdown  # noqa: E402

episodes = 2 if QUICK else 10
max_steps = 150 if QUICK else 300  # the shipped policy needs 70-120 steps on these tasks
summary, records, log = evaluate(policy_dir, TASKS, episodes, seed=0, max_steps=max_steps, workers=2,
                                 record_first=True)  # fmt: skip
meta = {"ckpt": str(policy_dir), "episodes_per_task": episodes, "seed": 0, "n_action_steps": "default",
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
print("wrote", FIG / "05_paths.png", "|", len(log.predicted_paths), "chunks predicted over", len(log), "steps")

# %% [markdown]
# ## 4. rerun: a recording to scrub through
#
# `record_rrd` logs the episode on a `step` timeline (camera views, state and action plots, the
# 3-D scene, executed and predicted paths) with a default layout, and saves it without opening a
# viewer. Open it later with `rerun FILE.rrd`.

# %%
from trivla_min.viz.rerun_log import read_rrd_summary, record_rrd  # noqa: E402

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
# one self-contained page. For a live server instead (on 127.0.0.1 unless you say otherwise):
# `from trivla_min.viz.viser_app import serve; serve(log, port=8080, block=True)`.

# %%
from trivla_min.viz.viser_app import export_html  # noqa: E402

html = export_html(log, OUT / "ch05_episode.html")
print(html, f"{html.stat().st_size / 1e6:.1f} MB")

# %%
from trivla_min.viz.screenshot import find_chromium, screenshot_html  # noqa: E402

if not QUICK and find_chromium():
    png = screenshot_html(html, FIG / "05_viser.png", size=(900, 640), wait_s=25)
    print("screenshot of the page:", png)
else:
    print("screenshot skipped", "(quick mode)" if QUICK else "(no chromium found)")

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
from trivla_min.experiments.chain_eval import ExpertAgent, chain_instructions, run_chain  # noqa: E402
from trivla_min.sim.chain_scene import ChainEnv  # noqa: E402
from trivla_min.sim.chain_tasks import sample_chains  # noqa: E402
from trivla_min.viz.chain import ChainRecorder, chain_episode_log  # noqa: E402
from trivla_min.viz.chain import record_rrd as record_chain_rrd  # noqa: E402

chain = dict(sample_chains(1, seed=0, split="eval")[0])
if QUICK:
    chain["subtasks"] = chain["subtasks"][:2]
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
