"""System 2 pretraining curves from a run's metrics.jsonl: loss per fact and held-out accuracy per fact.

python figures/system2_pretraining.py [RUN_DIR]      # default runs/vlm_cpu
-> figures/out/system2_pretraining.png
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from trivla_min.core.utils import read_jsonl
from trivla_min.data.captions import CLAUSE_FACTS


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    run = Path(argv[0] if argv else "runs/vlm_cpu")
    rows = read_jsonl(run / "metrics.jsonl")
    train = [r for r in rows if "loss_task" in r]
    evals = [r for r in rows if r.get("split") in ("heldout_subset", "heldout")]
    if not train:
        print(f"error: {run}/metrics.jsonl has no per-fact losses (a run of trivla-min train-vlm?)", file=sys.stderr)
        return 2
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    for f in CLAUSE_FACTS:
        a.plot([r["step"] for r in train], [r[f"loss_{f}"] for r in train], label=f)
        line = b.plot([r["step"] for r in evals], [r[f"fact_{f}"] for r in evals], marker="o", label=f)[0]
        b.axhline(evals[-1][f"chance_{f}"], color=line.get_color(), ls="--", lw=0.7)
    b.plot([r["step"] for r in evals], [r["top1"] for r in evals], marker="s", color="k", label="all five (top-1)")
    a.set(xlabel="step", ylabel="sigmoid loss", title="training loss per fact")
    b.set(xlabel="step", ylabel="accuracy", title="held-out episodes (dashed: chance)", ylim=(0, 1.02))
    a.legend(fontsize=8)
    b.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    out = Path("figures/out")
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / "system2_pretraining.png", dpi=110)
    print("wrote", out / "system2_pretraining.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
