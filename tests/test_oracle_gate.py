"""The oracle gate (docs/RESULTS.md, "Where the gain goes", rules 1-2) decided by code from a
paired difference, so the README's and RESULTS.md's verdict cannot be typed by hand."""

from __future__ import annotations

import pytest

from figures.results_tables import gate_verdict


@pytest.mark.parametrize(
    ("difference", "ci95", "verdict"),
    [
        (0.15, (0.05, 0.25), "headroom"),
        (0.10, (0.01, 0.19), "headroom"),  # exactly the threshold counts
        (0.15, (-0.02, 0.30), "more seeds"),  # big, but the interval reaches zero
        (0.06, (0.01, 0.11), "more seeds"),  # above zero, but small
        (0.06, (-0.03, 0.15), "no headroom"),
        (-0.10, (-0.20, 0.00), "no headroom"),
    ],
)
def test_gate_follows_the_rules_written_before_the_runs(difference, ci95, verdict):
    assert gate_verdict({"difference": difference, "ci95": list(ci95)}) == verdict
