"""Small shared helpers: atomic files, checkpoints, seeds, timing, metrics logs.

Everything that writes to disk here writes to a temporary file in the same directory and
renames it into place (``os.replace`` is atomic on POSIX), so a crash or a kill never leaves a
half-written checkpoint, index or metrics file behind.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import random
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

# ---------------------------------------------------------------------------------------------
# Atomic files
# ---------------------------------------------------------------------------------------------


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` so that readers see either the old file or the whole new one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~current_umask())  # mkstemp makes 0600; follow the umask like open()
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def current_umask() -> int:
    """The process umask, read without changing it where Linux allows (/proc), else set and restored."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    old = os.umask(0o022)
    os.umask(old)
    return old


def json_safe(obj: Any) -> Any:
    """``obj`` with every non-finite float (NaN, +-inf) replaced by None: JSON has no NaN, and
    files with ``NaN`` in them are refused by other tools (jq, browsers, pandas' strict mode)."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.generic):
        return json_safe(obj.item())
    return obj


def json_dumps(obj: Any, **kwargs) -> str:
    """``json.dumps`` that writes valid JSON only: non-finite floats become null (:func:`json_safe`)."""
    return json.dumps(json_safe(obj), allow_nan=False, **kwargs)


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_bytes(path, (json_dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def write_results_dir(out: str | os.PathLike, rows_name: str, rows: list[dict], md: str, record: dict) -> None:
    """An evaluation's files, each written atomically: ``OUT/<rows_name>`` (one JSON object per line),
    ``OUT/results.md`` and, last (its presence means complete), ``OUT/results.json``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / rows_name, "".join(json.dumps(r, sort_keys=True) + "\n" for r in rows).encode())
    atomic_write_bytes(out / "results.md", md.encode())
    atomic_write_json(out / "results.json", record)


def read_json(path: str | os.PathLike, what: str = "file") -> Any:
    """Read a JSON file with an error that names the file and the problem."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    size = path.stat().st_size
    if size > MAX_JSON_BYTES:  # before it is read into memory
        raise ValueError(f"{what} {path} is {size} bytes, more than the {MAX_JSON_BYTES} a JSON file of ours may "
                         "hold; it is not one")  # fmt: skip
    try:
        return json.loads(path.read_text(), object_pairs_hook=_unique_keys)
    except _DuplicateKey as e:
        raise ValueError(f"{what} {path} holds the key {e.args[0]!r} twice in one object (which value is meant is "
                         "ambiguous); remove one") from None  # fmt: skip
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{what} {path} is not valid JSON ({e}); it may be truncated or corrupt") from e
    except RecursionError:
        raise ValueError(f"{what} {path} nests lists or objects too deeply to read; it is not one of ours") from None


MAX_JSON_BYTES = 256 * 2**20  # the largest index.json here is a few MB


class _DuplicateKey(Exception):
    """A JSON object with a key twice (json.loads keeps the last one silently)."""


def _unique_keys(pairs: list) -> dict:
    out = dict(pairs)
    if len(out) != len(pairs):
        seen: set = set()
        raise _DuplicateKey(next(k for k, _ in pairs if k in seen or seen.add(k)))
    return out


def read_json_object(path: str | os.PathLike, what: str = "file", required: dict | None = None) -> dict:
    """:func:`read_json` of a file that must hold a JSON object, with ``required`` keys of the
    given types ({key: type or tuple of types}); errors name the file, the key and what was expected."""
    obj = read_json(path, what=what)
    if not isinstance(obj, dict):
        raise ValueError(f"{what} {path}: expected a JSON object, found a JSON {_json_type(obj)}")
    for key, types in (required or {}).items():
        if key not in obj:
            raise ValueError(f"{what} {path}: the key {key!r} is missing")
        if not isinstance(obj[key], types) or (isinstance(obj[key], bool) and bool not in _as_tuple(types)):
            names = " or ".join(_JSON_NAMES.get(t, t.__name__) for t in _as_tuple(types))
            raise ValueError(f"{what} {path}: {key!r} must be a JSON {names}, found a JSON {_json_type(obj[key])}")
    return obj


_JSON_NAMES = {dict: "object", list: "list", str: "string", int: "integer", float: "number", bool: "boolean"}


def _as_tuple(t) -> tuple:
    return t if isinstance(t, tuple) else (t,)


def _json_type(v: Any) -> str:
    if v is None:
        return "null"
    for t in (bool, dict, list, str, int, float):
        if isinstance(v, t):
            return _JSON_NAMES[t]
    return type(v).__name__


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def inside(directory: str | os.PathLike, relative: str, what: str) -> Path:
    """``directory / relative``, refused unless it stays inside ``directory`` (no absolute path,
    no ``..``, no symbolic link out of it): a record must not make a reader open foreign files."""
    directory = Path(directory)
    if not isinstance(relative, str) or not relative or Path(relative).is_absolute():
        raise ValueError(f"{what}: {relative!r} is not a relative path inside {directory}")
    p = directory / relative
    base = directory.resolve()
    if p.resolve() != base and base not in p.resolve().parents:
        raise ValueError(f"{what}: {relative!r} points outside {directory}; refusing to read it")
    return p


def fsync_dir(path: str | os.PathLike) -> None:
    """Flush a directory entry (after a rename) to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# ---------------------------------------------------------------------------------------------
# Configs and checkpoints: safetensors weights + JSON config (+ normalisation statistics)
# ---------------------------------------------------------------------------------------------


def config_to_dict(cfg: Any) -> dict:
    if dataclasses.is_dataclass(cfg):
        return dataclasses.asdict(cfg)
    if isinstance(cfg, dict):
        return dict(cfg)
    raise TypeError(f"expected a dataclass or dict config, got {type(cfg).__name__}")


CHECKPOINT_FORMAT = "trivla-min-checkpoint"
CHECKPOINT_VERSION = 1


# ---------------------------------------------------------------------------------------------
# One writer per directory; training that stops on non-finite numbers
# ---------------------------------------------------------------------------------------------

LOCK_NAME = ".lock"
_HELD_LOCKS: dict[str, list] = {}  # resolved lock path -> [fd, holders in this process]


class LockedError(ValueError):
    """Another process holds a directory's lock (the message names its pid)."""


class DirLock:
    """An advisory lock (``fcntl.flock``) on ``DIR/.lock``: one writer per dataset or run directory.

    A second process refuses at once with :class:`LockedError` naming the holder's pid (written
    into the lock file); the lock goes with the process (kill -9 included), so a stale lock
    file never blocks anything. Re-entrant within one process. Use as a context manager, or keep
    the object alive for as long as the directory is written (it releases when collected)."""

    def __init__(self, directory: str | os.PathLike, what: str):
        import fcntl

        self.directory = Path(directory)
        self._key: str | None = None
        if self.directory.exists() and not self.directory.is_dir():
            raise ValueError(f"{self.directory} exists and is not a directory; choose another --out")
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            self.path = self.directory / LOCK_NAME
            key = str(self.path.resolve())
            if key in _HELD_LOCKS:
                _HELD_LOCKS[key][1] += 1
                self._key = key
                return
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        except (NotADirectoryError, FileExistsError, PermissionError) as e:
            raise ValueError(f"cannot write in {self.directory} ({e.strerror}); choose another --out") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode(errors="replace").split()
            os.close(fd)
            pid = holder[0] if holder else "unknown"
            by = " ".join(holder[1:]) or "process"
            raise LockedError(
                f"{self.directory} is in use by another {by} (pid {pid}); wait for it to finish or stop it, "
                f"then rerun (its lock is {self.path})"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()} {what}\n".encode(), 0)
        self._key = key
        _HELD_LOCKS[key] = [fd, 1]

    def release(self) -> None:
        key, self._key = self._key, None
        entry = _HELD_LOCKS.get(key) if key else None
        if entry is None:
            return
        entry[1] -= 1
        if entry[1] == 0:
            del _HELD_LOCKS[key]
            os.close(entry[0])  # closing the descriptor releases the flock

    def __enter__(self) -> DirLock:
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def __del__(self):
        with contextlib.suppress(Exception):
            self.release()


class NonFiniteError(ValueError):
    """Training produced a NaN or infinite loss or gradient; nothing was updated or saved."""


def check_finite(step: int, loss: Any, grad_norm: Any = None, what: str = "training") -> None:
    """Stop ``what`` at (1-based) ``step`` if the loss or the gradient norm is NaN or infinite.

    Call it after ``backward()`` and before ``optimizer.step()``: the weights never see the bad
    gradient and no checkpoint is written, so the last good one stays on disk for a resume."""
    import math

    for name, v in (("loss", loss), ("gradient norm", grad_norm)):
        v = float(v.detach()) if hasattr(v, "detach") else v
        if v is not None and not math.isfinite(v):
            raise NonFiniteError(
                f"{what} stopped at step {step}: the {name} is {v}; no weights were updated and the "
                "last good checkpoint is kept (check the data with inspect, or lower --lr)"
            )


# ---------------------------------------------------------------------------------------------
# Seeds
# ---------------------------------------------------------------------------------------------


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch (CPU) generators."""
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 - seeds legacy global users (e.g. libraries)
    try:
        import torch

        torch.manual_seed(seed)
    except ImportError:  # pragma: no cover - torch is a core dependency
        pass


def chapter_setup(seed: int = 0, threads: int | None = 1) -> tuple[bool, Path, Path]:
    """The first cell of a chapter: returns (QUICK, OUT, FIG).

    QUICK: ``TRIVLA_QUICK=1`` (the tests' mode: seconds, barely trained models). OUT:
    ``$TRIVLA_OUT`` or ``runs/``, where artefacts go. FIG: ``figures/out/`` (created). Also sets
    ``MUJOCO_GL=egl`` unless set (headless rendering; before mujoco is imported), the seeds, and
    torch's thread count (1: the fastest for these small models on a shared 2-core CPU, and the
    setting every latency here is reported with). Matplotlib's file-only Agg backend is chosen
    only when no IPython shell runs the chapter (plain ``python``, CI): run cell by cell in an
    editor (VS Code, PyCharm, Spyder: an IPython shell with the inline backend) the backend is
    left as the editor set it, and :func:`save_figure` shows each figure under its cell."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import matplotlib
    import torch

    if not in_ipython():
        matplotlib.use("Agg")  # plain `python`: figures go to files only, no window blocks the script
    quick = os.environ.get("TRIVLA_QUICK", "0") == "1"
    out = Path(os.environ.get("TRIVLA_OUT", "runs"))
    fig = Path("figures/out")
    fig.mkdir(parents=True, exist_ok=True)
    seed_everything(seed)
    if threads is not None:
        torch.set_num_threads(threads)
    print(f"quick mode: {quick}; artefacts in {out}/, figures in {fig}/; torch threads {torch.get_num_threads()}")
    return quick, out, fig


def in_ipython() -> bool:
    """True when an IPython shell runs this code (an editor's interactive window, a console)."""
    ipython = sys.modules.get("IPython")  # never imported here: only a running shell has loaded it
    return ipython is not None and getattr(ipython, "get_ipython", lambda: None)() is not None


def save_figure(fig, path: Path, show: bool = True, **savefig_kw) -> Path:
    """Write ``fig`` to ``path`` atomically (a temporary file, then a rename), show it under the
    cell when an IPython shell runs the chapter (unless ``show=False``: a library function whose
    caller shows the file), and close it. Returns ``path``."""
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    fig.savefig(tmp, **savefig_kw)
    tmp.replace(path)
    if show and in_ipython():
        from IPython.display import display

        display(fig)
    plt.close(fig)
    return path


def show_image(path: Path) -> Path:
    """Show a saved image under the cell when an IPython shell runs the chapter (figures drawn
    by library functions that return a path); in plain ``python`` only return ``path``."""
    if in_ipython():
        from IPython.display import Image, display

        display(Image(filename=str(path)))
    return Path(path)


def exercise_solution(name: str, *args):
    """None, unless ``TRIVLA_SOLUTIONS=1``: then the solution ``name`` of ``chapters/solutions.py``
    applied to ``args`` (the chapters' fill-in exercises call this where the reader's code goes)."""
    if os.environ.get("TRIVLA_SOLUTIONS") != "1":
        return None
    import importlib.util

    spec = importlib.util.spec_from_file_location("chapter_solutions", repo_root() / "chapters" / "solutions.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return getattr(module, name)(*args)


def derive_seed(*parts: int | str) -> int:
    """A stable 63-bit seed from a tuple of ints/strings (independent of PYTHONHASHSEED)."""
    import hashlib

    h = hashlib.sha256("/".join(str(p) for p in parts).encode()).digest()
    return int.from_bytes(h[:8], "little") & (2**63 - 1)


# ---------------------------------------------------------------------------------------------
# Timing and benchmark output
# ---------------------------------------------------------------------------------------------


def percentiles_ms(samples_s: list[float] | np.ndarray) -> dict:
    """p50/p90/mean in milliseconds of a list of durations in seconds."""
    a = np.asarray(samples_s, dtype=np.float64) * 1e3
    if a.size == 0:
        raise ValueError("no timing samples")
    return {
        "p50_ms": float(np.percentile(a, 50)),
        "p90_ms": float(np.percentile(a, 90)),
        "mean_ms": float(a.mean()),
        "n": int(a.size),
    }


def time_fn(fn, n: int = 20, warmup: int = 3, clock=time.perf_counter) -> dict:
    """Call ``fn()`` ``warmup + n`` times; return :func:`percentiles_ms` of the last ``n``.
    ``clock``: wall time by default; ``time.thread_time`` counts the calling thread's CPU time only."""
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(n):
        t0 = clock()
        fn()
        samples.append(clock() - t0)
    return percentiles_ms(samples)


def print_json_line(obj: dict) -> None:
    """Every benchmark ends its output with one line holding a JSON object of its figures."""
    print(json.dumps(obj, sort_keys=True), flush=True)


# ---------------------------------------------------------------------------------------------
# Metrics logs
# ---------------------------------------------------------------------------------------------


class JsonlLogger:
    """Append one JSON object per line; each line is flushed so a crash loses at most one."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "a", buffering=1)

    def log(self, **row: Any) -> None:
        self._f.write(json_dumps(row, sort_keys=True) + "\n")

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> JsonlLogger:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """Read a JSONL file, skipping a torn last line (a crash mid-write)."""
    rows = []
    lines = Path(path).read_text().splitlines()
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                break
            raise
    return rows


def progress(iterable=None, total: int | None = None, desc: str = "", disable: bool | None = None):
    """tqdm progress bar; quiet when stderr is not a terminal unless TRIVLA_PROGRESS=1."""
    import sys

    from tqdm.auto import tqdm

    if disable is None:
        disable = not (sys.stderr.isatty() or os.environ.get("TRIVLA_PROGRESS") == "1")
    return tqdm(iterable, total=total, desc=desc, disable=disable, dynamic_ncols=True, mininterval=1.0)


@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[int]:
    """Temporarily set torch's intra-op thread count (None leaves it)."""
    import torch

    old = torch.get_num_threads()
    if n is not None:
        torch.set_num_threads(n)
    try:
        yield torch.get_num_threads()
    finally:
        torch.set_num_threads(old)


def repo_root() -> Path:
    return Path(__file__).resolve().parents[2]  # trivla_min/core/utils.py -> the repository


def default_out_dir() -> Path:
    """Where generated artefacts go: $TRIVLA_OUT or ./runs (git-ignored)."""
    return Path(os.environ.get("TRIVLA_OUT", "runs"))


# ---------------------------------------------------------------------------------------------
# Worker processes
# ---------------------------------------------------------------------------------------------


@contextlib.contextmanager
def _main_script_hidden():
    """Spawned workers re-run the ``__main__`` *script* (``python chapters/00_x.py``) unless it has
    no ``__file__``. Workers need nothing from it (their functions live in modules), so hide it
    while they start. ``python -m`` mains and notebooks are unaffected."""
    import sys

    main = sys.modules.get("__main__")
    path = getattr(main, "__file__", None) if getattr(main, "__spec__", None) is None else None
    if path is not None:
        del main.__file__
    try:
        yield
    finally:
        if path is not None:
            main.__file__ = path


def spawn_pool(workers: int, initializer=None, initargs=()):
    """A ``multiprocessing`` pool of fresh interpreters ("spawn": safe with EGL and torch threads)
    that also works when called from a plain script such as a chapter."""
    import multiprocessing as mp

    with _main_script_hidden():
        return mp.get_context("spawn").Pool(workers, initializer=initializer, initargs=initargs)
