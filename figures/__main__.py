"""Every figure and table from logged results: ``python -m figures`` (from the repository root).

    python -m figures                   # results/ -> figures/out/ (tables as .md, figures as .png)
    python -m figures --docs            # also rewrite the generated tables in README.md and docs/
    python -m figures --check           # exit 1 if a generated table in the docs is stale
    python -m figures --results DIR     # draw from other records (e.g. a fresh run's --record files)

Nothing is trained or evaluated: every number comes from a record in ``results/`` written by the
command that measured it (``--record``, trivla_min.core.record). Figures: success per task of every
MT10 evaluation record, System 3's probe R^2 of every prior-probe record, the latency per chunk
split by system of every bench record, Table 4 of every ablation record, the data-efficiency
rows (figures/data_efficiency.py), Table 3 beside the paper's (figures/table3_metaworld.py), and
the architecture figure (every tensor's shape, from the configs: figures/architecture.py).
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
from trivla_min.core.record import read_record  # noqa: E402
from trivla_min.core.utils import atomic_write_bytes  # noqa: E402


def records(results: Path) -> dict[str, dict]:
    out = {}
    for f in sorted(results.glob("*.json")):
        out[f.stem] = read_record(f)
    return out


def fig_eval(names: list[str], recs: dict, results: Path, out: Path) -> Path:
    from trivla_min.experiments import stats

    tasks = recs[names[0]]["figures"]["meta"]["tasks"]
    fig, ax = plt.subplots(figsize=(max(6, 0.9 * len(tasks) + 2), 3.4))
    w = 0.8 / len(names)
    x = np.arange(len(tasks) + 1)
    for i, n in enumerate(names):
        f = recs[n]["figures"]
        s = stats.success([stats.load_run(results / f"{n}.json")], n_boot=2000)
        vals = [f["per_task"][t]["success_rate"] if t in f["per_task"] else np.nan for t in tasks] + [s["success"]]
        scenes = min(s["scenes_per_task"].values())
        xs = x + (i - (len(names) - 1) / 2) * w
        ax.bar(xs, vals, w, label=f"{n} ({scenes} scenes/task)")
        ax.errorbar(xs[-1], s["success"], yerr=[[s["success"] - s["ci95"][0]], [s["ci95"][1] - s["success"]]],
                    fmt="none", ecolor="k", capsize=3)  # fmt: skip
    ax.set_xticks(x, [*tasks, "mean (95% CI)"], rotation=30, ha="right", fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success, held-out scenes")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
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
    fig, ax = plt.subplots(figsize=(6, 3.4))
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
    ax.set_xticks(x, [r["variant"] for r in rows])
    ax.set_ylabel("ms per chunk, p50, one thread")
    ax.set_title(f"{name}: {rec['provenance']['machine'].get('cpu', '?')}", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m figures", description=__doc__.split("\n\n")[0])
    p.add_argument("--results", type=Path, default=rt.RESULTS, help="folder of result records (default results/)")
    p.add_argument("--out", type=Path, default=rt.ROOT / "figures" / "out")
    p.add_argument("--docs", action="store_true", help="rewrite the generated tables in README.md and docs/")
    p.add_argument("--check", action="store_true", help="exit 1 if a generated table in the docs is stale")
    args = p.parse_args(argv)
    if args.check:
        stale = rt.stale_blocks(args.results)
        for s in stale:
            print(f"stale: {s}")
        return 1 if stale else 0
    recs = records(args.results)
    args.out.mkdir(parents=True, exist_ok=True)
    written = []
    evals = [n for n, r in recs.items() if r["kind"] == "eval"]
    mt10 = [n for n in evals if len(recs[n]["figures"]["meta"]["tasks"]) == 10]
    if mt10:
        written.append(fig_eval(mt10, recs, args.results, args.out / "eval_mt10.png"))
        md = rt.eval_table(*mt10, results=args.results)
        atomic_write_bytes(args.out / "eval_mt10.md", md.encode())
        written.append(args.out / "eval_mt10.md")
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
