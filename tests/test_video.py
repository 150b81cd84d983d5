"""System 3 (trivla_min.system3.video*): shapes, determinism, feature hooks, sampler, training, checkpoints."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from trivla_min.core.config import VIDEO_TRAINING_KEYS
from trivla_min.system3.train import VideoTrainConfig
from trivla_min.system3.video import (
    AutoencoderConfig,
    VideoConfig,
    VideoModel,
    VideoUNetConfig,
    alpha_bar,
    ddim_sample,
    diffusion_loss,
    interpolate_features,
)


@pytest.fixture(autouse=True)
def one_thread():
    """One torch thread: on a loaded 2-core machine two threads spin-wait and run 10-50x slower."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def tiny_model(seed: int = 0, **unet) -> VideoModel:
    torch.manual_seed(seed)
    cfg = VideoConfig.preset("tiny")
    if unet:
        cfg = dataclasses.replace(cfg, unet=dataclasses.replace(cfg.unet, **unet))
    return VideoModel(cfg).eval()


def lang(b: int, L: int = 5, d: int = 384, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    mask = torch.ones(b, L, dtype=torch.bool)
    mask[0, -2:] = False  # a padded instruction
    return torch.randn(b, L, d, generator=g), mask


def images(b: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (b, 3, 64, 64), generator=g, dtype=torch.uint8)


# --- configs -------------------------------------------------------------------------------------


def test_presets_construct_and_validate():
    for name in ("tiny", "cpu", "paper"):
        cfg = VideoConfig.preset(name)
        assert cfg.unet.latent_channels == cfg.autoencoder.latent_channels
    assert VideoConfig.preset("paper").unet.widths == (320, 640, 1280, 1280)
    with pytest.raises(ValueError, match="feature_blocks"):
        VideoUNetConfig(feature_blocks=(4,))
    with pytest.raises(ValueError, match=">= 4 levels"):
        VideoUNetConfig(widths=(32, 64, 64))
    with pytest.raises(ValueError, match="divisible"):
        AutoencoderConfig(image_size=66)
    with pytest.raises(ValueError, match="language_dropout"):
        VideoTrainConfig(language_dropout=1.5)
    with pytest.raises(ValueError, match="unknown VideoConfig preset 'huge'"):
        VideoConfig.preset("huge")


def test_training_config_holds_the_model_config_and_reads_the_old_flat_layout():
    cfg = VideoTrainConfig.preset("fast")
    assert cfg.model == VideoConfig.preset("fast") and (cfg.ae_steps, cfg.unet_steps) == (1000, 2500)
    # before 2026-12-17 one flat dict held model and training fields (as checkpoints/system3 does)
    flat = {**dataclasses.asdict(cfg.model), **{k: getattr(cfg, k) for k in VIDEO_TRAINING_KEYS}}
    assert VideoConfig.from_dict(json.loads(json.dumps(flat))) == cfg.model  # training keys dropped
    back = VideoTrainConfig.from_dict(json.loads(json.dumps(flat)))
    assert back.model == cfg.model and back.ae_steps == 1000 and back.language_dropout == cfg.language_dropout
    with pytest.raises(ValueError, match="unknown config keys"):
        VideoTrainConfig.from_dict({"video": {}, "colour": "red"})


# --- shapes ----------------------------------------------------------------------------------------


def test_unet_block_shapes_and_output():
    m = tiny_model()
    cfg = m.cfg.unet
    b, T, ls = 2, cfg.frames, m.cfg.autoencoder.latent_size
    x = torch.randn(b, T, 4, ls, ls)
    z0 = torch.randn(b, 4, ls, ls)
    ctx, mask = lang(b)
    out = m.unet(x, torch.rand(b), z0, ctx, mask)
    assert out.shape == (b, T, 4, ls, ls)
    feats = m.unet(x, torch.ones(b), z0, ctx, mask, feature_blocks=(0, 1, 2, 3))
    n = len(cfg.widths)
    for blk in range(n):  # up block m: width widths[n-1-m]; up-sampling blocks double the size
        size = ls // 2 ** (n - 2 - blk) if blk < n - 1 else ls
        assert feats[blk].shape == (b, T, cfg.widths[n - 1 - blk], size, size), blk


def test_features_shapes_per_view():
    m = tiny_model()
    c = m.cfg.unet
    ctx, mask = lang(2)
    f = m.features(images(2), (ctx, mask))
    assert f.shape == (2, c.frames, c.feature_channels, c.feature_size, c.feature_size)
    views = m.features_views({"static": images(2, 1), "wrist": images(2, 2)}, (ctx, mask))
    assert set(views) == {"static", "wrist"}
    for v, s in (("static", 1), ("wrist", 2)):
        assert views[v].shape == f.shape
        torch.testing.assert_close(views[v], m.features(images(2, s), (ctx, mask)))  # batching = per view


def test_feature_noise_level_starts_from_the_current_frame():
    m = tiny_model()
    ctx = lang(2)
    at1 = m.features(images(2), ctx)
    m.cfg = dataclasses.replace(m.cfg, feature_t=0.4)
    lower = m.features(images(2), ctx)
    assert lower.shape == at1.shape and not torch.allclose(lower, at1)
    assert torch.equal(lower, m.features(images(2), ctx))  # still deterministic (the frozen noise)
    # at t' < 1 the input holds the frame's latent: another frame changes x_{t'} itself, not just z_0
    unet_in = {}
    hook = m.unet.conv_in.register_forward_hook(lambda mod, inp, out: unet_in.setdefault("x", inp[0]))
    m.features(images(2), ctx)
    hook.remove()
    x_t = unet_in["x"][:, : m.cfg.unet.latent_channels]
    assert not torch.allclose(x_t, m.feature_noise.expand(2, -1, -1, -1, -1).flatten(0, 1))
    with pytest.raises(ValueError, match="feature_t"):
        dataclasses.replace(m.cfg, feature_t=1.5)
    assert VideoConfig(**{k: v for k, v in dataclasses.asdict(m.cfg).items() if k != "feature_t"}).feature_t == 1.0


def test_features_bad_input():
    m = tiny_model()
    with pytest.raises(TypeError, match="uint8"):
        m.features(images(1).float(), lang(1))
    with pytest.raises(ValueError, match=r"\(B, 3, 64, 64\)"):
        m.features(torch.zeros(1, 3, 32, 32, dtype=torch.uint8), lang(1))
    with pytest.raises(ValueError, match="instructions for"):
        m.features(images(3), lang(2))


# --- determinism, hooks, interpolation ----------------------------------------------------------------


def test_determinism_under_seed():
    a, b = tiny_model(seed=3), tiny_model(seed=3)
    ctx = lang(2)
    fa, fb = a.features(images(2), ctx), b.features(images(2), ctx)
    assert torch.equal(fa, fb)  # same seed: same weights, same frozen noise, same F_p
    assert torch.equal(fa, a.features(images(2), ctx))  # repeated call: same F_p
    g1, g2 = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
    assert torch.equal(a.features(images(2), ctx, noise=g1), a.features(images(2), ctx, noise=g2))
    other = a.features(images(2), ctx, noise=torch.Generator().manual_seed(8))
    assert not torch.allclose(fa, other)
    assert not torch.allclose(fa, tiny_model(seed=4).features(images(2), ctx))


def test_feature_layer_selection():
    m = tiny_model()
    n = len(m.cfg.unet.widths)
    ctx = lang(2)
    both = m.features(images(2), ctx, blocks=(1, 2))
    one = m.features(images(2), ctx, blocks=(1,))
    two = m.features(images(2), ctx, blocks=(2,))
    c1, c2 = m.cfg.unet.widths[n - 2], m.cfg.unet.widths[n - 3]
    assert one.shape[2] == c1 and two.shape[2] == c2
    torch.testing.assert_close(both, torch.cat([one, two], dim=2))  # concatenated in the order asked
    default = m.features(images(2), ctx)
    assert default.shape[2] == m.cfg.unet.feature_channels
    torch.testing.assert_close(default, m.features(images(2), ctx, blocks=m.cfg.unet.feature_blocks))
    # early stop: the hooks return the same L_m as a pass through all blocks
    z0 = m.autoencoder.encode(images(2))
    x = m.feature_noise.expand(2, *m.feature_noise.shape)
    early = m.unet(x, torch.ones(2), z0, *ctx, feature_blocks=(0,))
    full = m.unet(x, torch.ones(2), z0, *ctx, feature_blocks=tuple(range(n)))
    torch.testing.assert_close(early[0], full[0])
    assert set(early) == {0}


def test_interpolation_target():
    f_small = torch.full((2, 3, 5, 2, 2), 0.5)
    f_big = torch.randn(2, 3, 4, 8, 8)
    out = interpolate_features({0: f_small, 1: f_big}, (0, 1), 8)
    assert out.shape == (2, 3, 9, 8, 8)
    torch.testing.assert_close(out[:, :, :5], torch.full((2, 3, 5, 8, 8), 0.5))  # constant stays constant
    torch.testing.assert_close(out[:, :, 5:], f_big)  # already at H_p: unchanged
    down = interpolate_features({0: f_big}, (0,), 4)
    assert down.shape == (2, 3, 4, 4, 4)
    m = tiny_model(feature_size=2)
    assert m.features(images(1), lang(1)).shape[-2:] == (2, 2)


# --- diffusion --------------------------------------------------------------------------------------------


def test_schedule_and_one_step_identity():
    assert alpha_bar(torch.tensor(1.0)).item() < 1e-6  # x_1 is pure noise
    assert alpha_bar(torch.tensor(0.0)).item() > 0.999
    ab = alpha_bar(torch.linspace(0, 1, 50))
    assert torch.all(ab[1:] <= ab[:-1])
    m = tiny_model()
    ctx = lang(2)
    z0 = m.autoencoder.encode(images(2))
    noise = torch.randn(2, *m.feature_noise.shape)
    one = ddim_sample(m.unet, z0, *ctx, steps=1, noise=noise)
    torch.testing.assert_close(one, m.unet(noise, torch.ones(2), z0, *ctx))  # 1-step DDIM = the one forward
    full = m.predict(images(2), ctx, steps=3, noise=noise)
    assert full.shape == (2, m.cfg.unet.frames, 3, 64, 64) and full.abs().max() <= 1


def test_loss_falls_when_overfitting_a_tiny_batch():
    torch.manual_seed(0)
    m = VideoModel(VideoConfig.preset("tiny"))
    ls, T = m.cfg.autoencoder.latent_size, m.cfg.unet.frames
    x0 = torch.randn(2, T, 4, ls, ls)
    z0 = x0[:, 0] + 0.1 * torch.randn(2, 4, ls, ls)
    ctx = lang(2)
    opt = torch.optim.Adam(m.unet.parameters(), lr=5e-3)
    losses = []
    for _ in range(40):
        loss = diffusion_loss(m.unet, x0, z0, *ctx, generator=torch.Generator().manual_seed(0))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0], losses[::10]


# --- checkpoints, training CLI, resume ------------------------------------------------------------------------


def test_checkpoint_round_trip(tmp_path):
    from trivla_min.core.checkpoints import save_checkpoint
    from trivla_min.system3.train import KIND, load_video_model

    m = tiny_model(seed=5)
    m.autoencoder.latent_mean.fill_(0.3)
    save_checkpoint(tmp_path, m.state_dict(), m.cfg, KIND, extra={"done": True})
    back = load_video_model(tmp_path)
    assert back.cfg == m.cfg
    ctx = lang(2)
    assert torch.equal(back.features(images(2), ctx), m.features(images(2), ctx))
    from trivla_min.core.checkpoints import load_checkpoint

    with pytest.raises(ValueError, match="holds a"):
        load_checkpoint(tmp_path, "something-else")
    meta = json.loads((tmp_path / "model.json").read_text())
    meta["extra"]["done"] = False
    (tmp_path / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="does not match the meta_sha256"):  # an edit is refused
        load_video_model(tmp_path)
    del meta["meta_sha256"]  # as written before metadata hashes: the flag itself is checked
    (tmp_path / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="not a finished"):
        load_video_model(tmp_path)


def _tiny_cfg():
    return VideoTrainConfig.preset("tiny", ae_steps=6, unet_steps=6, save_every=3)


def test_train_cli_and_train_or_load(tiny_dataset, tmp_path):
    from trivla_min.core.utils import read_jsonl
    from trivla_min.system3.train import main, train_or_load_video

    run = tmp_path / "run"
    rc = main(["--data", str(tiny_dataset), "--preset", "tiny", "--out", str(run), "--ae-steps", "6",
               "--unet-steps", "6", "--eval-windows", "4"])  # fmt: skip
    assert rc == 0
    for f in ("config.json", "metrics.jsonl", "model.json", "model.safetensors", "eval.json"):
        assert (run / f).is_file(), f
    rows = read_jsonl(run / "metrics.jsonl")
    assert {r["stage"] for r in rows} == {"autoencoder", "unet", "done"}
    ev = json.loads((run / "eval.json").read_text())
    assert ev["ae_psnr_db"] > 0 and ev["mse_copy"] >= 0 and ev["n_windows"] == 4
    cfg = VideoTrainConfig.preset("tiny", ae_steps=6, unet_steps=6)
    m = train_or_load_video(tiny_dataset, cfg, run)  # finished: loads, trains nothing
    assert len(read_jsonl(run / "metrics.jsonl")) == len(rows)
    assert m.features(images(1), "reach the goal").shape[0] == 1  # instruction strings work (MiniLM, cached)
    with pytest.raises(ValueError, match="different config"):
        train_or_load_video(tiny_dataset, "tiny", run)
    assert main(["--data", str(tmp_path / "nope"), "--preset", "tiny", "--out", str(run)]) == 2


def test_resume_matches_uninterrupted(tiny_dataset, tmp_path):
    from trivla_min.system3.train import train_video

    cfg = _tiny_cfg()
    ref = train_video(tiny_dataset, cfg, tmp_path / "a", verbose=False, log_every=1)
    # killed after autoencoder step 4 (partial at 3), then after UNet step 5 (partial at UNet step 3)
    assert train_video(tiny_dataset, cfg, tmp_path / "b", verbose=False, stop_at=4, log_every=1) is None
    assert not (tmp_path / "b" / "model.json").exists()
    assert train_video(tiny_dataset, cfg, tmp_path / "b", verbose=False, stop_at=11, log_every=1) is None
    resumed = train_video(tiny_dataset, cfg, tmp_path / "b", verbose=False, log_every=1)
    for (k, v), (k2, v2) in zip(ref.state_dict().items(), resumed.state_dict().items()):
        assert k == k2
        torch.testing.assert_close(v, v2, msg=k)
    from trivla_min.core.utils import read_jsonl

    logged = lambda run: [(r["stage"], r.get("step")) for r in read_jsonl(run / "metrics.jsonl")]  # noqa: E731
    assert logged(tmp_path / "b") == logged(tmp_path / "a")  # twice killed, each step logged once


# --- the diffusers adapter ------------------------------------------------------------------------------------


def _tiny_svd():
    from diffusers import AutoencoderKLTemporalDecoder, UNetSpatioTemporalConditionModel

    torch.manual_seed(0)
    unet = UNetSpatioTemporalConditionModel(
        sample_size=8,
        in_channels=8,
        out_channels=4,
        down_block_types=("CrossAttnDownBlockSpatioTemporal", "DownBlockSpatioTemporal"),
        up_block_types=("UpBlockSpatioTemporal", "CrossAttnUpBlockSpatioTemporal"),
        block_out_channels=(32, 64),
        addition_time_embed_dim=8,
        projection_class_embeddings_input_dim=24,
        layers_per_block=1,
        cross_attention_dim=32,
        num_attention_heads=(2, 4),
        num_frames=3,
    )
    vae = AutoencoderKLTemporalDecoder(
        block_out_channels=(32, 32),  # GroupNorm with 32 groups inside; 2x down-sampling
        down_block_types=("DownEncoderBlock2D",) * 2,
        latent_channels=4,
        layers_per_block=1,
    )
    return unet, vae


def test_diffusers_adapter_tiny_config(tmp_path):
    from trivla_min.system3.video_diffusers import DiffusersVideoFeatures

    unet, vae = _tiny_svd()
    fx = DiffusersVideoFeatures(unet, vae, feature_blocks=(0, 1), condition="none")
    ctx = torch.randn(2, 1, 32)
    img = images(2)[:, :, :16, :16]
    f = fx.features(img, encoder_hidden_states=ctx)
    # 16 px / 2 = 8x8 latents; up block 0 (64 ch) ends with an up-sampler to 8x8, up block 1 (32 ch) at 8x8
    assert f.shape == (2, 3, 64 + 32, 8, 8)
    assert torch.equal(f, fx.features(img, encoder_hidden_states=ctx))  # deterministic default noise
    one = fx.features(img, encoder_hidden_states=ctx, blocks=(1,))
    torch.testing.assert_close(f[:, :, 64:], one)
    small = DiffusersVideoFeatures(unet, vae, feature_blocks=(0, 1), feature_size=4, condition="none")
    assert small.features(img, ["a", "b"]).shape[-2:] == (4, 4)
    unet.save_pretrained(tmp_path / "svd" / "unet")
    vae.save_pretrained(tmp_path / "svd" / "vae")
    loaded = DiffusersVideoFeatures.from_pretrained(tmp_path / "svd", feature_blocks=(0, 1))
    assert loaded.condition == "none"  # no image_encoder/ in the directory
    torch.testing.assert_close(loaded.features(img, encoder_hidden_states=ctx), f)
    with pytest.raises(ValueError, match="up-block indices"):
        DiffusersVideoFeatures(unet, vae, feature_blocks=(2,))
    with pytest.raises(ValueError, match="needs the CLIP image_encoder"):
        DiffusersVideoFeatures(unet, vae)  # condition="image" by default
    with pytest.raises(FileNotFoundError):
        DiffusersVideoFeatures.from_pretrained(tmp_path / "missing")


def test_svd_conditioning_is_the_clip_image_token(tmp_path):
    """What the SVD UNet's cross-attention gets: SVD's own conditioning, the CLIP image embedding
    of s_0 as ONE token (B, 1, cross_attention_dim); the instruction is not fed to an SVD UNet.
    condition="text" feeds a text encoder's tokens instead; "none" one zero token."""
    from trivla_min.system3.video_diffusers import DiffusersVideoFeatures, save_tiny_random

    path = save_tiny_random(tmp_path / "svd")
    fx = DiffusersVideoFeatures.from_pretrained(path)
    assert fx.condition == "image"
    seen = []
    fx.unet.register_forward_pre_hook(lambda m, args: seen.append(args[2]))  # encoder_hidden_states
    img = images(2)[:, :, :16, :16]
    f = fx.features(img, ["open the drawer", "close the drawer"])
    ctx = seen[-1]
    assert ctx.shape == (2, 1, 32)  # one token of the UNet's cross_attention_dim (SVD: 1024)
    x = (img.float() / 255 - fx.image_mean) / fx.image_std
    x = torch.nn.functional.interpolate(x, size=(32, 32), mode="bilinear", align_corners=False, antialias=True)
    torch.testing.assert_close(ctx, fx.image_encoder(pixel_values=x).image_embeds[:, None])  # CLIP(s_0)
    assert torch.equal(f, fx.features(img, ["anything", "else"]))  # the instruction does not reach SVD
    none = DiffusersVideoFeatures.from_pretrained(path, condition="none")
    none.unet.register_forward_pre_hook(lambda m, args: seen.append(args[2]))
    none.features(img, ["a", "b"])
    assert torch.equal(seen[-1], torch.zeros(2, 1, 32))
    calls = []

    def text_encoder(texts):
        calls.append(list(texts))
        return torch.stack([torch.full((2, 32), float(len(t))) for t in texts])  # (B, 2 tokens, 32)

    tx = DiffusersVideoFeatures.from_pretrained(path, condition="text", text_encoder=text_encoder)
    a, b = tx.features(img, ["open", "open"]), tx.features(img, ["open the drawer", "open"])
    assert calls[0] == ["open", "open"]
    assert not torch.allclose(a[0], b[0]) and torch.allclose(a[1], b[1])  # language now reaches the UNet
    both = fx.features_views({"static": img, "wrist": img.flip(-1)}, ["x", "y"])
    torch.testing.assert_close(both["static"], f)


# --- the linear probe ------------------------------------------------------------------------------------------


def test_kernel_ridge_matches_primal_closed_form():
    import numpy as np

    from trivla_min.system3.probes import ridge_cv_predict

    rng = np.random.default_rng(0)
    x, xte = rng.normal(size=(60, 5)), rng.normal(size=(20, 5))
    w_true = rng.normal(size=(5, 2))
    y = x @ w_true + 3.0
    groups = np.repeat(np.arange(6), 10)
    pred, lam = ridge_cv_predict(x, {"y": y}, groups, xte, rel_lams=(1e-6,))["y"]
    mu, sd = x.mean(0), x.std(0) + 1e-6
    a = (x - mu) / sd
    w = np.linalg.solve(a.T @ a + lam * np.eye(5), a.T @ (y - y.mean(0)))  # primal ridge
    np.testing.assert_allclose(pred, ((xte - mu) / sd) @ w + y.mean(0), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(pred, xte @ w_true + 3.0, atol=1e-3)  # noiseless: recovered
