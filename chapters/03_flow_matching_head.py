# %% [markdown]
# # Chapter 03: the flow-matching action head
#
# **What this reproduces from the paper.** TriVLA's System 1 turns its conditioning tokens
# ([Q_vl ; Q_p] and the state token Q_s) into a chunk of H = 10 actions with *action flow
# matching* (its Sec. 3, eq. 5), using GR00T N1's diffusion transformer: cross-attention to the
# conditioning, self-attention over the chunk, adaptive LayerNorm on the flow time, K = 4 Euler
# steps. This chapter builds flow matching from nothing on a 2-D toy, checks the package's code
# against that, and shows the reason to use it: demonstrations that disagree.
#
# **Goals.**
# 1. Write flow matching in plain PyTorch: the path x_tau = (1 - tau) eps + tau a, the target
#    velocity a - eps, the loss, and the Euler sampler from tau = 0 (noise) to tau = 1 (data).
# 2. Check `trivla_min.system1.flow` and the DiT head `trivla_min.system1.action_head` against it
#    (`torch.testing.assert_close`, same seed and weights).
# 3. See a flow head keep two modes of a bimodal demonstration apart where a regression (MSE)
#    head averages them into an action that no demonstrator took.
# 4. Sample the trained policy's head on real action chunks and compare them with a demonstration.
#
# **Prerequisites.** Chapter 00 (the data). `pip install -e .`; no GPU.
#
# **Runtime on a 2-core CPU.** Default: about 1.5 minutes (the toy trainings, then twelve chunks
# sampled from the policy that ships in `checkpoints/policy_only_mt10`): 81 s of CPU, 124 s of wall
# time at a load average of 5 (measured from an empty `TRIVLA_OUT`, one torch thread, AMD EPYC,
# 2026-12-20, `results/chapter_runtimes_amd.json`). `TRIVLA_RETRAIN=1` trains a policy here instead
# (the same cpu preset, 400 steps on the chapter's four demonstrations): about 5 minutes more (400
# of the 2,400 steps that `checkpoints/policy_only_mt10/metrics.jsonl` times at 1,873 s, Intel
# Xeon). Quick mode (`TRIVLA_QUICK=1`, what CI runs, 32 s of CPU) is only a smoke test: shorter toy
# trainings, whose numbers are rougher.
#
# **What you should see.** Parity checks that pass; a figure in which most flow samples sit on
# the two modes (with K = 4 Euler steps about one in ten still lies between them) and the MSE
# prediction sits at their mean; a grid of K = 1, 4, 16 steps after a short and a three times
# longer training, which shows that one step lands every sample on the mean and that the
# samples between the modes go with more steps (at K times the cost), hardly with more
# training; and sampled action chunks next to the demonstrated one.

# %%
import copy
import os
import time

import matplotlib.pyplot as plt
import numpy as np
import torch
from torch import nn

from data_tools.make_demos import chapter_dataset
from trivla_min.core import checkpoints as ck
from trivla_min.core.utils import chapter_setup, save_figure
from trivla_min.data.dataset import DemoWindows, WindowConfig
from trivla_min.system1 import flow
from trivla_min.system1.action_head import EMBODIMENT_DIMS, DiTActionHead, DiTConfig
from trivla_min.system1.checkpoint import policy_from_checkpoint
from trivla_min.system1.train import TrainConfig, train

QUICK, OUT, FIG = chapter_setup()  # TRIVLA_QUICK, TRIVLA_OUT, seeds, 1 torch thread, MUJOCO_GL=egl, Agg outside IPython
TOY_STEPS = 300 if QUICK else 1500  # quick mode: a smoke test

# %% [markdown]
# ## 1. A bimodal toy problem
#
# Think of a robot that must pass an obstacle: half the demonstrators go left, half go right.
# The "action" is a 2-D point; the demonstrations are two tight clusters at (-1, 1) and (1, 1).
# Their mean, (0, 1), is straight into the obstacle.


# %%
def demos(n: int, generator: torch.Generator) -> torch.Tensor:
    side = torch.randint(0, 2, (n, 1), generator=generator).float() * 2 - 1  # -1 or +1
    return torch.cat([side, torch.ones(n, 1)], 1) + 0.08 * torch.randn(n, 2, generator=generator)


g = torch.Generator().manual_seed(0)
data = demos(2000, g)
print("demonstrations", tuple(data.shape), "mean", data.mean(0).numpy().round(2))

# %% [markdown]
# ## 2. Flow matching from scratch
#
# A velocity field v(x, tau) moves noise to data. We choose the straight path between a noise
# sample eps and a data sample a, x_tau = (1 - tau) eps + tau a, whose velocity is the constant
# a - eps, and regress a network onto it: L = E || v(x_tau, tau) - (a - eps) ||^2. At inference
# we start from fresh noise at tau = 0 and take K Euler steps to tau = 1. This is GR00T N1's time
# direction (tau = 1 is data); openpi and LeRobot's pi0 run it the other way.


# %%
class ScratchVelocity(nn.Module):
    def __init__(self, width: int = 128):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(3, width), nn.SiLU(), nn.Linear(width, width), nn.SiLU(),
                                 nn.Linear(width, 2))  # fmt: skip

    def forward(self, x, tau):  # x (B, 2), tau (B,)
        return self.net(torch.cat([x, tau[:, None]], 1))


def scratch_path(a, eps, tau):
    return (1 - tau[:, None]) * eps + tau[:, None] * a


def scratch_loss(v_pred, a, eps):
    return ((v_pred - (a - eps)) ** 2).mean()


def scratch_euler(velocity, x, steps):
    dt = 1.0 / steps
    for k in range(steps):
        x = x + dt * velocity(x, torch.full((x.shape[0],), k * dt))
    return x


torch.manual_seed(0)
vnet = ScratchVelocity()
opt = torch.optim.Adam(vnet.parameters(), lr=2e-3)
t0 = time.time()
for _ in range(TOY_STEPS):
    a = demos(256, g)
    eps, tau = torch.randn(256, 2, generator=g), torch.rand(256, generator=g)
    loss = scratch_loss(vnet(scratch_path(a, eps, tau), tau), a, eps)
    opt.zero_grad()
    loss.backward()
    opt.step()
with torch.no_grad():
    scratch_samples = scratch_euler(vnet, torch.randn(500, 2, generator=g), steps=4)
left = (scratch_samples[:, 0] < 0).float().mean().item()
print(f"trained in {time.time() - t0:.1f} s, last loss {loss.item():.3f}; samples left of 0: {left:.2f}")

# %% [markdown]
# ## 3. The package says the same thing
#
# `trivla_min.system1.flow` holds the one time convention of the package. With the same inputs and the
# same network, its path, loss and Euler integrator must give exactly what we wrote above.

# %%
a, eps, tau = demos(64, g), torch.randn(64, 2, generator=g), torch.rand(64, generator=g)
torch.testing.assert_close(flow.interpolate(a, eps, tau), scratch_path(a, eps, tau))
v = vnet(scratch_path(a, eps, tau), tau)
torch.testing.assert_close(flow.flow_matching_loss(v, a, eps), scratch_loss(v, a, eps))
x0 = torch.randn(64, 2, generator=g)
with torch.no_grad():
    torch.testing.assert_close(flow.euler_integrate(vnet, x0, 4), scratch_euler(vnet, x0, 4))
print("flow.interpolate, flow.flow_matching_loss, flow.euler_integrate == scratch versions")

# %% [markdown]
# Now the head itself: `DiTActionHead` for a toy embodiment with 2-D actions and chunks of one
# step (H = 1). The head knows robots by name (`EMBODIMENT_DIMS`: name -> (state_dim,
# action_dim), one action encoder/decoder pair each), so the toy is one entry more: no state,
# 2-D actions. Its conditioning is a single constant token (the toy has no observation). The
# head computes the cross-attention keys and values of the conditioning once per chunk and the
# AdaLN modulations of all K flow times in one matmul; a naive Euler loop that recomputes
# everything at every step must land on the same chunk.

# %%
EMBODIMENT_DIMS["toy2d"] = (0, 2)  # this chapter's robot: no state, 2-D actions
torch.manual_seed(0)
head = DiTActionHead(DiTConfig.preset("tiny", embodiments=("toy2d",), chunk=1))
for p in head.parameters():  # adaLN-Zero starts as the identity: perturb so the check is not trivial
    nn.init.normal_(p, std=0.05)
cond = torch.zeros(8, 1, head.cfg.cond_dim)
noise = torch.randn(8, 1, 2, generator=g)
with torch.no_grad():
    naive = scratch_euler(lambda x, t: head.velocity(x[:, None], t, None, head.condition(cond), "toy2d")[:, 0],
                          noise[:, 0], steps=4)  # fmt: skip
    cached = head.sample(None, cond, embodiment="toy2d", noise=noise)[:, 0]
torch.testing.assert_close(cached, naive)
print("DiT head with cached keys/values == naive Euler loop:", tuple(cached.shape))

# %% [markdown]
# ## 4. Flow head against regression head
#
# Train the same DiT twice on the bimodal demonstrations: once with the package's flow-matching
# loss (`head.loss`), once as a plain regression onto the action (MSE, the input fixed at zero).
# **Question:** where will the regression head put its prediction? **Answer:** MSE is minimised
# by the conditional mean, so at (0, 1): between the modes, into the obstacle.


# %%
def fresh_head():
    torch.manual_seed(0)
    return DiTActionHead(DiTConfig.preset("tiny", embodiments=("toy2d",), chunk=1))


flow_head, mse_head = fresh_head(), fresh_head()
opt_f = torch.optim.Adam(flow_head.parameters(), lr=1e-3)
opt_m = torch.optim.Adam(mse_head.parameters(), lr=1e-3)
t0 = time.time()
for _ in range(TOY_STEPS):
    a = demos(256, g)[:, None]  # (B, H=1, 2)
    c = torch.zeros(256, 1, flow_head.cfg.cond_dim)
    lf = flow_head.loss(a, None, c, embodiment="toy2d", generator=g)
    zero = torch.zeros_like(a)
    pred = mse_head.velocity(zero, torch.zeros(256), None, mse_head.condition(c), "toy2d")
    lm = ((pred - a) ** 2).mean()
    for o, loss in ((opt_f, lf), (opt_m, lm)):
        o.zero_grad()
        loss.backward()
        o.step()
c = torch.zeros(500, 1, flow_head.cfg.cond_dim)
with torch.no_grad():
    flow_samples = flow_head.sample(None, c, embodiment="toy2d", generator=g)[:, 0]
    mse_pred = mse_head.velocity(torch.zeros(1, 1, 2), torch.zeros(1), None, mse_head.condition(c[:1]), "toy2d")[0, 0]
near = lambda x: torch.minimum((x - torch.tensor([-1.0, 1])).norm(dim=1), (x - torch.tensor([1.0, 1])).norm(dim=1))  # noqa: E731
print(f"trained both in {time.time() - t0:.1f} s")
print(f"flow samples: {(flow_samples[:, 0] < 0).float().mean():.2f} on the left, median distance to a mode "
      f"{near(flow_samples).median():.3f}")  # fmt: skip
print(f"MSE prediction: {mse_pred.numpy().round(3)}, distance to the nearest mode {near(mse_pred[None]).item():.3f}")

# %%
fig, axes = plt.subplots(1, 3, figsize=(11, 3.6), sharex=True, sharey=True)
axes[0].scatter(*data[:500].T, s=4, c="0.3")
axes[0].set_title("demonstrations (two modes)")
axes[1].scatter(*scratch_samples.T, s=4, c="tab:green", label="from scratch")
axes[1].scatter(*flow_samples.T, s=4, c="tab:blue", alpha=0.5, label="package DiT head")
axes[1].set_title("flow matching, K = 4 Euler steps")
axes[1].legend(loc="lower right", fontsize=8)
axes[2].scatter(*data[:500].T, s=4, c="0.8")
axes[2].scatter([mse_pred[0]], [mse_pred[1]], s=120, marker="x", c="tab:red", label="MSE head")
axes[2].set_title("regression (MSE): the mean")
axes[2].legend(loc="lower right", fontsize=8)
for ax in axes:
    ax.set_xlim(-2, 2)
    ax.set_ylim(-0.5, 2.0)
    ax.set_xlabel("action x")
axes[0].set_ylabel("action y")
fig.tight_layout()
save_figure(fig, FIG / "03_flow_vs_mse.png", dpi=120)
print("saved", FIG / "03_flow_vs_mse.png")

# %% [markdown]
# ## 4b. How many Euler steps, and how much training
#
# Look closely at the middle panel: most samples sit on the two modes, but some lie strung along
# the line between them. Two things decide how many: the number K of Euler steps and how well
# the velocity field is learned. One step is the extreme case. At tau = 0 the input is pure
# noise and tells the network nothing about which mode the sample will reach, so the flow loss
# makes v(eps, 0) = E[a] - eps, and a single step from tau = 0 lands every sample on
# eps + (E[a] - eps) = E[a], the mean of the demonstrations: the regression head's answer. More
# steps let the field, re-read along the way, bend each sample towards one mode. Below, the same
# head after the training above and after three times as much, sampled with K = 1, 4 and 16; each
# panel gives the share of samples farther than 0.25 from both modes (3 standard deviations of
# a demonstration cluster) and the time of one chunk on one thread (a chunk costs K network
# evaluations after the cached conditioning). The default run here (Intel Xeon) gave 100%, 10%
# and 3% off both modes at K = 1, 4 and 16, after 1,500 steps and after 4,500 alike. The
# samples between the modes are the price of few steps, not of a short training; TriVLA and
# GR00T N1 take K = 4 because a chunk must come fast, and chapter 05's closed loop tells how much
# a few off-mode actions cost when a chunk is one of many.


# %%
def off_mode_share(samples: torch.Tensor) -> float:
    return (near(samples) > 0.25).float().mean().item()


def chunk_ms(model, steps: int, repeats: int = 20) -> float:
    c1 = torch.zeros(1, 1, model.cfg.cond_dim)
    with torch.no_grad():
        model.sample(None, c1, embodiment="toy2d", steps=steps)  # warm-up
        t = time.perf_counter()
        for _ in range(repeats):
            model.sample(None, c1, embodiment="toy2d", steps=steps)
    return (time.perf_counter() - t) / repeats * 1e3


longer_head = copy.deepcopy(flow_head)
opt_l = torch.optim.Adam(longer_head.parameters(), lr=1e-3)
t0 = time.time()
for _ in range(2 * TOY_STEPS):  # 3 x TOY_STEPS in all
    a = demos(256, g)[:, None]
    loss = longer_head.loss(a, None, torch.zeros(256, 1, longer_head.cfg.cond_dim), embodiment="toy2d", generator=g)
    opt_l.zero_grad()
    loss.backward()
    opt_l.step()
print(f"trained {2 * TOY_STEPS} more steps in {time.time() - t0:.1f} s")
STEPS_K = (1, 4, 16)
grid = {}
for name, model in ((f"{TOY_STEPS} steps", flow_head), (f"{3 * TOY_STEPS} steps", longer_head)):
    for k in STEPS_K:
        with torch.no_grad():
            smp = model.sample(None, c, embodiment="toy2d", steps=k, generator=torch.Generator().manual_seed(1))[:, 0]
        grid[name, k] = (smp, off_mode_share(smp), chunk_ms(model, k))
        print(f"trained {name:>11}, K = {k:2d}: {grid[name, k][1]:.0%} of samples off both modes, "
              f"{grid[name, k][2]:.2f} ms per chunk")  # fmt: skip

# %%
fig, axes = plt.subplots(2, len(STEPS_K), figsize=(11, 6.4), sharex=True, sharey=True)
for row, name in enumerate(dict.fromkeys(n for n, _ in grid)):
    for col, k in enumerate(STEPS_K):
        smp, share, ms = grid[name, k]
        ax = axes[row, col]
        ax.scatter(*data[:500].T, s=4, c="0.85")
        ax.scatter(*smp.T, s=4, c="tab:blue")
        ax.set_title(f"K = {k}, trained {name}\n{share:.0%} off both modes, {ms:.1f} ms per chunk", fontsize=9)
        ax.set_xlim(-2, 2)
        ax.set_ylim(-0.5, 2.0)
    axes[row, 0].set_ylabel("action y")
for ax in axes[-1]:
    ax.set_xlabel("action x")
fig.suptitle("flow samples (blue) over the demonstrations (grey): Euler steps K and training length")
fig.tight_layout()
save_figure(fig, FIG / "03_steps_and_training.png", dpi=110)
print("saved", FIG / "03_steps_and_training.png")

# %% [markdown]
# ## 5. Real action chunks
#
# The policy's head does the same on chunks of H = 10 MetaWorld actions (4 numbers each,
# min-max normalised to [-1, 1]), conditioned on the views, the instruction and the state. The
# policy that ships with the repository, `checkpoints/policy_only_mt10` (the "policy only" row:
# cpu preset, 2,400 steps on MT10 with 30 demonstrations per task, 31 minutes of training;
# hashes checked on load), has never seen the four fresh demonstrations made here. For one of
# their windows it samples twelve chunks, each from its own flow noise.

# %%
DATA = chapter_dataset("reach,drawer-open", 2, OUT)  # 2 fresh demonstrations per task (about 30 s)
RUN = ck.default_dir() / "policy_only_mt10"
if os.environ.get("TRIVLA_RETRAIN") == "1":  # train one here instead (see the header)
    RUN = OUT / "ch03_policy"
    train(DATA, RUN, TrainConfig.preset("cpu", steps=400, log_every=20), quiet=True)
policy = policy_from_checkpoint(RUN)
print(f"policy from {RUN}: {sum(p.numel() for p in policy.parameters()) / 1e6:.2f}M parameters")

# %%
windows = DemoWindows(DATA, WindowConfig(with_video=False, normalize=False))
item = windows[len(windows) // 3]
obs = {v: item[v].numpy().transpose(1, 2, 0).copy() for v in ("static", "wrist")}  # uint8 (H, W, 3)
obs["state"] = item["state"].numpy().astype(np.float32)
demo = item["actions"].numpy()  # (H, 4), raw (the policy normalises inside)
chunks = []
for seed in range(12):
    policy.reset(seed=seed)  # the seed of the flow noise
    chunks.append(policy.predict_action_chunk(obs, item["instruction"]))
chunks = np.stack(chunks)  # (12, H, 4)
print(f"task {item['task']!r}, t = {item['t']}: {chunks.shape[0]} sampled chunks {chunks.shape[1:]}")
print("mean |sample - demo| per action dimension:", np.abs(chunks - demo).mean((0, 1)).round(3))

# %%
fig, axes = plt.subplots(1, 4, figsize=(12, 3), sharey=True)
for d, name in enumerate(("dx", "dy", "dz", "grip")):
    for c in chunks:
        axes[d].plot(c[:, d], c="tab:blue", alpha=0.35)
    axes[d].plot(demo[:, d], c="k", lw=2, label="demonstration")
    axes[d].set_title(name)
    axes[d].set_xlabel("chunk step")
axes[0].legend(fontsize=8)
axes[0].set_ylabel("action")
fig.suptitle(f"{item['task']}: 12 sampled chunks (blue, {RUN.name}) vs the demonstrated chunk (black)")
fig.tight_layout()
save_figure(fig, FIG / "03_chunks.png", dpi=120)
print("saved", FIG / "03_chunks.png")

# %% [markdown]
# ## Summary
#
# - Flow matching regresses a velocity field onto the straight path from noise to data; with
#   tau = 1 as data (GR00T's convention, fixed once in `trivla_min.system1.flow`) the target is a - eps
#   and K Euler steps from tau = 0 sample an action chunk.
# - The package's flow functions and DiT head reproduce the from-scratch code exactly; the head
#   caches the conditioning's keys/values and the time modulations across its K steps.
# - A regression head answers a bimodal demonstration set with the mean, an action nobody
#   demonstrated; a flow head samples one of the modes. With one Euler step it too returns the
#   mean; a few steps put most samples on a mode, and the rest move there with more steps, at
#   K network evaluations per chunk.
# - On real MetaWorld chunks the same head, conditioned on images, instruction and state,
#   samples chunks around the demonstrated one; how well that does in closed loop is
#   `trivla-min eval` (docs/POLICY.md).
#
# ## Exercises
#
# 1. Section 4b shows K = 1 landing on the mean. Why is one Euler step on a *learned* field not
#    the same as one step on the straight path of a single (eps, a) pair, which reaches a exactly?
#    Check the claim v(eps, 0) = E[a] - eps numerically on `flow_head`.
# 2. Flip the convention (tau = 1 as noise): which three lines of section 2 change? Check your
#    version against `flow` with the substitution tau -> 1 - tau, v -> -v.
# 3. Make the toy's modes unequal (80% left). Does the flow head keep the ratio? The MSE head?
#
# ```python
# # YOUR CODE HERE: sample 1000 points from flow_head and print the fraction on the left
# ```
