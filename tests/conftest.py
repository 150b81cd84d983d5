"""Shared fixtures. The package is installed (pip install -e .): no sys.path tricks here."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRIVLA_QUICK", "1")

import pytest
import torch

# One intra-op thread: on a 2-core machine two threads are rarely faster for the tiny models of
# the tests, and when the second core is busy they can be many times slower.
torch.set_num_threads(1)

TINY_TASKS = "reach,button-press-topdown"


def make_tiny_dataset(root, tasks: str = TINY_TASKS, episodes: int = 2, workers: int = 1, extra=()):
    from data_tools.make_demos import main

    rc = main(["--tasks", tasks, "--episodes-per-task", str(episodes), "--out", str(root), "--workers", str(workers),
               *extra])  # fmt: skip
    assert rc == 0, f"make_demos failed with exit code {rc}"
    return root


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """A complete 2-task x 2-episode dataset at 64x64 (about 10 s to make, shared by all tests)."""
    return make_tiny_dataset(tmp_path_factory.mktemp("data") / "tiny")
