"""Figure "vp" of the paper, reproduced: one-step vs full-denoising predictions of System 3.

    python figures/fig_video_one_step.py [--run runs/video_cpu] [--out figures/out/video_one_step.png]

Reads what chapters/02_video_model_one_step_vs_full.py logged in the run directory:
``fig_video_one_step.npz`` (held-out examples: current frame, ground truth, full and one-step
predictions, F_p) and ``fig_video_one_step.json`` (eval, timing and probe results), and draws

    top     per example: s_t, then T future frames in three rows: green = ground truth,
            blue = full N-step prediction, red = decoded one-step prediction; a fourth row shows
            F_p over time (PCA of its channels to RGB, one PCA for the whole figure)
    bottom  future-frame MSE per frame k against copying s_t; time of one step vs full sampling;
            linear-probe R^2 of the hand position k steps ahead from F_p vs the clean latent
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib
import matplotlib.pyplot as plt  # the caller's backend: chapter 02 in an editor keeps its inline one
import numpy as np

COLORS = {"truth": "tab:green", "full": "tab:blue", "one_step": "tab:red", "copy": "0.4", "copy_ae": "0.7"}


def pca_rgb(fp: np.ndarray) -> np.ndarray:
    """F_p (n, T, C, H, W) -> (n, T, H, W, 3) in [0, 1]: first 3 principal components of the channels."""
    n, t, c, h, w = fp.shape
    x = fp.transpose(0, 1, 3, 4, 2).reshape(-1, c)
    x = x - x.mean(0)
    _, _, vt = np.linalg.svd(x, full_matrices=False)
    y = x @ vt[:3].T
    lo, hi = np.percentile(y, 1, axis=0), np.percentile(y, 99, axis=0)
    y = np.clip((y - lo) / np.maximum(hi - lo, 1e-6), 0, 1)
    return y.reshape(n, t, h, w, 3)


def _framed(ax, img, color=None, title=None):
    ax.imshow(img, interpolation="nearest")
    ax.set_xticks([])
    ax.set_yticks([])
    if color:
        for s in ax.spines.values():
            s.set_edgecolor(color)
            s.set_linewidth(2.5)
    if title:
        ax.set_title(title, fontsize=7)


def make_figure(arrays: dict, info: dict, path: str | Path) -> Path:
    n, T = arrays["truth"].shape[:2]
    fig = plt.figure(figsize=(1.25 * (T + 1) * min(n, 3), 1.3 * 4 + 3.4))
    _frame_grid(fig, arrays, info)
    fig.suptitle("System 3 on held-out episodes: one forward pass already sketches the motion "
                 "(red: one step, blue: full denoising, green: truth)", fontsize=9)  # fmt: skip
    bot = fig.add_gridspec(1, 3, left=0.06, right=0.98, top=0.33, bottom=0.07, wspace=0.35)
    _error_panel(fig.add_subplot(bot[0]), info, T)
    _timing_panel(fig.add_subplot(bot[1]), info)
    _probe_panel(fig.add_subplot(bot[2]), info)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _frame_grid(fig, arrays: dict, info: dict) -> None:
    """Top: per window, s_t then T predicted frames in rows truth / full / one step / F_p (PCA)."""
    cur, truth, full, one = arrays["current"], arrays["truth"], arrays["full"], arrays["one_step"]
    pca = pca_rgb(arrays["F_p"])
    n, T = truth.shape[:2]
    top = fig.add_gridspec(4, (T + 1) * n, left=0.02, right=0.98, top=0.93, bottom=0.42, wspace=0.05, hspace=0.08)
    rows = [("truth", truth, "ground truth"), ("full", full, f"full ({info.get('sample_steps', '?')} steps)"),
            ("one_step", one, "one step"), ("F_p", pca, "F_p (PCA)")]  # fmt: skip
    for e in range(n):
        ep, view, t = arrays["windows"][e]
        for r, (key, imgs, label) in enumerate(rows):
            c0 = e * (T + 1)
            ax = fig.add_subplot(top[r, c0])
            if r == 0:
                _framed(ax, cur[e], title=f"s_t (ep {ep}, t={t})")
            else:
                ax.axis("off")
                ax.text(0.95, 0.5, label, ha="right", va="center", fontsize=7, transform=ax.transAxes,
                        color=COLORS.get(key, "k"))  # fmt: skip
            for k in range(T):
                ax = fig.add_subplot(top[r, c0 + 1 + k])
                title = f"t+{info.get('video_stride', 1) * (k + 1)}" if r == 0 else None
                _framed(ax, imgs[e, k], COLORS.get(key), title)


def _error_panel(ax, info: dict, T: int) -> None:
    """Pixel MSE per predicted frame: full, one step and the two copy baselines."""
    ev = info.get("eval", {})
    ks = np.arange(1, T + 1) * info.get("video_stride", 1)
    for key, label in [("full", "full"), ("one_step", "one step"), ("copy", "copy s_t"), ("copy_ae", "copy AE(s_t)")]:
        if f"mse_{key}_per_frame" in ev:
            ax.plot(ks, ev[f"mse_{key}_per_frame"], "o-", color=COLORS[key], label=label, ms=3)
    ax.set_xlabel("steps ahead")
    ax.set_ylabel("pixel MSE (0..255)")
    ax.set_title(f"future-frame error, {ev.get('n_windows', '?')} held-out windows", fontsize=8)
    ax.legend(fontsize=6)


def _timing_panel(ax, info: dict) -> None:
    """p50 time of one step and of full denoising, both views."""
    tm = info.get("timing", {})
    names = [("features_2views", "one step\n2 views"), ("full_2views", "full\n2 views")]
    vals = [tm.get(f"{k}_p50_ms", np.nan) for k, _ in names]
    ax.bar([lbl for _, lbl in names], vals, color=[COLORS["one_step"], COLORS["full"]])
    ax.set_yscale("log")
    ax.set_ylabel(f"p50 ms, {tm.get('threads', '?')} thread(s)")
    ratio = tm.get("ratio_2views", float("nan"))
    ax.set_title(f"time per control step: full / one step = {ratio:.0f}x", fontsize=8)


def _probe_panel(ax, info: dict) -> None:
    """Held-out R^2 of the hand-displacement probes on the clean latent, F_p and both."""
    pr = info.get("probe", {}).get("results", [])
    sets = [("clean_latent", "clean latent z(s_t)", "0.6"), ("one_step", "one-step F_p", COLORS["one_step"]),
            ("both", "both", "tab:purple")]  # fmt: skip
    kk = sorted({r["k"] for r in pr})
    for i, (name, label, color) in enumerate(sets):
        v = [next((r["r2"] for r in pr if r["features"] == name and r["k"] == k and r["target"] == "displacement"),
                  np.nan) for k in kk]  # fmt: skip
        ax.bar(np.arange(len(kk)) + (i - 1) * 0.27, v, 0.27, color=color, label=label)
    ax.set_xticks(np.arange(len(kk)), [f"k={k}" for k in kk])
    ax.set_ylabel("held-out R^2")
    ax.set_title("probe: hand displacement p_{t+k} - p_t", fontsize=8)
    ax.set_ylim(min(0.0, np.nanmin([r["r2"] for r in pr] or [0])), 1.25)
    ax.legend(fontsize=6, loc="upper left", ncol=3)


def load_logged(run: str | Path) -> tuple[dict, dict]:
    run = Path(run)
    npz = np.load(run / "fig_video_one_step.npz", allow_pickle=False)
    arrays = {k: npz[k] for k in npz.files}
    info = json.loads((run / "fig_video_one_step.json").read_text())
    arrays["windows"] = info["windows"]
    return arrays, info


def figure_from_run(run: str | Path, out: str | Path) -> Path:
    """The figure of a run directory's logged inputs (``log_figure_inputs``); returns its path."""
    if not (Path(run) / "fig_video_one_step.npz").is_file():
        raise FileNotFoundError(
            f"{run}/fig_video_one_step.npz missing: run chapters/02_video_model_one_step_vs_full.py"
        )
    arrays, info = load_logged(run)
    return make_figure(arrays, info, out)


def main(argv=None) -> int:
    matplotlib.use("Agg")  # a script: files only
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", default="runs/video_cpu")
    p.add_argument("--out", default="figures/out/video_one_step.png")
    a = p.parse_args(argv)
    try:
        print(figure_from_run(a.run, a.out))
    except FileNotFoundError as e:
        print(f"error: {e}")
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
