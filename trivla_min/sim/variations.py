"""MetaWorld's task variations, fixed once: which 50 placements exist per task, and the split.

``metaworld.MT1(name, seed)`` draws 50 goal/object placements ("variations") per task. We fix the
seed (:data:`VARIATION_SEED`) so the 50 are the same everywhere and split them:
:data:`TRAIN_VARIATIONS` (0-39) for demonstrations, :data:`EVAL_VARIATIONS` (40-49) held out;
ids 50-99 (up to :data:`N_SCENES`) are fresh held-out scenes (trivla_min.sim.scenes).
"""

from __future__ import annotations

import warnings
from functools import lru_cache

VARIATION_SEED = 0  # seed of metaworld.MT1: fixes which 50 variations exist for every task
N_VARIATIONS = 50  # MetaWorld's own; scene ids 50..99 are fresh held-out ones (trivla_min.sim.scenes)
N_SCENES = 100
TRAIN_VARIATIONS = tuple(range(0, 40))
EVAL_VARIATIONS = tuple(range(40, 50))


def quiet_metaworld():
    # The scripted experts warn "Constant(s) may be too high" on most steps.
    warnings.filterwarnings("ignore", message=r".*Constant\(s\) may be too high.*")
    warnings.filterwarnings("ignore", category=DeprecationWarning, module=r"gymnasium.*")


@lru_cache(maxsize=64)
def mt1(task: str):
    """The 50 variations of one task (cached: building them takes about 0.7 s)."""
    quiet_metaworld()
    import metaworld

    return metaworld.MT1(f"{task}-v3", seed=VARIATION_SEED)
