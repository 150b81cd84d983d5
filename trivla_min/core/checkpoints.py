"""The checkpoints that ship with the repository: ``checkpoints/`` and its ``MANIFEST.json``.

    checkpoints/
      MANIFEST.json               {"format", "version", "checkpoints": {name: entry}}
      system3/                    a run directory's finished model: model.json + model.safetensors
      system2/                    (+ the small JSON records the chapters show: eval, probes, ...)
      policy_full_mt10/ ...

    entry = {"kind", "files": {file: sha256}, "bytes", "command", "commit", "created",
             "machine", "data": {"path", "fingerprint"}, "notes"}

Each folder loads through the same function as a run directory (``load_video_model``,
``load_vlm``, ``trivla-min eval --ckpt checkpoints/policy_full_mt10``). Loading a folder that the
manifest lists first checks the sha256 of every file in its entry and refuses a missing, extra,
damaged or replaced file with a message naming it (:func:`verify_if_shipped`); the checkpoint
JSON's own sha256 of its weights (load_checkpoint, below) is checked as well.
``trivla-min pretrain --ship`` writes the folders and the manifest (:func:`ship`).
"""

from __future__ import annotations

import datetime
import hashlib
import os
import platform
import shutil
import subprocess
from pathlib import Path
from typing import Any

from trivla_min.core.utils import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    atomic_write_bytes,
    atomic_write_json,
    config_to_dict,
    inside,
    json_safe,
    read_json_object,
    repo_root,
    sha256_file,
)

MANIFEST = "MANIFEST.json"
FORMAT = "trivla-min-checkpoints"
VERSION = 1
LIMIT_BYTES = 40 * 1024 * 1024  # the whole folder: at most 40 MB (the repository's rule)


class CheckpointError(ValueError):
    """A shipped checkpoint is missing, damaged or does not match its manifest; the message says which."""


def default_dir() -> Path:
    """The repository's ``checkpoints/`` (next to the package in a checkout), or $TRIVLA_CHECKPOINTS."""
    env = os.environ.get("TRIVLA_CHECKPOINTS")
    return Path(env) if env else repo_root() / "checkpoints"


def read_manifest(root: str | os.PathLike) -> dict:
    path = Path(root) / MANIFEST
    m = read_json_object(path, what="checkpoint manifest", required={"format": str, "checkpoints": dict})
    if m["format"] != FORMAT or m.get("version") != VERSION:
        raise CheckpointError(f"{path} is not a {FORMAT} v{VERSION} manifest")
    return m


def verify(folder: str | os.PathLike, manifest: dict | None = None) -> dict:
    """Check every file of a shipped checkpoint against the manifest; returns its entry."""
    folder = Path(folder)
    manifest = manifest or read_manifest(folder.parent)
    entry = manifest["checkpoints"].get(folder.name)
    if entry is None:
        raise CheckpointError(f"{folder.parent / MANIFEST} lists no checkpoint {folder.name!r}")
    listed = entry.get("files")
    if not isinstance(listed, dict) or not listed:
        raise CheckpointError(f"{folder.parent / MANIFEST}: entry {folder.name!r} lists no files")
    for name, digest in listed.items():
        p = folder / name
        if Path(name).is_absolute() or ".." in Path(name).parts:
            raise CheckpointError(f"{folder.parent / MANIFEST}: file {name!r} of {folder.name!r} leaves its folder")
        if not p.is_file():
            raise CheckpointError(f"shipped checkpoint {p} is missing (listed in {MANIFEST})")
        if sha256_file(p) != digest:
            raise CheckpointError(
                f"shipped checkpoint file {p} does not match its sha256 in {MANIFEST}: it is damaged or was "
                "replaced; restore it with `git checkout -- checkpoints` or regenerate with `trivla-min pretrain`"
            )
    extra = sorted(p.name for p in folder.iterdir() if p.is_file() and p.name not in listed)
    if extra:
        raise CheckpointError(f"shipped checkpoint {folder} holds files its manifest does not list: {extra}")
    return entry


def verify_if_shipped(folder: str | os.PathLike) -> dict | None:
    """:func:`verify` when ``folder``'s parent holds a manifest; None when it holds none (a run
    dir). A folder beside a manifest that does not list it is refused (its entry was removed)."""
    folder = Path(folder)
    if not (folder.parent / MANIFEST).is_file():
        return None
    manifest = read_manifest(folder.parent)
    if folder.name not in manifest["checkpoints"]:
        raise CheckpointError(_unlisted(folder.parent, [folder.name]))
    return verify(folder, manifest)


def _unlisted(root: Path, names: list[str]) -> str:
    return (f"{root} holds checkpoint folders that {MANIFEST} does not list: {names} (was an entry removed?); "
            f"restore the manifest with `git checkout -- {root.name}/{MANIFEST}`, or move the folders out")  # fmt: skip


def present_folders(root: Path) -> list[str]:
    """The checkpoint folders in ``root``: every directory but hidden ones (a ``ship`` in progress)."""
    return sorted(p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))


def verify_all(root: str | os.PathLike | None = None) -> dict:
    """Verify every listed checkpoint, that every folder present is listed, and the folder's
    size; returns {name: bytes}."""
    root = Path(root or default_dir())
    manifest = read_manifest(root)
    unlisted = [n for n in present_folders(root) if n not in manifest["checkpoints"]]
    if unlisted:
        raise CheckpointError(_unlisted(root, unlisted))
    sizes = {}
    for name in manifest["checkpoints"]:
        verify(root / name, manifest)
        sizes[name] = sum(p.stat().st_size for p in (root / name).iterdir() if p.is_file())
    total = sum(sizes.values()) + (root / MANIFEST).stat().st_size
    if total > LIMIT_BYTES:
        raise CheckpointError(f"{root} holds {total / 2**20:.1f} MiB, over the {LIMIT_BYTES / 2**20:.0f} MiB limit")
    return sizes


# ---------------------------------------------------------------------------------------------
# What a checkpoint is loaded with: its metadata (config, normalisation, variant, sources) under
# a hash of its own, and validated (load_checkpoint, below, calls check_metadata)
# ---------------------------------------------------------------------------------------------

META_HASH = "meta_sha256"
POLICY_KINDS = {"trivla-policy": "", "trivla-policy-train-state": "raw."}  # kind -> prefix of the policy tensors
MAX_EULER_STEPS = 1000
STATE_BOUND = 100.0  # |state| of the Sawyer (metres, gripper opening) is below 2; a larger bound is a damaged file
_WARNED: set[str] = set()


def metadata_digest(meta: dict) -> str:
    """sha256 of a checkpoint JSON's content as it reads back (every key but META_HASH itself,
    canonical JSON): save_checkpoint records it, load_checkpoint checks it."""
    import hashlib
    import json

    body = {k: v for k, v in json_safe(meta).items() if k != META_HASH}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def _shipped_json_verified(directory: Path, jpath: Path) -> bool:
    """True if ``jpath`` is a file of a shipped checkpoint whose manifest sha256 it matches."""
    manifest_path = directory.parent / MANIFEST
    if not manifest_path.is_file():
        return False
    entry = read_manifest(directory.parent)["checkpoints"].get(directory.name) or {}
    digest = (entry.get("files") or {}).get(jpath.name)
    return digest is not None and sha256_file(jpath) == digest


def check_metadata(directory: Path, jpath: Path, meta: dict, kind: str, state: dict) -> None:
    """Everything a checkpoint is loaded with, checked: its metadata against the META_HASH it
    records (a checkpoint written before that hash: against its manifest when shipped, else a
    warning), then validated (:func:`validate_metadata`; the weights' shapes against the config
    where no hash vouches that they were saved together). Raises CheckpointError naming the field."""
    import sys

    if META_HASH in meta:
        if meta[META_HASH] != metadata_digest(meta):
            raise CheckpointError(
                f"checkpoint config {jpath}: its config or metadata was changed after it was saved (it does not "
                f"match the {META_HASH} it records); restore {jpath.name} or retrain"
            )
        verified = True
    else:
        verified = _shipped_json_verified(directory, jpath)
        if not verified and str(jpath) not in _WARNED:
            _WARNED.add(str(jpath))
            print(f"warning: {jpath} records no {META_HASH} (written before metadata checksums): its config and "
                  "normalisation are validated but cannot be verified", file=sys.stderr)  # fmt: skip
    validate_metadata(jpath, kind, meta, state, shapes=not verified)


def _finite_list(where: str, v, n: int, low: float | None = None, high: float | None = None) -> list[float]:
    import math

    if not isinstance(v, list) or len(v) != n:
        raise CheckpointError(f"{where} must be a list of {n} numbers, got {v!r}")
    for i, x in enumerate(v):
        if not isinstance(x, (int, float)) or isinstance(x, bool) or not math.isfinite(x):
            raise CheckpointError(f"{where}[{i}] is {x!r}, not a finite number")
        if (low is not None and x < low) or (high is not None and x > high):
            raise CheckpointError(f"{where}[{i}] is {x}, outside [{low}, {high}]")
    return v


# kind -> validate(jpath, kind, meta, state, shapes): registered by the subpackage that owns the
# kind (trivla_min.system1.checkpoint_meta for the policies), so core never imports the models
VALIDATORS: dict = {}


def register_validator(kinds, validate) -> None:
    for kind in kinds:
        VALIDATORS[kind] = validate


def validate_metadata(jpath: Path, kind: str, meta: dict, state: dict, shapes: bool = True) -> None:
    """Everything a checkpoint of ``kind`` is loaded with, checked by its kind's registered
    validator. A policy kind without one is refused, never skipped."""
    validate = VALIDATORS.get(kind)
    if validate is None:
        if kind in POLICY_KINDS:
            raise CheckpointError(f"checkpoint config {jpath}: no validator for {kind!r} is loaded "
                                  "(import trivla_min.system1 before loading a policy)")  # fmt: skip
        return
    validate(jpath, kind, meta, state, shapes)


def git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                             cwd=Path(__file__).resolve().parent)  # fmt: skip
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, cwd=Path(__file__).resolve().parent).stdout.strip()  # fmt: skip
        return out.stdout.strip() + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def dataset_fingerprint(data: str | os.PathLike) -> str:
    """sha256 of a dataset's index.json: it lists every episode with its arrays' sha256 (via episode.json)."""
    return sha256_file(Path(data) / "index.json")


def ship(
    run: str | os.PathLike,
    name: str,
    files: list[str],
    command: str,
    data: str | os.PathLike | None = None,
    root: str | os.PathLike | None = None,
    notes: str = "",
    rewrite=None,
) -> dict:
    """Copy ``files`` of a finished run into ``root/name`` and record them in the manifest.

    ``rewrite(folder)`` may edit the copied files (e.g. make recorded source paths relative)
    before their hashes are taken. The folder is replaced as a whole: files are copied into a
    staging folder that is renamed into place, then the manifest is rewritten atomically."""
    root = Path(root or default_dir())
    root.mkdir(parents=True, exist_ok=True)
    run = Path(run)
    missing = [f for f in files if not (run / f).is_file()]
    if missing:
        raise CheckpointError(f"run {run} lacks {missing}: is it finished?")
    staging = root / f".{name}.staging"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    for f in files:
        shutil.copyfile(run / f, staging / f)
    if rewrite is not None:
        rewrite(staging)
    final = root / name
    old = root / f".{name}.old"
    shutil.rmtree(old, ignore_errors=True)
    if final.exists():
        os.rename(final, old)
    os.rename(staging, final)
    shutil.rmtree(old, ignore_errors=True)
    manifest = read_manifest(root) if (root / MANIFEST).is_file() else {"format": FORMAT, "version": VERSION,
                                                                         "checkpoints": {}}  # fmt: skip
    kind = read_json_object(final / files[0], what="checkpoint config").get("kind", "")
    entry = {
        "kind": kind,
        "files": {f: sha256_file(final / f) for f in files},
        "bytes": sum((final / f).stat().st_size for f in files),
        "command": command,
        "commit": git_commit(),
        "created": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "machine": f"{platform.machine()} {_cpu_model()}",
        "data": {"path": str(data), "fingerprint": dataset_fingerprint(data)} if data else None,
        "notes": notes,
    }
    manifest["checkpoints"][name] = entry
    manifest["checkpoints"] = dict(sorted(manifest["checkpoints"].items()))
    atomic_write_json(root / MANIFEST, manifest)
    return entry


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


POLICY_FILES = ["model.json", "model.safetensors", "config.json", "metrics.jsonl"]


def relative_sources(root: Path, name: str):
    """A ``rewrite`` for :func:`ship`: a policy's recorded System 2/3 paths made relative to its
    shipped folder (``../system3``), so the repository can be cloned anywhere."""

    def rewrite(folder: Path) -> None:
        meta = read_json_object(folder / "model.json", what="checkpoint config")
        final = (Path(root) / name).resolve()
        for src in (meta.get("extra", {}).get("sources") or {}).values():
            p = Path(src["path"])
            if p.is_absolute():
                src["path"] = os.path.relpath(p, final)
        if META_HASH in meta:  # the edit is ours: the metadata's hash follows it
            meta[META_HASH] = metadata_digest(meta)
        atomic_write_json(folder / "model.json", meta)

    return rewrite


def main(argv: list[str] | None = None) -> int:
    import argparse
    import shlex

    p = argparse.ArgumentParser(prog="trivla-min checkpoints", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    v = sub.add_parser("verify", help="check every shipped file against MANIFEST.json and the size limit")
    v.add_argument("--root", type=Path, default=default_dir())
    s = sub.add_parser("ship", help="copy a finished policy run into the checkpoints folder")
    s.add_argument("run", type=Path, help="a finished train-policy run directory")
    s.add_argument("--name", required=True, help="folder name, e.g. policy_full_mt10")
    s.add_argument("--command", required=True, help="the command that produced the run (recorded)")
    s.add_argument("--data", type=Path, help="the dataset it was trained on (its fingerprint is recorded)")
    s.add_argument("--notes", default="")
    s.add_argument("--root", type=Path, default=default_dir())
    a = p.parse_args(argv)
    if a.cmd == "verify":
        sizes = verify_all(a.root)
        for n, b in sizes.items():
            print(f"{n:<24} {b / 2**20:6.2f} MiB  ok")
        print(f"{a.root}: {sum(sizes.values()) / 2**20:.1f} MiB in {len(sizes)} checkpoints, every sha256 verified")
        return 0
    files = [f for f in POLICY_FILES if (a.run / f).is_file()]
    entry = ship(a.run, a.name, files, a.command, data=a.data, root=a.root, notes=a.notes,
                 rewrite=relative_sources(a.root, a.name))  # fmt: skip
    print(f"shipped {a.name}: {entry['bytes'] / 2**20:.1f} MiB ({shlex.join(files)})")
    return 0


if __name__ == "__main__":
    import sys

    from trivla_min.cli import run_command

    sys.exit(run_command(main))


# ---------------------------------------------------------------------------------------------
# Writing and reading one checkpoint (weights + JSON), every load checked
# ---------------------------------------------------------------------------------------------

_WARNED_WEIGHTS: set[str] = set()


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
    blob = st_save(tensors)
    atomic_write_bytes(directory / f"{name}.safetensors", blob)
    meta = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "kind": kind,
        "weights": f"{name}.safetensors",
        "sha256": hashlib.sha256(blob).hexdigest(),  # checked by load_checkpoint (load and resume)
        "config": config_to_dict(config),
        "extra": extra or {},
    }
    meta[META_HASH] = metadata_digest(meta)  # the config and extra are checked too (load_checkpoint)
    atomic_write_json(directory / f"{name}.json", meta)
    return directory / f"{name}.json"


def load_checkpoint(directory: str | os.PathLike, kind: str, name: str = "model") -> tuple[dict, dict, dict]:
    """Load a checkpoint written by :func:`save_checkpoint`; returns (state_dict, config, extra).

    Raises a ValueError naming the problem on a missing, foreign, truncated or corrupt checkpoint:
    the weights must match the sha256 recorded in the JSON and lie inside ``directory``; the
    JSON's own content must match the ``meta_sha256`` it records, and is validated
    (trivla_min.core.checkpoints.check_metadata).
    """
    import sys

    from safetensors.torch import load as st_load

    directory = Path(directory)
    jpath = directory / f"{name}.json"
    meta = read_json_object(jpath, what="checkpoint config")
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{jpath} is not a trivla-min checkpoint")
    if meta.get("version") != CHECKPOINT_VERSION:
        v = meta.get("version")
        raise ValueError(f"{jpath}: checkpoint version {v} not supported (expected {CHECKPOINT_VERSION})")
    if meta.get("kind") != kind:
        raise ValueError(f"checkpoint in {directory} holds a {meta.get('kind')!r}, expected a {kind!r}")
    meta = read_json_object(jpath, what="checkpoint config", required={"weights": str, "config": dict})
    if not isinstance(meta.get("extra", {}), dict):
        raise ValueError(f"checkpoint config {jpath}: 'extra' must be a JSON object")
    wpath = inside(directory, meta["weights"], f"checkpoint config {jpath}: weights")
    if not wpath.is_file():
        raise FileNotFoundError(f"checkpoint weights missing: {wpath}")
    blob = wpath.read_bytes()
    recorded = meta.get("sha256")
    if recorded is None:
        if str(jpath) not in _WARNED_WEIGHTS:
            _WARNED_WEIGHTS.add(str(jpath))
            print(f"warning: {jpath} records no sha256 (written before checksums); its weights are not verified",
                  file=sys.stderr)  # fmt: skip
    elif hashlib.sha256(blob).hexdigest() != recorded:
        raise ValueError(
            f"checkpoint weights {wpath} do not match the sha256 recorded in {jpath.name}: the file is corrupt; "
            f"delete {jpath.name} and {wpath.name} (and retrain or restore them)"
        )
    try:
        state = st_load(blob)
    except Exception as e:  # safetensors raises its own error types
        raise ValueError(f"checkpoint weights {wpath} are corrupt or truncated ({e})") from e
    check_metadata(directory, jpath, meta, kind, state)  # its hash, then config, normalisation, sources, shapes
    return state, meta["config"], meta.get("extra", {})
