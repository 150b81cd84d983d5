"""What a policy checkpoint is loaded with, validated: registered with trivla_min.core.checkpoints
(``register_validator``) when trivla_min.system1 is imported, so every load of a policy kind
passes through :func:`validate_policy_metadata`."""

from __future__ import annotations

from pathlib import Path

import torch

from trivla_min.core.checkpoints import (
    MAX_EULER_STEPS,
    POLICY_KINDS,
    STATE_BOUND,
    CheckpointError,
    _finite_list,
    register_validator,
)
from trivla_min.system1.action_head import EMBODIMENT_DIMS
from trivla_min.system1.policy import PolicyConfig, TriVLAPolicy


def validate_policy_metadata(jpath: Path, kind: str, meta: dict, state: dict, shapes: bool = True) -> None:
    """A policy checkpoint's config (a valid PolicyConfig, Euler steps in range), normalisation
    (finite, min <= max, actions inside [-1, 1]), recorded sources (their form) and, with
    ``shapes``, the weights' tensor names and shapes against the config. Other kinds: nothing
    more than the hash (their configs are checked by their loaders)."""
    where = f"checkpoint config {jpath}"
    try:
        cfg = PolicyConfig.from_dict(meta["config"])
    except (ValueError, TypeError, KeyError) as e:
        raise CheckpointError(f"{where}: 'config' is not a valid policy config ({e})") from None
    if cfg.head["euler_steps"] > MAX_EULER_STEPS:
        raise CheckpointError(f"{where}: config.head.euler_steps is {cfg.head['euler_steps']}, more than "
                              f"{MAX_EULER_STEPS}")  # fmt: skip
    extra = meta.get("extra") or {}
    if kind == "trivla-policy":
        norm = extra.get("normalization")
        if not isinstance(norm, dict):
            raise CheckpointError(f"{where}: extra.normalization is missing")
        dims = dict(zip(("state", "action"), EMBODIMENT_DIMS[cfg.embodiment], strict=True))
        for part, n in dims.items():
            st = norm.get(part)
            if not isinstance(st, dict):
                raise CheckpointError(f"{where}: extra.normalization.{part} is missing")
            bound = (-1.0 - 1e-6, 1.0 + 1e-6) if part == "action" else (-STATE_BOUND, STATE_BOUND)
            lo = _finite_list(f"{where}: extra.normalization.{part}.min", st.get("min"), n, *bound)
            hi = _finite_list(f"{where}: extra.normalization.{part}.max", st.get("max"), n, *bound)
            bad = [i for i in range(n) if lo[i] > hi[i]]
            if bad:
                raise CheckpointError(f"{where}: extra.normalization.{part}: min > max in dimension {bad[0]} "
                                      f"({lo[bad[0]]} > {hi[bad[0]]})")  # fmt: skip
    sources = extra.get("sources") or {}
    if not isinstance(sources, dict) or not set(sources) <= {"video", "vlm"}:
        raise CheckpointError(f"{where}: extra.sources must map video / vlm to a recorded run, got {sources!r}")
    for k, src in sources.items():
        ok = isinstance(src, dict) and isinstance(src.get("path"), str) and src["path"]
        if ok and src.get("format") == "oracle":  # an oracle bound's source (experiments/oracle.py): no run to hash
            if not (src["path"].startswith("oracle:") and isinstance(src.get("options"), dict)):
                raise CheckpointError(f"{where}: extra.sources.{k}: an oracle source needs an oracle: path and "
                                      f"its options, got {src!r}")  # fmt: skip
            continue
        digest = src.get("config_sha256") if isinstance(src, dict) else None
        if not ok or not (isinstance(digest, str) and len(digest) == 64):
            raise CheckpointError(f"{where}: extra.sources.{k} must hold a path and a config_sha256, got {src!r}")
    if shapes:
        _check_shapes(where, cfg, state, POLICY_KINDS[kind])


# which config field a tensor's size comes from (the first matching prefix), for the message
_FIELD_OF = (
    ("head.", "config.head / config.width"),
    ("image_encoder.", "config.cnn_channels / config.width"),
    ("instruction_proj.", "config.instruction_dim"),
    ("video_former.", "config.video_former"),
    ("vl_proj.", "config.vl_dim"),
    ("history_encoder.", "config.action_history"),
    ("null_tokens.", "config.condition_dropout"),
    ("state_encoder.", "config.embodiment / config.width"),
)


def _check_shapes(where: str, cfg, state: dict, prefix: str) -> None:
    """The weights' policy tensors (names and shapes) against those the config builds."""
    with torch.random.fork_rng(devices=[]):
        want = {k: tuple(v.shape) for k, v in TriVLAPolicy(cfg).state_dict().items()}
    got = {k[len(prefix) :]: tuple(v.shape) for k, v in state.items() if k.startswith(prefix)}
    missing, unexpected = sorted(set(want) - set(got)), sorted(set(got) - set(want))
    if missing or unexpected:
        raise CheckpointError(
            f"{where}: config (variant {cfg.variant!r}, encoders {list(cfg.encoders)}) does not match the weights: "
            f"tensors missing {missing[:3]}, not in the config {unexpected[:3]}; restore the file or retrain"
        )
    for k in want:
        if want[k] != got[k]:
            field = next((f for p, f in _FIELD_OF if k.startswith(p)), "config")
            raise CheckpointError(
                f"{where}: {field} does not match the weights ({k}: the weights hold {list(got[k])}, the config "
                f"makes {list(want[k])}); restore the file or retrain"
            )


register_validator(POLICY_KINDS, validate_policy_metadata)
