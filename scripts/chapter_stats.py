"""How much of each chapter's code is plumbing: a reproducible count by simple rules.

    python scripts/chapter_stats.py            # one table row per chapter
    python scripts/chapter_stats.py 04 --show  # and every line counted as plumbing

A *code line* is a non-blank, non-comment physical line of a code cell. Lines are classified
per logical line (a statement with its continuation lines), and a logical line is *plumbing* when
it matches one of these rules (the first that matches names its kind):

- setup: calls ``chapter_setup(``;
- switch: reads an environment switch (``os.environ``, ``QUICK``): a quick-mode branch, the
  retrain switch;
- fallback: ``try:``/``except``/``finally:``;
- saving: writes a file or says it did (``save_figure(``, ``savefig(``, ``write_text(``,
  ``json.dump``, ``torch.save``, ``np.save``, ``print("saved"``);
- path: builds or names a place on disk (``OUT``, ``FIG /``, ``default_dir()``, ``Path(``,
  ``repo_root(``, ``mkdir``, ``rmtree``, ``.exists()``);
- block: the body of an ``if``/``elif``/``else``/``try``/``except``/``finally`` whose header is
  plumbing by the rules above (everything under ``if os.environ.get("TRIVLA_RETRAIN")``).

Imports are counted as code, not plumbing (``--imports-as-plumbing`` counts them too).
"""

import argparse
import io
import re
import sys
import tokenize
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

RULES = [
    ("setup", re.compile(r"\bchapter_setup\(")),
    ("switch", re.compile(r"\bos\.environ\b|\bQUICK\b")),
    ("fallback", re.compile(r"^\s*(try:|except\b|finally:)")),
    ("saving", re.compile(r"save_figure\(|savefig\(|write_text\(|json\.dump|torch\.save\(|np\.save|print\(\"saved\"")),
    ("path", re.compile(r"\bOUT\b|\bFIG\s*/|default_dir\(\)|\bPath\(|repo_root\(|\bmkdir\(|rmtree\(|\.exists\(\)")),
]
BLOCK = re.compile(r"\s*(if|elif|else|try|except|finally)\b")
CONTINUES = re.compile(r"\s*(elif|else|except|finally)\b")  # the same block goes on
IMPORT = re.compile(r"^\s*(import|from)\s")


def logical_lines(source: str):
    """(first physical row, physical rows, text, indent, opens a block) of each logical line."""
    lines, start, last = [], None, None
    for tok in tokenize.generate_tokens(io.StringIO(source + "\n").readline):
        if tok.type in (tokenize.COMMENT, tokenize.NL, tokenize.INDENT, tokenize.DEDENT, tokenize.ENDMARKER):
            continue
        if start is None:
            start = tok.start[0]
        if tok.type == tokenize.NEWLINE:
            text = "\n".join(source.splitlines()[start - 1 : tok.start[0]])
            rows = [r for r in text.splitlines() if r.strip() and not r.strip().startswith("#")]
            lines.append((start, len(rows), text, len(text) - len(text.lstrip()), last == ":"))
            start = None
        last = tok.string
    return lines


def classify(source: str, imports_as_plumbing: bool = False):
    """[(kind or None, physical rows, text)] for the logical lines of one code cell."""
    out, block_indent = [], None  # indent of an enclosing plumbing block header
    for _row, n, text, indent, header in logical_lines(source):
        if block_indent is not None and indent <= block_indent and not CONTINUES.match(text):
            block_indent = None
        kind = "block" if block_indent is not None else None
        if kind is None:
            kind = next((name for name, rule in RULES if rule.search(text)), None)
            if kind is None and imports_as_plumbing and IMPORT.match(text):
                kind = "import"
            if header and kind and BLOCK.match(text):
                block_indent = indent
        out.append((kind, n, text))
    return out


def chapter_stats(path: Path, imports_as_plumbing: bool = False) -> dict:
    from trivla_min.core.percent import read_cells

    total, kinds, shown = 0, {}, []
    for cell in read_cells(path):
        if cell.kind != "code":
            continue
        for kind, n, text in classify(cell.source, imports_as_plumbing):
            total += n
            if kind:
                kinds[kind] = kinds.get(kind, 0) + n
                shown.append((kind, text))
    plumbing = sum(kinds.values())
    return {"code_lines": total, "plumbing_lines": plumbing, "share": round(plumbing / max(total, 1), 3),
            "by_kind": kinds, "lines": shown}  # fmt: skip


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("chapters", nargs="*", help="chapter prefixes (default: all)")
    p.add_argument("--show", action="store_true", help="print every plumbing line")
    p.add_argument("--imports-as-plumbing", action="store_true")
    p.add_argument("--record", type=Path, help="merge the counts into this JSON file under 'plumbing'")
    a = p.parse_args(argv)
    rows = {}
    paths = sorted((ROOT / "chapters").glob("[0-9][0-9]*_*.py"))
    if a.chapters:
        paths = [q for q in paths if any(q.name.startswith(c + "_") for c in a.chapters)]
    print(f"{'chapter':<36} {'code':>5} {'plumbing':>8} {'share':>6}  by kind")
    for path in paths:
        s = chapter_stats(path, a.imports_as_plumbing)
        rows[path.stem] = {k: s[k] for k in ("code_lines", "plumbing_lines", "share", "by_kind")}
        kinds = ", ".join(f"{k} {v}" for k, v in sorted(s["by_kind"].items()))
        print(f"{path.stem:<36} {s['code_lines']:>5} {s['plumbing_lines']:>8} {s['share']:>6.1%}  {kinds}")
        if a.show:
            for kind, text in s["lines"]:
                print(f"    [{kind}] {text.strip().splitlines()[0][:100]}")
    if a.record:
        from trivla_min.core.record import write_record

        rows["rules"] = "scripts/chapter_stats.py (its docstring)"
        write_record(a.record, "chapter_plumbing", rows, command=f"python scripts/chapter_stats.py --record {a.record}")


if __name__ == "__main__":
    main()
