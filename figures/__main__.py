"""Every figure and table from logged results: ``python -m figures`` (from the repository root).

    python -m figures                   # results/ -> figures/out/ (tables as .md, figures as .png)
    python -m figures --docs            # also rewrite the generated tables in README.md and docs/
                                        # and redraw the images in docs/img/ whose inputs changed
    python -m figures --check           # exit 1 if a generated table or an image in the docs is stale
    python -m figures --results DIR     # draw from other records (e.g. a fresh run's --record files)

Nothing is trained or evaluated: every number comes from a record in ``results/`` written by the
command that measured it (``--record``, trivla_min.core.record). Figures: Table 4 on MT10
(figures/table4.py), its rows per task (figures/eval_mt10.py), the data-efficiency rows
(figures/data_efficiency.py), Table 3 beside the paper's (figures/table3_metaworld.py), the
architecture figure (every tensor's shape, from the configs: figures/architecture.py), System 3's
probe R^2 of every prior-probe record, the latency per chunk split by system of every bench
record, and Table 4 of every ablation record. The images the docs show are the first five, in
docs/img/ with a hash of their inputs beside them (figures/doc_images.py).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from figures import results_tables as rt  # noqa: E402
from figures.style import WORDS  # noqa: E402
from trivla_min.core.record import read_record  # noqa: E402
from trivla_min.core.utils import atomic_write_bytes  # noqa: E402


def records(results: Path) -> dict[str, dict]:
    out = {}
    for f in sorted(results.glob("*.json")):
        out[f.stem] = read_record(f)
    return out


def fig_probes(names: list[str], recs: dict, out: Path) -> Path:
    sets = list(recs[names[0]]["figures"]["video"])
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.2), sharey=True)
    for ax, target in zip(axes, ("hand", "object")):
        x = np.arange(len(sets))
        series = [(f"{n} F_p", n, "pretrained", "one_step") for n in names]
        series += [(f"{n} clean latent", n, "pretrained", "clean_latent") for n in names[:1]]
        series += [(f"random init F_p ({names[0]})", names[0], "random_init", "one_step")]
        w = 0.8 / len(series)
        for i, (label, n, which, feats) in enumerate(series):
            v = recs[n]["figures"]["video"]
            vals = [rt._video_r2(v[s][which], feats, target, 8) if s in v else np.nan for s in sets]
            ax.bar(x + (i - (len(series) - 1) / 2) * w, vals, w, label=label)
        ax.set_xticks(x, sets, fontsize=8)
        ax.set_title(f"System 3: {target} displacement 8 steps ahead (ridge R^2)", fontsize=9)
        ax.axhline(0, c="k", lw=0.5)
    axes[0].set_ylabel("R^2 on held-out scenes")
    axes[1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def fig_latency(name: str, rec: dict, out: Path) -> Path:
    rows = [r for r in rec["figures"]["results"] if r.get("available") and r["threads"] == 1]
    order = ["image_encoder", "instruction", "state_encoder", "system3", "video_former", "system2", "head"]
    fig, ax = plt.subplots(figsize=(8, 3.6))
    bottom = np.zeros(len(rows))
    x = np.arange(len(rows))
    for part in order:
        vals = np.array([r["parts_p50_ms"].get(part, 0.0) for r in rows])
        if vals.any():
            ax.bar(x, vals, 0.6, bottom=bottom, label=part)
            bottom += vals
    for xi, r in zip(x, rows):
        ax.text(xi, bottom[xi] + 0.5, f"{r['chunk_p50_ms']:.1f} ms", ha="center", fontsize=8)
    ax.axhline(rec["figures"].get("target_ms", 28), ls="--", c="k", lw=1, label="target (full system)")
    names = [WORDS.get(r["variant"], r["variant"]).replace(" and 3", "\nand 3") for r in rows]
    ticks = [n + (", traced" if r.get("traced") else "") for n, r in zip(names, rows)]
    ax.set_xticks(x, ticks, fontsize=7, rotation=30, ha="right")
    ax.set_ylabel("ms per chunk, p50, one thread")
    ax.set_title(f"{name}: {rec['provenance']['machine'].get('cpu', '?')}", fontsize=9)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # outside: no bar hidden
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def paper_tables(results: Path, out: Path) -> list[Path]:
    """Table 3 beside the paper's (every 50-task record; none: the paper's rows) and the
    data-efficiency rows (when their records exist)."""
    from figures import data_efficiency as de
    from figures import table3_metaworld as t3

    mine = t3.ours(results)
    written = [t3.draw(mine, out / "table3.png")]
    atomic_write_bytes(out / "table3.md", t3.table(mine).encode())
    written.append(out / "table3.md")
    cells, _ = de.cells(results)
    if cells:
        written.append(de.draw(cells, out / "data_efficiency.png"))
        atomic_write_bytes(out / "data_efficiency.md", de.table(cells).encode())
        written.append(out / "data_efficiency.md")
    return written


def _mt10_figures(results: Path, out: Path) -> list[Path]:
    """Table 4 and the MT10 per-task figure, each with its Markdown table, where records exist."""
    from figures import eval_mt10, table4

    written = []
    for mod, name, key in ((eval_mt10, "eval_mt10", "cells"), (table4, "table4", "success")):
        d = mod.data(results)
        if d[key]:
            written.append(mod.draw(d, out / f"{name}.png"))
            atomic_write_bytes(out / f"{name}.md", mod.table(d).encode())
            written.append(out / f"{name}.md")
    return written


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m figures", description=__doc__.split("\n\n")[0])
    p.add_argument("--results", type=Path, default=rt.RESULTS, help="folder of result records (default results/)")
    p.add_argument("--out", type=Path, default=rt.ROOT / "figures" / "out")
    p.add_argument("--docs", action="store_true", help="rewrite the generated tables in README.md and docs/")
    p.add_argument("--check", action="store_true", help="exit 1 if a generated table or image in the docs is stale")
    p.add_argument("--redraw", action="store_true", help="with --docs: redraw every image in docs/img/, stale or not")
    args = p.parse_args(argv)
    if args.check:
        from figures.doc_images import problems

        stale = rt.stale_blocks(args.results) + problems(args.results)
        for s in stale:
            print(f"stale: {s}")
        return 1 if stale else 0
    recs = records(args.results)
    args.out.mkdir(parents=True, exist_ok=True)
    written = _mt10_figures(args.results, args.out)
    evals = [n for n, r in recs.items() if r["kind"] == "eval"]
    mt50 = [n for n in evals if len(recs[n]["figures"]["meta"]["tasks"]) == 50]
    for n in mt50:
        atomic_write_bytes(args.out / f"table3_{n}.md", rt.eval_table(n, results=args.results).encode())
        written.append(args.out / f"table3_{n}.md")
    probes = [n for n, r in recs.items() if r["kind"] == "prior_probes" and r["figures"].get("video")]
    if probes:
        written.append(fig_probes(probes, recs, args.out / "prior_probes_system3.png"))
    for n, r in recs.items():
        if r["kind"] == "bench_policy":
            written.append(fig_latency(n, r, args.out / f"latency_{n}.png"))
        if r["kind"] == "ablation":
            from figures.table4_ablation import draw

            written.append(draw(r["figures"], args.out / f"table4_{n}.png"))
    written += paper_tables(args.results, args.out)
    from figures.architecture import draw as draw_architecture  # from the configs, not from records

    written += draw_architecture(args.out)
    if args.docs:
        from figures.doc_images import draw_docs

        for png in draw_docs(args.results, force=args.redraw):
            print(f"redrew {png.relative_to(rt.ROOT)}")
        for f in rt.doc_files():
            text = f.read_text(encoding="utf-8")
            new = rt.regenerate(text, args.results)
            if new != text:
                atomic_write_bytes(f, new.encode())
                print(f"updated {f.relative_to(rt.ROOT)}")
    for w in written:
        print(f"wrote {w}")
    if not written:
        print(f"no records in {args.results}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
