"""Every chapter runs top to bottom in quick mode, as a plain script, and has the house shape as
percent-format cells (read by trivla_min.core.percent, no notebook package)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CHAPTERS = sorted((ROOT / "chapters").glob("[0-9][0-9]_*.py"))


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
def test_chapter_runs_in_quick_mode(chapter, tmp_path):
    """Each chapter alone, in an empty artefact directory: none depends on another having run
    (each finds or makes its data with data_tools.make_demos.chapter_dataset)."""
    env = {k: v for k, v in os.environ.items() if k != "TRIVLA_DATA"}
    env.update(TRIVLA_QUICK="1", TRIVLA_OUT=str(tmp_path), MPLBACKEND="Agg", TRIVLA_SOLUTIONS="1")
    r = subprocess.run([sys.executable, str(chapter)], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=600)  # fmt: skip
    assert r.returncode == 0, f"{chapter.name} failed:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    # the fill-in exercises' solutions (chapters/solutions.py) pass the chapter's own checks
    fill_ins = chapter.read_text().count("exercise_solution(")
    assert r.stdout.count("correct:") == fill_ins, f"{chapter.name}: {fill_ins} fill-in exercise(s) not checked"
