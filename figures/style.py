"""One style for every figure: the variants' names in words and their colours.

A legend names a variant as a reader says it (``policy only``, ``+ System 3``), never by the record
file it came from; each variant keeps its colour in every figure, so the bars of one figure can be
found in the next.
"""

from __future__ import annotations

import re

# trivla_min.experiments.ablation.ROWS, in the paper's Table 4 order
VARIANTS = {
    "policy_only": "policy only",
    "s3": "+ System 3",
    "s2s3": "+ System 2 and 3",
    "full": "the full system",
}
COLORS = {"policy_only": "#1f77b4", "s3": "#ff7f0e", "s2s3": "#2ca02c", "full": "#d62728", "lerobot_act": "#7f7f7f"}
WORDS = {**VARIANTS, "lerobot_act": "LeRobot ACT"}

# record names carry the variant (results/eval25_s2s3_mt10_s1.json, eval_policy_full_mt50_e10_s0.json);
# the first pattern that matches wins, so "s2s3" is tried before "s3"
_PATTERNS = [
    ("lerobot_act", re.compile(r"lerobot_act")),
    ("policy_only", re.compile(r"policy_only")),
    ("s2s3", re.compile(r"(^|_)s2s3(_|$)")),
    ("s3", re.compile(r"(^|_)s3(_|$)")),
    ("full", re.compile(r"(^|_)(policy_)?full(_|$)")),
]


def variant_of(record: str) -> str | None:
    """The variant an evaluation record's name says it is (``eval25_f10_s3_mt10_s2`` -> ``s3``), or None."""
    for variant, pat in _PATTERNS:
        if pat.search(record):
            return variant
    return None


def words(record: str) -> str:
    """A record's variant in words (``the full system``); the record's name when it names none."""
    v = variant_of(record)
    return WORDS[v] if v else record
