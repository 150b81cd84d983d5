"""TriVLAPolicy: configs of the three variants, the public API, observation checks, training."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trivla_min.core.config import as_saved
from trivla_min.core.images import random_shift
from trivla_min.core.utils import config_to_dict, read_jsonl, torch_threads
from trivla_min.data.dataset import Normalizer
from trivla_min.system1.checkpoint import policy_from_checkpoint
from trivla_min.system1.policy import PolicyConfig, TriVLAPolicy
from trivla_min.system1.standins import RandomVideoFeatures, RandomVLM
from trivla_min.system1.train import TrainConfig, build_condition_cache, train

INSTR = "reach the red goal"


@pytest.fixture(autouse=True)
def _one_thread():
    with torch_threads(1):  # two threads on a shared 2-core machine spin-wait
        yield


def _norm() -> Normalizer:
    return Normalizer(np.full(4, -1.0, np.float32), np.ones(4, np.float32))


def _sources(cfg: PolicyConfig) -> dict:
    vf = cfg.video_former
    return {
        "video": RandomVideoFeatures(vf["frames"], vf["feature_channels"], vf["feature_size"]),
        "vlm": RandomVLM(tokens=5, width=cfg.vl_dim),
    }


def _policy(variant: str = "policy_only", **kw) -> TriVLAPolicy:
    torch.manual_seed(0)
    cfg = PolicyConfig.preset("tiny", variant=variant, **kw)
    p = TriVLAPolicy(cfg)
    p.set_normalizers(_norm(), _norm())
    if variant != "policy_only":
        p.attach_sources(**_sources(cfg))
    return p.eval()


def _obs(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "static": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
        "wrist": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
        "state": rng.uniform(-1, 1, 4).astype(np.float32),
    }


def _batch(b: int = 4) -> dict:
    g = torch.Generator().manual_seed(0)
    return {
        "static": torch.randint(0, 256, (b, 3, 64, 64), dtype=torch.uint8, generator=g),
        "wrist": torch.randint(0, 256, (b, 3, 64, 64), dtype=torch.uint8, generator=g),
        "state": torch.rand(b, 4, generator=g) * 2 - 1,
        "actions": torch.rand(b, 10, 4, generator=g) * 2 - 1,
        "action_mask": torch.ones(b, 10, dtype=torch.bool),
        "instruction": [INSTR] * b,
    }


def test_config_validation_names_the_value():
    with pytest.raises(ValueError, match="variant must be one of"):
        PolicyConfig(variant="s4")
    with pytest.raises(ValueError, match="n_action_steps 11 exceeds the chunk"):
        PolicyConfig.preset("tiny", n_action_steps=11)
    with pytest.raises(ValueError, match="unknown names"):
        PolicyConfig.preset("tiny", encoders=("images", "lidar"))
    with pytest.raises(ValueError, match="unknown PolicyConfig preset 'huge'"):
        PolicyConfig.preset("huge")
    # the published sizes resolve (not built here: about 0.9B parameters): GR00T's head with
    # TriVLA's chunk of 10, VPP's Video Former at its own width 384, projected to the head's 1536
    paper = PolicyConfig.preset("paper", variant="s2s3")
    assert paper.head["width"] == 1536 and paper.head["blocks"] == 16 and paper.head["chunk"] == 10
    assert paper.video_former["layers"] == 6 and paper.video_former["width"] == 384
    assert paper.video_former["out_dim"] == 1536


def test_preset_overrides_update_sub_configs_and_old_configs_load():
    # a sub-config override updates the preset's sizes key by key (tiny's 1-layer Video Former stays)
    cfg = PolicyConfig.preset("tiny", variant="s3", video_former={"frames": 3})
    assert cfg.video_former["frames"] == 3 and cfg.video_former["layers"] == 1 and cfg.video_former["width"] == 32
    # the head's width is the policy's D whatever the preset
    assert PolicyConfig.preset("tiny", width=64).head["width"] == 64
    # a config saved before 2026-12-17 (it named its preset, its Video Former had no out_dim) reads back
    old = config_to_dict(cfg)
    old["preset"] = "tiny"
    del old["video_former"]["out_dim"]
    assert PolicyConfig.from_dict(as_saved(old)) == cfg
    with pytest.raises(ValueError, match="unknown config keys"):
        PolicyConfig.from_dict({**old, "colour": "red"})


def test_variants_are_configs_of_one_class():
    enc = {v: _policy(v).config.encoders for v in ("policy_only", "s3", "s2s3")}
    assert enc["policy_only"] == ("images", "instruction")
    assert enc["s3"] == ("images", "instruction", "video")
    assert enc["s2s3"] == ("images", "instruction", "video", "vlm")
    assert not hasattr(_policy("policy_only"), "video_former")
    # frozen System 2/3 are not part of the policy's weights
    assert not any(k.startswith(("sources", "video.", "vlm.")) for k in _policy("s2s3").state_dict())


@pytest.mark.parametrize("variant", ["policy_only", "s3", "s2s3"])
def test_forward_loss_and_chunk_shapes(variant):
    p = _policy(variant)
    p.train()
    loss = p(_batch())
    assert loss.dim() == 0 and torch.isfinite(loss)
    loss.backward()
    assert p.head.io["sawyer"].decode.weight.grad is not None
    a = p.predict_action_chunk(_obs(), INSTR)
    assert a.shape == (10, 4) and a.dtype == np.float32
    assert a.min() >= -1 and a.max() <= 1
    assert p.training  # predict_action_chunk restores the mode


def test_missing_source_is_a_clear_error():
    p = TriVLAPolicy(PolicyConfig.preset("tiny", variant="s3"))
    p.set_normalizers(_norm(), _norm())
    with pytest.raises(RuntimeError, match=r"needs System 3 .*attach_sources"):
        p.predict_action_chunk(_obs(), INSTR)


def test_precomputed_conditions_equal_the_sources():
    p = _policy("s2s3")
    b = _batch()
    cached = dict(b)
    cached["F_p_static"] = p.sources["video"].features(b["static"], b["instruction"])
    cached["F_p_wrist"] = p.sources["video"].features(b["wrist"], b["instruction"])
    cached["Q_vl"], cached["Q_vl_mask"] = p.sources["vlm"](b["static"], b["wrist"], b["instruction"])
    p.generator.manual_seed(3)
    l1 = p(b)
    p.generator.manual_seed(3)
    l2 = p(cached)
    torch.testing.assert_close(l1, l2)


def test_seeded_chunks_are_reproducible_and_noise_matters():
    p = _policy()
    for prm in p.head.parameters():  # adaLN-Zero starts at the identity; make the head non-trivial
        torch.nn.init.normal_(prm, std=0.1)
    p.reset(seed=5)
    a1 = p.predict_action_chunk(_obs(), INSTR)
    p.reset(seed=5)
    a2 = p.predict_action_chunk(_obs(), INSTR)
    p.reset(seed=6)
    a3 = p.predict_action_chunk(_obs(), INSTR)
    np.testing.assert_array_equal(a1, a2)
    assert np.abs(a1 - a3).max() > 1e-4


def test_select_action_replans_every_n_action_steps():
    p = _policy(n_action_steps=3)
    calls = []
    orig = p.predict_action_chunk
    p.predict_action_chunk = lambda obs, instruction=None: calls.append(1) or orig(obs, instruction)
    p.reset(seed=0)
    first = [p.select_action(_obs(), INSTR) for _ in range(7)]
    assert len(calls) == 3  # steps 0, 3, 6
    assert all(a.shape == (4,) for a in first)
    p.reset()
    p.select_action(_obs(), INSTR)
    assert len(calls) == 4  # reset empties the queue


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("static", np.zeros((64, 64, 3), np.float32), r"'static': expected uint8 \(64, 64, 3\), got float32"),
        ("wrist", np.zeros((32, 32, 3), np.uint8), r"'wrist': expected uint8 \(64, 64, 3\), got uint8 \(32, 32, 3\)"),
        ("state", np.zeros(5, np.float32), r"'state': expected float32 \(4,\), got float32 \(5,\)"),
        ("state", np.zeros(4, np.float64), r"'state': expected float32 \(4,\), got float64"),
    ],
)
def test_observation_errors_name_key_expected_and_actual(key, value, message):
    p = _policy()
    obs = _obs()
    obs[key] = value
    with pytest.raises(ValueError, match=message):
        p.predict_action_chunk(obs, INSTR)


def test_missing_key_and_instruction_errors():
    p = _policy()
    obs = _obs()
    del obs["wrist"]
    with pytest.raises(KeyError, match="missing 'wrist'"):
        p.predict_action_chunk(obs, INSTR)
    with pytest.raises(ValueError, match="instruction must be a non-empty string"):
        p.predict_action_chunk(_obs(), "")


def test_random_shift_keeps_shape_and_moves_content():
    x = torch.arange(2 * 1 * 8 * 8, dtype=torch.float32).view(2, 1, 8, 8)
    y = random_shift(x, 2, torch.Generator().manual_seed(0))
    assert y.shape == x.shape
    assert not torch.equal(x, y)
    assert torch.equal(random_shift(x, 0), x)
    # uint8 images stay exact uint8 and move like their float copy under the same draws
    u = torch.randint(0, 256, (3, 3, 8, 8), dtype=torch.uint8)
    yu = random_shift(u, 2, torch.Generator().manual_seed(1))
    assert yu.dtype == torch.uint8
    assert torch.equal(yu.float(), random_shift(u.float(), 2, torch.Generator().manual_seed(1)))
    # an offset of (pad, pad) is the identity; (0, 0) moves the image down-right by pad (edge-padded)
    off = torch.tensor([[2, 2], [0, 0], [4, 4]])
    z = random_shift(u, 2, offsets=off)
    assert torch.equal(z[0], u[0]) and torch.equal(z[1, :, 2:, 2:], u[1, :, :-2, :-2])


def test_train_resume_and_load(tiny_dataset, tmp_path):
    cfg = TrainConfig.preset("tiny", steps=8, save_every=4, log_every=2)
    full = train(tiny_dataset, tmp_path / "a", cfg, quiet=True)
    # an interrupted run (killed after step 6, partial checkpoint at 4) resumes to the same weights
    assert train(tiny_dataset, tmp_path / "b", cfg, quiet=True, stop_at=6) is None
    assert (tmp_path / "b" / "train_state.json").is_file() and not (tmp_path / "b" / "model.json").exists()
    resumed = train(tiny_dataset, tmp_path / "b", cfg, quiet=True)
    for k, v in full.state_dict().items():
        torch.testing.assert_close(v, resumed.state_dict()[k], msg=f"weight {k} differs after resume")
    # train-or-load: a finished run with the same config is loaded, not trained again
    rows = len(read_jsonl(tmp_path / "a" / "metrics.jsonl"))
    again = train(tiny_dataset, tmp_path / "a", cfg, quiet=True)
    assert len(read_jsonl(tmp_path / "a" / "metrics.jsonl")) == rows
    obs = _obs()
    obs["state"] = np.array([0.0, 0.6, 0.2, 1.0], np.float32)
    full.reset(seed=1)
    again.reset(seed=1)
    np.testing.assert_array_equal(full.predict_action_chunk(obs, INSTR), again.predict_action_chunk(obs, INSTR))
    # the re-planning interval is inference-only: changing it loads the same weights
    replan = train(tiny_dataset, tmp_path / "a", cfg, policy_overrides={"n_action_steps": 3}, quiet=True)
    assert replan.config.n_action_steps == 3 and len(read_jsonl(tmp_path / "a" / "metrics.jsonl")) == rows
    loaded = policy_from_checkpoint(tmp_path / "a")
    assert loaded.action_norm.to_dict() == full.action_norm.to_dict()
    with pytest.raises(ValueError, match="different config"):
        train(tiny_dataset, tmp_path / "a", TrainConfig.preset("tiny", steps=9), quiet=True)


def test_condition_cache_round_trip(tiny_dataset, tmp_path):
    from trivla_min.data.dataset import DemoWindows, WindowConfig
    from trivla_min.system1.train import CachedWindows

    p = _policy("s2s3")
    windows = DemoWindows(tiny_dataset, WindowConfig(with_video=False), episodes_per_task=1)
    build_condition_cache(windows, p, tmp_path / "cache", batch_size=64)
    cached = CachedWindows(windows, tmp_path / "cache")
    item = cached[3]
    want = p.sources["video"].features(item["static"][None], [item["instruction"]])[0]
    torch.testing.assert_close(item["F_p_static"], want, atol=2e-2, rtol=2e-2)  # stored as float16
    assert item["Q_vl"].shape == (5, p.config.vl_dim) and item["Q_vl_mask"].dtype == torch.bool
    batch = {k: (torch.stack([v, v]) if isinstance(v, torch.Tensor) else [v, v]) for k, v in item.items()
             if k in ("static", "wrist", "state", "actions", "action_mask", "instruction", "F_p_static", "F_p_wrist",
                      "Q_vl", "Q_vl_mask")}  # fmt: skip
    assert torch.isfinite(p(batch))  # the policy reads the cached outputs from the batch
    assert as_saved({"a": (1, 2)}) == {"a": [1, 2]}


class _VarLengthVLM(torch.nn.Module):
    """Q_vl whose length grows with the instruction (as the real VLM's text tokens do)."""

    def forward(self, static, wrist, instructions):
        n = 3 + max(len(t.split()) for t in instructions)
        q = torch.ones(static.shape[0], n, 384)
        mask = torch.zeros(static.shape[0], n, dtype=torch.bool)
        for i, t in enumerate(instructions):
            mask[i, : 3 + len(t.split())] = True
        return q, mask


def test_condition_cache_pads_variable_length_q_vl(tiny_dataset, tmp_path):
    from types import SimpleNamespace

    from trivla_min.data.dataset import DemoWindows, WindowConfig
    from trivla_min.system1.train import CachedWindows, cache_matches

    windows = DemoWindows(tiny_dataset, WindowConfig(with_video=False), episodes_per_task=1)
    texts = sorted({e["instruction"] for e in windows.data.episodes})
    assert len({len(t.split()) for t in texts}) > 1  # the two tasks' instructions differ in length
    meta = {"sources": {"vlm": "fake"}}
    build_condition_cache(windows, SimpleNamespace(sources={"vlm": _VarLengthVLM()}), tmp_path / "c", 16, meta)
    cached = CachedWindows(windows, tmp_path / "c")
    n_max = 3 + max(len(t.split()) for t in texts)
    for i in (0, len(windows) - 1):
        item = cached[i]
        assert item["Q_vl"].shape == (n_max, 384)
        assert int(item["Q_vl_mask"].sum()) == 3 + len(item["instruction"].split())
    assert cache_matches(tmp_path / "c", windows, meta)
    assert not cache_matches(tmp_path / "c", windows, {"sources": {"vlm": "other"}})


def test_source_errors_name_what_is_missing(tiny_dataset, tmp_path):
    from trivla_min.system1.checkpoint import load_policy_with_sources, source_identity
    from trivla_min.system1.train import main, train_with_sources

    with pytest.raises(ValueError, match="pass --video RUN"):
        train_with_sources(tiny_dataset, tmp_path / "r", TrainConfig.preset("tiny", variant="s3"))
    with pytest.raises(FileNotFoundError, match="no finished model"):
        source_identity("video", tmp_path / "nope")
    assert main(["--data", str(tiny_dataset), "--variant", "s2s3", "--video", str(tmp_path / "nope"),
                 "--vlm", str(tmp_path / "nope"), "--preset", "tiny", "--out", str(tmp_path / "r")]) == 2  # fmt: skip
    assert main(["--data", str(tiny_dataset), "--video", str(tmp_path), "--preset", "tiny",
                 "--out", str(tmp_path / "r")]) == 2  # policy_only takes no sources  # fmt: skip
    run = tmp_path / "p"
    train(tiny_dataset, run, TrainConfig.preset("tiny", steps=2), quiet=True)
    assert load_policy_with_sources(run).sources == {}  # policy_only: nothing to attach


def test_action_history_windows_right_aligned_and_masked(tiny_dataset):
    """WindowConfig(history=k): a_{t-k} .. a_{t-1}, normalised like the actions, zeros and
    False before the episode's start."""
    from trivla_min.data.dataset import DemoWindows, WindowConfig

    w = DemoWindows(tiny_dataset, WindowConfig(with_video=False, history=4))
    raw = np.array(w.data.array(0, "action"))
    start, later = w[0], w[2]
    assert start["past_actions"].shape == (4, 4) and not start["past_mask"].any()
    assert torch.equal(start["past_actions"], torch.zeros(4, 4))
    assert later["past_mask"].tolist() == [False, False, True, True]
    np.testing.assert_allclose(later["past_actions"][2:].numpy(), w.action_norm.normalize(raw[:2]), rtol=1e-6)
    assert "past_actions" not in DemoWindows(tiny_dataset, WindowConfig(with_video=False))[2]
    with pytest.raises(ValueError, match="history must be an int >= 0"):
        WindowConfig(history=-1)


def test_action_history_token_select_action_and_chains():
    """The history is what select_action returned since the episode began, oldest first; it
    changes the chunk; a chain's next subtask (reset(new_episode=False)) keeps it."""
    p = _policy(action_history=3, n_action_steps=2)
    for prm in p.parameters():  # adaLN-Zero starts at the identity; make the head non-trivial
        torch.nn.init.normal_(prm, std=0.1)
    p.reset(seed=0)
    assert not p._past()["past_mask"].any()
    acts = [p.select_action(_obs(), INSTR) for _ in range(4)]
    past = p._past()
    assert past["past_mask"].all()
    np.testing.assert_allclose(past["past_actions"][0].numpy(), np.stack(acts[1:]), rtol=1e-6)  # _norm(): identity
    p.reset(seed=1, new_episode=False)
    assert p._past()["past_mask"].all()
    kept = p.predict_action_chunk(_obs(), INSTR)
    p.reset(seed=1)  # a new episode: no history
    fresh = p.predict_action_chunk(_obs(), INSTR)
    assert np.abs(kept - fresh).max() > 1e-4
    b = _batch()
    with pytest.raises(KeyError, match="needs 'past_actions'"):
        p.train()(b)
    b.update(past_actions=torch.zeros(4, 3, 4), past_mask=torch.zeros(4, 3, dtype=torch.bool))
    assert torch.isfinite(p(b))
    with pytest.raises(ValueError, match="action_history must be an int >= 0"):
        PolicyConfig.preset("tiny", action_history=-2)


def test_action_history_trains_and_loads(tiny_dataset, tmp_path):
    cfg = TrainConfig.preset("tiny", steps=2, save_every=2, log_every=1)
    p = train(tiny_dataset, tmp_path / "h", cfg, policy_overrides={"action_history": 3}, quiet=True)
    assert p.config.action_history == 3 and hasattr(p, "history_encoder")
    loaded = policy_from_checkpoint(tmp_path / "h")
    assert loaded.config.action_history == 3
    torch.testing.assert_close(loaded.history_encoder[0].weight, p.history_encoder[0].weight)


def test_condition_dropout_replaces_system_2_3_tokens_at_training_only():
    """condition_dropout: the drawn samples' Q_p / Q_vl become the learned null token at training;
    the others, and every sample at inference, keep their tokens; the draw does not change the
    randomness a run without it draws."""
    from trivla_min.system1.policy import DROPPABLE
    from trivla_min.system1.train import step_draws

    with pytest.raises(ValueError, match="condition_dropout must be in"):
        PolicyConfig.preset("tiny", variant="s3", condition_dropout=1.0)
    with pytest.raises(ValueError, match="needs a System 2/3 encoder"):
        PolicyConfig.preset("tiny", variant="policy_only", condition_dropout=0.5)
    p, ref = _policy("s2s3", condition_dropout=0.5), _policy("s2s3")
    assert set(p.null_tokens) == {"video", "vlm"} and not hasattr(ref, "null_tokens")
    ref.load_state_dict({k: v for k, v in p.state_dict().items() if not k.startswith("null_tokens")})
    with torch.no_grad():
        p.null_tokens["video"].fill_(7.0)
        p.null_tokens["vlm"].fill_(-3.0)
    b = _batch()
    drop = torch.tensor([[True, False], [False, True], [True, True], [False, False]])
    _, cond, _ = p.encode({**b, "cond_drop": drop}, train=True)
    _, want, _ = ref.encode(b, train=False)  # shift augmentation off on both sides below
    n_p = p.config.video_former["frames"] * p.config.video_former["queries"]  # Q_p: T x L tokens
    n_img = cond.shape[1] - 1 - n_p - 5  # image tokens, then the sentence, Q_p and Q_vl (RandomVLM's 5)
    q_p, q_vl = slice(n_img + 1, n_img + 1 + n_p), slice(n_img + 1 + n_p, None)
    assert (cond[0, q_p] == 7.0).all() and torch.allclose(cond[0, q_vl], want[0, q_vl])
    assert (cond[1, q_vl] == -3.0).all() and torch.allclose(cond[1, q_p], want[1, q_p])
    assert (cond[2, q_p] == 7.0).all() and (cond[2, q_vl] == -3.0).all()
    assert torch.allclose(cond[3, n_img:], want[3, n_img:])
    _, infer, _ = p.encode({**b, "cond_drop": torch.ones(4, 2, dtype=torch.bool)}, train=False)
    assert torch.allclose(infer, want)  # inference never drops
    cd = PolicyConfig.preset("tiny", variant="s3", condition_dropout=0.3)
    plain = PolicyConfig.preset("tiny", variant="s3")
    d1, d0 = step_draws(cd, 512, 5), step_draws(plain, 512, 5)
    assert d1["cond_drop"].shape == (512, len(DROPPABLE)) and 0.2 < d1["cond_drop"].float().mean() < 0.4
    assert all(torch.equal(d1[k], d0[k]) for k in d0) and "cond_drop" not in d0
    p.train()  # the null tokens learn (from the second step: the head's adaLN-zero gates start closed)
    opt = torch.optim.SGD(p.parameters(), lr=0.1)
    for _ in range(2):
        opt.zero_grad()
        p({**b, "cond_drop": drop}).backward()
        opt.step()
    assert p.null_tokens["video"].grad.abs().sum() > 0 and p.null_tokens["vlm"].grad.abs().sum() > 0
