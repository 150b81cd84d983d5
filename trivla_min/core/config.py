"""One way to configure: dataclasses with named presets, changed from the command line by ``--set``.

Every config is a dataclass that mixes in :class:`Presets`: its named presets are the class
attribute ``PRESETS`` ({name: field values that differ from the defaults}) and
``Cls.preset(name, **overrides)`` builds one. Model and training settings are apart (the
trainers' configs hold the model's config as one sub-config, never a copy of its fields); a
config saved by an older version reads back through ``Cls.from_dict`` (:data:`LEGACY`, one table
for every config class, renames or drops the keys that changed). ``--set`` changes any field,
nested sub-configs included, by name::

    trivla-min train-policy ... --set train.ema_decay=0.995 --set policy.head.width=96
    trivla-min train-video ... --set unet_lr=2e-4 --set video.unet.feature_size=4
    trivla-min train-vlm ... --set warmup=50 --set vlm.vit_layers=3

A value is read as JSON when it parses (numbers, ``true``, ``null``, ``[0, 1]``), else kept as a
string; it must then fit the field's current type (an int field takes an int, a tuple field a
list). An unknown key is an error that lists the fields there are, so a new dataclass field is
settable the moment it exists. The trainers print the resolved config at start and save it
with the run (``config.json``).
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any, ClassVar


class Presets:
    """Mixin of a config dataclass: ``PRESETS`` names field values, ``preset`` builds from them;
    ``from_dict`` reads every config this repository has written (:data:`LEGACY`)."""

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {"default": {}}

    @classmethod
    def preset(cls, name: str, **overrides: Any):
        """The config of preset ``name`` with ``overrides`` (field values) on top of it; a dict-valued
        field (a sub-config's fields) is updated key by key, not replaced."""
        if name not in cls.PRESETS:
            raise ValueError(f"unknown {cls.__name__} preset {name!r}; choose from {sorted(cls.PRESETS)}")
        kw = dict(cls.PRESETS[name])
        for k, v in overrides.items():
            kw[k] = {**kw[k], **v} if isinstance(v, dict) and isinstance(kw.get(k), dict) else v
        return cls(**kw)

    @classmethod
    def from_dict(cls, d: dict):
        """Rebuild a saved config (``dataclasses.asdict`` read back from JSON): legacy keys renamed
        or dropped, lists back to tuples, an unknown key refused (a sign of a foreign file)."""
        return cls(**upgrade_keys(cls, d))


def check_positive(cfg: Any, *names: str) -> None:
    """Raise ValueError naming the first of ``cfg``'s fields ``names`` that is not a positive int."""
    for name in names:
        v = getattr(cfg, name)
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ValueError(f"{type(cfg).__name__}.{name} must be a positive int, got {v!r}")


def as_saved(cfg: Any) -> Any:
    """A config (dataclass, dict or list) as it reads back from JSON (tuples become lists), so
    that a saved config and a new one compare equal when they mean the same."""
    if dataclasses.is_dataclass(cfg):
        cfg = dataclasses.asdict(cfg)
    return json.loads(json.dumps(cfg))


# System 3's training settings, which configs saved before 2026-12-17 held beside the model's
# (now trivla_min.system3.train.VideoTrainConfig); dropped when such a config is read as a model's
VIDEO_TRAINING_KEYS = ("ae_steps", "ae_batch", "ae_lr", "unet_steps", "unet_batch", "unet_lr", "heldout_slots",
                       "data_tasks", "data_episodes_per_task", "seed", "save_every", "language_dropout")  # fmt: skip

# Config migration, in one place: per config class (by name; the names are unique in the package),
# each key that older saved configs hold, mapped to its new name or to None (dropped), so that
# ``from_dict`` reads every config this repository has written.
LEGACY: dict[str, dict[str, str | None]] = {
    "PolicyConfig": {"preset": None},  # trivla_min.system1.policy; saved before 2026-12-17: named the preset
    "TrainConfig": {"preset": "policy_preset"},  # trivla_min.system1.train; the name before 2026-12-17
    "VideoConfig": dict.fromkeys(VIDEO_TRAINING_KEYS),  # trivla_min.system3.video
}


def upgrade_keys(cls: type, d: dict) -> dict:
    """``d`` with :data:`LEGACY`'s renames for ``cls`` applied and lists as tuples; unknown keys refused."""
    legacy = LEGACY.get(cls.__name__, {})
    out = {}
    for k, v in d.items():
        k = legacy.get(k, k) if k in legacy else k
        if k is not None:
            out[k] = tuple(v) if isinstance(v, list) else v
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(out) - names)
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown config keys {unknown}; known: {sorted(names)}")
    return out


def parse_assignments(items: list[str], flag: str = "--set") -> dict[str, Any]:
    """``["a.b=3", "c=x"]`` -> {"a.b": 3, "c": "x"} (values as JSON when they parse)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"{flag} {item!r}: expected KEY=VALUE")
        try:
            out[key.strip()] = json.loads(value)
        except ValueError:
            out[key.strip()] = value
    return out


def _fits(value: Any, current: Any) -> bool:
    if current is None or value is None:
        return True
    if isinstance(current, bool):
        return isinstance(value, bool)
    if isinstance(current, int):
        return isinstance(value, int) and not isinstance(value, bool)
    if isinstance(current, float):
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if isinstance(current, (tuple, list)):
        return isinstance(value, list)
    if isinstance(current, dict):
        return isinstance(value, dict)
    return isinstance(value, type(current))


def _set(obj: Any, path: list[str], value: Any, full: str) -> Any:
    """``obj`` (a dataclass or a dict) with the field at ``path`` set; a new object."""
    name, rest = path[0], path[1:]
    if dataclasses.is_dataclass(obj):
        fields = {f.name for f in dataclasses.fields(obj)}
        current = getattr(obj, name) if name in fields else None
    elif isinstance(obj, dict):
        fields, current = set(obj), obj.get(name)
    else:
        raise ValueError(f"--set {full}: {'.'.join(path[:-1]) or 'the config'} has no sub-fields")
    if name not in fields:
        raise ValueError(f"--set {full}: no field {name!r}; fields: {', '.join(sorted(fields))}")
    if rest:
        new = _set(current, rest, value, full)
    else:
        if not _fits(value, current):
            raise ValueError(f"--set {full}={value!r}: the field holds {type(current).__name__}, "
                             f"got {type(value).__name__}")  # fmt: skip
        new = tuple(value) if isinstance(current, tuple) else (float(value) if isinstance(current, float) else value)
    if dataclasses.is_dataclass(obj):
        return dataclasses.replace(obj, **{name: new})
    return {**obj, name: new}


def apply_overrides(cfg: Any, assignments: dict[str, Any]) -> Any:
    """``cfg`` (a dataclass) with every ``{"a.b": value}`` applied; validated by the dataclass's
    own checks (``__post_init__``) as it is rebuilt."""
    for key, value in assignments.items():
        cfg = _set(cfg, key.split("."), value, key)
    return cfg


def describe(cfg: Any) -> str:
    """One line per field of the resolved config (nested fields dotted), for the start of a run."""

    def flat(obj: Any, prefix: str = "") -> list[str]:
        items = dataclasses.asdict(obj).items() if dataclasses.is_dataclass(obj) else obj.items()
        out = []
        for k, v in items:
            if isinstance(v, dict) and v:
                out += flat(v, f"{prefix}{k}.")
            else:
                out.append(f"  {prefix}{k} = {v!r}")
        return out

    return "\n".join(flat(cfg))
