"""Solutions to the chapters' fill-in exercises (the cells that check an answer).

A chapter calls these only when ``TRIVLA_SOLUTIONS=1`` (``trivla_min.core.utils.exercise_solution``);
otherwise its exercise cell prints "not attempted". ``tests/test_chapters.py`` runs every chapter
with the solutions on, so each one is checked by the chapter's own assertion. Try the exercise
before reading these.
"""

from __future__ import annotations

import numpy as np


def gripper_closed_fraction(actions: np.ndarray) -> float:
    """Chapter 00, exercise 3: the share of steps whose gripper command closes (action[3] > 0)."""
    return float((np.asarray(actions)[:, 3] > 0).mean())


def tokens_for(tokens_per_view: int, text_pieces: int) -> int:
    """Chapter 01, exercise 3: [CLS] + per view (one marker + its image tokens) + text + [SEP]."""
    views = 2
    return 1 + views * (tokens_per_view + 1) + text_pieces + 1


def path_error(log) -> float:
    """Chapter 05, exercise 3: mean distance between each predicted path's second point and the
    hand position one step after the chunk was predicted."""
    ee = log.ee_path()
    gaps = [np.linalg.norm(path[1] - ee[t + 1]) for t, path in log.predicted_paths.items() if t + 1 < len(ee)]
    return float(np.mean(gaps))
