"""A trained policy back from its run directory, with the frozen System 2/3 it was trained on.

    policy = policy_from_checkpoint(run)        # weights, config, normalisers (trivla_min.system1.train saved them)
    policy = load_policy_with_sources(run)      # + System 2/3 re-attached from the runs its checkpoint records

A policy checkpoint records each frozen source's identity (:func:`source_identity`: path, a hash
of its config, options); re-attaching checks the source is unchanged and that its F_p / Q_vl
shapes fit the policy's config (:func:`source_overrides`). A folder of ``checkpoints/`` is
first verified file by file against ``checkpoints/MANIFEST.json``. Older saved configs read
back through ``PolicyConfig.from_dict`` (trivla_min.core.config migrates their keys).
"""

from __future__ import annotations

from pathlib import Path

from trivla_min.core.checkpoints import load_checkpoint, verify_if_shipped
from trivla_min.core.distributed import resolve_device
from trivla_min.data.dataset import Normalizer
from trivla_min.system1.deploy import DeployedPolicy
from trivla_min.system1.policy import PolicyConfig
from trivla_min.system1.sources import SOURCE_KINDS, load_source, source_identity, source_overrides

__all__ = ["CHECKPOINT_KIND", "load_policy_with_sources", "load_source", "policy_from_checkpoint",
           "source_identity", "source_overrides"]  # fmt: skip

CHECKPOINT_KIND = "trivla-policy"


def policy_from_checkpoint(directory, name: str = "model") -> DeployedPolicy:
    """Rebuild a policy (weights, config, normalisers) saved by :mod:`trivla_min.system1.train`, as
    a :class:`~trivla_min.system1.deploy.DeployedPolicy` (a TriVLAPolicy that can run traced)."""

    verify_if_shipped(directory)  # a folder of checkpoints/: every file against MANIFEST.json
    state, cfg_dict, extra = load_checkpoint(directory, CHECKPOINT_KIND, name=name)
    cfg = PolicyConfig.from_dict(cfg_dict)
    policy = DeployedPolicy(cfg)
    policy.load_state_dict(state)
    norm = extra["normalization"]
    policy.set_normalizers(Normalizer.from_stats(norm["state"]), Normalizer.from_stats(norm["action"]))
    policy.eval()
    return policy


def load_policy_with_sources(
    run, video=None, vlm=None, name: str = "model", device="cpu", dtype="float32"
) -> DeployedPolicy:
    """:func:`policy_from_checkpoint` plus the frozen System 2/3 recorded in its checkpoint
    (``extra["sources"]``), re-attached, all on ``device``. ``video`` / ``vlm``: run or Hugging
    Face directories that override the recorded ones (their F_p / Q_vl shapes must match the
    policy's config); ``dtype`` bfloat16 loads Hugging Face sources in bf16."""
    policy = policy_from_checkpoint(run, name=name).to(resolve_device(device))
    _, _, extra = load_checkpoint(run, CHECKPOINT_KIND, name=name)
    recorded = extra.get("sources") or {}
    given = {"video": video, "vlm": vlm}
    loaded = {}
    for kind in ("video", "vlm"):
        if kind not in policy.config.encoders:
            continue
        options = None
        if given[kind] is not None:
            path = Path(given[kind])
            if kind in recorded and recorded[kind]["path"] == str(path.resolve()):
                options = recorded[kind].get("options")
        elif kind in recorded:
            path, options = Path(recorded[kind]["path"]), recorded[kind].get("options")
            if not path.is_absolute():  # a shipped policy records its sources relative to itself
                path = (Path(run) / path).resolve()
            try:
                now = source_identity(kind, path, options)["config_sha256"]
            except FileNotFoundError:
                raise FileNotFoundError(
                    f"policy {run} was trained on {SOURCE_KINDS[kind]} from {path}, which is missing now "
                    f"(no model.json or model config there): restore it or pass --{kind} RUN"
                ) from None
            if now != recorded[kind]["config_sha256"]:
                raise ValueError(
                    f"{SOURCE_KINDS[kind]} run {path} has changed since policy {run} was trained (config "
                    f"{now[:12]} != recorded {recorded[kind]['config_sha256'][:12]}): pass --{kind} to override"
                )
        else:
            raise ValueError(
                f"policy {run} (variant {policy.config.variant!r}) records no {SOURCE_KINDS[kind]} run: "
                f"pass --{kind} RUN"
            )
        loaded[kind] = load_source(kind, path, device=policy.device, dtype=dtype, options=options)
    want = source_overrides(**loaded, image_size=policy.config.image_size)
    vf = policy.config.video_former
    for key, v in want.get("video_former", {}).items():
        if vf[key] != v:
            raise ValueError(f"System 3 run gives F_p with {key} = {v}, the policy's Video Former expects {vf[key]}")
    if "vl_dim" in want and want["vl_dim"] != policy.config.vl_dim:
        raise ValueError(f"System 2 run gives Q_vl of width {want['vl_dim']}, policy expects {policy.config.vl_dim}")
    return policy.attach_sources(**loaded)
