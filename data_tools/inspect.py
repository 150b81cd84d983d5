"""Print a dataset's schema and contents and verify its integrity.

    python -m data_tools.inspect DIR [--no-checksums] [--json]

Exits 0 on a complete, intact dataset; 1 with one line naming the problem on a missing,
foreign, incomplete (generation interrupted), truncated, corrupt or inconsistent one (the same
checks every reader runs, see docs/INTEGRITY.md); 2 on a bad command line. By default the
sha256 of every array is checked ("full"); ``--no-checksums`` runs the readers' "fast" check
(structure, sizes, statistics recomputed from the data, sha256 of state/action/success only).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np

from trivla_min.data import dataset as ds


def _behaviours(index: dict) -> dict:
    """Episodes and success rate per behaviour (corpus episodes record one; demonstrations are 'expert')."""
    out: dict = {}
    for e in index["episodes"]:
        r = out.setdefault(e.get("behaviour", "expert"), {"episodes": 0, "succeeded": 0.0})
        r["episodes"] += 1
        r["succeeded"] += bool(e.get("succeeded", True))
    for r in out.values():
        r["succeeded"] /= r["episodes"]
    return dict(sorted(out.items()))


def summarize(root: Path, checksums: bool = True) -> dict:
    spec = ds.read_spec(root)
    index = ds.verify(root, checksums=checksums)
    lengths = {t: [e["length"] for e in index["episodes"] if e["task"] == t] for t in spec["tasks"]}
    instructions = Counter(e["instruction"] for e in index["episodes"])
    first = root / index["episodes"][0]["path"]
    schema = {}
    for name in ds.ARRAYS:
        a = np.load(first / f"{name}.npy", mmap_mode="r")
        schema[name] = {"dtype": str(a.dtype), "shape": ["L", *a.shape[1:]]}
    return {
        "root": str(root),
        "format": f"{spec['format']} v{spec['version']}",
        "spec": spec,
        "schema": schema,
        "per_task": {
            t: dict(index["per_task"][t], mean_length=float(np.mean(v)), min_length=int(min(v)), max_length=int(max(v)))
            for t, v in lengths.items()
        },
        "num_episodes": index["num_episodes"],
        "num_steps": index["num_steps"],
        "expert_success": index["expert_success"],
        "distinct_instructions": len(instructions),
        "behaviours": _behaviours(index),
        "stats": index["stats"],
        "checksums_verified": checksums,
    }


def print_summary(s: dict) -> None:
    spec = s["spec"]
    print(f"dataset   {s['root']}  ({s['format']})")
    print(f"tasks     {len(spec['tasks'])}, {spec['episodes_per_task']} episodes each, image {spec['image_size']}px, "
          f"cameras {spec['static_camera']} + {spec['wrist_camera']}, seed {spec['seed']}")  # fmt: skip
    print("schema    per step:")
    for name, a in s["schema"].items():
        print(f"            {name:<11} {a['dtype']:<8} ({', '.join(map(str, a['shape']))})")
    print(f"\n{'task':<28}{'episodes':>9}{'tried':>7}{'dropped':>8}{'expert':>8}{'len mean':>10}{'min':>5}{'max':>5}")
    for t, r in s["per_task"].items():
        print(f"{t:<28}{r['episodes']:>9}{r['tried']:>7}{r['dropped']:>8}{r['expert_success']:>8.0%}"
              f"{r['mean_length']:>10.1f}{r['min_length']:>5}{r['max_length']:>5}")  # fmt: skip
    print(f"\ntotal     {s['num_episodes']} episodes, {s['num_steps']} steps, "
          f"{s['distinct_instructions']} distinct instructions")  # fmt: skip
    if spec.get("kind") == "corpus":  # every corpus episode is kept: report success per behaviour instead
        rows = [f"{b} {r['episodes']} ({r['succeeded']:.0%} reached success)" for b, r in s["behaviours"].items()]
        print("corpus behaviours (data_tools.make_corpus): " + ", ".join(rows))
    else:
        print(f"expert success over the episodes tried: {s['expert_success']:.1%}")
    st = s["stats"]
    print("state  min " + " ".join(f"{v:+.3f}" for v in st["state"]["min"])
          + "  max " + " ".join(f"{v:+.3f}" for v in st["state"]["max"]))  # fmt: skip
    print("action min " + " ".join(f"{v:+.3f}" for v in st["action"]["min"])
          + "  max " + " ".join(f"{v:+.3f}" for v in st["action"]["max"]))  # fmt: skip
    what = (
        "sha256 of every array verified"
        if s["checksums_verified"]
        else ("fast check: structure, sizes, statistics and the sha256 of state/action/success; images not hashed")
    )
    print(f"integrity: OK ({what})")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m data_tools.inspect", description=__doc__.split("\n\n")[0])
    p.add_argument("root", type=Path)
    p.add_argument("--no-checksums", action="store_true", help="skip sha256 verification (faster)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    args = p.parse_args(argv)
    try:  # TRIVLA_VERIFY=full upgrades --no-checksums as it does every reader; a bad value is bad input
        mode = ds.default_verify_mode() if args.no_checksums else "full"
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        s = summarize(args.root, checksums=mode == "full")
    except (ds.DatasetError, OSError, ValueError, KeyError) as e:
        print(f"error: {' '.join(str(e.args[0] if isinstance(e, KeyError) and e.args else e).split())}",
              file=sys.stderr)  # fmt: skip
        return 1
    if args.json:
        print(json.dumps(s, indent=2))
    else:
        print_summary(s)
    return 0


if __name__ == "__main__":
    from trivla_min.cli import run_command

    sys.exit(run_command(main))
