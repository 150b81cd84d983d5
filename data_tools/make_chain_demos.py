"""Generate scripted-expert demonstrations of 5-subtask chains as a trivla-min dataset.

    python -m data_tools.make_chain_demos --out data/chains --chains 200
    python -m data_tools.make_chain_demos --out data/chains_noisy --chains 200 --action-noise 0.1

Format: the crash-safe ``trivla-min-demos`` v1 of trivla_min.data.dataset, so the existing trainers
read it unchanged. The dataset has one task, ``chains``; each chain is 5 consecutive episodes,
one per subtask segment: slot ``5 i + k`` holds subtask k of chain i, from its first step to the
step its success was judged (the next segment starts from the state it left, as in evaluation,
where the next instruction comes at once). Each episode.json carries the segment's instruction
and ``subtask``, ``chain``, ``position``, ``chain_subtasks``, ``start_symbolic``, ``scene_seed``
and ``layout``; ``privileged.npy`` holds the segment's 39-float expert observation
(chain_tasks.adapter_obs; for faucet subtasks in the frame turned with the handle).
``chains.json`` lists every chain with its per-subtask boundaries (start step within the chain)
and instructions; it is written just before index.json.

Chain i, attempt a, comes from scene seed ``derive_seed(seed, "chains", "train", i, a)`` (the
evaluation chains use the ``eval`` namespace: never demonstrated). An attempt in which the expert
fails a subtask (budget or side effect) is dropped and recorded in the chain's first segment.
Instructions: per segment one of the canonical wording and the first two paraphrases (the
held-out ones never appear). With ``--action-noise`` the executed action is the expert's plus
Gaussian noise while the recorded label stays the clean expert action (DART), as make_demos.
Everything is a function of the command line: kill the run, rerun the same command, and it
keeps the complete segments, discards half-written ones and finishes the same dataset.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from trivla_min.core.utils import atomic_write_json, derive_seed, read_json
from trivla_min.data import dataset as ds

TASK = "chains"
_RESUME_NEUTRAL: set[str] = set()  # the spec holds no worker count: any may resume


def make_spec(args: argparse.Namespace) -> dict:
    from trivla_min.sim.chain_scene import ChainConfig
    from trivla_min.sim.chain_tasks import SUBTASK_NAMES

    cfg = ChainConfig(image_size=args.image_size)  # validates
    return {
        "format": ds.FORMAT,
        "version": ds.VERSION,
        "family": "chains",
        "embodiment": "sawyer",
        "tasks": [TASK],
        "episodes_per_task": args.chains * args.length,
        "chains": args.chains,
        "chain_length": args.length,
        "subtasks": list(SUBTASK_NAMES),
        "image_size": cfg.image_size,
        "static_camera": cfg.static_camera,
        "wrist_camera": cfg.wrist_camera,
        "seed": args.seed,
        "action_noise": args.action_noise,
        "budget": args.budget,
        "max_attempts": args.max_attempts,
        "chain_split": "train (scene seeds of namespace 'train'; evaluation chains use 'eval')",
    }


def plan_chain(spec: dict, i: int, attempt: int) -> dict:
    from trivla_min.sim.chain_tasks import chain_from_seed

    scene_seed = derive_seed(spec["seed"], "chains", "train", i, attempt)
    return chain_from_seed(scene_seed, i, "train", spec["chain_length"])


def pick_instructions(chain: dict) -> list[str]:
    from trivla_min.sim.chain_tasks import train_instructions

    rng = np.random.default_rng(derive_seed(chain["scene_seed"], "instructions"))
    return [train_instructions(s)[int(rng.integers(len(train_instructions(s))))] for s in chain["subtasks"]]


def record_chain(env, spec: dict, chain: dict) -> tuple[dict, list[dict]]:
    """Run the expert on one chain, recording every segment. Returns (chain record, segments)."""
    from trivla_min.experiments.chain_eval import ExpertAgent, run_chain

    agent = ExpertAgent(spec["action_noise"])
    texts = pick_instructions(chain)
    segs: list[dict] = []

    def on_step(k, t, obs, action, env):
        if t == 0:
            segs.append({"rec": {n: [] for n in ds.ARRAYS}, "start_symbolic": env.symbolic()})
        rec = segs[k]["rec"]
        rec["static"].append(obs["static"])
        rec["wrist"].append(obs["wrist"])
        rec["state"].append(obs["state"])
        rec["privileged"].append(env.privileged()["raw_obs"].astype(np.float32))
        rec["sim_state"].append(env.sim_state())
        rec["action"].append(agent.last_clean)  # the clean label (the executed action may be noisy)

    record = run_chain(env, agent, chain, spec["budget"], texts, on_step=on_step)
    for seg, res in zip(segs, record["results"]):
        seg["rec"]["success"] = [False] * (res["steps"] - 1) + [res["success"]]
        seg["arrays"] = {n: np.stack(v) for n, v in seg.pop("rec").items()}
        seg.update(res)
    return record, segs


_ENV: list = []  # one ChainEnv per process (a worker keeps its own)


def _env(spec: dict):
    from trivla_min.sim.chain_scene import ChainEnv

    if not _ENV:
        _ENV.append(ChainEnv(image_size=spec["image_size"], static_camera=spec["static_camera"],
                             wrist_camera=spec["wrist_camera"]))  # fmt: skip
    return _ENV[0]


def make_chain(job: tuple[str, dict, int]) -> dict:
    """Demonstrate chain ``i`` and commit its segments (those not already on disk). A function of
    (spec, i) alone, so chains can be made in any order, by any worker, and resumed."""
    root, spec, i = Path(job[0]), job[1], job[2]
    env, length, failed = _env(spec), spec["chain_length"], []
    for attempt in range(spec["max_attempts"]):
        chain = plan_chain(spec, i, attempt)
        try:
            record, segs = record_chain(env, spec, chain)
        except RuntimeError as e:  # a reset that did not reach its state (never seen so far)
            failed.append({"attempt": attempt, "scene_seed": chain["scene_seed"], "reason": f"reset: {e}"})
            continue
        if record["completed"] == length:
            break
        bad = record["results"][-1]
        failed.append({"attempt": attempt, "scene_seed": chain["scene_seed"], "subtask": bad["subtask"],
                       "reason": bad["reason"], "side_effects": bad["side_effects"]})  # fmt: skip
    else:
        raise RuntimeError(f"the expert failed {spec['max_attempts']} attempts of chain {i} in a row "
                           f"({failed}); raise --max-attempts or --budget")  # fmt: skip
    steps = 0
    for k, seg in enumerate(segs):
        slot = length * i + k
        if (root / ds.episode_dirname(TASK, slot) / "episode.json").exists():
            continue  # committed before an interruption: the same data
        meta = {"instruction": seg["instruction"], "subtask": seg["subtask"], "chain": i, "position": k,
                "chain_subtasks": chain["subtasks"], "chain_slots": [length * i + q for q in range(length)],
                "start_symbolic": seg["start_symbolic"], "initial": chain["initial"],
                "scene_seed": chain["scene_seed"], "seed": chain["scene_seed"], "variation": i,
                "layout": env.layout, "attempt": attempt, "failed_attempts": failed if k == 0 else [],
                "expert_success": True, "embodiment": "sawyer", "family": "chains"}  # fmt: skip
        ds.write_episode(root, TASK, slot, seg["arrays"], meta)
        steps += seg["steps"]
    return {"chain": i, "steps": steps}


def _worker_init(parent_pid: int) -> None:
    from data_tools import make_demos

    make_demos._worker_init(parent_pid)  # MUJOCO_GL, one thread, stop when the parent is gone


def _checked(job):
    from data_tools import make_demos

    make_demos._check_parent()
    return make_chain(job)


def generate(root: Path, spec: dict, log=print, workers: int = 1) -> dict:
    """Complete the dataset at ``root`` (resuming), then write chains.json and index.json.

    ``workers`` > 1 makes chains in that many processes (each chain is a function of the spec and
    its index, so the dataset is the same whatever the number of workers)."""
    import os

    from trivla_min.core.utils import DirLock, spawn_pool

    _prepare_root(root, spec)
    lock = DirLock(root, "make_chain_demos")  # one writer per dataset
    try:
        removed = ds.clean_staging(root)
        if removed:
            log(f"discarded {removed} half-written episode(s) from an interrupted run")
        n, length = spec["chains"], spec["chain_length"]
        done = lambda i: all((root / ds.episode_dirname(TASK, length * i + k) / "episode.json").exists()  # noqa: E731
                             for k in range(length))  # fmt: skip
        todo = [(str(root), spec, i) for i in range(n) if not done(i)]
        log(f"{n - len(todo)}/{n} chains already complete; generating {len(todo)} with {workers} worker(s)")
        t0, steps = time.perf_counter(), 0
        pool = spawn_pool(workers, initializer=_worker_init, initargs=(os.getpid(),)) if workers > 1 and todo else None
        results = pool.imap_unordered(_checked, todo, chunksize=1) if pool else map(make_chain, todo)
        try:
            for j, row in enumerate(results):
                steps += row["steps"]
                if (j + 1) % max(1, len(todo) // 10) == 0 or j + 1 == len(todo):
                    el = time.perf_counter() - t0
                    fps = steps / max(el, 1e-9)
                    log(f"  {j + 1}/{len(todo)} chains, {steps} steps, {el:.0f} s ({fps:.0f} frames/s)")
        finally:
            if pool is not None:
                pool.terminate()
                pool.join()
            while _ENV:
                _ENV.pop().close()
        _write_chain_table(root, spec)
        index = ds.build_index(root)
        index["generation"] = {"new_steps": steps, "seconds": time.perf_counter() - t0, "workers": workers}
        return index
    finally:
        lock.release()


def _write_chain_table(root: Path, spec: dict) -> None:
    length, chains = spec["chain_length"], []
    for i in range(spec["chains"]):
        metas = [read_json(root / ds.episode_dirname(TASK, length * i + k) / "episode.json", what="episode record")
                 for k in range(length)]  # fmt: skip
        starts = np.concatenate([[0], np.cumsum([m["length"] for m in metas])[:-1]]).tolist()
        chains.append({"chain": i, "scene_seed": metas[0]["scene_seed"], "initial": metas[0]["initial"],
                       "subtasks": [m["subtask"] for m in metas], "instructions": [m["instruction"] for m in metas],
                       "slots": [length * i + k for k in range(length)], "starts": starts,
                       "lengths": [m["length"] for m in metas],
                       "failed_attempts": len(metas[0]["failed_attempts"])})  # fmt: skip
    atomic_write_json(root / "chains.json", {"chains": chains, "chain_length": length})


def _prepare_root(root: Path, spec: dict) -> None:
    if (root / "dataset.json").exists():
        old = read_json(root / "dataset.json", what="dataset.json")
        if old.get("format") != ds.FORMAT or old.get("family") != "chains":
            raise SystemExit(f"error: {root} holds something that is not a chain dataset; choose another --out")
        diff = {k: (old.get(k), v) for k, v in spec.items() if old.get(k) != v and k not in _RESUME_NEUTRAL}
        if diff:
            lines = ", ".join(f"{k}: on disk {a!r}, asked {b!r}" for k, (a, b) in diff.items())
            raise SystemExit(f"error: {root} was generated with other settings ({lines}); use a new --out")
        return
    if root.exists() and any(root.iterdir()):
        raise SystemExit(f"error: {root} exists, is not empty and is not a trivla-min dataset; choose another --out")
    root.mkdir(parents=True, exist_ok=True)
    atomic_write_json(root / "dataset.json", spec)


def build_parser() -> argparse.ArgumentParser:
    from trivla_min.experiments.chain_eval import DEFAULT_BUDGET
    from trivla_min.sim.chain_tasks import CHAIN_LENGTH

    p = argparse.ArgumentParser(prog="python -m data_tools.make_chain_demos", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True, help="dataset directory (created or resumed)")
    p.add_argument("--chains", type=int, required=True, help="number of demonstrated chains")
    p.add_argument("--length", type=int, default=CHAIN_LENGTH, help="subtasks per chain (1..5)")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--action-noise", type=float, default=0.0, help="std of noise on executed actions")
    p.add_argument("--budget", type=int, default=DEFAULT_BUDGET, help="expert steps allowed per subtask")
    p.add_argument("--max-attempts", type=int, default=8, help="chain attempts before giving up")
    p.add_argument("--workers", type=int, default=1, help="processes making chains (the data do not depend on it)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    problems = []
    if args.chains < 1:
        problems.append("--chains must be at least 1")
    if not 1 <= args.length <= 5:
        problems.append("--length must be in 1..5")
    if not 0 <= args.action_noise <= 1:
        problems.append("--action-noise must be in [0, 1]")
    if args.budget < 1 or args.max_attempts < 1 or args.workers < 1:
        problems.append("--budget, --max-attempts and --workers must be at least 1")
    if problems:
        print("error: " + "; ".join(problems), file=sys.stderr)
        return 2
    try:
        spec = make_spec(args)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    index = generate(args.out, spec, workers=args.workers)
    g = index["generation"]
    print(f"dataset {args.out}: {spec['chains']} chains, {index['num_episodes']} segments, {index['num_steps']} steps; "
          f"{g['new_steps']} new steps in {g['seconds']:.0f} s; expert success {index['expert_success']:.1%} "
          f"over the segments tried")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
