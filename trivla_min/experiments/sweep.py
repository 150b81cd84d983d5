"""``trivla-min sweep``: the second training budget per row of Table 4, chosen on validation scenes.

    trivla-min sweep --data data/mt10_30n --video checkpoints/system3 --vlm checkpoints/system2 \\
        --out runs/sweep/f10 --fraction 0.1 --budgets 1200,2400,4800 --lr 5e-4 --seeds 1 \\
        --episodes-per-task 10 --variants full --reuse runs/abl/f10 --workers 1

Every row of the ablation is trained at each budget (``--budgets``, optimiser steps; the same data,
learning rate, batch and schedule shape otherwise) and evaluated on **validation scenes**: the
training variations that no demonstration of ``--data`` used (trivla_min.experiments.evaluate
.validation_scenes), never the held-out scenes the table reports. Each budget is an ablation
directory run with ``--scenes validation``:

    OUT/steps<N>/                  a ``trivla-min ablation --steps N --scenes validation`` directory
    OUT/sweep.{md,json}            per row and budget: validation success (95% CI over seeds and
                                   scenes), the paired difference to the reference budget, the choice

The choice rule, fixed before any run: per row, the budget with the highest mean validation
success over its seeds; a tie goes to the reference budget (``--reference``, the table's own), then
to the smaller budget. When a row's choice is not the reference, its held-out row at the chosen
budget is the ablation printed at the end; when it is, the table's row already is that row. The
paired difference says whether the choice is within noise (about 10 scenes per task here).

``--reuse DIR``: a finished ablation directory trained with the same settings at one of the
budgets (held-out evaluation, e.g. the table's own ``runs/abl/f10``): its trained policies are
linked, not retrained, and their validation evaluations are written beside the held-out ones
(``eval_*_val``). ``trivla-min train-policy`` refuses a linked run whose config differs, so a
wrong link can never be overwritten. Everything is resumable: rerun the same command. The
other way round, ``trivla-min ablation --reuse OUT/steps<N>`` evaluates the sweep's policies of
the chosen budget on the held-out scenes without training them again.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from trivla_min.core.utils import atomic_write_bytes, atomic_write_json, read_json
from trivla_min.experiments import ablation, stats


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="trivla-min sweep", description=__doc__.split("\n\n")[0])
    ablation.add_arguments(
        p, "sweep directory (created or completed)", 10, "validation scenes per task (up to what exists)"
    )
    p.add_argument("--budgets", default="1200,2400,4800", help="comma-separated training budgets (steps)")
    p.add_argument("--reference", type=int, default=2400, help="the table's own budget (one of --budgets)")
    args = p.parse_args(argv)

    def work(command: str):
        budgets = ablation.int_list(args.budgets, "--budgets")
        return run(args.data, args.video, args.vlm, args.out, budgets=budgets, reference=args.reference,
                   command=command, **ablation.common_settings(args))  # fmt: skip

    return ablation.run_main("sweep", "sweep", work, args, argv)


def run(data: Path, video: Path, vlm: Path, out: Path, *, budgets, reference: int = 2400, variants=ablation.ROWS,
        seeds=(0,), command: str = "", **kw) -> tuple[str, dict]:  # fmt: skip
    """Train and evaluate every (row, seed, budget) on validation scenes (reusing what is complete,
    linking the policies of ``kw["reuse"]``'s ablations trained at that budget), then write and
    return the sweep table (Markdown, JSON).
    ``kw``: the other settings of :func:`trivla_min.experiments.ablation.run`. Bad input: ValueError."""
    budgets, variants, seeds, out = list(budgets), list(variants), list(seeds), Path(out)
    if not budgets or len(set(budgets)) != len(budgets) or min(budgets) < 1:
        raise ValueError(f"--budgets must list distinct positive step counts, got {budgets}")
    if reference not in budgets:
        raise ValueError(f"--reference {reference} is not one of --budgets {budgets}")
    for b in sorted(budgets):
        print(f"\n==== budget {b} steps: {', '.join(variants)} on validation scenes", flush=True)
        ablation.run(data, video, vlm, out / f"steps{b}", variants=variants, seeds=seeds, steps=b,
                     scenes="validation", command=command, **kw)  # fmt: skip
    md, js = table(out, sorted(budgets), reference, variants)
    atomic_write_bytes(out / "sweep.md", md.encode())
    atomic_write_json(out / "sweep.json", js)
    return md, js


def _budget_runs(out: Path, b: int, v: str) -> tuple[list[dict], list[int]]:
    """The validation evaluations of row ``v`` at budget ``b`` (one per seed) and their seeds."""
    d = out / f"steps{b}"
    if not (d / "ablation.json").is_file():
        return [], []
    spec = read_json(d / "ablation.json", what="ablation record")
    have = ablation.evaluated(d, spec, v, ablation.spec_seeds(spec), []) if v in spec["variants"] else []
    return [stats.load_run(f) for _, _, f in have], [k for k, _, _ in have]


def choose(means: dict[int, float], reference: int) -> int:
    """The budget with the highest mean; ties to ``reference``, then to the smaller budget."""
    best = max(means.values())
    tied = [b for b, m in means.items() if abs(m - best) < 1e-12]
    return reference if reference in tied else min(tied)


def table(out: Path, budgets: list[int], reference: int, variants) -> tuple[str, dict]:
    """Markdown and JSON of the sweep in ``out``: per row, each budget's validation success, the
    paired difference to ``reference`` and the chosen budget (only rows with every budget run)."""
    rows, missing = [], []
    for v in variants:
        runs = {b: _budget_runs(out, b, v) for b in budgets}
        gaps = [b for b in budgets if not runs[b][0]]
        if gaps:
            missing.append(f"{v} at {', '.join(map(str, gaps))} steps")
            continue
        cells = {b: stats.success(runs[b][0]) | {"seeds": runs[b][1]} for b in budgets}
        for b in budgets:
            if b != reference:
                cells[b]["vs_reference"] = stats.paired_difference(runs[b][0], runs[reference][0])
        pick = choose({b: c["success"] for b, c in cells.items()}, reference)
        rows.append({"variant": v, "budgets": {str(b): c for b, c in cells.items()}, "chosen": pick})
    spec = out / f"steps{reference}" / "ablation.json"
    label = read_json(spec, what="ablation record")["data_label"] if spec.is_file() else out.name
    js = {"label": label, "reference": reference, "budgets": budgets, "rows": rows, "missing": missing}
    return markdown(js), js


def markdown(js: dict) -> str:
    """The sweep table of :func:`table`'s JSON (also what ``python -m figures --docs`` renders from
    a sweep record)."""
    budgets, reference = js["budgets"], js["reference"]
    head = " | ".join(f"{b} steps" + (" (table)" if b == reference else "") for b in budgets)
    lines = [f"| {js.get('label', 'data')}: row | {head} | chosen |", "|---|" + "---|" * (len(budgets) + 1)]
    for r in js["rows"]:
        cells = " | ".join(_cell(r["budgets"][str(b)]) for b in budgets)
        lines.append(f"| {r['variant']} | {cells} | **{r['chosen']}** |")
    for r in js["rows"]:
        if r["chosen"] != reference:
            b = r["chosen"]
            lines.append(f"\n{r['variant']}: {b} steps beat the table's {reference} on validation scenes; "
                         f"its held-out row: `trivla-min ablation` with the same settings, --steps {b} "
                         f"and --reuse OUT/steps{b} (its policies linked, not retrained) in a new --out.")  # fmt: skip
    if js.get("missing"):
        lines.append(f"\nNot run yet: {'; '.join(js['missing'])}.")
    lines.append(f"\nValidation scenes (training variations no demonstration used); success (95% CI over seeds "
                 f"and scenes) [seeds]; A - {reference} steps, paired on the same scenes.")  # fmt: skip
    return "\n".join(lines) + "\n"


def _cell(c: dict) -> str:
    s = f"{c['success']:.3f} ({c['ci95'][0]:.2f}-{c['ci95'][1]:.2f}) [{','.join(map(str, c['seeds']))}]"
    if "vs_reference" in c:
        pd = c["vs_reference"]
        s += f"; {pd['difference']:+.3f} ({pd['ci95'][0]:+.2f} to {pd['ci95'][1]:+.2f})"
    return s


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    sys.exit(main())
