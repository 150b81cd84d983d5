"""Demonstration datasets: the on-disk format, its validation, and training windows.

Format ``trivla-min-demos`` version 1 (full schema in docs/DATASET.md)::

    DIR/
      dataset.json                  what was asked for (tasks, episodes per task, image size,
                                    cameras, seed, ...): written first, checked on resume
      episodes/<task>/<slot>/       one complete episode, renamed into place in one step
          static.npy   uint8   (L, H, W, 3)   third-person view o_t
          wrist.npy    uint8   (L, H, W, 3)   wrist view o_t
          state.npy    float32 (L, 4)         robot state q_t (hand xyz, gripper opening)
          action.npy   float32 (L, 4)         action a_t taken after observing o_t, in [-1, 1]
          success.npy  bool    (L,)           MetaWorld success after a_t
          privileged.npy float32 (L, 39)      MetaWorld's full observation at t: object poses and
                                              goal. NEVER a policy input (captions, probes only)
          sim_state.npy float64 (L, S)        MuJoCo integration state at t (exact replay)
          episode.json                        task, instruction, variation, seed, length, failed
                                              attempts before it, sha256 of every array
      index.json                    written last: the episode list, counts, expert success and
                                    normalisation statistics. Its presence means "complete".
      .staging/                     episodes being written (discarded on resume)
      .lock                         advisory lock of the writer (make_demos); holds its pid

Readers check what they read (fast mode by default, full on request; docs/INTEGRITY.md).

Plain ``.npy`` files are memory-mapped (``np.load(mmap_mode="r")``): a training window reads only
the frames it needs, with no decompression cost on a 2-core CPU.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from trivla_min.core.config import check_positive
from trivla_min.core.utils import atomic_write_json, fsync_dir, inside, read_json_object, sha256_file
from trivla_min.sim.tasks import normalize_task_name

FORMAT = "trivla-min-demos"
VERSION = 1

# name -> (dtype, trailing shape or None when set by the dataset: images (H, W, 3), sim (S,))
ARRAYS: dict[str, str] = {
    "static": "uint8",
    "wrist": "uint8",
    "state": "float32",
    "action": "float32",
    "success": "bool",
    "privileged": "float32",
    "sim_state": "float64",
}
VIEWS = ("static", "wrist")


class DatasetError(ValueError):
    """A dataset on disk is missing, incomplete, foreign or corrupt; the message says which."""


_sha256 = sha256_file  # the digest every episode.json records


def episode_dirname(task: str, slot: int) -> str:
    return f"episodes/{task}/{slot:04d}"


# ---------------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------------


def write_episode(root: str | os.PathLike, task: str, slot: int, arrays: dict, meta: dict, before_commit=None) -> Path:
    """Write one episode to ``.staging`` and rename it into ``episodes/<task>/<slot>``.

    The rename is the commit point: a kill before it leaves only staging debris (removed on
    resume), a kill after it leaves a complete episode. ``before_commit()`` runs just before
    the rename and may raise to abandon the episode. Returns the final directory.
    """
    root = Path(root)
    missing = set(ARRAYS) - set(arrays)
    if missing:
        raise ValueError(f"episode arrays missing: {sorted(missing)}")
    length = len(arrays["action"])
    staging = root / ".staging" / f"{task}-{slot:04d}-{os.getpid()}"
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir(parents=True)
    checksums, shapes = {}, {}
    for name, dtype in ARRAYS.items():
        a = np.ascontiguousarray(arrays[name], dtype=dtype)
        if len(a) != length:
            raise ValueError(f"array {name!r} has {len(a)} steps, action has {length}")
        p = staging / f"{name}.npy"
        with open(p, "wb") as f:
            np.save(f, a)
            f.flush()
            os.fsync(f.fileno())
        checksums[name] = _sha256(p)
        shapes[name] = list(a.shape)
    full_meta = dict(meta, task=task, slot=slot, length=length, sha256=checksums, shapes=shapes)
    atomic_write_json(staging / "episode.json", full_meta)
    final = root / episode_dirname(task, slot)
    final.parent.mkdir(parents=True, exist_ok=True)
    if before_commit is not None:
        before_commit()
    try:
        os.rename(staging, final)  # atomic; refuses to replace a complete (non-empty) episode
    except OSError:
        if not (final / "episode.json").is_file():
            raise
        # Another process (an orphaned worker of a killed run) committed this slot first; the
        # episode is a pure function of the spec, so keep the one on disk.
        shutil.rmtree(staging, ignore_errors=True)
        return final
    fsync_dir(final.parent)
    return final


def clean_staging(root: str | os.PathLike) -> int:
    """Remove half-written episodes left by a crash; returns how many were removed."""
    staging = Path(root) / ".staging"
    if not staging.exists():
        return 0
    n = 0
    for p in staging.iterdir():
        shutil.rmtree(p, ignore_errors=True)
        n += 1
    return n


def compute_stats(arrays: list[np.ndarray]) -> dict:
    """Per-dimension statistics over the concatenation of (L_i, D) arrays."""
    x = np.concatenate([np.asarray(a, np.float64) for a in arrays], axis=0)
    return {
        "mean": x.mean(0).tolist(),
        "std": x.std(0).tolist(),
        "min": x.min(0).tolist(),
        "max": x.max(0).tolist(),
        "q01": np.quantile(x, 0.01, axis=0).tolist(),
        "q99": np.quantile(x, 0.99, axis=0).tolist(),
        "count": int(x.shape[0]),
    }


def build_index(root: str | os.PathLike) -> dict:
    """Scan the complete episodes, check them against dataset.json, write index.json.

    The arrays the statistics come from (state, action) must match their sha256 and be finite:
    a damaged episode is refused by name, never folded into the statistics."""
    root = Path(root)
    spec = read_spec(root)
    episodes, states, actions = [], [], []
    per_task = {}
    for task in spec["tasks"]:
        tried = dropped = 0
        for slot in range(spec["episodes_per_task"]):
            d = root / episode_dirname(task, slot)
            meta, maps = check_episode(root, task, slot, spec, checksums=SMALL_ARRAYS)
            failed = meta.get("failed_attempts", [])
            if not isinstance(failed, list):
                raise DatasetError(f"episode record {d / 'episode.json'}: 'failed_attempts' must be a list")
            tried += 1 + len(failed)
            dropped += len(failed)
            episodes.append(
                {
                    "path": episode_dirname(task, slot),
                    "task": task,
                    "slot": slot,
                    "length": meta["length"],
                    "variation": meta["variation"],
                    "seed": meta["seed"],
                    "instruction": meta["instruction"],
                    # corpus episodes (data_tools.make_corpus) say how they were made and whether
                    # they reached success; demonstrations are all successful expert episodes
                    "behaviour": meta.get("behaviour", "expert"),
                    "succeeded": bool(meta.get("succeeded", True)),
                }
            )
            states.append(np.asarray(maps["state"]))
            actions.append(np.asarray(maps["action"]))
        per_task[task] = {
            "episodes": spec["episodes_per_task"],
            "tried": tried,
            "dropped": dropped,
            "expert_success": spec["episodes_per_task"] / tried if tried else 0.0,
        }
    tried = sum(v["tried"] for v in per_task.values())
    index = {
        "format": FORMAT,
        "version": VERSION,
        "episodes": episodes,
        "per_task": per_task,
        "num_episodes": len(episodes),
        "num_steps": int(sum(e["length"] for e in episodes)),
        "expert_success": len(episodes) / tried if tried else 0.0,
        "stats": {"state": compute_stats(states), "action": compute_stats(actions)},
    }
    atomic_write_json(root / "index.json", index)
    return index


# ---------------------------------------------------------------------------------------------
# Reading and validation
# ---------------------------------------------------------------------------------------------

# What a reader checks before it uses a dataset (docs/INTEGRITY.md has the measured cost):
#   fast (default): dataset.json, index.json and every episode.json are well-formed and agree
#       (episode list, counts, lengths, statistics recomputed from state/action); every array's
#       header, dtype, shape and exact file size; the sha256 of the small arrays (state, action,
#       success) at once, and of each large array (images, privileged, sim_state) lazily, the
#       first time this process reads it (DemoDataset.array).
#   full: the sha256 of every array up front (inspect's default).
VERIFY_MODES = ("fast", "full")
# Stated maxima of the numbers dataset.json holds, checked before they size anything (a list of
# expected episodes, an image buffer): far above any dataset here (MT50 x 30 episodes at 64 px).
MAX_EPISODES_PER_TASK = 100_000
MAX_IMAGE_SIZE = 1024
MAX_TASKS = 1000
MAX_EPISODES = 200_000  # tasks x episodes_per_task
SMALL_ARRAYS = ("state", "action", "success")
_EPISODE_KEYS = {"length": int, "sha256": dict, "variation": int, "seed": int, "instruction": str}
_INDEX_KEYS = {"episodes": list, "per_task": dict, "num_episodes": int, "num_steps": int, "stats": dict}
_STAT_KEYS = ("mean", "std", "min", "max", "q01", "q99")
_STAT_DIMS = {"state": 4, "action": 4}

# sha256 of files this process has already hashed: (path, inode, size, mtime_ns) -> digest
_HASHED: dict[tuple, str] = {}


def default_verify_mode() -> str:
    """``$TRIVLA_VERIFY`` (fast or full) or fast: how every dataset reader checks what it reads."""
    mode = os.environ.get("TRIVLA_VERIFY", "fast").strip().lower() or "fast"
    if mode not in VERIFY_MODES:
        raise ValueError(f"TRIVLA_VERIFY must be one of {VERIFY_MODES}, got {mode!r}")
    return mode


def file_sha256(path: Path) -> str:
    """sha256 of a file, computed once per process (unless the file changed since)."""
    st = path.stat()
    key = (str(path.resolve()), st.st_ino, st.st_size, st.st_mtime_ns)
    if key not in _HASHED:
        _HASHED[key] = _sha256(path)
    return _HASHED[key]


def _wrap(fn, *args, **kwargs):
    """Call a reader, turning its ValueError / FileNotFoundError into a DatasetError."""
    try:
        return fn(*args, **kwargs)
    except DatasetError:
        raise
    except (ValueError, FileNotFoundError) as e:
        raise DatasetError(str(e)) from e


def read_spec(root: str | os.PathLike) -> dict:
    root = Path(root)
    if not root.exists():
        raise DatasetError(f"no dataset at {root}: the directory does not exist")
    if not (root / "dataset.json").is_file():
        raise DatasetError(f"{root} is not a trivla-min dataset: dataset.json is missing")
    spec = _wrap(read_json_object, root / "dataset.json", what="dataset.json")
    if spec.get("format") != FORMAT:
        raise DatasetError(f"{root}/dataset.json is not a {FORMAT} file (format={spec.get('format')!r})")
    if spec.get("version") != VERSION:
        raise DatasetError(f"{root}: dataset version {spec.get('version')} is not supported (need {VERSION})")
    spec = _wrap(
        read_json_object, root / "dataset.json", what="dataset.json",
        required={"tasks": list, "episodes_per_task": int, "image_size": int},
    )  # fmt: skip
    tasks = spec["tasks"]
    if not tasks or not all(isinstance(t, str) and t and "/" not in t and t not in (".", "..") for t in tasks):
        raise DatasetError(f"{root}/dataset.json: 'tasks' must be a non-empty list of task names, got {tasks!r}")
    if len(set(tasks)) != len(tasks):
        raise DatasetError(f"{root}/dataset.json: 'tasks' lists a task twice ({tasks})")
    if spec["episodes_per_task"] < 1 or spec["image_size"] < 1:
        raise DatasetError(f"{root}/dataset.json: 'episodes_per_task' and 'image_size' must be positive")
    for key, most in (("episodes_per_task", MAX_EPISODES_PER_TASK), ("image_size", MAX_IMAGE_SIZE)):
        if spec[key] > most:  # checked before anything is sized by it
            raise DatasetError(f"{root}/dataset.json: {key!r} is {spec[key]}, more than the {most} a dataset may hold")
    if len(tasks) > MAX_TASKS or len(tasks) * spec["episodes_per_task"] > MAX_EPISODES:
        raise DatasetError(f"{root}/dataset.json: {len(tasks)} tasks x {spec['episodes_per_task']} episodes is more "
                           f"than the {MAX_EPISODES} episodes (and {MAX_TASKS} tasks) a dataset may hold")  # fmt: skip
    return spec


def read_episode_meta(d: Path) -> dict:
    """An episode's ``episode.json``, checked for the keys and types readers rely on."""
    meta = _wrap(read_json_object, d / "episode.json", what="episode record", required=_EPISODE_KEYS)
    missing = [n for n in ARRAYS if not isinstance(meta["sha256"].get(n), str)]
    if missing:
        raise DatasetError(f"episode record {d / 'episode.json'}: no sha256 for {missing}")
    if meta["length"] < 1:
        raise DatasetError(f"episode record {d / 'episode.json'}: length {meta['length']} is not positive")
    if not meta["instruction"].strip():
        raise DatasetError(f"episode record {d / 'episode.json'}: 'instruction' is empty; every episode needs one")
    return meta


def _check_episode_files(d: Path, meta: dict, spec: dict, checksums) -> dict[str, np.ndarray]:
    """Check every array's header, dtype, shape and exact file size; with ``checksums`` (True,
    or a collection of array names) their sha256 too. Returns the memory maps."""
    s = spec["image_size"]
    expected_tail = {"static": [s, s, 3], "wrist": [s, s, 3], "state": [4], "action": [4], "success": []}
    expected_tail["privileged"] = [39]
    length = meta.get("length")
    hash_names = set(ARRAYS) if checksums is True else set(checksums or ())
    maps = {}
    for name, dtype in ARRAYS.items():
        p = d / f"{name}.npy"
        if not p.is_file():
            raise DatasetError(f"episode {d}: {name}.npy is missing")
        if p.is_symlink() and d.resolve() not in p.resolve().parents:  # as a symlinked episode directory is
            raise DatasetError(f"episode {d}: {name}.npy is a symbolic link to {p.resolve()}, outside the episode; "
                               "refusing to read it (copy the file in instead)")  # fmt: skip
        try:
            a = np.load(p, mmap_mode="r")
        except Exception as e:
            raise DatasetError(f"episode {d}: {name}.npy cannot be read ({e}); truncated or corrupt") from e
        if not isinstance(a, np.memmap):
            raise DatasetError(f"episode {d}: {name}.npy is not a plain array file")
        if str(a.dtype) != dtype:
            raise DatasetError(f"episode {d}: {name}.npy has dtype {a.dtype}, expected {dtype}")
        if a.ndim == 0 or a.shape[0] != length:
            raise DatasetError(f"episode {d}: {name}.npy has {a.shape[:1]} steps, episode.json says {length}")
        if name in expected_tail and list(a.shape[1:]) != expected_tail[name]:
            raise DatasetError(f"episode {d}: {name}.npy has shape {a.shape}, expected (L, {expected_tail[name]})")
        size = p.stat().st_size
        if a.offset + a.nbytes != size:
            raise DatasetError(f"episode {d}: {name}.npy is {size} bytes, its header says {a.offset + a.nbytes}")
        if name in hash_names and file_sha256(p) != meta["sha256"][name]:
            raise DatasetError(corrupt_message(d, name, spec))
        maps[name] = a
    return maps


def check_episode(root: Path, task: str, slot: int, spec: dict, checksums=True) -> tuple[dict, dict]:
    """Check one committed episode: its record, its arrays (all sha256 with ``checksums=True``)
    and finite state/action. Returns (episode record, memory maps); raises DatasetError."""
    d = Path(root) / episode_dirname(task, slot)
    if not (d / "episode.json").is_file():
        raise DatasetError(f"episode {d}: episode.json is missing")
    meta = read_episode_meta(d)
    if meta.get("task", task) != task or meta.get("slot", slot) != slot:
        raise DatasetError(f"episode {d}: episode.json says {meta.get('task')}/{meta.get('slot')}")
    maps = _check_episode_files(d, meta, spec, checksums=checksums)
    for name in ("state", "action"):
        if not np.all(np.isfinite(maps[name])):
            raise DatasetError(f"episode {d}: {name}.npy holds NaN or infinite values")
    return meta, maps


def corrupt_message(d: Path, name: str, spec: dict | None = None) -> str:
    """A damaged array: what to delete and which command makes it again (make_demos, or
    import_lerobot for a dataset imported from LeRobot, whose dataset.json names its source)."""
    source = (spec or {}).get("lerobot_source")
    if isinstance(source, dict):
        src = source.get("path", "its LeRobot source")
        return (f"episode {d}: {name}.npy does not match its sha256: the file is corrupt; delete {d} and rerun the "
                f"import_lerobot command that imported the dataset (from {src}) to import it again")  # fmt: skip
    return (
        f"episode {d}: {name}.npy does not match its sha256: the file is corrupt; delete {d} and rerun the "
        "make_demos command that made the dataset to regenerate it"
    )


def _expected_episodes(spec: dict) -> list[tuple[str, int]]:
    return [(t, k) for t in spec["tasks"] for k in range(spec["episodes_per_task"])]


def _check_index_shape(root: Path, spec: dict, index: dict) -> None:
    """index.json's episode list and counts against dataset.json (no episode file read yet)."""
    where = f"{root}/index.json"
    if index.get("format") != FORMAT or index.get("version") != VERSION:
        raise DatasetError(f"{where} is not a {FORMAT} v{VERSION} index")
    n_expected = len(spec["tasks"]) * spec["episodes_per_task"]
    if n_expected > 2 * len(index["episodes"]) + 1000:  # before the expected list is built: the files bound it
        raise DatasetError(f"{where} lists {len(index['episodes'])} episodes, dataset.json asks for {n_expected} "
                           f"({len(spec['tasks'])} tasks x {spec['episodes_per_task']})")  # fmt: skip
    expected = _expected_episodes(spec)
    seen: dict[tuple, int] = {}
    for i, ep in enumerate(index["episodes"]):
        if not isinstance(ep, dict) or not isinstance(ep.get("task"), str) or not isinstance(ep.get("slot"), int):
            raise DatasetError(f"{where}: episode entry {i} must be an object with a task name and an integer slot")
        for key, types in (("path", str), ("length", int), ("instruction", str)):
            if not isinstance(ep.get(key), types) or isinstance(ep.get(key), bool):
                raise DatasetError(f"{where}: episode entry {i} has no valid {key!r}")
        key = (ep["task"], ep["slot"])
        if key in seen:
            raise DatasetError(f"{where} lists episode {key[0]}/{key[1]} twice (entries {seen[key]} and {i})")
        seen[key] = i
        _wrap(inside, root, ep["path"], f"{where}: episode entry {i} path")
        if ep["path"] != episode_dirname(*key):
            raise DatasetError(f"{where}: episode entry {i} ({key[0]}/{key[1]}) has path {ep['path']!r}, "
                               f"expected {episode_dirname(*key)!r}")  # fmt: skip
    missing = [f"{t}/{k}" for t, k in expected if (t, k) not in seen]
    extra = [f"{t}/{k}" for t, k in seen if (t, k) not in set(expected)]
    if missing or extra:
        more = "..." if len(missing) > 5 else ""
        raise DatasetError(f"{where} does not list the episodes dataset.json asks for "
                           f"(missing {missing[:5]}{more}, not asked for {extra[:5]})")  # fmt: skip
    if [(e["task"], e["slot"]) for e in index["episodes"]] != expected:
        raise DatasetError(f"{where}: episodes are not in dataset order (tasks as in dataset.json, slots ascending)")
    if index["num_episodes"] != len(expected):
        raise DatasetError(
            f"{root}: index lists {index['num_episodes']} episodes, dataset.json asks for {len(expected)}"
        )
    steps = sum(e["length"] for e in index["episodes"])
    if index["num_steps"] != steps:
        raise DatasetError(f"{where}: num_steps is {index['num_steps']}, its episodes hold {steps}")
    if set(index["per_task"]) != set(spec["tasks"]):
        raise DatasetError(f"{where}: per_task covers {sorted(index['per_task'])}, dataset.json has {spec['tasks']}")
    for task, row in index["per_task"].items():
        ok = isinstance(row, dict) and all(isinstance(row.get(k), int) for k in ("episodes", "tried", "dropped"))
        if not ok or not isinstance(row.get("expert_success"), (int, float)):
            raise DatasetError(
                f"{where}: per_task.{task} must hold integer episodes, tried, dropped and expert_success"
            )
    if not isinstance(index.get("expert_success"), (int, float)) or not np.isfinite(index["expert_success"]):
        raise DatasetError(f"{where}: expert_success must be a finite number, got {index.get('expert_success')!r}")


def _check_stats(root: Path, index: dict, recomputed: dict) -> None:
    where = f"{root}/index.json"
    for key, dims in _STAT_DIMS.items():
        st = index["stats"].get(key)
        if not isinstance(st, dict):
            raise DatasetError(f"{where}: stats.{key} is missing")
        for name in _STAT_KEYS:
            v = st.get(name)
            ok = isinstance(v, list) and len(v) == dims and all(isinstance(x, (int, float)) for x in v)
            if not ok or not np.all(np.isfinite(np.asarray(v, np.float64))):
                raise DatasetError(f"{where}: stats.{key}.{name} must be {dims} finite numbers, got {v!r}")
        if st.get("count") != index["num_steps"]:
            raise DatasetError(
                f"{where}: stats.{key}.count is {st.get('count')!r}, the index has {index['num_steps']} steps"
            )
        for name in _STAT_KEYS:
            if not np.allclose(st[name], recomputed[key][name], rtol=1e-6, atol=1e-9):
                raise DatasetError(
                    f"{where}: stats.{key}.{name} does not match the episodes' {key}.npy "
                    f"(index {np.round(st[name], 4).tolist()}, data {np.round(recomputed[key][name], 4).tolist()}); "
                    "rerun the make_demos command to rebuild the index"
                )


def _verify(root: Path, mode: str) -> tuple[dict, dict, list[dict]]:
    """(spec, index, episode records in index order) of a dataset checked in ``mode``."""
    if mode not in VERIFY_MODES:
        raise ValueError(f"verify mode must be one of {VERIFY_MODES}, got {mode!r}")
    spec = read_spec(root)
    if not (root / "index.json").is_file():
        raise DatasetError(
            f"{root} is incomplete: index.json is missing (generation did not finish); "
            "rerun the same make_demos command to complete it"
        )
    index = _wrap(read_json_object, root / "index.json", what="index.json")
    if index.get("format") != FORMAT or index.get("version") != VERSION:
        raise DatasetError(f"{root}/index.json is not a {FORMAT} v{VERSION} index")
    index = _wrap(read_json_object, root / "index.json", what="index.json", required=_INDEX_KEYS)
    _check_index_shape(root, spec, index)
    metas, states, actions = [], [], []
    for ep in index["episodes"]:
        d = root / ep["path"]
        if not (d / "episode.json").is_file():
            raise DatasetError(f"episode {d} is missing")
        meta = read_episode_meta(d)
        for key in ("length", "variation", "seed", "instruction"):
            if meta.get(key) != ep.get(key):
                raise DatasetError(f"episode {d}: {key} {meta.get(key)!r} differs from the index ({ep.get(key)!r})")
        if meta.get("task", ep["task"]) != ep["task"] or meta.get("slot", ep["slot"]) != ep["slot"]:
            raise DatasetError(f"episode {d}: episode.json says {meta.get('task')}/{meta.get('slot')}")
        for key, default in (("behaviour", "expert"), ("succeeded", True)):
            if key in ep and meta.get(key, default) != ep[key]:
                raise DatasetError(
                    f"episode {d}: {key} {meta.get(key, default)!r} differs from the index ({ep[key]!r})"
                )
        maps = _check_episode_files(d, meta, spec, checksums=True if mode == "full" else SMALL_ARRAYS)
        states.append(np.asarray(maps["state"]))
        actions.append(np.asarray(maps["action"]))
        metas.append(meta)
    recomputed = {"state": compute_stats(states), "action": compute_stats(actions)}
    _check_stats(root, index, recomputed)
    return spec, index, metas


def verify(root: str | os.PathLike, checksums: bool = True) -> dict:
    """Check a dataset end to end; returns its index or raises :class:`DatasetError`.

    ``checksums=True``: full mode (the sha256 of every array); False: fast mode (see VERIFY_MODES)."""
    return _verify(Path(root), "full" if checksums else "fast")[1]


def demo_variations(root: str | os.PathLike) -> dict[str, list[int]]:
    """{task: the MetaWorld variations its demonstrations were recorded in}, from the checked index
    (what a validation set of unused training variations must avoid)."""
    out: dict[str, set[int]] = {}
    for ep in _verify(Path(root), "fast")[1]["episodes"]:
        out.setdefault(ep["task"], set()).add(int(ep["variation"]))
    return {t: sorted(v) for t, v in out.items()}


def check_trainable(spec: dict, root) -> None:
    """Refuse to train on a probe set (``make_demos --probe-set``: the held-out variations 40-49),
    which would leak the scenes every evaluation and probe is scored on."""
    if spec.get("evaluation_only"):
        raise DatasetError(
            f"{root} is an evaluation/probe set (held-out variations 40-49): training on it would leak "
            "the held-out scenes; train on a dataset made without --probe-set"
        )


class DemoDataset:
    """Read-only view of a complete dataset: episodes as memory-mapped arrays.

    ``episodes_per_task`` keeps the first K episodes of each task (``fraction`` the first
    ceil(f * N)): the same subset for every run, for data-efficiency experiments.

    ``verify``: "fast" (default, or ``$TRIVLA_VERIFY``) checks the whole dataset's structure
    and statistics up front and each large array's sha256 the first time it is read; "full"
    hashes every array up front. ``verify_checksums=True`` is the older spelling of "full".
    """

    def __init__(
        self,
        root: str | os.PathLike,
        tasks: list[str] | None = None,
        episodes_per_task: int | None = None,
        fraction: float | None = None,
        verify_checksums: bool = False,
        verify: str | None = None,
    ):
        self.root = Path(root)
        self.verify_mode = "full" if verify_checksums else (verify or default_verify_mode())
        self.spec, self.index, metas = _verify(self.root, self.verify_mode)
        self.stats = self.index["stats"]
        self.image_size = self.spec["image_size"]
        if fraction is not None:
            if not 0 < fraction <= 1:
                raise ValueError(f"fraction must be in (0, 1], got {fraction}")
            episodes_per_task = max(1, int(np.ceil(fraction * self.spec["episodes_per_task"])))
        if tasks is not None:
            tasks = [normalize_task_name(t) for t in tasks]
            unknown = set(tasks) - set(self.spec["tasks"])
            if unknown:
                raise ValueError(f"tasks {sorted(unknown)} are not in dataset {self.root} ({self.spec['tasks']})")
        self.tasks = list(tasks) if tasks is not None else list(self.spec["tasks"])
        keep = [
            i
            for i, e in enumerate(self.index["episodes"])
            if e["task"] in self.tasks and (episodes_per_task is None or e["slot"] < episodes_per_task)
        ]
        self.episodes = [self.index["episodes"][i] for i in keep]
        self.metas = [metas[i] for i in keep]  # each episode's episode.json (chain segments: chain, position)
        self._sha256 = [metas[i]["sha256"] for i in keep]
        self._cache: dict[tuple[int, str], np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.episodes)

    def array(self, episode: int, name: str) -> np.ndarray:
        """Memory-mapped array ``name`` of episode ``episode`` (index into ``self.episodes``); its
        sha256 is checked the first time this process reads the file."""
        key = (episode, name)
        if key not in self._cache:
            if name not in ARRAYS:
                raise KeyError(f"unknown array {name!r}; arrays: {list(ARRAYS)}")
            d = self.root / self.episodes[episode]["path"]
            p = d / f"{name}.npy"
            if file_sha256(p) != self._sha256[episode][name]:
                raise DatasetError(corrupt_message(d, name, self.spec))
            self._cache[key] = np.load(p, mmap_mode="r")
        return self._cache[key]

    def episode(self, episode: int) -> dict:
        """All arrays of one episode (loaded into memory) plus its record."""
        out = {name: np.asarray(self.array(episode, name)) for name in ARRAYS}
        out.update(self.episodes[episode])
        return out

    def __getstate__(self):  # memory maps are reopened in DataLoader workers
        state = dict(self.__dict__)
        state["_cache"] = {}
        return state


# ---------------------------------------------------------------------------------------------
# Normalisation: min-max to [-1, 1], as GR00T N1 does for state and actions
# ---------------------------------------------------------------------------------------------


@dataclass
class Normalizer:
    """x_norm = 2 (x - min) / (max - min) - 1, per dimension; constant dimensions map to 0."""

    low: np.ndarray
    high: np.ndarray

    @classmethod
    def from_stats(cls, stats: dict) -> Normalizer:
        return cls(np.asarray(stats["min"], np.float32), np.asarray(stats["max"], np.float32))

    def _scale(self):
        span = self.high - self.low
        return np.where(span > 1e-6, span, 1.0).astype(np.float32)

    def normalize(self, x):
        import torch

        low, scale = self.low, self._scale()
        if isinstance(x, torch.Tensor):
            low, scale = torch.as_tensor(low, device=x.device), torch.as_tensor(scale, device=x.device)
        return 2 * (x - low) / scale - 1

    def unnormalize(self, x):
        import torch

        low, scale = self.low, self._scale()
        if isinstance(x, torch.Tensor):
            low, scale = torch.as_tensor(low, device=x.device), torch.as_tensor(scale, device=x.device)
        return (x + 1) / 2 * scale + low

    def to_dict(self) -> dict:
        return {"min": self.low.tolist(), "max": self.high.tolist()}


# ---------------------------------------------------------------------------------------------
# Training windows
# ---------------------------------------------------------------------------------------------


@dataclass
class WindowConfig:
    """What one training sample holds (symbols of the paper in brackets)."""

    chunk: int = 10  # H: actions a_t .. a_{t+H-1} (TriVLA's chunk of 10)
    video_frames: int = 8  # T: future frames per view for System 3
    video_stride: int = 2  # frames t + stride * k, k = 1..T
    with_video: bool = True
    with_privileged: bool = False  # simulator truth for captions / probes; never a policy input
    normalize: bool = True  # state and actions min-max normalised to [-1, 1]
    history: int = 0  # k: past actions a_{t-k} .. a_{t-1} (the policy's episodic context option); 0 = none

    def __post_init__(self):
        check_positive(self, "chunk", "video_frames", "video_stride")
        if not isinstance(self.history, int) or self.history < 0:
            raise ValueError(f"WindowConfig.history must be an int >= 0, got {self.history!r}")


class DemoWindows:
    """A torch-style map dataset of training windows, one per (episode, step).

    Item (shapes for one sample; the DataLoader adds B in front)::

        static, wrist     uint8 (3, H, W)        current views o_t (s_t^static, s_t^wrist)
        state             float32 (4,)            q_t (normalised if config.normalize)
        actions           float32 (H_a, 4)        a_t .. a_{t+H_a-1}; past the end: the last action
        action_mask       bool (H_a,)             False where padded
        future_static, future_wrist  uint8 (T, 3, H, W)  o_{t+stride*k}, k=1..T, clamped at the end
        future_mask       bool (T,)               False where clamped to the last frame
        instruction       str                     the episode's instruction l
        task, task_index  str, int
        episode, t        int                     where the window comes from
        progress          float32                 t / (L - 1)
        privileged        float32 (39,)           only with config.with_privileged
        past_actions      float32 (k, 4)          only with config.history = k > 0: a_{t-k} .. a_{t-1}
                                                  (normalised like actions; 0 where there is none)
        past_mask         bool (k,)               False before the episode's start

    A chain demonstration (data_tools.make_chain_demos: one episode per subtask segment) continues
    its history across segments: at the start of subtask j the past actions are the last ones
    of subtask j - 1 of the same chain, as the robot executed them in one scene.
    """

    def __init__(self, data: DemoDataset | str | os.PathLike, config: WindowConfig | None = None, **ds_kwargs):
        self.data = data if isinstance(data, DemoDataset) else DemoDataset(data, **ds_kwargs)
        self.config = config or WindowConfig()
        self.state_norm = Normalizer.from_stats(self.data.stats["state"])
        self.action_norm = Normalizer.from_stats(self.data.stats["action"])
        self.task_names = list(self.data.spec["tasks"])
        lengths = np.array([e["length"] for e in self.data.episodes], dtype=np.int64)
        self._offsets = np.concatenate([[0], np.cumsum(lengths)])
        self.lengths = lengths
        self._previous = self._previous_segments()

    def _previous_segments(self) -> list[int | None]:
        """For each episode, the episode of the chain segment before it, or None (not a chain
        segment, the first of its chain, or its predecessor not in this selection)."""
        metas = self.data.metas
        key = {(e["task"], m["chain"], m["position"]): i
               for i, (e, m) in enumerate(zip(self.data.episodes, metas)) if "chain" in m and "position" in m}  # fmt: skip
        return [key.get((e["task"], m["chain"], m["position"] - 1)) if "chain" in m and "position" in m else None
                for e, m in zip(self.data.episodes, metas)]  # fmt: skip

    def past_actions(self, ep: int, t: int) -> tuple[np.ndarray, np.ndarray]:
        """(k, 4) actions before step ``t`` of episode ``ep`` (raw; through earlier chain segments)
        and their (k,) validity mask; filled from the right, zeros where there is none."""
        k = self.config.history
        out, mask = np.zeros((k, 4), dtype=np.float32), np.zeros(k, dtype=bool)
        need, e, end = k, ep, t
        while need > 0 and e is not None:
            n = min(need, end)
            if n:
                out[need - n : need] = self.data.array(e, "action")[end - n : end]
                mask[need - n : need] = True
                need -= n
            e = self._previous[e]
            end = int(self.lengths[e]) if e is not None else 0
        return out, mask

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def locate(self, i: int) -> tuple[int, int]:
        if not 0 <= i < len(self):
            raise IndexError(f"window {i} out of range (dataset has {len(self)})")
        ep = int(np.searchsorted(self._offsets, i, side="right") - 1)
        return ep, int(i - self._offsets[ep])

    def __getitem__(self, i: int) -> dict:
        import torch

        cfg = self.config
        ep, t = self.locate(int(i))
        length = int(self.lengths[ep])
        rec = self.data.episodes[ep]
        item = {
            "instruction": rec["instruction"],
            "task": rec["task"],
            "task_index": self.task_names.index(rec["task"]),
            "episode": ep,
            "t": t,
            "progress": np.float32(t / max(1, length - 1)),
        }
        for v in VIEWS:
            item[v] = torch.from_numpy(np.array(self.data.array(ep, v)[t]).transpose(2, 0, 1))
        state = np.array(self.data.array(ep, "state")[t], dtype=np.float32)
        steps = np.arange(t, t + cfg.chunk)
        mask = steps < length
        actions = np.array(self.data.array(ep, "action")[np.minimum(steps, length - 1)], dtype=np.float32)
        if cfg.normalize:
            state = self.state_norm.normalize(state).astype(np.float32)
            actions = self.action_norm.normalize(actions).astype(np.float32)
        item["state"] = torch.from_numpy(state)
        item["actions"] = torch.from_numpy(actions)
        item["action_mask"] = torch.from_numpy(mask)
        if cfg.history:
            past, valid = self.past_actions(ep, t)
            if cfg.normalize:
                past = np.where(valid[:, None], self.action_norm.normalize(past), 0.0).astype(np.float32)
            item["past_actions"], item["past_mask"] = torch.from_numpy(past), torch.from_numpy(valid)
        if cfg.with_video:
            fut = t + cfg.video_stride * np.arange(1, cfg.video_frames + 1)
            item["future_mask"] = torch.from_numpy(fut <= length - 1)
            fut = np.minimum(fut, length - 1)
            for v in VIEWS:
                frames = np.array(self.data.array(ep, v)[fut])  # (T, H, W, 3)
                item[f"future_{v}"] = torch.from_numpy(frames.transpose(0, 3, 1, 2).copy())
        if cfg.with_privileged:
            item["privileged"] = torch.from_numpy(np.array(self.data.array(ep, "privileged")[t]))
        return item
