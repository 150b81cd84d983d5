"""Configs from the command line without an argparse line per field: ``--set KEY=VALUE``.

Every trainer's config is a dataclass built from a named preset; ``--set`` changes any of its
fields, nested sub-configs included, by name::

    trivla-min train-policy ... --set train.ema_decay=0.995 --set policy.head.width=96
    trivla-min train-video ... --set unet_lr=2e-4 --set autoencoder.latent_channels=8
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
from typing import Any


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
