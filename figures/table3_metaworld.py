"""The paper's Table 3 (MetaWorld success by difficulty) beside ours, from evaluation records.

    python figures/table3_metaworld.py [--results results] [--out figures/out/table3]

The paper's rows (RT-1, Diffusion Policy, Susie, GR-1, VPP, TriVLA; trivla_min.experiments.paper)
and VPP's published multi-task numbers are drawn beside every evaluation record in ``results/``
that covers all 50 MetaWorld tasks (``trivla-min eval --suite mt50 --record ...``), with our
easy/middle/hard means and the mean over tasks, each with its 95% interval. Records of fewer tasks
(MT10) are not Table 3 and are left out: the groups' means over 10 tasks are not comparable with
the paper's over 50. With no 50-task record the figure shows the paper's rows and says so.
Writes OUT.png and OUT.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from figures.style import COLORS, VARIANTS, variant_of, words
from trivla_min.core.record import read_record
from trivla_min.core.utils import atomic_write_bytes, save_figure
from trivla_min.experiments.paper import TABLE3, VPP_MULTITASK

ROOT = Path(__file__).resolve().parent.parent
GROUPS = ("easy", "middle", "hard")
N_TASKS = 50


def inputs(results: Path) -> list[Path]:
    """Every evaluation record in ``results`` of all 50 tasks (other kinds and MT10 are skipped)."""
    out = []
    for f in sorted(results.glob("*.json")):
        rec = read_record(f)
        if rec.get("kind") == "eval" and len(rec["figures"]["meta"]["tasks"]) == N_TASKS:
            out.append(f)
    return out


def ours(results: Path) -> dict[str, dict]:
    """name -> {easy, middle, hard, mean: (value, (lo, hi))} of every 50-task evaluation record."""
    out = {}
    for f in inputs(results):
        fig = read_record(f)["figures"]
        row = {g: (fig["per_difficulty"][g]["success_rate"], tuple(fig["per_difficulty"][g]["ci95"])) for g in GROUPS}
        row["mean"] = (fig["overall"]["mean_over_tasks"], tuple(fig["overall"]["ci95"]))
        row["episodes_per_task"] = fig["meta"]["episodes_per_task"]
        row["train_seed"] = fig["meta"].get("train_seed")
        out[f.stem] = row
    return out


def table(mine: dict) -> str:
    lines = ["| method | easy | middle | hard | mean |", "|---|---|---|---|---|"]
    for name, r in TABLE3.items():
        lines.append(f"| {name} (paper) | " + " | ".join(f"{r[g]:.3f}" for g in (*GROUPS, "mean")) + " |")
    vpp = " | ".join(f"{VPP_MULTITASK[g]:.3f}" for g in GROUPS)
    lines.append(f"| VPP multi-task (VPP paper, 50 demos / task) | {vpp} | - |")
    for name, r in mine.items():
        cells = [f"{r[g][0]:.3f} ({r[g][1][0]:.2f}-{r[g][1][1]:.2f})" for g in (*GROUPS, "mean")]
        lines.append(f"| **{name}** (ours, {r['episodes_per_task']} scenes / task) | " + " | ".join(cells) + " |")
    if not mine:
        lines.append(f"| ours | no {N_TASKS}-task evaluation record yet | | | |")
    return "\n".join(lines) + "\n"


def draw(mine: dict, out: Path) -> Path:
    # the paper's other rows in greys, TriVLA's own in brown, ours hatched in their variants' colours
    greys = iter(np.linspace(0.82, 0.45, len(TABLE3)))
    rows = [(f"{n} (paper)", {g: (v[g], None) for g in (*GROUPS, "mean")}, "#8c564b" if n == "TriVLA" else
             str(next(greys))) for n, v in TABLE3.items()]  # fmt: skip
    rows.append(("VPP multi-task (VPP paper)", {g: (VPP_MULTITASK[g], None) for g in GROUPS}, "0.3"))
    order = [*VARIANTS, "lerobot_act", None]  # ours in the paper's order (policy only first)
    for n, r in sorted(mine.items(), key=lambda kv: order.index(variant_of(kv[0]))):
        # ours in words (the variant its record name says), not the file name
        seed = "" if r.get("train_seed") is None else f", seed {r['train_seed']}"
        label = f"{words(n)} (ours, {r['episodes_per_task']} scenes / task{seed})"
        rows.append((label, r, COLORS.get(variant_of(n) or "", "0.6")))
    cols = (*GROUPS, "mean")
    fig, ax = plt.subplots(figsize=(10, 3.6))
    x = np.arange(len(cols))
    w = 0.85 / len(rows)
    for i, (label, r, color) in enumerate(rows):
        vals = [r[c][0] if c in r else np.nan for c in cols]
        err = None
        if all(c in r and r[c][1] for c in cols):
            err = [[r[c][0] - r[c][1][0] for c in cols], [r[c][1][1] - r[c][0] for c in cols]]
        ours = err is not None
        ax.bar(x + (i - (len(rows) - 1) / 2) * w, vals, w, label=label, yerr=err, capsize=2, color=color,
               hatch="//" if ours else None, edgecolor="white" if ours else None)  # fmt: skip
    ax.set_xticks(x, ["easy (28)", "middle (11)", "hard (11)", "mean"])
    ax.set_ylim(0, 1)
    ax.set_ylabel("success")
    title = "MetaWorld, 50 tasks (paper's Table 3)"
    ax.set_title(title + ("" if mine else ": ours not run yet (no 50-task evaluation record)"), fontsize=10)
    ax.legend(fontsize=6.5, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # outside: no bar hidden
    fig.tight_layout()
    return save_figure(fig, out, dpi=120)


def main(argv: list[str] | None = None) -> int:
    import matplotlib

    matplotlib.use("Agg")
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--results", type=Path, default=ROOT / "results")
    p.add_argument("--out", type=Path, default=ROOT / "figures" / "out" / "table3")
    args = p.parse_args(argv)
    mine = ours(args.results)
    png = draw(mine, args.out.with_suffix(".png"))
    atomic_write_bytes(args.out.with_suffix(".md"), table(mine).encode())
    print(f"wrote {png} and {args.out.with_suffix('.md')} ({len(mine)} record(s) of {N_TASKS} tasks)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
