"""System 2: pixel shuffle, token layout, select_layer semantics, freezing, captions, adapter, pretraining."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trivla_min.data import captions as C
from trivla_min.system1.state_encoder import StateEncoder
from trivla_min.system2.vlm import VLM, VLMConfig, pixel_shuffle, pixel_unshuffle, pool


@pytest.fixture(scope="module")
def tiny_vlm():
    torch.manual_seed(0)
    return VLM(VLMConfig.preset("tiny", select_layer=2)).eval()


def _views(b, size=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randint(0, 256, (b, 3, size, size), generator=g, dtype=torch.uint8),
            torch.randint(0, 256, (b, 3, size, size), generator=g, dtype=torch.uint8))  # fmt: skip


# -- pixel shuffle --------------------------------------------------------------------------------


def test_pixel_shuffle_shape_blocks_and_inverse():
    b, g, c = 2, 8, 5
    x = torch.randn(b, g * g, c)
    y = pixel_shuffle(x, 2)
    assert y.shape == (b, 16, 4 * c)
    grid = x.view(b, g, g, c)
    # output token (i, j) concatenates the 2x2 block at rows 2i..2i+1, cols 2j..2j+1, row-major
    i, j = 1, 3
    block = torch.cat([grid[:, 2 * i, 2 * j], grid[:, 2 * i, 2 * j + 1], grid[:, 2 * i + 1, 2 * j],
                       grid[:, 2 * i + 1, 2 * j + 1]], -1)  # fmt: skip
    torch.testing.assert_close(y[:, i * 4 + j], block)
    torch.testing.assert_close(pixel_unshuffle(y, 2), x)
    with pytest.raises(ValueError, match="square grid"):
        pixel_shuffle(torch.randn(1, 10, 3), 2)


# -- token counts and layout ----------------------------------------------------------------------


def test_token_counts_of_presets():
    assert VLMConfig.preset("cpu").tokens_per_view == 16  # 64 px / patch 8 = 8x8 -> 2x2 shuffle -> 16
    assert VLMConfig.preset("cpu64").tokens_per_view == 64  # the paper's 64 at 64 px
    assert VLMConfig.preset("paper").tokens_per_view == 64  # 224 / 14 = 16x16 -> 64
    assert VLMConfig.preset("tiny").tokens_per_view == 4


def test_layout_and_forward_shapes(tiny_vlm):
    s, w = _views(2)
    texts = ["open the drawer", "push the puck to the goal on the table"]
    q, mask = tiny_vlm(s, w, texts)
    lay = tiny_vlm.layout(texts)
    n_text = [len(tiny_vlm.tokenizer(t, add_special_tokens=False)["input_ids"]) for t in texts]
    assert lay.text_lengths == n_text
    assert lay.length == 1 + 2 * (1 + 4) + max(n_text) + 1
    assert q.shape == (2, lay.length, 32) and mask.shape == (2, lay.length)
    assert lay.segments["image:static"] == (2, 6) and lay.segments["image:wrist"] == (7, 11)
    kinds = lay.kinds(0)
    assert kinds[0] == "cls" and kinds[1] == "marker:static" and kinds[6] == "marker:wrist"
    assert kinds[2:6] == ["image:static"] * 4 and kinds[7:11] == ["image:wrist"] * 4
    assert kinds[11 : 11 + n_text[0]] == ["text"] * n_text[0] and kinds[11 + n_text[0]] == "sep"
    assert kinds.count("pad") == max(n_text) - n_text[0]
    assert mask[0].sum() == lay.length - (max(n_text) - n_text[0]) and bool(mask[1].all())


def test_padding_does_not_change_valid_states(tiny_vlm):
    s, w = _views(2)
    texts = ["open the drawer", "push the puck to the goal on the table"]
    q_pair, mask = tiny_vlm(s, w, texts)
    q_alone, _ = tiny_vlm(s[:1], w[:1], texts[:1])
    n = q_alone.shape[1]
    torch.testing.assert_close(q_pair[0, :n], q_alone[0], atol=1e-5, rtol=1e-5)
    assert not mask[0, n:].any()


def test_bad_inputs_raise(tiny_vlm):
    s, w = _views(1)
    with pytest.raises(ValueError, match="uint8"):
        tiny_vlm(s.float(), w, ["x"])
    with pytest.raises(ValueError, match="uint8"):
        tiny_vlm(s[..., :32, :32], w, ["x"])
    with pytest.raises(ValueError, match="list of 1 instructions"):
        tiny_vlm(s, w, ["a", "b"])
    with pytest.raises(ValueError, match="select_layer"):
        tiny_vlm(s, w, ["x"], select_layer=3)
    with pytest.raises(ValueError, match="select_layer must be in 0..6"):
        VLMConfig(select_layer=7)
    with pytest.raises(ValueError, match="not a multiple"):
        VLMConfig(patch_size=7)
    with pytest.raises(ValueError, match="unknown VLMConfig preset"):
        VLMConfig.preset("huge")


# -- select_layer semantics -----------------------------------------------------------------------


def test_select_layer_is_output_of_layer_k(tiny_vlm):
    """text_states at k equals transformers' hidden_states[k] (output of layer k), and layers differ."""
    texts = ["open the drawer", "close the window"]
    tok = tiny_vlm.tokenizer(texts, padding=True, return_tensors="pt")
    ref = tiny_vlm.lm(**tok, output_hidden_states=True).hidden_states  # (embeddings, layer 1, layer 2)
    m = tok["attention_mask"].bool()
    for k in (0, 1, 2):
        h, mask = tiny_vlm.text_states(texts, select_layer=k)
        torch.testing.assert_close(h[m], ref[k][m], atol=1e-5, rtol=1e-5)
    h1, _ = tiny_vlm.text_states(texts, select_layer=1)
    assert not torch.allclose(h1[m], ref[2][m])
    cut = VLM(VLMConfig.preset("tiny", select_layer=1))
    assert len(cut.lm.encoder.layer) == 1  # layers above k are dropped


def test_minilm_cut_matches_pretrained_hidden_states():
    """The default LM: frozen MiniLM cut at 3 gives the pretrained model's layer-3 states."""
    from trivla_min.core.text import load_minilm

    vlm = VLM(VLMConfig.preset("cpu"))
    assert len(vlm.lm.encoder.layer) == 3 and not any(p.requires_grad for p in vlm.lm.parameters())
    texts = ["open the drawer by sliding it toward the robot"]
    tok = vlm.tokenizer(texts, return_tensors="pt")
    ref = load_minilm()(**tok, output_hidden_states=True).hidden_states
    h, _ = vlm.text_states(texts)
    torch.testing.assert_close(h, ref[3], atol=1e-5, rtol=1e-5)
    s, w = _views(1)
    q, _ = vlm(s, w, texts)
    assert q.shape == (1, 1 + 2 * 17 + tok["input_ids"].shape[1] - 2 + 1, 384)


# -- frozen weights under a policy step -----------------------------------------------------------


def test_frozen_vlm_bit_identical_after_policy_step(tiny_vlm):
    vlm = VLM(VLMConfig.preset("tiny")).freeze(vision=True)
    before = {k: v.clone() for k, v in vlm.state_dict().items()}
    head = torch.nn.Linear(32, 4)
    head_before = head.weight.clone()
    opt = torch.optim.AdamW([p for p in vlm.parameters() if p.requires_grad] + list(head.parameters()),
                            lr=1e-2, weight_decay=0.1)  # fmt: skip
    vlm.train()
    s, w = _views(2)
    q, mask = vlm(s, w, ["open the drawer", "close the drawer"])
    loss = head(pool(q, mask)).pow(2).mean()
    loss.backward()
    opt.step()
    assert not torch.equal(head.weight, head_before)
    for k, v in vlm.state_dict().items():
        assert torch.equal(v, before[k]), f"frozen tensor {k} changed"
    assert not vlm.lm.training  # a frozen LM stays in eval mode (no dropout)


# -- state encoder --------------------------------------------------------------------------------


def test_checkpoint_keeps_a_fine_tuned_pretrained_lm():
    """A frozen MiniLM is reloaded from its package, so a checkpoint leaves it out; a MiniLM that
    was trained (freeze_lm=False) is part of the model and must be saved and restored."""
    torch.manual_seed(0)
    small = dict(vit_width=32, vit_layers=1, vit_heads=2, select_layer=1)  # MiniLM (cpu preset), small tower
    frozen = VLM(VLMConfig.preset("cpu", **small))
    assert not any(k.startswith("lm.") for k in frozen.trainable_state_dict())
    assert any(k.startswith("lm.") for k in VLM(VLMConfig.preset("tiny")).trainable_state_dict())  # random LM: kept
    tuned = VLM(VLMConfig.preset("cpu", freeze_lm=False, **small))
    with torch.no_grad():
        tuned.lm.encoder.layer[0].attention.self.query.weight.add_(0.5)  # as if fine-tuned
    sd = tuned.trainable_state_dict()
    assert any(k.startswith("lm.") for k in sd)
    fresh = VLM(VLMConfig.preset("cpu", freeze_lm=False, **small))
    fresh.load_trainable_state_dict(sd)
    for k, v in tuned.state_dict().items():
        assert torch.equal(fresh.state_dict()[k], v), k
    with pytest.raises(ValueError, match="missing"):  # the LM's weights are required when it was trained
        VLM(VLMConfig.preset("cpu", freeze_lm=False, **small)).load_trainable_state_dict(frozen.trainable_state_dict())


def test_state_encoder_by_embodiment():
    enc = StateEncoder(width=32, embodiments={"sawyer": 4, "panda": 9})
    assert enc(torch.randn(3, 4), "sawyer").shape == (3, 1, 32)
    assert enc(torch.randn(3, 9), "panda").shape == (3, 1, 32)
    assert StateEncoder(width=8).state_dims == {"sawyer": 4}
    with pytest.raises(KeyError, match="unknown embodiment"):
        enc(torch.randn(3, 4), "ur5")
    with pytest.raises(ValueError, match=r"\(B, 4\)"):
        enc(torch.randn(3, 5), "sawyer")


# -- captions ------------------------------------------------------------------------------------


def test_captions_from_privileged_state():
    p = np.zeros(39, np.float32)
    p[0:3] = [0.0, 0.6, 0.1]  # hand
    p[3] = 1.0  # gripper open
    p[4:7] = [0.1, 0.6, 0.1]  # puck: x > 0.05 -> right, y < 0.65 -> front; 10 cm from the hand -> near
    f = C.facts("push", p, 0.9)
    assert (f["where"], f["gripper"], f["hand"], f["phase"]) == ("front right", "open", "near", "nearly done")
    cap = C.caption("push", p, 0.9)
    assert cap.startswith("push the puck to the goal") and cap in C.all_captions("push")
    assert len(set(C.all_captions("push"))) == 162
    assert C.facts("reach", p, 0.0)["where"] == "front center"  # reach captions the goal (all zeros here)
    assert len(C.variants(f, "gripper")) == 2 and cap in C.variants(f, "gripper")
    with pytest.raises(ValueError, match="39"):
        C.facts("push", np.zeros(10), 0.5)


# -- the Idefics3 / SmolVLM adapter ---------------------------------------------------------------


def test_idefics3_adapter_tiny_config():
    from trivla_min.system2.vlm_hf import tiny_random

    full = tiny_random(select_layer=3)  # all 3 decoder layers kept
    s, w = _views(2, size=32)
    texts = ["open the drawer", "go"]
    q, mask = full(s, w, texts)
    lay = full.layout(texts)
    assert full.tokens_per_view == 4 and lay.length == 1 + 2 * (4 + 2) + len("open the drawer")
    assert q.shape == (2, lay.length, 64) and mask.shape == (2, lay.length)
    assert lay.kinds(1)[-1] == "pad" and lay.kinds(0)[2:6] == ["image:static"] * 4
    # layer k's output is read before the final RMSNorm: hidden_states[-1] is normed, ours is not
    ids_mask = mask.long()
    ref = full.model.text_model.norm(q)
    assert not torch.allclose(q, ref)
    cut = tiny_random(select_layer=2)  # same seed -> same weights, decoder cut at 2
    q2, _ = cut(s, w, texts)
    assert len(cut.model.text_model.layers) == 2
    assert not torch.allclose(q2, q)
    # the cut model's layer-2 output equals layer 3's input in the full model (hidden_states[2])
    captured = []
    h = full.model.text_model.layers[2].register_forward_pre_hook(lambda m, a, kw: captured.append(a[0] if a else
                                                                    kw["hidden_states"]), with_kwargs=True)  # fmt: skip
    full(s, w, texts)
    h.remove()
    m = ids_mask.bool()
    torch.testing.assert_close(q2[m], captured[0][m], atol=1e-5, rtol=1e-5)
    # larger input images are resized to the tower's 32 px
    s64, w64 = _views(1, size=64)
    assert full(s64, w64, ["x"])[0].shape[1] == 1 + 12 + 1


# -- pretraining, checkpoints, train-or-load ------------------------------------------------------


@pytest.fixture(scope="module")
def vlm_data(request, tmp_path_factory):
    try:
        return request.getfixturevalue("tiny_dataset")  # tests/conftest.py's shared dataset
    except pytest.FixtureLookupError:
        from data_tools import make_demos

        out = tmp_path_factory.mktemp("vlm_demos") / "demos"
        make_demos.main(["--tasks", "reach", "--episodes-per-task", "2", "--out", str(out), "--workers", "1",
                         "--max-steps", "80"])  # fmt: skip
        return out


def test_pretraining_tiny_and_train_or_load(vlm_data, tmp_path):
    from trivla_min.core.utils import read_json, read_jsonl
    from trivla_min.system2 import train as vlm_train

    out = tmp_path / "run"
    rc = vlm_train.main(["--data", str(vlm_data), "--preset", "tiny", "--out", str(out)])
    assert rc == 0 and (out / "model.json").is_file() and not (out / "partial.json").exists()
    m = read_json(out / "retrieval.json")
    assert 0 <= m["top1"] <= 1 and m["candidates"] > 1 and {"fact_task", "fact_gripper", "fact_where"} <= set(m)
    rows = read_jsonl(out / "metrics.jsonl")
    assert rows[-1]["split"] == "heldout" and np.isfinite([r["loss"] for r in rows if "loss" in r]).all()
    vlm, extra = vlm_train.train_or_load_vlm(vlm_data, "tiny", out)  # loads, does not retrain
    assert extra["heldout"]["top1"] == m["top1"]
    trained, _, _ = vlm_train.load_vlm(out)
    torch.testing.assert_close(vlm.vit.pos, trained.vit.pos)
    s, w = _views(1)
    assert vlm(s, w, ["reach the goal"])[0].shape[-1] == 32


# -- probes and the paraphrase test ---------------------------------------------------------------


def test_ridge_probes_recover_linear_structure():
    from trivla_min.system2.probes import probe

    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 16))
    y = x @ rng.normal(size=(16, 3))
    groups = np.repeat(np.arange(20), 20)
    r = probe(x[:300], y[:300], x[300:], y[300:], groups[:300], classify=False)
    assert r["metric"] == "r2" and r["score"] > 0.99
    labels = (x @ rng.normal(size=(16, 4))).argmax(1)  # 4 classes with linear boundaries; chance 0.25
    r = probe(x[:300], labels[:300], x[300:], labels[300:], groups[:300], classify=True)
    assert r["score"] > 0.75
    noise = rng.normal(size=(400, 16))
    assert probe(noise[:300], y[:300, 0], noise[300:], y[300:, 0], groups[:300], classify=False)["score"] < 0.2


def test_paraphrase_test_structure(tiny_vlm):
    from trivla_min.system2.probes import paraphrase_test

    s, w = _views(1)
    res = paraphrase_test(tiny_vlm, ["reach", "drawer-open", "door-open"], s, w)
    assert [r["layer"] for r in res["layers"]] == [0, 1, 2]
    for r in res["layers"]:
        assert 0 <= r["pass_fraction"] <= 1 and len(r["failed"]) == round(3 * (1 - r["pass_fraction"]))
        assert 0 <= r["nearest_train_accuracy"] <= 1
    ref = paraphrase_test(tiny_vlm, ["reach", "drawer-open"], s, w, positions="text_only")
    assert len(ref["layers"]) == 3
    with pytest.raises(ValueError, match="positions"):
        paraphrase_test(tiny_vlm, ["reach"], s, w, positions="images")


def test_scratch_lm_is_trained_with_the_tower(vlm_data, tmp_path):
    from trivla_min.system2 import train as vlm_train

    cfg = vlm_train.VLMTrainConfig.preset("tiny", steps=2, eval_every=5, save_every=5).resolve(
        lm="scratch", freeze_lm=False
    )
    torch.manual_seed(0)
    before = VLM(cfg.vlm_config()).lm.encoder.layer[0].output.dense.weight.clone()  # same seed -> same init
    vlm, _, m = vlm_train.train(vlm_data, cfg, tmp_path / "scratch")
    assert vlm.lm.encoder.layer[0].output.dense.weight.requires_grad
    assert not torch.equal(vlm.lm.encoder.layer[0].output.dense.weight, before)
    assert 0 <= m["top1"] <= 1
    loaded, _, _ = vlm_train.load_vlm(tmp_path / "scratch")  # a scratch LM is saved with the checkpoint
    torch.testing.assert_close(
        loaded.lm.encoder.layer[0].output.dense.weight, vlm.lm.encoder.layer[0].output.dense.weight
    )
