"""``--set KEY=VALUE``: any config field from the command line, checked against the dataclass."""

from __future__ import annotations

import pytest

from trivla_min.core.config import apply_overrides, describe, parse_assignments


def test_assignments_are_json_when_they_parse():
    assert parse_assignments(["a=3", "b.c=[0, 1]", "d=x", "e=null", "f=1e-4"]) == {
        "a": 3, "b.c": [0, 1], "d": "x", "e": None, "f": 1e-4}  # fmt: skip
    with pytest.raises(ValueError, match="expected KEY=VALUE"):
        parse_assignments(["steps"])


def test_overrides_reach_nested_fields_and_refuse_what_does_not_fit():
    from trivla_min.system2.train import VLMTrainConfig
    from trivla_min.system3.train import VideoTrainConfig
    from trivla_min.system3.video import VideoConfig

    m = apply_overrides(VideoConfig.preset("tiny"), {"unet.widths": [8, 16, 32, 32]})
    assert m.unet.widths == (8, 16, 32, 32)  # a list given, the field's tuple kept
    assert VideoConfig.preset("tiny").unet.widths != (8, 16, 32, 32)  # a new object; the preset is untouched
    with pytest.raises(ValueError, match="latent_channels"):  # the dataclass's own consistency check
        apply_overrides(m, {"autoencoder.latent_channels": 8})
    # the trainer's config holds the model's as one sub-config, reached by dotted keys
    v = apply_overrides(VideoTrainConfig.preset("tiny"), {"unet_lr": 2e-4, "video.unet.feature_size": 2})
    assert v.unet_lr == 2e-4 and v.model.unet.feature_size == 2 and v.model.unet.frames == 3  # tiny's kept
    with pytest.raises(ValueError, match="latent_channels"):  # the model's check runs on the trainer's config
        apply_overrides(v, {"video.autoencoder.latent_channels": 8})
    c = apply_overrides(VLMTrainConfig.preset("tiny"), {"warmup": 7, "vlm.vit_layers": 2})
    assert c.warmup == 7 and c.vlm_config().vit_layers == 2
    with pytest.raises(ValueError, match="no field 'unet_lrr'; fields: .*unet_lr"):
        apply_overrides(v, {"unet_lrr": 1})
    with pytest.raises(ValueError, match="holds float, got str"):
        apply_overrides(v, {"unet_lr": "fast"})
    with pytest.raises(ValueError, match="holds int, got float"):
        apply_overrides(v, {"unet_steps": 2.5})
    assert "unet_lr = 0.0002" in describe(v)


def test_train_policy_splits_train_and_policy_fields():
    from trivla_min.system1.train import TrainConfig, resolve_assignments

    cfg, policy = resolve_assignments(TrainConfig.preset("tiny"), {"train.ema_decay": 0.99, "policy.head.width": 64})
    assert cfg.ema_decay == 0.99 and policy["head"]["width"] == 64 and set(policy) == {"head"}
    with pytest.raises(ValueError, match="expected train.FIELD=VALUE or policy.FIELD=VALUE"):
        resolve_assignments(TrainConfig.preset("tiny"), {"ema_decay": 0.99})
    with pytest.raises(ValueError, match="TrainConfig.steps must be a positive int"):  # the dataclass's own check
        resolve_assignments(TrainConfig.preset("tiny"), {"train.steps": 0})
