# %% [markdown]
# # Chapter 02: System 3, a video diffusion model read out in one step
#
# **What this reproduces from the paper.** TriVLA's Episodic Dynamics Perception (System 3) is a
# video diffusion model (Stable Video Diffusion in the paper, after VPP). It is trained to
# reconstruct the future clip from the current frame s_0 and the instruction (eq. 1), but the
# policy never samples a video: it takes ONE forward pass at the highest noise level and reads
# the outputs L_m of up-sampling blocks, interpolated and concatenated, as the features F_p
# (eqs. 2-3). The paper's Figure "vp" claims that this one step already carries the coarse
# future (red: one step, blue: full denoising, green: the truth).
#
# **Goals.**
# 1. Write eqs. 1-3 in a few lines of PyTorch on the shipped System 3 and check them against
#    `VideoModel.features` with `torch.testing.assert_close`.
# 2. Write the full DDIM sampler as a loop and check it against the package's `ddim_sample`.
# 3. Draw Figure "vp" from those two results on scenes the model never saw, and time each.
# 4. Probe what F_p holds: does it predict where the hand goes better than the clean latent of
#    the current frame does?
#
# **Prerequisites.** Chapter 00 (what a dataset is). `pip install -e .`; no GPU. The model is
# `checkpoints/system3` (it ships with the repository: the `fast` preset pretrained on a 47-task
# corpus, docs/PRETRAINING.md); the chapter makes a probe set of 40 MT10 expert episodes on the
# held-out scene variations 40-49 (`OUT/demos_mt10_e4_probe`, about 1-2 minutes the first time).
#
# **Runtime on a 2-core CPU.** Default: about 2 minutes the first time, most of it making the probe
# set (102 s of CPU; 140 s of wall time at a load average of 7; measured from an empty `TRIVLA_OUT`,
# one torch thread, AMD EPYC, 2026-12-20, `results/chapter_runtimes_amd.json`). Quick mode
# (`TRIVLA_QUICK=1`, for CI): the same shipped model on 2 tasks x 2 episodes, 23 s of CPU; **a smoke
# test only**: its probe numbers, fitted on 2 episodes, mean nothing. `TRIVLA_RETRAIN=1` trains
# System 3 yourself instead (the `cpu` preset on 100 MT10 demonstrations, 600 autoencoder + 1000
# UNet steps, plus about 4 minutes to make the data): 3,256 s of training at a load average of 8-13,
# an estimated 22 minutes at load 6 (docs/SYSTEM3.md, "Training"); a second run loads it.
#
# **What you should see.** Both parity checks pass. In the figure, the one-step and full
# predictions are blurry and put the arm roughly where the truth has it; the one-step mean is
# no worse than the 20 DDIM steps (it is the lower-error guess). One step costs about 1/25 of full
# sampling. The probe answers the paper's claim honestly: for this model, F_p predicts the hand's
# motion *worse* than the clean latent of the current frame, and adds next to nothing to it.

# %%
import dataclasses
import json
import os
import textwrap
import time

import matplotlib.pyplot as plt
import numpy as np
import torch
import torch.nn.functional as F

from data_tools.make_demos import chapter_dataset
from trivla_min.core import checkpoints as ck
from trivla_min.core.images import to_uint8
from trivla_min.core.utils import chapter_setup, repo_root, save_figure
from trivla_min.system3.probes import r2, ridge_cv_predict
from trivla_min.system3.train import VideoData, VideoTrainConfig, load_video_model, train_or_load_video
from trivla_min.system3.video import add_noise, alpha_bar, ddim_sample, interpolate_features

QUICK, OUT, FIG = chapter_setup()  # TRIVLA_QUICK, TRIVLA_OUT, seeds, 1 torch thread, MUJOCO_GL=egl, Agg outside IPython
if os.environ.get("TRIVLA_RETRAIN") == "1":  # train your own (see the header for its time); a rerun loads it
    model = train_or_load_video(chapter_dataset("mt10", 10, OUT), "cpu", OUT / "video_cpu")
else:
    model = load_video_model(ck.default_dir() / "system3")  # every file checked against MANIFEST.json
DATA = chapter_dataset("reach,drawer-close" if QUICK else "mt10", 2 if QUICK else 4, OUT, probe_set=True)
data = VideoData(DATA, VideoTrainConfig(video=dataclasses.asdict(model.cfg), heldout_slots=1))
print(f"{sum(p.numel() for p in model.parameters()) / 1e6:.2f}M parameters; probe set {DATA}: "
      f"{len(data.train)} episodes to fit probes, {len(data.heldout)} held out")  # fmt: skip

# %% [markdown]
# ## 1. The training objective, eq. 1
#
# A clip x_0 is the latents of the T future frames s_{t + 4k}, k = 1..T, of one view. The model
# V_theta sees a noised clip x_t = sqrt(abar_t) x_0 + sqrt(1 - abar_t) eps, the latent z(s_0) of
# the current frame and the instruction's MiniLM token states l_emb, and must return the clean
# clip: `L_D = || V(x_t, l_emb, s_0) - x_0 ||^2`. abar is a cosine schedule with abar(1) = 0, so at
# t = 1 the clip is pure noise and only s_0 and l_emb say what the future holds.
#
# **Question:** how should the loss of a trained model grow with t? Below: held-out windows,
# one noise draw, the loss at four noise levels, next to "predict that nothing moves" (x_0 = z(s_0)
# repeated).

# %%
g = torch.Generator().manual_seed(0)
wins = [(ep, t) for ep in data.heldout for t in range(0, data.lengths[ep] - 16, 16)]  # (episode, t) windows
static = [data.frames[ep]["static"] for ep, _ in wins]
cur = torch.stack([fr[t] for fr, (_, t) in zip(static, wins)])  # s_0, uint8 (B, 3, 64, 64)
future = torch.stack([fr[data.future_index(ep, t)] for fr, (ep, t) in zip(static, wins)])  # (B, T, 3, 64, 64)
texts = [data.instructions[ep] for ep, _ in wins]
with torch.no_grad():
    z0 = model.autoencoder.encode(cur)  # (B, C, h, w)
    x0 = model.autoencoder.encode(future.flatten(0, 1)).unflatten(0, future.shape[:2])  # (B, T, C, h, w)
    ctx, mask = model.language(texts)  # l_emb: (B, L, 384) MiniLM token states, (B, L) bool
    eps = torch.randn(x0.shape, generator=g)
    for t in (0.1, 0.5, 0.9, 1.0):
        tt = torch.full((len(x0),), t)
        x_t = alpha_bar(tt).sqrt().view(-1, 1, 1, 1, 1) * x0 + (1 - alpha_bar(tt)).sqrt().view(-1, 1, 1, 1, 1) * eps
        torch.testing.assert_close(x_t, add_noise(x0, tt, eps))  # the package's forward process
        loss = F.mse_loss(model.unet(x_t, tt, z0, ctx, mask), x0)
        print(f"t = {t:.1f}: abar = {alpha_bar(tt[0]):.3f}, L_D = {loss:.3f}")
    print(f"'nothing moves' (x_0 = z(s_0) repeated): {F.mse_loss(z0[:, None].expand_as(x0), x0):.3f};"
          f" {len(wins)} held-out windows, latents {tuple(x0.shape)}")  # fmt: skip

# %% [markdown]
# **Answer:** at small t the noisy clip still shows the future and the loss is small; at t = 1
# the model can only guess from s_0 and l_emb. That guess, the x0_hat of the pass at t = 1, is
# what Figure "vp" draws in red, and the same pass gives F_p.
#
# ## 2. One forward pass gives F_p, eqs. 2-3
#
# x_{t'} at the highest noise level t' = 1 is pure noise. One UNet pass on [x_{t'} ; z(s_0)] with
# cross-attention to l_emb; the outputs L_m of the up-sampling blocks m in `feature_blocks` are
# bilinearly interpolated to H_p x W_p and concatenated on channels:
#
#     L_m = V_theta(x_{t'}, l_emb, s_0)_(m)      (B, T, C_m, H_m, W_m)
#     F_p = concat_m Interp(L_m)                 (B, T, sum C_m, H_p, W_p)
#
# The pass can stop after the last block it needs: the later up blocks and the output head do not
# change F_p. The package does the same in `VideoModel.features`; with the same noise, the two must agree.

# %%
blocks, size = model.cfg.unet.feature_blocks, model.cfg.unet.feature_size
t1 = torch.ones(len(cur))  # t' = 1: abar(1) = 0, so x_{t'} = add_noise(anything, 1, eps) = eps
with torch.no_grad():
    L = model.unet(eps, t1, z0, ctx, mask, feature_blocks=blocks)  # {m: L_m}
    F_p = torch.cat([F.interpolate(L[m].flatten(0, 1), size=(size, size), mode="bilinear", align_corners=False)
                     .unflatten(0, L[m].shape[:2]) for m in blocks], dim=2)  # fmt: skip
torch.testing.assert_close(F_p, interpolate_features(L, blocks, size))
torch.testing.assert_close(F_p, model.features(cur, texts, noise=eps))
print({m: tuple(L[m].shape) for m in blocks}, "->  F_p", tuple(F_p.shape), "== VideoModel.features")

# %% [markdown]
# The red row of Figure "vp" is the same pass run to the end: x0_hat = V(x_{t'}, l_emb, s_0),
# decoded to pixels (`VideoModel.one_step_prediction`).

# %%
with torch.no_grad():
    one_step = model.autoencoder.decode(model.unet(eps, t1, z0, ctx, mask))  # (B, T, 3, 64, 64) in [-1, 1]
torch.testing.assert_close(one_step, model.one_step_prediction(cur, texts, noise=eps))
print("one-step prediction", tuple(one_step.shape), "== VideoModel.one_step_prediction")

# %% [markdown]
# ## 3. Full denoising: the DDIM loop
#
# Deterministic DDIM (eta = 0) in the x0-parameterisation: from x_1 = eps, at each of N times
# 1 = t_0 > t_1 > ... > t_N = 0 the model guesses the clean clip, the guess gives back the noise
# it implies, and both are mixed at the next, lower noise level. Its first call is exactly the
# one step above.

# %%
N = model.cfg.sample_steps
times = torch.linspace(1.0, 0.0, N + 1)
x = eps
with torch.no_grad():
    for i in range(N):
        t, s = times[i], times[i + 1]
        x0_hat = model.unet(x, t.expand(len(x)), z0, ctx, mask)  # the model's guess of the clean clip
        eps_hat = (x - alpha_bar(t).sqrt() * x0_hat) / (1 - alpha_bar(t)).sqrt()  # the noise it implies
        x = alpha_bar(s).sqrt() * x0_hat + (1 - alpha_bar(s)).sqrt() * eps_hat  # step to noise level s
    full = model.autoencoder.decode(x0_hat)  # (B, T, 3, 64, 64)
torch.testing.assert_close(x0_hat, ddim_sample(model.unet, z0, ctx, mask, N, eps))
print(f"{N}-step DDIM == trivla_min.system3.video.ddim_sample; clip {tuple(full.shape)}")

# %% [markdown]
# ## 4. Figure "vp" and the error against the truth
#
# Pixel MSE (0..255) of each prediction against the true future frames, over all held-out windows;
# copying s_0 is the baseline every video predictor must beat. The figure shows the three windows
# with the most motion.

# %%
truth = future.float()
for name, pred in (("one step", to_uint8(one_step)), (f"full, {N} steps", to_uint8(full)), ("copy s_0", cur[:, None])):
    err = (pred.float() - truth).pow(2).mean((0, 2, 3, 4))  # per future frame k
    print(f"{name:>14}: MSE {err.mean():6.1f}   per frame k = 1..{len(err)}: {err.round().int().tolist()}")
show = (truth - cur[:, None].float()).pow(2).mean((1, 2, 3, 4)).argsort(descending=True)[:3].tolist()

# %%
T = truth.shape[1]
rows = (("truth", future, "tab:green"), ("one step", to_uint8(one_step), "tab:red"),
        (f"full ({N} steps)", to_uint8(full), "tab:blue"))  # fmt: skip
fig, axes = plt.subplots(3 * len(show), T + 1, figsize=(1.25 * (T + 1), 1.2 * 3 * len(show) + 0.4))
for j, b in enumerate(show):
    for r, (name, clips, color) in enumerate(rows):
        row = axes[3 * j + r]
        if r == 0:
            row[0].imshow(cur[b].permute(1, 2, 0))  # s_0, with its instruction under it
        else:
            row[0].axis("off")
        for k in range(T):
            row[k + 1].imshow(clips[b, k].permute(1, 2, 0))
            for side in row[k + 1].spines.values():
                side.set(color=color, linewidth=3)
        row[1].set_ylabel(name, color=color, fontsize=8)
    axes[3 * j + 1, 0].text(0.5, 0.6, textwrap.fill(texts[b], 16), ha="center", va="center", fontsize=7,
                            transform=axes[3 * j + 1, 0].transAxes)  # fmt: skip
for ax in axes.flat:
    ax.set(xticks=[], yticks=[])
for k in range(T):
    axes[0, k + 1].set_title(f"s(t+{data.stride * (k + 1)})", fontsize=8)
axes[0, 0].set_title("s_0", fontsize=8)
fig.suptitle("one step (red) vs full sampling (blue) vs truth (green), unseen scenes", fontsize=9)
fig.subplots_adjust(left=0.02, right=0.99, top=0.95, bottom=0.01, wspace=0.3, hspace=0.08)
save_figure(fig, FIG / "02_vp_one_step_vs_full.png", dpi=90)
print("saved", FIG / "02_vp_one_step_vs_full.png")

# %% [markdown]
# ## 5. What each costs
#
# The policy needs F_p of both views once per action chunk. Time the one pass (`features`, with
# the autoencoder and the stop after the last feature block) against full sampling (`predict`:
# N UNet calls and the decoder), batch = the two views of one frame, median of a few repeats.


# %%
def p50_ms(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


two_views = torch.stack([data.frames[wins[0][0]][v][wins[0][1]] for v in ("static", "wrist")])
two_texts = [texts[0]] * 2
with torch.no_grad():
    one_ms = p50_ms(lambda: model.features(two_views, two_texts), repeats=20)
    full_ms = p50_ms(lambda: model.predict(two_views, two_texts), repeats=5)
print(f"torch threads {torch.get_num_threads()}, load average {os.getloadavg()[0]:.1f}: one step (F_p) "
      f"{one_ms:.1f} ms, full {N}-step sampling {full_ms:.0f} ms: {full_ms / one_ms:.0f}x")  # fmt: skip

# %% [markdown]
# The recorded benchmark of this checkpoint on a quiet AMD EPYC: 15.6 ms against 395 ms, 25x
# (docs/SYSTEM3.md). The one step is cheap enough for a policy; full sampling is not.
#
# ## 6. What F_p holds: a linear probe
#
# The paper's claim is that F_p carries the future. A direct test: from features of the current
# frame only, predict the hand's displacement p_{t+k} - p_t (robot state, 3 numbers) with a ridge
# regression fitted on 3 episodes per task and scored on the 4th (R^2; lambda by cross-validation
# over training episodes). The baseline is the clean latent z(s_t) of the same two views: it sees
# the current frame too, but nothing trained to predict the future. Features of both views at
# every second step.


# %%
def current_frame_features(episodes: list[int], every: int = 2) -> dict:
    rows = [(ep, t) for ep in episodes for t in range(0, data.lengths[ep], every)]
    fp, clean = [], []
    with torch.no_grad():
        for i in range(0, len(rows), 64):
            chunk = rows[i : i + 64]
            instr = [data.instructions[ep] for ep, _ in chunk]
            views = [torch.stack([data.frames[ep][v][t] for ep, t in chunk]) for v in ("static", "wrist")]
            fp.append(torch.cat([model.features(im, instr).flatten(1) for im in views], 1))  # F_p, both views
            clean.append(torch.cat([model.autoencoder.encode(im).flatten(1) for im in views], 1))  # z(s_t)
    return {"F_p": torch.cat(fp).double().numpy(), "clean latent": torch.cat(clean).double().numpy(),
            "episode": np.array([ep for ep, _ in rows]), "t": np.array([t for _, t in rows])}  # fmt: skip


def hand_motion(f: dict, k: int) -> np.ndarray:
    return np.stack([data.state[ep][min(t + k, data.lengths[ep] - 1), :3] - data.state[ep][t, :3]
                     for ep, t in zip(f["episode"], f["t"])])  # fmt: skip


t0 = time.perf_counter()
tr, te = current_frame_features(data.train), current_frame_features(data.heldout)
tr["F_p + clean"], te["F_p + clean"] = (np.concatenate([f["F_p"], f["clean latent"]], 1) for f in (tr, te))
KS = (4, 8, 16)
probe = {}
for name in ("F_p", "clean latent", "F_p + clean"):
    preds = ridge_cv_predict(tr[name], {k: hand_motion(tr, k) for k in KS}, tr["episode"], te[name])
    probe[name] = {k: r2(hand_motion(te, k), preds[k][0]) for k in KS}
print(f"{len(tr['t'])} + {len(te['t'])} frames in {time.perf_counter() - t0:.0f} s; dims "
      f"F_p {tr['F_p'].shape[1]}, clean latent {tr['clean latent'].shape[1]}")  # fmt: skip
for name, scores in probe.items():
    print(f"{name:>13}: " + "  ".join(f"R^2 at k = {k}: {scores[k]:.3f}" for k in KS))

# %% [markdown]
# The repository's record of the same probe on the same kind of probe set (`trivla-min probes`,
# `results/prior_probes_s3_t1.json`), with the same architecture at random weights beside it:

# %%
rec = json.loads((repo_root() / "results" / "prior_probes_s3_t1.json").read_text())["figures"]["video"]["probe_mt10"]
for who, rows_ in rec.items():
    got = {(r["features"], r["k"]): r["r2"] for r in rows_ if r["target"] == "hand"}
    pairs = [f"k = {k}: F_p {got['one_step', k]:.3f} / clean {got['clean_latent', k]:.3f}" for k in KS]
    print(f"record, {who:>11}: " + "  ".join(pairs))

# %% [markdown]
# **What it means.** For the shipped System 3 the answer is *no*: a linear readout of F_p
# predicts the hand's motion worse than the clean latent of the frame it was computed from (hand
# at k = 8: R^2 0.50 against 0.67 in the record), worse even than F_p of the same network with
# random weights (0.57); F_p and the clean latent together do worse than the clean latent alone at
# k = 4 and 8 and barely better at k = 16 (+0.02).
# The model did learn its training task (its one-step future-frame error is below copying s_0, as
# section 4 shows), but what it learned is not, at this scale, linearly readable motion beyond
# what the current frame shows. The paper's Figure "vp" is about pictures; the policy reads
# features, and those are what to measure. Why, and what was tried (lower noise levels t' < 1,
# an MT10-only control, random weights): docs/PRETRAINING.md, "Is the prior real?", and
# docs/RESULTS.md. Chapter 04 measures what F_p is worth to the policy in closed loop.
#
# ## Summary
#
# - Eq. 1: System 3 is trained to return the clean future clip from a noised one, given s_0
#   and l_emb; at t = 1 (abar = 0) it has nothing but s_0 and l_emb to go on.
# - Eqs. 2-3: F_p is one UNet pass at t' = 1, the outputs L_m of up blocks 0 and 1 interpolated to
#   H_p x W_p and concatenated, (B, T, 128, 4, 4) per view here; the same pass run to the end is the
#   one-step prediction (red), and N such passes in the DDIM loop are full sampling (blue).
# - One step costs about 1/25 of full sampling and is no worse a picture of the future here.
# - A linear probe finds less hand motion in the shipped F_p than in the clean current latent:
#   the paper's claim is not reproduced at this scale (docs/PRETRAINING.md).
#
# ## Exercises
#
# 1. Read F_p from up blocks `(1, 2)` instead (`model.features(..., blocks=(1, 2))`; block 2 is
#    at the 8 x 8 latent grid) and rerun the probe. Does R^2 change?
# 2. Draw several noises for `features` (`noise=torch.Generator().manual_seed(s)`): how much does
#    F_p vary with the noise, compared with how much it varies over a clip's frames?
# 3. Run the DDIM loop with N = 1, 2, 5, 20 and plot the future-frame MSE against N. With N = 1,
#    which earlier result do you get back, and why? A start below.

# %%
# Exercise 3, a start: YOUR CODE HERE replaces the list of step counts and plots the result.
steps_to_try = [1, 2, 5, 20]
with torch.no_grad():
    errs = [(to_uint8(model.predict(cur, texts, steps=n, noise=eps)).float() - truth).pow(2).mean().item()
            for n in steps_to_try]  # fmt: skip
print({n: round(e, 1) for n, e in zip(steps_to_try, errs)})
