"""The images README.md and docs/ show: what draws each, from what, and the check that none is stale.

    python -m figures --docs      # redraw every image in docs/img/ whose inputs changed
    python -m figures --check     # exit 1 if an image (or a generated table) in the docs is stale

Every image the docs show lives in ``docs/img/`` and is one of two kinds:

- a **figure** (``FIGURES``), drawn by ``python -m figures --docs`` from records in ``results/``
  (or, for the architecture, from the configs). When it is drawn, ``docs/img/manifest.json``
  records a hash of its *inputs*: the records it read (each by its content, read as JSON, so
  whitespace does not count), the source of the scripts that chose, pooled and drew them (its
  version), and for the architecture the shapes the configs give. ``--check`` and tests/test_docs_results.py
  recompute that hash and fail when it differs: a record changed, a record the figure reads
  appeared or went, or its script changed, and the image was not redrawn. The inputs are hashed,
  not the PNG: the same figure drawn by another matplotlib differs in its bytes. Only the records
  a figure reads are hashed, so adding records it does not read (another experiment's) never
  makes it stale.
- a **screenshot** (``SCREENSHOTS``): a real viewer in a headless browser or MuJoCo's renderer,
  remade by its command in minutes, not by ``python -m figures``. The manifest holds its command
  and the date it was taken, and every doc that shows it says both within 8 lines of it. A
  picture another command makes (a chapter's figure) is listed here the same way.

An image the docs show that is neither is an error, and so is an image over ``MAX_BYTES``.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
IMG = ROOT / "docs" / "img"
MANIFEST = IMG / "manifest.json"
REDRAW = "python -m figures --docs"
MAX_BYTES = 200_000


@dataclass(frozen=True)
class Figure:
    name: str  # the file in docs/img/
    scripts: tuple[str, ...]  # sources that choose its records and draw it (its version), from the root
    inputs: Callable[[Path], list[Path]]  # results folder -> the records it reads
    draw: Callable[[Path, Path], Path]  # (results folder, png) -> png
    config: Callable[[], object] | None = field(default=None)  # input data that is no record


@dataclass(frozen=True)
class Screenshot:
    name: str
    command: str  # remakes it; the docs show it beside the image, with the date


def _table4(results: Path, png: Path) -> Path:
    from figures import table4

    return table4.draw(table4.data(results), png)


def _table4_inputs(results: Path) -> list[Path]:
    from figures import table4

    return table4.inputs(results)


def _data_efficiency(results: Path, png: Path) -> Path:
    from figures import data_efficiency as de

    return de.draw(de.cells(results)[0], png)


def _data_efficiency_inputs(results: Path) -> list[Path]:
    from figures import data_efficiency as de

    names = dict.fromkeys(n for ns in de.ROWS.values() for n in ns)  # the 10% cells repeat in "10% chosen"
    return [results / f"{n}.json" for n in names if (results / f"{n}.json").is_file()]


def _eval_mt10(results: Path, png: Path) -> Path:
    from figures import eval_mt10

    return eval_mt10.draw(eval_mt10.data(results), png)


def _eval_mt10_inputs(results: Path) -> list[Path]:
    from figures import eval_mt10

    return eval_mt10.inputs(results)


def _table3(results: Path, png: Path) -> Path:
    from figures import table3_metaworld as t3

    return t3.draw(t3.ours(results), png)


def _table3_inputs(results: Path) -> list[Path]:
    from figures import table3_metaworld as t3

    return t3.inputs(results)


def _architecture(results: Path, png: Path) -> Path:
    from figures import architecture

    with tempfile.TemporaryDirectory() as tmp:
        drawn, _ = architecture.draw(Path(tmp))
        shutil.copyfile(drawn, png)
    return png


def _architecture_shapes() -> dict:
    from figures import architecture

    return {name: architecture.tensor_shapes(*presets) for name, presets in architecture.COLUMNS.items()}


STYLE = "figures/style.py"
STATS = "trivla_min/experiments/stats.py"  # pools seeds and scenes into the bars and their intervals
FIGURES = [
    Figure("table4.png", ("figures/table4.py", "figures/data_efficiency.py", STYLE, STATS), _table4_inputs, _table4),
    Figure(
        "data_efficiency.png", ("figures/data_efficiency.py", STYLE, STATS), _data_efficiency_inputs, _data_efficiency
    ),  # fmt: skip
    Figure(
        "eval_mt10.png",
        ("figures/eval_mt10.py", "figures/data_efficiency.py", STYLE, STATS),
        _eval_mt10_inputs,
        _eval_mt10,
    ),  # fmt: skip
    Figure(
        "table3.png", ("figures/table3_metaworld.py", "trivla_min/experiments/paper.py", STYLE), _table3_inputs, _table3
    ),  # fmt: skip
    Figure(
        "architecture.png", ("figures/architecture.py",), lambda results: [], _architecture, config=_architecture_shapes
    ),  # fmt: skip
]
SCREENSHOTS = [
    Screenshot("rerun.png", "python figures/viewer_screenshots.py"),
    Screenshot("viser.png", "python figures/viewer_screenshots.py"),
    Screenshot("chain_rerun.png", "python figures/viewer_screenshots.py --chain 0"),
    Screenshot("chain_viser.png", "python figures/viewer_screenshots.py --chain 0"),
    Screenshot("chains.png", "python figures/viewer_screenshots.py --strip 0"),
    Screenshot("02_vp_one_step_vs_full.png", "python chapters/02_video_model_one_step_vs_full.py"),
]


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _record_hash(path: Path) -> str:
    """A record by its content: parsed and dumped with sorted keys, so layout does not count."""
    return _sha(json.dumps(json.loads(path.read_text(encoding="utf-8")), sort_keys=True).encode())


def _source_hash(rel: str) -> str:
    return _sha((ROOT / rel).read_text(encoding="utf-8").replace("\r\n", "\n").encode())


def fingerprint(fig: Figure, results: Path) -> dict:
    """What ``fig`` is drawn from: {input: hash} and one hash over all of them."""
    results = Path(results)
    parts = {f"results/{p.relative_to(results).as_posix()}": _record_hash(p) for p in fig.inputs(results)}
    parts |= {s: _source_hash(s) for s in fig.scripts}
    if fig.config is not None:
        parts["configs (shapes)"] = _sha(json.dumps(fig.config(), sort_keys=True, default=str).encode())
    return {"inputs": parts, "hash": _sha(json.dumps(parts, sort_keys=True).encode())}


def read_manifest(path: Path = MANIFEST) -> dict:
    return json.loads(path.read_text(encoding="utf-8")) if path.is_file() else {}


def write_manifest(manifest: dict, path: Path = MANIFEST) -> None:
    from trivla_min.core.utils import atomic_write_bytes

    atomic_write_bytes(path, (json.dumps(manifest, indent=1, sort_keys=True) + "\n").encode())


def _changed(old: dict, new: dict) -> list[str]:
    keys = sorted(set(old) | set(new))
    return [f"{k} ({'new' if k not in old else 'gone' if k not in new else 'changed'})"
            for k in keys if old.get(k) != new.get(k)]  # fmt: skip


def draw_docs(results: Path, img: Path = IMG, force: bool = False) -> list[Path]:
    """Redraw every figure in ``img`` whose inputs changed (all with ``force``); update the manifest."""
    import matplotlib

    manifest_path = img / MANIFEST.name
    manifest = read_manifest(manifest_path)
    drawn = []
    for fig in FIGURES:
        fp = fingerprint(fig, results)
        png = img / fig.name
        if not force and png.is_file() and manifest.get(fig.name, {}).get("hash") == fp["hash"]:
            continue
        fig.draw(Path(results), png)
        if png.stat().st_size > MAX_BYTES:
            raise ValueError(f"{png}: {png.stat().st_size} bytes, over {MAX_BYTES}; draw it smaller (dpi, size)")
        manifest[fig.name] = {"command": REDRAW, "drawn": time.strftime("%Y-%m-%d", time.gmtime()),
                              "matplotlib": matplotlib.__version__, **fp}  # fmt: skip
        drawn.append(png)
    for s in SCREENSHOTS:  # their dates are kept; a new one starts with the file's date unknown
        manifest.setdefault(s.name, {"screenshot": True, "command": s.command, "date": "unknown"})
        manifest[s.name]["command"] = s.command
    write_manifest(manifest, manifest_path)
    return drawn


_IMAGE_REF = re.compile(r"!\[[^\]]*\]\((?P<md>[^)\s]+)[^)]*\)|<img\s[^>]*src=\"(?P<html>[^\"]+)\"")
_DATE = re.compile(r"\b20\d\d-\d\d-\d\d\b")


def shown_images(doc: Path) -> list[tuple[int, Path]]:
    """(line number, resolved path) of every image ``doc`` shows (Markdown or <img>)."""
    out = []
    for i, line in enumerate(doc.read_text(encoding="utf-8").splitlines()):
        for m in _IMAGE_REF.finditer(line):
            ref = m["md"] or m["html"]
            if not re.match(r"[a-z]+://", ref):
                out.append((i, (doc.parent / ref).resolve()))
    return out


def problems(results: Path, docs: list[Path] | None = None, img: Path = IMG) -> list[str]:
    """Every way an image in the docs is stale or unaccounted for, each with what to run."""
    from figures import results_tables as rt

    docs = rt.doc_files() if docs is None else docs
    manifest = read_manifest(img / MANIFEST.name)
    figures, shots = {f.name: f for f in FIGURES}, {s.name: s for s in SCREENSHOTS}
    out = []
    for fig in FIGURES:
        entry, png = manifest.get(fig.name), img / fig.name
        if not png.is_file() or not entry or "hash" not in entry:
            out.append(f"docs/img/{fig.name}: not drawn by python -m figures yet; draw it: {REDRAW}")
            continue
        fp = fingerprint(fig, results)
        if entry["hash"] != fp["hash"]:
            what = ", ".join(_changed(entry.get("inputs", {}), fp["inputs"])) or "its inputs"
            out.append(f"docs/img/{fig.name} is stale (changed since it was drawn on {entry.get('drawn', '?')}: "
                       f"{what}); redraw it: {REDRAW}")  # fmt: skip
    for s in SCREENSHOTS:
        entry = manifest.get(s.name, {})
        if not (img / s.name).is_file():
            out.append(f"docs/img/{s.name}: missing; take it: {s.command}")
        elif not _DATE.fullmatch(str(entry.get("date", ""))) or entry.get("command") != s.command:
            out.append(f"docs/img/{s.name}: docs/img/manifest.json lacks its date or command ({s.command})")
    for png in sorted(img.glob("*.png")):
        if png.name not in figures and png.name not in shots:
            out.append(f"docs/img/{png.name}: neither drawn by python -m figures (figures/doc_images.py FIGURES) "
                       "nor a listed screenshot (SCREENSHOTS, with the command that makes it)")  # fmt: skip
        if png.stat().st_size > MAX_BYTES:
            out.append(f"docs/img/{png.name}: {png.stat().st_size} bytes, over {MAX_BYTES}")
    for doc in docs:
        lines = doc.read_text(encoding="utf-8").splitlines()
        rel = doc.relative_to(ROOT) if doc.is_relative_to(ROOT) else doc
        for i, path in shown_images(doc):
            where = f"{rel}:{i + 1}"
            if path.parent != img.resolve():
                out.append(f"{where} shows {path.name}, which is not in docs/img/ (so nothing checks it is current)")
                continue
            if not path.is_file():
                out.append(f"{where} shows docs/img/{path.name}, which does not exist")
            if path.name in shots:
                s, date = shots[path.name], str(manifest.get(path.name, {}).get("date"))
                near = "\n".join(lines[max(0, i - 8) : i + 9])
                if s.command not in near or date not in near:
                    out.append(f"{where} shows the screenshot {path.name} without its command ({s.command}) and "
                               f"date ({date}) within 8 lines")  # fmt: skip
    return out
