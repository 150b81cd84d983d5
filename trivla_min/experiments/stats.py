"""Success rates a reviewer can trust: bootstrap over scenes and training seeds, paired differences.

The unit of evidence is a *scene* (one held-out object/goal placement of a task,
:mod:`trivla_min.sim.scenes`), evaluated for one *training seed* (one trained policy). Repeated
episodes of one scene with one policy differ only through the policy's flow noise, so they are
averaged into one number per (seed, task, scene) before anything else: they are never counted as
independent episodes.

Success of a variant = mean over tasks of the mean over its seeds and scenes. Its 95% interval is
a two-level (hierarchical) percentile bootstrap: each replicate draws the training seeds with
replacement and, independently per task, that task's scenes with replacement, the same scene draw
for every seed (scenes are crossed with seeds). With one seed the interval covers scene sampling
only, and says so (``n_seeds``).

A paired comparison of variants A and B evaluated on the same scenes draws the scenes once per
replicate and applies that draw to both (so the scene-to-scene spread, most of the variance,
cancels), while each variant's seeds are drawn on their own (their trainings are independent).
It reports the difference A - B with its interval and the share of replicates with A > B, and on
50-task runs the same within each of the paper's difficulty groups (:func:`by_difficulty`).

    trivla-min compare runs/full_s{0,1,2}/eval_mt10 --vs runs/policy_only_s{0,1,2}/eval_mt10
    trivla-min compare results/eval_policy_full_mt10.json --vs results/eval_policy_only_mt10.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from trivla_min.core.record import read_record, write_record
from trivla_min.core.utils import read_json
from trivla_min.sim.tasks import DIFFICULTY, canonical_task_name

N_BOOT = 4000


def load_run(path: str | Path) -> dict:
    """One evaluation (an eval results directory, its results.json, or an eval result record of
    ``--record``): its training seed, and {task: {scene: mean success over that scene's episodes}}."""
    path = Path(path)
    if path.is_file() and path.name != "results.json":
        rec = read_record(path)
        if rec.get("kind") not in ("eval", "oracle"):  # an oracle record holds the same episodes (experiments.oracle)
            raise ValueError(f"{path}: a {rec.get('kind')!r} record, expected an 'eval' or 'oracle' record")
        meta, rows, where = rec["figures"].get("meta", {}), rec["figures"].get("episodes"), str(path)
        if not isinstance(rows, list):
            raise ValueError(f"{path}: eval record without its episodes")
        folder = path
    else:
        folder = path.parent if path.name == "results.json" else path

        res = read_json(folder / "results.json", what="evaluation results")
        meta = res.get("meta", {})
        eps_file = folder / "episodes.jsonl"
        if not eps_file.is_file():
            raise FileNotFoundError(f"{folder}: episodes.jsonl missing; the bootstrap needs every episode")
        where = str(eps_file)
        rows = eps_file.read_text().splitlines()
    per: dict[str, dict[int, list[float]]] = {}
    for n, line in enumerate(rows, 1):
        if isinstance(line, str) and not line.strip():
            continue
        try:
            e = json.loads(line) if isinstance(line, str) else line
            task, scene, ok = e["task"], int(e["variation"]), bool(e["success"])
        except (ValueError, KeyError, TypeError) as err:
            raise ValueError(f"{where}:{n}: not an episode record ({err})") from None
        per.setdefault(task, {}).setdefault(scene, []).append(float(ok))
    if not per:
        raise ValueError(f"{where}: no episodes")
    seed = meta.get("train_seed")
    return {
        "path": str(folder),
        "ckpt": meta.get("ckpt"),
        "train_seed": seed,
        "instructions": meta.get("instructions", "canonical"),
        "max_steps": meta.get("max_steps"),
        "scenes": {t: {s: float(np.mean(v)) for s, v in d.items()} for t, d in per.items()},
    }


def _matrix(runs: list[dict], tasks: list[str] | None = None):
    """tasks, per-task scene lists, and per task an array (n_seeds, n_scenes) of success."""
    if not runs:
        raise ValueError("no evaluation runs given")
    tasks = tasks or sorted(runs[0]["scenes"])
    out = []
    scenes = {}
    for t in tasks:
        sets = [set(r["scenes"].get(t, {})) for r in runs]
        if not all(sets):
            missing = [r["path"] for r, s in zip(runs, sets) if not s]
            raise ValueError(f"task {t!r} was not evaluated in {missing}")
        common = sorted(set.intersection(*sets))
        if len(common) != len(sets[0]) or any(s != sets[0] for s in sets):
            raise ValueError(f"task {t!r}: the runs were evaluated on different scenes; compare like with like")
        scenes[t] = common
        out.append(np.array([[r["scenes"][t][s] for s in common] for r in runs]))
    return tasks, scenes, out


def _check_seeds(runs: list[dict], what: str) -> None:
    seeds = [r["train_seed"] for r in runs]
    if None not in seeds and len(set(seeds)) != len(seeds):
        raise ValueError(f"{what}: training seed repeated ({seeds}); give one evaluation per trained policy")


def _replicate(mats: list[np.ndarray], seed_idx=None, scene_idx=None) -> float:
    """Mean over tasks of mean over (drawn seeds, drawn scenes)."""
    vals = []
    for k, m in enumerate(mats):
        si = slice(None) if seed_idx is None else seed_idx
        sc = slice(None) if scene_idx is None else scene_idx[k]
        vals.append(m[si][:, sc].mean())
    return float(np.mean(vals))


def success(runs: list[dict], n_boot: int = N_BOOT, seed: int = 0, tasks: list[str] | None = None) -> dict:
    """Mean success over tasks, its 95% bootstrap interval over seeds and scenes, and per task."""
    _check_seeds(runs, "success")
    tasks, scenes, mats = _matrix(runs, tasks)
    rng = np.random.default_rng(seed)
    n_seeds = len(runs)
    boots = np.empty(n_boot)
    for b in range(n_boot):
        sidx = rng.integers(0, n_seeds, n_seeds)
        scidx = [rng.integers(0, m.shape[1], m.shape[1]) for m in mats]
        boots[b] = _replicate(mats, sidx, scidx)
    lo, hi = np.percentile(boots, [2.5, 97.5])
    return {
        "success": _replicate(mats),
        "ci95": [float(lo), float(hi)],
        "n_seeds": n_seeds,
        "scenes_per_task": {t: len(s) for t, s in scenes.items()},
        "per_task": {t: float(m.mean()) for t, m in zip(tasks, mats)},
        "per_seed": [float(np.mean([m[i].mean() for m in mats])) for i in range(n_seeds)],
    }


def paired_difference(runs_a: list[dict], runs_b: list[dict], n_boot: int = N_BOOT, seed: int = 0,
                      tasks: list[str] | None = None) -> dict:  # fmt: skip
    """A - B on the same scenes: the difference, its 95% interval, P(A > B) over replicates."""
    _check_seeds(runs_a, "A")
    _check_seeds(runs_b, "B")
    tasks_a, scenes_a, mats_a = _matrix(runs_a, tasks)
    tasks_b, scenes_b, mats_b = _matrix(runs_b, tasks_a)
    if scenes_a != scenes_b:
        raise ValueError("A and B were evaluated on different scenes; a paired comparison needs the same ones")
    rng = np.random.default_rng(seed)
    na, nb = len(runs_a), len(runs_b)
    diffs = np.empty(n_boot)
    for b in range(n_boot):
        scidx = [rng.integers(0, m.shape[1], m.shape[1]) for m in mats_a]
        a = _replicate(mats_a, rng.integers(0, na, na), scidx)
        diffs[b] = a - _replicate(mats_b, rng.integers(0, nb, nb), scidx)
    lo, hi = np.percentile(diffs, [2.5, 97.5])
    return {
        "difference": _replicate(mats_a) - _replicate(mats_b),
        "ci95": [float(lo), float(hi)],
        "p_a_better": float(np.mean(diffs > 0)),
        "n_seeds": [na, nb],
        "scenes_per_task": {t: len(s) for t, s in scenes_a.items()},
        "per_task": {t: float(ma.mean() - mb.mean()) for t, ma, mb in zip(tasks_a, mats_a, mats_b)},
    }


def by_difficulty(runs_a: list[dict], runs_b: list[dict], n_boot: int = N_BOOT, seed: int = 0,
                  min_tasks: int = 5) -> dict:  # fmt: skip
    """The paired difference within each of the paper's difficulty groups (easy / middle / hard,
    :data:`trivla_min.sim.tasks.DIFFICULTY`) that the runs' tasks fall in: Table 3's columns, each
    with its own interval. Empty when the tasks lie in one group or a group holds fewer than
    ``min_tasks`` (MT10's hard group is 1 task: a group mean of one task is that task)."""
    groups: dict[str, list[str]] = {}
    for t in sorted(runs_a[0]["scenes"]):
        groups.setdefault(DIFFICULTY[canonical_task_name(t)], []).append(t)
    if len(groups) < 2 or min(map(len, groups.values())) < min_tasks:
        return {}
    order = [g for g in ("easy", "middle", "hard") if g in groups]
    out = {}
    for g in order:
        d = paired_difference(runs_a, runs_b, n_boot, seed, tasks=groups[g])
        out[g] = {k: d[k] for k in ("difference", "ci95", "p_a_better", "n_seeds")} | {"tasks": len(groups[g])}
    return out


def check_same_budget(runs_a: list[dict], runs_b: list[dict]) -> None:
    """Refuse to pair evaluations run with different step budgets (``--max-steps``): the same
    scenes under another budget are another experiment (a record without the budget is let through)."""
    budgets = {r["path"]: r.get("max_steps") for r in (*runs_a, *runs_b) if r.get("max_steps") is not None}
    if len(set(budgets.values())) > 1:
        shown = ", ".join(f"{p}: {v}" for p, v in budgets.items())
        raise ValueError(f"the evaluations ran with different step budgets (--max-steps {shown}): their scenes are "
                         "not paired under one budget; evaluate A and B with the same --max-steps")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="trivla-min compare", description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path, help="eval result directories of variant A (one per training seed)")
    p.add_argument("--vs", nargs="+", type=Path, help="eval result directories of variant B, on the same scenes")
    p.add_argument("--n-boot", type=int, default=N_BOOT)
    p.add_argument("--record", type=Path, help="also write a result record (trivla_min.core.record)")
    args = p.parse_args(argv)
    if args.n_boot < 100:
        raise ValueError(f"--n-boot must be at least 100, got {args.n_boot}")
    a = [load_run(r) for r in args.runs]
    out = {"a": [r["path"] for r in a], "success_a": success(a, args.n_boot)}
    sa = out["success_a"]
    print(f"A: {sa['success']:.3f} (95% CI {sa['ci95'][0]:.3f}-{sa['ci95'][1]:.3f}; {sa['n_seeds']} seed(s), "
          f"{min(sa['scenes_per_task'].values())}-{max(sa['scenes_per_task'].values())} scenes per task)")  # fmt: skip
    if args.vs:
        b = [load_run(r) for r in args.vs]
        check_same_budget(a, b)
        out["b"] = [r["path"] for r in b]
        out["success_b"] = sb = success(b, args.n_boot)
        out["paired"] = d = paired_difference(a, b, args.n_boot)
        print(f"B: {sb['success']:.3f} (95% CI {sb['ci95'][0]:.3f}-{sb['ci95'][1]:.3f}; {sb['n_seeds']} seed(s))")
        print(f"A - B, paired on the same scenes: {d['difference']:+.3f} (95% CI {d['ci95'][0]:+.3f} to "
              f"{d['ci95'][1]:+.3f}); A better in {d['p_a_better']:.0%} of {args.n_boot} replicates")  # fmt: skip
        for t, v in d["per_task"].items():
            print(f"  {t:<24} {v:+.2f}")
        groups = by_difficulty(a, b, args.n_boot)
        if groups:
            out["paired_by_difficulty"] = groups
            for g, x in groups.items():
                print(f"A - B, {g} ({x['tasks']} tasks): {x['difference']:+.3f} "
                      f"(95% CI {x['ci95'][0]:+.3f} to {x['ci95'][1]:+.3f})")  # fmt: skip
    if args.record:
        command = "trivla-min compare " + " ".join(map(str, argv if argv is not None else sys.argv[1:]))
        print(f"recorded {write_record(args.record, 'compare', out, command)}")
    return 0


if __name__ == "__main__":
    from trivla_min.cli import run_command

    sys.exit(run_command(main))
