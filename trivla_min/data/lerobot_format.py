"""LeRobotDataset v3.0 on disk, both ways: export our demonstrations, import theirs.

Layout written by :func:`export` (the v3.0 layout of LeRobot's ``lerobot/datasets``)::

    OUT/
      meta/trivla_min.json                    ours: the source's dataset.json and the codec
      meta/info.json                          codebase_version "v3.0", fps, robot_type, totals,
                                              data_path / video_path templates, features; written
                                              LAST: its presence means "complete"
      meta/stats.json                         per feature: min max mean std count q01 q10 q50 q90 q99
                                              (videos: per channel, (3, 1, 1), in [0, 1])
      meta/tasks.parquet                      task string (the index) -> task_index
      meta/episodes/chunk-000/file-000.parquet  one row per episode: length, tasks, where its rows
                                              (dataset_from/to_index, data/chunk_index, ...) and
                                              its frames (videos/<key>/from/to_timestamp, ...) are
      data/chunk-CCC/file-FFF.parquet         one row per frame: features + timestamp, frame_index,
                                              episode_index, index, task_index
      videos/<key>/chunk-CCC/file-FFF.mp4     the frames of the same episodes, one after the other
      .trivla_export/                         our resume records (LeRobot readers ignore it)

Feature names: ``observation.images.static`` and ``observation.images.wrist`` (videos),
``observation.state`` (q_t, 4), ``action`` (a_t, 4), ``next.success``, and our privileged
arrays under names no LeRobot policy reads as an input (``privileged.metaworld_obs`` (39),
``privileged.sim_state`` (S)). The task string of an episode is its instruction.

Video codec (``--codec``): ``lossless`` (default) is H.264 in RGB with qp 0 (FFmpeg's
``libx264rgb``, pixel format gbrp): frames decode bit-exactly, so export -> import gives the same
training windows. ``h264`` (yuv420p, crf 18) and ``av1`` (SVT-AV1, yuv420p, crf 30, LeRobot's
default codec) are smaller and lossy. All come from the FFmpeg inside the PyAV wheel.

:func:`import_dataset` goes the other way through a small mapping (docs/LEROBOT.md) and ends in
:func:`trivla_min.data.dataset.build_index` and :func:`~trivla_min.data.dataset.verify`;
:func:`resolve_dataset` lets the training commands take a LeRobot directory as ``--data``.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from trivla_min.core.utils import DirLock, atomic_write_bytes, atomic_write_json, read_json, sha256_file
from trivla_min.data import dataset as ds
from trivla_min.sim.embodiment import SUPPORTED_IMAGE_SIZES

CODEBASE_VERSION = "v3.0"
FPS = 80  # MetaWorld's control rate: frame_skip 5 x MuJoCo timestep 2.5 ms = 12.5 ms per step
ROBOT_TYPE = "sawyer"
CHUNKS_SIZE = 1000  # files per chunk directory, as LeRobot
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
INDEX_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
CAMERA_KEYS = {"static": "observation.images.static", "wrist": "observation.images.wrist"}
ARRAY_KEYS = {  # our array -> LeRobot feature
    "state": "observation.state",
    "action": "action",
    "success": "next.success",
    "privileged": "privileged.metaworld_obs",
    "sim_state": "privileged.sim_state",
}
CODECS = {  # name -> (FFmpeg encoder, pixel format, options)
    "lossless": ("libx264rgb", "rgb24", {"qp": "0", "preset": "veryfast", "g": "2"}),
    "h264": ("libx264", "yuv420p", {"crf": "18", "preset": "veryfast", "g": "2"}),
    "av1": ("libsvtav1", "yuv420p", {"crf": "30", "g": "2", "preset": "8"}),
}
EXPORT_DIR = ".trivla_export"
OURS_PATH = "meta/trivla_min.json"  # our dataset.json and the codec: only in our exports
EXPORT_FORMAT = "trivla-min-lerobot-export"


class LeRobotFormatError(ValueError):
    """A LeRobot directory is missing, not v3.0, or does not fit the mapping; the message says why."""


def _require() -> None:
    """PyAV (video, with its own FFmpeg) and pyarrow (parquet) are needed only here."""
    import importlib.util

    missing = [m for m in ("av", "pyarrow") if importlib.util.find_spec(m) is None]
    if missing:
        raise ModuleNotFoundError(f"LeRobot datasets need {' and '.join(missing)}: pip install av pyarrow")


def _chunk_file(i: int) -> tuple[int, int]:
    return i // CHUNKS_SIZE, i % CHUNKS_SIZE


def _parquet_bytes(table) -> bytes:
    import pyarrow.parquet as pq

    buf = io.BytesIO()
    pq.write_table(table, buf, compression="snappy")
    return buf.getvalue()


def feature_stats(x: np.ndarray, axis) -> dict:
    """LeRobot's per-feature statistics of ``x`` reduced over ``axis`` (kept dims for images)."""
    x = np.asarray(x, np.float64)
    keep = axis != 0
    out = {
        "min": x.min(axis=axis, keepdims=keep),
        "max": x.max(axis=axis, keepdims=keep),
        "mean": x.mean(axis=axis, keepdims=keep),
        "std": x.std(axis=axis, keepdims=keep),
    }
    for q in QUANTILES:
        out[f"q{int(round(q * 100)):02d}"] = np.quantile(x, q, axis=axis, keepdims=keep)
    if keep:
        out = {k: v[0] for k, v in out.items()}  # (1, C, 1, 1) -> (C, 1, 1)
    out = {k: np.atleast_1d(v).tolist() for k, v in out.items()}
    out["count"] = [int(x.shape[0])]
    return out


def _merge_stats(parts: list[dict]) -> dict:
    """Exact mean/std/min/max over episodes from per-episode stats; quantiles count-weighted
    (LeRobot's aggregate_stats does the same)."""
    n = np.array([p["count"][0] for p in parts], np.float64)
    w = n / n.sum()
    shape = np.asarray(parts[0]["mean"]).shape
    wb = w.reshape((-1,) + (1,) * len(shape))
    means = np.stack([np.asarray(p["mean"]) for p in parts])
    mean = (wb * means).sum(0)
    var = (wb * (np.stack([np.asarray(p["std"]) for p in parts]) ** 2 + (means - mean) ** 2)).sum(0)
    out = {
        "min": np.min([p["min"] for p in parts], axis=0).tolist(),
        "max": np.max([p["max"] for p in parts], axis=0).tolist(),
        "mean": mean.tolist(),
        "std": np.sqrt(var).tolist(),
        "count": [int(n.sum())],
    }
    for k in parts[0]:
        if k.startswith("q"):
            out[k] = (wb * np.stack([np.asarray(p[k]) for p in parts])).sum(0).tolist()
    return out


# ---------------------------------------------------------------------------------------------
# Video
# ---------------------------------------------------------------------------------------------


class VideoWriter:
    """Append uint8 (N, H, W, 3) frames to one mp4 (pts = frame number, time base 1 / fps)."""

    def __init__(self, path: str | os.PathLike, fps: int, codec: str):
        import av

        self.path, self.fps, self.codec = Path(path), fps, codec
        self.encoder, self.pix_fmt, options = CODECS[codec]
        self._out = av.open(str(self.path), "w", format="mp4")
        self._stream = self._out.add_stream(self.encoder, rate=fps, options=dict(options))
        self._stream.pix_fmt = self.pix_fmt
        self.n = 0
        self.shape = None

    def add(self, frames: np.ndarray) -> None:
        import av

        if self.shape is None:
            self.shape = frames.shape[1:3]
            self._stream.height, self._stream.width = self.shape
        for x in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(x), format="rgb24")
            frame.pts = self.n
            self.n += 1
            for packet in self._stream.encode(
                frame if self.pix_fmt == "rgb24" else frame.reformat(format=self.pix_fmt)
            ):
                self._out.mux(packet)

    def close(self) -> dict:
        """Flush and close; returns the feature's ``info`` entry as LeRobot writes it."""
        for packet in self._stream.encode():
            self._out.mux(packet)
        self._out.close()
        import av

        with av.open(str(self.path)) as f:
            pix_fmt = f.streams.video[0].codec_context.pix_fmt  # as a decoder sees it (lossless: gbrp)
        return {
            "video.height": int(self.shape[0]),
            "video.width": int(self.shape[1]),
            "video.codec": {"libx264rgb": "h264", "libx264": "h264", "libsvtav1": "av1"}[self.encoder],
            "video.pix_fmt": pix_fmt,
            "video.is_depth_map": False,
            "video.fps": self.fps,
            "video.channels": 3,
            "has_audio": False,
        }


def encode_video(path: str | os.PathLike, frames: np.ndarray, fps: int, codec: str) -> dict:
    """Encode uint8 (N, H, W, 3) frames to an mp4 at ``path``."""
    w = VideoWriter(path, fps, codec)
    w.add(frames)
    return w.close()


class VideoReader:
    """Frames of mp4 files by frame number (timestamp x fps), read forward with PyAV.

    Episodes of one file are read in order, so one pass decodes each frame once; asking for an
    earlier frame reopens the file. Holds one decoded frame at a time."""

    def __init__(self, fps: float):
        self.fps = fps
        self._path = None
        self._container = None
        self._frames = None
        self._next = 0  # frame number the iterator yields next

    def _open(self, path: str) -> None:
        import av

        self.close()
        try:
            self._container = av.open(path)
        except av.error.FFmpegError as e:
            raise LeRobotFormatError(f"video {path} cannot be opened ({e})") from e
        stream = self._container.streams.video[0]
        self._frames = ((f, stream.time_base) for f in self._container.decode(stream))
        self._path, self._next = path, 0

    def read(self, path: str | os.PathLike, first: int, n: int) -> np.ndarray:
        """uint8 (n, H, W, 3): frames first .. first + n - 1 of ``path``."""
        import av

        path = str(path)
        if path != self._path or first < self._next:
            self._open(path)
        out = []
        try:
            while len(out) < n:
                frame, tb = next(self._frames)
                k = int(round(float(frame.pts * tb) * self.fps)) if frame.pts is not None else self._next
                self._next = k + 1
                if k >= first:
                    if k != first + len(out):
                        raise LeRobotFormatError(f"video {path}: frame {first + len(out)} is missing (found {k})")
                    out.append(frame.to_ndarray(format="rgb24"))
        except StopIteration:
            raise LeRobotFormatError(
                f"video {path}: needs frames {first}..{first + n - 1}, the video ends at {self._next - 1}"
            ) from None
        except av.error.FFmpegError as e:
            raise LeRobotFormatError(f"video {path} cannot be decoded ({e})") from e
        return np.stack(out)

    def close(self) -> None:
        if self._container is not None:
            self._container.close()
        self._container = self._frames = self._path = None


def decode_video(path: str | os.PathLike, fps: float) -> np.ndarray:
    """All frames of an mp4 as uint8 (N, H, W, 3), checked to follow one another in time."""
    import av

    frames = []
    with av.open(str(path)) as f:
        stream = f.streams.video[0]
        for frame in f.decode(stream):
            k = int(round(float(frame.pts * stream.time_base) * fps)) if frame.pts is not None else len(frames)
            if k != len(frames):
                raise LeRobotFormatError(f"video {path}: frame {len(frames)} is missing (found {k})")
            frames.append(frame.to_ndarray(format="rgb24"))
    return np.stack(frames)


# ---------------------------------------------------------------------------------------------
# Export
# ---------------------------------------------------------------------------------------------


def export_features(image_size: int, sim_dim: int) -> dict:
    s = image_size
    video = {"dtype": "video", "shape": [s, s, 3], "names": ["height", "width", "channels"]}
    feats = {key: dict(video) for key in CAMERA_KEYS.values()}
    feats.update(
        {
            "observation.state": {
                "dtype": "float32",
                "shape": [4],
                "names": ["hand_x", "hand_y", "hand_z", "gripper_open"],
            },
            "action": {"dtype": "float32", "shape": [4], "names": ["dx", "dy", "dz", "grip"]},
            "next.success": {"dtype": "bool", "shape": [1], "names": None},
            "privileged.metaworld_obs": {"dtype": "float32", "shape": [39], "names": None},
            "privileged.sim_state": {"dtype": "float64", "shape": [sim_dim], "names": None},
        }
    )
    for name, dtype in (
        ("timestamp", "float32"),
        ("frame_index", "int64"),
        ("episode_index", "int64"),
        ("index", "int64"),
        ("task_index", "int64"),
    ):
        feats[name] = {"dtype": dtype, "shape": [1], "names": None}
    return feats


def _open_videos(out: Path, chunk: int, file: int, codec: str) -> tuple[dict, dict]:
    """Start one video per camera for data file (chunk, file): (temporary writers, final paths)."""
    writers, paths = {}, {}
    for v, key in CAMERA_KEYS.items():  # frames stream into the two videos, one episode at a time
        paths[v] = out / VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file)
        paths[v].parent.mkdir(parents=True, exist_ok=True)
        writers[v] = VideoWriter(paths[v].with_name(f".{paths[v].name}.{os.getpid()}.tmp.mp4"), FPS, codec)
    return writers, paths


def _add_episode(cols: dict, writers: dict, ep: dict, e: int, start: int, task: int, sim_dim: int) -> tuple[dict, int]:
    """Append episode ``e``'s frame rows to ``cols`` and its frames to ``writers``; return (its stats, sim width)."""
    n = ep["length"]
    cols["timestamp"].append(np.arange(n, dtype=np.float32) / FPS)
    cols["frame_index"].append(np.arange(n, dtype=np.int64))
    cols["episode_index"].append(np.full(n, e, np.int64))
    cols["index"].append(np.arange(start, start + n, dtype=np.int64))
    cols["task_index"].append(np.full(n, task, np.int64))
    stats = {}
    sim_width = ep["sim_state"].shape[1]  # MuJoCo's state size differs between tasks: pad with NaN
    ep["sim_state"] = np.pad(ep["sim_state"], ((0, 0), (0, sim_dim - sim_width)), constant_values=np.nan)
    for name, key in ARRAY_KEYS.items():
        cols[key].append(ep[name])
        if name != "sim_state":
            stats[key] = feature_stats(ep[name].reshape(n, -1), axis=0)
    for v, key in CAMERA_KEYS.items():
        writers[v].add(ep[v])
        sub = ep[v][np.linspace(0, n - 1, min(n, 100)).astype(int)].transpose(0, 3, 1, 2) / 255.0
        stats[key] = feature_stats(sub, axis=(0, 2, 3))
    return stats, sim_width


def _episode_row(
    data: ds.DemoDataset, e: int, ep: dict, chunk: int, file: int, start: int, in_file: int, sim_width: int
) -> dict:
    """Episode ``e``'s row of meta/episodes: length, task, where its frame rows and video frames are."""
    n = ep["length"]
    meta = read_json(data.root / data.episodes[e]["path"] / "episode.json", what="episode record")
    meta = {k: v for k, v in meta.items() if k not in ("sha256", "shapes")}
    row = {
        "episode_index": e,
        "tasks": [ep["instruction"]],
        "length": n,
        "data/chunk_index": chunk,
        "data/file_index": file,
        "dataset_from_index": start,
        "dataset_to_index": start + n,
        "meta/episodes/chunk_index": 0,
        "meta/episodes/file_index": 0,
        "trivla.task": ep["task"],
        "trivla.episode": json.dumps(meta, sort_keys=True),
        "trivla.sim_state_dim": sim_width,
    }
    for key in CAMERA_KEYS.values():
        row.update(
            {
                f"videos/{key}/chunk_index": chunk,
                f"videos/{key}/file_index": file,
                f"videos/{key}/from_timestamp": in_file / FPS,
                f"videos/{key}/to_timestamp": (in_file + n) / FPS,
            }
        )
    return row


def _write_data_file(path: Path, cols: dict) -> None:
    """Write the frame rows ``cols`` (feature -> per-episode arrays) as one parquet data file."""
    import pyarrow as pa

    arrays = {}
    for key, parts in cols.items():
        x = np.concatenate(parts)
        if x.ndim == 1:
            arrays[key] = pa.array(x)
        else:  # fixed-size lists, as LeRobot's datasets.Sequence(length=D) features
            arrays[key] = pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1)), x.shape[1])
    arrays["next.success"] = pa.array(np.concatenate(cols["next.success"]).reshape(-1).astype(bool))
    atomic_write_bytes(path, _parquet_bytes(pa.table(arrays)))


def _close_videos(writers: dict, paths: dict) -> dict:
    """Finish the videos and move them to their final paths; return each camera's ``info`` entry."""
    video_info = {}
    for v, key in CAMERA_KEYS.items():
        video_info[key] = writers[v].close()
        os.replace(writers[v].path, paths[v])
    return video_info


def _write_unit(
    out: Path,
    unit: int,
    data: ds.DemoDataset,
    episodes: list[int],
    first_frame: int,
    task_index: dict,
    codec: str,
    sim_dim: int,
) -> dict:
    """Write data file ``unit`` and its two videos (episodes ``episodes``); return their record."""
    chunk, file = _chunk_file(unit)
    cols = {k: [] for k in (*INDEX_COLUMNS, *ARRAY_KEYS.values())}
    writers, paths = _open_videos(out, chunk, file, codec)
    rows = []
    start, in_file = first_frame, 0
    for e in episodes:
        ep = data.episode(e)
        n = ep["length"]
        stats, sim_width = _add_episode(cols, writers, ep, e, start, task_index[ep["instruction"]], sim_dim)
        row = _episode_row(data, e, ep, chunk, file, start, in_file, sim_width)
        rows.append({"row": row, "stats": stats})
        start += n
        in_file += n
    _write_data_file(out / DATA_PATH.format(chunk_index=chunk, file_index=file), cols)
    video_info = _close_videos(writers, paths)
    files = {rel: sha256_file(out / rel) for rel in _unit_files(unit)}  # checked whenever the export is rerun
    return {"unit": unit, "episodes": rows, "frames": start - first_frame, "video_info": video_info, "files": files}


def _unit_files(unit: int) -> list[str]:
    """The files of data file ``unit``, relative to the export: its parquet and its two videos."""
    chunk, file = _chunk_file(unit)
    return [
        DATA_PATH.format(chunk_index=chunk, file_index=file),
        *(VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file) for key in CAMERA_KEYS.values()),
    ]


def _unit_damage(out: Path, unit: int, rec) -> str | None:
    """Why the finished unit ``unit`` (its record ``rec``) cannot be trusted, or None: every file
    must exist and match the sha256 its record holds (a record without them is redone)."""
    files = rec.get("files") if isinstance(rec, dict) else None
    if not isinstance(files, dict) or sorted(files) != sorted(_unit_files(unit)):
        return "its record holds no checksums (written before they were recorded)"
    for rel, digest in files.items():
        if not (out / rel).is_file():
            return f"{rel} is missing"
        if sha256_file(out / rel) != digest:
            return f"{rel} does not match its sha256 (truncated, damaged or replaced)"
    return None


def _start_export(out: Path, job: dict) -> None:
    """Record the export job in ``out``, or check that ``out`` holds an export of the same job."""
    rec_dir = out / EXPORT_DIR
    if (rec_dir / "job.json").is_file():
        old = read_json(rec_dir / "job.json", what="export record")
        diff = {k: (old.get(k), v) for k, v in job.items() if old.get(k) != v}
        if diff:
            raise SystemExit(
                f"error: {out} was exported with other settings or from other data ({diff}); use a new --out"
            )
    elif out.exists() and any(p.name != EXPORT_DIR for p in out.iterdir()):  # EXPORT_DIR: our lock, taken first
        raise SystemExit(f"error: {out} exists, is not empty and is not an export of ours; choose another --out")
    else:
        atomic_write_json(rec_dir / "job.json", job)


def _write_units(
    out: Path, data: ds.DemoDataset, units: list, task_index: dict, codec: str, sim_dim: int, log
) -> list[dict]:
    """Write every data file not written yet (resuming a killed run); return all their records."""
    lengths = [e["length"] for e in data.episodes]
    for p in [*out.glob("data/**/.*.tmp*"), *out.glob("videos/**/.*.tmp*"), *out.glob("meta/**/.*.tmp*")]:
        p.unlink()  # half-written files of a killed run
    records = []
    for u, eps in enumerate(units):
        rec_path = out / EXPORT_DIR / f"unit-{u:05d}.json"
        if rec_path.is_file():  # a finished unit is trusted only if every file still has its recorded sha256
            rec = read_json(rec_path, what="export unit record")
            why = _unit_damage(out, u, rec)
            if why is None:
                records.append(rec)
                continue
            log(f"  file {u + 1}/{len(units)}: {why}; writing it again")
            rec_path.unlink()
        log(f"  file {u + 1}/{len(units)}: episodes {eps[0]}-{eps[-1]}")
        rec = _write_unit(out, u, data, eps, int(sum(lengths[: eps[0]])), task_index, codec, sim_dim)
        atomic_write_json(rec_path, rec)
        records.append(read_json(rec_path, what="export unit record"))  # as a resumed run sees it
    return records


def _write_episodes_and_tasks(out: Path, rows: list[dict], per_ep_stats: list[dict], tasks: list[str]) -> None:
    """Write meta/episodes (one row per episode, with its stats) and meta/tasks.parquet."""
    import pyarrow as pa

    ep_table = {k: [r[k] for r in rows] for k in rows[0]}
    for key in per_ep_stats[0]:
        for stat in per_ep_stats[0][key]:
            ep_table[f"stats/{key}/{stat}"] = [s[key][stat] for s in per_ep_stats]
    atomic_write_bytes(out / EPISODES_PATH, _parquet_bytes(pa.table(ep_table)))
    atomic_write_bytes(
        out / "meta/tasks.parquet",
        _parquet_bytes(
            pa.table(
                {"task_index": pa.array(range(len(tasks)), pa.int64()), "__index_level_0__": tasks},
                metadata={b"pandas": _pandas_index_metadata()},
            )
        ),
    )


def _export_info(data: ds.DemoDataset, video_info: dict, n_episodes: int, n_tasks: int, sim_dim: int) -> dict:
    """The contents of meta/info.json: version, totals, path templates and features."""
    features = export_features(data.image_size, sim_dim)
    for key in CAMERA_KEYS.values():
        features[key]["info"] = video_info[key]
    return {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": ROBOT_TYPE,
        "total_episodes": n_episodes,
        "total_frames": int(sum(e["length"] for e in data.episodes)),
        "total_tasks": n_tasks,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": FPS,
        "splits": {"train": f"0:{n_episodes}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH,
        "features": features,
    }


def export(
    source: str | os.PathLike, out: str | os.PathLike, codec: str = "lossless", episodes_per_file: int = 50, log=print
) -> dict:
    """Export dataset ``source`` to LeRobot v3.0 at ``out`` (resumable); returns info.json."""
    _require()
    if codec not in CODECS:
        raise ValueError(f"codec must be one of {sorted(CODECS)}, got {codec!r}")
    if episodes_per_file < 1:
        raise ValueError(f"episodes_per_file must be at least 1, got {episodes_per_file}")
    source, out = Path(source), Path(out)
    data = ds.DemoDataset(source, verify_checksums=True)
    index_sha = hashlib.sha256((source / "index.json").read_bytes()).hexdigest()
    job = {
        "format": EXPORT_FORMAT,
        "source": str(source.resolve()),
        "source_index_sha256": index_sha,
        "codec": codec,
        "episodes_per_file": episodes_per_file,
        "fps": FPS,
    }
    if out.is_dir() and not (out / EXPORT_DIR).is_dir() and any(out.iterdir()):  # before the lock writes there
        raise SystemExit(f"error: {out} exists, is not empty and is not an export of ours; choose another --out")
    lock = DirLock(out / EXPORT_DIR, "export_lerobot")  # one export per folder, before anything is written
    _start_export(out, job)
    tasks = list(dict.fromkeys(e["instruction"] for e in data.episodes))
    task_index = {t: i for i, t in enumerate(tasks)}
    n = len(data.episodes)
    units = [list(range(i, min(i + episodes_per_file, n))) for i in range(0, n, episodes_per_file)]
    sim_dim = max(int(data.array(e, "sim_state").shape[1]) for e in range(len(data)))
    records = _write_units(out, data, units, task_index, codec, sim_dim, log)
    rows = [r["row"] for rec in records for r in rec["episodes"]]
    per_ep_stats = [r["stats"] for rec in records for r in rec["episodes"]]
    _write_episodes_and_tasks(out, rows, per_ep_stats, tasks)
    stats = {key: _merge_stats([s[key] for s in per_ep_stats]) for key in per_ep_stats[0]}
    atomic_write_json(out / "meta/stats.json", stats)
    info = _export_info(data, records[0]["video_info"], len(rows), len(tasks), sim_dim)
    ours = {  # beside info.json, whose schema LeRobot checks (it warns about unknown keys)
        "format": EXPORT_FORMAT,
        "dataset_spec": data.spec,
        "codec": codec,
        "files": len(units),
        "note": "exported by python -m data_tools.export_lerobot; features privileged.* are simulator "
        "truth, never a policy input",
    }
    atomic_write_json(out / OURS_PATH, ours)
    atomic_write_json(out / "meta/info.json", info)  # last: the export is complete
    del lock
    return info


def _pandas_index_metadata() -> bytes:
    """pandas metadata that makes ``pd.read_parquet`` use the task strings as the index
    (LeRobot's tasks.parquet is a DataFrame indexed by task)."""
    return json.dumps(
        {
            "index_columns": ["__index_level_0__"],
            "column_indexes": [],
            "columns": [
                {
                    "name": "task_index",
                    "field_name": "task_index",
                    "pandas_type": "int64",
                    "numpy_type": "int64",
                    "metadata": None,
                },
                {
                    "name": None,
                    "field_name": "__index_level_0__",
                    "pandas_type": "unicode",
                    "numpy_type": "object",
                    "metadata": None,
                },
            ],
            "creator": {"library": "pyarrow"},
            "pandas_version": "2.0.0",
        }
    ).encode()


# ---------------------------------------------------------------------------------------------
# Import
# ---------------------------------------------------------------------------------------------

DEFAULT_MAPPING = {
    # our view -> LeRobot camera key; null: take the first / second video key of the dataset
    "static": None,
    "wrist": None,
    "state": "observation.state",
    "state_indices": [0, 1, 2, 3],  # which 4 entries of the state are hand xyz, gripper
    "action": "action",
    "success": "next.success",  # optional; absent -> all False, recorded as absent
    # task name per episode: a column of meta/episodes (ours: trivla.task), else the task string
    # through "task_names" ({"task string": "reach"}), else the task string made a slug
    "task_names": {},
    "image_size": None,  # frames resized to this square size; null: the dataset's if 64/96/128/224, else 64
}


def load_mapping(path: str | os.PathLike | None) -> dict:
    mapping = dict(DEFAULT_MAPPING)
    if path is None:
        return mapping
    user = read_json(path, what="mapping config")
    unknown = sorted(set(user) - set(DEFAULT_MAPPING))
    if unknown:
        raise LeRobotFormatError(f"mapping {path}: unknown keys {unknown}; known: {sorted(DEFAULT_MAPPING)}")
    mapping.update(user)
    return mapping


def is_lerobot_dir(path: str | os.PathLike) -> bool:
    return (Path(path) / "meta" / "info.json").is_file() and not (Path(path) / "dataset.json").is_file()


def read_info(src: Path) -> dict:
    if not (src / "meta" / "info.json").is_file():
        raise LeRobotFormatError(f"{src} is not a LeRobot dataset: meta/info.json is missing")
    info = read_json(src / "meta" / "info.json", what="LeRobot info.json")
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3."):
        raise LeRobotFormatError(
            f"{src}: LeRobot dataset version {version!r} is not supported (need v3.x; "
            "convert v2.1 with LeRobot's convert_dataset_v21_to_v30)"
        )
    return info


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")[:60] or "task"


def _resize(frames: np.ndarray, size: int) -> np.ndarray:
    from PIL import Image

    if frames.shape[1:3] == (size, size):
        return frames
    return np.stack([np.asarray(Image.fromarray(f).resize((size, size), Image.BILINEAR)) for f in frames])


def _map_cameras(src: Path, feats: dict, mapping: dict) -> dict:
    """Our view -> the LeRobot video feature that fills it (the mapping's, else the dataset's first / second)."""
    videos = [k for k, f in feats.items() if f.get("dtype") == "video"]
    cams = {}
    for i, view in enumerate(ds.VIEWS):
        key = mapping[view] or (videos[i] if i < len(videos) else None)
        if key is None or feats.get(key, {}).get("dtype") != "video":
            raise LeRobotFormatError(
                f"{src}: camera for {view!r} is {key!r}, which is not a video feature "
                f'(video features: {videos}); set "{view}" in the mapping'
            )
        cams[view] = key
    return cams


def _check_features(src: Path, feats: dict, mapping: dict) -> None:
    """Raise LeRobotFormatError unless the mapped state and action exist and the action has 4 entries."""
    for role in ("state", "action"):
        if mapping[role] not in feats:
            raise LeRobotFormatError(
                f"{src}: feature {mapping[role]!r} ({role}) is not in info.json "
                f'(features: {sorted(feats)}); set "{role}" in the mapping'
            )
    if feats[mapping["action"]]["shape"][-1] != 4:
        raise LeRobotFormatError(
            f"{src}: action {mapping['action']!r} has shape {feats[mapping['action']]['shape']}, "
            "need 4 (dx, dy, dz, grip)"
        )


def _image_size(static: dict, mapping: dict, spec0: dict, log) -> int:
    """Frame size of the import: the mapping's, our export's, else the dataset's if supported, else 64."""
    names = static.get("names") or []
    h = static["shape"][names.index("height") if "height" in names else 0]
    size = mapping["image_size"] or spec0.get("image_size")
    if not size:
        size = h if h in SUPPORTED_IMAGE_SIZES else 64
        if size != h:
            log(f'note: frames of {h} pixels are resized to 64 (set "image_size" in the mapping to choose)')
    return int(size)


def _read_episodes(src: Path) -> list[dict]:
    """The rows of meta/episodes, sorted by episode index (LeRobotFormatError if there are none)."""
    import pyarrow.parquet as pq  # after the check that says how to install it

    episodes = pq.read_table(src / "meta" / "episodes").to_pylist() if (src / "meta" / "episodes").is_dir() else []
    if not episodes:
        raise LeRobotFormatError(f"{src}: meta/episodes holds no episode")
    episodes.sort(key=lambda r: r["episode_index"])
    return episodes


def _task_of(row: dict, mapping: dict) -> str:
    """Our task name of an episode: its trivla.task column, else its task string mapped or made a slug."""
    if row.get("trivla.task"):
        return row["trivla.task"]
    text = row["tasks"][0]
    return mapping["task_names"].get(text, _slug(text))


def _group_by_task(episodes: list[dict], mapping: dict, log) -> tuple[dict[str, list[dict]], int, list]:
    """Episodes by task, how many each task keeps (the fewest any has), and the episodes dropped for that."""
    by_task: dict[str, list[dict]] = {}
    for row in episodes:
        by_task.setdefault(_task_of(row, mapping), []).append(row)
    per_task = min(len(v) for v in by_task.values())
    dropped = [r["episode_index"] for v in by_task.values() for r in v[per_task:]]
    if dropped:
        log(
            f"warning: tasks have unequal episode counts; keeping the first {per_task} of each, "
            f"dropping episodes {dropped}"
        )
    return by_task, per_task, dropped


def _import_spec(info: dict, spec0: dict, ours: bool, source: dict, tasks: list, per_task: int, size: int) -> dict:
    """dataset.json of the import: our export's spec if it is one, else what LeRobot's info tells."""
    spec = (
        dict(spec0)
        if ours
        else {
            "format": ds.FORMAT,
            "version": ds.VERSION,
            "family": "lerobot",
            "embodiment": info.get("robot_type"),
            "seed": -1,  # unknown: imported
            "variation_split": "unknown: imported from LeRobot",
        }
    )
    spec.update(
        {
            "format": ds.FORMAT,
            "version": ds.VERSION,
            "tasks": tasks,
            "episodes_per_task": per_task,
            "image_size": size,
            "lerobot_source": source,
        }
    )
    return spec


def _start_import(out: Path, spec: dict) -> None:
    """Write dataset.json into a new ``out``, or check that ``out`` holds an import of the same spec."""
    if (out / "dataset.json").is_file():
        old = read_json(out / "dataset.json", what="dataset.json")
        if old != json.loads(json.dumps(spec)):
            raise LeRobotFormatError(
                f"{out} already holds an import of other data or with another mapping; "
                "remove it or choose another --out"
            )
    elif out.exists() and any(out.iterdir()):
        raise LeRobotFormatError(f"{out} exists, is not empty and is not a trivla-min dataset; choose another --out")
    else:
        atomic_write_json(out / "dataset.json", spec)


@dataclass
class _Import:
    """What every episode of one import needs: the source, its mapping and the open video readers."""

    src: Path
    info: dict
    mapping: dict
    cams: dict  # our view -> LeRobot video key
    size: int
    ours: bool  # the source is an export of ours
    readers: dict  # our view -> VideoReader: one forward pass over each video file


class _EpisodeRows(NamedTuple):
    """One episode's rows of a data file: the file's columns, which rows, in which order."""

    cols: dict
    sel: np.ndarray
    order: np.ndarray
    n: int

    def column(self, key: str) -> np.ndarray:
        """Column ``key`` of the episode's rows in frame order (list cells stacked into an array)."""
        c = self.cols[key]
        return np.stack(c[self.sel][self.order]) if c.dtype == object else c[self.sel][self.order]


def _episode_rows(imp: _Import, row: dict, data_cache: dict) -> _EpisodeRows:
    """The data rows of episode ``row``, from its data file (the last file read is kept in ``data_cache``)."""
    import pyarrow.parquet as pq

    data_file = imp.info["data_path"].format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
    if data_file not in data_cache:
        data_cache.clear()
        table = pq.read_table(imp.src / data_file)
        data_cache[data_file] = {c: table.column(c).to_numpy(zero_copy_only=False) for c in table.column_names}
    cols = data_cache[data_file]
    sel = cols["episode_index"] == row["episode_index"]
    order = np.argsort(cols["frame_index"][sel])
    n = int(sel.sum())
    if n != row["length"]:
        raise LeRobotFormatError(
            f"{imp.src}/{data_file}: episode {row['episode_index']} has {n} rows, meta/episodes says {row['length']}"
        )
    return _EpisodeRows(cols, sel, order, n)


def _episode_arrays(rows: _EpisodeRows, row: dict, mapping: dict) -> tuple[dict, list[str]]:
    """Our arrays of one episode but the frames, and the names of those the dataset lacks (zeros)."""
    n, col = rows.n, rows.column
    arrays = {"action": col(mapping["action"]).astype(np.float32)}
    arrays["state"] = col(mapping["state"]).astype(np.float32)[:, list(mapping["state_indices"])]
    absent = []
    for name, key, zero in (
        ("success", mapping["success"], None),
        ("privileged", ARRAY_KEYS["privileged"], (39,)),
        ("sim_state", ARRAY_KEYS["sim_state"], (1,)),
    ):
        if key in rows.cols:
            arrays[name] = col(key).reshape((n,) + (() if zero is None else (-1,)))
        else:
            absent.append(name)
            arrays[name] = np.zeros((n,) + (zero or ()), ds.ARRAYS[name])
    if row.get("trivla.sim_state_dim"):  # ours: drop the NaN padding of the export
        arrays["sim_state"] = arrays["sim_state"][:, : row["trivla.sim_state_dim"]]
    return arrays, absent


def _episode_frames(imp: _Import, rows: _EpisodeRows, row: dict) -> dict:
    """Our view -> the episode's frames, read from its videos at its rows' timestamps and resized."""
    fps = imp.info["fps"]
    frames_of = {}
    for view, key in imp.cams.items():
        vfile = imp.info["video_path"].format(
            video_key=key,
            chunk_index=row[f"videos/{key}/chunk_index"],
            file_index=row[f"videos/{key}/file_index"],
        )
        first = int(round(row[f"videos/{key}/from_timestamp"] * fps))
        ts = rows.column("timestamp").astype(np.float64) if "timestamp" in rows.cols else np.arange(rows.n) / fps
        idx = first + np.rint(ts * fps).astype(int)
        frames = imp.readers[view].read(imp.src / vfile, int(idx.min()), int(idx.max() - idx.min() + 1))
        frames_of[view] = _resize(frames[idx - idx.min()], imp.size)
    return frames_of


def _episode_meta(imp: _Import, row: dict, absent: list[str]) -> dict:
    """episode.json of one imported episode: ours as exported, else what LeRobot tells of it."""
    if imp.ours and row.get("trivla.episode"):
        meta = json.loads(row["trivla.episode"])
        for k in ("task", "slot", "length"):
            meta.pop(k, None)
    else:
        meta = {
            "instruction": row["tasks"][0],
            "variation": -1,  # unknown: not one of our MetaWorld variations
            "seed": -1,
            "failed_attempts": [],
            "embodiment": imp.info.get("robot_type"),
            "family": "lerobot",
        }
    meta["lerobot_episode_index"] = int(row["episode_index"])
    if absent:
        meta["absent"] = absent  # zeros stand in for these arrays: never use them as data
    return meta


def _import_episodes(imp: _Import, out: Path, by_task: dict[str, list[dict]], per_task: int) -> None:
    """Write the first ``per_task`` episodes of each task in episode order, skipping those already written."""
    data_cache: dict[str, dict] = {}
    jobs = sorted(
        (
            (row["episode_index"], task, slot, row)
            for task, rows in by_task.items()
            for slot, row in enumerate(rows[:per_task])
        ),
        key=lambda j: j[0],
    )
    for _, task, slot, row in jobs:
        if (out / ds.episode_dirname(task, slot) / "episode.json").is_file():
            continue
        rows = _episode_rows(imp, row, data_cache)
        arrays, absent = _episode_arrays(rows, row, imp.mapping)
        arrays.update(_episode_frames(imp, rows, row))
        ds.write_episode(out, task, slot, arrays, _episode_meta(imp, row, absent))


def _move_out_damaged(out: Path, spec: dict, log) -> None:
    """A rerun trusts no imported episode it has not checked: each one already written is checked
    in full (sha256 of every array) and a damaged one is moved out, named, and imported again (it
    is a function of the source), as make_demos does for generated episodes."""
    import shutil

    for task in spec["tasks"]:
        for slot in range(spec["episodes_per_task"]):
            d = out / ds.episode_dirname(task, slot)
            if not (d / "episode.json").is_file():
                continue
            try:
                ds.check_episode(out, task, slot, spec, checksums=True)
            except ds.DatasetError as e:
                log(f"damaged episode {d}: {str(e).split(': ', 1)[-1].split(';')[0]}; importing it again")
                trash = out / ".staging" / f"damaged-{task}-{slot:04d}-{os.getpid()}"
                trash.parent.mkdir(exist_ok=True)
                os.rename(d, trash)
                shutil.rmtree(trash, ignore_errors=True)


def import_dataset(src: str | os.PathLike, out: str | os.PathLike, mapping: dict | None = None, log=print) -> dict:
    """Convert the LeRobot v3 dataset ``src`` into a trivla-min dataset at ``out`` (resumable).

    Arrays LeRobot datasets do not have (``privileged``, ``sim_state``, maybe ``success``) are
    written as zeros and listed in each episode.json under ``"absent"``.
    """
    _require()
    src, out = Path(src), Path(out)
    mapping = dict(DEFAULT_MAPPING, **(mapping or {}))
    info = read_info(src)
    feats = info["features"]
    cams = _map_cameras(src, feats, mapping)
    _check_features(src, feats, mapping)
    ours = (src / OURS_PATH).is_file()
    spec0 = read_json(src / OURS_PATH, what="export record")["dataset_spec"] if ours else {}
    size = _image_size(feats[cams["static"]], mapping, spec0, log)
    by_task, per_task, dropped = _group_by_task(_read_episodes(src), mapping, log)
    source = {
        "path": str(src.resolve()),
        "info_sha256": hashlib.sha256((src / "meta/info.json").read_bytes()).hexdigest(),
        "mapping": mapping,
        "dropped_episodes": dropped,
    }
    _start_import(out, _import_spec(info, spec0, ours, source, list(by_task), per_task, size))
    ds.clean_staging(out)
    _move_out_damaged(out, ds.read_spec(out), log)
    readers = {view: VideoReader(info["fps"]) for view in cams}  # one forward pass over each video file
    _import_episodes(_Import(src, info, mapping, cams, size, ours, readers), out, by_task, per_task)
    for r in readers.values():
        r.close()
    index = ds.build_index(out)
    ds.verify(out, checksums=True)
    return index


def resolve_dataset(path: str | os.PathLike) -> Path:
    """``--data`` for the training commands: our dataset as is; a LeRobot v3 directory converted
    once into ``<path>.trivla-min`` next to it (or ``$TRIVLA_LEROBOT_CACHE/<name>``) with the
    default mapping, or the one in ``<path>/trivla_mapping.json`` when present."""
    path = Path(path)
    if not is_lerobot_dir(path):
        return path
    base = os.environ.get("TRIVLA_LEROBOT_CACHE")
    full = path.resolve()
    cache = Path(base) / full.name if base else full.parent / (full.name + ".trivla-min")
    mapping_file = path / "trivla_mapping.json"
    mapping = load_mapping(mapping_file if mapping_file.is_file() else None)
    if (cache / "index.json").is_file():
        spec = ds.read_spec(cache)
        sha = hashlib.sha256((path / "meta/info.json").read_bytes()).hexdigest()
        src = spec.get("lerobot_source", {})
        if src.get("info_sha256") != sha or src.get("mapping") != json.loads(json.dumps(mapping)):
            raise ds.DatasetError(
                f"{cache} was converted from another version of {path} or with another mapping; "
                "remove it to convert again"
            )
        return cache
    print(f"converting LeRobot dataset {path} into {cache} (once)")
    import_dataset(path, cache, mapping)
    return cache
