"""Draw both camera views across tasks (rows) and time (columns) of a dataset.

    python -m data_tools.contact_sheet DIR --out FILE.png [--frames 6] [--episode-slot 0]

Each row is one task's episode (slot ``--episode-slot``); each column a moment, evenly spaced
from the first to the last frame; each cell shows the static view beside the wrist view.
"""

from __future__ import annotations

import argparse
import sys
import textwrap
from pathlib import Path

import numpy as np

from trivla_min.core.utils import save_figure
from trivla_min.data import dataset as ds


def sheet_array(data: ds.DemoDataset, frames: int = 6, slot: int = 0, gap: int = 2) -> tuple[np.ndarray, list]:
    """The contact sheet as one uint8 image (rows = tasks) and the row labels."""
    s = data.image_size
    rows, labels = [], []
    for task in data.tasks:
        matches = [i for i, e in enumerate(data.episodes) if e["task"] == task and e["slot"] == slot]
        if not matches:
            raise ValueError(f"task {task} has no episode in slot {slot}")
        ep = matches[0]
        length = data.episodes[ep]["length"]
        ts = np.linspace(0, length - 1, frames).round().astype(int)
        cells = []
        for t in ts:
            pair = np.concatenate([data.array(ep, "static")[t], data.array(ep, "wrist")[t]], axis=1)
            cells.append(np.pad(pair, ((gap, gap), (gap, gap), (0, 0)), constant_values=255))
        rows.append(np.concatenate(cells, axis=1))
        quoted = textwrap.fill(f'"{data.episodes[ep]["instruction"]}"', 30)
        labels.append(f"{task}\n{quoted}\n{length} steps")
    assert rows[0].shape[0] == s + 2 * gap
    return np.concatenate(rows, axis=0), labels


def draw(root: Path, out: Path, frames: int = 6, slot: int = 0) -> Path:
    import matplotlib.pyplot as plt  # the caller's backend (a chapter in an editor keeps its inline one)

    data = ds.DemoDataset(root)
    img, labels = sheet_array(data, frames, slot)
    n = len(labels)
    cell_h = img.shape[0] / n
    fig_w = 3.0 + img.shape[1] / 64 * 0.9
    fig, ax = plt.subplots(figsize=(fig_w, 0.9 * img.shape[0] / 64 + 0.8), dpi=110)
    ax.imshow(img, interpolation="nearest")
    ax.set_yticks([(i + 0.5) * cell_h for i in range(n)], labels, fontsize=7)
    col_w = img.shape[1] / frames
    ax.set_xticks([(j + 0.5) * col_w for j in range(frames)],
                  [f"{j / (frames - 1):.0%} of episode" for j in range(frames)], fontsize=7)  # fmt: skip
    ax.tick_params(length=0)
    for side in ax.spines.values():
        side.set_visible(False)
    spec = data.spec
    ax.set_title(f"{root.name}: static ({spec['static_camera']}) | wrist ({spec['wrist_camera']}) views, "
                 f"{spec['image_size']}px, episode slot {slot}", fontsize=9)  # fmt: skip
    fig.tight_layout()
    return save_figure(fig, out, show=False)  # chapter 00 shows the file (show_image)


def main(argv: list[str] | None = None) -> int:
    import matplotlib

    matplotlib.use("Agg")  # a command: files only
    p = argparse.ArgumentParser(prog="python -m data_tools.contact_sheet", description=__doc__.split("\n\n")[0])
    p.add_argument("root", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--frames", type=int, default=6)
    p.add_argument("--episode-slot", type=int, default=0)
    args = p.parse_args(argv)
    if args.frames < 2:
        print("error: --frames must be at least 2", file=sys.stderr)
        return 2
    try:
        out = draw(args.root, args.out, args.frames, args.episode_slot)
    except (ds.DatasetError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
