# %% [markdown]
# # Chapter 00: the simulator, the two cameras and the demonstrations
#
# **What this reproduces from the paper.** Nothing yet: this chapter builds the ground every
# later chapter stands on. TriVLA (like VPP and GR00T N1) sees the world through a *static*
# third-person camera and a *wrist* camera, knows its own proprioceptive state, and learns from
# demonstrations. The paper's MetaWorld results (its Table 3) come from exactly such data.
#
# **Goals.**
# 1. Open a MetaWorld task through `trivla_min.sim.env` and see what a policy may observe (two
#    images, four numbers of robot state, the instruction) and what it may not (object poses).
# 2. See why the corner cameras need a 180-degree turn, and how fast our renderer is.
# 3. Run a scripted expert and record a small demonstration dataset, then inspect it.
# 4. Draw one training window the way the models of chapters 01-04 will receive it.
#
# **Prerequisites.** `pip install -e .` (see the README); no GPU.
#
# **Runtime on a 2-core CPU.** Default: about 1.5 minutes (77 s of CPU; 89 s of wall time beside
# other jobs at a load average of 6; measured from an empty `TRIVLA_OUT`, one torch thread, AMD
# EPYC, 2026-12-20, `results/chapter_runtimes_amd.json`). Quick mode (`TRIVLA_QUICK=1`, what CI
# runs, 19 s of CPU) is a smoke test with a smaller dataset.
#
# **What you should see.** Seven camera images, an expert picking and placing a puck in about
# 60 steps,
# a contact sheet of the dataset, and a window with its 10-step action chunk.

# %%
import time

import matplotlib.pyplot as plt
import numpy as np

from trivla_min.core.utils import chapter_setup, exercise_solution, save_figure, show_image
from trivla_min.data import dataset as ds
from trivla_min.sim.embodiment import CAMERAS, ROTATED_CAMERAS
from trivla_min.sim.env import MetaWorldEnv

QUICK, OUT, FIG = chapter_setup()  # TRIVLA_QUICK, TRIVLA_OUT, seeds, 1 torch thread, MUJOCO_GL=egl, Agg outside IPython

# %% [markdown]
# ## 1. One task, one observation
#
# `MetaWorldEnv` wraps one of MetaWorld's 50 tasks. `reset` takes a *variation* (MetaWorld has
# 50 placements of objects and goals per task; 0-39 are for training, 40-49 held out for
# evaluation) and the instruction, which the caller chooses so that evaluations can rephrase it.

# %%
env = MetaWorldEnv("drawer-open", image_size=64)
obs, info = env.reset(variation=3, instruction="pull the drawer open")
for k, v in obs.items():
    print(f"{k:<12}", (v.dtype, v.shape) if hasattr(v, "shape") else repr(v))

# %% [markdown]
# Four numbers of state: the hand position in metres and how open the gripper is. MetaWorld's own
# observation has 39 numbers; the other 35 are object poses and the goal. A real robot does not
# know where the drawer handle is, so a policy here must not either: those numbers are behind
# `env.privileged()`, which only the scripted expert, captions and probes may use.

# %%
priv = env.privileged()
print("robot state q_t      ", obs["state"].round(3))
print("privileged object pos", priv["object_pos"].round(3), "(never a policy input)")
print("privileged goal pos  ", priv["goal_pos"].round(3), "(never a policy input)")

# %% [markdown]
# ## 2. The cameras
#
# MetaWorld defines seven cameras. Rendered as they are defined, the corner cameras come out
# upside down; `render_view` turns them by 180 degrees. **Question:** how can a test know the
# turn is right, without a human looking? **Answer:** project the gripper's 3-D position with a
# pinhole model of the camera and check that the gripper is drawn at that pixel
# (`tests/test_env.py::test_static_camera_is_upright`).

# %%
fig, axes = plt.subplots(2, len(CAMERAS), figsize=(2.0 * len(CAMERAS), 4.3))
for j, cam in enumerate(CAMERAS):
    upright = env.render_view(cam)
    raw = upright[::-1, ::-1] if cam in ROTATED_CAMERAS else upright
    axes[0, j].imshow(raw)
    axes[1, j].imshow(upright)
    axes[0, j].set_title(cam, fontsize=8)
for ax in axes.flat:
    ax.set_xticks([]), ax.set_yticks([])
axes[0, 0].set_ylabel("as defined", fontsize=8)
axes[1, 0].set_ylabel("as we render", fontsize=8)
fig.suptitle("MetaWorld cameras at 64 px: we use corner3 (static) and gripperPOV (wrist)", fontsize=9)
fig.tight_layout()
save_figure(fig, FIG / "00_cameras.png", dpi=110)
print("wrote", FIG / "00_cameras.png")

# %% [markdown]
# Rendering is the hidden cost of every image-based policy. With MuJoCo's defaults (shadows,
# 4x multisampling, reflections) a 64-pixel MetaWorld frame takes about 100 ms on this CPU; with
# those off, a few milliseconds. `python -m trivla_min.bench render` compares both paths.

# %%
t0 = time.perf_counter()
for _ in range(20):
    env.render_view("corner3"), env.render_view("gripperPOV")
print(f"two 64x64 views: {(time.perf_counter() - t0) / 20 * 1e3:.1f} ms per step (this machine, now)")

# %% [markdown]
# ## 3. A scripted expert
#
# Every MetaWorld task ships a hand-written expert that reads the privileged state. It is our
# demonstrator. Here it picks up a puck and places it at the goal; we keep the frames, the hand
# path and the gripper.

# %%
env.close()
env = MetaWorldEnv("pick-place", image_size=64)
obs, _ = env.reset(variation=3)
frames, states, actions = [obs["static"]], [obs["state"]], []
for t in range(200):  # noqa: B007 - t is read after the loop
    a = env.expert_action()
    obs, reward, success, truncated, info = env.step(a)
    frames.append(obs["static"])
    states.append(obs["state"])
    actions.append(a)
    if success:
        break
states, actions = np.array(states), np.array(actions)
print(f"success after {t + 1} steps; actions in [{actions.min():.2f}, {actions.max():.2f}]")

# %%
fig = plt.figure(figsize=(10, 3.6))
idx = np.linspace(0, len(frames) - 1, 5).round().astype(int)
for j, i in enumerate(idx):
    ax = fig.add_subplot(2, 5, j + 1)
    ax.imshow(frames[i])
    ax.set_title(f"step {i}", fontsize=8)
    ax.axis("off")
ax = fig.add_subplot(2, 2, 3)
for d, name in enumerate("xyz"):
    ax.plot(states[:, d], label=f"hand {name}")
ax.set_xlabel("step"), ax.set_ylabel("m"), ax.legend(fontsize=7)
ax = fig.add_subplot(2, 2, 4)
ax.plot(states[:, 3], label="gripper opening (state)")
ax.plot(actions[:, 3], label="gripper command (action)", alpha=0.7)
ax.set_xlabel("step"), ax.legend(fontsize=7)
fig.suptitle("the pick-place expert: static view, hand path and gripper", fontsize=9)
fig.tight_layout()
save_figure(fig, FIG / "00_expert_episode.png", dpi=110)
env.close()
print("wrote", FIG / "00_expert_episode.png")

# %% [markdown]
# ## 4. A demonstration dataset
#
# `python -m data_tools.make_demos` runs the experts on training variations, keeps successful
# episodes only and writes them as memory-mappable `.npy` arrays, one directory per episode,
# each renamed into place in one atomic step: kill it at any moment and rerun the same command.
# The same function (`generate`) is called here through `chapter_dataset`, the one data helper
# every chapter uses: it makes the dataset under `runs/` on first use and finds it afterwards.

# %%
from data_tools.make_demos import chapter_dataset  # noqa: E402

data_dir = chapter_dataset("reach,drawer-open", 2, OUT) if QUICK else chapter_dataset("mt10", 3, OUT)

# %%
from data_tools.inspect import main as inspect_dataset  # noqa: E402

assert inspect_dataset([str(data_dir)]) == 0

# %% [markdown]
# The contact sheet shows every task's first episode over time, static view beside wrist view.

# %%
from data_tools.contact_sheet import draw  # noqa: E402

print("wrote", show_image(draw(data_dir, FIG / "00_contact_sheet.png", frames=6)))

# %% [markdown]
# ## 5. One training window
#
# Models do not see episodes, they see *windows*: the current views and state, the next T frames
# of each view (what System 3 learns to predict), and the next H = 10 actions (what System 1
# learns to produce). Near the end of an episode the chunk is padded with copies of the last
# action and a mask says which entries are real.

# %%
windows = ds.DemoWindows(data_dir, ds.WindowConfig(chunk=10, video_frames=4, video_stride=2))
ep_len = int(windows.lengths[0])
item = windows[ep_len - 6]  # six steps before the end of the first episode
for k in ("static", "state", "actions", "action_mask", "future_static", "future_mask"):
    print(f"{k:<14}", tuple(item[k].shape), item[k].dtype)
print("instruction   ", repr(item["instruction"]), "| mask", item["action_mask"].int().tolist())

# %%
fig, axes = plt.subplots(1, 6, figsize=(12, 2.4), gridspec_kw={"width_ratios": [1, 1, 1, 1, 1, 2]})
axes[0].imshow(item["static"].permute(1, 2, 0))
axes[0].set_title(f"o_t (t={item['t']})", fontsize=8)
for k in range(4):
    axes[k + 1].imshow(item["future_static"][k].permute(1, 2, 0))
    real = "" if item["future_mask"][k] else " (clamped)"
    axes[k + 1].set_title(f"o_t+{2 * (k + 1)}{real}", fontsize=8)
for ax in axes[:5]:
    ax.axis("off")
acts = item["actions"].numpy()
for d, name in enumerate(["dx", "dy", "dz", "grip"]):
    axes[5].plot(acts[:, d], marker="o", ms=3, label=name)
axes[5].axvspan(item["action_mask"].sum() - 0.5, 9.5, color="grey", alpha=0.2, label="padded")
axes[5].set_title("action chunk a_t..a_t+9 (normalised)", fontsize=8)
axes[5].legend(fontsize=6, ncol=5)
fig.tight_layout()
save_figure(fig, FIG / "00_window.png", dpi=110)
print("wrote", FIG / "00_window.png")

# %% [markdown]
# ## Summary
#
# - A policy here observes two 64-pixel views, four numbers of robot state and an instruction;
#   object and goal poses stay behind `env.privileged()`.
# - The corner cameras are turned upright, and a projection test checks it.
# - Scripted experts give demonstrations; the dataset is crash-safe, memory-mapped and verified
#   by `python -m data_tools.inspect`.
# - A training window bundles o_t, q_t, the next T frames and the next 10 actions with a mask.
#
# ## Exercises
#
# 1. Which MT10 task takes the expert longest? Read it off `inspect`'s table, then explain why.
# 2. Render the `topview` camera at 128 px. Would it make a better static view? What would it
#    hide? (Hint: the arm occludes the table from above.)
# 3. Fill in `gripper_closed_fraction` below: the fraction of steps of the first episode in which
#    the expert commands the gripper closed (action[3] > 0). The cell checks your answer.


# %%
def gripper_closed_fraction(actions: np.ndarray) -> float:
    # YOUR CODE HERE (one line) replaces the next; None skips the check (TRIVLA_SOLUTIONS=1: the solution)
    return exercise_solution("gripper_closed_fraction", actions)


answer = gripper_closed_fraction(windows.data.array(0, "action"))
if answer is not None:
    expected = float((np.asarray(windows.data.array(0, "action"))[:, 3] > 0).mean())
    assert abs(answer - expected) < 1e-9, f"got {answer}, expected {expected}"
    print("correct:", answer)
else:
    print("exercise 3 not attempted")
