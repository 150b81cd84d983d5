"""Convert a LeRobotDataset v3.0 directory into a trivla-min dataset.

    python -m data_tools.import_lerobot data/mt10_lerobot --out data/mt10_back
    python -m data_tools.import_lerobot ~/lerobot/metaworld_mt50 --out data/mw --map mapping.json

The mapping (JSON, every key optional; docs/LEROBOT.md) names the camera keys used as the static
and wrist views, the state and action keys, and how task strings become task names. The result
is checked like any of our datasets (trivla_min.data.dataset.build_index, then verify). Arrays that
LeRobot datasets lack (privileged, sim_state) are zeros, listed under "absent" in episode.json.
Resumable: rerun the same command after a kill.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from trivla_min.data import lerobot_format as lf
from trivla_min.data.dataset import DatasetError


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m data_tools.import_lerobot", description=__doc__.split("\n\n")[0])
    p.add_argument("src", type=Path, help="LeRobot v3.0 dataset directory (holds meta/info.json)")
    p.add_argument("--out", type=Path, required=True, help="trivla-min dataset directory (created or resumed)")
    p.add_argument("--map", type=Path, default=None, help="mapping config (JSON); default: see docs/LEROBOT.md")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        mapping = lf.load_mapping(args.map)
        index = lf.import_dataset(args.src, args.out, mapping)
    except (DatasetError, FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(
        f"dataset {args.out}: {index['num_episodes']} episodes, {index['num_steps']} steps, "
        f"tasks {sorted(index['per_task'])}"
    )
    return 0


if __name__ == "__main__":
    from trivla_min.cli import run_command

    sys.exit(run_command(main))
