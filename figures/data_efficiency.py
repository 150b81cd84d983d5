"""The data-efficiency rows of the paper's Table 4 on MT10: success with all demonstrations and
with 10% of them, per variant, and at 10% with each row at its own training budget (the one
``trivla-min sweep`` chose on validation scenes), from evaluation records in ``results/`` alone.

    python figures/data_efficiency.py [--results results] [--out figures/out/data_efficiency]

The paper's claim (TriVLA, Sec. 4): with System 2 and 3 the policy keeps much of its success
when the demonstrations are cut to 10%. Each cell of the figure is one or more evaluation records
(one per training seed) of the held-out scene protocol (25 distinct scenes per task, docs/EVALUATION.md);
success and its 95% interval are bootstrapped over scenes and seeds
(trivla_min.experiments.stats). ``ROWS`` below names the records: a record does not say which
fraction of the data its policy saw, so the table of record names is written here, beside the
figure, and each record's own command says the rest. Missing records are left out and listed.
Writes OUT.png and OUT.md (success, retention = success at 10% / success at 100%, seeds).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from figures.style import COLORS, VARIANTS
from trivla_min.core.utils import atomic_write_bytes, save_figure
from trivla_min.experiments import stats

ROOT = Path(__file__).resolve().parent.parent
LABELS = {"policy_only": "policy only (S1)", "s3": "S1 + S3", "s2s3": "S1 + S2 + S3", "full": "full system (no CNN)"}
GROUPS = {
    "100%": "100% (30 demos / task)",
    "10%": "10% (3 demos / task)",
    "10% chosen": "10%, each row's budget\nchosen on validation",
}
SEEDS = (0, 1, 2)
# (variant, group) -> evaluation records, one per training seed; all on data/mt10_30n, lr 5e-4,
# System 2/3 the shipped corpus-pretrained ones; 2400 steps except in "10% chosen", where each row
# has the budget its sweep chose (results/sweep_f10_*_val.json: policy only 1200, s2s3 4800;
# + System 3 and the full system 2400, so their cells are their 10% cells); records not made yet
# are reported as not run
ROWS = {
    # seed 0 of policy only and the full system at 100% are the shipped checkpoints' evaluations
    ("policy_only", "100%"): ["eval25_policy_only_mt10", *(f"eval25_policy_only_mt10_s{k}" for k in SEEDS[1:])],
    ("s3", "100%"): [f"eval25_s3_mt10_s{k}" for k in SEEDS],
    ("s2s3", "100%"): [f"eval25_s2s3_mt10_s{k}" for k in SEEDS],
    ("full", "100%"): ["eval25_policy_full_mt10", *(f"eval25_full_mt10_s{k}" for k in SEEDS[1:])],
    ("policy_only", "10%"): [f"eval25_f10_policy_only_mt10_s{k}" for k in SEEDS],
    ("s3", "10%"): [f"eval25_f10_s3_mt10_s{k}" for k in SEEDS],
    ("s2s3", "10%"): [f"eval25_f10_s2s3_mt10_s{k}" for k in SEEDS],
    ("full", "10%"): [f"eval25_f10_full_mt10_s{k}" for k in SEEDS],
    ("policy_only", "10% chosen"): [f"eval25_f10_s1200_policy_only_mt10_s{k}" for k in SEEDS],
    ("s3", "10% chosen"): [f"eval25_f10_s3_mt10_s{k}" for k in SEEDS],
    ("s2s3", "10% chosen"): [f"eval25_f10_s4800_s2s3_mt10_s{k}" for k in SEEDS],
    ("full", "10% chosen"): [f"eval25_f10_full_mt10_s{k}" for k in SEEDS],
}


def cells(results: Path) -> tuple[dict, list[str]]:
    """(variant, fraction) -> success dict of stats.success, and the record names not found."""
    out, missing = {}, []
    for key, names in ROWS.items():
        found = [results / f"{n}.json" for n in names if (results / f"{n}.json").is_file()]
        missing += [n for n in names if not (results / f"{n}.json").is_file()]
        if found:
            out[key] = stats.success([stats.load_run(f) for f in found], n_boot=2000) | {"records": len(found)}
    return out, missing


def table(c: dict) -> str:
    head = [g.replace("\n", " ") for g in GROUPS.values()]
    lines = ["| variant | " + " | ".join(head) + " | retention (10% / 100%) |", "|---" * (len(GROUPS) + 2) + "|"]
    for v, label in LABELS.items():
        row = [label]
        for g in GROUPS:
            s = c.get((v, g))
            lo, hi = s["ci95"] if s else (0, 0)
            row.append(f"{s['success']:.3f} ({lo:.2f}-{hi:.2f}), {s['records']} seed(s)" if s else "not run")
        full, tenth = c.get((v, "100%")), c.get((v, "10%"))
        row.append(f"{tenth['success'] / full['success']:.2f}" if full and tenth and full["success"] else "-")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def draw(c: dict, out: Path) -> Path:
    fig, ax = plt.subplots(figsize=(7.6, 3.8))
    fr = list(GROUPS)
    x = np.arange(len(fr))
    w = 0.8 / len(LABELS)
    for i, v in enumerate(LABELS):
        vals = [c[(v, f)]["success"] if (v, f) in c else np.nan for f in fr]
        lo = [c[(v, f)]["success"] - c[(v, f)]["ci95"][0] if (v, f) in c else 0 for f in fr]
        hi = [c[(v, f)]["ci95"][1] - c[(v, f)]["success"] if (v, f) in c else 0 for f in fr]
        xs = x + (i - (len(LABELS) - 1) / 2) * w
        ax.bar(xs, vals, w, label=VARIANTS[v], color=COLORS[v], yerr=[lo, hi], capsize=3)
        for xi, f in zip(xs, fr):
            if (v, f) not in c:
                ax.text(xi, 0.02, "not run", rotation=90, ha="center", va="bottom", fontsize=7, color="0.4")
            else:
                ax.text(xi, 0.01, f"{c[(v, f)]['records']}", ha="center", va="bottom", fontsize=7, color="white")
    ax.set_xticks(x, [GROUPS[f] for f in fr], fontsize=8)
    ax.set_ylim(0, 1)
    ax.set_ylabel("success, 250 held-out scenes (95% CI)")
    ax.set_title("MT10: success with all and with 10% of the demonstrations (number in a bar: seeds)", fontsize=10)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    return save_figure(fig, out, dpi=120)


def main(argv: list[str] | None = None) -> int:
    import matplotlib

    matplotlib.use("Agg")
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--results", type=Path, default=ROOT / "results")
    p.add_argument("--out", type=Path, default=ROOT / "figures" / "out" / "data_efficiency")
    args = p.parse_args(argv)
    c, missing = cells(args.results)
    if not c:
        print(f"error: none of the data-efficiency records is in {args.results}", file=sys.stderr)
        return 1
    png = draw(c, args.out.with_suffix(".png"))
    atomic_write_bytes(args.out.with_suffix(".md"), table(c).encode())
    note = f"; not run yet: {', '.join(missing)}" if missing else ""
    print(f"wrote {png} and {args.out.with_suffix('.md')}{note}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
