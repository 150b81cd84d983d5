"""Look at one demonstration episode: a rerun recording, a viser HTML page, or a live viser server.

    python -m data_tools.view data/mt10_dev --episode 3 --rrd out/ep3.rrd --html out/ep3.html
    python -m data_tools.view data/mt10_dev --task drawer-open --episode 0 --serve   # Ctrl-C stops
    rerun out/ep3.rrd            # open the recording (rerun-sdk ships the viewer)

``--episode K`` indexes the dataset's episodes in index order (with ``--task``, the episodes of
that task). The server binds 127.0.0.1 unless ``--host`` says otherwise: it serves the scene to
anyone who can reach the port.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m data_tools.view", description=__doc__.split("\n")[0])
    p.add_argument("root", type=Path, help="dataset directory (made by data_tools.make_demos)")
    p.add_argument("--episode", type=int, default=0, help="episode index K (default 0)")
    p.add_argument("--task", default=None, help="count K among this task's episodes only")
    p.add_argument("--rrd", type=Path, default=None, help="write a rerun recording here (.rrd)")
    p.add_argument("--html", type=Path, default=None, help="write a self-contained viser HTML page here")
    p.add_argument("--no-scene", action="store_true", help="rerun: leave out the MuJoCo meshes (smaller file)")
    p.add_argument("--serve", action="store_true", help="serve the 3-D scene with viser until Ctrl-C")
    p.add_argument("--host", default="127.0.0.1", help="viser host (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=8080, help="viser port (the next free one if taken)")
    p.add_argument("--fps", type=float, default=10.0, help="playback speed, steps per second")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not (args.rrd or args.html or args.serve):
        print("error: nothing to do: give --rrd FILE, --html FILE and/or --serve", file=sys.stderr)
        return 2
    from trivla_min.data.dataset import DatasetError, DemoDataset
    from trivla_min.data.episode_log import EpisodeLog

    try:
        data = DemoDataset(args.root, tasks=[args.task] if args.task else None)
    except (DatasetError, ValueError, TypeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if not 0 <= args.episode < len(data):
        scope = f"task {args.task!r}" if args.task else str(args.root)
        print(f"error: --episode {args.episode} is out of range: {scope} has {len(data)} episodes", file=sys.stderr)
        return 2
    try:
        log = EpisodeLog.from_dataset(data, args.episode)  # checks the episode's sha256 as it reads it
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{log!r}: '{log.instruction}', variation {log.variation}")
    if args.rrd:
        from trivla_min.viz.rerun_log import record_rrd

        print(f"rerun recording: {record_rrd(log, args.rrd, scene=not args.no_scene)} (open: rerun {args.rrd})")
    if args.html:
        from trivla_min.viz.viser_app import export_html

        print(f"viser page: {export_html(log, args.html, fps=args.fps)} (open it in a browser)")
    if args.serve:
        from trivla_min.viz.viser_app import serve

        serve(log, host=args.host, port=args.port, fps=args.fps, block=True, verbose=False)
    return 0


if __name__ == "__main__":
    from trivla_min.cli import run_command

    sys.exit(run_command(main))
