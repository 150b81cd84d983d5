"""Device safety: every tensor, generator and grid on the model's device, results to the CPU
before NumPy. The tiny presets run on PyTorch's ``meta`` device (shapes, no values): any op that
mixes a meta tensor with a CPU one raises, so each CPU-only line shows up here. Copies of meta
tensors back to the CPU (loss.item(), .cpu().numpy(), checkpoints) are given zeros of the right
shape by a stand-in, so whole commands (training, a closed-loop episode) run on meta. On a
machine with CUDA the same checks run there for real (skipped here)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trivla_min.data.dataset import Normalizer
from trivla_min.system1.policy import PolicyConfig, TriVLAPolicy
from trivla_min.system1.standins import RandomVideoFeatures, RandomVLM

META = torch.device("meta")
CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here")


@pytest.fixture
def meta_copies(monkeypatch):
    """Stand-in for copying meta tensors to the CPU: zeros of the same shape and dtype. Only
    copies *out* of meta are faked; mixing devices inside an op still raises."""
    orig_to, orig_cpu, orig_item, orig_numpy = torch.Tensor.to, torch.Tensor.cpu, torch.Tensor.item, torch.Tensor.numpy

    def zeros_like_cpu(t, dtype=None):
        return torch.zeros(t.shape, dtype=dtype or t.dtype)

    def target(args, kwargs):
        for a in (kwargs.get("device"), kwargs.get("other"), *args):
            if isinstance(a, torch.Tensor):
                return a.device
            if isinstance(a, (str, torch.device)):
                return torch.device(a)
        return None  # a dtype-only conversion stays where it is

    def to(self, *args, **kwargs):
        dev = target(args, kwargs) if self.is_meta else None
        if dev is None or dev.type == "meta":
            return orig_to(self, *args, **kwargs)
        return orig_to(zeros_like_cpu(self), *args, **kwargs)

    monkeypatch.setattr(torch.Tensor, "to", to)
    monkeypatch.setattr(torch.Tensor, "cpu", lambda self, *a, **k: zeros_like_cpu(self) if self.is_meta
                        else orig_cpu(self, *a, **k))  # fmt: skip
    monkeypatch.setattr(torch.Tensor, "item", lambda self: 0.0 if self.is_meta else orig_item(self))
    monkeypatch.setattr(torch.Tensor, "__float__", lambda self: float(self.item()))
    orig_bool = torch.Tensor.__bool__  # value-dependent branches (if mask.any():) see zeros
    monkeypatch.setattr(torch.Tensor, "__bool__", lambda self: False if self.is_meta else orig_bool(self))
    monkeypatch.setattr(torch.Tensor, "numpy", lambda self, *a, **k: orig_numpy(zeros_like_cpu(self))
                        if self.is_meta else orig_numpy(self, *a, **k))  # fmt: skip
    yield


def _norm() -> Normalizer:
    return Normalizer(np.full(4, -1.0, np.float32), np.ones(4, np.float32))


def _policy(variant: str, device) -> TriVLAPolicy:
    torch.manual_seed(0)
    cfg = PolicyConfig.preset("tiny", variant=variant)
    p = TriVLAPolicy(cfg)
    vf = cfg.video_former
    p.attach_sources(video=RandomVideoFeatures(vf["frames"], vf["feature_channels"], vf["feature_size"]).to(device),
                     vlm=RandomVLM(5, cfg.vl_dim).to(device))  # fmt: skip
    p.set_normalizers(_norm(), _norm())
    return p.to(device)


def _batch(b: int, device) -> dict:
    g = torch.Generator().manual_seed(0)
    batch = {
        "static": torch.randint(0, 256, (b, 3, 64, 64), dtype=torch.uint8, generator=g),
        "wrist": torch.randint(0, 256, (b, 3, 64, 64), dtype=torch.uint8, generator=g),
        "state": torch.rand(b, 4, generator=g) * 2 - 1,
        "actions": torch.rand(b, 10, 4, generator=g) * 2 - 1,
        "action_mask": torch.ones(b, 10, dtype=torch.bool),
    }
    return {**{k: v.to(device) for k, v in batch.items()}, "instruction": ["reach the goal"] * b}


def _obs() -> dict:
    rng = np.random.default_rng(0)
    return {
        "static": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
        "wrist": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
        "state": rng.uniform(-1, 1, 4).astype(np.float32),
    }


@pytest.mark.parametrize("variant", ["policy_only", "s3", "s2s3"])
def test_policy_loss_backward_and_sampling_stay_on_the_device(variant):
    p = _policy(variant, META).train()
    batch = _batch(3, META)
    loss = p(batch)  # random shift, MiniLM embeddings (CPU), masks, flow noise, tau
    assert loss.device == META and loss.shape == ()
    loss.backward()
    assert p.head.pos.grad is not None and p.head.pos.grad.device == META
    q_s, cond, mask = p.encode(batch)
    assert cond.device == META and (mask is None or mask.device == META)
    chunk = p.head.sample(q_s, cond, mask, generator=p.generator)  # noise and the Euler grid
    assert chunk.device == META and chunk.shape == (3, 10, 4)


def test_predict_action_chunk_on_meta_returns_numpy(meta_copies):
    p = _policy("s2s3", META).eval()
    a = p.predict_action_chunk(_obs(), "reach the goal")
    assert isinstance(a, np.ndarray) and a.shape == (10, 4) and a.dtype == np.float32
    assert p.select_action(_obs(), "reach the goal").shape == (4,)


def test_flow_noise_is_the_same_on_every_device():
    """The policy's generator stays on the CPU: one seed, the same draws wherever the model is."""
    from trivla_min.system1 import flow

    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    t_cpu = flow.sample_tau(5, generator=g1)
    t_meta = flow.sample_tau(5, generator=g2, device=META)
    assert t_meta.device == META and t_cpu.device.type == "cpu"
    assert flow.euler_times(4, device=META).device == META


def test_training_runs_on_meta(tiny_dataset, tmp_path, meta_copies):
    from trivla_min.system1.train import TrainConfig, train

    cfg = TrainConfig.preset("tiny", steps=3, save_every=2, log_every=1, batch_size=4)
    policy = train(tiny_dataset, tmp_path / "run", cfg, quiet=True, device="meta")
    assert policy.device == META
    assert (tmp_path / "run" / "model.json").is_file()  # the checkpoint went through the CPU


def test_system3_training_and_features_on_meta(tiny_dataset, tmp_path, meta_copies):

    from trivla_min.system3.train import VideoTrainConfig, train_video

    cfg = VideoTrainConfig.preset("tiny", ae_steps=2, unet_steps=2)
    model = train_video(tiny_dataset, cfg, tmp_path / "video", verbose=False, device="meta")
    assert model.feature_noise.device == META and (tmp_path / "video" / "model.json").is_file()
    img = torch.zeros(2, 3, 64, 64, dtype=torch.uint8, device=META)
    f = model.features_views({"static": img, "wrist": img}, ["reach the goal", "push"])  # language, noise, t
    assert f["static"].device == META and f["static"].shape[:2] == (2, cfg.model.unet.frames)


def test_system2_pretraining_on_meta(tiny_dataset, tmp_path, meta_copies):
    from trivla_min.system2.train import VLMTrainConfig, train

    cfg = VLMTrainConfig.preset("tiny", steps=2, save_every=1, eval_every=1)
    vlm, head, metrics = train(tiny_dataset, cfg, tmp_path / "vlm", device="meta")  # retrieval eval included
    assert vlm.markers.device == META and head.log_t.device == META and "top1" in metrics
    assert (tmp_path / "vlm" / "model.json").is_file()


def test_diffusers_features_on_meta(tmp_path):
    from trivla_min.system3.video_diffusers import DiffusersVideoFeatures, save_tiny_random

    fx = DiffusersVideoFeatures.from_pretrained(save_tiny_random(tmp_path / "svd")).to(META)
    img = torch.zeros(2, 3, 16, 16, dtype=torch.uint8, device=META)
    f = fx.features(img, ["a", "b"])  # CLIP embedding, VAE latent, noise, time ids all on meta
    assert f.device == META and f.shape == (2, 3, 96, 8, 8)


def test_device_flags_resolve_and_fail_clearly():
    from trivla_min.core.distributed import autocast, resolve_device, resolve_dtype

    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type in ("cpu", "cuda", "mps")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="--device cuda: this torch"):
            resolve_device("cuda")
    with pytest.raises(ValueError, match="--device"):
        resolve_device("tpu9")
    with pytest.raises(ValueError, match="--dtype"):
        resolve_dtype("float16")
    with autocast("cpu", "bfloat16"):
        y = torch.nn.Linear(8, 8)(torch.randn(2, 8))
    assert y.dtype == torch.bfloat16  # compute in bf16, weights stay float32


def test_bfloat16_training_keeps_float32_weights(tiny_dataset, tmp_path):
    from trivla_min.system1.train import TrainConfig, train

    cfg = TrainConfig.preset("tiny", steps=2, batch_size=4, log_every=1)
    policy = train(tiny_dataset, tmp_path / "bf16", cfg, quiet=True, dtype="bfloat16")
    assert all(v.dtype == torch.float32 for v in policy.state_dict().values() if v.is_floating_point())
    assert np.isfinite(policy.predict_action_chunk(_obs() | {"state": np.zeros(4, np.float32)}, "reach")).all()


@CUDA
def test_tiny_policy_trains_and_acts_on_cuda(tiny_dataset, tmp_path):
    from trivla_min.system1.train import TrainConfig, train

    cfg = TrainConfig.preset("tiny", steps=4, batch_size=4)
    policy = train(tiny_dataset, tmp_path / "cuda", cfg, quiet=True, device="cuda", dtype="bfloat16")
    assert policy.device.type == "cuda"
    a = policy.predict_action_chunk(_obs(), "reach the goal")
    assert a.shape == (10, 4) and np.isfinite(a).all()
    cpu = _policy("s2s3", "cpu").eval()
    gpu = _policy("s2s3", "cuda").eval()
    cpu.reset(seed=1)
    gpu.reset(seed=1)  # same weights and the same CPU-drawn noise: the same chunk up to float error
    np.testing.assert_allclose(cpu.predict_action_chunk(_obs(), "x"), gpu.predict_action_chunk(_obs(), "x"), atol=1e-3)


# --- full-size sources from the command line: tiny random Hugging Face directories -------------------------


@pytest.fixture(scope="module")
def hf_dirs(tmp_path_factory):
    """A diffusers SVD directory (unet/, vae/, image_encoder/, feature_extractor/) and a SmolVLM /
    Idefics3 directory with its tokenizer, random and tiny, in the layouts real weights come in."""
    from trivla_min.system2.vlm_hf import save_tiny_random as smolvlm
    from trivla_min.system3.video_diffusers import save_tiny_random as svd

    root = tmp_path_factory.mktemp("hf")
    return svd(root / "svd"), smolvlm(root / "smolvlm")


def test_sources_detect_formats_and_fail_clearly(hf_dirs, tmp_path):
    from trivla_min.system1.sources import detect_format, load_source, source_identity, source_overrides

    svd, vlm = hf_dirs
    assert detect_format("video", svd) == "diffusers-svd" and detect_format("vlm", vlm) == "transformers-idefics3"
    with pytest.raises(FileNotFoundError, match="not a diffusers SVD directory"):
        detect_format("video", vlm)
    with pytest.raises(FileNotFoundError, match="no finished model"):
        detect_format("vlm", tmp_path)
    with pytest.raises(ValueError, match="unknown option"):
        source_identity("vlm", vlm, {"select_layr": 2})
    ident = source_identity("vlm", vlm)
    assert ident["options"] == {"select_layer": 2} and ident["format"] == "transformers-idefics3"  # ceil(3 / 2)
    assert source_identity("vlm", vlm, {"select_layer": 1})["config_sha256"] != ident["config_sha256"]
    video = load_source("video", svd, options={"resolution": 16, "feature_size": 4})
    model = load_source("vlm", vlm)
    img = torch.zeros(2, 3, 64, 64, dtype=torch.uint8)
    f = video.features(img, ["reach", "reach"])  # the policy's call signatures
    q, mask = model(img, img, ["reach the red goal", "press"])
    assert f.shape == (2, 3, 96, 4, 4) and q.shape[:2] == mask.shape and q.shape[-1] == 64
    assert source_overrides(video, model) == {
        "video_former": {"frames": 3, "feature_channels": 96, "feature_size": 4}, "vl_dim": 64}  # fmt: skip
    assert not any(p.requires_grad for p in model.parameters())
    from trivla_min.system2.vlm_hf import save_tiny_random

    smolvlm2 = load_source("vlm", save_tiny_random(tmp_path / "smolvlm2", model_type="smolvlm"))  # SmolVLM2 class
    assert type(smolvlm2.model).__name__ == "SmolVLMModel" and smolvlm2(img, img, ["reach"] * 2)[0].shape[-1] == 64


def test_source_options_from_the_command_line():
    from trivla_min.system1.train import parse_source_options

    got = parse_source_options(["vlm.select_layer=12", "video.feature_blocks=[0,1]", "video.condition=image"])
    assert got == {"vlm": {"select_layer": 12}, "video": {"feature_blocks": [0, 1], "condition": "image"}}
    with pytest.raises(ValueError, match="expected video.KEY=VALUE"):
        parse_source_options(["select_layer=12"])


def test_train_and_eval_with_full_size_sources(tiny_dataset, hf_dirs, tmp_path):
    """docs/GPU.md's GPU commands on tiny random configs: condition cache, a few training steps
    and one closed-loop episode through each full-size source, re-attached from the checkpoint."""
    import json

    from trivla_min.experiments.evaluate import main as eval_main
    from trivla_min.system1.train import main as train_main

    svd, vlm = hf_dirs
    run = tmp_path / "full"
    rc = train_main(["--data", str(tiny_dataset), "--out", str(run), "--preset", "tiny", "--variant", "s2s3",
                     "--steps", "3", "--fraction", "0.5", "--video", str(svd), "--vlm", str(vlm),
                     "--source-option", "video.resolution=16", "--source-option", "video.feature_size=4",
                     "--source-option", "vlm.select_layer=2", "--device", "cpu", "--dtype", "float32"])  # fmt: skip
    assert rc == 0
    assert json.loads((run / "condition_cache" / "cache.json").read_text())["keys"] == [
        "F_p_static", "F_p_wrist", "Q_vl", "Q_vl_mask"]  # fmt: skip
    sources = json.loads((run / "model.json").read_text())["extra"]["sources"]
    assert sources["video"]["format"] == "diffusers-svd" and sources["video"]["options"]["condition"] == "image"
    assert sources["vlm"]["format"] == "transformers-idefics3" and sources["vlm"]["options"]["select_layer"] == 2
    rc = eval_main(["--ckpt", str(run), "--tasks", "reach", "--episodes-per-task", "1", "--max-steps", "6",
                    "--workers", "1", "--out", str(tmp_path / "eval"), "--device", "cpu"])  # fmt: skip
    assert rc == 0
    res = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert res["overall"]["episodes"] == 1 and {"system2", "system3"} <= set(res["latency_ms"])
    assert res["meta"]["sources"] == {"video": str(svd.resolve()), "vlm": str(vlm.resolve())}
