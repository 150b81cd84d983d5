# %% [markdown]
# # Chapter 01: System 2, the VLM tokens Q_vl
#
# **What this reproduces from the paper.** TriVLA's Episodic Multimodal Perception (System 2) is
# GR00T N1's Eagle-2 VLM: each camera view goes through a SigLIP vision tower, a *pixel shuffle*
# folds 2x2 patches into one token, an MLP connector maps the tokens into the language model's
# width, and the image tokens of both views plus the instruction run through the language model,
# which is *stopped at a middle layer* (layer 12 of 24). Those hidden states are Q_vl, the tokens
# the action head attends to. GR00T reports that the middle layer works better than the last and
# is faster; this chapter puts that claim (SPEC claim 5) and the language claim (claim 6: unseen
# phrasings still work) to the test at laptop scale.
#
# **Goals.**
# 1. Build the recipe piece by piece: pixel shuffle (checked against the package), connector,
#    and the multi-image prompt, and see which positions hold which view's tokens.
# 2. Pretrain the vision tower + connector on captions generated from simulator state (train or
#    load), and read its image-to-text retrieval accuracy on held-out episodes.
# 3. Extract Q_vl at every layer of the frozen MiniLM; per layer, measure latency and linear
#    probes of task identity, object position and task phase on held-out episodes.
# 4. Check whether Q_vl of two *held-out* paraphrases of a task are closer to each other than to
#    any other task's instruction.
#
# **Prerequisites.** Chapter 00 (what a dataset is). The chapter makes its own (MT10, 10 episodes
# per task, about 4 minutes the first time; two tasks in quick mode), or uses `$TRIVLA_DATA`.
#
# **Runtime on a 2-core CPU.** Quick mode (`TRIVLA_QUICK=1`): about 1 minute on an idle machine,
# with an almost untrained vision tower (4 steps), so its numbers mean nothing. Default: the
# pretraining runs take about 10 + 5 + 7 minutes on an idle machine (600 steps at layer 3, and
# 200 steps each at layers 3 and 6; much longer when the machine is shared), then a few minutes of
# probes; runs found in `runs/` with the same config are loaded instead.
#
# **What you should see.** A token layout of 1 + 2 x 17 + text + 1 positions; retrieval well above
# chance; a table and figure of probe scores and latency for layers 0-6; a similarity map of the
# tokens; paraphrase pass rates per layer.

# %%
import time

import matplotlib.pyplot as plt
import numpy as np
import torch

from data_tools.make_demos import chapter_dataset
from trivla_min.core.utils import chapter_setup, exercise_solution, save_figure
from trivla_min.data import captions as C

QUICK, OUT, FIG = chapter_setup()  # TRIVLA_QUICK, TRIVLA_OUT, seeds, 1 torch thread, MUJOCO_GL=egl, Agg outside IPython
DATA = chapter_dataset("reach,drawer-open", 2, OUT) if QUICK else chapter_dataset("mt10", 10, OUT)  # or $TRIVLA_DATA
print("data:", DATA)

# %% [markdown]
# ## 1. Pixel shuffle, from scratch
#
# A 64-pixel view cut into 8-pixel patches gives an 8 x 8 grid of patch tokens. Pixel shuffle
# (Eagle-2, Idefics3, SmolVLM) concatenates the channels of each 2 x 2 block of neighbours, so the
# grid becomes 4 x 4 = 16 tokens of 4x the width: four times fewer tokens for the language model,
# no information thrown away. Written by hand with a loop, then checked against the package:

# %%
from trivla_min.system2.vlm import VLM, VLMConfig, pixel_shuffle, pixel_unshuffle

patches = torch.randn(1, 64, 128)  # (B, 8*8 patches, C)
grid = patches.view(1, 8, 8, 128)
by_hand = torch.stack(
    [torch.cat([grid[:, 2 * i + di, 2 * j + dj] for di in (0, 1) for dj in (0, 1)], -1)
     for i in range(4) for j in range(4)], 1
)  # fmt: skip
torch.testing.assert_close(pixel_shuffle(patches, 2), by_hand)
torch.testing.assert_close(pixel_unshuffle(by_hand, 2), patches)
print("patch tokens", tuple(patches.shape), "-> shuffled", tuple(by_hand.shape), "(matches trivla_min.system2.vlm)")

# %% [markdown]
# The paper's 64 tokens per 224-pixel image come from patch 14 (16 x 16 patches) and the same
# shuffle. At 64 pixels we have a choice: patch 8 gives 16 tokens per view (the `cpu` preset),
# patch 4 gives the paper's 64 (`cpu64`). Section 5 measures what each costs.

# %%
for name in ("cpu", "cpu64", "paper"):
    c = VLMConfig.preset(name)
    print(
        f"{name:>6}: {c.image_size} px / patch {c.patch_size} -> {(c.image_size // c.patch_size) ** 2} patches "
        f"-> {c.tokens_per_view} tokens per view, LM width {c.lm_width}, select_layer {c.select_layer}"
    )

# %% [markdown]
# ## 2. Pretraining on captions from the simulator (train or load)
#
# The vision tower is trained from scratch here (no pretrained SigLIP can be downloaded), while the
# language model is the pretrained all-MiniLM-L6-v2, frozen. The text comes from the simulator:
# each frame gets a caption of five facts read from its privileged state (never a policy input).

# %%
from trivla_min.system2.train import load_frames, train_or_load_vlm

train_f, held_f = load_frames(DATA)
print(len(train_f), "training frames,", len(held_f), "held-out frames from",
      len(set(held_f.episode.tolist())), "held-out episodes")  # fmt: skip
print("caption of a held-out frame:\n ", held_f.captions[len(held_f) // 2])

# %% [markdown]
# The objective (SigLIP's sigmoid loss, per clause; `trivla_min.system2.train`): the views alone go
# through the VLM, the pooled layer-k states are projected once per fact, and each projection must
# score the frame's true clause above the clauses of the other values of that fact, all embedded
# by the same frozen MiniLM at the same layer k. In quick mode only a few steps are run.

# %%
t0 = time.perf_counter()
if QUICK:
    vlm, info = train_or_load_vlm(DATA, "cpu", OUT / "vlm_cpu_quick", steps=4, eval_every=100, eval_frames=64)
else:
    vlm, info = train_or_load_vlm(DATA, "cpu", OUT / "vlm_cpu")
ret = info["heldout"]
print(f"train or load: {time.perf_counter() - t0:.0f} s")
print(
    f"held-out image-to-caption retrieval over {ret['candidates']} captions: top-1 {ret['top1']:.3f} "
    f"(chance {ret['chance_top1']:.4f}), top-5 {ret['top5']:.3f}"
)
for f in C.CLAUSE_FACTS:
    print(f"  {f:>8}: {ret['fact_' + f]:.3f}  (chance {ret['chance_' + f]:.3f})")

# %% [markdown]
# Eagle-2 arrives pretrained on internet image-text; the tower above learned from this chapter's
# few demonstrations. `checkpoints/system2` is the simulator-scale analogue (docs/PRETRAINING.md):
# the `fast` preset (ViT 96 x 2, MiniLM cut at layer 2) pretrained by `trivla-min pretrain` on the
# captions of a 47-task corpus. It ships with the repository (hashes checked on load). The same
# held-out frames, scored by both:

# %%
from trivla_min.core import checkpoints as ck
from trivla_min.system2.train import load_vlm, retrieval

SHIPPED = ck.default_dir() / "system2"
if (SHIPPED / "model.json").is_file():
    pre_vlm, pre_head, _ = load_vlm(SHIPPED)
    sub = held_f.subset(np.arange(0, len(held_f), 4 if QUICK else 1))
    pre_ret = retrieval(pre_vlm, pre_head, sub)
    print(f"corpus-pretrained System 2 on {pre_ret['frames']} held-out frames: top-1 {pre_ret['top1']:.3f} "
          f"(this chapter's: {ret['top1']:.3f} on all {ret['frames']})")  # fmt: skip
    for f in C.CLAUSE_FACTS:
        print(f"  {f:>8}: {pre_ret['fact_' + f]:.3f}  (this chapter's {ret['fact_' + f]:.3f})")
else:
    print(f"no shipped checkpoint at {SHIPPED}: trivla-min pretrain --corpus DIR --ship makes one")

# %% [markdown]
# ## 3. The prompt and its token layout
#
# The sequence is chat-like: `[CLS]`, then per view a marker token and the view's image tokens,
# then the instruction's word pieces and `[SEP]`. Image tokens enter the LM as input embeddings
# from the connector; the text enters through MiniLM's own (frozen) word embeddings.

# %%
i0 = len(held_f) // 2
static, wrist = held_f.static[i0 : i0 + 1], held_f.wrist[i0 : i0 + 1]
instruction = C.canonical_instruction(held_f.tasks[held_f.task[i0]])
lay = vlm.layout([instruction])
for name, (a, b) in lay.segments.items():
    print(f"  positions {a:3d}..{b - 1:3d}  {name}")
print("  position", lay.text_slice(0).stop, " [SEP]; N =", lay.length)
print("  text word pieces:", vlm.tokenizer.convert_ids_to_tokens(vlm.text_ids(instruction)))

# %% [markdown]
# ## 4. Q_vl at every layer
#
# The `cpu` VLM is cut at layer 3 (the layers above are not even loaded). To look at all six we
# build the same model uncut and copy the trained vision tower, connector and markers into it.
# `select_layer = k` means the output of transformer layer k; k = 0 is the embedding output.

# %%
full = VLM(VLMConfig(**{**vlm.cfg.__dict__, "select_layer": 6})).eval()
full.load_trainable_state_dict(vlm.trainable_state_dict())
with torch.no_grad():
    hs, mask = full.all_layers(static, wrist, [instruction])
    q3, _ = vlm(static, wrist, [instruction])
torch.testing.assert_close(hs[3], q3)  # the cut model's Q_vl is layer 3 of the full one
print("Q_vl per layer:", [tuple(h.shape) for h in hs])

# %% [markdown]
# A token-by-token cosine similarity map of Q_vl at layer 3 shows the structure: image tokens of a
# view resemble each other, the text block is distinct, and (MiniLM being bidirectional, unlike
# GR00T's causal SmolLM2) image and text positions already mix.

# %%
fig, axes = plt.subplots(1, 2, figsize=(11, 5))
for ax, k in zip(axes, (0, 3)):
    h = torch.nn.functional.normalize(hs[k][0], dim=-1)
    ax.imshow((h @ h.T).numpy(), cmap="viridis", vmin=-0.2, vmax=1)
    for name, (a, b) in lay.segments.items():
        if name.startswith("image") or name == "text":
            ax.axhline(a - 0.5, color="w", lw=0.6)
            ax.axvline(a - 0.5, color="w", lw=0.6)
            ax.text(-1, (a + b) / 2, name, ha="right", va="center", fontsize=7)
    ax.set_title(f"cosine similarity of Q_vl tokens, layer {k}")
    ax.set_xticks([])
    ax.set_yticks([])
fig.tight_layout()
save_figure(fig, FIG / "01_token_similarity.png", dpi=110, bbox_inches="tight")
print("wrote", FIG / "01_token_similarity.png")

# %% [markdown]
# ## 5. Latency by select_layer
#
# One call: both views plus the instruction, batch 1, one thread (`python -m trivla_min.bench
# system2` prints the same table for both presets). Cutting at layer k skips layers above k, so the
# cost grows about linearly in k. The whole policy's budget is 28 ms per chunk. The machine is
# shared, so wall time includes waiting for a core; the CPU time of the calling thread is the
# model's own cost.

# %%
from trivla_min.bench.system2 import measure

lat = {r["select_layer"]: r for r in measure(full, range(0, 7), n=3 if QUICK else 20, warmup=1 if QUICK else 3)}
for k in range(0, 7):
    r = lat[k]
    print(f"  layer {k}: wall p50 {r['p50_ms']:5.1f} ms, p90 {r['p90_ms']:5.1f} ms; "
          f"CPU p50 {r['cpu_p50_ms']:5.1f} ms  (N = {r['tokens']})")  # fmt: skip
print(f"  vision tower + connector alone: wall p50 {lat[None]['p50_ms']:.1f} ms, CPU {lat[None]['cpu_p50_ms']:.1f} ms")

# %% [markdown]
# ## 6. What each layer knows: linear probes on held-out episodes
#
# Features: Q_vl pooled over the sequence, with the views only (empty instruction), so that a probe
# of task identity measures what the *image* tokens carry rather than reading the task off the text.
# Targets (from the simulator, never policy inputs): the task (10-way accuracy), the caption object's
# xyz position (R^2) and the task phase (3-way: start / middle / end). Closed-form ridge probes fit on
# training episodes, lambda picked on a validation split of them, scored once on held-out episodes.

# %%
from trivla_min.system2.probes import paraphrase_similarity, paraphrase_test, pooled_layers, probe

rng = np.random.default_rng(0)
n_tr, n_te = (240, 160) if QUICK else (1500, 1000)
tr = train_f.subset(np.sort(rng.permutation(len(train_f))[:n_tr]))
te = held_f.subset(np.sort(rng.permutation(len(held_f))[:n_te]))
t0 = time.perf_counter()
x_tr = pooled_layers(full, tr.static, tr.wrist, [""] * len(tr))  # (7, n_tr, D)
x_te = pooled_layers(full, te.static, te.wrist, [""] * len(te))
print(f"features of {len(tr)} + {len(te)} frames at 7 layers in {time.perf_counter() - t0:.0f} s")


def targets(fr):
    pos = np.stack([C.object_position(fr.tasks[t], p) for t, p in zip(fr.task, fr.privileged)])
    phase = np.array([C.PHASE.index(f["phase"]) for f in fr.facts])
    return {"task": (fr.task, True), "object xyz": (pos, False), "phase": (phase, True)}


y_tr, y_te = targets(tr), targets(te)
results = {name: [] for name in y_tr}
for k in range(7):
    for name in y_tr:
        r = probe(x_tr[k], y_tr[name][0], x_te[k], y_te[name][0], tr.episode, classify=y_tr[name][1])
        results[name].append(r["score"])
print("layer  " + "  ".join(f"{n:>11}" for n in results) + "   CPU p50 ms")
for k in range(7):
    print(f"{k:5d}  " + "  ".join(f"{results[n][k]:11.3f}" for n in results) + f"   {lat[k]['cpu_p50_ms']:6.1f}")

# %% [markdown]
# The same probes, drawn with the latency of each cut:

# %%
fig, ax = plt.subplots(figsize=(9, 4))
for name, vals in results.items():
    ax.plot(range(7), vals, marker="o", label=f"{name} ({'R^2' if name == 'object xyz' else 'accuracy'})")
ax.set_xlabel("select_layer k (0 = embeddings)")
ax.set_ylabel("held-out probe score")
ax.axvline(3, color="gray", ls="--", lw=0.8)
ax2 = ax.twinx()
ax2.plot(range(7), [lat[k]["cpu_p50_ms"] for k in range(7)], color="k", ls=":", marker="s", label="CPU time p50")
ax2.set_ylabel("ms per call, 1 thread")
ax.legend(loc="upper left", bbox_to_anchor=(1.15, 1.0), fontsize=8)
ax2.legend(loc="upper left", bbox_to_anchor=(1.15, 0.6), fontsize=8)
ax.set_title("Q_vl by layer: linear probes (held-out episodes) and latency")
fig.tight_layout()
save_figure(fig, FIG / "01_probes_by_layer.png", dpi=110, bbox_inches="tight")
print("wrote", FIG / "01_probes_by_layer.png")

# %% [markdown]
# **Question:** the tower above was trained with its loss at layer 3. Is "layer 3 beats layer 6"
# then just what it was trained for? **Answer:** partly. A control that costs no training: the
# same probes on an *untrained* (randomly initialised) tower and connector. Random patch features
# still carry a lot of the scene; what the frozen MiniLM's layers do to them is then the LM's
# doing alone, with no training target at any layer.

# %%
torch.manual_seed(0)
control = VLM(VLMConfig(**{**vlm.cfg.__dict__, "select_layer": 6})).eval()  # random tower, same MiniLM
cx_tr = pooled_layers(control, tr.static, tr.wrist, [""] * len(tr))
cx_te = pooled_layers(control, te.static, te.wrist, [""] * len(te))
control_results = {name: [] for name in y_tr}
for k in range(7):
    for name in y_tr:
        r = probe(cx_tr[k], y_tr[name][0], cx_te[k], y_te[name][0], tr.episode, classify=y_tr[name][1])
        control_results[name].append(r["score"])
print("untrained tower:\nlayer  " + "  ".join(f"{n:>11}" for n in control_results))
for k in range(7):
    print(f"{k:5d}  " + "  ".join(f"{control_results[n][k]:11.3f}" for n in control_results))

# %% [markdown]
# And the fair test: two towers pretrained with the same 200-step budget, one with its loss at
# layer 3 and one at layer 6 (the last layer, as a VLM is normally trained), each probed at every
# layer. If layer 3 still wins for the layer-6 tower, the middle layer is better *despite* the
# training target. (Two more pretraining runs: skipped in quick mode; train or load otherwise.)

# %%
fair = {}
for layer in () if QUICK else (3, 6):
    m, m_info = train_or_load_vlm(DATA, "cpu", OUT / f"vlm_s200_l{layer}", steps=200,
                                  vlm_overrides={"select_layer": layer})  # fmt: skip
    if layer < 6:  # probe all six layers: copy the tower into an uncut model
        m6 = VLM(VLMConfig(**{**m.cfg.__dict__, "select_layer": 6})).eval()
        m6.load_trainable_state_dict(m.trainable_state_dict())
        m = m6
    fx_tr = pooled_layers(m, tr.static, tr.wrist, [""] * len(tr))
    fx_te = pooled_layers(m, te.static, te.wrist, [""] * len(te))
    fair[layer] = {name: [] for name in y_tr}
    for k in range(7):
        for name in y_tr:
            r = probe(fx_tr[k], y_tr[name][0], fx_te[k], y_te[name][0], tr.episode, classify=y_tr[name][1])
            fair[layer][name].append(r["score"])
    print(f"tower trained at layer {layer} (200 steps), held-out retrieval top-1 {m_info['heldout']['top1']:.3f}")
    print("layer  " + "  ".join(f"{n:>11}" for n in fair[layer]))
    for k in range(7):
        print(f"{k:5d}  " + "  ".join(f"{fair[layer][n][k]:11.3f}" for n in fair[layer]))
print("quick mode: skipped" if QUICK else "")

# %% [markdown]
# ## 7. The verdict on "a middle layer beats the last layer and is faster"


# %%
def verdict(res, label):
    wins = {n: res[n][3] > res[n][6] for n in res}
    print(f"{label}: layer 3 vs layer 6: " + ", ".join(f"{n} {res[n][3]:.3f} vs {res[n][6]:.3f}" for n in res))
    print(
        f"  layer 3 better on {sum(wins.values())} of {len(wins)} probes; "
        f"{lat[6]['cpu_p50_ms'] / lat[3]['cpu_p50_ms']:.1f}x less CPU time per call "
        f"({lat[3]['cpu_p50_ms']:.1f} vs {lat[6]['cpu_p50_ms']:.1f} ms)"
    )


verdict(results, "pretrained tower (loss at layer 3, 600 steps)")
verdict(control_results, "untrained tower (control)")
for layer, res in fair.items():
    verdict(res, f"tower with its loss at layer {layer} (200 steps)")

# %% [markdown]
# ## 8. Language understanding: held-out paraphrases
#
# `trivla_min.sim.language` keeps two paraphrases of every task out of all training. For each task we
# embed both (with the same pair of views) and pool Q_vl over the instruction's tokens; the task
# passes if the two are closer to each other than either is to any of the five instructions of any
# other task. Over MT10 (the tasks in our data) and over all 50 tasks (not in quick mode). The
# same tests on MiniLM alone (text only, no images) are the reference.

# %%
from trivla_min.sim.tasks import MT10, MT50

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
save_figure(fig, FIG / "01_paraphrase_similarity.png", dpi=110, bbox_inches="tight")
print("wrote", FIG / "01_paraphrase_similarity.png")

# %% [markdown]
# ## Summary
#
# - System 2 here is the Eagle-2 recipe at small scale: a ViT on each 64-px view, a 2x2 pixel
#   shuffle, an MLP connector, and a chat-like sequence of both views' tokens and the instruction
#   through the frozen, pretrained MiniLM, cut at `select_layer` (output of layer k, no final norm).
# - The `cpu` preset uses 16 tokens per view, not the paper's 64, because of measured latency; the
#   `cpu64` preset keeps 64.
# - The vision tower learns from captions generated from simulator state; retrieval on held-out
#   episodes is the check that it learned something transferable.
# - Probes and latency per layer put GR00T's middle-layer claim to the test; docs/SYSTEM2.md
#   records the numbers of a full run.
# - Held-out paraphrases: the strict "closer to each other than to any other task" test fails for
#   most tasks even with MiniLM's own sentence embedding; the nearest-training-instruction score is
#   the useful one (section 8, docs/SYSTEM2.md).
#
# ## Exercises
#
# 1. Probe with the instruction in the prompt (replace `[""] * len(tr)` by each frame's
#    instruction). Which probe jumps to 1.0, and why is that no evidence of visual understanding?
# 2. Pool over one view's image positions only (`pool(q, mask, lay.image_slice("wrist"))`). Which
#    facts does the wrist view carry better than the static view?
# 3. Fill in `tokens_for` below: the sequence length N for a given number of tokens per view and
#    instruction word pieces. The cell checks it against `VLM.layout`.
# 4. Cast the model to bf16 (`measure(full, range(7), dtype=torch.bfloat16)` in section 5, and
#    `full.to(torch.bfloat16)` before `pooled_layers`): how much CPU time does it save per call, and
#    do the layer-3 probe scores move?


# %%
def tokens_for(tokens_per_view: int, text_pieces: int) -> int:
    # YOUR CODE HERE (one line) replaces the next; None skips the check (TRIVLA_SOLUTIONS=1: the solution)
    return exercise_solution("tokens_for", tokens_per_view, text_pieces)


answer = tokens_for(vlm.cfg.tokens_per_view, len(vlm.text_ids(instruction)))
if answer is not None:
    assert answer == lay.length, f"got {answer}, expected {lay.length}"
    print("correct:", answer)
else:
    print("exercise 3 not attempted")
