"""The paper's Table 4 (sub-system ablation) on MetaWorld, from logged `trivla-min ablation` runs.

    python figures/table4_ablation.py runs/ablation_mt10_30n runs/ablation_mt10_30n_f10 \
        [--out figures/out/table4]

Reads only what the ablation wrote (ablation.json, each variant's eval results.json,
latency.json and model.json) and writes OUT.md (the table: ours for every directory, then the
paper's rows) and OUT.png: success per variant with 95% bootstrap intervals over training seeds and scenes
(trivla_min.experiments.stats), one group of bars per
directory (e.g. all demonstrations and 10% of them), and the one-thread latency per chunk split
into its parts. Nothing is trained or evaluated here.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from trivla_min.core.utils import atomic_write_bytes  # noqa: E402
from trivla_min.experiments.ablation import ROWS, table  # noqa: E402

LABELS = {"policy_only": "S1 only", "s3": "S1 + S3", "s2s3": "S1 + S2 + S3", "full": "full (no CNN)"}
LABELS = [LABELS[v] for v in ROWS]
PART_ORDER = ["image_encoder", "instruction", "state_encoder", "system3", "video_former", "system2", "head"]


def draw(js: dict, out: Path) -> Path:
    blocks = [b for b in js["blocks"] if b["rows"]]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.6), gridspec_kw={"width_ratios": [1.2, 1]})
    w = 0.8 / max(1, len(blocks))
    x = np.arange(len(ROWS))
    for i, b in enumerate(blocks):
        r = {row["variant"]: row for row in b["rows"]}
        rates = [r[v]["success"] if v in r else np.nan for v in ROWS]
        err = np.array([[r[v]["success"] - r[v]["ci95"][0], r[v]["ci95"][1] - r[v]["success"]] if v in r else [0, 0]
                        for v in ROWS]).T  # fmt: skip
        n = min(b["rows"][0]["scenes_per_task"].values())
        seeds = max(len(row["seeds"]) for row in b["rows"])
        a1.bar(x + (i - (len(blocks) - 1) / 2) * w, rates, w, yerr=err, capsize=3,
               label=f"{b['spec']['data_label']} ({n} scenes/task, {seeds} seed(s))")  # fmt: skip
    a1.set_xticks(x, LABELS, fontsize=8)
    a1.set_ylim(0, 1.05), a1.set_ylabel("success, held-out scenes (95% CI)")
    a1.legend(fontsize=8, loc="upper left")
    a1.set_title("closed-loop success", fontsize=10)
    rows = {row["variant"]: row for row in blocks[0]["rows"]} if blocks else {}
    bottom = np.zeros(len(ROWS))
    for part in PART_ORDER:
        vals = np.array([rows[v]["parts_p50_ms"].get(part, 0.0) if v in rows else 0.0 for v in ROWS])
        if vals.any():
            a2.bar(x, vals, 0.6, bottom=bottom, label=part)
            bottom += vals
    for xi, v in zip(x, ROWS):
        if v in rows:
            a2.text(xi, bottom[xi] + 1, f"chunk {rows[v]['latency_p50_ms']:.0f} ms", ha="center", fontsize=8)
    a2.axhline(28, ls="--", c="k", lw=1, label="28 ms target (full system)")
    a2.set_xticks(x, LABELS, fontsize=8)
    a2.set_ylabel("ms per chunk, p50, one thread")
    a2.set_title("latency per chunk and its parts", fontsize=10)
    a2.set_ylim(0, max(40.0, 1.15 * float(bottom.max())))
    a2.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("dirs", nargs="+", type=Path, help="trivla-min ablation --out directories")
    p.add_argument("--out", type=Path, default=Path("figures/out/table4"), help="OUT.md and OUT.png")
    args = p.parse_args(argv)
    for d in args.dirs:
        if not (d / "ablation.json").is_file():
            raise SystemExit(f"{d}: no ablation.json (run trivla-min ablation --out {d} first)")
    md, js = table(args.dirs)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(args.out.with_suffix(".md"), md.encode())
    print(md)
    print("saved", args.out.with_suffix(".md"), draw(js, args.out.with_suffix(".png")))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
