"""Generate the pretraining corpus for System 2 and System 3: 47 MetaWorld tasks, varied behaviour.

    python -m data_tools.make_corpus --out data/corpus_mt50                 # the default corpus
    python -m data_tools.make_corpus --out data/c --episodes-per-task 2 --tasks reach,push   # tiny

Why a corpus: TriVLA's System 2 (a VLM pretrained on internet image-text) and System 3 (SVD
fine-tuned on hundreds of thousands of human and robot videos) bring knowledge from data far
broader than the policy's demonstrations. This is the simulator-scale analogue: every MetaWorld
task except three kept out for a transfer test (``TRANSFER_TASKS``: dial-turn, hammer,
shelf-place, one per difficulty, each with an object no other task has), on TRAINING variations
only (0-39; 40-49 stay unseen by every model), with a spread of behaviour so that the video model
sees varied dynamics, not one expert trajectory per scene:

    slot % 8   behaviour      what runs
    0          expert         the scripted expert, clean
    1          noise0.1       expert + N(0, 0.1) on the executed action
    2, 5       noise0.3       expert + N(0, 0.3)
    3          offset_start   10-30 steps of a random drift first, then the expert (noise 0.1)
    4          perturbed      expert (noise 0.1) with a random 8-20 step push at a random time
    6          partial        the expert for 15-60 steps, then undirected motion: a failed attempt
    7          explore        undirected motion near the object (smoothed random targets)

Unlike ``make_demos`` (demonstrations: successful expert episodes only, clean action labels),
every corpus episode is kept, successful or not, and ``action.npy`` holds the EXECUTED action
(what the video model's clips show). Each episode's meta records ``behaviour`` and
``succeeded``; the index copies both. The object position used to steer undirected motion is
simulator truth, used here to generate data only: no policy ever sees it.

Instructions come from each task's training phrasings (never the held-out ones). The format is
the project's dataset format (docs/DATASET.md): crash-safe and resumable exactly like make_demos
(kill it at any moment, rerun the same command, get the same corpus), and ``data_tools.inspect``
reports it like any dataset.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from data_tools import make_demos as md
from trivla_min.core.utils import derive_seed
from trivla_min.data import dataset as ds
from trivla_min.sim.tasks import MT10, MT50

TRANSFER_TASKS = ("dial-turn", "hammer", "shelf-place")  # kept out of the corpus entirely
CORPUS_TASKS = tuple(t for t in MT50 if t not in TRANSFER_TASKS)
assert not set(TRANSFER_TASKS) & set(MT10), "transfer tasks must not be MT10 tasks"

BEHAVIOURS = ("expert", "noise0.1", "noise0.3", "offset_start", "perturbed", "noise0.3", "partial", "explore")
BLOCK = 11  # slots per task per round of generation: every 11 x 47 episodes cover all tasks
DEFAULTS = {"episodes_per_task": 44, "max_steps": 150, "post_success_steps": 10, "explore_steps": 90}


def behaviour_of(slot: int) -> str:
    return BEHAVIOURS[slot % len(BEHAVIOURS)]


def plan(spec: dict, task: str, slot: int) -> tuple[int, int]:
    """(training variation, episode seed) of a slot: a pure function of the spec."""
    from trivla_min.sim.variations import TRAIN_VARIATIONS

    perm = np.random.default_rng(derive_seed(spec["seed"], task, "variations")).permutation(TRAIN_VARIATIONS)
    return int(perm[slot % len(perm)]), derive_seed(spec["seed"], task, slot)


class Wander:
    """Undirected, smooth motion near the object: a proportional move toward a random target
    (object position + an offset redrawn every 15-30 steps) plus Ornstein-Uhlenbeck noise, with
    the gripper toggled now and then."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.noise = np.zeros(3)
        self.target_left = 0
        self.target = np.zeros(3)
        self.grip = -1.0

    def action(self, hand: np.ndarray, obj: np.ndarray) -> np.ndarray:
        r = self.rng
        if self.target_left <= 0:
            self.target = obj + r.uniform([-0.12, -0.12, 0.0], [0.12, 0.12, 0.15])
            self.target_left = int(r.integers(15, 31))
            if r.random() < 0.4:
                self.grip = -self.grip
        self.target_left -= 1
        self.noise = 0.8 * self.noise + r.normal(0, 0.25, 3)
        move = np.clip(8.0 * (self.target - hand) + self.noise, -1, 1)
        return np.concatenate([move, [self.grip]]).astype(np.float32)


def run_corpus_episode(env, spec: dict, task: str, slot: int, instruction: str) -> tuple[bool, dict]:
    """One corpus episode of ``behaviour_of(slot)``; returns (reached success, arrays)."""
    variation, seed = plan(spec, task, slot)
    behaviour = behaviour_of(slot)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(variation=variation, seed=seed, instruction=instruction)
    noise = {"noise0.1": 0.1, "noise0.3": 0.3, "offset_start": 0.1, "perturbed": 0.1}.get(behaviour, 0.0)
    drift_until = int(rng.integers(10, 31)) if behaviour == "offset_start" else 0
    push_at = int(rng.integers(10, 61)) if behaviour == "perturbed" else -1
    push_len, push_dir = int(rng.integers(8, 21)), rng.normal(0, 1, 3)
    push_dir = push_dir / (np.linalg.norm(push_dir) + 1e-9)
    give_up_at = int(rng.integers(15, 61)) if behaviour == "partial" else None
    length = spec["explore_steps"] if behaviour == "explore" else spec["max_steps"]
    wander = Wander(rng)
    rec = {k: [] for k in ds.ARRAYS}
    success_at = None
    for t in range(length):
        for k in ("static", "wrist", "state"):
            rec[k].append(obs[k])
        priv = env.privileged()
        rec["privileged"].append(priv["raw_obs"].astype(np.float32))
        rec["sim_state"].append(env.sim_state())
        hand, obj = priv["raw_obs"][0:3], priv["object_pos"]
        undirected = behaviour == "explore" or t < drift_until or (give_up_at is not None and t >= give_up_at)
        if undirected:
            action = wander.action(hand, obj)
        else:
            action = env.expert_action().astype(np.float32)
            if noise > 0:
                action[:3] = action[:3] + rng.normal(0, noise, 3)
            if push_at <= t < push_at + push_len:
                action[:3] = 0.8 * push_dir
        action = np.clip(action, -1, 1).astype(np.float32)
        obs, _, success, truncated, _ = env.step(action)
        rec["action"].append(action)
        rec["success"].append(success)
        if success and success_at is None:
            success_at = t
        if success_at is not None and not undirected and t - success_at >= spec["post_success_steps"]:
            break
        if truncated:
            break
    return success_at is not None, {k: np.stack(v) for k, v in rec.items()}


def make_corpus_episode(job: tuple[str, dict, str, int]) -> dict:
    """Worker: produce and commit one corpus slot (kept whether or not it succeeds)."""
    root, spec, task, slot = job
    from trivla_min.sim.language import train_instructions

    env = md._env_for(task, spec)
    t0 = time.perf_counter()
    variation, seed = plan(spec, task, slot)
    phrasings = train_instructions(task)
    instruction = phrasings[int(np.random.default_rng(seed).integers(len(phrasings)))]
    ok, arrays = run_corpus_episode(env, spec, task, slot, instruction)
    meta = {
        "instruction": instruction,
        "variation": variation,
        "seed": seed,
        "attempt": 0,
        "failed_attempts": [],
        "expert_success": False,  # not an expert demonstration; see "succeeded"
        "behaviour": behaviour_of(slot),
        "succeeded": bool(ok),
        "embodiment": "sawyer",
        "family": "metaworld",
    }
    ds.write_episode(root, task, slot, arrays, meta, before_commit=md._check_parent)
    return {"task": task, "slot": slot, "steps": len(arrays["action"]), "failed": 0,
            "seconds": time.perf_counter() - t0}  # fmt: skip


def make_spec(args: argparse.Namespace, tasks: list[str]) -> dict:
    from trivla_min.sim.env import EnvConfig

    cfg = EnvConfig(image_size=args.image_size, max_steps=args.max_steps)  # validates
    return {
        "format": ds.FORMAT,
        "version": ds.VERSION,
        "kind": "corpus",
        "family": "metaworld",
        "embodiment": "sawyer",
        "tasks": tasks,
        "transfer_tasks_kept_out": list(TRANSFER_TASKS),
        "episodes_per_task": args.episodes_per_task,
        "image_size": cfg.image_size,
        "static_camera": cfg.static_camera,
        "wrist_camera": cfg.wrist_camera,
        "seed": args.seed,
        "behaviours": list(BEHAVIOURS),
        "action_label": "executed action (not the clean expert action)",
        "max_steps": args.max_steps,
        "post_success_steps": DEFAULTS["post_success_steps"],
        "explore_steps": DEFAULTS["explore_steps"],
        "variation_split": "train (0-39); 40-49 are held out for evaluation",
    }


def subset(src: Path, dst: Path, episodes_per_task: int) -> dict:
    """A corpus of the first ``episodes_per_task`` slots of every task of ``src`` (hard links, no
    copy): a complete dataset of its own, usable while ``src`` is still being generated (every
    round of BLOCK slots covers all tasks). Returns its index."""
    import os

    spec = ds.read_spec(src)
    if episodes_per_task > spec["episodes_per_task"]:
        raise ValueError(f"{src} has {spec['episodes_per_task']} slots per task, asked for {episodes_per_task}")
    missing = [
        ds.episode_dirname(t, s)
        for t in spec["tasks"]
        for s in range(episodes_per_task)
        if not (src / ds.episode_dirname(t, s) / "episode.json").is_file()
    ]
    if missing:
        raise ValueError(f"{src} has not generated {len(missing)} of those episodes yet (first: {missing[0]})")
    new = dict(spec, episodes_per_task=episodes_per_task, subset_of=str(src.resolve()))
    md.prepare_root(dst, new)
    for t in spec["tasks"]:
        for s in range(episodes_per_task):
            a, b = src / ds.episode_dirname(t, s), dst / ds.episode_dirname(t, s)
            if (b / "episode.json").is_file():
                continue
            b.mkdir(parents=True, exist_ok=True)
            for f in a.iterdir():
                if not (b / f.name).exists():
                    os.link(f, b / f.name)
    return ds.build_index(dst)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m data_tools.make_corpus", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True, help="corpus directory (created or resumed)")
    p.add_argument("--tasks", help="comma-separated subset (default: the 47 corpus tasks)")
    p.add_argument("--episodes-per-task", type=int, default=DEFAULTS["episodes_per_task"])
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-steps", type=int, default=DEFAULTS["max_steps"])
    p.add_argument("--subset-of", type=Path, help="link the first --episodes-per-task slots of this corpus")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from trivla_min.sim.tasks import resolve_tasks

    if args.subset_of:
        try:
            index = subset(args.subset_of, args.out, args.episodes_per_task)
        except (ValueError, ds.DatasetError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        print(f"corpus subset {args.out}: {index['num_episodes']} episodes, {index['num_steps']} steps")
        return 0

    try:
        tasks = resolve_tasks(None, args.tasks) if args.tasks else list(CORPUS_TASKS)
        kept_out = sorted(set(tasks) & set(TRANSFER_TASKS))
        if kept_out:
            raise ValueError(f"{kept_out} are kept out of the corpus for the transfer test")
        if args.episodes_per_task < 1 or args.workers < 1:
            raise ValueError("--episodes-per-task and --workers must be at least 1")
        spec = make_spec(args, tasks)
    except (KeyError, ValueError) as e:
        print(f"error: {e.args[0] if e.args else e}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    index = md.generate(args.out, spec, workers=args.workers, worker=make_corpus_episode, block=BLOCK)
    by = {}
    for e in index["episodes"]:
        b = by.setdefault(e["behaviour"], [0, 0])
        b[0] += 1
        b[1] += e["succeeded"]
    print(f"corpus {args.out}: {index['num_episodes']} episodes, {index['num_steps']} steps "
          f"({time.perf_counter() - t0:.0f} s this run)")  # fmt: skip
    for b, (n, ok) in sorted(by.items()):
        print(f"  {b:<13} {n:>5} episodes, reached success {ok / n:.0%}")
    return 0


if __name__ == "__main__":
    from trivla_min.cli import run_command

    sys.exit(run_command(main))
