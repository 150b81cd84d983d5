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


def test_the_teaching_core_line_counts_are_current():
    """The README's "teaching core" sentence names six model files and their total line count;
    a move in or out of them must update it (and docs/MODEL_CODE.md's table)."""
    m = re.search(r"\*\*The teaching core\*\* is six files, ([\d,]+) lines", README)
    assert m, "README.md lacks the teaching-core sentence"
    files = ["system2/vlm.py", "system3/video.py", "system1/video_former.py", "system1/flow.py",
             "system1/action_head.py", "system1/policy.py"]  # fmt: skip
    lines = sum(len((ROOT / "trivla_min" / f).read_text().splitlines()) for f in files)
    assert int(m.group(1).replace(",", "")) == lines, f"the six teaching-core files now hold {lines} lines"
    table = (ROOT / "docs" / "MODEL_CODE.md").read_text()
    assert f"**{lines:,}**" in table, f"docs/MODEL_CODE.md's total should read {lines:,}"
    for f in files:  # no deployment machinery back in the model files
        text = (ROOT / "trivla_min" / f).read_text()
        assert not re.search(r"torch\.jit|Timer|section\(", text), f"{f} holds tracing or timing code again"


def test_chapter_runtimes_come_from_their_record():
    """Each chapter's header states the CPU time of its default and quick modes as
    results/chapter_runtimes_amd.json measured them (scripts/chapter_runtimes.py), every measured
    run finished, and no default is over the 5 minutes the README's table promises."""
    import json

    record = json.loads((ROOT / "results" / "chapter_runtimes_amd.json").read_text())
    assert record["kind"] == "chapter_runtimes", "results/chapter_runtimes_amd.json is not its record"
    runs = record["figures"]["chapters"]
    chapters = sorted(p.stem for p in (ROOT / "chapters").glob("[0-9][0-9]_*.py"))
    assert sorted(runs) == chapters, f"chapters without a measured runtime: {set(chapters) - set(runs)}"
    for stem, modes in runs.items():
        header = (ROOT / "chapters" / f"{stem}.py").read_text().split("\n# %%", 1)[0]  # the first cell
        header = " ".join(line.lstrip("# ") for line in header.splitlines())
        for mode in ("default", "quick"):
            entry = modes[mode]
            assert entry["rc"] == 0, f"{stem} ({mode}) failed when timed: {entry['tail'][-200:]}"
            assert f"{round(entry['cpu_s'])} s of CPU" in header, f"{stem}'s header lacks its {mode} CPU time"
        assert modes["default"]["cpu_s"] <= 300, f"{stem}'s default takes {modes['default']['cpu_s']} s of CPU"
