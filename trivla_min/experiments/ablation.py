"""``trivla-min ablation``: the paper's Table 4 on MetaWorld, by one command.

    trivla-min ablation --data data/mt10_30n --video checkpoints/system3 --vlm checkpoints/system2 \\
        --out runs/ablation_mt10_30n --steps 2400 --lr 5e-4 --seeds 0,1,2 --episodes-per-task 25
    trivla-min ablation ... --fraction 0.1 --out runs/ablation_mt10_30n_f10     # 10% of the demos
    python figures/table4_ablation.py runs/ablation_mt10_30n runs/ablation_mt10_30n_f10  # table only

The three rows of the paper's sub-system ablation (its Table 4, on CALVIN there):

- ``policy_only``: System 1 alone; a plain trainable image encoder and the instruction's MiniLM
  embedding stand in for Q_vl and Q_p;
- ``s3``: plus System 3 (the frozen video model's one-step features through the Video Former);
- ``s2s3``: plus System 2 (the frozen VLM's middle-layer tokens): the whole TriVLA-min.

Every row is trained on the same demonstrations (``--fraction`` of each task's episodes), with
the same optimiser, schedule, batch and number of steps, once per training seed (``--seeds``),
and evaluated with the same closed-loop protocol (``trivla-min eval``: the same held-out scenes
of trivla_min.sim.scenes, one distinct scene per episode up to 50 per task, evaluation seed
``--eval-seed``, re-planning interval). Each stage is skipped when its output is already
complete, so a rerun only fills the gaps (and adding a seed adds only its runs):

    OUT/<variant>/seed<k>/          a train-policy run (train-or-load; resumes after a kill)
    OUT/<variant>/seed<k>/eval_<suite>_e<N>_s<eval seed>_T<n>/   results.{json,md}, episodes.jsonl
    OUT/<variant>/seed<k>/latency.json   predict_action_chunk p50/p90 on one thread (bench policy)
    OUT/table4.{md,json}            the table

Success of a row is the mean over tasks of the mean over its seeds and scenes, with a 95%
bootstrap interval over training seeds and scenes (trivla_min.experiments.stats: repeats of a scene are never
counted as independent); each row after the first is also compared with ``policy_only``, paired
on the same scenes (difference, interval, share of replicates in which it is better). Every
number is a mean over checkpoints (seeds), never the best of them. Latency is measured with one
torch thread on the first seed's checkpoint with its System 2/3 attached, after its evaluation;
the load average at that moment is stored next to it, because a busy 2-core machine inflates it.
A second budget per row is a second ablation directory (``--steps``; docs/POLICY.md says how it
was chosen); ``table`` lays several directories side by side.

``--workers N`` > 1: the trainings (longest first) and then every evaluation episode are jobs of
one pool of N processes, one torch thread each, so no core waits for a whole row or task to end;
each episode prints a line when it ends. ``--workers 1`` runs them one after another in this
process. Both give the same weights and the same episodes (tests/test_ablation_parallel.py).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import torch

from trivla_min.core.checkpoints import load_checkpoint
from trivla_min.core.record import write_record
from trivla_min.core.utils import (
    atomic_write_bytes,
    atomic_write_json,
    read_json,
    read_jsonl,
    spawn_pool,
)
from trivla_min.experiments import stats
from trivla_min.experiments.evaluate import (
    Evaluation,
    _worker,
    eval_record,
    evaluate,
    plan_jobs,
    repeats_note,
    validation_scenes,
    write_results,
)
from trivla_min.experiments.paper import TABLE4, TABLE4_OVERHEAD
from trivla_min.sim.scenes import PROTOCOL as SCENE_PROTOCOL
from trivla_min.sim.tasks import DIFFICULTY, resolve_tasks
from trivla_min.system1.checkpoint import CHECKPOINT_KIND, load_policy_with_sources
from trivla_min.system1.latency import time_policy
from trivla_min.system1.train import TrainConfig, train, train_with_sources

ROWS = ("policy_only", "s3", "s2s3", "full")
# s2s3 adds System 2 and 3 to the policy's own CNN and sentence token (additive rows); full is the
# paper's own System 1, conditioned on Q_s, Q_vl and Q_p only (the paper's "+ EMP + EDP" row)
SYSTEMS = {"policy_only": "S1", "s3": "S1 + S3", "s2s3": "S1 + S2 + S3", "full": "S2 + S3 -> S1 (no CNN)"}
PAPER = TABLE4  # the paper's Table 4 (CALVIN average length, one H100): trivla_min.experiments.paper
PAPER_OVERHEAD = TABLE4_OVERHEAD
PROTOCOL_KEYS = ("tasks", "episodes_per_task", "seed", "max_steps", "n_action_steps", "instructions")


def eval_dir(run: Path, suite: str, episodes: int, seed: int, n_action_steps: int, scenes: str = "heldout") -> Path:
    """``scenes``: heldout (the results) or validation (``_val``: training variations no
    demonstration used, for choosing a setting such as the training budget)."""
    return run / f"eval_{suite}_e{episodes}_s{seed}_T{n_action_steps}{'_val' if scenes == 'validation' else ''}"


def run_dir(out: Path, variant: str, seed: int) -> Path:
    """Where the ablation trains ``variant`` with training seed ``seed``."""
    return out / variant / f"seed{seed}"


def spec_seeds(spec: dict) -> list[int]:
    return list(spec.get("seeds", [spec.get("seed", 0)]))


def eval_or_load(run: Path, out: Path, tasks: list[str], episodes: int, seed: int, n_action_steps: int,
                 max_steps: int = 500, workers: int = 2, command: str = "",
                 train_seed: int | None = None, scenes: dict | None = None) -> dict:  # fmt: skip
    """results.json of ``out`` if it holds this protocol's evaluation of ``run``, else run it.
    ``scenes``: validation scenes {task: variations} (evaluate.validation_scenes), None = held out."""

    want = eval_protocol(tasks, episodes, seed, max_steps, n_action_steps)
    res = existing_eval(out, want, scenes)
    if res is not None:
        return res
    t0 = time.perf_counter()
    summary, episodes_, _ = evaluate(
        run, tasks, episodes, seed, None, max_steps, workers, n_action_steps, resume=out / "tasks", scenes=scenes
    )  # a killed evaluation continues where it stopped
    return write_eval(run, out, want, summary, episodes_, command, scenes, time.perf_counter() - t0, workers,
                      train_seed)  # fmt: skip


def eval_protocol(tasks: list[str], episodes: int, seed: int, max_steps: int, n_action_steps: int) -> dict:
    return {"tasks": tasks, "episodes_per_task": episodes, "seed": seed, "max_steps": max_steps,
            "n_action_steps": n_action_steps, "instructions": "canonical"}  # fmt: skip


def existing_eval(out: Path, want: dict, scenes: dict | None) -> dict | None:
    """The results of ``out`` if it holds an evaluation with protocol ``want``; None if it holds
    none; ValueError if it holds another one."""
    scene_set = "heldout" if scenes is None else "validation"
    f = out / "results.json"
    if not f.is_file():
        return None
    res = read_json(f, what="evaluation results")
    same_scenes = str(res["meta"].get("scenes", "heldout")).startswith(scene_set)
    if {k: res["meta"].get(k) for k in PROTOCOL_KEYS} == want and same_scenes:
        print(f"  {out} holds this evaluation: reusing it", flush=True)
        return res
    raise ValueError(f"{out} holds an evaluation with another protocol; move it away or choose a new --out")


def write_eval(run: Path, out: Path, want: dict, summary: dict, episodes: list[dict], command: str,
               scenes: dict | None, wall: float, workers: int, train_seed: int | None) -> dict:  # fmt: skip
    """Write ``out``'s results.{json,md} and episodes.jsonl; returns the results."""
    meta = {**want, "ckpt": str(run), "command": command, "note": repeats_note(want["episodes_per_task"], scenes),
            "scenes": "heldout" if scenes is None else "validation", "wall_seconds": wall, "workers": workers,
            "train_seed": train_seed, "episode_seconds": sum(e["seconds"] for e in episodes),
            "scene_protocol": SCENE_PROTOCOL}  # fmt: skip
    write_results(out, summary, episodes, meta)
    return {"meta": meta, **summary}


def latency_or_load(run: Path, n_action_steps: int, n: int = 30, retime: bool = False) -> dict:
    """OUT/<variant>/latency.json: one-thread chunk latency of the trained policy (+ sources)."""

    f = run / "latency.json"
    if f.is_file() and not retime:
        return read_json(f, what="latency record")
    policy = load_policy_with_sources(run)
    policy.config.n_action_steps = n_action_steps
    r = time_policy(policy, threads=1, n=n)
    r["load_average_1min"] = os.getloadavg()[0]
    atomic_write_json(f, r)
    return r


def _fmt_ms(r: dict) -> str:
    return f"{r['chunk_p50_ms']:.1f} / {r['chunk_p90_ms']:.1f}"


TABLE_HEADER = [
    "| data | variant | systems | seeds | success (95% CI over seeds and scenes) | vs policy only, paired "
    "(95% CI; P better) | easy | middle | hard | latency p50 / p90 ms (1 thread) | trainable params | "
    "frozen params | train min per seed |",
    "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
]


def table(dirs: list[Path], n_boot: int = 2000) -> tuple[str, dict]:
    """Markdown and JSON of the ablation directories ``dirs`` (each a ``trivla-min ablation``
    --out): one block of rows per directory, the paper's rows after them."""

    blocks, lines, missing = [], list(TABLE_HEADER), []
    for d in dirs:
        spec = read_json(d / "ablation.json", what="ablation record")
        seeds = spec_seeds(spec)
        rows, runs_of = [], {}
        for v in spec["variants"]:
            have = evaluated(d, spec, v, seeds, missing)
            first = run_dir(d, v, seeds[0])
            if not have or not (first / "latency.json").is_file():
                if have:
                    missing.append(f"{spec['data_label']} {v} latency")
                continue
            runs_of[v] = [stats.load_run(f) for _, _, f in have]
            lat = read_json(first / "latency.json", what="latency record")
            row = _row(spec, v, have, runs_of, lat, n_boot)
            rows.append(row)
            lines.append(_markdown_row(row, len(have)))
        blocks.append({"dir": str(d), "spec": spec, "rows": rows})
    if missing:
        lines.append(f"\nNot run yet (no evaluation or latency record): {', '.join(missing)}.")
    return "\n".join(lines + _paper_lines(blocks)) + "\n", {"blocks": blocks, "paper": PAPER}


def evaluated(d: Path, spec: dict, v: str, seeds: list[int], missing: list[str]) -> list[tuple]:
    """(seed, run, evaluation dir) of the seeds of ``v`` with a complete evaluation; the others
    are appended to ``missing``."""
    eval_seed = spec.get("eval_seed", spec.get("seed", 0))
    have = []
    for k in seeds:
        run = run_dir(d, v, k)
        f = eval_dir(run, spec["suite"], spec["episodes_per_task"], eval_seed, spec["n_action_steps"],
                     spec.get("scenes", "heldout"))  # fmt: skip
        if (f / "results.json").is_file() and (f / "episodes.jsonl").is_file():
            have.append((k, run, f))
        else:
            missing.append(f"{spec['data_label']} {v} seed {k}")
    return have


def _row(spec: dict, v: str, have: list[tuple], runs_of: dict, lat: dict, n_boot: int) -> dict:
    """One row: success over seeds and scenes, per difficulty, latency, parameters, training time,
    and the paired difference to the policy-only row when it was evaluated on the same scenes."""
    runs = runs_of[v]
    s = stats.success(runs, n_boot=n_boot)
    _, _, extra = load_checkpoint(have[0][1], CHECKPOINT_KIND)
    groups = {}
    for g in ("easy", "middle", "hard"):
        vals = [x for t, x in s["per_task"].items() if DIFFICULTY[t] == g]
        if vals:
            groups[g] = sum(vals) / len(vals)
    train_s = [load_checkpoint(run, CHECKPOINT_KIND)[2]["train_seconds"] for _, run, _ in have]
    row = {
        "data": spec["data_label"], "variant": v, "systems": SYSTEMS[v],
        "seeds": [k for k, _, _ in have], "success": s["success"], "ci95": s["ci95"],
        "per_seed": s["per_seed"], "per_task": s["per_task"], "scenes_per_task": s["scenes_per_task"],
        "episodes": sum(len(sc) for r in runs for sc in r["scenes"].values()),
        **groups,
        "latency_p50_ms": lat["chunk_p50_ms"], "latency_p90_ms": lat["chunk_p90_ms"],
        "chunk_rate_hz": lat["chunk_rate_hz"], "action_rate_hz": lat["action_rate_hz"],
        "parts_p50_ms": lat["parts_p50_ms"], "load_average_1min": lat.get("load_average_1min"),
        "trainable_params": extra["params"], "frozen_params": lat["frozen_params"],
        "train_seconds": sum(train_s) / len(train_s), "episodes_trained": extra["episodes"],
    }  # fmt: skip
    if v != "policy_only" and "policy_only" in runs_of:
        try:
            row["vs_policy_only"] = stats.paired_difference(runs, runs_of["policy_only"], n_boot=n_boot)
        except ValueError as e:  # evaluated on other scenes: say so rather than compare
            row["vs_policy_only_error"] = str(e)
    return row


def _markdown_row(row: dict, n_seeds: int) -> str:
    pair = "-"
    if "vs_policy_only" in row:
        pd = row["vs_policy_only"]
        pair = f"{pd['difference']:+.3f} ({pd['ci95'][0]:+.2f} to {pd['ci95'][1]:+.2f}; {pd['p_a_better']:.0%})"
    g = " | ".join(f"{row[k]:.2f}" if k in row else "-" for k in ("easy", "middle", "hard"))
    return (f"| {row['data']} | {row['variant']} | {row['systems']} | {n_seeds} | **{row['success']:.3f}** "
            f"({row['ci95'][0]:.2f}-{row['ci95'][1]:.2f}) | {pair} | {g} | "
            f"{row['latency_p50_ms']:.1f} / {row['latency_p90_ms']:.1f} | "
            f"{row['trainable_params'] / 1e6:.2f}M | {row['frozen_params'] / 1e6:.2f}M | "
            f"{row['train_seconds'] / 60:.0f} |")  # fmt: skip


def _paper_lines(blocks: list[dict]) -> list[str]:
    """The paper's Table 4 rows, and each block's System 2 + 3 latency overhead beside the paper's."""
    lines = ["", "The paper's Table 4 (CALVIN average length, one H100) for the same three rows:", "",
             "| variant | systems | avg. length | latency | params |", "|---|---|---|---|---|"]  # fmt: skip
    for v in PAPER:
        p = PAPER[v]
        lines.append(f"| {v} | {SYSTEMS[v]} | {p['avg_len']:.2f} | {p['latency_ms']:.2f} ms | {p['params']} |")
    for b in blocks:
        r = {row["variant"]: row for row in b["rows"]}
        if "policy_only" in r and "s2s3" in r:
            ratio = r["s2s3"]["latency_p50_ms"] / r["policy_only"]["latency_p50_ms"]
            lines.append(f"\n{b['spec']['data_label']}: overhead of System 2 + 3 over the policy alone "
                         f"{ratio:.1f}x (paper 142.69 / 29.29 = {PAPER_OVERHEAD:.1f}x).")  # fmt: skip
    return lines


def add_arguments(p: argparse.ArgumentParser, out_help: str, episodes: int, episodes_help: str) -> None:
    """The arguments ``trivla-min ablation`` and ``trivla-min sweep`` share (the rows, their data,
    training and evaluation), so the two commands read their settings the same way."""
    p.add_argument("--data", required=True, type=Path, help="dataset directory (make-demos)")
    p.add_argument("--video", required=True, type=Path, help="System 3 run (train-video)")
    p.add_argument("--vlm", required=True, type=Path, help="System 2 run (train-vlm)")
    p.add_argument("--out", required=True, type=Path, help=out_help)
    p.add_argument("--variants", default=",".join(ROWS), help="comma-separated subset of " + ",".join(ROWS))
    p.add_argument("--preset", default="cpu", help="policy / training preset (tiny, cpu, paper)")
    p.add_argument("--fraction", type=float, help="fraction of each task's demonstrations to train on")
    p.add_argument("--lr", type=float)
    p.add_argument("--batch-size", type=int)
    p.add_argument("--seeds", default="0", help="comma-separated training seeds, one trained policy each (e.g. 0,1,2)")
    p.add_argument("--eval-seed", type=int, default=0, help="evaluation seed (the policy's flow noise), same for all")
    p.add_argument("--suite", default="mt10")
    p.add_argument("--tasks", help="comma-separated tasks instead of --suite")
    p.add_argument("--episodes-per-task", type=int, default=episodes, help=episodes_help)
    p.add_argument("--n-action-steps", type=int, default=5, help="actions executed per chunk before re-planning")
    p.add_argument("--max-steps", type=int, default=500)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--label", help="name of the data in the table (default: the dataset directory's name)")
    p.add_argument("--condition-dropout", type=float, default=0.0,
                   help="train the System 2/3 rows with condition dropout P (PolicyConfig.condition_dropout; "
                        "not the paper's; policy_only has nothing to drop)")  # fmt: skip
    p.add_argument("--reuse", type=Path, action="append", default=[],
                   help="a finished ablation directory (a sweep's OUT/steps<N> is one) whose policies trained "
                        "with the same settings are linked instead of trained again; repeatable")  # fmt: skip
    p.add_argument("--record", type=Path, help="also write the table as a result record (trivla_min.core.record)")


def int_list(text: str, flag: str) -> list[int]:
    """``--seeds 0,1,2`` -> [0, 1, 2]; anything else: ValueError naming the flag."""
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"{flag} takes comma-separated integers, got {text!r}") from None


def common_settings(args: argparse.Namespace) -> dict:
    """The keyword arguments of :func:`run` that :func:`add_arguments` defines."""
    return dict(variants=[v.strip() for v in args.variants.split(",") if v.strip()], preset=args.preset,
                fraction=args.fraction, lr=args.lr, batch_size=args.batch_size, seeds=int_list(args.seeds, "--seeds"),
                eval_seed=args.eval_seed, suite=args.suite, tasks=args.tasks, episodes_per_task=args.episodes_per_task,
                n_action_steps=args.n_action_steps, max_steps=args.max_steps, workers=args.workers, label=args.label,
                condition_dropout=args.condition_dropout, reuse=args.reuse)  # fmt: skip


def run_main(name: str, kind: str, work, args: argparse.Namespace, argv: list[str] | None) -> int:
    """A command's body: ``work(command) -> (markdown, json)``; bad input is one line on stderr and
    exit code 2; the table is printed, and written as a ``kind`` record with ``--record``."""
    command = f"trivla-min {name} " + " ".join(argv if argv is not None else sys.argv[1:])
    try:
        md, js = work(command)
    except (KeyError, ValueError, FileNotFoundError) as e:
        print(f"error: {e.args[0] if isinstance(e, KeyError) and e.args else e}", file=sys.stderr)
        return 2
    print("\n" + md)
    if args.record:
        print(f"recorded {write_record(args.record, kind, js, command)}")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="trivla-min ablation", description=__doc__.split("\n\n")[0])
    add_arguments(p, "ablation directory (created or completed)", 25, "one distinct held-out scene each (up to 50)")
    p.add_argument("--steps", type=int)
    p.add_argument("--scenes", default="heldout", choices=["heldout", "validation"],
                   help="evaluate on the held-out scenes (the results) or on validation scenes: training "
                        "variations no demonstration of --data used (for choosing the budget)")  # fmt: skip
    p.add_argument("--retime", action="store_true", help="measure latency again even if recorded")
    p.add_argument("--record-evals", metavar="PATTERN",
                   help="write each evaluation this call runs as a result record, e.g. "
                        "results/eval25_f10_{variant}_mt10_s{seed}.json")  # fmt: skip
    args = p.parse_args(argv)

    def work(command: str):
        return run(args.data, args.video, args.vlm, args.out, steps=args.steps, retime=args.retime,
                   command=command, scenes=args.scenes, record_evals=args.record_evals,
                   **common_settings(args))  # fmt: skip

    return run_main("ablation", "ablation", work, args, argv)


def _run_sequential(spec, out, variants, seeds, tasks, workers, retime, overrides, scene_map, record_evals) -> None:
    """Each (variant, seed) trained, evaluated and timed in turn, in this process."""
    for v in variants:
        for k in seeds:
            record = record_path(record_evals, v, k) if record_evals else None
            _train_eval_time(spec, out, v, k, first=k == seeds[0], tasks_flag=tasks, workers=workers,
                             retime=retime, overrides=overrides, scenes=scene_map, record=record)  # fmt: skip


def run(
    data: Path,
    video: Path,
    vlm: Path,
    out: Path,
    *,
    variants=ROWS,
    preset: str = "cpu",
    fraction: float | None = None,
    steps: int | None = None,
    lr: float | None = None,
    batch_size: int | None = None,
    seeds=(0,),
    eval_seed: int = 0,
    suite: str = "mt10",
    tasks: str | None = None,
    episodes_per_task: int = 25,
    n_action_steps: int = 5,
    max_steps: int = 500,
    workers: int = 2,
    label: str | None = None,
    retime: bool = False,
    command: str = "",
    scenes: str = "heldout",
    condition_dropout: float = 0.0,
    record_evals: str | None = None,
    reuse=(),
) -> tuple[str, dict]:
    """Train, evaluate and time every (variant, seed) of the ablation in ``out`` (what is already
    complete is reused), then write and return its table (Markdown, JSON). ``record_evals``: a
    record path pattern naming {variant} and {seed}, for each evaluation this call runs.
    ``reuse``: finished ablation directories whose policies trained with these settings are
    linked into ``out`` instead of trained. Bad input: ValueError."""
    data, video, vlm, out = Path(data), Path(video), Path(vlm), Path(out)
    variants, seeds = list(variants), list(seeds)
    _check_input(data, variants, seeds, record_evals, reuse)
    task_list = resolve_tasks(None if tasks else suite, tasks)
    torch.set_num_threads(1)
    suite = suite if not tasks else ("-".join(task_list) if len(task_list) <= 3 else f"{len(task_list)}tasks")
    trained = trained_settings(data, video, vlm, preset, fraction, steps, lr, batch_size, condition_dropout)
    overrides = trained["train_overrides"]
    spec = {**trained, "data_label": (label or data.name) + (f" x{fraction:g}" if fraction else ""),
            "variants": variants, "eval_seed": eval_seed, "suite": suite, "tasks": task_list,
            "episodes_per_task": episodes_per_task, "n_action_steps": n_action_steps, "max_steps": max_steps,
            "command": command}  # fmt: skip
    scene_map = _add_settings(spec, scenes, data, task_list, condition_dropout)
    spec, seeds = _merge_spec(out, spec, seeds)
    link_reused(reuse, out, trained, variants, seeds)
    t_all = time.perf_counter()
    # trainings and evaluation episodes in one pool, or one after another (the same results:
    # tests/test_ablation_parallel.py)
    runner = _run_parallel if workers > 1 else _run_sequential
    runner(spec, out, variants, seeds, tasks, workers, retime, overrides, scene_map, record_evals)
    md, js = table([out])
    atomic_write_bytes(out / "table4.md", md.encode())
    atomic_write_json(out / "table4.json", js)
    print(f"wrote {out / 'table4.md'} and table4.json ({time.perf_counter() - t_all:.0f} s)")
    return md, js


def _check_input(data: Path, variants: list[str], seeds: list[int], record_evals: str | None, reuse=()) -> None:
    """Bad input refused before anything is trained (ValueError / FileNotFoundError)."""
    for r in map(Path, reuse):
        if not (r / "ablation.json").is_file():
            raise FileNotFoundError(f"--reuse {r}: not an ablation directory (ablation.json missing)")
    bad = [v for v in variants if v not in ROWS]
    if bad or not variants:
        raise ValueError(f"--variants: unknown {bad}; choose from {list(ROWS)}")
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise ValueError(f"--seeds must list distinct non-negative integers, got {seeds}")
    if not (data / "index.json").is_file():
        raise FileNotFoundError(f"--data {data}: not a dataset (index.json missing); make it with make-demos")
    paths = {record_path(record_evals, v, k) for v in variants for k in seeds} if record_evals else None
    if paths is not None and len(paths) < len(variants) * len(seeds):
        raise ValueError(
            f"--record-evals {record_evals!r} gives one path to several runs: name {{variant}} and {{seed}}"
        )


def record_path(pattern: str, variant: str, seed: int) -> Path:
    """``--record-evals``' record path of one (variant, seed); a clear error for a bad pattern."""
    try:
        path = Path(pattern.format(variant=variant, seed=seed))
    except (KeyError, IndexError, ValueError) as e:
        raise ValueError(f"--record-evals {pattern!r}: only {{variant}} and {{seed}} can be named ({e!r})") from None
    if path.suffix != ".json":
        raise ValueError(f"--record-evals takes a .json path pattern, got {pattern!r}")
    return path


def trained_settings(data, video, vlm, preset: str, fraction, steps, lr, batch_size, condition_dropout) -> dict:
    """What an ablation's policies are trained from and with, as its record (``ablation.json``)
    holds it; ``policy_overrides`` only when set, so ablations made before read the same. A sweep
    compares these to link an ablation's policies (trivla_min.experiments.sweep)."""
    overrides = {k: v for k, v in dict(steps=steps, lr=lr, batch_size=batch_size).items() if v}
    out = {"data": str(Path(data).resolve()), "video": str(Path(video).resolve()), "vlm": str(Path(vlm).resolve()),
           "preset": preset, "fraction": fraction, "train_overrides": overrides}  # fmt: skip
    if condition_dropout:
        out["policy_overrides"] = {"condition_dropout": condition_dropout}
    return out


def link_reused(reuse, out: Path, trained: dict, variants, seeds) -> None:
    """Link into ``out`` the policies of the ``reuse`` ablations trained with ``trained`` (the
    :func:`trained_settings` of this call); a run already in ``out`` is left alone, and a linked run
    whose config differs is refused by ``train-policy`` (never overwritten)."""
    for r in map(Path, reuse):
        spec = read_json(r / "ablation.json", what="ablation record")
        if any(spec.get(k) != trained.get(k) for k in (*trained, "policy_overrides")):
            continue
        for v in variants:
            for k in seeds:
                src, dst = run_dir(r, v, k), run_dir(out, v, k)
                if (src / "model.json").is_file() and not dst.exists() and not dst.is_symlink():
                    dst.parent.mkdir(parents=True, exist_ok=True)
                    dst.symlink_to(src.resolve(), target_is_directory=True)
                    steps = trained["train_overrides"].get("steps", "the preset's")
                    print(f"  reusing the trained policy {src} ({steps} steps) for {dst}", flush=True)


def _add_settings(spec: dict, scenes: str, data: Path, tasks: list[str], condition_dropout: float = 0.0):
    """The validation scenes {task: variations}, recorded in the spec (only then, so held-out
    ablations made before read the same), or None for the held-out ones; data that leave no
    validation scene are refused here, before training. Condition dropout, when set, is named
    in the rows' data label."""
    if condition_dropout:
        spec["data_label"] += f" cd{condition_dropout:g}"
    if scenes not in ("heldout", "validation"):
        raise ValueError(f"--scenes must be heldout or validation, got {scenes!r}")
    if scenes == "heldout":
        return None
    spec["scenes"] = "validation"
    return validation_scenes(data, tasks)


def _merge_spec(out: Path, spec: dict, seeds: list[int]) -> tuple[dict, list[int]]:
    """The ablation record of ``out``: this call's settings, refused if ``out`` holds other ones;
    variants and seeds are the union of the recorded and the asked (adding a seed adds its runs)."""
    out.mkdir(parents=True, exist_ok=True)
    if (out / "ablation.json").is_file():
        old = read_json(out / "ablation.json", what="ablation record")
        differ = [k for k in spec if k not in ("command", "variants", "data_label", "seeds") and old.get(k) != spec[k]]
        if differ:
            what = ", ".join(f"{k}: {old.get(k)!r} there, {spec[k]!r} now" for k in differ)
            raise ValueError(f"{out} holds an ablation with other settings ({what}); choose a new --out")
        spec["variants"] = [v for v in ROWS if v in set(old["variants"]) | set(spec["variants"])]
        seeds = sorted(set(spec_seeds(old)) | set(seeds))
    spec["seeds"] = seeds
    atomic_write_json(out / "ablation.json", spec)
    return spec, seeds


def _train_eval_time(spec: dict, out: Path, v: str, k: int, first: bool, tasks_flag: str | None, workers: int,
                     retime: bool, overrides: dict, scenes: dict | None = None,
                     record: Path | None = None) -> None:  # fmt: skip
    """One (variant, seed): train (or load), evaluate (or load; on ``scenes``, the validation scenes,
    when given; its result record at ``record``), and on the first seed time it."""
    run = run_dir(out, v, k)
    print(f"\n== {v} seed {k}: train (or load) {run}", flush=True)
    _train(spec, out, v, k, overrides)
    suite, n, seed, t_a = spec["suite"], spec["episodes_per_task"], spec["eval_seed"], spec["n_action_steps"]
    print(f"== {v} seed {k}: evaluate on {suite}, {n} episodes per task", flush=True)
    ev = eval_dir(run, suite, n, seed, t_a, spec.get("scenes", "heldout"))
    fresh = not (ev / "results.json").is_file()
    res = eval_or_load(run, ev, spec["tasks"], n, seed, t_a, spec["max_steps"], workers,
                       _eval_command(spec, run, ev, tasks_flag, scenes), train_seed=k, scenes=scenes)  # fmt: skip
    _evaluated(spec, v, k, ev, res, record, fresh)
    if first:
        _latency(run, v, t_a, retime)


def _train(spec: dict, out: Path, v: str, k: int, overrides: dict) -> None:
    """Train (or load) the policy of (variant ``v``, seed ``k``) in ``run_dir(out, v, k)``."""
    run = run_dir(out, v, k)
    cfg = TrainConfig.preset(spec["preset"], variant=v, fraction=spec["fraction"], seed=k, **overrides)
    if v == "policy_only":
        train(spec["data"], run, cfg)
    else:
        vlm = spec["vlm"] if v in ("s2s3", "full") else None
        train_with_sources(spec["data"], run, cfg, video=spec["video"], vlm=vlm,
                           policy_overrides=spec.get("policy_overrides"))  # fmt: skip


def _eval_command(spec: dict, run: Path, ev: Path, tasks_flag: str | None, scenes: dict | None) -> str:
    """The ``trivla-min eval`` command that makes the same evaluation (recorded in its meta)."""
    suite, n, seed, t_a = spec["suite"], spec["episodes_per_task"], spec["eval_seed"], spec["n_action_steps"]
    return (f"trivla-min eval --ckpt {run} --{'tasks' if tasks_flag else 'suite'} {tasks_flag or suite} "
            f"--episodes-per-task {n} --seed {seed} --n-action-steps {t_a} --max-steps {spec['max_steps']} "
            f"--out {ev}" + (f" --scenes validation --data {spec['data']}" if scenes is not None else ""))  # fmt: skip


def _evaluated(spec: dict, v: str, k: int, ev: Path, res: dict, record: Path | None, fresh: bool) -> None:
    print(f"   {v} seed {k}: success {res['overall']['mean_over_tasks']:.3f}", flush=True)
    if record is not None:
        _record_eval(record, ev, res, spec["command"], fresh)


def _latency(run: Path, v: str, n_action_steps: int, retime: bool) -> None:
    lat = latency_or_load(run, n_action_steps, retime=retime)
    print(f"   {v}: chunk latency p50/p90 {_fmt_ms(lat)} ms on one thread", flush=True)


# ---------------------------------------------------------------------------------------------
# Parallel: the trainings and every evaluation episode as jobs of one pool of ``workers``
# processes (one torch thread each), so that no core waits for a whole task or row to end
# ---------------------------------------------------------------------------------------------

TRAIN_COST = {"policy_only": 0, "s3": 1, "s2s3": 2, "full": 2}  # longest training first (System 2 caches the most)


class _Prefixed:
    """A worker's stdout/stderr with every line prefixed (two trainings print at once); no live bars."""

    def __init__(self, stream, prefix: str):
        self.stream, self.prefix, self.at_start = stream, prefix, True

    def write(self, text: str) -> int:
        for part in text.splitlines(keepends=True):
            self.stream.write(self.prefix + part if self.at_start else part)
            self.at_start = part.endswith(("\n", "\r"))
        return len(text)

    def flush(self) -> None:
        self.stream.flush()

    def isatty(self) -> bool:
        return False


def _train_job(spec: dict, out: Path, v: str, k: int, overrides: dict) -> float:
    """:func:`_train` in a pool worker, on one torch thread as in one process (the weights depend on
    the thread count: train-policy records it). Returns its seconds."""
    import contextlib

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(_Prefixed(sys.stdout, f"  [{v} seed {k}] ")), \
            contextlib.redirect_stderr(_Prefixed(sys.stderr, f"  [{v} seed {k}] ")):  # fmt: skip
        _train(spec, out, v, k, overrides)
    return time.perf_counter() - t0


def _drain(pool, pending: dict, evals: dict, trained, finish) -> None:
    """Collect the pool's results as they come: a finished training queues its evaluation's
    episodes (``trained``), an episode joins its evaluation, written when complete (``finish``)."""
    while pending:
        ready = [a for a in pending if a.ready()]
        if not ready:
            time.sleep(0.1)
            continue
        for a in ready:
            kind, u = pending.pop(a)
            r = a.get()  # a worker's exception is raised here
            if kind == "train":
                trained(u, r, pool)
            else:
                evals[u][1].add(r)
                if evals[u][1].complete:
                    finish(u)


def _run_parallel(spec: dict, out: Path, variants: list[str], seeds: list[int], tasks_flag: str | None, workers: int,
                  retime: bool, overrides: dict, scenes: dict | None, record_evals: str | None) -> None:  # fmt: skip
    """Every (variant, seed) trained, evaluated and (first seed) timed, as :func:`_train_eval_time`
    does one after another: the trainings are jobs of one pool, longest first; when one ends, its
    evaluation's episodes (trivla_min.experiments.evaluate.Evaluation) join the same queue, and each
    evaluation is written when its last episode is in. Latency is timed after the pool is done."""

    suite, n, seed, t_a = spec["suite"], spec["episodes_per_task"], spec["eval_seed"], spec["n_action_steps"]
    units = sorted(((v, k) for k in seeds for v in variants), key=lambda u: -TRAIN_COST[u[0]])
    evals, pending = {}, {}

    def finish(u: tuple[str, int]) -> None:
        ev_dir, e, t0, fresh = evals.pop(u)
        summary, episodes, _ = e.results()
        run = run_dir(out, *u)
        res = write_eval(run, ev_dir, eval_protocol(spec["tasks"], n, seed, spec["max_steps"], t_a), summary,
                         episodes, _eval_command(spec, run, ev_dir, tasks_flag, scenes), scenes,
                         time.perf_counter() - t0, workers, u[1])  # fmt: skip
        _evaluated(spec, *u, ev_dir, res, record_path(record_evals, *u) if record_evals else None, fresh)

    def trained(u: tuple[str, int], seconds: float, pool) -> None:
        v, k = u
        run = run_dir(out, v, k)
        print(f"== {v} seed {k}: trained (or loaded) {run} in {seconds:.0f} s", flush=True)
        ev_dir = eval_dir(run, suite, n, seed, t_a, spec.get("scenes", "heldout"))
        fresh = not (ev_dir / "results.json").is_file()
        res = existing_eval(ev_dir, eval_protocol(spec["tasks"], n, seed, spec["max_steps"], t_a), scenes)
        if res is not None:
            _evaluated(spec, v, k, ev_dir, res, record_path(record_evals, v, k) if record_evals else None, fresh)
            return
        print(f"== {v} seed {k}: evaluate on {suite}, {n} episodes per task (its episodes join the queue)", flush=True)
        jobs = plan_jobs(run, spec["tasks"], n, seed, max_steps=spec["max_steps"], n_action_steps=t_a,
                         scenes=scenes, check=False, label=f"{v} seed {k}: ")  # fmt: skip
        e = Evaluation(jobs, ev_dir / "tasks")  # a killed evaluation continues where it stopped
        evals[u] = (ev_dir, e, time.perf_counter(), fresh)
        for job in e.episode_jobs():
            pending[pool.apply_async(_worker, (job,))] = ("episode", u)
        if e.complete:
            finish(u)

    with spawn_pool(workers) as pool:  # also safe when called from a chapter script
        for u in units:
            pending[pool.apply_async(_train_job, (spec, out, *u, overrides))] = ("train", u)
        _drain(pool, pending, evals, trained, finish)
        pool.close()  # let the workers exit on their own (terminate() on exit leaks their semaphores)
        pool.join()
    for v in variants:
        _latency(run_dir(out, v, seeds[0]), v, t_a, retime)


def _record_eval(path: Path, ev: Path, res: dict, command: str, fresh: bool) -> None:
    """The result record of an evaluation this call ran (its provenance is this call's). One made
    before is left to scripts/record_eval_dir.py, which takes the provenance of the run that made it."""
    if not fresh:
        if not path.is_file():
            print(f"   {ev} was evaluated before this call; its record: scripts/record_eval_dir.py", flush=True)
        return
    summary = {key: x for key, x in res.items() if key != "meta"}
    episodes = read_jsonl(ev / "episodes.jsonl")
    print(f"   recorded {eval_record(path, res['meta'], summary, episodes, command, threads=1)}", flush=True)


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    sys.exit(main())
