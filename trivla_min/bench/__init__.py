"""Benchmarks: ``python -m trivla_min.bench NAME [--threads N] ...``.

Each benchmark prints its figures as it goes and ends its output with one line holding a JSON
object of them (machine, thread count and settings included), so results can be collected by
scripts. Latencies are p50/p90 over repeated calls after warm-up, never a single timing.

    render    this layer's two-view rendering against MetaWorld's default env.render() path,
              and demo-generation frames per second with 1 and 2 workers
    system2   VLM token extraction latency by select_layer          (trivla_min.bench.system2)
    system3   one-step features against full N-step sampling        (trivla_min.bench.system3)
    policy    full-system latency per chunk, chunk and action rates (trivla_min.bench.policy)
    presets   the System 2/3 sizes considered for the 28 ms budget   (trivla_min.bench.presets)
"""

from __future__ import annotations

import importlib
import shlex
import sys
from pathlib import Path

from trivla_min.core.record import write_record

BENCHES = {
    "render": "trivla_min.bench.render",
    "system2": "trivla_min.bench.system2",
    "system3": "trivla_min.bench.system3",
    "policy": "trivla_min.bench.policy",
    "presets": "trivla_min.bench.presets",
}


def add_record_arg(p) -> None:
    """``--record FILE``: also write the benchmark's figures as a result record (results/)."""
    p.add_argument("--record", type=Path, help="write a result record (trivla_min.core.record), e.g. results/X.json")


def record(path, name: str, figures: dict, argv: list[str] | None, threads: int | None = None) -> None:
    """Write ``figures`` as a ``bench_NAME`` record when ``--record`` was given, naming the command."""
    if path is None:
        return
    args = sys.argv[2:] if argv is None else argv
    command = f"python -m trivla_min.bench {name} " + " ".join(shlex.quote(a) for a in args)
    print(f"recorded {write_record(path, f'bench_{name}', figures, command.rstrip(), threads=threads)}")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        return 0
    name = argv[0]
    if name not in BENCHES:
        print(f"error: unknown benchmark {name!r}; choose from {', '.join(BENCHES)}", file=sys.stderr)
        return 2
    try:
        module = importlib.import_module(BENCHES[name])
    except ModuleNotFoundError as e:
        if e.name == BENCHES[name]:
            print(f"error: benchmark {name!r} is not available yet ({BENCHES[name]} is missing)", file=sys.stderr)
            return 2
        raise
    return int(module.main(argv[1:]) or 0)


if __name__ == "__main__":
    sys.exit(main())
