"""Success per task (with 95% Wilson intervals) of one or more `trivla-min eval` runs.

    python figures/policy_eval.py runs/policy_only_mt10_30n/eval_mt10_s0/results.json [more.json ...] \
        --labels "n_action_steps 8" ... --out figures/out/policy_eval_mt10.png

Reads only the results.json files that `trivla-min eval` wrote; the dashed line is the paper's
MetaWorld mean (0.714 as printed in TriVLA's Table 3;
its groups weighted by task count give 0.720: trivla_min.experiments.paper).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from trivla_min.experiments.paper import METAWORLD_MEAN as PAPER_MEAN  # noqa: E402


def plot_results(results: list[str | Path], out: str | Path, labels: list[str] | None = None) -> Path:
    """Success per task (Wilson CIs) of several ``trivla-min eval`` results.json files side by side,
    the paper's MetaWorld mean dashed; writes PNG and PDF, returns the PNG's path."""
    results, out = [Path(r) for r in results], Path(out)
    runs = [json.loads(r.read_text()) for r in results]
    labels = list(labels) if labels else [r.parent.name for r in results]
    if len(labels) != len(runs):
        raise ValueError(f"{len(runs)} result files but {len(labels)} labels")
    tasks = list(runs[0]["per_task"])
    x = np.arange(len(tasks) + 1)
    w = 0.8 / len(runs)
    fig, ax = plt.subplots(figsize=(max(6, 0.7 * len(tasks) + 2), 3.6))
    for i, (run, label) in enumerate(zip(runs, labels)):
        rates = [run["per_task"][t]["success_rate"] for t in tasks] + [run["overall"]["mean_over_tasks"]]
        cis = [run["per_task"][t]["ci95"] for t in tasks] + [run["overall"]["ci95"]]
        err = np.array([[r - lo, hi - r] for r, (lo, hi) in zip(rates, cis)]).T
        ax.bar(x + (i - (len(runs) - 1) / 2) * w, rates, w, yerr=err, capsize=2, label=label)
    ax.axhline(PAPER_MEAN, ls="--", c="k", lw=1, label=f"paper, MetaWorld mean ({PAPER_MEAN})")
    ax.set_xticks(x, tasks + ["mean"], rotation=35, ha="right")
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (95% Wilson CI)")
    n = runs[0]["overall"]["episodes"] // max(1, len(tasks))
    ax.set_title(f"closed loop on held-out variations, {n} episodes per task")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    fig.savefig(out.with_suffix(".pdf"))
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("results", nargs="+", type=Path)
    p.add_argument("--labels", nargs="*")
    p.add_argument("--out", type=Path, default=Path("figures/out/policy_eval.png"))
    args = p.parse_args(argv)
    try:
        print("saved", plot_results(args.results, args.out, args.labels))
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
