"""The paper's Table 4 (the sub-system ablation) on MT10, from the records in ``results/`` alone.

    python figures/table4.py [--results results] [--out figures/out/table4]
    python -m figures --docs      # redraws docs/img/table4.png when its records changed

One bar per variant (policy only, + System 3, + System 2 and 3, the full system), in three panels:

- success with all demonstrations (100%, 30 per task) and with 10% of them, each bar the mean over
  its training seeds with the 95% interval over seeds and scenes (trivla_min.experiments.stats),
  each dot one seed; the records of each cell are ``figures/data_efficiency.ROWS`` (the same cells
  as the data-efficiency figure, without its third column);
- the paired difference to policy only on the same 250 held-out scenes, with its 95% interval,
  from the ``trivla-min compare`` records in ``COMPARE`` (each says which evaluation records it
  paired; ``tests/test_figures.py`` checks they are the cells' records);
- the latency per chunk on one thread, eager and traced, from one ``bench policy --trace both``
  record (``LATENCY``), with its target as a dashed line.

The paper's Table 4 reports CALVIN average length, not MetaWorld success, so no paper number is
drawn beside ours. Missing records are left out and named. Writes OUT.png and OUT.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from figures import data_efficiency as de  # noqa: E402
from figures.style import COLORS, VARIANTS  # noqa: E402
from trivla_min.core.record import read_record  # noqa: E402
from trivla_min.core.utils import atomic_write_bytes, save_figure  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
FRACTIONS = {"100%": "100% of the demonstrations (30 / task)", "10%": "10% (3 / task)"}
# (variant, fraction) -> the compare record of that row against policy only, at the table's budget
COMPARE = {
    ("s3", "100%"): "compare25_s3_vs_policy_only_seeds",
    ("s2s3", "100%"): "compare25_s2s3_vs_policy_only_seeds",
    ("full", "100%"): "compare25_full_vs_policy_only_seeds",
    ("s3", "10%"): "compare25_f10_s3_vs_policy_only_3seeds",
    ("s2s3", "10%"): "compare25_f10_s2s3_vs_policy_only_seeds",
    ("full", "10%"): "compare25_f10_full_vs_policy_only_seeds",
}
TICKS = {"policy_only": "policy\nonly", "s3": "+ System 3", "s2s3": "+ System 2\nand 3", "full": "the full\nsystem"}
LATENCY = "bench_policy_traced_amd"  # bench policy --threads 1 --variants policy_only,s3,s2s3,full --trace both


def record_names() -> list[str]:
    """Every record the figure can read (those present are its inputs)."""
    cells = [n for f in FRACTIONS for v in VARIANTS for n in de.ROWS[(v, f)]]
    return [*cells, *COMPARE.values(), LATENCY]


def inputs(results: Path) -> list[Path]:
    return [results / f"{n}.json" for n in record_names() if (results / f"{n}.json").is_file()]


def data(results: Path) -> dict:
    """success cells, paired differences, latency rows, and the records not found."""
    from trivla_min.experiments import stats

    missing = []
    success = {}
    for f in FRACTIONS:
        for v in VARIANTS:
            names = de.ROWS[(v, f)]
            found = [results / f"{n}.json" for n in names if (results / f"{n}.json").is_file()]
            missing += [n for n in names if not (results / f"{n}.json").is_file()]
            if found:
                s = stats.success([stats.load_run(p) for p in found], n_boot=2000)
                success[(v, f)] = s | {"records": [p.stem for p in found]}
    paired = {}
    for key, name in COMPARE.items():
        p = results / f"{name}.json"
        if not p.is_file():
            missing.append(name)
            continue
        fig = read_record(p, "compare")["figures"]
        paired[key] = fig["paired"] | {"a": [Path(x).stem for x in fig["a"]], "b": [Path(x).stem for x in fig["b"]]}
    latency, target = {}, None
    p = results / f"{LATENCY}.json"
    if p.is_file():
        rec = read_record(p, "bench_policy")
        target = rec["figures"].get("target_ms")
        for r in rec["figures"]["results"]:
            if r.get("available") and r["threads"] == 1:
                latency[(r["variant"], "traced" if r.get("traced") else "eager")] = r["chunk_p50_ms"]
        latency["machine"] = rec["provenance"]["machine"].get("cpu", "?")
    else:
        missing.append(LATENCY)
    return {"success": success, "paired": paired, "latency": latency, "target_ms": target, "missing": missing}


def table(d: dict) -> str:
    lines = ["| variant | " + " | ".join(f"success, {f}" for f in FRACTIONS)
             + " | " + " | ".join(f"vs policy only, {f} (paired)" for f in FRACTIONS)
             + " | ms per chunk, eager / traced |", "|---" * (2 * len(FRACTIONS) + 2) + "|"]  # fmt: skip
    for v, label in VARIANTS.items():
        row = [label]
        for f in FRACTIONS:
            s = d["success"].get((v, f))
            row.append(f"{s['success']:.3f} ({s['ci95'][0]:.2f}-{s['ci95'][1]:.2f}), {s['n_seeds']} seed(s)"
                       if s else "not run")  # fmt: skip
        for f in FRACTIONS:
            p = d["paired"].get((v, f))
            if v == "policy_only":
                row.append("reference")
            elif p:
                lo, hi = p["ci95"]
                row.append(f"{p['difference']:+.3f} ({lo:+.3f} to {hi:+.3f}), {max(p['n_seeds'])} seeds a side")
            else:
                row.append("not run")
        lat = d["latency"]
        row.append(f"{lat[(v, 'eager')]:.1f} / {lat[(v, 'traced')]:.1f}" if (v, "eager") in lat else "-")
        lines.append("| " + " | ".join(row) + " |")
    if d["missing"]:
        lines += ["", "Not run yet: " + ", ".join(d["missing"]) + "."]
    return "\n".join(lines) + "\n"


def _latency_panel(a3, d: dict, x, w: float, labels: list[str]) -> None:
    """The third panel: eager (open) and traced (filled) ms per chunk, with the paper's target."""
    lat = d["latency"]
    for k, mode in enumerate(("eager", "traced")):
        for i, v in enumerate(VARIANTS):
            if (v, mode) not in lat:
                continue
            xi = x[i] + (k - 0.5) * w
            fill = {"color": COLORS[v]} if mode == "traced" else {"fc": "white", "ec": COLORS[v], "lw": 1.5}
            a3.bar(xi, lat[(v, mode)], w * 0.9, **fill)
            a3.text(xi, lat[(v, mode)] + 0.6, f"{lat[(v, mode)]:.0f}", ha="center", fontsize=7)
    if d["target_ms"]:
        a3.axhline(d["target_ms"], ls="--", c="k", lw=1)
        a3.text(x[0] - 0.4, d["target_ms"] + 0.8, f"{d['target_ms']:g} ms target", ha="left", fontsize=7)
    a3.set_xticks(x, labels, fontsize=8)
    a3.set_ylabel("ms per chunk, p50, one thread", fontsize=8)
    a3.set_title(f"latency per chunk: eager (open), traced (filled)\n{lat.get('machine', '?')}", fontsize=9)
    top = max([v for k, v in lat.items() if k != "machine"] + [d["target_ms"] or 0, 10])
    a3.set_ylim(0, 1.18 * top)


def draw(d: dict, out: Path) -> Path:
    fig, (a1, a2, a3) = plt.subplots(1, 3, figsize=(12.5, 3.9), gridspec_kw={"width_ratios": [1.25, 1.1, 1]})
    x = np.arange(len(VARIANTS))
    w = 0.38
    hatches = {"100%": None, "10%": "///"}
    for j, f in enumerate(FRACTIONS):
        for i, v in enumerate(VARIANTS):
            xi = x[i] + (j - 0.5) * w
            s = d["success"].get((v, f))
            if s is None:
                a1.text(xi, 0.02, "not run", rotation=90, ha="center", va="bottom", fontsize=7, color="0.4")
                continue
            err = [[s["success"] - s["ci95"][0]], [s["ci95"][1] - s["success"]]]
            a1.bar(xi, s["success"], w, color=COLORS[v], alpha=1.0 if j == 0 else 0.55, hatch=hatches[f],
                   edgecolor="white", yerr=err, capsize=3)  # fmt: skip
            a1.plot(np.full(len(s["per_seed"]), xi), s["per_seed"], "o", ms=3, mfc="white", mec="k", mew=0.7)
            ink = "white" if j == 0 else "0.1"  # the seed count, readable on the pale 10% bars too
            a1.text(xi, 0.015, f"{s['n_seeds']}", ha="center", va="bottom", fontsize=7, color=ink)
            p = d["paired"].get((v, f))
            if v == "policy_only":
                continue
            if p is None:
                a2.text(xi, 0.002, "not run", rotation=90, ha="center", va="bottom", fontsize=7, color="0.4")
                continue
            lo, hi = p["ci95"]
            a2.bar(xi, p["difference"], w, color=COLORS[v], alpha=1.0 if j == 0 else 0.55, hatch=hatches[f],
                   edgecolor="white", yerr=[[p["difference"] - lo], [hi - p["difference"]]], capsize=3)  # fmt: skip
            a2.text(xi, 0.004, f"{max(p['n_seeds'])}", ha="center", va="bottom", fontsize=7, color="0.3")
    labels = [TICKS[v] for v in VARIANTS]
    a1.set_xticks(x, labels, fontsize=8)
    a1.set_ylim(0, 1)
    a1.set_ylabel("success, 250 held-out scenes (95% CI)", fontsize=8)
    a1.set_title("success (dots: seeds; number in a bar: seeds)", fontsize=9)
    a2.axhline(0, c="k", lw=0.8)
    a2.text(x[0], -0.01, "reference\n(0)", ha="center", va="top", fontsize=7, color="0.3")
    a2.set_xticks(x, labels, fontsize=8)
    a2.set_ylabel("success minus policy only's (95% CI)", fontsize=8)
    a2.set_title("paired difference to policy only, same scenes", fontsize=9)
    lo = min([p["ci95"][0] for p in d["paired"].values()] + [-0.05])
    a2.set_ylim(1.15 * lo, 0.05)
    _latency_panel(a3, d, x, w, labels)
    fig.suptitle("Table 4 on MT10: each added system, all and 10% of the demonstrations", fontsize=10)
    handles = [Patch(fc="0.35", label=FRACTIONS["100%"]), Patch(fc="0.35", alpha=0.55, hatch="///", ec="white",
                                                                  label=FRACTIONS["10%"])]  # fmt: skip
    fig.legend(handles=handles, loc="lower center", ncol=2, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    return save_figure(fig, out, dpi=100)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--results", type=Path, default=ROOT / "results")
    p.add_argument("--out", type=Path, default=ROOT / "figures" / "out" / "table4")
    args = p.parse_args(argv)
    d = data(args.results)
    if not d["success"]:
        print(f"error: none of Table 4's evaluation records is in {args.results}", file=sys.stderr)
        return 1
    png = draw(d, args.out.with_suffix(".png"))
    atomic_write_bytes(args.out.with_suffix(".md"), table(d).encode())
    note = f"; not run yet: {', '.join(d['missing'])}" if d["missing"] else ""
    print(f"wrote {png} and {args.out.with_suffix('.md')}{note}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
