"""Export a trivla-min dataset as a LeRobotDataset v3.0 directory.

    python -m data_tools.export_lerobot data/mt10 --out data/mt10_lerobot
    python -m data_tools.export_lerobot data/mt10 --out data/mt10_lerobot_av1 --codec av1

The export is resumable and atomic like make_demos: every data/video file is written to a
temporary name and renamed into place, a record per file says it is complete, and
meta/info.json is written last. Kill it at any moment and rerun the same command to finish it.
Layout, feature names and codecs: trivla_min/data/lerobot_format.py and docs/LEROBOT.md.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from trivla_min.data import lerobot_format as lf
from trivla_min.data.dataset import DatasetError


def dir_size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m data_tools.export_lerobot", description=__doc__.split("\n\n")[0])
    p.add_argument("data", type=Path, help="trivla-min dataset directory (data_tools.make_demos)")
    p.add_argument("--out", type=Path, required=True, help="LeRobot v3.0 directory to write (created or resumed)")
    p.add_argument(
        "--codec",
        choices=sorted(lf.CODECS),
        default="lossless",
        help="lossless: H.264 RGB qp 0, frames decode exactly (default); h264, av1: smaller, lossy",
    )
    p.add_argument("--episodes-per-file", type=int, default=50, help="episodes per data/video file")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    t0 = time.perf_counter()
    try:
        info = lf.export(args.data, args.out, codec=args.codec, episodes_per_file=args.episodes_per_file)
    except (DatasetError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    size = dir_size(args.out) / 2**20
    print(
        f"LeRobot v3.0 dataset {args.out}: {info['total_episodes']} episodes, {info['total_frames']} frames, "
        f"{info['total_tasks']} task strings, {size:.1f} MiB, codec {args.codec}, {time.perf_counter() - t0:.1f} s"
    )
    return 0


if __name__ == "__main__":
    from trivla_min.cli import run_command

    sys.exit(run_command(main))
