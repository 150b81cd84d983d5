"""The README stays a front door (issue 30): short, its quick start readable by .ci/run, its links
and chapter table true to the tree. What it used to hold lives in docs/ (STATUS, COMMANDS,
DEVELOPMENT, GPU)."""

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text(encoding="utf-8")


def test_readme_is_short():
    words = len(README.split())  # what `wc -w README.md` counts
    assert words <= 1600, f"README.md has {words} words; keep it near 1,500 and move detail to docs/"


def test_ci_reads_the_quick_start_commands():
    """.ci/run takes line 2 of the first fenced block after '## Quick start' as its test command."""
    awk = r"/^## Quick start/{q=1} q&&/^```/{n++; next} q&&n==1{print}"
    lines = subprocess.run(["awk", awk, "README.md"], cwd=ROOT, capture_output=True, text=True,
                           check=True).stdout.splitlines()  # fmt: skip
    assert len(lines) == 2, f"the quick start block should hold two commands, not {lines}"
    assert "trivla-min reproduce" in lines[0] and "pytest" in lines[1], lines
    assert "awk '/^## Quick start/{q=1} q&&/^```/{n++; next} q&&n==1{print}'" in (ROOT / ".ci" / "run").read_text()


def test_every_link_and_image_exists():
    targets = re.findall(r"\]\(([^)#\s]+)\)", README) + re.findall(r'src="([^"]+)"', README)
    local = [t for t in targets if not re.match(r"[a-z]+://", t)]
    assert local, "README.md links nothing"
    missing = [t for t in local if not (ROOT / t).exists()]
    assert not missing, f"README.md links files that do not exist: {missing}"


def test_the_chapter_table_names_every_chapter():
    chapters = sorted(p.name for p in (ROOT / "chapters").glob("[0-9][0-9]_*.py"))
    table = [line for line in README.splitlines() if line.startswith("| [")]
    for c in chapters:
        assert any(f"(chapters/{c})" in line for line in table), f"the README's chapter table lacks {c}"
    for line in table:
        assert line.count("|") == 5 and re.search(r"\d", line.split("|")[3]), f"a chapter row needs its runtime: {line}"
