"""Percent-format scripts (``# %%`` cells), read without any notebook package.

The chapters are plain Python files in the percent format that VS Code, PyCharm and Spyder run
cell by cell: a line starting with ``# %%`` opens a code cell, ``# %% [markdown]`` a Markdown
cell whose lines are comments (``# text``). This module splits a script into those cells so the
tests can check a chapter's shape; nothing here depends on Jupyter, nbformat or jupytext (the
repository's user asked for none of them).

    >>> cells = read_cells("chapters/01_system2_vlm_tokens.py")
    >>> cells[0].kind, cells[0].source.splitlines()[0]
    ('markdown', '# Chapter 01: System 2, the VLM tokens Q_vl')
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

_MARKER = re.compile(r"^# %%(?P<rest>.*)$")


@dataclass(frozen=True)
class Cell:
    kind: str  # "code" or "markdown"
    source: str  # for markdown: the text without the leading "# "
    line: int  # 1-based line of the cell's marker (or 1 for text before the first marker)


def _uncomment(lines: list[str], where: str) -> str:
    out = []
    for i, ln in enumerate(lines):
        if ln.strip() == "#" or ln.strip() == "":
            out.append("")
        elif ln.startswith("# "):
            out.append(ln[2:])
        else:
            raise ValueError(f"{where}: markdown cell line {i + 1} is not a comment: {ln[:60]!r}")
    return "\n".join(out).strip("\n")


def split_cells(text: str, where: str = "<string>") -> list[Cell]:
    """The cells of a percent-format script, in order. Text before the first marker (imports, a
    shebang) is a code cell if it holds anything but blank lines. Raises ValueError on a
    markdown cell that holds code and on a script without markers."""
    lines = text.splitlines()
    starts = [(i, m.group("rest").strip()) for i, ln in enumerate(lines) if (m := _MARKER.match(ln))]
    if not starts:
        raise ValueError(f"{where}: no '# %%' cell markers; not a percent-format script")
    cells: list[Cell] = []
    if any(ln.strip() for ln in lines[: starts[0][0]]):
        cells.append(Cell("code", "\n".join(lines[: starts[0][0]]).strip("\n"), 1))
    for k, (i, rest) in enumerate(starts):
        end = starts[k + 1][0] if k + 1 < len(starts) else len(lines)
        body = lines[i + 1 : end]
        if "[markdown]" in rest or "[md]" in rest:
            cells.append(Cell("markdown", _uncomment(body, f"{where}:{i + 1}"), i + 1))
        else:
            cells.append(Cell("code", "\n".join(body).strip("\n"), i + 1))
    return cells


def read_cells(path: str | Path) -> list[Cell]:
    """:func:`split_cells` of a file."""
    path = Path(path)
    return split_cells(path.read_text(encoding="utf-8"), where=str(path))
