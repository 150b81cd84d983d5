"""Output paths: a command never overwrites a file it did not create (docs/INTEGRITY.md).

Every output a command takes (``--record``, ``--out``, ``--record-rrd`` ...) is checked here
before the work starts, so that a mistyped path is refused in a second, not after an hour of
evaluation, and a dataset's ``index.json``, a run's ``model.json`` or the shipped
``checkpoints/MANIFEST.json`` is never replaced by a result:

- a ``--record`` path must end in ``.json`` and be absent, or hold a result record of the same
  kind (the same command rerun); anything else is refused unless ``force``;
- an output directory must be absent, or a directory that holds no foreign files (a dataset, a
  checkpoint, the checkpoint manifest, a LeRobot dataset) and whose files of the names this
  command writes are this command's own;
- an output file (``.rrd``, ``.html``) must have its suffix and must not be a directory.
"""

from __future__ import annotations

import os
from pathlib import Path

from trivla_min.core.utils import read_json

SCHEMA = "trivla-min-result/1"  # of a result record (trivla_min.core.record, which re-exports it)

# files that mark a directory as something else's: (relative path, what it is)
FOREIGN = (
    ("dataset.json", "a trivla-min dataset"),
    ("index.json", "a trivla-min dataset"),
    ("MANIFEST.json", "the shipped checkpoints' folder"),
    ("model.json", "a trained model"),
    ("train_state.json", "a training run"),
    ("meta/info.json", "a LeRobot dataset"),
)
MAX_RECORD_BYTES = 64 * 2**20  # a result record is a few hundred KB; larger is not one


def _force_hint(force_flag: str | None) -> str:
    return f" (choose another path, or pass {force_flag} to replace it)" if force_flag else " (choose another path)"


def check_parent(path: Path, flag: str) -> None:
    """The nearest existing ancestor of ``path`` must be a directory (a file in the way is refused now)."""
    p = path.parent
    while not p.exists() and p != p.parent:
        p = p.parent
    if p.exists() and not p.is_dir():
        raise ValueError(f"{flag} {path}: {p} is a file, not a directory; choose another {flag}")


def check_record_path(path: str | os.PathLike, kind: str, force: bool = False, flag: str = "--record",
                      force_flag: str | None = "--force") -> Path:  # fmt: skip
    """Refuse a ``--record`` path that is not a ``.json`` file path, is a directory, or holds
    anything but a result record of ``kind`` (unless ``force``). Returns the path."""
    path = Path(path)
    if path.suffix != ".json":
        raise ValueError(f"{flag} takes a .json path, got {path}")
    if path.is_dir():
        raise ValueError(f"{flag} {path} is a directory; give the path of a .json file")
    check_parent(path, flag)
    if not path.exists() and not path.is_symlink():
        return path
    if not path.is_file():
        raise ValueError(f"{flag} {path} exists and is not a regular file; choose another path")
    if force:
        return path
    rec = None
    if path.stat().st_size <= MAX_RECORD_BYTES:
        try:
            rec = read_json(path, what="result record")
        except ValueError:
            rec = None
    if not isinstance(rec, dict) or rec.get("schema") != SCHEMA:
        raise ValueError(f"{flag} {path} exists and is not a trivla-min result record: refusing to overwrite "
                         f"it{_force_hint(force_flag)}")  # fmt: skip
    if rec.get("kind") != kind:
        raise ValueError(f"{flag} {path} holds a {rec.get('kind')!r} record, this command writes {kind!r}: "
                         f"refusing to overwrite it{_force_hint(force_flag)}")  # fmt: skip
    return path


def check_output_dir(path: str | os.PathLike, what: str, own: dict | None = None, flag: str = "--out",
                     allow: tuple[str, ...] = ()) -> Path:  # fmt: skip
    """Refuse an output directory that is a file, holds one of ``FOREIGN`` (except ``allow``), or
    holds a file named as one of ``own`` ({name: test(path) -> bool}) that is not this command's.
    ``what`` names the output in the message ("an evaluation's results"). Returns the path."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{flag} {path} exists and is not a directory; choose another {flag}")
    check_parent(path / "x", flag)
    if not path.is_dir():
        return path
    for name, desc in FOREIGN:
        if name not in allow and (path / name).exists():
            raise ValueError(f"{flag} {path} holds {desc} ({name}), not {what}: refusing to write into it; "
                             f"choose another {flag}")  # fmt: skip
    for name, test in (own or {}).items():
        p = path / name
        if p.exists() and not _safe(test, p):
            raise ValueError(f"{flag} {path} holds a {name} that is not {what}'s: refusing to overwrite it; "
                             f"choose another {flag}")  # fmt: skip
    return path


def _safe(test, p: Path) -> bool:
    try:
        return bool(test(p))
    except (ValueError, OSError, KeyError, TypeError):
        return False


def json_with(*keys: str):
    """A test for :func:`check_output_dir`: the file is a JSON object with every key of ``keys``."""

    def test(p: Path) -> bool:
        if not p.is_file() or p.stat().st_size > MAX_RECORD_BYTES:
            return False
        obj = read_json(p)
        return isinstance(obj, dict) and all(k in obj for k in keys)

    return test


def check_output_file(path: str | os.PathLike, suffix: str, flag: str) -> Path:
    """An output file such as ``--record-html page.html``: its suffix, not a directory, its parent usable."""
    path = Path(path)
    if path.suffix != suffix:
        raise ValueError(f"{flag} takes a {suffix} path, got {path}")
    if path.exists() and not path.is_file():
        raise ValueError(f"{flag} {path} exists and is not a regular file; choose another path")
    check_parent(path, flag)
    return path
