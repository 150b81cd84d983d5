"""Every chapter runs in quick mode cell by cell in IPython (figures inline) and as a plain
script, and has the house shape as percent-format cells (read by trivla_min.core.percent, no notebook package)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CHAPTERS = sorted((ROOT / "chapters").glob("[0-9][0-9]*_*.py"))  # 00_..., 01b_appendix_...


def _cells(chapter):
    from trivla_min.core.percent import read_cells

    return read_cells(chapter)


def test_there_are_chapters():
    assert CHAPTERS, "no chapters found"


@pytest.mark.parametrize("chapter", CHAPTERS, ids=lambda p: p.stem)
def test_chapter_has_the_house_format(chapter):
    from trivla_min.core.percent import read_cells

    cells = read_cells(chapter)
    kinds = [c.kind for c in cells]
    assert kinds[0] == "markdown" and cells[0].source.startswith("# Chapter"), "header cell missing"
    header = cells[0].source
    for part in ("What this reproduces", "Goals", "Prerequisites", "Runtime", "What you should see"):
        assert part in header, f"header lacks '{part}'"
    for c in cells:
        if c.kind == "code" and c.source.strip():
            compile(c.source, f"{chapter.name}:{c.line}", "exec")  # each cell parses on its own
    text = "\n".join(c.source for c in cells if c.kind == "markdown")
    assert "## Summary" in text and "## Exercises" in text
    assert kinds.count("code") >= 5 and kinds.count("markdown") >= kinds.count("code") // 2


@pytest.mark.slow
@pytest.mark.parametrize("chapter", CHAPTERS, ids=lambda p: p.stem)
def test_chapter_runs_cell_by_cell_in_ipython_and_as_a_script(chapter, tmp_path):
    """Each chapter alone, in an empty artefact directory (none depends on another having run:
    each finds or makes its data with data_tools.make_demos.chapter_dataset), first cell by cell
    in an IPython shell with the inline backend, as an editor's interactive window runs it: every
    cell runs, the backend stays inline, and every cell that saves a figure shows it. Then as a
    plain script (``python chapters/NN.py``) in the same directory, which loads what the first run
    trained (train-or-load), so the second run is the shorter."""
    import json

    env = {k: v for k, v in os.environ.items() if k not in ("TRIVLA_DATA", "MPLBACKEND")}
    env.update(TRIVLA_QUICK="1", TRIVLA_OUT=str(tmp_path), TRIVLA_SOLUTIONS="1")
    r = subprocess.run([sys.executable, str(ROOT / "tests" / "ipython_cells.py"), str(chapter)], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=600)  # fmt: skip
    why = f"{chapter.name}:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    assert r.returncode == 0 and "IPYTHON_REPORT " in r.stdout, why
    printed, report = r.stdout.rsplit("IPYTHON_REPORT ", 1)
    cells = json.loads(report)
    failed = [c for c in cells if not c["ok"]]
    assert not failed, f"{chapter.name}: cell at line {failed[0]['line']} failed in IPython:\n{r.stdout[-3000:]}"
    assert len(cells) == sum(c.kind == "code" and bool(c.source.strip()) for c in _cells(chapter))
    for c in cells:
        assert "inline" in c["backend"], f"{chapter.name}:{c['line']}: the cell left the backend at {c['backend']}"
        if "save_figure(" in c["source"] or "show_image(" in c["source"]:
            assert c["images"] >= 1, f"{chapter.name}:{c['line']}: the cell saves a figure but shows none inline"
    assert sum(c["images"] for c in cells) >= 1
    # the fill-in exercises' solutions (chapters/solutions.py) pass the chapter's own checks
    fill_ins = chapter.read_text().count("exercise_solution(")
    assert printed.count("correct:") == fill_ins, f"{chapter.name}: {fill_ins} fill-in exercise(s) not checked"

    env["MPLBACKEND"] = "Agg"
    r = subprocess.run([sys.executable, str(chapter)], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=600)  # fmt: skip
    assert r.returncode == 0, f"{chapter.name} failed as a script:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    assert r.stdout.count("correct:") == fill_ins
