# %% [markdown]
# # Chapter 01b (optional appendix): which layer of System 2, and does language generalise?
#
# **What this reproduces from the paper.** GR00T N1, whose VLM TriVLA uses as System 2, reports
# that a middle layer of the language model works better than the last one and is faster (SPEC
# claim 5), and TriVLA claims that instructions phrased in ways never seen in training still work
# (claim 6). This appendix is the experiment log behind docs/SYSTEM2.md's sections "Per-layer
# probes and the middle-layer claim" and "Language understanding": it is not needed for the
# chapters that follow. Chapter 01 builds System 2 itself.
#
# **Goals.**
# 1. Measure the latency of Q_vl at every cut k = 0..6 of the frozen MiniLM.
# 2. Probe every layer linearly (task, object position, task phase) on held-out episodes, for a
#    tower pretrained with its loss at layer 3, for an untrained tower (a control), and for two
#    towers trained with the same budget at layer 3 and at layer 6 (the fair comparison).
# 3. Test held-out paraphrases of the instructions, per layer, against MiniLM alone.
#
# **Prerequisites.** Chapter 01. The appendix makes its own training set (MT10, 10 episodes per
# task, about 4 minutes the first time; two tasks in quick mode), or uses `$TRIVLA_DATA`.
#
# **Runtime on a 2-core CPU.** Default: it pretrains three towers of the `cpu` preset (600 steps
# at layer 3, 200 steps each at layers 3 and 6): about 10 + 5 + 7 minutes on an idle machine,
# much longer on a shared one (600 steps took 47 minutes at a load average of 11-14,
# docs/SYSTEM2.md), then a few minutes of probes; runs found in `runs/` with the same config are
# loaded instead. Quick mode (`TRIVLA_QUICK=1`, for CI): about a minute, with a 4-step tower and
# no fair comparison: **a smoke test only**, its numbers mean nothing.
#
# **What you should see.** CPU time growing about linearly with k; probe scores that hardly move
# from layer to layer, for the trained and the untrained tower alike; paraphrase pass rates per
# layer, low on the strict test even for MiniLM alone. The full run's numbers and their reading are
# in docs/SYSTEM2.md.

# %%
import matplotlib.pyplot as plt
import numpy as np
import torch

from data_tools.make_demos import chapter_dataset
from trivla_min.bench.system2 import measure
from trivla_min.core.utils import chapter_setup, save_figure
from trivla_min.data import captions as C
from trivla_min.sim.tasks import MT10, MT50
from trivla_min.system2.probes import paraphrase_similarity, paraphrase_test, pooled_layers, probe
from trivla_min.system2.train import load_frames, train_or_load_vlm
from trivla_min.system2.vlm import VLM, VLMConfig

QUICK, OUT, FIG = chapter_setup()  # TRIVLA_QUICK, TRIVLA_OUT, seeds, 1 torch thread, MUJOCO_GL=egl, Agg outside IPython
DATA = chapter_dataset("reach,drawer-open", 2, OUT) if QUICK else chapter_dataset("mt10", 10, OUT)  # or $TRIVLA_DATA
if QUICK:  # a 4-step tower, only to check that everything runs
    vlm, info = train_or_load_vlm(DATA, "cpu", OUT / "vlm_cpu_quick", steps=4, eval_every=100, eval_frames=64)
else:  # the same run as chapter 01's TRIVLA_RETRAIN=1 (loaded if that ran)
    vlm, info = train_or_load_vlm(DATA, "cpu", OUT / "vlm_cpu")
train_f, held_f = load_frames(DATA)
print(f"data {DATA}; tower pretrained at layer 3, held-out caption top-1 {info['heldout']['top1']:.3f}")

# %% [markdown]
# ## 1. Latency by select_layer
#
# To read all six layers we build the same VLM uncut and copy the trained tower, connector and
# markers into it. One call: both views plus an instruction, batch 1, one thread (`python -m
# trivla_min.bench system2` prints the same table). Cutting at k skips the layers above k. On a
# shared machine wall time includes waiting for a core; the CPU time of the calling thread is
# the model's own cost.


# %%
def uncut(tower: VLM) -> VLM:
    """The same VLM with all 6 MiniLM layers, so that every layer can be read."""
    whole = VLM(VLMConfig(**{**tower.cfg.__dict__, "select_layer": 6})).eval()
    whole.load_trainable_state_dict(tower.trainable_state_dict())
    return whole


full = uncut(vlm)
lat = {r["select_layer"]: r for r in measure(full, range(0, 7), n=3 if QUICK else 20, warmup=1 if QUICK else 3)}
for k in range(0, 7):
    print(f"  layer {k}: wall p50 {lat[k]['p50_ms']:5.1f} ms, p90 {lat[k]['p90_ms']:5.1f} ms; "
          f"CPU p50 {lat[k]['cpu_p50_ms']:5.1f} ms  (N = {lat[k]['tokens']})")  # fmt: skip
print(f"  vision tower + connector alone: wall p50 {lat[None]['p50_ms']:.1f} ms, CPU {lat[None]['cpu_p50_ms']:.1f} ms")

# %% [markdown]
# ## 2. What each layer knows: linear probes on held-out episodes
#
# Features: Q_vl pooled over the sequence, with the views only (empty instruction), so that a probe
# of task identity measures what the *image* tokens carry rather than reading the task off the text.
# Targets (from the simulator, never policy inputs): the task (accuracy), the caption object's xyz
# position (R^2) and the task phase (3-way: start / middle / end). Closed-form ridge probes fit on
# training episodes, lambda picked on a validation split of them, scored once on held-out episodes.

# %%
rng = np.random.default_rng(0)
n_tr, n_te = (240, 160) if QUICK else (1500, 1000)
tr = train_f.subset(np.sort(rng.permutation(len(train_f))[:n_tr]))
te = held_f.subset(np.sort(rng.permutation(len(held_f))[:n_te]))


def targets(fr):
    pos = np.stack([C.object_position(fr.tasks[t], p) for t, p in zip(fr.task, fr.privileged)])
    phase = np.array([C.PHASE.index(f["phase"]) for f in fr.facts])
    return {"task": (fr.task, True), "object xyz": (pos, False), "phase": (phase, True)}


y_tr, y_te = targets(tr), targets(te)


def probe_layers(model: VLM, label: str) -> dict[str, list[float]]:
    """Held-out probe score of each target at each of the 7 layers of an uncut ``model``; printed."""
    x_tr = pooled_layers(model, tr.static, tr.wrist, [""] * len(tr))  # (7, n_tr, D)
    x_te = pooled_layers(model, te.static, te.wrist, [""] * len(te))
    res = {name: [probe(x_tr[k], y_tr[name][0], x_te[k], y_te[name][0], tr.episode, classify=y_tr[name][1])["score"]
                  for k in range(7)] for name in y_tr}  # fmt: skip
    print(f"{label}\nlayer  " + "  ".join(f"{n:>11}" for n in res))
    for k in range(7):
        print(f"{k:5d}  " + "  ".join(f"{res[n][k]:11.3f}" for n in res))
    return res


results = probe_layers(full, f"tower pretrained at layer 3, {len(tr)} + {len(te)} frames")

# %%
fig, ax = plt.subplots(figsize=(9, 4))
for name, vals in results.items():
    ax.plot(range(7), vals, marker="o", label=f"{name} ({'R^2' if name == 'object xyz' else 'accuracy'})")
ax.set(xlabel="select_layer k (0 = embeddings)", ylabel="held-out probe score",
       title="Q_vl by layer: linear probes (held-out episodes) and latency")  # fmt: skip
ax.axvline(3, color="gray", ls="--", lw=0.8)
ax2 = ax.twinx()
ax2.plot(range(7), [lat[k]["cpu_p50_ms"] for k in range(7)], color="k", ls=":", marker="s", label="CPU time p50")
ax2.set_ylabel("ms per call, 1 thread")
ax.legend(loc="upper left", bbox_to_anchor=(1.15, 1.0), fontsize=8)
ax2.legend(loc="upper left", bbox_to_anchor=(1.15, 0.6), fontsize=8)
fig.tight_layout()
save_figure(fig, FIG / "01b_probes_by_layer.png", dpi=110, bbox_inches="tight")
print("saved", FIG / "01b_probes_by_layer.png")

# %% [markdown]
# **Question:** the tower above was trained with its loss at layer 3. Is "layer 3 beats layer 6"
# then just what it was trained for? **Answer:** partly. A control that costs no training: the
# same probes on an *untrained* (randomly initialised) tower and connector. What the frozen
# MiniLM's layers do to its features is then the LM's doing alone.

# %%
torch.manual_seed(0)
control_results = probe_layers(uncut(VLM(vlm.cfg).eval()), "untrained tower (control)")

# %% [markdown]
# And the fair test: two towers pretrained with the same 200-step budget, one with its loss at
# layer 3 and one at layer 6 (the last layer, as a VLM is normally trained), each probed at every
# layer. If layer 3 still wins for the layer-6 tower, the middle layer is better *despite* the
# training target. (Two more pretraining runs: skipped in quick mode; train or load otherwise.)

# %%
fair = {}
for layer in () if QUICK else (3, 6):
    cut = {"select_layer": layer}
    m, m_info = train_or_load_vlm(DATA, "cpu", OUT / f"vlm_s200_l{layer}", steps=200, vlm_overrides=cut)
    fair[layer] = probe_layers(uncut(m), f"tower trained at layer {layer} (200 steps), "
                                         f"retrieval top-1 {m_info['heldout']['top1']:.3f}")  # fmt: skip

# %% [markdown]
# ## 3. The verdict on "a middle layer beats the last layer and is faster"


# %%
def verdict(res, label):
    wins = {n: res[n][3] > res[n][6] for n in res}
    print(f"{label}: layer 3 vs layer 6: " + ", ".join(f"{n} {res[n][3]:.3f} vs {res[n][6]:.3f}" for n in res))
    print(f"  layer 3 better on {sum(wins.values())} of {len(wins)} probes; "
          f"{lat[6]['cpu_p50_ms'] / lat[3]['cpu_p50_ms']:.1f}x less CPU time per call "
          f"({lat[3]['cpu_p50_ms']:.1f} vs {lat[6]['cpu_p50_ms']:.1f} ms)")  # fmt: skip


verdict(results, "pretrained tower (loss at layer 3)")
verdict(control_results, "untrained tower (control)")
for layer, res in fair.items():
    verdict(res, f"tower with its loss at layer {layer} (200 steps)")

# %% [markdown]
# ## 4. Language understanding: held-out paraphrases
#
# `trivla_min.sim.language` keeps two paraphrases of every task out of all training. For each task
# we embed both (with the same pair of views) and pool Q_vl over the instruction's tokens; the task
# passes if the two are closer to each other than either is to any of the five instructions of any
# other task. Over MT10 and over all 50 tasks (not in quick mode). The same tests on MiniLM alone
# (text only, no images) are the reference.

# %%
i0 = len(held_f) // 2
static, wrist = held_f.static[i0 : i0 + 1], held_f.wrist[i0 : i0 + 1]
para = {}
for name, tasks in (("MT10", list(MT10)),) + ((("MT50", list(MT50)),) if not QUICK else ()):
    for mode in ("text", "text_only"):
        para[name, mode] = res = paraphrase_test(full, tasks, static, wrist, positions=mode)
        print(f"{name}, {'Q_vl, text positions' if mode == 'text' else 'MiniLM alone, no images'}:")
        print("  mutual pass  " + "  ".join(f"L{r['layer']} {r['pass_fraction']:.2f}" for r in res["layers"]))
        print("  nearest-train" + "  ".join(f"L{r['layer']} {r['nearest_train_accuracy']:.2f}" for r in res["layers"]))
print("MT10 tasks failing the mutual test with Q_vl at layer 3:", para["MT10", "text"]["layers"][3]["failed"])

# %% [markdown]
# The strict mutual test is hard even for MiniLM's own sentence embedding (no images): held-out
# paraphrases are often worded quite differently from each other ("pull the drawer open" /
# "slide the drawer out of the cabinet") while another task's instruction shares most of their
# words ("slide the open drawer closed"). The softer score asks what the policy needs: does an
# unseen phrasing land nearest to its own task's training instructions?

# %%
sim, texts = paraphrase_similarity(vlm, list(MT10), static, wrist)
fig, ax = plt.subplots(figsize=(9, 7))
im = ax.imshow(sim, cmap="magma")
for b in range(2, len(texts), 2):  # task boundaries: two held-out paraphrases per task
    ax.axhline(b - 0.5, color="w", lw=0.5)
    ax.axvline(b - 0.5, color="w", lw=0.5)
ax.set_yticks(range(len(texts)))
ax.set_yticklabels(texts, fontsize=6)
ax.set_xticks([])
fig.colorbar(im, ax=ax, fraction=0.04)
ax.set_title("held-out paraphrases (2 per MT10 task), cosine of text-pooled Q_vl, layer 3", fontsize=9)
fig.tight_layout()
save_figure(fig, FIG / "01b_paraphrase_similarity.png", dpi=110, bbox_inches="tight")
print("saved", FIG / "01b_paraphrase_similarity.png")

# %% [markdown]
# ## Summary
#
# - Cutting the LM at layer k costs about k/6 of the whole LM: the middle layer is faster
#   (reproduced).
# - Linear probes of the pooled Q_vl hardly change from layer to layer, for a trained and an
#   untrained tower alike; the one clear training result favouring the middle layer is the
#   retrieval of towers trained with their loss at layer 3 against layer 6 (docs/SYSTEM2.md).
# - Held-out paraphrases fail the strict mutual test for most tasks even with MiniLM's own sentence
#   embedding; the nearest-training-instruction score is the useful one.
#
# ## Exercises
#
# 1. Probe with the instruction in the prompt (replace `[""] * len(tr)` in `probe_layers` by each
#    frame's instruction). Which probe jumps to 1.0, and why is that no evidence of visual
#    understanding?
# 2. Cast the model to bf16 (`measure(full, range(7), dtype=torch.bfloat16)` in section 1, and
#    `full.to(torch.bfloat16)` before `pooled_layers`): how much CPU time does it save per call on
#    this processor (`lscpu`: AMX or not), and do the layer-3 probe scores move?
#
# ```python
# # YOUR CODE HERE: time measure(full, [3], dtype=torch.bfloat16) against the float32 row above
# ```
