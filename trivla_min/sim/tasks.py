"""Task names, suites and difficulty groups.

MetaWorld v3 has 50 tasks. Names are accepted with or without the ``-v3`` suffix and are
stored without it. The difficulty split is Seo et al.'s (also used by LeRobot and 3D Diffusion
Policy); its "hard" group is their hard plus very hard (28 easy, 11 middle, 11 hard, as TriVLA's
Table 3 counts them).

A task belongs to a *task family* ("metaworld" here); the family decides which environment
class builds it (see :func:`trivla_min.sim.env.make_env`). A second family (the CALVIN-style task
set planned later) registers its own names and suites in :data:`FAMILIES` without touching the
MetaWorld code.
"""

from __future__ import annotations

import difflib

EASY = (
    "button-press", "button-press-topdown", "button-press-topdown-wall", "button-press-wall",
    "coffee-button", "dial-turn", "door-close", "door-lock", "door-open", "door-unlock",
    "drawer-close", "drawer-open", "faucet-close", "faucet-open", "handle-press",
    "handle-press-side", "handle-pull", "handle-pull-side", "lever-pull", "plate-slide",
    "plate-slide-back", "plate-slide-back-side", "plate-slide-side", "reach", "reach-wall",
    "window-close", "window-open", "peg-unplug-side",
)  # fmt: skip
MIDDLE = (
    "basketball", "bin-picking", "box-close", "coffee-pull", "coffee-push", "hammer",
    "peg-insert-side", "push-wall", "soccer", "sweep", "sweep-into",
)  # fmt: skip
HARD = (
    "assembly", "hand-insert", "pick-out-of-hole", "pick-place", "push", "push-back",
    "shelf-place", "disassemble", "stick-pull", "stick-push", "pick-place-wall",
)  # fmt: skip
MT10 = (
    "reach", "push", "pick-place", "door-open", "drawer-open", "drawer-close",
    "button-press-topdown", "peg-insert-side", "window-open", "window-close",
)  # fmt: skip
MT50 = tuple(sorted(EASY + MIDDLE + HARD))

SUITES: dict[str, tuple[str, ...]] = {
    "mt10": MT10,
    "mt50": MT50,
    "easy": EASY,
    "middle": MIDDLE,
    "hard": HARD,
}

DIFFICULTY: dict[str, str] = {
    **{t: "easy" for t in EASY},
    **{t: "middle" for t in MIDDLE},
    **{t: "hard" for t in HARD},
}

# task family -> its task names; make_env dispatches on this.
FAMILIES: dict[str, tuple[str, ...]] = {"metaworld": MT50}

assert len(MT50) == 50 and len(set(MT50)) == 50, "difficulty groups must partition the 50 tasks"


def normalize_task_name(name: str) -> str:
    """The one spelling rule of every entry point: ``' Drawer-Open-v3'`` -> ``'drawer-open'``
    (whitespace and case ignored, MetaWorld's ``-v3`` suffix dropped). Does not check the name."""
    if not isinstance(name, str):
        raise TypeError(f"task name must be a string, got {type(name).__name__}")
    base = name.strip().lower()
    return base[: -len("-v3")] if base.endswith("-v3") else base


def canonical_task_name(name: str) -> str:
    """``'drawer-open-v3'`` or ``'drawer-open'`` -> ``'drawer-open'``; unknown names raise."""
    base = normalize_task_name(name)
    if base not in DIFFICULTY:
        close = difflib.get_close_matches(base, MT50, n=3)
        hint = f"; did you mean {', '.join(close)}?" if close else "; see trivla_min.sim.tasks.MT50"
        raise KeyError(f"unknown task {name!r}{hint}")
    return base


def task_family(name: str) -> str:
    base = canonical_task_name(name)
    for family, names in FAMILIES.items():
        if base in names:
            return family
    raise KeyError(f"task {name!r} belongs to no task family")  # pragma: no cover


def resolve_tasks(suite: str | None = None, tasks: str | list[str] | tuple[str, ...] | None = None) -> list[str]:
    """Tasks of a suite, or a comma-separated / list of task names; exactly one must be given."""
    if (suite is None) == (tasks is None):
        raise ValueError("give exactly one of a suite (--suite) or a task list (--tasks)")
    if suite is not None:
        key = suite.strip().lower()
        if key not in SUITES:
            raise KeyError(f"unknown suite {suite!r}; known suites: {', '.join(SUITES)}")
        return list(SUITES[key])
    if isinstance(tasks, str):
        tasks = [t for t in tasks.split(",") if t.strip()]
    if not tasks:
        raise ValueError("the task list is empty")
    out: list[str] = []
    for t in tasks:
        c = canonical_task_name(t)
        if c in out:
            raise ValueError(f"task {c!r} is listed twice")
        out.append(c)
    return out
