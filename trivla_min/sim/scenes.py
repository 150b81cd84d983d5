"""Evaluation scenes: held-out object/goal placements, drawn once, seeded, checked disjoint from training.

MetaWorld gives every task 50 placements ("variations", ``metaworld.MT1(task, seed=0)``): a
vector ``rand_vec`` of object and goal positions (metres) drawn from the task's reset space. We
train on variations 0-39 only (:data:`trivla_min.sim.env.TRAIN_VARIATIONS`). Ten held-out variations
are too few to tell two policies apart, so the evaluation protocol (docs/EVALUATION.md) draws
more, the way MetaWorld draws its own:

- **Fresh scenes** (ids 50-99): MetaWorld's own reset draws a placement from the task's reset
  space with the env's generator seeded by ``derive_seed(SCENE_SEED, task, attempt)``, honouring
  the task's own constraints (for example pick-place's goal at least 15 cm from the object), and
  the drawn vector is frozen into a task like MetaWorld's.
- **Disjoint from training, and from each other**: a scene (MetaWorld's variations 40-49
  included) is used for evaluation only if its placement is at least ``d_min`` from every
  training placement and from every scene already chosen, where ``d_min`` is half the median
  distance between a training placement and its nearest other training placement (so a held-out
  scene is never a near copy of a training one, in the task's own scale). A variation 40-49 that
  fails is skipped (the report says which); fresh scenes fill the list to
  :data:`N_EVAL_SCENES`.

For tasks whose placement is one coordinate (drawer-open/close: the drawer's x; window-close: its
y) the 40 training placements cover the range densely (about 5 mm apart): every held-out scene
there interpolates between training ones, by construction of the benchmark. ``python -m
trivla_min.sim.scenes --suite mt10`` prints, per task, ``d_min`` and each scene's distance to
training.
"""

from __future__ import annotations

import pickle
from functools import lru_cache

import numpy as np

from trivla_min.core.utils import derive_seed
from trivla_min.sim.variations import EVAL_VARIATIONS, TRAIN_VARIATIONS, mt1, quiet_metaworld

SCENE_SEED = 0  # fixes which fresh scenes exist, everywhere
PROTOCOL = "trivla_min.sim.scenes v1"  # recorded with every evaluation; bump when the scenes change
N_FRESH = 50  # fresh scene ids 50..99
FIRST_FRESH = 50
N_EVAL_SCENES = 50  # evaluation scenes per task (MetaWorld's held-out that pass + fresh)
MAX_ATTEMPTS = 20_000


def _rand_vec(mt_task) -> np.ndarray:
    return np.asarray(pickle.loads(mt_task.data)["rand_vec"], dtype=np.float64)


def min_distance(task: str) -> float:
    """``d_min`` of a task: half the median nearest-neighbour distance among training placements."""

    vecs = np.stack([_rand_vec(mt1(task).train_tasks[v]) for v in TRAIN_VARIATIONS])
    d = np.linalg.norm(vecs[:, None] - vecs[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    return float(max(0.5 * np.median(d.min(axis=1)), 1e-4))


@lru_cache(maxsize=64)
def _heldout_kept(task: str) -> tuple[tuple[int, ...], tuple[np.ndarray, ...]]:
    """MetaWorld's held-out variations of ``task`` that are disjoint from training (in order), and
    the placements taken so far: every training one plus those kept."""

    variations = mt1(task)
    d_min = min_distance(task)
    taken = [_rand_vec(variations.train_tasks[v]) for v in TRAIN_VARIATIONS]
    kept = []
    for v in EVAL_VARIATIONS:
        vec = _rand_vec(variations.train_tasks[v])
        if min(np.linalg.norm(vec - t) for t in taken) >= d_min:
            taken.append(vec)
            kept.append(int(v))
    return tuple(kept), tuple(taken)


@lru_cache(maxsize=64)
def fresh_tasks(task: str) -> tuple:
    """MetaWorld ``Task`` objects of the fresh scenes 50..99 of ``task`` (cached; about 1 s).

    Each is drawn by MetaWorld's own reset (seeded) and kept only if it is at least ``d_min``
    from every training placement and every scene chosen before it (MetaWorld's held-out
    variations that pass come first)."""
    from metaworld import Task

    quiet_metaworld()
    variations = mt1(task)
    d_min = min_distance(task)
    taken = list(_heldout_kept(task)[1])
    env = variations.train_classes[f"{task}-v3"]()
    env.set_task(variations.train_tasks[0])
    data = pickle.loads(variations.train_tasks[0].data)
    out = []
    try:
        for attempt in range(MAX_ATTEMPTS):
            env._freeze_rand_vec = False
            env.seeded_rand_vec = True
            env.seed(derive_seed(SCENE_SEED, task, "scene", attempt))  # MetaWorld's reset ignores seed=
            env.reset()
            vec = np.asarray(env._last_rand_vec, dtype=np.float64).copy()
            if min(np.linalg.norm(vec - t) for t in taken) < d_min:
                continue
            taken.append(vec)
            out.append(Task(env_name=variations.train_tasks[0].env_name, data=pickle.dumps({**data, "rand_vec": vec})))
            if len(out) == N_FRESH:
                break
        else:
            raise RuntimeError(
                f"{task}: only {len(out)} of {N_FRESH} fresh scenes at least {d_min:.4f} m from training "
                f"after {MAX_ATTEMPTS} draws; the task's reset space is too small for this many"
            )
    finally:
        env.close()
    return tuple(out)


def scene_task(task: str, scene: int):
    """The MetaWorld ``Task`` of scene id ``scene``: 0-49 MetaWorld's variations, 50-99 fresh."""

    if 0 <= scene < FIRST_FRESH:
        return mt1(task).train_tasks[scene]
    if FIRST_FRESH <= scene < FIRST_FRESH + N_FRESH:
        return fresh_tasks(task)[scene - FIRST_FRESH]
    raise ValueError(f"scene must be in 0..{FIRST_FRESH + N_FRESH - 1}, got {scene!r}")


@lru_cache(maxsize=64)
def eval_scenes(task: str) -> tuple[int, ...]:
    """The task's evaluation scene ids, in order: MetaWorld's held-out variations (40-49) that are
    disjoint from training, then fresh ones, :data:`N_EVAL_SCENES` in all."""
    kept = list(_heldout_kept(task)[0])
    fresh = list(range(FIRST_FRESH, FIRST_FRESH + N_EVAL_SCENES - len(kept)))
    return tuple(kept + fresh)


def scene_report(task: str) -> dict:
    """``d_min``, the evaluation scenes and each one's distance to the nearest training placement."""

    train = np.stack([_rand_vec(mt1(task).train_tasks[v]) for v in TRAIN_VARIATIONS])
    scenes = eval_scenes(task)
    dist = [float(np.linalg.norm(train - _rand_vec(scene_task(task, s)), axis=1).min()) for s in scenes]
    return {
        "task": task,
        "d_min": min_distance(task),
        "scenes": list(scenes),
        "skipped_heldout_variations": [v for v in EVAL_VARIATIONS if v not in scenes],
        "min_distance_to_training": dist,
    }
