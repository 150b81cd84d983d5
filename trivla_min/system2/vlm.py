"""System 2, Episodic Multimodal Perception: a small Eagle-2-style VLM whose layer-k states are Q_vl.

The recipe (Eagle-2 / GR00T N1, SmolVLM and Idefics3 share it), per view v in (static, wrist)::

    s_t^v  uint8 (B, 3, H, W) -> x = s / 127.5 - 1                         # [-1, 1]
    P^v    = ViT(x)                         (B, (H/p)^2, C)                 # SigLIP-style patch tokens
    S^v    = pixel_shuffle(P^v, r)          (B, (H/p)^2 / r^2, C r^2)        # 2x2 patches -> 1 token
    I^v    = W2 GELU(W1 LN(S^v))            (B, n_img, D)                    # connector into the LM width

    sequence e = [CLS, <img:static>, I^static, <img:wrist>, I^wrist, E_word(l), SEP]   (B, N, D)
    h_0    = LM.embeddings(inputs_embeds=e)            # + position and type embeddings, LayerNorm
    h_j    = LM.layer_j(h_{j-1}),  j = 1 .. k
    Q_vl   = h_k                                       (B, N, D),  k = select_layer

``select_layer = k`` returns the hidden states *output by transformer layer k* (1-based) of the
language model; k = 0 is the embedding output. Nothing is applied after layer k: BERT (MiniLM) is
post-LN, so it has no final norm anyway, and the Idefics3 adapter (:mod:`trivla_min.system2.vlm_hf`) takes
layer k's output before SmolLM2's final RMSNorm. The LM is *cut*: layers above k are dropped, so a
middle layer is also cheaper. Text tokens enter through the LM's own word embeddings (frozen); image
tokens enter as input embeddings from the connector, like ``inputs_embeds`` in transformers. The
view markers ``<img:v>`` are new trainable embeddings (Eagle-2 likewise adds image tags to its
vocabulary). MiniLM is bidirectional: image tokens see the instruction and vice versa, unlike
SmolLM2, which is causal (docs/SYSTEM2.md).

    vlm = VLM(VLMConfig.preset("cpu"))
    q_vl, mask = vlm(static, wrist, ["open the drawer"] * B)   # (B, N, 384), (B, N) bool
    vlm.layout(["open the drawer"])                             # which positions are which
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import nn

from trivla_min.core.config import Presets, check_positive
from trivla_min.core.images import to_unit_range
from trivla_min.core.text import load_minilm, load_tokenizer

LM_KINDS = ("minilm", "tiny", "scratch")


# ---------------------------------------------------------------------------------------------
# Config
# ---------------------------------------------------------------------------------------------


@dataclass
class VLMConfig(Presets):
    """System 2's sizes. Paper values (Eagle-2 in GR00T N1) in brackets."""

    image_size: int = 64  # H = W of each view [224]; the demos are 64 px
    patch_size: int = 8  # ViT patch p [SigLIP-2: 14]; 64/8 = 8x8 patches
    vit_width: int = 128  # C, ViT width [1152, SigLIP so400m]
    vit_layers: int = 4  # [27]
    vit_heads: int = 4  # [16]
    vit_mlp_ratio: float = 4.0  # MLP hidden = ratio * C [4304 / 1152 = 3.7]
    shuffle: int = 2  # pixel-shuffle factor r: r x r patches -> 1 token [2 in Eagle-2 / GR00T]
    lm: str = "minilm"  # "minilm" (pretrained, frozen), "tiny" (random, tests), "scratch" (random, trained)
    lm_width: int = 384  # D; MiniLM is fixed at 384 [SmolLM2-1.7B: 2048]
    lm_layers: int = 6  # layers of the LM before the cut; MiniLM has 6 [24]
    lm_heads: int = 12  # MiniLM: 12 heads of 32 [32]
    select_layer: int = 3  # k: Q_vl = output of LM layer k (1-based), LM cut above it [12 of 24]
    freeze_lm: bool = True  # GR00T freezes the LM; a "scratch" LM must be trained, so it is False there
    max_text_tokens: int = 24  # instruction word pieces kept (the longest instruction has 15)
    views: tuple = ("static", "wrist")  # view names, in sequence order

    PRESETS: ClassVar[dict] = {
        # tests: 64 px, patch 16 -> 4x4 patches -> 4 tokens per view, a random 2-layer BERT of width 32
        "tiny": dict(image_size=64, patch_size=16, vit_width=32, vit_layers=1, vit_heads=2, lm="tiny",
                     lm_width=32, lm_layers=2, lm_heads=2, select_layer=1),
        # chapters: 64 px, patch 8 -> 64 patches -> 16 tokens per view, frozen MiniLM cut at 3 of 6.
        # 16 rather than the paper's 64 tokens: measured latency (docs/SYSTEM2.md)
        "cpu": dict(),
        # the paper's 64 tokens per view at 64 px (patch 4 -> 16x16 patches -> 64 tokens)
        "cpu64": dict(patch_size=4),
        # sized for the full system's 28 ms chunk budget (docs/SYSTEM2.md, "The fast preset"):
        # a 2-layer ViT of width 96 and MiniLM cut at layer 2 of 6 (the cpu preset's layer 3
        # costs ~4 ms more per chunk); pretrained on the 47-task corpus (trivla-min pretrain)
        "fast": dict(vit_width=96, vit_layers=2, select_layer=2),
        # Eagle-2's vision side: SigLIP so400m at 224 px, patch 14 -> 64 tokens; MiniLM as the LM
        # (the full-size LM path is the SmolVLM/Idefics3 adapter in trivla_min.system2.vlm_hf)
        "paper": dict(image_size=224, patch_size=14, vit_width=1152, vit_layers=27, vit_heads=16,
                      vit_mlp_ratio=4304 / 1152),
    }  # fmt: skip

    def __post_init__(self):
        check_positive(self, "image_size", "patch_size", "vit_width", "vit_layers", "vit_heads", "shuffle", "lm_width")
        if self.image_size % self.patch_size:
            raise ValueError(f"image_size {self.image_size} is not a multiple of patch_size {self.patch_size}")
        grid = self.image_size // self.patch_size
        if grid % self.shuffle:
            raise ValueError(
                f"the {grid}x{grid} patch grid is not divisible by the pixel-shuffle factor {self.shuffle}"
            )
        if self.vit_width % self.vit_heads:
            raise ValueError(f"vit_width {self.vit_width} is not divisible by vit_heads {self.vit_heads}")
        if self.lm not in LM_KINDS:
            raise ValueError(f"VLMConfig.lm must be one of {LM_KINDS}, got {self.lm!r}")
        if self.lm == "minilm" and (self.lm_width, self.lm_layers, self.lm_heads) != (384, 6, 12):
            raise ValueError(
                f"MiniLM is width 384, 6 layers, 12 heads; got lm_width={self.lm_width}, "
                f"lm_layers={self.lm_layers}, lm_heads={self.lm_heads}"
            )
        if self.lm_width % self.lm_heads:
            raise ValueError(f"lm_width {self.lm_width} is not divisible by lm_heads {self.lm_heads}")
        if not 0 <= self.select_layer <= self.lm_layers:
            raise ValueError(f"select_layer must be in 0..{self.lm_layers} (lm_layers), got {self.select_layer}")
        if self.lm == "scratch" and self.freeze_lm:
            raise ValueError("a 'scratch' LM is randomly initialised and must be trained: set freeze_lm=False")
        if len(self.views) < 1 or len(set(self.views)) != len(self.views):
            raise ValueError(f"views must be distinct names, got {self.views!r}")
        self.views = tuple(self.views)

    @property
    def tokens_per_view(self) -> int:
        """(H / p)^2 / r^2: 64 for 224 px, patch 14, r = 2 (the paper); 16 for the cpu preset."""
        return (self.image_size // self.patch_size) ** 2 // self.shuffle**2

    @property
    def num_image_tokens(self) -> int:
        """Image tokens plus one marker per view."""
        return len(self.views) * (self.tokens_per_view + 1)


# ---------------------------------------------------------------------------------------------
# Vision tower, pixel shuffle, connector
# ---------------------------------------------------------------------------------------------


def pixel_shuffle(x: torch.Tensor, r: int) -> torch.Tensor:
    """(B, h*w, C) patch tokens on an h x w grid -> (B, h*w / r^2, r^2 C).

    Each output token concatenates the channels of one r x r block of neighbouring patches, in
    row-major order inside the block: token (i, j) = [P(ri, rj), P(ri, rj+1), ..., P(ri+r-1, rj+r-1)].
    """
    b, n, c = x.shape
    h = math.isqrt(int(n))  # int(): in a traced graph the sizes are tensors
    if h * h != n or h % r:
        raise ValueError(f"pixel_shuffle needs a square grid divisible by {r}, got {n} tokens")
    x = x.reshape(b, h // r, r, h // r, r, c)  # (B, h/r, r, w/r, r, C)
    x = x.permute(0, 1, 3, 2, 4, 5)  # (B, h/r, w/r, r, r, C)
    return x.reshape(b, (h // r) ** 2, r * r * c)


def pixel_unshuffle(x: torch.Tensor, r: int) -> torch.Tensor:
    """Inverse of :func:`pixel_shuffle`: (B, n, r^2 C) -> (B, n r^2, C)."""
    b, n, rrc = x.shape
    g = math.isqrt(int(n))
    if g * g != n or rrc % (r * r):
        raise ValueError(f"pixel_unshuffle needs a square grid and channels divisible by {r * r}, got {tuple(x.shape)}")
    c = rrc // (r * r)
    x = x.reshape(b, g, g, r, r, c).permute(0, 1, 3, 2, 4, 5)  # (B, g, r, g, r, C)
    return x.reshape(b, (g * r) ** 2, c)


class ViT(nn.Module):
    """SigLIP-style encoder: P = LN(Blocks(Conv_p(x) + pos)), (B, 3, H, W) in [-1, 1] -> (B, (H/p)^2, C).

    No CLS token (SigLIP pools with an attention head that a VLM discards); pre-LN blocks.
    """

    def __init__(self, cfg: VLMConfig):
        super().__init__()
        c, grid = cfg.vit_width, cfg.image_size // cfg.patch_size
        self.patch = nn.Conv2d(3, c, kernel_size=cfg.patch_size, stride=cfg.patch_size)
        self.pos = nn.Parameter(torch.randn(1, grid * grid, c) * 0.02)
        layer = nn.TransformerEncoderLayer(
            c, cfg.vit_heads, int(cfg.vit_mlp_ratio * c), dropout=0.0, activation="gelu",
            batch_first=True, norm_first=True,
        )  # fmt: skip
        self.blocks = nn.TransformerEncoder(layer, cfg.vit_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(c)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        p = self.patch(x).flatten(2).transpose(1, 2)  # (B, (H/p)^2, C)
        return self.norm(self.blocks(p + self.pos))


class Connector(nn.Sequential):
    """Eagle-2's MLP projector: LayerNorm(r^2 C) -> Linear(r^2 C, D) -> GELU -> Linear(D, D)."""

    def __init__(self, in_dim: int, width: int):
        super().__init__(nn.LayerNorm(in_dim), nn.Linear(in_dim, width), nn.GELU(), nn.Linear(width, width))


# ---------------------------------------------------------------------------------------------
# The language model, cut at select_layer
# ---------------------------------------------------------------------------------------------


_MINILM = []  # the pretrained MiniLM, loaded once per process (5-15 s); each VLM gets a copy


def _pretrained_minilm():
    if not _MINILM:
        _MINILM.append(load_minilm())
    return _MINILM[0]


def build_lm(cfg: VLMConfig):
    """A ``transformers.BertModel`` with only its first ``select_layer`` layers and no pooler."""
    if cfg.lm == "minilm":
        model = copy.deepcopy(_pretrained_minilm())
    else:
        from transformers import BertConfig, BertModel

        bc = BertConfig(
            vocab_size=load_tokenizer().vocab_size, hidden_size=cfg.lm_width, num_hidden_layers=cfg.lm_layers,
            num_attention_heads=cfg.lm_heads, intermediate_size=4 * cfg.lm_width, max_position_embeddings=512,
            hidden_dropout_prob=0.0, attention_probs_dropout_prob=0.0,
        )  # fmt: skip
        model = BertModel(bc, add_pooling_layer=False)
    model.encoder.layer = model.encoder.layer[: cfg.select_layer]  # the cut: layers above k are gone
    model.pooler = None
    return model


@dataclass
class TokenLayout:
    """Which sequence positions hold what. ``segments``: name -> (start, stop), stop exclusive."""

    segments: dict  # e.g. {"cls": (0, 1), "marker:static": (1, 2), "image:static": (2, 18), ...}
    text_lengths: list  # instruction word pieces per sample (text segment = start .. start + len)
    length: int  # N, padded sequence length
    end_token: str | None = "sep"  # the token after the text (BERT's [SEP]); None when there is none

    def image_slice(self, view: str) -> slice:
        return slice(*self.segments[f"image:{view}"])

    def text_slice(self, sample: int = 0) -> slice:
        start = self.segments["text"][0]
        return slice(start, start + self.text_lengths[sample])

    def kinds(self, sample: int = 0) -> list[str]:
        """One label per position of ``sample``: 'cls', 'marker:static', 'image:wrist', 'text', 'sep', 'pad'."""
        out = ["pad"] * self.length
        for name, (a, b) in self.segments.items():
            if name != "text":
                out[a:b] = [name] * (b - a)
        t = self.text_slice(sample)
        out[t] = ["text"] * (t.stop - t.start)
        if self.end_token is not None:
            out[t.stop] = self.end_token
        return out


class VLM(nn.Module):
    """System 2: views + instruction -> Q_vl (B, N, D) at LM layer ``select_layer``; see the module docstring."""

    def __init__(self, cfg: VLMConfig | None = None):
        super().__init__()

        self.cfg = cfg = cfg or VLMConfig()
        self.tokenizer = load_tokenizer()
        self.vit = ViT(cfg)
        self.connector = Connector(cfg.vit_width * cfg.shuffle**2, cfg.lm_width)
        self.markers = nn.Parameter(torch.randn(len(cfg.views), cfg.lm_width) * 0.02)  # <img:view> tokens
        self.lm = build_lm(cfg)
        if cfg.freeze_lm:
            for p in self.lm.parameters():
                p.requires_grad_(False)
        self._tok_cache: dict[str, list[int]] = {}  # instruction -> word-piece ids (tokenise once per string)

    # -- training mode: a frozen LM stays in eval mode (dropout off) --------------------------------
    def train(self, mode: bool = True):
        super().train(mode)
        if self.cfg.freeze_lm:
            self.lm.eval()
        return self

    def freeze(self, vision: bool = True) -> VLM:
        """Freeze for policy training: the LM always, the vision tower + connector + markers if ``vision``."""
        for p in self.lm.parameters():
            p.requires_grad_(False)
        if vision:
            for m in (self.vit, self.connector):
                for p in m.parameters():
                    p.requires_grad_(False)
            self.markers.requires_grad_(False)
        return self

    # -- sequence building --------------------------------------------------------------------------
    def text_ids(self, text: str) -> list[int]:
        if not isinstance(text, str):
            raise TypeError(f"instructions must be strings, got {type(text).__name__}")
        if text not in self._tok_cache:
            ids = self.tokenizer(text, add_special_tokens=False)["input_ids"][: self.cfg.max_text_tokens]
            self._tok_cache[text] = ids
        return self._tok_cache[text]

    def layout(self, instructions: list[str]) -> TokenLayout:
        """[CLS] (<img:v> I^v)_v text [SEP] pad..., with the position ranges of each part."""
        seg, pos = {"cls": (0, 1)}, 1
        for v in self.cfg.views:
            seg[f"marker:{v}"] = (pos, pos + 1)
            seg[f"image:{v}"] = (pos + 1, pos + 1 + self.cfg.tokens_per_view)
            pos += 1 + self.cfg.tokens_per_view
        lengths = [len(self.text_ids(t)) for t in instructions]
        longest = max(lengths, default=0)
        seg["text"] = (pos, pos + longest)
        return TokenLayout(segments=seg, text_lengths=lengths, length=pos + longest + 1)

    def encode_images(self, *views: torch.Tensor) -> torch.Tensor:
        """uint8 views, each (B, 3, H, W) -> connector tokens (B, V, n_img, D)."""
        cfg = self.cfg
        if len(views) != len(cfg.views):
            raise ValueError(f"expected {len(cfg.views)} views {cfg.views}, got {len(views)}")
        for name, v in zip(cfg.views, views):
            if v.dtype != torch.uint8 or v.ndim != 4 or tuple(v.shape[1:]) != (3, cfg.image_size, cfg.image_size):
                raise ValueError(
                    f"view {name!r} must be uint8 (B, 3, {cfg.image_size}, {cfg.image_size}), "
                    f"got {v.dtype} {tuple(v.shape)}"
                )
        b = views[0].shape[0]
        x = to_unit_range(torch.cat(views, 0))  # (V B, 3, H, W) in [-1, 1]
        x = x.to(self.vit.patch.weight.dtype)  # bf16 after vlm.to(torch.bfloat16) (faster inference, measured)
        tokens = self.connector(pixel_shuffle(self.vit(x), cfg.shuffle))  # (V B, n_img, D)
        return tokens.reshape(len(views), b, -1, cfg.lm_width).transpose(0, 1)  # (B, V, n_img, D)

    def embed(self, image_tokens: torch.Tensor, instructions: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, V, n_img, D) image tokens + B instructions -> input embeddings e (B, N, D), mask (B, N) bool."""
        b = image_tokens.shape[0]
        if isinstance(instructions, str) or len(instructions) != b:
            raise ValueError(f"expected a list of {b} instructions, got {instructions!r:.80}")
        lay = self.layout(instructions)
        word = self.lm.embeddings.word_embeddings
        dev = image_tokens.device
        tok = self.tokenizer
        ids = torch.full((b, lay.length), tok.pad_token_id, dtype=torch.long, device=dev)
        ids[:, 0] = tok.cls_token_id
        t0 = lay.segments["text"][0]
        for i, text in enumerate(instructions):
            t = self.text_ids(text)
            ids[i, t0 : t0 + len(t)] = torch.tensor(t, dtype=torch.long)
            ids[i, t0 + len(t)] = tok.sep_token_id
        mask = torch.arange(lay.length, device=dev)[None] <= (t0 + torch.tensor(lay.text_lengths, device=dev))[:, None]
        e = word(ids)  # (B, N, D): text, CLS, SEP, pad from the LM's own (frozen) word embeddings
        parts = [e[:, :1]]
        for j in range(len(self.cfg.views)):
            parts += [self.markers[j].to(e.dtype).expand(b, 1, -1), image_tokens[:, j].to(e.dtype)]
        parts.append(e[:, t0:])
        return torch.cat(parts, 1), mask

    # -- the LM ------------------------------------------------------------------------------------
    def run_lm(self, e: torch.Tensor, mask: torch.Tensor, select_layer: int | None = None, all_layers: bool = False):
        """h_0 = embeddings(e); h_j = layer_j(h_{j-1}); returns h_k (B, N, D), or [h_0, ..., h_k]."""
        k = self.cfg.select_layer if select_layer is None else select_layer
        if not 0 <= k <= len(self.lm.encoder.layer):
            raise ValueError(
                f"select_layer {k} out of range: this VLM keeps layers 0..{len(self.lm.encoder.layer)} "
                f"(build it with a larger VLMConfig.select_layer to read deeper layers)"
            )
        attn = self.additive_mask(mask, e.dtype)
        h = self.lm.embeddings(inputs_embeds=e)
        hs = [h]
        for layer in self.lm.encoder.layer[:k]:
            out = layer(h, attention_mask=attn)
            h = out[0] if isinstance(out, tuple) else out
            hs.append(h)
        return hs if all_layers else h

    @staticmethod
    def additive_mask(mask: torch.Tensor, dtype: torch.dtype) -> torch.Tensor | None:
        """(B, N) bool -> the LM's additive mask (B, 1, 1, N): 0 keep, -inf-ish drop; None when all
        positions are kept (a batch of one instruction), so the attention runs unmasked."""
        if bool(mask.all()):
            return None
        attn = torch.zeros(mask.shape, dtype=dtype, device=mask.device)
        return attn.masked_fill(~mask, torch.finfo(dtype).min)[:, None, None, :]

    def forward(
        self, static: torch.Tensor, wrist: torch.Tensor, instructions: list[str], select_layer: int | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """uint8 (B, 3, H, W) x 2 + B instructions -> Q_vl (B, N, D) float32, mask (B, N) bool."""
        e, mask = self.embed(self.encode_images(static, wrist), instructions)
        return self.run_lm(e, mask, select_layer).float(), mask

    def all_layers(self, static, wrist, instructions) -> tuple[list[torch.Tensor], torch.Tensor]:
        """[h_0, h_1, ..., h_k] (each (B, N, D)) for every kept layer, and the mask; for probes."""
        e, mask = self.embed(self.encode_images(static, wrist), instructions)
        hs = self.run_lm(e, mask, all_layers=True)
        return [h.float() for h in hs], mask

    def text_states(self, texts: list[str], select_layer: int | None = None, max_length: int = 64):
        """Text-only sequences [CLS] text [SEP] -> (h_k (B, L, D), mask (B, L)); caption embeddings use these."""
        tok = self.tokenizer(list(texts), padding=True, truncation=True, max_length=max_length, return_tensors="pt")
        dev = self.markers.device
        e = self.lm.embeddings.word_embeddings(tok["input_ids"].to(dev))
        mask = tok["attention_mask"].bool().to(dev)
        return self.run_lm(e, mask, select_layer).float(), mask

    def trainable_state_dict(self) -> dict:
        """Weights a checkpoint must hold: everything except a frozen pretrained LM (reloaded from its
        package); a pretrained LM that was fine-tuned (``freeze_lm=False``) is kept."""
        sd = self.state_dict()
        if self._lm_from_package():
            sd = {k: v for k, v in sd.items() if not k.startswith("lm.")}
        return sd

    def _lm_from_package(self) -> bool:
        """True when the LM's weights are the package's, unchanged: pretrained and frozen."""
        return self.cfg.lm == "minilm" and self.cfg.freeze_lm

    def load_trainable_state_dict(self, sd: dict) -> None:
        missing, unexpected = self.load_state_dict(sd, strict=False)
        missing = [k for k in missing if not (self._lm_from_package() and k.startswith("lm."))]
        if missing or unexpected:
            raise ValueError(f"VLM checkpoint does not match the model: missing {missing}, unexpected {unexpected}")


def pool(q: torch.Tensor, mask: torch.Tensor, positions: slice | None = None) -> torch.Tensor:
    """Masked mean over positions: (B, N, D) -> (B, D); ``positions`` restricts to a slice (e.g. one view)."""
    m = mask.to(q.dtype)
    if positions is not None:
        keep = torch.zeros_like(m)
        keep[:, positions] = 1
        m = m * keep
    return (q * m[..., None]).sum(1) / m.sum(1, keepdim=True).clamp_min(1.0)
