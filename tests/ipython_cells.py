"""Run a chapter cell by cell in an IPython shell with the inline figure backend, as an editor's
interactive window does (VS Code, PyCharm and Spyder run ``# %%`` cells in an IPython shell and
show figures inline), and report what each cell did.

    python tests/ipython_cells.py chapters/03_flow_matching_head.py

Prints the cells' own output, then one line ``IPYTHON_REPORT [...]``: for each code cell its line,
whether it ran, matplotlib's backend after it, and how many PNG images it displayed. Stops at the
first cell that fails. IPython is the only extra package (IPython is not Jupyter: no kernel, no
notebook format). tests/test_chapters.py runs every chapter this way.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def run(chapter: Path) -> list[dict]:
    import matplotlib
    from IPython.core.interactiveshell import InteractiveShell

    sys.path.insert(0, str(ROOT))
    from trivla_min.core.percent import read_cells

    class Shell(InteractiveShell):  # an editor's shell: the inline backend needs no GUI event loop
        def enable_gui(self, gui=None):
            pass

    shell = Shell.instance()
    images: list[int] = []
    publish = shell.display_pub.publish

    def counting_publish(data, *args, **kwargs):  # every display() and the inline backend's flush
        if "image/png" in data:
            images.append(1)
        return publish(data, *args, **kwargs)

    shell.display_pub.publish = counting_publish
    shell.run_line_magic("matplotlib", "inline")
    report = []
    for cell in read_cells(chapter):
        if cell.kind != "code" or not cell.source.strip():
            continue
        before = len(images)
        result = shell.run_cell(cell.source, store_history=True)
        report.append(dict(line=cell.line, ok=bool(result.success), backend=matplotlib.get_backend(),
                           images=len(images) - before, source=cell.source))  # fmt: skip
        if not result.success:
            break
    return report


if __name__ == "__main__":
    rows = run(Path(sys.argv[1]))
    sys.stdout.flush()
    print("IPYTHON_REPORT " + json.dumps(rows))
