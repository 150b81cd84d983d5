"""The full-size path: System 2's API over transformers' Idefics3 / SmolVLM classes.

transformers has no Eagle-2 class; Idefics3 (and SmolVLM, which uses the same classes) is the
nearest native relative: a SigLIP vision tower, the same pixel shuffle (scale 2), an MLP connector
and a causal SmolLM2 / Llama language model. This adapter gives it :class:`trivla_min.system2.vlm.VLM`'s
interface::

    vlm = Idefics3VLM.from_pretrained("/path/to/SmolVLM-local-dir", select_layer=12)
    q_vl, mask = vlm(static, wrist, ["open the drawer"])      # uint8 (B, 3, H, W) x 2 -> (B, N, D)

Sequence per sample (Idefics3's image template, one image per view, no image splitting)::

    [BOS] (<fake_token_around_image> <image> x n_img <fake_token_around_image>)_view  instruction  [pad...]

``select_layer = k`` is the output of decoder layer k (1-based) *before* the final RMSNorm. In
transformers, ``hidden_states[i]`` is the output of layer i (``hidden_states[0]`` the embeddings) for
i < L, but ``hidden_states[L]`` (= ``[-1]``) has the final norm applied; the adapter therefore cuts the
decoder to k layers and reads layer k's output with a forward hook, never ``hidden_states[-1]``.
Unlike MiniLM, the LM is causal: image tokens never see the instruction that follows them.

Weights load from a local directory only (no model hub here); tests use :func:`tiny_random`.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from trivla_min.core.images import to_unit_range
from trivla_min.system2.vlm import TokenLayout


class ByteTokenizer:
    """A stand-in tokenizer for random tiny models: bytes 0..255, then pad, bos, image tags."""

    pad_token_id, bos_token_id, fake_token_id, image_token_id = 256, 257, 258, 259
    vocab_size = 260

    def encode(self, text: str) -> list[int]:
        return list(text.encode("utf-8"))


class _HFTokenizer:
    """Wraps a transformers tokenizer of a SmolVLM / Idefics3 checkpoint to the ByteTokenizer interface."""

    def __init__(self, tok, image_token_id: int):
        self.tok = tok
        self.image_token_id = image_token_id
        self.fake_token_id = tok.convert_tokens_to_ids("<fake_token_around_image>")
        self.bos_token_id = tok.bos_token_id if tok.bos_token_id is not None else tok.pad_token_id
        self.pad_token_id = tok.pad_token_id if tok.pad_token_id is not None else tok.eos_token_id

    def encode(self, text: str) -> list[int]:
        return self.tok(text, add_special_tokens=False)["input_ids"]


class Idefics3VLM(nn.Module):
    """System 2 over an ``Idefics3Model``; same call as :class:`trivla_min.system2.vlm.VLM`."""

    def __init__(self, model, tokenizer, select_layer: int, views: tuple = ("static", "wrist"), max_text_tokens=32):
        super().__init__()
        n_layers = len(model.text_model.layers)
        if not 1 <= select_layer <= n_layers:
            raise ValueError(f"select_layer must be in 1..{n_layers} (decoder layers), got {select_layer}")
        self.model = model
        self.tokenizer = tokenizer
        self.select_layer = select_layer
        self.views = tuple(views)
        self.max_text_tokens = max_text_tokens
        self.image_size = model.config.vision_config.image_size
        self.tokens_per_view = model.image_seq_len
        self.width = model.config.text_config.hidden_size
        model.text_model.layers = model.text_model.layers[:select_layer]  # the cut
        self._captured: list[torch.Tensor] = []
        model.text_model.layers[-1].register_forward_hook(self._capture)
        self._tok_cache: dict[str, list[int]] = {}

    def _capture(self, module, args, output):
        self._captured.append(output[0] if isinstance(output, tuple) else output)

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, select_layer: int, dtype=torch.float32, **kw) -> Idefics3VLM:
        """Load an Idefics3 / SmolVLM checkpoint from a local directory (config.json, weights, tokenizer).
        model_type ``idefics3`` (SmolVLM) and ``smolvlm`` (SmolVLM2) have the same structure; each
        loads with its own class."""
        import json

        import transformers
        from transformers import AutoTokenizer

        path = Path(path)
        if not (path / "config.json").is_file():
            raise FileNotFoundError(f"no Idefics3/SmolVLM checkpoint in {path} (config.json missing)")
        kind = json.loads((path / "config.json").read_text()).get("model_type")
        classes = {"idefics3": "Idefics3ForConditionalGeneration", "smolvlm": "SmolVLMForConditionalGeneration"}
        if kind not in classes:
            raise ValueError(f"{path / 'config.json'}: model_type {kind!r} is not one of {sorted(classes)}")
        cls_full = getattr(transformers, classes[kind])
        full = cls_full.from_pretrained(str(path), local_files_only=True, dtype=dtype)
        tok = AutoTokenizer.from_pretrained(str(path), local_files_only=True)
        model = full.model.eval()
        return cls(model, _HFTokenizer(tok, model.config.image_token_id), select_layer, **kw)

    def layout(self, instructions: list[str]) -> TokenLayout:
        seg, pos = {"bos": (0, 1)}, 1
        for v in self.views:
            seg[f"marker:{v}"] = (pos, pos + 1)
            seg[f"image:{v}"] = (pos + 1, pos + 1 + self.tokens_per_view)
            seg[f"end:{v}"] = (pos + 1 + self.tokens_per_view, pos + 2 + self.tokens_per_view)
            pos += 2 + self.tokens_per_view
        lengths = [len(self._ids(t)) for t in instructions]
        seg["text"] = (pos, pos + max(lengths, default=0))
        return TokenLayout(segments=seg, text_lengths=lengths, length=pos + max(lengths, default=0), end_token=None)

    def _ids(self, text: str) -> list[int]:
        if text not in self._tok_cache:
            self._tok_cache[text] = self.tokenizer.encode(text)[: self.max_text_tokens]
        return self._tok_cache[text]

    def forward(self, static: torch.Tensor, wrist: torch.Tensor, instructions: list[str]):
        """uint8 (B, 3, H, W) x 2 + B instructions -> Q_vl (B, N, D) float32, mask (B, N) bool."""
        b = static.shape[0]
        if len(instructions) != b:
            raise ValueError(f"expected {b} instructions, got {len(instructions)}")
        for name, v in zip(self.views, (static, wrist)):
            if v.dtype != torch.uint8 or v.ndim != 4 or v.shape[1] != 3:
                raise ValueError(f"view {name!r} must be uint8 (B, 3, H, W), got {v.dtype} {tuple(v.shape)}")
        lay = self.layout(instructions)
        t = self.tokenizer
        dev = self.model.device  # token ids, mask and pixels are built here, then live on the model's device
        ids = torch.full((b, lay.length), t.pad_token_id, dtype=torch.long)
        ids[:, 0] = t.bos_token_id
        for v in self.views:
            ids[:, slice(*lay.segments[f"marker:{v}"])] = t.fake_token_id
            ids[:, lay.image_slice(v)] = t.image_token_id
            ids[:, slice(*lay.segments[f"end:{v}"])] = t.fake_token_id
        t0 = lay.segments["text"][0]
        for i, text in enumerate(instructions):
            ids[i, t0 : t0 + lay.text_lengths[i]] = torch.tensor(self._ids(text), dtype=torch.long)
        mask = torch.arange(lay.length)[None] < (t0 + torch.tensor(lay.text_lengths))[:, None]  # right padding
        ids, mask = ids.to(dev), mask.to(dev)
        x = to_unit_range(torch.stack((static, wrist), 1).to(dev))  # (B, V, 3, H, W); SigLIP: mean = std = 0.5
        if x.shape[-1] != self.image_size or x.shape[-2] != self.image_size:
            x = F.interpolate(x.flatten(0, 1), size=(self.image_size,) * 2, mode="bilinear", align_corners=False)
            x = x.view(b, len(self.views), 3, self.image_size, self.image_size)
        self._captured.clear()
        self.model(input_ids=ids, attention_mask=mask.long(), pixel_values=x.to(self.model.dtype), use_cache=False)
        q = self._captured.pop()
        return q.float(), mask


def tiny_random(select_layer: int = 2, seed: int = 0) -> Idefics3VLM:
    """A random Idefics3 (SigLIP 32 px, patch 8 -> 16 patches -> 4 tokens; Llama width 64, 3 layers)."""
    from transformers import Idefics3Config, Idefics3Model

    torch.manual_seed(seed)
    tok = ByteTokenizer()
    cfg = Idefics3Config(
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                           image_size=32, patch_size=8),
        text_config=dict(model_type="llama", hidden_size=64, intermediate_size=128, num_hidden_layers=3,
                         num_attention_heads=4, num_key_value_heads=2, vocab_size=tok.vocab_size,
                         max_position_embeddings=256, pad_token_id=tok.pad_token_id),
        scale_factor=2, image_token_id=tok.image_token_id, pad_token_id=tok.pad_token_id,
    )  # fmt: skip
    return Idefics3VLM(Idefics3Model(cfg).eval(), tok, select_layer)


def save_tiny_random(path: str | os.PathLike, seed: int = 0, model_type: str = "idefics3") -> Path:
    """Write a random tiny SmolVLM / Idefics3 checkpoint with a real (word-level) tokenizer to
    ``path``, in the layout of a Hugging Face model directory (config.json, model.safetensors,
    tokenizer.json ...), so that :meth:`Idefics3VLM.from_pretrained` and the command line load
    it exactly as they load real weights. Same sizes as :func:`tiny_random`. ``model_type``:
    ``idefics3`` (SmolVLM's classes) or ``smolvlm`` (SmolVLM2's)."""
    import transformers
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    path = Path(path)
    special = ["<pad>", "<s>", "<unk>", "<fake_token_around_image>", "<image>"]
    words = sorted(set(_TINY_WORDS.split()))
    vocab = {w: i for i, w in enumerate(special + words)}
    core = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    core.pre_tokenizer = pre_tokenizers.Whitespace()
    tok = PreTrainedTokenizerFast(tokenizer_object=core, pad_token="<pad>", bos_token="<s>", unk_token="<unk>",
                                  additional_special_tokens=["<fake_token_around_image>", "<image>"])  # fmt: skip
    torch.manual_seed(seed)
    prefix = {"idefics3": "Idefics3", "smolvlm": "SmolVLM"}[model_type]
    cfg = getattr(transformers, f"{prefix}Config")(
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                           image_size=32, patch_size=8),
        text_config=dict(model_type="llama", hidden_size=64, intermediate_size=128, num_hidden_layers=3,
                         num_attention_heads=4, num_key_value_heads=2, vocab_size=len(vocab),
                         max_position_embeddings=256, pad_token_id=vocab["<pad>"], bos_token_id=vocab["<s>"]),
        scale_factor=2, image_token_id=vocab["<image>"], pad_token_id=vocab["<pad>"],
    )  # fmt: skip
    getattr(transformers, f"{prefix}ForConditionalGeneration")(cfg).eval().save_pretrained(path)
    tok.save_pretrained(path)
    return path


# the words of MetaWorld's instructions and paraphrases are many; a tiny vocabulary covers the
# tests' and the MT10 canonical instructions, the rest maps to <unk> (a random model either way)
_TINY_WORDS = """reach the red goal press button down from top open close drawer window door push puck to
pick and place it on peg insert into hole put a move hand gripper slide left right towards away block"""
