"""Generate scripted-expert demonstrations as a trivla-min dataset.

    python -m data_tools.make_demos --suite mt10 --episodes-per-task 5 --out data/mt10
    python -m data_tools.make_demos --tasks reach,drawer-open --episodes-per-task 2 --out data/x

Each (task, slot) is one episode. Slot j of a task runs the MetaWorld expert on training
variations only; attempt k of slot j uses variation ``perm[(j + k * N) % 40]`` of a per-task
permutation drawn from ``--seed`` and episode seed ``derive_seed(seed, task, j + k * N)``. Failed
attempts (no success within ``--max-steps``) are dropped and recorded in the episode that
follows, so the dataset states how many episodes were tried. Everything is a function of the
command line: kill the run at any moment, rerun the same command, and it skips the episodes
that are complete, discards half-written ones and produces exactly the same dataset. A rerun
checks every complete episode in full first (sha256 of each array) and regenerates a damaged
one, naming it; one make_demos at a time writes a dataset (``DIR/.lock``; a second refuses,
naming the first's pid).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from trivla_min.core.utils import (
    LOCK_NAME,
    DirLock,
    atomic_write_json,
    derive_seed,
    progress,
    read_json_object,
    spawn_pool,
)
from trivla_min.data import dataset as ds

DEFAULTS = {"max_steps": 300, "post_success_steps": 5, "max_attempts": 8}


def plan_attempt(spec: dict, task: str, slot: int, attempt: int) -> tuple[int, int]:
    """(variation, episode seed) of attempt ``attempt`` of ``slot``; pure function of the spec."""
    from trivla_min.sim.variations import EVAL_VARIATIONS, TRAIN_VARIATIONS

    pool = EVAL_VARIATIONS if spec.get("evaluation_only") else TRAIN_VARIATIONS
    perm = np.random.default_rng(derive_seed(spec["seed"], task, "variations")).permutation(pool)
    i = slot + attempt * spec["episodes_per_task"]
    return int(perm[i % len(perm)]), derive_seed(spec["seed"], task, i)


def run_expert_episode(env, spec: dict, variation: int, seed: int, instruction: str) -> tuple[bool, dict]:
    """One expert episode; returns (success, arrays). With ``action_noise`` > 0 the executed
    action is the expert's plus Gaussian noise, while the recorded label stays the clean
    expert action (DART-style)."""
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(variation=variation, seed=seed, instruction=instruction)
    rec = {k: [] for k in ds.ARRAYS}
    success_at = None
    for t in range(spec["max_steps"]):
        rec["static"].append(obs["static"])
        rec["wrist"].append(obs["wrist"])
        rec["state"].append(obs["state"])
        rec["privileged"].append(env.privileged()["raw_obs"].astype(np.float32))
        rec["sim_state"].append(env.sim_state())
        action = env.expert_action()
        executed = action
        if spec["action_noise"] > 0:
            executed = np.clip(action + rng.normal(0, spec["action_noise"], 4), -1, 1).astype(np.float32)
        obs, _, success, truncated, _ = env.step(executed)
        rec["action"].append(action)
        rec["success"].append(success)
        if success and success_at is None:
            success_at = t
        if success_at is not None and t - success_at >= spec["post_success_steps"]:
            break
        if truncated:
            break
    arrays = {k: np.stack(v) for k, v in rec.items()}
    return success_at is not None, arrays


# One env per task per worker process, kept between jobs of the same task.
_ENVS: dict = {}


def _env_for(task: str, spec: dict):
    from trivla_min.sim.env import EnvConfig, make_env

    if task not in _ENVS:
        for other in list(_ENVS):
            _ENVS.pop(other).close()
        cfg = EnvConfig(
            image_size=spec["image_size"],
            static_camera=spec["static_camera"],
            wrist_camera=spec["wrist_camera"],
            max_steps=spec["max_steps"],
        )
        _ENVS[task] = make_env(task, config=cfg)
    return _ENVS[task]


def make_episode(job: tuple[str, dict, str, int]) -> dict:
    """Worker: produce and commit one episode slot. Returns a summary row."""
    root, spec, task, slot = job
    from trivla_min.sim.language import train_instructions

    env = _env_for(task, spec)
    failed = []
    t0 = time.perf_counter()
    for attempt in range(spec["max_attempts"]):
        variation, seed = plan_attempt(spec, task, slot, attempt)
        phrasings = train_instructions(task)
        instruction = phrasings[int(np.random.default_rng(seed).integers(len(phrasings)))]
        ok, arrays = run_expert_episode(env, spec, variation, seed, instruction)
        if ok:
            meta = {
                "instruction": instruction,
                "variation": variation,
                "seed": seed,
                "attempt": attempt,
                "failed_attempts": failed,
                "expert_success": True,
                "embodiment": "sawyer",
                "family": "metaworld",
            }
            ds.write_episode(root, task, slot, arrays, meta, before_commit=_check_parent)
            return {"task": task, "slot": slot, "steps": len(arrays["action"]), "failed": len(failed),
                    "seconds": time.perf_counter() - t0}  # fmt: skip
        failed.append({"variation": variation, "seed": seed, "steps": len(arrays["action"])})
    raise RuntimeError(
        f"the {task} expert failed {spec['max_attempts']} attempts in a row for slot {slot} "
        f"(variations {[f['variation'] for f in failed]}); raise --max-steps or --max-attempts"
    )


_PARENT_PID: int | None = None


def _check_parent():
    """A worker whose parent was killed stops instead of committing more episodes."""
    if _PARENT_PID is not None and os.getppid() != _PARENT_PID:
        raise SystemExit("make_demos worker: the parent process is gone; stopping")


def _worker_init(parent_pid: int | None = None):
    global _PARENT_PID
    _PARENT_PID = parent_pid
    os.environ.setdefault("MUJOCO_GL", "egl")
    # One thread per worker: the workers are the parallelism.
    os.environ["OMP_NUM_THREADS"] = "1"


def make_spec(args: argparse.Namespace, tasks: list[str]) -> dict:
    """The dataset spec of a command line (its parsed ``args``)."""
    return dataset_spec(tasks, args.episodes_per_task, image_size=args.image_size, seed=args.seed,
                        action_noise=args.action_noise, max_steps=args.max_steps,
                        post_success_steps=args.post_success_steps, max_attempts=args.max_attempts,
                        probe_set=getattr(args, "probe_set", False))  # fmt: skip


def dataset_spec(
    tasks: list[str],
    episodes_per_task: int,
    image_size: int = 64,
    seed: int = 0,
    action_noise: float = 0.0,
    max_steps: int = DEFAULTS["max_steps"],
    post_success_steps: int = DEFAULTS["post_success_steps"],
    max_attempts: int = DEFAULTS["max_attempts"],
    probe_set: bool = False,
) -> dict:
    """What a dataset holds, written to its spec.json and checked on every resume and load."""
    from trivla_min.sim.env import EnvConfig

    cfg = EnvConfig(image_size=image_size, max_steps=max_steps)  # validates
    spec = {
        "format": ds.FORMAT,
        "version": ds.VERSION,
        "family": "metaworld",
        "embodiment": "sawyer",
        "tasks": list(tasks),
        "episodes_per_task": episodes_per_task,
        "image_size": cfg.image_size,
        "static_camera": cfg.static_camera,
        "wrist_camera": cfg.wrist_camera,
        "seed": seed,
        "action_noise": action_noise,
        "max_steps": max_steps,
        "post_success_steps": post_success_steps,
        "max_attempts": max_attempts,
        "variation_split": "train (0-39); 40-49 are held out for evaluation",
    }
    if probe_set:
        # held-out scenes for probes (System 2/3 prior tests): NEVER a training set; the trainers refuse it
        spec["evaluation_only"] = True
        spec["variation_split"] = "held-out variations 40-49 only: an evaluation/probe set, never train on it"
    return spec


# Settings that may differ between a run and its resume without changing the data.
_RESUME_NEUTRAL = {"workers"}


def prepare_root(root: Path, spec: dict) -> None:
    """Create ``root`` with its dataset.json, or check that an existing one asks the same."""
    check_out(root)
    if (root / "dataset.json").exists():
        try:
            old = read_json_object(root / "dataset.json", what="dataset.json")
        except ValueError as e:
            raise SystemExit(f"error: {e}; choose another --out") from None
        if old.get("format") != ds.FORMAT:
            raise SystemExit(f"error: {root} holds something that is not a {ds.FORMAT} dataset; choose another --out")
        diff = {k: (old.get(k), v) for k, v in spec.items() if old.get(k) != v and k not in _RESUME_NEUTRAL}
        if diff:
            lines = ", ".join(f"{k}: on disk {a!r}, asked {b!r}" for k, (a, b) in diff.items())
            raise SystemExit(f"error: {root} was generated with other settings ({lines}); use a new --out")
        return
    root.mkdir(parents=True, exist_ok=True)
    atomic_write_json(root / "dataset.json", spec)


def check_out(root: Path) -> None:
    """Refuse an ``--out`` that is a file, or a non-empty directory that is not a dataset."""
    if root.exists() and not root.is_dir():
        raise SystemExit(f"error: --out {root} is a file, not a directory; choose another --out")
    if root.is_dir() and not (root / "dataset.json").exists() and any(p.name != LOCK_NAME for p in root.iterdir()):
        raise SystemExit(f"error: {root} exists, is not empty and is not a trivla-min dataset; choose another --out")


def repair_damaged(root: Path, spec: dict, log=print) -> list[str]:
    """Check every committed episode in full (sha256 of every array, finite state/action);
    move each damaged one out of the dataset, naming it, so that it is generated again (every
    episode is a pure function of the spec) and never reaches the index's statistics."""
    damaged = []
    for task in spec["tasks"]:
        for slot in range(spec["episodes_per_task"]):
            d = root / ds.episode_dirname(task, slot)
            if not d.exists():
                continue
            try:
                ds.check_episode(root, task, slot, spec, checksums=True)
            except ds.DatasetError as e:
                log(f"damaged episode {d}: {str(e).split(': ', 1)[-1].split(';')[0]}; regenerating it")
                trash = root / ".staging" / f"damaged-{task}-{slot:04d}-{os.getpid()}"
                trash.parent.mkdir(exist_ok=True)
                os.rename(d, trash)
                shutil.rmtree(trash, ignore_errors=True)
                damaged.append(str(d))
    return damaged


def generate(
    root: Path, spec: dict, workers: int = 2, log=print, quiet: bool = False, worker=None, block: int = 0
) -> dict:
    """Complete the dataset at ``root`` (resuming), then write and return its index.

    ``worker(job) -> row`` produces and commits one (task, slot) episode; default
    :func:`make_episode` (data_tools.make_corpus passes its own). ``block`` > 0 orders the work
    in blocks of that many slots per task, so an interrupted run has covered every task."""
    worker = worker or make_episode
    root = Path(root)
    check_out(root)  # before the lock file lands in someone else's directory
    lock = DirLock(root, "make_demos")  # one writer per dataset: a second one refuses, naming this pid
    try:
        return _generate_locked(root, spec, workers, log, quiet, worker, block)
    finally:
        lock.release()


def _generate_locked(root: Path, spec: dict, workers: int, log, quiet: bool, worker, block: int = 0) -> dict:
    prepare_root(root, spec)
    removed = ds.clean_staging(root)
    if removed:
        log(f"discarded {removed} half-written episode(s) from an interrupted run")
    repair_damaged(root, spec, log)
    todo = [
        (str(root), spec, task, slot)
        for task in spec["tasks"]
        for slot in range(spec["episodes_per_task"])
        if not (root / ds.episode_dirname(task, slot) / "episode.json").exists()
    ]
    if block:  # slots in blocks of ``block`` per task, task by task: any prefix covers every task
        todo.sort(key=lambda job: (job[3] // block, spec["tasks"].index(job[2]), job[3]))
    total = len(spec["tasks"]) * spec["episodes_per_task"]
    log(f"{total - len(todo)}/{total} episodes already complete; generating {len(todo)} with {workers} worker(s)")
    t0 = time.perf_counter()
    steps = done = 0
    if todo:
        bar = progress(total=len(todo), desc="episodes", disable=quiet if quiet else None)
        report_every = max(1, len(todo) // 10)  # plain progress lines when there is no terminal
        if workers <= 1:
            _worker_init()
            results = map(worker, todo)
            pool = None
        else:
            pool = spawn_pool(workers, initializer=_worker_init, initargs=(os.getpid(),))
            results = pool.imap_unordered(worker, todo, chunksize=1)
        try:
            for row in results:
                steps += row["steps"]
                done += 1
                bar.update(1)
                fps = steps / (time.perf_counter() - t0)
                bar.set_postfix(task=row["task"], fps=f"{fps:.0f}")
                if bar.disable and not quiet and (done % report_every == 0 or done == len(todo)):
                    log(f"  {done}/{len(todo)} episodes ({row['task']}), {fps:.0f} frames/s")
        finally:
            bar.close()
            if pool is not None:
                pool.terminate()
                pool.join()
            for env in list(_ENVS.values()):
                env.close()
            _ENVS.clear()
    elapsed = time.perf_counter() - t0
    index = ds.build_index(root)
    index["generation"] = {"new_steps": steps, "seconds": elapsed, "workers": workers}
    if steps:
        log(f"generated {steps} steps in {elapsed:.1f} s ({steps / elapsed:.0f} frames/s, {workers} worker(s))")
    return index


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m data_tools.make_demos", description=__doc__.split("\n\n")[0])
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--suite", help="mt10, mt50, easy, middle or hard")
    g.add_argument("--tasks", help="comma-separated task names, e.g. reach,drawer-open")
    p.add_argument("--episodes-per-task", type=int, required=True)
    p.add_argument("--out", type=Path, required=True, help="dataset directory (created or resumed)")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--action-noise", type=float, default=0.0, help="std of noise on executed actions")
    p.add_argument("--max-steps", type=int, default=DEFAULTS["max_steps"])
    p.add_argument("--post-success-steps", type=int, default=DEFAULTS["post_success_steps"])
    p.add_argument("--max-attempts", type=int, default=DEFAULTS["max_attempts"])
    p.add_argument(
        "--probe-set", action="store_true", help="held-out variations 40-49 only: a probe set trainers refuse"
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from trivla_min.sim.tasks import resolve_tasks

    try:
        tasks = resolve_tasks(args.suite, args.tasks)
    except (KeyError, ValueError) as e:
        print(f"error: {e.args[0]}", file=sys.stderr)
        return 2
    least = {"--episodes-per-task": (args.episodes_per_task, 1), "--workers": (args.workers, 1),
             "--max-steps": (args.max_steps, 1), "--post-success-steps": (args.post_success_steps, 0),
             "--max-attempts": (args.max_attempts, 1)}  # fmt: skip
    for flag, (value, low) in least.items():
        if value < low:
            print(f"error: {flag} must be at least {low}, got {value}", file=sys.stderr)
            return 2
    most = {"--episodes-per-task": (args.episodes_per_task, ds.MAX_EPISODES_PER_TASK), "--workers": (args.workers, 256),
            "--max-attempts": (args.max_attempts, 1000)}  # fmt: skip
    for flag, (value, high) in most.items():  # stated maxima, before anything is sized by them
        if value > high:
            print(f"error: {flag} must be at most {high}, got {value}", file=sys.stderr)
            return 2
    if not 0 <= args.action_noise <= 1:
        print(f"error: --action-noise must be in [0, 1], got {args.action_noise}", file=sys.stderr)
        return 2
    try:
        spec = make_spec(args, tasks)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.episodes_per_task > 40 and args.action_noise == 0:
        print("warning: more episodes per task than the 40 training variations with --action-noise 0: "
              "some episodes will repeat exactly", file=sys.stderr)  # fmt: skip
    try:
        index = generate(args.out, spec, workers=args.workers)
    except (ValueError, RuntimeError) as e:  # a damaged dataset (DatasetError), a held lock, an unusable --out
        print(f"error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # stdout closed (`| head`): cli.run_command ends quietly
        raise
    except OSError as e:
        print(f"error: --out {args.out}: cannot write the dataset there ({e.strerror or e}: {e.filename})",
              file=sys.stderr)  # fmt: skip
        return 2
    print(
        f"dataset {args.out}: {index['num_episodes']} episodes, {index['num_steps']} steps, "
        f"expert success {index['expert_success']:.1%} over the episodes tried"
    )
    return 0


def chapter_dataset(
    tasks: list[str] | str, episodes_per_task: int, out: str | os.PathLike, workers: int = 2, probe_set: bool = False
) -> Path:
    """The demonstrations a chapter works on, found or made in one call (every chapter uses this).

    ``$TRIVLA_DATA``, when set, names a dataset to use instead (it must be complete: its
    index.json present). Otherwise ``OUT/demos_<tasks or suite>_e<episodes>``, generated here by the same function as
    ``python -m data_tools.make_demos --tasks ... --episodes-per-task ... --out ...``
    (:func:`generate`), which returns at once when the dataset is already complete and resumes one
    that a kill left half made; a chapter therefore never depends on another chapter having run.
    ``tasks``: names or a suite (``"mt10"``). ``probe_set``: the held-out variations 40-49 only
    (``make_demos --probe-set``: scenes no trainer and no shipped checkpoint has seen; trainers
    refuse such a set), in ``OUT/demos_<...>_e<episodes>_probe``."""
    given = os.environ.get("TRIVLA_DATA")
    if given:
        if not (Path(given) / "index.json").is_file():
            raise SystemExit(f"TRIVLA_DATA={given}: not a complete dataset (index.json missing)")
        return Path(given)
    from trivla_min.sim.tasks import SUITES, resolve_tasks

    suite = isinstance(tasks, str) and tasks.strip().lower() in SUITES
    task_list = resolve_tasks(suite=tasks) if suite else resolve_tasks(tasks=tasks)
    label = tasks.strip().lower() if suite else "-".join(task_list) if len(task_list) <= 3 else f"{len(task_list)}tasks"
    data = Path(out) / f"demos_{label}_e{episodes_per_task}{'_probe' if probe_set else ''}"
    generate(data, dataset_spec(task_list, episodes_per_task, probe_set=probe_set), workers=workers)
    return data


if __name__ == "__main__":
    from trivla_min.cli import run_command

    sys.exit(run_command(main))
