"""Results as data: one small JSON file per reference run, written by the command that measured it.

    trivla-min eval --ckpt checkpoints/policy_full_mt10 --suite mt10 --episodes-per-task 25 \\
        --record results/eval_policy_full_mt10.json
    trivla-min compare A --vs B --record results/compare_full_vs_policy_only.json
    python -m trivla_min.bench policy --threads 1 --record results/bench_policy.json
    trivla-min probes ... --record results/prior_probes.json
    trivla-min ablation ... --record results/ablation_mt10.json

A record holds what was run and where, and what it measured::

    {"schema": "trivla-min-result/1", "kind": "eval" | "compare" | "bench_policy" | ...,
     "provenance": {"command", "commit", "dirty", "date", "machine": {...}, "threads", "load_average"},
     "figures": {...}}

``results/`` is tracked; ``python -m figures`` draws every figure and table from it alone, and the
tables in README.md and docs/ are regenerated from it between ``<!-- results: NAME -->`` markers
(tests/test_docs_results.py fails when they differ). A record is written atomically; reading
one checks its schema and kind.
"""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

from trivla_min.core import outputs
from trivla_min.core.machine import machine_info
from trivla_min.core.utils import atomic_write_json, read_json

SCHEMA = outputs.SCHEMA

# Commands renamed since a record was written (the package layout by system): a record keeps
# the command as it ran, at its commit; the docs show it in today's spelling (current_command).
RENAMED_COMMANDS = {
    "python -m trivla_min.probes_prior": "trivla-min probes",
    "python -m trivla_min.scenes": "trivla-min scenes",
}


def current_command(record: dict) -> str:
    """The record's command, spelt as it runs today (RENAMED_COMMANDS); the options are unchanged."""
    command = record["provenance"]["command"]
    for old, new in RENAMED_COMMANDS.items():
        if command == old or command.startswith(old + " "):
            return new + command[len(old) :]
    return command


def _git(*args: str) -> str | None:
    try:
        r = subprocess.run(["git", *args], cwd=Path(__file__).resolve().parent, capture_output=True, text=True,
                           timeout=10)  # fmt: skip
    except (OSError, subprocess.TimeoutExpired):
        return None
    return r.stdout.strip() if r.returncode == 0 else None


def provenance(command: str | None = None, threads: int | None = None) -> dict:
    """The command line, commit (and whether the tree had uncommitted changes), UTC date, machine,
    torch threads and load average at the moment of writing."""

    if threads is None:  # the torch threads of this process (a command with workers passes theirs)
        try:
            import torch

            threads = torch.get_num_threads()
        except ImportError:  # pragma: no cover
            threads = None
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {
        "command": command or " ".join(shlex.quote(a) for a in ["trivla-min", *sys.argv[1:]]),
        "commit": _git("rev-parse", "HEAD"),
        "dirty": bool(status) if status is not None else None,
        "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": machine_info(),
        "threads": threads,
        "load_average": list(os.getloadavg()),
    }


def write_record(
    path: str | os.PathLike,
    kind: str,
    figures: dict,
    command: str | None = None,
    threads: int | None = None,
    force: bool = False,
) -> Path:
    """Write a result record atomically; returns its path. An existing file there must be a
    record of the same ``kind`` (a rerun), else it is refused unless ``force``
    (trivla_min.core.outputs.check_record_path; commands call it before their work too)."""
    if not kind or not isinstance(figures, dict):
        raise ValueError("a record needs a kind and a dict of figures")
    path = outputs.check_record_path(path, kind, force=force)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(
        path, {"schema": SCHEMA, "kind": kind, "provenance": provenance(command, threads), "figures": figures}
    )
    return path


def read_record(path: str | os.PathLike, kind: str | None = None) -> dict:
    """A record, checked: its schema, its kind (when given) and its parts."""

    rec = read_json(path, what="result record")
    if not isinstance(rec, dict) or rec.get("schema") != SCHEMA:
        raise ValueError(f"{path}: not a trivla-min result record (schema {SCHEMA!r} expected)")
    if kind is not None and rec.get("kind") != kind:
        raise ValueError(f"{path}: a {rec.get('kind')!r} record, expected {kind!r}")
    for key in ("provenance", "figures"):
        if not isinstance(rec.get(key), dict):
            raise ValueError(f"{path}: record without {key!r}")
    return rec
