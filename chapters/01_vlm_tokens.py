# %% [markdown]
# # Chapter 01: System 2, the VLM tokens Q_vl
#
# **What this reproduces from the paper.** TriVLA's Episodic Multimodal Perception (System 2) is
# GR00T N1's Eagle-2 VLM: each camera view goes through a SigLIP vision tower, a *pixel shuffle*
# folds 2x2 patches into one token, an MLP connector maps the tokens into the language model's
# width, and the image tokens of both views plus the instruction run through the language model,
# which is *stopped at a middle layer* (layer 12 of 24). Those hidden states are Q_vl, the tokens
# the action head attends to.
#
# **Goals.** Build that path piece by piece in plain PyTorch on the shipped System 2, and check
# each piece against `trivla_min.system2.vlm` with `torch.testing.assert_close`:
# 1. patches: the ViT's patch embedding as a matrix product;
# 2. pixel shuffle: 2 x 2 neighbouring patches into one token of 4x the width;
# 3. the MLP connector into the language model's width;
# 4. the token layout: [CLS], a marker and the image tokens of each view, the instruction, [SEP];
# 5. the layer cut: the language model's first k layers, whose output is Q_vl.
# Then look at what the tokens hold.
#
# **Prerequisites.** Chapter 00 (what a dataset is). `pip install -e .`; no GPU. The model is
# `checkpoints/system2` (ships with the repository: the `fast` preset, a 2-layer ViT of width 96
# and the pretrained MiniLM cut at layer 2 of 6, pretrained on captions of a 47-task corpus,
# docs/PRETRAINING.md). The chapter makes a probe set of 40 MT10 expert episodes on held-out scene
# variations (`OUT/demos_mt10_e4_probe`, the same as chapter 02's; 1-2 minutes the first time).
#
# **Runtime on a 2-core CPU.** Default: about 1.5 minutes the first time, most of it making the
# probe set (80 s of CPU; 94 s of wall time at a load average of 7; measured from an empty
# `TRIVLA_OUT`, one torch thread, AMD EPYC, 2026-12-20, `results/chapter_runtimes_amd.json`), less
# after. Quick mode (`TRIVLA_QUICK=1`, for CI, 18 s of CPU): the same model on 2 tasks x 2 episodes,
# **a smoke test only** (its retrieval numbers, on a few frames, mean nothing). `TRIVLA_RETRAIN=1`
# pretrains the tower yourself instead (the `cpu` preset, 600 steps on 100 MT10 demonstrations, plus
# about 4 minutes to make them): about 10 minutes on an idle machine, 47 minutes measured at a load
# average of 11-14 (docs/SYSTEM2.md); a second run loads it.
#
# **What you should see.** Five parity checks that pass; a token layout of 1 + 2 x 17 + text + 1
# positions; the cut model's Q_vl equal to layer k of the uncut language model at a fraction of
# its cost; a similarity map in which each view's tokens form a block; caption retrieval on unseen
# scenes far above chance.
#
# The experiments around System 2 (latency by layer, probes of every layer, an untrained control,
# held-out paraphrases, the verdict on the middle-layer claim) are in the optional appendix
# `chapters/01b_appendix_vlm_layers.py` and in docs/SYSTEM2.md.

# %%
import os
import time

import matplotlib.pyplot as plt
import numpy as np
import torch
import torch.nn.functional as F

from data_tools.make_demos import chapter_dataset
from trivla_min.core import checkpoints as ck
from trivla_min.core.text import load_minilm
from trivla_min.core.utils import chapter_setup, exercise_solution, save_figure
from trivla_min.data import captions as C
from trivla_min.system2.train import load_frames, load_vlm, retrieval, train_or_load_vlm
from trivla_min.system2.vlm import pixel_shuffle

QUICK, OUT, FIG = chapter_setup()  # TRIVLA_QUICK, TRIVLA_OUT, seeds, 1 torch thread, MUJOCO_GL=egl, Agg outside IPython
RUN = ck.default_dir() / "system2"  # the shipped System 2; every file checked against MANIFEST.json on load
if os.environ.get("TRIVLA_RETRAIN") == "1":  # pretrain your own (see the header for its time); a rerun loads it
    RUN = OUT / "vlm_cpu"
    train_or_load_vlm(chapter_dataset("mt10", 10, OUT), "cpu", RUN)
vlm, head, _ = load_vlm(RUN)
DATA = chapter_dataset("reach,drawer-close" if QUICK else "mt10", 2 if QUICK else 4, OUT, probe_set=True)
train_f, held_f = load_frames(DATA)
i0 = len(held_f) // 2
static, wrist = held_f.static[i0 : i0 + 1], held_f.wrist[i0 : i0 + 1]  # uint8 (1, 3, 64, 64) each
instruction = C.canonical_instruction(held_f.tasks[held_f.task[i0]])
cfg = vlm.cfg
print(f"{RUN}: {cfg.image_size} px, patch {cfg.patch_size}, ViT {cfg.vit_layers} x {cfg.vit_width}, "
      f"LM width {cfg.lm_width} cut at layer {cfg.select_layer};")  # fmt: skip
print(f"frame {i0} of {len(held_f)}: {instruction!r}")

# %% [markdown]
# ## 1. Patches
#
# A ViT cuts each 64-pixel view into 8 x 8-pixel patches (an 8 x 8 grid) and maps each patch's
# 3 x 8 x 8 = 192 pixel values linearly to the tower's width C. The package writes that as a
# convolution with kernel = stride = 8; it is the same as cutting the patches out and multiplying
# by one matrix. Pixels first go to [-1, 1].

# %%
x = static.float() / 127.5 - 1  # (1, 3, 64, 64) in [-1, 1]
p = cfg.patch_size
pixels = F.unfold(x, kernel_size=p, stride=p).transpose(1, 2)  # (1, 64 patches, 3 p p), row by row
W = vlm.vit.patch.weight.flatten(1)  # (C, 3 p p)
patches = pixels @ W.T + vlm.vit.patch.bias  # (1, 64, C)
with torch.no_grad():
    torch.testing.assert_close(patches, vlm.vit.patch(x).flatten(2).transpose(1, 2))
print(f"{pixels.shape[1]} patches of {pixels.shape[2]} values -> patch tokens {tuple(patches.shape)}")

# %% [markdown]
# The tower then adds a learned position embedding per patch and runs a standard pre-LayerNorm
# transformer encoder over the 64 tokens (attention and MLP blocks, the same kind chapter 03's head
# uses), ending with a LayerNorm. Its output is SigLIP's patch tokens P (no CLS token: SigLIP pools
# with an attention head that a VLM discards).

# %%
with torch.no_grad():
    P = vlm.vit.norm(vlm.vit.blocks(patches + vlm.vit.pos))  # (1, 64, C)
    torch.testing.assert_close(P, vlm.vit(x))
print("ViT patch tokens P", tuple(P.shape), "== vlm.vit(x)")

# %% [markdown]
# ## 2. Pixel shuffle
#
# Eagle-2, Idefics3 and SmolVLM concatenate the channels of each 2 x 2 block of neighbouring patch
# tokens: the 8 x 8 grid becomes 4 x 4 = 16 tokens of width 4C. Four times fewer tokens for the
# language model, and nothing thrown away. By hand, with a loop over the blocks:

# %%
g = int(P.shape[1] ** 0.5)  # 8: the patch grid is g x g
grid = P.view(1, g, g, -1)
S = torch.stack([torch.cat([grid[:, 2 * i + di, 2 * j + dj] for di in (0, 1) for dj in (0, 1)], -1)
                 for i in range(g // 2) for j in range(g // 2)], 1)  # fmt: skip
torch.testing.assert_close(S, pixel_shuffle(P, cfg.shuffle))
print("P", tuple(P.shape), "-> shuffled S", tuple(S.shape), "== pixel_shuffle")

# %% [markdown]
# The paper's 64 tokens per 224-pixel image come from patch 14 (16 x 16 patches) and the same
# shuffle; here 64 px / patch 8 / shuffle 2 gives 16 tokens per view (docs/SYSTEM2.md says why:
# 64 tokens per view cost 2.3x the time).
#
# ## 3. The MLP connector
#
# Eagle-2's projector maps the shuffled tokens into the language model's width D = 384:
# I = W_2 GELU(W_1 LN(S) + b_1) + b_2.

# %%
ln, fc1, _, fc2 = vlm.connector  # LayerNorm, Linear, GELU, Linear
with torch.no_grad():
    I_static = F.linear(F.gelu(F.linear(F.layer_norm(S, S.shape[-1:], ln.weight, ln.bias, ln.eps),
                                        fc1.weight, fc1.bias)), fc2.weight, fc2.bias)  # fmt: skip
    torch.testing.assert_close(I_static, vlm.connector(S))
    I_wrist = vlm.connector(pixel_shuffle(vlm.vit(wrist.float() / 127.5 - 1), cfg.shuffle))  # the wrist view alike
    torch.testing.assert_close(torch.stack([I_static, I_wrist], 1), vlm.encode_images(static, wrist))
print("connector tokens per view", tuple(I_static.shape), "(B, n_img, D) == vlm.encode_images")

# %% [markdown]
# ## 4. The token layout: both views and the instruction
#
# The sequence is chat-like: `[CLS]`, then for each view a learned marker token `<img:view>` and its
# 16 image tokens, then the instruction's word pieces and `[SEP]`. The image tokens enter the
# language model as input embeddings (like `inputs_embeds` in transformers); the text enters
# through MiniLM's own frozen word embeddings.

# %%
tok, words = vlm.tokenizer, vlm.lm.embeddings.word_embeddings
text_ids = tok(instruction, add_special_tokens=False)["input_ids"]
with torch.no_grad():
    e = torch.cat([words(torch.tensor([[tok.cls_token_id]])),
                   vlm.markers[0][None, None], I_static, vlm.markers[1][None, None], I_wrist,
                   words(torch.tensor([text_ids + [tok.sep_token_id]]))], 1)  # fmt: skip
lay = vlm.layout([instruction])
assert e.shape[1] == lay.length, (e.shape, lay.length)
for name, (a, b) in lay.segments.items():
    print(f"  positions {a:3d}..{b - 1:3d}  {name}")
print(f"  position  {lay.length - 1:3d}       [SEP];  N = {e.shape[1]}, e {tuple(e.shape)}")
print("  word pieces:", tok.convert_ids_to_tokens(text_ids))

# %% [markdown]
# ## 5. The layer cut: Q_vl
#
# The language model adds its position embeddings to e (and a LayerNorm), h_0, and runs its
# layers: h_j = layer_j(h_{j-1}). GR00T stops at a middle layer k and takes h_k as Q_vl; nothing
# above layer k is computed (the package does not even keep those layers). Here k =
# `select_layer`.

# %%
with torch.no_grad():
    h = vlm.lm.embeddings(inputs_embeds=e)  # h_0 (1, N, D)
    for layer in vlm.lm.encoder.layer:  # only the first k layers exist
        out = layer(h)
        h = out[0] if isinstance(out, tuple) else out  # transformers returns a tuple or a tensor
    q_vl, mask = vlm(static, wrist, [instruction])
torch.testing.assert_close(h, q_vl)
print(f"Q_vl = h_{len(vlm.lm.encoder.layer)}", tuple(h.shape), "== vlm(static, wrist, [instruction])")

# %% [markdown]
# **Question:** is the cut model's Q_vl really layer k of the whole MiniLM, and what does the
# cut save? **Answer:** run the same e through the uncut 6-layer MiniLM and take its hidden states
# after layer k (`hidden_states[k]`; `hidden_states[0]` is the embedding output), and time both.

# %%
minilm = load_minilm()  # the whole pretrained MiniLM, 6 layers, frozen


def p50_ms(fn, repeats: int = 20) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


with torch.no_grad():
    hs = minilm(inputs_embeds=e, output_hidden_states=True).hidden_states  # h_0 .. h_6
    torch.testing.assert_close(hs[cfg.select_layer], q_vl)
    cut_ms = p50_ms(lambda: vlm.lm.encoder(vlm.lm.embeddings(inputs_embeds=e)))
    whole_ms = p50_ms(lambda: minilm(inputs_embeds=e))
print(f"hidden_states[{cfg.select_layer}] of the uncut MiniLM == Q_vl; LM time p50 on "
      f"{torch.get_num_threads()} thread(s): cut at {cfg.select_layer} {cut_ms:.1f} ms, "
      f"all 6 layers {whole_ms:.1f} ms")  # fmt: skip

# %% [markdown]
# ## 6. What the tokens look like
#
# A token-by-token cosine similarity map of h_0 (the input to the LM) and of Q_vl shows the layout:
# the image tokens of one view resemble each other, the text is a block of its own, and since
# MiniLM is bidirectional (unlike GR00T's causal SmolLM2) image and text positions mix in the
# layers.

# %%
fig, axes = plt.subplots(1, 2, figsize=(11, 5))
for ax, k in zip(axes, (0, cfg.select_layer)):
    hk = F.normalize(hs[k][0], dim=-1)
    ax.imshow((hk @ hk.T).numpy(), cmap="viridis", vmin=-0.2, vmax=1)
    for name, (a, b) in lay.segments.items():
        if name.startswith("image") or name == "text":
            ax.axhline(a - 0.5, color="w", lw=0.6)
            ax.axvline(a - 0.5, color="w", lw=0.6)
            ax.text(-1, (a + b) / 2, name, ha="right", va="center", fontsize=7)
    ax.set(title=f"cosine similarity of tokens, layer {k}", xticks=[], yticks=[])
fig.tight_layout()
save_figure(fig, FIG / "01_token_similarity.png", dpi=110, bbox_inches="tight")
print("saved", FIG / "01_token_similarity.png")

# %% [markdown]
# ## 7. What the shipped tower learned
#
# No pretrained SigLIP can be downloaded here, so the tower was trained on captions generated from
# the simulator's state (five facts per frame: task, where the object is, gripper, hand, phase;
# docs/SYSTEM2.md). Image-to-caption retrieval on the held-out episodes of the probe set, scenes no
# training saw: a frame is right when its caption, out of every caption these tasks can have, scores
# highest. The record on all 40 episodes of such a set: top-1 0.198 (task 0.92) among 1,620 captions,
# 0.000 with random weights (docs/PRETRAINING.md).

# %%
print("a caption:", held_f.captions[i0])
ret = retrieval(vlm, head, held_f)
print(f"{ret['frames']} held-out frames, {ret['candidates']} candidate captions: top-1 {ret['top1']:.3f} "
      f"(chance {ret['chance_top1']:.4f}), top-5 {ret['top5']:.3f}")  # fmt: skip
for f in C.CLAUSE_FACTS:
    print(f"  {f:>8}: {ret['fact_' + f]:.3f}  (chance {ret['chance_' + f]:.3f})")

# %% [markdown]
# ## Summary
#
# - System 2 here is the Eagle-2 recipe at small scale, written out above in a dozen lines: 8 x 8
#   patches and a linear map, a ViT, a 2 x 2 pixel shuffle (16 tokens of width 4C per view), the
#   LayerNorm-Linear-GELU-Linear connector, the sequence [CLS] (<img:v> I^v)_v text [SEP], and the
#   frozen MiniLM cut at `select_layer` (output of layer k, no final norm).
# - The cut model's Q_vl is exactly layer k of the whole language model, at about k/6 of its cost.
# - The tower learned the scene from simulator captions: retrieval on unseen scenes is far above
#   chance, though far from perfect.
# - Whether the middle layer is *better*, and how language generalises to unseen phrasings, is
#   measured in `chapters/01b_appendix_vlm_layers.py` and docs/SYSTEM2.md (faster: yes; better in
#   linear probes: not shown here).
#
# ## Exercises
#
# 1. Pool Q_vl over one view's image positions only (`q_vl[:, lay.image_slice("wrist")].mean(1)`)
#    for frames of two tasks: which view separates the tasks better?
# 2. Change the instruction to a held-out paraphrase (`trivla_min.sim.language`): which positions
#    of Q_vl change, and why do the image positions change too?
# 3. Fill in `tokens_for` below: the sequence length N for a given number of tokens per view and
#    instruction word pieces. The cell checks it against `VLM.layout`.


# %%
def tokens_for(tokens_per_view: int, text_pieces: int) -> int:
    # YOUR CODE HERE (one line) replaces the next; None skips the check (TRIVLA_SOLUTIONS=1: the solution)
    return exercise_solution("tokens_for", tokens_per_view, text_pieces)


answer = tokens_for(cfg.tokens_per_view, len(text_ids))
if answer is not None:
    assert answer == lay.length, f"got {answer}, expected {lay.length}"
    print("correct:", answer)
else:
    print("exercise 3 not attempted")
