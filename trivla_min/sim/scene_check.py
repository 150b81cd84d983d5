"""``trivla-min scenes``: the evaluation scenes of each task, their distance to training, and
whether the scripted expert solves them (a scene the expert cannot solve would measure the
benchmark, not the policy). The scenes themselves are drawn by trivla_min.sim.scenes.

    trivla-min scenes --suite mt10 --check-expert 50 --record results/scenes_mt10.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from trivla_min.core.record import write_record
from trivla_min.sim.env import MetaWorldEnv
from trivla_min.sim.scenes import FIRST_FRESH, N_EVAL_SCENES, SCENE_SEED, scene_report
from trivla_min.sim.tasks import resolve_tasks


def main(argv=None):
    p = argparse.ArgumentParser(prog="trivla-min scenes", description=__doc__.split("\n\n")[0].replace("``", ""))
    p.add_argument("--suite", help="mt10 (default), mt50, ...")
    p.add_argument("--tasks", help="comma-separated tasks (instead of --suite)")
    p.add_argument("--check-expert", type=int, default=0, metavar="N",
                   help="also run the scripted expert on the first N evaluation scenes of each task")  # fmt: skip
    p.add_argument("--record", type=Path, help="write a result record (trivla_min.core.record), e.g. results/X.json")
    args = p.parse_args(argv)
    tasks = resolve_tasks(None if args.tasks else (args.suite or "mt10"), args.tasks)
    rows = []
    head = f"{'task':28s} {'d_min mm':>8s} {'40-49 kept':>10s} {'fresh':>5s}  nearest training mm (min/median)"
    print(head + ("  expert success" if args.check_expert else ""))
    for t in tasks:
        r = scene_report(t)
        d = np.array(r["min_distance_to_training"]) * 1000
        kept = len(r["scenes"]) - sum(s >= FIRST_FRESH for s in r["scenes"])
        fresh = len(r["scenes"]) - kept
        line = f"{t:28s} {r['d_min'] * 1000:8.1f} {kept:10d} {fresh:5d}  {d.min():.1f} / {np.median(d):.1f}"
        if args.check_expert:
            ok = expert_success(t, r["scenes"][: args.check_expert])
            line += f"  {sum(ok)}/{len(ok)}"
            r["expert_success"] = ok
        rows.append(r)
        print(line, flush=True)
    if args.record:
        command = "trivla-min scenes " + " ".join(map(str, argv if argv is not None else sys.argv[1:]))
        figures = {"scene_seed": SCENE_SEED, "n_eval_scenes": N_EVAL_SCENES, "tasks": rows}
        print(f"recorded {write_record(args.record, 'scenes', figures, command)}")


def expert_success(task: str, scene_ids, max_steps: int = 500) -> list[bool]:
    """Whether MetaWorld's scripted expert solves each scene (state only, no rendering): a scene
    the expert cannot solve would measure the benchmark, not the policy."""

    env = MetaWorldEnv(task, render=False, max_steps=max_steps)
    out = []
    try:
        for s in scene_ids:
            env.reset(variation=int(s))
            done = False
            for _ in range(max_steps):
                _, _, done, truncated, _ = env.step(env.expert_action())
                if done or truncated:
                    break
            out.append(bool(done))
    finally:
        env.close()
    return out


if __name__ == "__main__":
    from trivla_min.cli import run_command

    run_command(main)
