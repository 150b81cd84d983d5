"""Frozen System 2 / 3 sources, from a run directory of ours or a Hugging Face model directory.

One interface, the call signatures the policy uses (trivla_min.system1.policy)::

    video.features(image uint8 (B, 3, H, W), instructions list[str]) -> F_p (B, T, C, H_p, W_p)
    vlm(static uint8 (B, 3, H, W), wrist uint8 (B, 3, H, W), instructions) -> (Q_vl (B, N, D_vl), mask)

and one loader, :func:`load_source`, whatever the directory holds (:func:`detect_format`):

    kind   format                  directory                                       module
    video  run                     trivla-min train-video (model.json)             trivla_min.system3.video.VideoModel
    video  diffusers-svd           unet/ [vae/ image_encoder/ feature_extractor/]  DiffusersVideoFeatures
    vlm    run                     trivla-min train-vlm (model.json)               trivla_min.system2.vlm.VLM
    vlm    transformers-idefics3   config.json (model_type idefics3 / smolvlm),    vlm_hf.Idefics3VLM
                                   weights, tokenizer

A policy checkpoint records :func:`source_identity` (kind, format, path, a hash of the configs
and the options) so that ``trivla-min eval`` re-attaches the same frozen module.
:func:`source_overrides` sizes the policy from a source: the Video Former's T, C, H_p of F_p
and D_vl of Q_vl. Options (recorded with the identity): for an SVD directory the up-blocks read
(``feature_blocks``, default (0, 1)), ``feature_size`` and the conditioning (``condition``,
default "image": SVD's CLIP image token, see trivla_min.system3.video_diffusers); for an Idefics3 /
SmolVLM directory ``select_layer`` (default: the middle decoder layer, ceil(L / 2)).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch

from trivla_min.core.distributed import module_device, resolve_device, resolve_dtype
from trivla_min.system2.train import load_vlm
from trivla_min.system2.vlm_hf import Idefics3VLM
from trivla_min.system3.train import load_video_model
from trivla_min.system3.video_diffusers import DiffusersVideoFeatures

SOURCE_KINDS = {"video": "System 3 (trivla-min train-video)", "vlm": "System 2 (trivla-min train-vlm)"}
HF_VLM_TYPES = ("idefics3", "smolvlm")


def _json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not a readable JSON file ({e})") from None


def detect_format(kind: str, path) -> str:
    """'run' (ours), 'diffusers-svd' or 'transformers-idefics3'; a clear error otherwise."""
    if kind not in SOURCE_KINDS:
        raise ValueError(f"source kind must be one of {sorted(SOURCE_KINDS)}, got {kind!r}")
    path = Path(path)
    if (path / "model.json").is_file():
        return "run"
    if kind == "video":
        for cfg in (path / "unet" / "config.json", path / "config.json"):
            if cfg.is_file() and _json(cfg).get("_class_name") == "UNetSpatioTemporalConditionModel":
                return "diffusers-svd"
    if kind == "vlm" and (path / "config.json").is_file():
        if _json(path / "config.json").get("model_type") in HF_VLM_TYPES:
            return "transformers-idefics3"
    types = " or ".join(HF_VLM_TYPES)
    hf = {"video": "a diffusers SVD directory (unet/config.json of UNetSpatioTemporalConditionModel)",
          "vlm": f"a transformers model directory (config.json with model_type {types})"}[kind]  # fmt: skip
    raise FileNotFoundError(f"{SOURCE_KINDS[kind]} run {path.resolve()} has no finished model (model.json missing), "
                            f"and it is not {hf} either")  # fmt: skip


def _config_files(kind: str, fmt: str, path: Path) -> list[Path]:
    if fmt == "run":
        return [path / "model.json"]
    if fmt == "diffusers-svd":
        names = ("unet/config.json", "vae/config.json", "image_encoder/config.json", "config.json")
        return [path / n for n in names if (path / n).is_file()]
    return [path / "config.json"]


OPTIONS = {"diffusers-svd": ("feature_blocks", "feature_size", "condition", "resolution"),
           "transformers-idefics3": ("select_layer",), "run": ()}  # fmt: skip


def default_options(kind: str, fmt: str, path, options: dict | None = None) -> dict:
    """The options a source is loaded with (module docstring), defaults filled in."""
    opts = {k: v for k, v in (options or {}).items() if v is not None}
    unknown = sorted(set(opts) - set(OPTIONS[fmt]))
    if unknown and fmt != "run":
        raise ValueError(f"unknown option(s) {unknown} for a {fmt} source {path}; known: {list(OPTIONS[fmt])}")
    if fmt == "diffusers-svd":
        opts.setdefault("feature_blocks", [0, 1])
        opts.setdefault("feature_size", None)
        opts.setdefault("resolution", None)
        opts.setdefault("condition", "image" if (Path(path) / "image_encoder" / "config.json").is_file() else "none")
        opts["feature_blocks"] = [int(m) for m in opts["feature_blocks"]]
    elif fmt == "transformers-idefics3":
        text = _json(Path(path) / "config.json").get("text_config", {})
        layers = int(text.get("num_hidden_layers", 2))
        opts.setdefault("select_layer", (layers + 1) // 2)
    elif opts:
        raise ValueError(f"a {SOURCE_KINDS[kind]} run directory takes no options, got {sorted(opts)}")
    return opts


def source_identity(kind: str, path, options: dict | None = None) -> dict:
    """{kind, format, path (resolved), config_sha256, options}: what a policy checkpoint records."""
    path = Path(path).resolve()
    fmt = detect_format(kind, path)
    opts = default_options(kind, fmt, path, options)
    if fmt == "run":
        blobs = [json.dumps(_json(path / "model.json").get("config"), sort_keys=True)]
    else:
        blobs = [json.dumps(_json(f), sort_keys=True) for f in _config_files(kind, fmt, path)]
        blobs.append(json.dumps(opts, sort_keys=True))
    sha = hashlib.sha256("\n".join(blobs).encode()).hexdigest()
    out = {"kind": kind, "path": str(path), "config_sha256": sha}
    if fmt != "run":  # run identities keep their earlier form, so existing checkpoints still match
        out.update(format=fmt, options=opts)
    return out


def load_source(kind: str, path, device="cpu", dtype="float32", options: dict | None = None):
    """The frozen module (eval mode, no gradients) of a source directory, on ``device``.

    ``dtype``: bfloat16 loads Hugging Face weights in bf16 (they are frozen; half the memory);
    our small run-directory models stay float32 and run under autocast."""
    path = Path(path)
    fmt = detect_format(kind, path)
    opts = default_options(kind, fmt, path, options)
    dev, dt = resolve_device(device), resolve_dtype(dtype)
    if fmt == "run" and kind == "video":
        model = load_video_model(path)
    elif fmt == "run":
        model = load_vlm(path)[0].freeze()
    elif fmt == "diffusers-svd":
        model = DiffusersVideoFeatures.from_pretrained(
            path, dtype=dt, feature_blocks=tuple(opts["feature_blocks"]), feature_size=opts["feature_size"],
            condition=opts["condition"], resolution=opts["resolution"],
        )  # fmt: skip
    else:
        model = Idefics3VLM.from_pretrained(path, select_layer=int(opts["select_layer"]), dtype=dt)
    for p in model.parameters():
        p.requires_grad_(False)
    return model.to(dev).eval()


def source_overrides(video=None, vlm=None, image_size: int = 64) -> dict:
    """PolicyConfig fields that must match the loaded sources: the Video Former's frames T,
    feature_channels C and feature_size H_p of F_p (System 3), and vl_dim D_vl of Q_vl (System 2)."""
    out: dict = {}
    if video is not None:
        if hasattr(video, "feature_dims"):  # diffusers SVD: one probe pass at the policy's image size
            out["video_former"] = video.feature_dims(image_size)
        else:
            u = video.cfg.unet
            out["video_former"] = {"frames": u.frames, "feature_channels": u.feature_channels,
                                   "feature_size": u.feature_size}  # fmt: skip
    if vlm is not None:
        out["vl_dim"] = int(vlm.width) if hasattr(vlm, "select_layer") else vlm.cfg.lm_width
    return out


def sources_device(sources: dict) -> torch.device:
    """Where the frozen sources run (the first one's parameters); inputs are moved there."""
    for src in sources.values():
        return module_device(src)
    return torch.device("cpu")
