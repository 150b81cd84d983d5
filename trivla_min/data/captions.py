"""Captions generated from simulator state: the text targets of System 2's vision-language pretraining.

A caption states five facts about one frame, read from MetaWorld's privileged observation (object
and goal positions, hand position, gripper opening) and the frame's place in its episode::

    "open the drawer. the drawer handle is at the front center. the gripper is open.
     the hand is near the drawer handle. the task is half done."

    fact      values                                          source
    task      the task's canonical instruction                episode record
    where     {front, middle, back} x {left, center, right}   object (or goal, for reach) x, y
    gripper   open, closed                                    privileged[3] > 0.6
    hand      at, near, away from (the object)                |hand - object| < 4 cm, < 12 cm
    phase     just started, half done, nearly done           progress t / (L - 1) in thirds

Captions are *training targets* and evaluation labels only: the privileged state they are read from
is never a policy input. Only the canonical instruction appears in captions, so the held-out
paraphrases of :mod:`trivla_min.sim.language` stay unseen.
"""

from __future__ import annotations

import itertools

import numpy as np

from trivla_min.sim.language import canonical_instruction

# What the caption calls the object of each task; tasks not listed say "the object".
OBJECT_NOUNS = {
    "reach": "goal",
    "reach-wall": "goal",
    "push": "puck",
    "push-wall": "puck",
    "push-back": "puck",
    "pick-place": "puck",
    "pick-place-wall": "puck",
    "door-open": "door handle",
    "door-close": "door handle",
    "drawer-open": "drawer handle",
    "drawer-close": "drawer handle",
    "button-press-topdown": "button",
    "button-press": "button",
    "peg-insert-side": "peg",
    "window-open": "window handle",
    "window-close": "window handle",
}
GOAL_IS_OBJECT = frozenset({"reach", "reach-wall"})  # their "object" slot holds an unrelated puck

ROWS = ("front", "middle", "back")  # world y: < 0.65, < 0.78, beyond (front = nearest the robot)
COLS = ("left", "center", "right")  # world x: < -0.05, <= 0.05, beyond
WHERE = tuple(f"{r} {c}" for r in ROWS for c in COLS)
GRIPPER = ("open", "closed")
HAND = ("at", "near", "away from")
PHASE = ("just started", "half done", "nearly done")
FACTS = {"where": WHERE, "gripper": GRIPPER, "hand": HAND, "phase": PHASE}  # the facts that vary in a task

Y_EDGES = (0.65, 0.78)
X_EDGES = (-0.05, 0.05)
GRIPPER_OPEN = 0.6  # privileged[3]: 1.0 fully open, about 0.26-0.4 closed on an object
HAND_EDGES = (0.04, 0.12)  # metres


def object_noun(task: str) -> str:
    return OBJECT_NOUNS.get(task.removesuffix("-v3"), "object")


def object_position(task: str, privileged: np.ndarray) -> np.ndarray:
    """(3,) world position of the caption's object: privileged[4:7], or the goal [36:39] for reach."""
    p = np.asarray(privileged, dtype=np.float64)
    if p.shape[-1] != 39:
        raise ValueError(f"privileged must have 39 entries (MetaWorld's observation), got shape {p.shape}")
    return p[..., 36:39] if task.removesuffix("-v3") in GOAL_IS_OBJECT else p[..., 4:7]


def facts(task: str, privileged: np.ndarray, progress: float) -> dict:
    """The five facts of one frame (see the module docstring)."""
    if not 0.0 <= float(progress) <= 1.0:
        raise ValueError(f"progress must be in [0, 1], got {progress}")
    p = np.asarray(privileged, dtype=np.float64)
    obj = object_position(task, p)
    row = ROWS[int(np.searchsorted(Y_EDGES, obj[1]))]
    col = COLS[int(np.searchsorted(X_EDGES, obj[0], side="right"))]
    dist = float(np.linalg.norm(p[0:3] - obj))
    return {
        "task": canonical_instruction(task),
        "where": f"{row} {col}",
        "gripper": GRIPPER[0] if p[3] > GRIPPER_OPEN else GRIPPER[1],
        "hand": HAND[int(np.searchsorted(HAND_EDGES, dist))],
        "phase": PHASE[min(2, int(float(progress) * 3))],
        "noun": object_noun(task),
    }


CLAUSE_FACTS = ("task", *FACTS)  # a caption is one clause per fact, in this order


def clause(fact: str, value: str, noun: str) -> str:
    """One fact as a sentence: the unit the pretraining loss contrasts (system2.train)."""
    return {
        "task": f"{value}.",
        "where": f"the {noun} is at the {value}.",
        "gripper": f"the gripper is {value}.",
        "hand": f"the hand is {value} the {noun}.",
        "phase": f"the task is {value}.",
    }[fact]


def render(f: dict) -> str:
    """Facts -> caption string: the clauses of CLAUSE_FACTS joined by spaces."""
    return " ".join(clause(k, f[k], f["noun"]) for k in CLAUSE_FACTS)


def caption(task: str, privileged: np.ndarray, progress: float) -> str:
    return render(facts(task, privileged, progress))


def all_captions(task: str) -> list[str]:
    """Every caption a frame of ``task`` can have (9 x 2 x 3 x 3 = 162), in a fixed order."""
    base = {"task": canonical_instruction(task), "noun": object_noun(task)}
    out = []
    for combo in itertools.product(*FACTS.values()):
        out.append(render({**base, **dict(zip(FACTS, combo))}))
    return out


def variants(f: dict, fact: str) -> list[str]:
    """Captions equal to ``f`` except for ``fact``, one per value of it (the true one included)."""
    if fact not in FACTS:
        raise KeyError(f"unknown fact {fact!r}; facts: {list(FACTS)}")
    return [render({**f, fact: v}) for v in FACTS[fact]]
