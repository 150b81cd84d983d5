"""Regression snapshots: the tiny systems' numbers are those of tests/fixtures/snapshots.npz.

The fixture was written by ``scripts/make_snapshots.py`` (its .json says at which commit); this
test imports the script's ``compute()``, so the two cannot drift. A failure names the snapshot
that changed. Regenerate the fixture only for a change that is meant to change numbers.
"""

from __future__ import annotations

import functools
import importlib.util
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "scripts" / "make_snapshots.py"
FIXTURE = ROOT / "tests" / "fixtures" / "snapshots.npz"
# Floats within RTOL / ATOL, integer and bool arrays equal. The tolerance covers the float
# differences between processors (the same commit on Intel Xeon and AMD EPYC differed by up to
# 1.8e-6 absolute in MiniLM's Q_vl, values of 0.02-0.7: vector paths of different widths sum in
# another order); a change to the code moves these numbers by orders of magnitude more.
RTOL, ATOL = 1e-4, 1e-5


def _script():
    spec = importlib.util.spec_from_file_location("make_snapshots", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@functools.cache
def _fixture() -> dict[str, np.ndarray]:
    with np.load(FIXTURE) as f:
        return {k: f[k] for k in f.files}


def assert_snapshot_matches(key: str, expected: np.ndarray, actual: np.ndarray) -> None:
    """Same shape and dtype kind; floats within RTOL / ATOL, integers and bools exactly."""
    assert actual.shape == expected.shape, f"snapshot {key!r}: shape {actual.shape} != fixture {expected.shape}"
    assert actual.dtype.kind == expected.dtype.kind, (
        f"snapshot {key!r}: dtype {actual.dtype} != fixture {expected.dtype}"
    )
    if expected.dtype.kind in "biu":
        np.testing.assert_array_equal(actual, expected, err_msg=f"snapshot {key!r} changed")
    else:
        np.testing.assert_allclose(actual, expected, rtol=RTOL, atol=ATOL, err_msg=f"snapshot {key!r} changed")


@pytest.fixture(scope="module")
def computed() -> dict[str, np.ndarray]:
    return _script().compute()


def test_fixture_holds_every_snapshot(computed):
    fixture = _fixture()
    assert not sorted(set(computed) - set(fixture)), (
        f"snapshots missing from the fixture: {sorted(set(computed) - set(fixture))}"
    )
    assert not sorted(set(fixture) - set(computed)), (
        f"snapshots no longer computed: {sorted(set(fixture) - set(computed))}"
    )


@pytest.mark.parametrize("key", sorted(_fixture()) if FIXTURE.is_file() else [])
def test_snapshot_is_unchanged(computed, key):
    assert key in computed, f"snapshot {key!r} is in the fixture but compute() no longer produces it"
    assert_snapshot_matches(key, _fixture()[key], computed[key])
