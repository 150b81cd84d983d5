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

Plain ``.npy`` files are memory-mapped (``np.load(mmap_mode="r")``): a training window reads only
the frames it needs, with no decompression cost on a 2-core CPU.
"""

from __future__ import annotations

import hashlib
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from trivla_min.utils import atomic_write_json, fsync_dir, read_json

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


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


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
    """Scan the complete episodes, check them against dataset.json, write index.json."""
    root = Path(root)
    spec = read_spec(root)
    episodes, states, actions = [], [], []
    per_task = {}
    for task in spec["tasks"]:
        tried = dropped = 0
        for slot in range(spec["episodes_per_task"]):
            d = root / episode_dirname(task, slot)
            meta = read_json(d / "episode.json", what="episode record")
            _check_episode_files(d, meta, spec, checksums=False)
            tried += 1 + len(meta["failed_attempts"])
            dropped += len(meta["failed_attempts"])
            episodes.append(
                {
                    "path": episode_dirname(task, slot),
                    "task": task,
                    "slot": slot,
                    "length": meta["length"],
                    "variation": meta["variation"],
                    "seed": meta["seed"],
                    "instruction": meta["instruction"],
                }
            )
            states.append(np.load(d / "state.npy"))
            actions.append(np.load(d / "action.npy"))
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


def read_spec(root: str | os.PathLike) -> dict:
    root = Path(root)
    if not root.exists():
        raise DatasetError(f"no dataset at {root}: the directory does not exist")
    if not (root / "dataset.json").is_file():
        raise DatasetError(f"{root} is not a trivla-min dataset: dataset.json is missing")
    try:
        spec = read_json(root / "dataset.json", what="dataset.json")
    except ValueError as e:
        raise DatasetError(str(e)) from e
    if not isinstance(spec, dict) or spec.get("format") != FORMAT:
        raise DatasetError(f"{root}/dataset.json is not a {FORMAT} file (format={spec.get('format')!r})")
    if spec.get("version") != VERSION:
        raise DatasetError(f"{root}: dataset version {spec.get('version')} is not supported (need {VERSION})")
    return spec


def _check_episode_files(d: Path, meta: dict, spec: dict, checksums: bool) -> None:
    s = spec["image_size"]
    expected_tail = {"static": [s, s, 3], "wrist": [s, s, 3], "state": [4], "action": [4], "success": []}
    expected_tail["privileged"] = [39]
    length = meta.get("length")
    for name, dtype in ARRAYS.items():
        p = d / f"{name}.npy"
        if not p.is_file():
            raise DatasetError(f"episode {d}: {name}.npy is missing")
        try:
            a = np.load(p, mmap_mode="r")
        except Exception as e:
            raise DatasetError(f"episode {d}: {name}.npy cannot be read ({e}); truncated or corrupt") from e
        if str(a.dtype) != dtype:
            raise DatasetError(f"episode {d}: {name}.npy has dtype {a.dtype}, expected {dtype}")
        if a.shape[0] != length:
            raise DatasetError(f"episode {d}: {name}.npy has {a.shape[0]} steps, episode.json says {length}")
        if name in expected_tail and list(a.shape[1:]) != expected_tail[name]:
            raise DatasetError(f"episode {d}: {name}.npy has shape {a.shape}, expected (L, {expected_tail[name]})")
        if checksums and _sha256(p) != meta["sha256"][name]:
            raise DatasetError(f"episode {d}: {name}.npy does not match its sha256: the file is corrupt")


def verify(root: str | os.PathLike, checksums: bool = True) -> dict:
    """Check a dataset end to end; returns its index or raises :class:`DatasetError`."""
    root = Path(root)
    spec = read_spec(root)
    if not (root / "index.json").is_file():
        raise DatasetError(
            f"{root} is incomplete: index.json is missing (generation did not finish); "
            "rerun the same make_demos command to complete it"
        )
    try:
        index = read_json(root / "index.json", what="index.json")
    except ValueError as e:
        raise DatasetError(str(e)) from e
    if index.get("format") != FORMAT or index.get("version") != VERSION:
        raise DatasetError(f"{root}/index.json is not a {FORMAT} v{VERSION} index")
    expected = len(spec["tasks"]) * spec["episodes_per_task"]
    if index["num_episodes"] != expected:
        raise DatasetError(f"{root}: index lists {index['num_episodes']} episodes, dataset.json asks for {expected}")
    for ep in index["episodes"]:
        d = root / ep["path"]
        if not (d / "episode.json").is_file():
            raise DatasetError(f"episode {d} is missing")
        try:
            meta = read_json(d / "episode.json", what="episode record")
        except ValueError as e:
            raise DatasetError(str(e)) from e
        if meta.get("length") != ep["length"]:
            raise DatasetError(f"episode {d}: length {meta.get('length')} differs from the index ({ep['length']})")
        _check_episode_files(d, meta, spec, checksums=checksums)
    return index


class DemoDataset:
    """Read-only view of a complete dataset: episodes as memory-mapped arrays.

    ``episodes_per_task`` keeps the first K episodes of each task (``fraction`` the first
    ceil(f * N)): the same subset for every run, for data-efficiency experiments.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        tasks: list[str] | None = None,
        episodes_per_task: int | None = None,
        fraction: float | None = None,
        verify_checksums: bool = False,
    ):
        self.root = Path(root)
        self.spec = read_spec(self.root)
        self.index = verify(self.root, checksums=verify_checksums)
        self.stats = self.index["stats"]
        self.image_size = self.spec["image_size"]
        if fraction is not None:
            if not 0 < fraction <= 1:
                raise ValueError(f"fraction must be in (0, 1], got {fraction}")
            episodes_per_task = max(1, int(np.ceil(fraction * self.spec["episodes_per_task"])))
        if tasks is not None:
            unknown = set(tasks) - set(self.spec["tasks"])
            if unknown:
                raise ValueError(f"tasks {sorted(unknown)} are not in dataset {self.root} ({self.spec['tasks']})")
        self.tasks = list(tasks) if tasks is not None else list(self.spec["tasks"])
        self.episodes = [
            e
            for e in self.index["episodes"]
            if e["task"] in self.tasks and (episodes_per_task is None or e["slot"] < episodes_per_task)
        ]
        self._cache: dict[tuple[int, str], np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.episodes)

    def array(self, episode: int, name: str) -> np.ndarray:
        """Memory-mapped array ``name`` of episode ``episode`` (index into ``self.episodes``)."""
        key = (episode, name)
        if key not in self._cache:
            if name not in ARRAYS:
                raise KeyError(f"unknown array {name!r}; arrays: {list(ARRAYS)}")
            self._cache[key] = np.load(self.root / self.episodes[episode]["path"] / f"{name}.npy", mmap_mode="r")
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

    def __post_init__(self):
        for name in ("chunk", "video_frames", "video_stride"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"WindowConfig.{name} must be a positive int, got {v!r}")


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
