"""Tables drawn from result records (``results/*.json``, trivla_min.core.record) and nothing else.

Each generator takes record names (file stems under ``results/``) and returns Markdown. The docs
hold generated tables between markers that name the generator and its arguments::

    <!-- results: eval_table eval_policy_only_mt10_e25 eval_policy_full_mt10_e25 -->
    ...generated Markdown...
    <!-- /results -->

``python -m figures --docs`` rewrites every marked block; tests/test_docs_results.py fails when a
block differs from what the records give, so a number in the docs cannot drift from its record.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from trivla_min.core.record import current_command, read_record

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "results"
MARKER = re.compile(r"<!-- results: (?P<args>[^>]+?) -->\n(?P<body>.*?)<!-- /results -->", re.S)


def load(name: str, results: Path = RESULTS, kind: str | None = None) -> dict:
    path = results / f"{name}.json"
    if not path.is_file():
        raise FileNotFoundError(f"no result record {path} (the docs name it; rerun its command with --record)")
    return read_record(path, kind)


def _label(rec: dict, name: str) -> str:
    return rec["figures"].get("meta", {}).get("label") or name


def _machine(rec: dict) -> str:
    p = rec["provenance"]
    m = p.get("machine", {})
    load = f"{p['load_average'][0]:.1f}" if p.get("load_average") else "not recorded"
    return (f"{m.get('cpu', '?')}, {m.get('cpu_count', '?')} cores, {p.get('threads', '?')} torch thread(s), "
            f"load {load}, {p.get('date', '?')[:10]}, "
            f"commit {str(p.get('commit'))[:7]}{'+' if p.get('dirty') else ''}")  # fmt: skip


def eval_table(*names: str, results: Path = RESULTS) -> str:
    """Per-task success of evaluation records side by side, difficulty means, the mean over tasks
    with its bootstrap interval over scenes (trivla_min.experiments.stats), and each record's command."""
    from trivla_min.experiments import stats
    from trivla_min.sim.tasks import DIFFICULTY

    recs = [load(n, results, "eval") for n in names]
    runs = [stats.load_run(results / f"{n}.json") for n in names]
    tasks = recs[0]["figures"]["meta"]["tasks"]
    head = "| task | group | " + " | ".join(_label(r, n) for r, n in zip(recs, names)) + " |"
    lines = [head, "|---|---|" + "---|" * len(recs)]
    for t in tasks:
        cells = []
        for r in recs:
            v = r["figures"]["per_task"].get(t)
            cells.append("-" if v is None else f"{v['successes']}/{v['episodes']}")
        lines.append(f"| {t} | {DIFFICULTY[t]} | " + " | ".join(cells) + " |")
    for g in ("easy", "middle", "hard"):
        cells = []
        for r in recs:
            v = r["figures"]["per_difficulty"].get(g)
            cells.append("-" if v is None else f"{v['success_rate']:.2f}")
        lines.append(f"| *{g}* | | " + " | ".join(cells) + " |")
    cells = []
    for run in runs:
        s = stats.success([run], n_boot=2000)
        cells.append(f"**{s['success']:.3f}** ({s['ci95'][0]:.2f}-{s['ci95'][1]:.2f})")
    lines.append("| **mean over tasks** (95% CI over scenes) | | " + " | ".join(cells) + " |")
    cells = [f"{r['figures']['latency_ms']['chunk']['p50_ms']:.1f}" if "chunk" in r["figures"]["latency_ms"] else "-"
             for r in recs]  # fmt: skip
    lines.append("| chunk p50 ms in the evaluation (1 thread) | | " + " | ".join(cells) + " |")
    lines.append("")
    for r, n in zip(recs, names):
        lines.append(f"- {_label(r, n)} (`results/{n}.json`): `{current_command(r)}`; {_machine(r)}")
    return "\n".join(lines) + "\n"


def _run_label(path: str) -> str:
    """A compared run's name: a record's stem (``results/eval_*.json`` included), or the run above
    an ``eval_*`` result directory."""
    p = Path(path)
    return p.stem if p.suffix == ".json" else str(p.parent) if p.name.startswith("eval_") else p.name


def _difference(d: dict, bold: bool = False) -> str:
    """A paired difference with its interval: ``-0.012 (-0.05 to +0.03)``."""
    v = f"{d['difference']:+.3f}"
    return f"{f'**{v}**' if bold else v} ({d['ci95'][0]:+.2f} to {d['ci95'][1]:+.2f})"


def compare_table(*names: str, results: Path = RESULTS) -> str:
    """Paired comparisons (``trivla-min compare --record``): A, B, A - B with intervals."""
    lines = ["| A | B | A | B | A - B, paired on the same scenes (95% CI) | A better in | seeds A / B |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    for n in names:
        f = load(n, results, "compare")["figures"]
        sa, sb, d = f["success_a"], f["success_b"], f["paired"]
        a, b = (", ".join(_run_label(x) for x in f[k]) for k in ("a", "b"))
        lines.append(f"| {a} | {b} | {sa['success']:.3f} ({sa['ci95'][0]:.2f}-{sa['ci95'][1]:.2f}) | "
                     f"{sb['success']:.3f} ({sb['ci95'][0]:.2f}-{sb['ci95'][1]:.2f}) | {_difference(d, bold=True)} | "
                     f"{d['p_a_better']:.0%} of replicates | "
                     f"{d['n_seeds'][0]} / {d['n_seeds'][1]} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def compare_groups(*names: str, results: Path = RESULTS) -> str:
    """Paired comparisons by Table 3's difficulty groups (``paired_by_difficulty`` of a 50-task
    ``trivla-min compare --record``): A - B per group and over all tasks, each with its interval."""
    lines = ["| A | B | easy | middle | hard | mean over tasks | seeds A / B |", "|---|---|---|---|---|---|---|"]
    for n in names:
        f = load(n, results, "compare")["figures"]
        groups = f.get("paired_by_difficulty")
        if not groups:
            raise ValueError(f"{n}: no per-difficulty differences (a compare of runs over fewer than 50 tasks, "
                             "or made before they were recorded); rerun its command")  # fmt: skip
        a, b = (", ".join(_run_label(x) for x in f[k]) for k in ("a", "b"))
        cells = [_difference(groups[g], bold=True) if g in groups else "-" for g in ("easy", "middle", "hard")]
        d = f["paired"]
        lines.append(f"| {a} | {b} | " + " | ".join(cells) + f" | {_difference(d, bold=True)} | "
                     f"{d['n_seeds'][0]} / {d['n_seeds'][1]} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def sweep_table(*names: str, results: Path = RESULTS) -> str:
    """Training-budget sweeps (``trivla-min sweep --record``) with their commands; records of the
    same data, budgets and reference (rows swept by separate commands) share one table."""
    from trivla_min.experiments import sweep

    groups: dict[tuple, list] = {}
    for n in names:
        rec = load(n, results, "sweep")
        f = rec["figures"]
        groups.setdefault((f.get("label"), tuple(f["budgets"]), f["reference"]), []).append((n, rec))
    blocks = []
    for members in groups.values():
        figs = [rec["figures"] for _, rec in members]
        joined = {**figs[0], "rows": [r for f in figs for r in f["rows"]],
                  "missing": [m for f in figs for m in f.get("missing", [])]}  # fmt: skip
        cmds = "".join(f"\n- `results/{n}.json`: `{current_command(rec)}`; {_machine(rec)}" for n, rec in members)
        blocks.append(sweep.markdown(joined) + cmds + "\n")
    return "\n".join(blocks)


def _video_r2(rows: list[dict], features: str, target: str, k: int) -> float:
    return next(r["r2"] for r in rows if r["features"] == features and r["target"] == target and r["k"] == k)


def probes_video(*names: str, results: Path = RESULTS) -> str:
    """System 3 probe R^2 (F_p / clean latent) of several prior-probe records per probe set, target
    and horizon; the first record's random-init baseline in the last column."""
    recs = [load(n, results, "prior_probes") for n in names]
    base = recs[0]["figures"]["video"]
    head = " | ".join(f"{n}: F_p / clean" for n in names)
    lines = [
        f"| probe set | target | k | {head} | random init: F_p / clean |",
        "|---|---|---|" + "---|" * (len(recs) + 1),
    ]
    for probe_set in base:
        for target in ("hand", "object"):
            for k in (4, 8, 16):
                cells = []
                for r in recs:
                    rows = r["figures"]["video"].get(probe_set, {}).get("pretrained")
                    cells.append("-" if rows is None else
                                 f"{_video_r2(rows, 'one_step', target, k):.2f} / "
                                 f"{_video_r2(rows, 'clean_latent', target, k):.2f}")  # fmt: skip
                rnd = base[probe_set]["random_init"]
                cells.append(
                    f"{_video_r2(rnd, 'one_step', target, k):.2f} / {_video_r2(rnd, 'clean_latent', target, k):.2f}"
                )
                lines.append(f"| {probe_set} | {target} | {k} | " + " | ".join(cells) + " |")
    lines.append("")
    for r, n in zip(recs, names):
        lines.append(f"- `results/{n}.json`: `{current_command(r)}`; {_machine(r)}")
    return "\n".join(lines) + "\n"


def probes_vlm(*names: str, results: Path = RESULTS) -> str:
    """System 2 caption retrieval and fact accuracies (pretrained / random init, chance)."""
    facts = ("task", "where", "gripper", "hand", "phase")
    lines = ["| record | probe set | candidates | top-1 (chance) | " + " | ".join(facts) + " |",
             "|---|---|---|---|" + "---|" * len(facts)]  # fmt: skip
    for n in names:
        rec = load(n, results, "prior_probes")
        for probe_set, d in rec["figures"]["vlm"].items():
            p, r = d["pretrained"], d["random_init"]
            cells = [f"{p['fact_' + f]:.2f} / {r['fact_' + f]:.2f} ({p['chance_' + f]:.2f})" for f in facts]
            lines.append(f"| {n} | {probe_set} | {p['candidates']} | {p['top1']:.3f} / {r['top1']:.3f} "
                         f"({p['chance_top1']:.4f}) | " + " | ".join(cells) + " |")  # fmt: skip
    lines.append("")
    lines.append("Each cell: pretrained / the same architecture with random weights (chance).")
    return "\n".join(lines) + "\n"


def bench_policy(*names: str, results: Path = RESULTS) -> str:
    """Chunk latency p50/p90 per variant and its parts (``bench policy --record``)."""
    lines = ["| record | variant | threads | chunk p50 / p90 ms | min ms | parts p50 ms |", "|---|---|---|---|---|---|"]
    for n in names:
        rec = load(n, results, "bench_policy")
        for r in rec["figures"]["results"]:
            if not r.get("available"):
                continue
            parts = ", ".join(f"{k} {v:.1f}" for k, v in r["parts_p50_ms"].items())
            variant = f"{r['variant']}, traced" if r.get("traced") else r["variant"]  # older records: eager
            lines.append(f"| {n} | {variant} | {r['threads']} | {r['chunk_p50_ms']:.1f} / "
                         f"{r['chunk_p90_ms']:.1f} | {r['chunk_min_ms']:.1f} | {parts} |")  # fmt: skip
        lines.append("")
        lines.append(f"- `results/{n}.json`: `{current_command(rec)}`; {_machine(rec)}; target "
                     f"{rec['figures'].get('target_ms', 28):.0f} ms p50 for the full system")  # fmt: skip
    return "\n".join(lines) + "\n"


def bench_render(*names: str, results: Path = RESULTS) -> str:
    """Two-view rendering, this layer vs MetaWorld's default path, and demo generation frames/s
    (``python -m trivla_min.bench render --record``)."""
    lines = ["| record | two views, this layer p50 / p90 ms | MetaWorld default p50 / p90 ms | speed-up (p50) "
             "| demo generation frames/s, 1 / 2 workers |", "|---|---|---|---|---|"]  # fmt: skip
    for n in names:
        f = load(n, results, "bench_render")["figures"]
        gen = {g["workers"]: g["fps"] for g in f.get("generation", [])}
        fps = " / ".join(f"{gen[w]:.1f}" for w in (1, 2) if w in gen) or "not measured"
        lines.append(f"| {n} | {f['layer_ms']['p50_ms']:.2f} / {f['layer_ms']['p90_ms']:.2f} | "
                     f"{f['default_ms']['p50_ms']:.1f} / {f['default_ms']['p90_ms']:.1f} | "
                     f"**{f['speedup_p50']:.1f}x** | {fps} |")  # fmt: skip
    return "\n".join([*lines, "", *_commands(names, "bench_render", results)]) + "\n"


def bench_system3(*names: str, results: Path = RESULTS) -> str:
    """System 3's one-step features against full N-step sampling (``bench system3 --record``)."""
    lines = ["| record | weights | features, 2 views p50 / p90 ms | full sampling, 2 views p50 / p90 ms | N "
             "| full / one step (2 views) | target >= 0.8 N |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    for n in names:
        f = load(n, results, "bench_system3")["figures"]
        lines.append(f"| {n} | {f['preset']} ({f['weights']}) | {f['features_2views_p50_ms']:.1f} / "
                     f"{f['features_2views_p90_ms']:.1f} | {f['full_2views_p50_ms']:.1f} / "
                     f"{f['full_2views_p90_ms']:.1f} "
                     f"| {f['sample_steps']} | **{f['ratio_2views']:.1f}x** | "
                     f"{'met' if f['ratio_met'] else 'missed'} ({f['ratio_target']:.0f}x) |")  # fmt: skip
    return "\n".join([*lines, "", *_commands(names, "bench_system3", results)]) + "\n"


def bench_system2(*names: str, results: Path = RESULTS) -> str:
    """System 2's Q_vl latency by select_layer k, wall p50 / p90 and the calling thread's CPU time
    (``bench system2 --record``); one row per preset and number format."""
    lines = []
    for n in names:
        rows = load(n, results, "bench_system2")["figures"]["rows"]
        layers = sorted({r["select_layer"] for r in rows if r["select_layer"] is not None})
        head = "| preset (sequence N) | format | time | vision + connector | " + " | ".join(f"k = {k}" for k in layers)
        lines += [head + " |", "|---|---|---|---|" + "---|" * len(layers)]
        for preset, dtype in dict.fromkeys((r["preset"], r["dtype"]) for r in rows):
            mine = {r["select_layer"]: r for r in rows if (r["preset"], r["dtype"]) == (preset, dtype)}
            keys = [None, *layers]
            wall = " | ".join(f"{mine[k]['p50_ms']:.1f} / {mine[k]['p90_ms']:.1f}" for k in keys)
            cpu = " | ".join(f"{mine[k]['cpu_p50_ms']:.1f}" for k in keys)
            lines.append(f"| {preset} ({mine[None]['tokens']}) | {dtype} | wall p50 / p90 ms | {wall} |")
            lines.append(f"| {preset} | {dtype} | CPU p50 ms | {cpu} |")
        lines.append("")
    return "\n".join([*lines, *_commands(names, "bench_system2", results)]) + "\n"


def bench_presets(*names: str, results: Path = RESULTS) -> str:
    """The System 2/3 sizes considered for the 28 ms budget: CPU time of one thread per candidate,
    fp32 and bf16 autocast (``python -m trivla_min.bench presets --record``)."""
    out = []
    for n in names:
        f = load(n, results, "bench_presets")["figures"]
        out += ["| System 3 candidate (both views, one pass) | fp32 p50 / p90 ms | bf16 p50 ms | F_p per view | "
                "parameters |", "|---|---|---|---|---|"]  # fmt: skip
        for name, r in f["system3"].items():
            out.append(f"| {name} | {r['fp32']['p50_ms']:.1f} / {r['fp32']['p90_ms']:.1f} | {r['bf16']['p50_ms']:.1f} "
                       f"| {tuple(r['F_p'])} | {r['params'] / 1e6:.2f}M |")  # fmt: skip
        out += ["", "| System 2 candidate (two views + instruction) | fp32 p50 / p90 ms | bf16 p50 ms | Q_vl |",
                "|---|---|---|---|"]  # fmt: skip
        for name, r in f["system2"].items():
            out.append(f"| {name} | {r['fp32']['p50_ms']:.1f} / {r['fp32']['p90_ms']:.1f} | {r['bf16']['p50_ms']:.1f} "
                       f"| {tuple(r['Q_vl'])} |")  # fmt: skip
        out.append("")
    return "\n".join([*out, *_commands(names, "bench_presets", results)]) + "\n"


def checkpoints_table(results: Path = RESULTS) -> str:
    """What ships in checkpoints/, from its MANIFEST.json (sizes, commands, data fingerprints)."""
    from trivla_min.core.utils import read_json

    manifest = read_json(ROOT / "checkpoints" / "MANIFEST.json", what="checkpoints manifest")["checkpoints"]
    lines = [
        "| checkpoint | kind | MiB | trained on (fingerprint) | machine, date | what |",
        "|---|---|---|---|---|---|",
    ]
    for name, c in sorted(manifest.items()):
        data = c.get("data") or {}
        on = f"`{data.get('path', '?')}` ({str(data.get('fingerprint', '?'))[:12]})" if data else "-"
        lines.append(f"| `checkpoints/{name}` | {c['kind']} | {c['bytes'] / 2**20:.1f} | {on} | "
                     f"{c.get('machine', '?')}, {c.get('created', '?')[:10]} | {c.get('notes', '')} |")  # fmt: skip
    total = sum(c["bytes"] for c in manifest.values()) / 2**20
    lines += ["", f"{total:.1f} MiB in {len(manifest)} checkpoints (limit 40 MB); every file's sha256 is in "
              "`checkpoints/MANIFEST.json`, checked on load. Commands:", ""]  # fmt: skip
    lines += [f"- `{name}`: `{c['command']}`" for name, c in sorted(manifest.items())]
    return "\n".join(lines) + "\n"


def scenes_table(name: str, results: Path = RESULTS) -> str:
    """The evaluation scenes per task (``trivla-min scenes --record``)."""
    rec = load(name, results, "scenes")
    f = rec["figures"]
    lines = ["| task | d_min (mm) | MetaWorld held-out 40-49 kept | fresh | nearest training placement, mm "
             "(min / median) | expert solves |", "|---|---|---|---|---|---|"]  # fmt: skip
    for r in f["tasks"]:
        d = sorted(1000 * x for x in r["min_distance_to_training"])
        fresh = sum(s >= 50 for s in r["scenes"])
        ok = r.get("expert_success")
        lines.append(f"| {r['task']} | {1000 * r['d_min']:.1f} | {len(r['scenes']) - fresh} | {fresh} | "
                     f"{d[0]:.1f} / {d[len(d) // 2]:.1f} | {f'{sum(ok)}/{len(ok)}' if ok else '-'} |")  # fmt: skip
    lines += ["", f"- `results/{name}.json`: `{current_command(rec)}`; {_machine(rec)}"]
    return "\n".join(lines) + "\n"


def pretrain_table(*names: str, results: Path = RESULTS) -> str:
    """Held-out evaluations of pretrained System 3 and System 2 (``trivla-min pretrain --record``)."""
    lines = ["| record | System 3: AE PSNR | future-frame MSE on moving pixels: one step / full 20-step / copy s_t / "
             "copy AE(s_t) | System 2: caption top-1 / top-5 (candidates) | task / where / gripper / hand / phase |",
             "|---|---|---|---|---|"]  # fmt: skip
    for n in names:
        rec = load(n, results, "pretrain")
        f = rec["figures"]
        s3, s2 = f.get("system3", {}).get("heldout"), f.get("system2", {}).get("heldout")
        c3 = "- | -" if not s3 else (
            f"{s3['ae_psnr_db']:.1f} dB | {s3['mse_one_step_moving']:.0f} / {s3['mse_full_moving']:.0f} / "
            f"{s3['mse_copy_moving']:.0f} / {s3['mse_copy_ae_moving']:.0f} ({s3['n_windows']} windows, "
            f"{s3['heldout_episodes']} held-out episodes)")  # fmt: skip
        c2 = "- | -" if not s2 else (
            f"{s2['top1']:.3f} / {s2['top5']:.3f} ({s2['candidates']}; chance {s2['chance_top1']:.5f}) | "
            + " / ".join(f"{s2['fact_' + k]:.2f}" for k in ("task", "where", "gripper", "hand", "phase")))  # fmt: skip
        lines.append(f"| {n} | {c3} | {c2} |")
    lines.append("")
    for n in names:
        rec = load(n, results, "pretrain")
        lines.append(f"- `results/{n}.json`: `{current_command(rec)}`; {_machine(rec)}")
    return "\n".join(lines) + "\n"


def data_efficiency(results: Path = RESULTS) -> str:
    """Success at 100% and 10% of the demonstrations per variant (figures/data_efficiency.py)."""
    from figures import data_efficiency as de

    return de.table(de.cells(results)[0])


def _chain_group(spec: str, results: Path) -> dict:
    """One row of a chain table: a record, or several training seeds of one variant joined with
    ``+`` (``chains_s3+chains_s3_s1``). Per chain, the subtasks completed averaged over the seeds
    (only chains every seed ran); the interval is then a bootstrap over chains."""
    from trivla_min.experiments.chain_eval import bootstrap_ci

    names = spec.split("+")
    recs = [load(n, results, "chains")["figures"] for n in names]
    per = [dict(zip(f["chain_index"], f["completed"])) for f in recs]
    common = sorted(set.intersection(*(set(c) for c in per)))
    done = np.array([[c[i] for c in per] for i in common], np.float64)  # (chains, seeds)
    mean = done.mean(axis=1)
    return {"spec": spec, "names": names, "recs": recs, "chain_index": common, "done": done,
            "per_chain": dict(zip(common, mean)), "avg_len": float(mean.mean()),
            "ci95": bootstrap_ci(mean)}  # fmt: skip


def _paired_chains(a: dict, b: dict) -> tuple[float, float, float, int]:
    """Mean of a - b in subtasks completed over the chains both rows ran (each row's seeds averaged
    per chain), its 95% bootstrap interval over those chains, and their number."""
    from trivla_min.experiments.chain_eval import bootstrap_ci

    common = sorted(set(a["per_chain"]) & set(b["per_chain"]))
    d = np.array([a["per_chain"][i] - b["per_chain"][i] for i in common], np.float64)
    lo, hi = bootstrap_ci(d)
    return float(d.mean()), lo, hi, len(common)


def _commands(names, kind: str, results: Path) -> list[str]:
    """One line per record: its command (as spelt today) and where and when it ran."""
    return [f"- `results/{n}.json`: `{current_command(rec)}`; {_machine(rec)}"
            for n in names for rec in [load(n, results, kind)]]  # fmt: skip


def chains_table(*specs: str, results: Path = RESULTS) -> str:
    """Chain evaluations (``trivla-min eval-chains --record``): average length and success at
    lengths 1-5 with intervals; every row after the first paired with the first on the chains
    both ran (mean difference in subtasks completed, 95% bootstrap interval over chains). A row
    may join training seeds with ``+``: their mean per chain (never the best seed)."""
    rows = [_chain_group(s, results) for s in specs]
    lines = ["| record | agent | seeds | chains | average length (95% CI) | 1 | 2 | 3 | 4 | 5 "
             "| paired with the first |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for g in rows:
        lo, hi = g["ci95"]
        at = " | ".join(f"{(g['done'] >= k).mean():.2f}" for k in range(1, 6))
        paired = "-"
        if g is not rows[0]:
            d, dlo, dhi, common = _paired_chains(g, rows[0])
            paired = f"{d:+.2f} ({dlo:+.2f} to {dhi:+.2f}) on {common} chains"
        agent = g["recs"][0]["meta"]["agent"] + (f" (+ {len(g['names']) - 1} more)" if len(g["names"]) > 1 else "")
        lines.append(f"| {g['spec'].replace('+', ' + ')} | {agent} | {len(g['names'])} | {len(g['chain_index'])} | "
                     f"**{g['avg_len']:.2f}** ({lo:.2f}-{hi:.2f}) | {at} | {paired} |")  # fmt: skip
    names = list(dict.fromkeys(n for g in rows for n in g["names"]))
    return "\n".join([*lines, "", *_commands(names, "chains", results)]) + "\n"


def chains_subtasks(*names: str, results: Path = RESULTS) -> str:
    """Per subtask of chain records: attempts, success, side effects, out of budget, steps; one
    column group per record (``eval-chains --record``; with ``--starts`` each subtask alone)."""
    recs = {n: load(n, results, "chains")["figures"] for n in names}
    head = " | ".join(f"{n}: attempts, success, side effects, out of budget, mean / max steps" for n in names)
    lines = [f"| subtask | {head} |", "|---|" + "---|" * len(names)]
    subtasks = sorted({s for f in recs.values() for s in f["per_subtask"]})
    for sub in subtasks:
        cells = []
        for f in recs.values():
            p = f["per_subtask"].get(sub)
            if p is None:
                cells.append("-")
                continue
            steps = (
                "-" if p["mean_steps_success"] is None else f"{p['mean_steps_success']:.0f} / {p['max_steps_success']}"
            )
            cells.append(f"{p['attempts']}, **{p['success_rate']:.3f}**, {p['side_effects']}, {p['budget']}, {steps}")
        lines.append(f"| {sub} | " + " | ".join(cells) + " |")
    return "\n".join([*lines, "", *_commands(names, "chains", results)]) + "\n"


def table3(results: Path = RESULTS) -> str:
    """The paper's Table 3 (MetaWorld, 50 tasks, by difficulty) beside every 50-task evaluation
    record, with each record's command (figures/table3_metaworld.py)."""
    from figures import table3_metaworld as t3

    mine = t3.ours(results)
    return "\n".join([t3.table(mine).rstrip("\n"), *([""] if mine else []), *_commands(mine, "eval", results)]) + "\n"


def _ci(x: dict, value: str = "success") -> str:
    return f"{x[value]:.3f} ({x['ci95'][0]:.2f}-{x['ci95'][1]:.2f})"


def _cell_compare(name: str, results: Path) -> str:
    f = load(name, results, "compare")["figures"]
    d = f["paired"]
    return (f"**{_ci(f['success_a'])}** vs {_ci(f['success_b'])}; difference **{d['difference']:+.3f}** "
            f"({d['ci95'][0]:+.3f} to {d['ci95'][1]:+.3f}), seeds {d['n_seeds'][0]} / {d['n_seeds'][1]}")  # fmt: skip


def _cell_sweep(*names: str, results: Path) -> str:
    """Each row's validation success per budget and the budget chosen, over one or more
    ``trivla-min sweep`` records (one per row when the rows were swept apart)."""
    cells = []
    for name in names:
        f = load(name, results, "sweep")["figures"]
        for r in f["rows"]:
            per = " / ".join(f"{r['budgets'][str(b)]['success']:.3f}" for b in f["budgets"])
            steps = " / ".join(map(str, f["budgets"]))
            cells.append(f"{r['variant']}: {per} at {steps} steps, **{r['chosen']}** chosen")
    return "; ".join(cells)


def _cell_bench(name: str, results: Path) -> str:
    rows = {(r["variant"], bool(r.get("traced"))): r
            for r in load(name, results, "bench_policy")["figures"]["results"] if r.get("available")}  # fmt: skip
    cells = []
    for traced in (False, True):
        full, base = rows.get(("full", traced)), rows.get(("policy_only", traced))
        if full is None:
            continue
        top = sorted(full["parts_p50_ms"].items(), key=lambda kv: -kv[1])[:3]
        parts = ", ".join(f"{k} {v:.1f}" for k, v in top)
        tail = f" vs policy only {base['chunk_p50_ms']:.1f}" if base else ""
        mode = "traced" if traced else "eager"
        cells.append(f"{mode} **{full['chunk_p50_ms']:.1f}** / {full['chunk_p90_ms']:.1f} ms p50 / p90 ({parts}){tail}")
    return "; ".join(cells)


def _cell_mt50(name: str, results: Path) -> str:
    f = load(name, results, "eval")["figures"]
    groups = " / ".join(f"{f['per_difficulty'][g]['success_rate']:.3f}" for g in ("easy", "middle", "hard"))
    lo, hi = f["overall"]["ci95"]
    return (f"**{f['overall']['mean_over_tasks']:.3f}** ({lo:.2f}-{hi:.2f}) over 50 tasks; easy / middle / hard "
            f"{groups}; {f['meta']['episodes_per_task']} scenes per task")  # fmt: skip


def _cell_chains(*specs: str, results: Path) -> str:
    rows = [_chain_group(s, results) for s in specs]
    cells = []
    for g in rows:
        seeds = f", {len(g['names'])} seeds" if len(g["names"]) > 1 else ""
        cells.append(f"{g['avg_len']:.2f} ({g['ci95'][0]:.2f}-{g['ci95'][1]:.2f}{seeds})")
    out = " vs ".join(cells) + f" of 5 on {len(rows[0]['chain_index'])} evaluation chains"
    if len(rows) == 2:
        d, lo, hi, _ = _paired_chains(rows[1], rows[0])
        out += f"; paired **{d:+.2f}** ({lo:+.2f} to {hi:+.2f})"
    return out


def _cell_prior_video(name: str, control: str, results: Path) -> str:
    """System 3's prior on unseen MT10 scenes: hand R^2 at k = 8 of its one-step F_p against its
    clean latent, random weights and a System 3 trained on MT10 alone (``trivla-min probes``)."""
    mine = load(name, results, "prior_probes")["figures"]["video"]["probe_mt10"]
    other = load(control, results, "prior_probes")["figures"]["video"]["probe_mt10"]["pretrained"]
    r2 = lambda rows, f: _video_r2(rows, f, "hand", 8)  # noqa: E731
    return (f"hand R^2 at k = 8: **{r2(mine['pretrained'], 'one_step'):.2f}** (F_p) vs "
            f"{r2(mine['pretrained'], 'clean_latent'):.2f} (its clean latent) vs "
            f"{r2(mine['random_init'], 'one_step'):.2f} (random weights) vs {r2(other, 'one_step'):.2f} "
            f"(F_p of the MT10-only control)")  # fmt: skip


def _cell_prior_vlm(name: str, control: str, results: Path) -> str:
    """System 2's prior on unseen MT10 scenes: caption retrieval top-1 and the task fact, against
    random weights and a System 2 trained on MT10 alone."""
    mine = load(name, results, "prior_probes")["figures"]["vlm"]["probe_mt10"]
    other = load(control, results, "prior_probes")["figures"]["vlm"]["probe_mt10"]["pretrained"]
    p, r = mine["pretrained"], mine["random_init"]
    return (f"caption top-1 **{p['top1']:.3f}** (task {p['fact_task']:.2f}) vs {r['top1']:.3f} (task "
            f"{r['fact_task']:.2f}) with random weights vs {other['top1']:.3f} (task {other['fact_task']:.2f}) "
            f"for the MT10-only control; {p['candidates']} candidates")  # fmt: skip


def _cell_render(name: str, results: Path) -> str:
    f = load(name, results, "bench_render")["figures"]
    return (f"{f['layer_ms']['p50_ms']:.1f} ms vs {f['default_ms']['p50_ms']:.1f} ms p50: "
            f"**{f['speedup_p50']:.1f}x** faster")  # fmt: skip


def _cell_system3(name: str, results: Path) -> str:
    f = load(name, results, "bench_system3")["figures"]
    return (f"{f['features_2views_p50_ms']:.1f} ms vs {f['full_2views_p50_ms']:.1f} ms p50 "
            f"({f['sample_steps']} steps): **{f['ratio_2views']:.1f}x**")  # fmt: skip


def _system2_layers(name: str, results: Path) -> tuple[int, int, dict[int, float]]:
    """The shipped ``fast`` System 2's layer k, its last layer and the CPU p50 (ms) per layer."""
    rows = [r for r in load(name, results, "bench_system2")["figures"]["rows"]
            if r["preset"] == "fast" and r["dtype"] == "float32" and r["select_layer"] is not None]  # fmt: skip
    cpu = {r["select_layer"]: r["cpu_p50_ms"] for r in rows}
    from trivla_min.system2.vlm import VLMConfig

    return VLMConfig.preset("fast").select_layer, max(cpu), cpu


def _cell_system2(name: str, results: Path) -> str:
    k, last, cpu = _system2_layers(name, results)
    return (f"layer {k} of {last}: {cpu[k]:.1f} ms vs layer {last}: {cpu[last]:.1f} ms CPU p50: "
            f"**{cpu[last] / cpu[k]:.1f}x** less")  # fmt: skip


# docs/RESULTS.md's headline rows: (what was measured, how the cell is drawn, its records, the paper's
# number or our target and the verdict). The cell comes from the records; the verdict is a reading
# of them, written beside the numbers it reads.
HEADLINE = [
    ("MT10, 25 held-out scenes per task, paired: the paper's full system (no CNN; corpus-pretrained "
     "System 2/3) vs policy only, two training seeds each", "compare", ("compare25_full_vs_policy_only_seeds",),
     "full system better (**not reproduced**); our goal >= 0.80 (**missed**)"),
    ("MT10, all demonstrations, paired: + System 3 (corpus-pretrained) vs policy only, two training seeds each",
     "compare", ("compare25_s3_vs_policy_only_seeds",),
     "System 3 adds success (**not reproduced**: it loses on both seeds, {diff:compare25_s3_vs_policy_only} and "
     "{diff:compare25_s3_vs_policy_only_s1})"),
    ("MT10, all demonstrations, paired: + System 2 and 3 (additive) vs + System 3, two training seeds each",
     "compare", ("compare25_s2s3_vs_s3_seeds",),
     "System 2 adds success (**not decidable at this size**: {diff:compare25_s2s3_vs_s3} on seed 0, "
     "{diff:compare25_s2s3_vs_s3_s1} on seed 1; at 10% it loses)"),
    ("MT10 at 10% of the demonstrations, 25 scenes per task, paired: + System 3 vs policy only, three "
     "training seeds per row", "compare", ("compare25_f10_s3_vs_policy_only_3seeds",),
     "each added system keeps or adds success (**not reproduced**: System 3 loses)"),
    ("MT10 at 10%, paired: + System 2 and 3 vs + System 3, three training seeds per row", "compare",
     ("compare25_f10_s2s3_vs_s3_seeds",),
     "System 2 adds success (**not reproduced**: it loses; on one seed of three within noise)"),
    ("MT10 at 10%, paired: the paper's full system vs policy only, three training seeds per row", "compare",
     ("compare25_f10_full_vs_policy_only_seeds",),
     "the full system keeps its success (**not reproduced**: it loses, on every seed)"),
    ("MT10 at 10%: each row's training budget chosen on validation scenes (`trivla-min sweep`, 10 training "
     "variations per task no demonstration used, seed 1)", "sweep",
     ("sweep_f10_policy_only_val", "sweep_f10_s3_val", "sweep_f10_s2s3_val", "sweep_f10_full_val"),
     "the larger conditioning needs more steps (**mixed**: + System 2 and 3 gains at 4800; + System 3 and the "
     "full system are best at 2400; policy only's 1200 {sweep:sweep_f10_policy_only_val:policy_only:1200} here, "
     "{diff:compare25_f10_policy_only_s1200_vs_s2400_seeds} held out over three seeds)"),
    ("MT10 at 10%, 25 held-out scenes per task, paired, three training seeds a side: + System 2 and 3 at its "
     "chosen 4800 steps vs policy only at its chosen 1200", "compare",
     ("compare25_f10_chosen_s2s3_vs_policy_only_seeds",),
     "each row at its own budget (**not reproduced**: System 2 and 3 still lose)"),
    ("MT10 at 10%, paired, three training seeds a side: the full system at its chosen 2400 steps vs policy only "
     "at its chosen 1200 (policy only's 1200 vs 2400: {diff:compare25_f10_policy_only_s1200_vs_s2400_seeds})",
     "compare",
     ("compare25_f10_chosen_full_vs_policy_only_seeds",),
     "each row at its own budget (**not reproduced**: the full system loses on three seeds)"),
    ("MT10 at 10%, 10 validation scenes per task, paired: the full system trained with condition dropout "
     "0.3 (System 2/3 tokens replaced by a null token at training) vs without, seed 1", "compare",
     ("compare_val_f10_full_cd03_vs_plain",), "not in the paper (**not decidable at this size**: within noise)"),
    ("MT10, 25 scenes per task, paired: the full system with held-out phrasings vs the canonical ones",
     "compare", ("compare25_full_heldout_vs_canonical",),
     "unseen phrasings still work (**partly**: it loses, half as much as policy only)"),
    ("the same for policy only", "compare", ("compare25_policy_only_heldout_vs_canonical",), ""),
    ("MT10, 25 scenes per task, paired: LeRobot's ACT (`lerobot-train` on our export, a quarter of our "
     "rows' samples, one seed) vs our policy only", "compare", ("compare25_lerobot_act_vs_policy_only",),
     "none in the paper (a LeRobot user's baseline; undertrained, docs/LEROBOT.md)"),
    ("MetaWorld's 50 tasks (Table 3), one multi-task policy of the paper's full system, 20 "
     "demonstrations per task, one seed", "mt50", ("eval_policy_full_mt50_e10_s0",),
     "TriVLA 0.714 (0.857 / 0.528 / 0.563), VPP multi-task 0.818 / 0.493 / 0.526 (**not reproduced**)"),
    ("MetaWorld's 50 tasks, paired on the same 500 scenes: the full system vs policy only (the same 20 "
     "demonstrations per task, steps and schedule), one seed each", "compare", ("compare_mt50_full_vs_policy_only",),
     "the full system above the policies without priors (**not reproduced**: policy only is above it, most on "
     "the middle and hard tasks)"),
    ("chains of five subtasks in one scene (CALVIN-style; docs/CHAINS.md): policy only without vs with "
     "the last 8 executed actions as a token, paired", "chains", ("chains_policy_only_h0", "chains_policy_only_h8"),
     "CALVIN policy only 3.68 (not the same benchmark); episodic context not in the paper's ablation"),
    ("chains: policy only vs + System 3 (corpus-pretrained), paired, two training seeds each", "chains",
     ("chains_policy_only_h0+chains_policy_only_s1", "chains_s3+chains_s3_s1"),
     "CALVIN Table 4: 3.68 -> 4.06, not the same benchmark (**not reproduced**: System 3 loses)"),
    ("chains: policy only vs the paper's full system (System 2 + 3 + state, no CNN), paired, two seeds each",
     "chains", ("chains_policy_only_h0+chains_policy_only_s1", "chains_full+chains_full_s1"),
     "CALVIN Table 4: 3.68 -> 4.37, not the same benchmark (**not reproduced**: the full system loses)"),
    ("System 3's prior (pretrained on 47 corpus tasks) probed on unseen MT10 scenes", "prior_video",
     ("prior_probes_full", "prior_probes_mt10only_control_full"),
     "F_p clearly better than the clean frame and than a System 3 trained on MT10 alone (**not shown**)"),
    ("System 2's prior probed on unseen MT10 scenes", "prior_vlm",
     ("prior_probes_full", "prior_probes_s2_mt10only_control_full"),
     "better than untrained (**shown**) and than a System 2 trained on MT10 alone (**not shown**)"),
    ("rendering two 64x64 views, this layer vs MetaWorld's default path (`bench render`)", "render",
     ("bench_render_amd",), ">= 5x (**met**)"),
    ("System 3 (shipped `fast` preset): one-step features vs full sampling, 2 views (`bench system3`)", "system3",
     ("bench_system3_fast_amd",), "one step >= 0.8 N times faster (**met**)"),
    ("System 2 (shipped `fast` preset): tokens from its middle layer vs the last (`bench system2`)", "system2",
     ("bench_system2_amd",),
     "middle layer faster (**reproduced**) and better (per-layer probes of the `cpu` tower within noise: "
     "**not reproduced**, docs/SYSTEM2.md)"),
    ("latency per chunk, one thread, the paper's full system (`bench policy --trace both`, AMD EPYC, quiet)",
     "bench", ("bench_policy_traced_amd",),
     "28 ms p50: **met** with traced inference (the same actions; docs/POLICY.md), missed eagerly"),
]  # fmt: skip
_FILL = re.compile(r"\{(?P<kind>diff|sweep):(?P<args>[^}]+)\}")


def fill(text: str, results: Path = RESULTS) -> str:
    """``text`` with each number it quotes taken from its record, so that no headline text holds a
    number copied by hand: ``{diff:NAME}`` is compare record NAME's paired difference with its
    interval, ``{sweep:NAME:VARIANT:BUDGET}`` that sweep record's VARIANT at BUDGET against the
    sweep's reference budget."""

    def one(m: re.Match) -> str:
        kind, args = m["kind"], m["args"].split(":")
        if kind == "diff":
            return _difference(load(args[0], results, "compare")["figures"]["paired"])
        if len(args) != 3:
            raise ValueError(f"{m[0]}: want {{sweep:NAME:VARIANT:BUDGET}}")
        f = load(args[0], results, "sweep")["figures"]
        rows = [r for r in f["rows"] if r["variant"] == args[1]]
        if not rows or args[2] not in rows[0]["budgets"] or "vs_reference" not in rows[0]["budgets"][args[2]]:
            raise ValueError(f"{m[0]}: {args[0]} has no {args[1]} at {args[2]} steps against its reference")
        return _difference(rows[0]["budgets"][args[2]]["vs_reference"])

    return _FILL.sub(one, text)


_CELLS = {
    "compare": _cell_compare,
    "sweep": _cell_sweep,
    "bench": _cell_bench,
    "mt50": _cell_mt50,
    "render": _cell_render,
    "system3": _cell_system3,
    "system2": _cell_system2,
    "chains": _cell_chains,
    "prior_video": _cell_prior_video,
    "prior_vlm": _cell_prior_vlm,
}  # each called with the row's record names and results=


def quoted(text: str) -> list[str]:
    """The record names a headline text quotes numbers from (``fill``)."""
    return [m["args"].split(":")[0] for m in _FILL.finditer(text)]


def headline(results: Path = RESULTS) -> str:
    """docs/RESULTS.md's results table: HEADLINE's rows whose records exist, each cell from its records."""
    lines = ["| what | ours | paper / target, verdict |", "|---|---|---|"]
    have = lambda spec: all((results / f"{n}.json").is_file() for n in spec.split("+"))  # noqa: E731
    used = []
    for what, kind, names, paper in HEADLINE:
        row = [*names, *quoted(what), *quoted(paper)]
        if not all(have(n) for n in row):
            continue  # not run yet: the row appears once its records do
        cell = _CELLS[kind](*names, results=results)
        lines.append(f"| {fill(what, results)} | {cell} | {fill(paper, results)} |")
        used += [n for spec in row for n in spec.split("+")]
    lines.append("")
    lines.append("Records: " + ", ".join(f"`results/{n}.json`" for n in dict.fromkeys(used)) + ".")
    return "\n".join(lines) + "\n"


GATE_MIN = 0.10  # docs/RESULTS.md, "Where the gain goes", rule 1: fixed before the oracle runs
GATE_SEEDS = 3


def gate_verdict(paired: dict) -> str:
    """The oracle gate's decision (docs/RESULTS.md rules 1-2) from a paired difference: "headroom"
    (at least +0.10, interval above zero), "no headroom" (below +0.10 and the interval reaching
    zero) or "more seeds" (one of the two only)."""
    big, above = paired["difference"] >= GATE_MIN, paired["ci95"][0] > 0
    return "headroom" if big and above else "more seeds" if big or above else "no headroom"


_GATE_WORDS = {
    "headroom": "System 1 can use a future here, so our System 3's quality is the gap: the next work is a "
    "System 3 that predicts",
    "no headroom": "no headroom for a video prior in this setting, even a perfect one",
    "more seeds": "between the two outcomes the rules name: more seeds before any verdict",
}


def oracle_gate(name: str, results: Path = RESULTS) -> str:
    """docs/RESULTS.md's gate paragraph: the decision the rules written before the runs give for
    compare record ``name`` (O1 against policy only), with its numbers and how many seeds it has."""
    f = load(name, results, "compare")["figures"]
    d, (na, nb) = f["paired"], f["paired"]["n_seeds"]
    verdict = gate_verdict(d)
    seeds = (f"{na} of the {GATE_SEEDS} O1 seeds the rules ask for, so the decision is provisional"
             if na < GATE_SEEDS else f"{na} O1 seeds")  # fmt: skip
    return (
        f"**Gate{'' if na >= GATE_SEEDS else f', provisional ({na} of {GATE_SEEDS} seeds)'}: {verdict}.** "
        f"O1 (System 1 on the true future's latents) minus policy only, paired on "
        f"the same scenes: {_difference(d, bold=True)}, O1 {f['success_a']['success']:.3f} against "
        f"{f['success_b']['success']:.3f} ({seeds}; policy only {nb} seeds). By rule 1 "
        f"(at least {GATE_MIN:+.2f} with the interval above zero) that reads: {_GATE_WORDS[verdict]}.\n"
    )


def findings(results: Path = RESULTS) -> str:
    """The README's findings in plain words, every number in them from its record."""
    from trivla_min.experiments import paper

    cmp = lambda n: load(n, results, "compare")["figures"]  # noqa: E731
    full = cmp("compare25_full_vs_policy_only_seeds")
    f10, mt50 = cmp("compare25_f10_full_vs_policy_only_seeds"), cmp("compare_mt50_full_vs_policy_only")
    s2_on_s3 = cmp("compare25_s2s3_vs_s3_seeds")["paired"]
    po_ch, full_ch = (_chain_group(s, results)["avg_len"] for s in ("chains_policy_only_h0+chains_policy_only_s1",
                                                                     "chains_full+chains_full_s1"))  # fmt: skip
    s3 = load("bench_system3_fast_amd", results, "bench_system3")["figures"]["ratio_2views"]
    k, last, cpu = _system2_layers("bench_system2_amd", results)
    traced = [r for r in load("bench_policy_traced_amd", results, "bench_policy")["figures"]["results"]
              if r.get("available") and r["variant"] == "full" and r.get("traced")][0]["chunk_p50_ms"]  # fmt: skip
    video = load("prior_probes_full", results, "prior_probes")["figures"]["video"]["probe_mt10"]
    fp, clean = (_video_r2(video["pretrained"], f, "hand", 8) for f in ("one_step", "clean_latent"))
    vlm = load("prior_probes_full", results, "prior_probes")["figures"]["vlm"]["probe_mt10"]
    scenes = sum(full["success_a"]["scenes_per_task"].values())
    return "\n".join([
        f"- **The paper's success claims are not reproduced at this size.** On MT10's {scenes} held-out "
        f"scenes the paper's full system solves {full['success_a']['success']:.2f} of them and the policy alone "
        f"{full['success_b']['success']:.2f}, a paired difference of {_difference(full['paired'])} over "
        f"{full['paired']['n_seeds'][0]} training seeds a row; every row with System 2 or 3 is below the policy "
        f"alone. With a tenth of the demonstrations the gap grows to {_difference(f10['paired'])}: the priors buy "
        "no data efficiency here (the figure below).",
        f"- **Nor on the other benchmarks.** On MetaWorld's 50 tasks (Table 3) the full system solves "
        f"{mt50['success_a']['success']:.2f} against the paper's {paper.METAWORLD_MEAN:.2f}, and the policy alone "
        f"{mt50['success_b']['success']:.2f} on the same scenes; on chains of five instructions in one scene "
        f"(CALVIN-style) the full system completes {full_ch:.2f} of five on average, the policy alone {po_ch:.2f}.",
        f"- **The mechanics are reproduced.** One forward pass of System 3 is {s3:.0f}x cheaper than sampling its "
        f"video; System 2 stopped at layer {k} of {last} is {cpu[last] / cpu[k]:.1f}x cheaper than at its last; the "
        f"full system's action chunk takes {traced:.1f} ms on one CPU thread with traced inference, under the "
        f"{paper.CHUNK_TARGET_MS:.0f} ms target.",
        "- **Why, as far as the probes tell.** System 3's one-step features predict where the hand will be no "
        f"better than the current frame's own latent (R^2 {fp:.2f} against {clean:.2f}), so to the policy they are "
        "more inputs to fit, not a prior. System 2's prior is real (caption retrieval "
        f"{vlm['pretrained']['top1']:.2f} against {vlm['random_init']['top1']:.2f} untrained), yet adding it to "
        f"System 3 changes success by {_difference(s2_on_s3)}.",
        *_oracle_finding(results),
    ]) + "\n"  # fmt: skip


ORACLE_O1 = "compare25_f10_oracle_o1_vs_policy_only"


def _oracle_finding(results: Path) -> list[str]:
    """The oracle bounds' bullet, once O1's paired comparison is recorded."""
    if not (results / f"{ORACLE_O1}.json").is_file():
        return ["- **Where the gain goes (oracle bounds)**: decision rules written, runs in progress "
                "([docs/RESULTS.md](docs/RESULTS.md))."]  # fmt: skip
    f = load(ORACLE_O1, results, "compare")["figures"]
    d = f["paired"]
    n = d["n_seeds"][0]
    return [f"- **Would a perfect video prior help?** System 1 fed System 3's latents of the TRUE future (an "
            f"oracle, 10% of the data) changes success by {_difference(d)} against the policy alone "
            f"({n} seed{'s' if n > 1 else ''}{'' if n >= GATE_SEEDS else ', provisional'}): "
            f"{_GATE_WORDS[gate_verdict(d)]}."]  # fmt: skip


GENERATORS = {
    # closed loop
    "eval_table": eval_table, "compare_table": compare_table, "compare_groups": compare_groups,
    "data_efficiency": data_efficiency,
    "sweep_table": sweep_table, "scenes_table": scenes_table, "table3": table3, "headline": headline,
    "findings": findings, "oracle_gate": oracle_gate,
    # chains
    "chains_table": chains_table, "chains_subtasks": chains_subtasks,
    # priors
    "pretrain_table": pretrain_table, "probes_video": probes_video, "probes_vlm": probes_vlm,
    "checkpoints_table": checkpoints_table,
    # benchmarks
    "bench_policy": bench_policy, "bench_presets": bench_presets, "bench_render": bench_render,
    "bench_system2": bench_system2, "bench_system3": bench_system3,
}  # fmt: skip


def render(args: str, results: Path = RESULTS) -> str:
    name, *rest = args.split()
    if name not in GENERATORS:
        raise ValueError(f"unknown results generator {name!r}; known: {sorted(GENERATORS)}")
    return GENERATORS[name](*rest, results=results)


def doc_files() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def regenerate(text: str, results: Path = RESULTS) -> str:
    """``text`` with every marked block replaced by what the records give."""
    return MARKER.sub(lambda m: f"<!-- results: {m['args']} -->\n{render(m['args'], results)}<!-- /results -->", text)


def stale_blocks(results: Path = RESULTS) -> list[str]:
    """``file: generator args`` of every marked block that differs from what the records give."""
    out = []
    for f in doc_files():
        text = f.read_text(encoding="utf-8")
        for m in MARKER.finditer(text):
            if render(m["args"], results) != m["body"]:
                out.append(f"{f.relative_to(ROOT)}: {m['args']}")
    return out
