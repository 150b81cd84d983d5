"""Small shared helpers: atomic files, checkpoints, seeds, timing, metrics logs.

Everything that writes to disk here writes to a temporary file in the same directory and
renames it into place (``os.replace`` is atomic on POSIX), so a crash or a kill never leaves a
half-written checkpoint, index or metrics file behind.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import random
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
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def read_json(path: str | os.PathLike, what: str = "file") -> Any:
    """Read a JSON file with an error that names the file and the problem."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{what} {path} is not valid JSON ({e}); it may be truncated or corrupt") from e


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


def config_from_dict(cls: type, d: dict) -> Any:
    """Build dataclass ``cls`` from ``d``, refusing unknown keys (a sign of a foreign file)."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown config keys {unknown}; known: {sorted(names)}")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in d:
            v = d[f.name]
            kwargs[f.name] = tuple(v) if isinstance(v, list) else v
    return cls(**kwargs)


CHECKPOINT_FORMAT = "trivla-min-checkpoint"
CHECKPOINT_VERSION = 1


def save_checkpoint(
    directory: str | os.PathLike,
    state_dict: dict,
    config: Any,
    kind: str,
    extra: dict | None = None,
    name: str = "model",
) -> Path:
    """Save ``{name}.safetensors`` and ``{name}.json`` (kind, config, extra) atomically.

    The JSON is written last: a checkpoint is complete when its JSON exists and names the
    weights file. Tensors are made contiguous and detached; shared storage is copied.
    """
    from safetensors.torch import save as st_save

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().to("cpu").contiguous().clone() for k, v in state_dict.items()}
    atomic_write_bytes(directory / f"{name}.safetensors", st_save(tensors))
    meta = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "kind": kind,
        "weights": f"{name}.safetensors",
        "config": config_to_dict(config),
        "extra": extra or {},
    }
    atomic_write_json(directory / f"{name}.json", meta)
    return directory / f"{name}.json"


def load_checkpoint(directory: str | os.PathLike, kind: str, name: str = "model") -> tuple[dict, dict, dict]:
    """Load a checkpoint written by :func:`save_checkpoint`; returns (state_dict, config, extra).

    Raises a ValueError naming the problem on a missing, foreign or truncated checkpoint.
    """
    from safetensors.torch import load as st_load

    directory = Path(directory)
    meta = read_json(directory / f"{name}.json", what="checkpoint config")
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{directory / (name + '.json')} is not a trivla-min checkpoint")
    if meta.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"checkpoint version {meta.get('version')} not supported (expected {CHECKPOINT_VERSION})")
    if meta.get("kind") != kind:
        raise ValueError(f"checkpoint in {directory} holds a {meta.get('kind')!r}, expected a {kind!r}")
    wpath = directory / meta["weights"]
    if not wpath.is_file():
        raise FileNotFoundError(f"checkpoint weights missing: {wpath}")
    try:
        state = st_load(wpath.read_bytes())
    except Exception as e:  # safetensors raises its own error types
        raise ValueError(f"checkpoint weights {wpath} are corrupt or truncated ({e})") from e
    return state, meta["config"], meta.get("extra", {})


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
    ``MUJOCO_GL=egl`` unless set (headless rendering; before mujoco is imported), matplotlib's
    file-only Agg backend, the seeds, and torch's thread count (1: the fastest for these small
    models on a shared 2-core CPU, and the setting every latency here is reported with)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import matplotlib
    import torch

    matplotlib.use("Agg")
    quick = os.environ.get("TRIVLA_QUICK", "0") == "1"
    out = Path(os.environ.get("TRIVLA_OUT", "runs"))
    fig = Path("figures/out")
    fig.mkdir(parents=True, exist_ok=True)
    seed_everything(seed)
    if threads is not None:
        torch.set_num_threads(threads)
    print(f"quick mode: {quick}; artefacts in {out}/, figures in {fig}/; torch threads {torch.get_num_threads()}")
    return quick, out, fig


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


def time_fn(fn, n: int = 20, warmup: int = 3) -> dict:
    """Call ``fn()`` ``warmup + n`` times; return :func:`percentiles_ms` of the last ``n``."""
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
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
        self._f.write(json.dumps(row, sort_keys=True) + "\n")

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
    return Path(__file__).resolve().parent.parent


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
