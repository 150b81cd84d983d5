"""MT10 per task: the four rows of Table 4, with all demonstrations and with 10% of them.

    python figures/eval_mt10.py [--results results] [--out figures/out/eval_mt10]

One panel per data fraction; per task one bar per variant (policy only, + System 3, + System 2
and 3, the full system): the mean over its training seeds of the success on that task's 25
held-out scenes, each dot one seed; the last group is the mean over tasks with its 95% interval
over seeds and scenes (trivla_min.experiments.stats). The records of each bar are those of
``figures/data_efficiency.ROWS`` (the cells of Table 4), not every MT10 record in ``results/``:
the other records (earlier protocols, other budgets, held-out instructions) answer other
questions and have their own tables. Writes OUT.png and OUT.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from figures import data_efficiency as de  # noqa: E402
from figures.style import COLORS, VARIANTS  # noqa: E402
from trivla_min.core.utils import atomic_write_bytes, save_figure  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
FRACTIONS = {"100%": "all demonstrations (30 / task)", "10%": "10% of the demonstrations (3 / task)"}


def inputs(results: Path) -> list[Path]:
    names = [n for f in FRACTIONS for v in VARIANTS for n in de.ROWS[(v, f)]]
    return [results / f"{n}.json" for n in names if (results / f"{n}.json").is_file()]


def data(results: Path) -> dict:
    """(variant, fraction) -> tasks, per-task success pooled and per seed, the mean with its interval."""
    from trivla_min.experiments import stats

    cells, missing, tasks = {}, [], None
    for f in FRACTIONS:
        for v in VARIANTS:
            names = de.ROWS[(v, f)]
            found = [results / f"{n}.json" for n in names if (results / f"{n}.json").is_file()]
            missing += [n for n in names if not (results / f"{n}.json").is_file()]
            if not found:
                continue
            if tasks is None:
                from trivla_min.core.record import read_record

                tasks = read_record(found[0], "eval")["figures"]["meta"]["tasks"]
            runs = [stats.load_run(p) for p in found]
            s = stats.success(runs, n_boot=2000)
            seeds = [{t: float(np.mean(list(r["scenes"][t].values()))) for t in tasks} for r in runs]
            cells[(v, f)] = s | {"per_task_seeds": seeds}
    return {"tasks": tasks or [], "cells": cells, "missing": missing}


def table(d: dict) -> str:
    cols = [(v, f) for f in FRACTIONS for v in VARIANTS]
    head = " | ".join(f"{VARIANTS[v]}, {f}" for v, f in cols)
    lines = [f"| task | {head} |", "|---" * (len(cols) + 1) + "|"]
    for t in d["tasks"]:
        cells = [f"{d['cells'][k]['per_task'][t]:.2f}" if k in d["cells"] else "not run" for k in cols]
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
    cells = []
    for k in cols:
        s = d["cells"].get(k)
        cells.append(f"**{s['success']:.3f}** ({s['ci95'][0]:.2f}-{s['ci95'][1]:.2f}), {s['n_seeds']} seed(s)"
                     if s else "not run")  # fmt: skip
    lines.append("| **mean over tasks** (95% CI over seeds and scenes) | " + " | ".join(cells) + " |")
    if d["missing"]:
        lines += ["", "Not run yet: " + ", ".join(d["missing"]) + "."]
    return "\n".join(lines) + "\n"


def draw(d: dict, out: Path) -> Path:
    tasks = d["tasks"]
    fig, axes = plt.subplots(len(FRACTIONS), 1, figsize=(11, 6.4), sharex=True)
    x = np.arange(len(tasks) + 1)
    w = 0.8 / len(VARIANTS)
    for ax, (f, title) in zip(axes, FRACTIONS.items()):
        for i, v in enumerate(VARIANTS):
            c = d["cells"].get((v, f))
            if c is None:
                continue
            xs = x + (i - (len(VARIANTS) - 1) / 2) * w
            vals = [c["per_task"][t] for t in tasks] + [c["success"]]
            seeds = f"{c['n_seeds']} seed{'s' if c['n_seeds'] > 1 else ''}"
            ax.bar(xs, vals, w, color=COLORS[v], label=f"{VARIANTS[v]} ({seeds})")
            for seed in c["per_task_seeds"]:
                ax.plot(xs[:-1], [seed[t] for t in tasks], "o", ms=2.2, mfc="white", mec="k", mew=0.5)
            ax.errorbar(xs[-1], c["success"], yerr=[[c["success"] - c["ci95"][0]], [c["ci95"][1] - c["success"]]],
                        fmt="none", ecolor="k", capsize=2)  # fmt: skip
        ax.axvline(len(tasks) - 0.5, c="0.6", lw=0.8)
        ax.set_ylim(0, 1.05)
        ax.set_ylabel("success, 25 scenes / task", fontsize=8)
        ax.set_title(f"MT10, {title}: bars the mean over seeds, dots the seeds", fontsize=9)
        ax.legend(fontsize=7.5, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # outside: no bar hidden
    axes[-1].set_xticks(x, [*tasks, "mean over tasks\n(95% CI)"], rotation=30, ha="right", fontsize=8)
    fig.tight_layout()
    return save_figure(fig, out, dpi=100)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--results", type=Path, default=ROOT / "results")
    p.add_argument("--out", type=Path, default=ROOT / "figures" / "out" / "eval_mt10")
    args = p.parse_args(argv)
    d = data(args.results)
    if not d["cells"]:
        print(f"error: none of Table 4's evaluation records is in {args.results}", file=sys.stderr)
        return 1
    png = draw(d, args.out.with_suffix(".png"))
    atomic_write_bytes(args.out.with_suffix(".md"), table(d).encode())
    print(f"wrote {png} and {args.out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
