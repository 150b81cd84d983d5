"""System 3, Episodic Dynamics Perception: a compact SVD-style latent video diffusion model.

TriVLA (after VPP) trains a video diffusion model V_theta to reconstruct a clip x_0 from a noised
sample, conditioned on the current frame s_0 and the instruction l (paper eq. 1)::

    x_t = sqrt(abar_t) x_0 + sqrt(1 - abar_t) eps,        eps ~ N(0, I)
    L_D = E_{x_0, eps, t} || V_theta(x_t, l_emb, s_0) - x_0 ||^2           (x0-prediction)

and then uses it with ONE forward pass at the highest noise level (x_{t'} = pure noise): the
outputs L_m of chosen up-sampling blocks m are interpolated to a common H_p x W_p and
concatenated on channels (paper eqs. 2-3)::

    L_m  = V_theta(x_{t'}, l_emb, s_0)_(m)          (B, T, C_m, H_m, W_m)
    F_p  = concat_m Interp(L_m)                      (B, T, sum_m C_m, H_p, W_p)

Parts, in the order of this file:
    AutoencoderConfig / Autoencoder   64x64x3 uint8 frames <-> 16x16x4 latents z (per-channel
                                      standardised, as SD's 0.18215 scale but measured)
    VideoUNetConfig / VideoUNet       spatiotemporal latent UNet: input [x_t ; z(s_0) repeated
                                      over T] on channels (SVD's image conditioning), spatial
                                      residual blocks + temporal convolution at every level,
                                      cross-attention to l_emb, temporal attention in the middle,
                                      a down path, a middle and an up path with skip connections
    cosine schedule, ddim_sample      the N-step deterministic DDIM sampler (x0-parameterised)
    VideoModel                        autoencoder + UNet + cached language embeddings; the public
                                      API: ``features`` (one step), ``predict`` (full sampling),
                                      ``one_step_prediction`` (the decoded x0 of the one step)

Clip convention: the T frames are the FUTURE frames s_{t + stride k}, k = 1..T (the same rule as
``dataset.DemoWindows``); the current frame enters only as the condition s_0.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from trivla_min.core.config import Presets, check_positive
from trivla_min.core.embeddings import timestep_embedding
from trivla_min.core.images import to_unit_range
from trivla_min.core.text import TextEncoder
from trivla_min.core.tracing import TracedCall

# ---------------------------------------------------------------------------------------------
# Configs and presets
# ---------------------------------------------------------------------------------------------


@dataclass
class AutoencoderConfig:
    """Image autoencoder (stands in for SVD's VAE; deterministic, MSE-trained)."""

    image_size: int = 64  # H = W of the demonstration frames (dataset image_size)
    latent_channels: int = 4  # as SD/SVD's VAE: 4 latent channels
    widths: tuple[int, ...] = (
        16,
        32,
        64,
    )  # decoder channels at 64, 32, 16 px (encoder: 32, 64); downsampling 2^(len-1)
    res_blocks: int = 1  # residual blocks at the latent resolution (encoder and decoder)

    def __post_init__(self):
        check_positive(self, "image_size", "latent_channels")
        if len(self.widths) < 1 or any(int(w) < 1 for w in self.widths):
            raise ValueError(f"AutoencoderConfig.widths must be positive ints, got {self.widths!r}")
        if self.image_size % self.factor:
            raise ValueError(f"image_size {self.image_size} is not divisible by the downsampling {self.factor}")
        if self.res_blocks < 0:
            raise ValueError(f"AutoencoderConfig.res_blocks must be >= 0, got {self.res_blocks}")

    @property
    def factor(self) -> int:
        return 2 ** (len(self.widths) - 1)

    @property
    def latent_size(self) -> int:
        return self.image_size // self.factor


@dataclass
class VideoUNetConfig:
    """Spatiotemporal latent UNet V_theta (SVD's UNetSpatioTemporalConditionModel, shrunk)."""

    latent_channels: int = 4  # channels of z (autoencoder)
    frames: int = 4  # T: future frames per clip (SVD: 14/25, VPP: 16)
    widths: tuple[int, ...] = (32, 48, 64, 64)  # block_out_channels per level (SVD: 320, 640, 1280, 1280)
    layers_per_block: int = 1  # residual blocks per down level; up levels get one more (SVD: 2)
    attn_levels: tuple[int, ...] = (1, 2, 3)  # levels with cross-attention (SVD: all but the 1st up/last down)
    head_dim: int = 32  # attention head width
    text_dim: int = 384  # width of l_emb tokens (MiniLM's 384)
    time_dim: int = 128  # noise-level embedding width
    feature_blocks: tuple[int, ...] = (0, 1)  # up blocks m whose outputs form F_p (VPP: up blocks 0 and 1)
    feature_size: int = 8  # H_p = W_p (VPP: 16 for 32x32 latents, i.e. half the latent size)

    def __post_init__(self):
        check_positive(self, "latent_channels", "frames", "layers_per_block", "head_dim", "text_dim", "time_dim")
        check_positive(self, "feature_size")
        n = len(self.widths)
        if n < 4:
            raise ValueError(f"VideoUNetConfig.widths needs >= 4 levels (>= 3 up-sampling blocks), got {self.widths}")
        if any(int(w) % 8 for w in self.widths):
            raise ValueError(f"VideoUNetConfig.widths must be multiples of 8 (GroupNorm), got {self.widths}")
        if not self.feature_blocks or any(not 0 <= b < n for b in self.feature_blocks):
            raise ValueError(f"feature_blocks {self.feature_blocks} must be up-block indices in [0, {n})")
        if len(set(self.feature_blocks)) != len(self.feature_blocks):
            raise ValueError(f"feature_blocks has duplicates: {self.feature_blocks}")
        if any(not 0 <= lv < n for lv in self.attn_levels):
            raise ValueError(f"attn_levels {self.attn_levels} must be level indices in [0, {n})")

    @property
    def feature_channels(self) -> int:
        """sum_m C_m: up block m outputs widths[n - 1 - m] channels (after its up-sampler)."""
        n = len(self.widths)
        return sum(self.widths[n - 1 - m] for m in self.feature_blocks)


@dataclass
class VideoConfig(Presets):
    """The whole System 3 model: autoencoder, UNet, the video it predicts and its sampler.
    How it is trained is :class:`trivla_min.system3.train.VideoTrainConfig`."""

    autoencoder: AutoencoderConfig = field(default_factory=AutoencoderConfig)
    unet: VideoUNetConfig = field(default_factory=VideoUNetConfig)
    video_stride: int = 4  # frames s_{t + stride k}: T=4, stride 4 covers 16 steps (~1/4 of an MT10 demo)
    sample_steps: int = 20  # N for the full DDIM sampler (paper/VPP: tens of steps)
    language: str = "minilm"  # source of l_emb: MiniLM token states (trivla_min.core.text), see docs/SYSTEM3.md
    max_text_tokens: int = 24  # MiniLM tokens kept per instruction (MT10 instructions are <= 16)
    feature_noise_seed: int = 0  # seed of the frozen noise x_{t'} used by ``features`` (deterministic F_p)
    # noise level t' of the one-step pass: 1 = x_{t'} is pure noise (the paper, VPP); below 1 the
    # pass starts from the current frame's latent, repeated over the T frames and noised to t'
    # (SDEdit-style: the model denoises "the future looks like now" instead of nothing)
    feature_t: float = 1.0

    PRESETS: ClassVar[dict] = {
        # tests, seconds
        "tiny": dict(autoencoder=dict(widths=(8, 16, 16), res_blocks=0),
                     unet=dict(frames=3, widths=(8, 16, 16, 16), head_dim=8, time_dim=32, feature_size=4),
                     video_stride=2, sample_steps=4),
        # MT10-trained, minutes
        "cpu": dict(),
        # the corpus-pretrained System 3, sized for the full system's 28 ms chunk budget
        # (docs/PRETRAINING.md, section 2): an 8x downsampling autoencoder (64 px -> 8 x 8 latents
        # of 8 channels); F_p at 4 x 4 gives the Video Former 4x fewer tokens. Its one pass
        # measured 13.3 ms against the cpu preset's 14.7 (python -m trivla_min.bench presets).
        "fast": dict(autoencoder=dict(latent_channels=8, widths=(16, 32, 64, 64)),
                     unet=dict(latent_channels=8, feature_size=4)),
        # SVD-XT / VPP: 256 px frames -> 32x32x4 latents, 16 frames, widths 320..1280, two layers
        # per block, cross-attention width 1024; F_p from up blocks 0 and 1 at 16x16
        "paper": dict(autoencoder=dict(image_size=256, widths=(128, 256, 512, 512), res_blocks=2),
                      unet=dict(frames=16, widths=(320, 640, 1280, 1280), layers_per_block=2, attn_levels=(0, 1, 2),
                                head_dim=64, time_dim=1280, feature_size=16),
                      video_stride=1, sample_steps=25),
    }  # fmt: skip

    def __post_init__(self):
        if isinstance(self.autoencoder, dict):
            self.autoencoder = AutoencoderConfig(**_tuples(self.autoencoder))
        if isinstance(self.unet, dict):
            self.unet = VideoUNetConfig(**_tuples(self.unet))
        check_positive(self, "video_stride", "sample_steps", "max_text_tokens")
        if not 0 < self.feature_t <= 1:
            raise ValueError(f"feature_t (the one-step pass's noise level t') must be in (0, 1], got {self.feature_t}")
        if self.language not in ("minilm",):
            raise ValueError(f"language must be 'minilm' (the only pretrained text model here), got {self.language!r}")
        if self.unet.latent_channels != self.autoencoder.latent_channels:
            raise ValueError(
                f"unet.latent_channels {self.unet.latent_channels} != autoencoder.latent_channels "
                f"{self.autoencoder.latent_channels}"
            )


def _tuples(d: dict) -> dict:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}


# ---------------------------------------------------------------------------------------------
# Building blocks
# ---------------------------------------------------------------------------------------------


def _gn(c: int) -> nn.GroupNorm:
    return nn.GroupNorm(min(8, c), c)


class ResBlock2d(nn.Module):
    """Spatial residual block: h = conv(SiLU(GN(x))) + emb; out = skip(x) + conv(SiLU(GN(h)))."""

    def __init__(self, c_in: int, c_out: int, emb_dim: int | None = None):
        super().__init__()
        self.norm1, self.conv1 = _gn(c_in), nn.Conv2d(c_in, c_out, 3, padding=1)
        self.emb = nn.Linear(emb_dim, c_out) if emb_dim else None
        self.norm2, self.conv2 = _gn(c_out), nn.Conv2d(c_out, c_out, 3, padding=1)
        self.skip = nn.Conv2d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, emb: torch.Tensor | None = None) -> torch.Tensor:  # (N, C, H, W)
        h = self.conv1(F.silu(self.norm1(x)))
        if self.emb is not None:
            h = h + self.emb(emb)[:, :, None, None]
        return self.skip(x) + self.conv2(F.silu(self.norm2(h)))


class TemporalConv(nn.Module):
    """Temporal mixing: x + conv_T(SiLU(GN(x))), a kernel-3 convolution along the T frames at each
    pixel (SVD's temporal ResBlock, with a zero-initialised output so training starts per-frame)."""

    def __init__(self, c: int, frames: int):
        super().__init__()
        self.frames = frames
        self.norm = _gn(c)
        self.conv = nn.Conv1d(c, c, 3, padding=1)
        nn.init.zeros_(self.conv.weight)
        nn.init.zeros_(self.conv.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B*T, C, H, W)
        bt, c, h, w = x.shape
        t = self.frames
        y = F.silu(self.norm(x)).view(bt // t, t, c, h * w).permute(0, 3, 2, 1).reshape(-1, c, t)  # (B*HW, C, T)
        y = self.conv(y).view(bt // t, h * w, c, t).permute(0, 3, 2, 1).reshape(bt, c, h, w)
        return x + y


class SpatioTemporalRes(nn.Module):
    """One SVD-style stage: spatial ResBlock2d (with the noise-level embedding) then TemporalConv."""

    def __init__(self, c_in: int, c_out: int, emb_dim: int, frames: int):
        super().__init__()
        self.spatial = ResBlock2d(c_in, c_out, emb_dim)
        self.temporal = TemporalConv(c_out, frames)

    def forward(self, x, emb):
        return self.temporal(self.spatial(x, emb))


class CrossAttention(nn.Module):
    """x + W_o softmax(Q K^T / sqrt(d)) V with Q from the pixels of each frame and K, V from l_emb."""

    def __init__(self, c: int, ctx_dim: int, head_dim: int):
        super().__init__()
        self.heads = max(1, c // head_dim)
        self.norm = nn.LayerNorm(c)
        self.q = nn.Linear(c, c, bias=False)
        self.kv = nn.Linear(ctx_dim, 2 * c, bias=False)
        self.out = nn.Linear(c, c)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor, ctx: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        # x (N, C, H, W) with N = B*T; ctx (N, L, D); mask (N, L) bool, True = real token
        n, c, h, w = x.shape
        tokens = x.flatten(2).transpose(1, 2)  # (N, HW, C)
        q = self.q(self.norm(tokens)).view(n, h * w, self.heads, -1).transpose(1, 2)  # (N, heads, HW, d)
        k, v = self.kv(ctx).view(n, ctx.shape[1], 2, self.heads, -1).permute(2, 0, 3, 1, 4)  # (N, heads, L, d)
        a = F.scaled_dot_product_attention(q, k, v, attn_mask=mask[:, None, None, :])
        a = self.out(a.transpose(1, 2).reshape(n, h * w, c))
        return x + a.transpose(1, 2).view(n, c, h, w)


class TemporalAttention(nn.Module):
    """x + self-attention across the T frames at each pixel (SVD's temporal transformer, minimal)."""

    def __init__(self, c: int, frames: int, head_dim: int):
        super().__init__()
        self.frames, self.heads = frames, max(1, c // head_dim)
        self.norm = nn.LayerNorm(c)
        self.qkv = nn.Linear(c, 3 * c, bias=False)
        self.out = nn.Linear(c, c)
        self.pos = nn.Parameter(torch.zeros(frames, c))
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B*T, C, H, W)
        bt, c, h, w = x.shape
        t = self.frames
        y = x.view(bt // t, t, c, h * w).permute(0, 3, 1, 2).reshape(-1, t, c)  # (B*HW, T, C)
        q, k, v = self.qkv(self.norm(y + self.pos)).view(-1, t, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(-1, t, c)
        y = self.out(y).view(bt // t, h * w, t, c).permute(0, 2, 3, 1).reshape(bt, c, h, w)
        return x + y


# ---------------------------------------------------------------------------------------------
# Autoencoder
# ---------------------------------------------------------------------------------------------


class Autoencoder(nn.Module):
    """z = E(s) (B, 4, 16, 16), s_hat = D(z); frames uint8 (B, 3, 64, 64) in, float [-1, 1] out.

    ``encode`` returns standardised latents (z - mu_c) / sigma_c; mu, sigma are per-channel
    statistics measured on the training frames after the autoencoder is trained (buffers).
    """

    def __init__(self, cfg: AutoencoderConfig):
        super().__init__()
        self.cfg = cfg
        w = list(cfg.widths)
        # Strided 4x4 convolutions down and transposed 4x4 convolutions up: the work stays at
        # low resolution (a 3x3 conv at 64x64 px with 32+ channels costs more than the rest).
        enc = [nn.Conv2d(3, w[0], 3, padding=1)] if len(w) == 1 else []
        for a, b in zip([3] + w[1:-1], w[1:]):
            enc += [nn.Conv2d(a, b, 4, stride=2, padding=1), nn.SiLU()]
        self.enc = nn.Sequential(*enc)
        self.enc_res = nn.ModuleList([ResBlock2d(w[-1], w[-1]) for _ in range(cfg.res_blocks)])
        self.enc_out = nn.Sequential(_gn(w[-1]), nn.SiLU(), nn.Conv2d(w[-1], cfg.latent_channels, 3, padding=1))
        self.dec_in = nn.Conv2d(cfg.latent_channels, w[-1], 3, padding=1)
        self.dec_res = nn.ModuleList([ResBlock2d(w[-1], w[-1]) for _ in range(cfg.res_blocks)])
        dec = []
        for a, b in zip(w[::-1][:-1], w[::-1][1:]):
            dec += [nn.ConvTranspose2d(a, b, 4, stride=2, padding=1), _gn(b), nn.SiLU(), nn.Conv2d(b, b, 3, padding=1),
                    nn.SiLU()]  # fmt: skip
        dec += [nn.Conv2d(w[0], 3, 3, padding=1)]
        self.dec = nn.Sequential(*dec)
        self.register_buffer("latent_mean", torch.zeros(cfg.latent_channels))
        self.register_buffer("latent_std", torch.ones(cfg.latent_channels))

    @staticmethod
    def to_float(images: torch.Tensor) -> torch.Tensor:
        """uint8 (B, 3, H, W) -> float in [-1, 1] (trivla_min.core.images)."""
        return to_unit_range(images)

    def encode_raw(self, x: torch.Tensor) -> torch.Tensor:  # (B, 3, H, W) float -> (B, 4, h, w)
        h = self.enc(x)
        for blk in self.enc_res:
            h = blk(h)
        return self.enc_out(h)

    def decode_raw(self, z: torch.Tensor) -> torch.Tensor:  # (B, 4, h, w) -> (B, 3, H, W) float
        h = self.dec_in(z)
        for blk in self.dec_res:
            h = blk(h)
        return self.dec(h)

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (B, 3, H, W) -> standardised latents (B, 4, H/f, W/f)."""
        s = self.cfg.image_size
        if images.ndim != 4 or images.shape[1] != 3 or tuple(images.shape[2:]) != (s, s):
            raise ValueError(f"images must be (B, 3, {s}, {s}) uint8, got {tuple(images.shape)}")
        z = self.encode_raw(self.to_float(images))
        return (z - self.latent_mean[:, None, None]) / self.latent_std[:, None, None]

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """standardised latents (..., 4, h, w) -> images float in [-1, 1] (..., 3, H, W)."""
        lead = z.shape[:-3]
        z = z.reshape(-1, *z.shape[-3:])
        z = z * self.latent_std[:, None, None] + self.latent_mean[:, None, None]
        x = self.decode_raw(z).clamp(-1, 1)
        return x.view(*lead, *x.shape[1:])


def psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    """PSNR in dB between two uint8 image tensors (peak 255)."""
    mse = (a.float() - b.float()).pow(2).mean().item()
    return float("inf") if mse == 0 else 10 * math.log10(255.0**2 / mse)


# ---------------------------------------------------------------------------------------------
# The spatiotemporal UNet
# ---------------------------------------------------------------------------------------------


class VideoUNet(nn.Module):
    """V_theta(x_t, t, z_0, l_emb) -> x0_hat, all (B, T, 4, h, w); optionally the up-block outputs.

    Input per frame: [x_t ; z_0] on channels (8 = 2 x 4), as SVD concatenates the image latent.
    Down level i (i = 0..n-1): layers_per_block x [SpatioTemporalRes (+ CrossAttention if i in
    attn_levels)], then a stride-2 conv except at the last level. Middle: Res, CrossAttention,
    TemporalAttention, Res. Up block m (m = 0..n-1, level n-1-m): layers_per_block + 1 x [concat
    skip, SpatioTemporalRes (+ CrossAttention)], then nearest x2 + conv except for the last block:
    up blocks 0..n-2 are the up-sampling blocks (3 for 4 levels), as in diffusers' UNet.
    """

    def __init__(self, cfg: VideoUNetConfig):
        super().__init__()
        self.cfg = cfg
        w, t, e = list(cfg.widths), cfg.frames, cfg.time_dim
        n = len(w)
        self.time_mlp = nn.Sequential(nn.Linear(e, e), nn.SiLU(), nn.Linear(e, e))
        self.null_text = nn.Parameter(torch.zeros(1, cfg.text_dim))  # l_emb of the dropped condition
        self.conv_in = nn.Conv2d(2 * cfg.latent_channels, w[0], 3, padding=1)
        self.frame_pos = nn.Parameter(torch.zeros(t, w[0], 1, 1))  # which future frame k this is
        self.down = nn.ModuleList()
        skip_ch = [w[0]]
        c = w[0]
        for i in range(n):
            lvl = nn.ModuleDict({"res": nn.ModuleList(), "attn": nn.ModuleList()})
            for _ in range(cfg.layers_per_block):
                lvl["res"].append(SpatioTemporalRes(c, w[i], e, t))
                lvl["attn"].append(CrossAttention(w[i], cfg.text_dim, cfg.head_dim) if i in cfg.attn_levels else None)
                c = w[i]
                skip_ch.append(c)
            if i < n - 1:
                lvl["downsample"] = nn.Conv2d(c, c, 3, stride=2, padding=1)
                skip_ch.append(c)
            self.down.append(lvl)
        self.mid_res1 = SpatioTemporalRes(c, c, e, t)
        self.mid_attn = CrossAttention(c, cfg.text_dim, cfg.head_dim)
        self.mid_temporal = TemporalAttention(c, t, cfg.head_dim)
        self.mid_res2 = SpatioTemporalRes(c, c, e, t)
        self.up = nn.ModuleList()
        for m in range(n):
            i = n - 1 - m
            blk = nn.ModuleDict({"res": nn.ModuleList(), "attn": nn.ModuleList()})
            for _ in range(cfg.layers_per_block + 1):
                blk["res"].append(SpatioTemporalRes(c + skip_ch.pop(), w[i], e, t))
                blk["attn"].append(CrossAttention(w[i], cfg.text_dim, cfg.head_dim) if i in cfg.attn_levels else None)
                c = w[i]
            if m < n - 1:
                blk["upsample"] = nn.Conv2d(c, c, 3, padding=1)
            self.up.append(blk)
        self.out = nn.Sequential(_gn(c), nn.SiLU(), nn.Conv2d(c, cfg.latent_channels, 3, padding=1))

    def forward(
        self,
        x_t: torch.Tensor,  # (B, T, 4, h, w) noised future latents
        t: torch.Tensor,  # (B,) noise time in [0, 1]
        z0: torch.Tensor,  # (B, 4, h, w) latent of the current frame s_0
        ctx: torch.Tensor,  # (B, L, D) l_emb tokens
        ctx_mask: torch.Tensor,  # (B, L) bool
        feature_blocks: tuple[int, ...] | None = None,
    ):
        """x0_hat (B, T, 4, h, w); with ``feature_blocks`` a dict {m: L_m (B, T, C_m, H_m, W_m)} instead,
        stopping after the last requested up block (the output head and later blocks are skipped)."""
        cfg = self.cfg
        b, T = x_t.shape[:2]
        if T != cfg.frames:
            raise ValueError(f"x_t has {T} frames, the model was built for T={cfg.frames}")
        if z0.shape != (b, *x_t.shape[2:]):
            raise ValueError(f"z0 must be (B, 4, h, w) = {(b, *x_t.shape[2:])}, got {tuple(z0.shape)}")
        emb = self.time_mlp(timestep_embedding(t.expand(b) if t.numel() == 1 else t, cfg.time_dim))
        emb = emb.repeat_interleave(T, 0)  # (B*T, E)
        ctx = ctx.repeat_interleave(T, 0)  # (B*T, L, D)
        ctx_mask = ctx_mask.repeat_interleave(T, 0)
        x = torch.cat([x_t, z0[:, None].expand_as(x_t)], dim=2).flatten(0, 1)  # (B*T, 8, h, w)
        h = self.conv_in(x)
        h = (h.view(b, T, *h.shape[1:]) + self.frame_pos).flatten(0, 1)
        skips = [h]
        for lvl in self.down:
            for res, attn in zip(lvl["res"], lvl["attn"]):
                h = res(h, emb)
                if attn is not None:
                    h = attn(h, ctx, ctx_mask)
                skips.append(h)
            if "downsample" in lvl:
                h = lvl["downsample"](h)
                skips.append(h)
        h = self.mid_res2(self.mid_temporal(self.mid_attn(self.mid_res1(h, emb), ctx, ctx_mask)), emb)
        feats = {}
        last = max(feature_blocks) if feature_blocks else None
        for m, blk in enumerate(self.up):
            for res, attn in zip(blk["res"], blk["attn"]):
                h = res(torch.cat([h, skips.pop()], dim=1), emb)
                if attn is not None:
                    h = attn(h, ctx, ctx_mask)
            if "upsample" in blk:
                h = blk["upsample"](F.interpolate(h, scale_factor=2.0, mode="nearest"))
            if feature_blocks and m in feature_blocks:
                feats[m] = h.view(b, T, *h.shape[1:])  # L_m (B, T, C_m, H_m, W_m)
                if m == last:
                    return feats
        return self.out(h).view(b, T, cfg.latent_channels, *h.shape[2:])


def interpolate_features(feats: dict[int, torch.Tensor], blocks: tuple[int, ...], size: int) -> torch.Tensor:
    """F_p = concat_m Interp(L_m) on channels, bilinear to H_p = W_p = ``size``: (B, T, sum C_m, H_p, W_p)."""
    out = []
    for m in blocks:
        f = feats[m]
        b, t = f.shape[:2]
        f = f.flatten(0, 1)
        if f.shape[-1] != size or f.shape[-2] != size:
            f = F.interpolate(f, size=(size, size), mode="bilinear", align_corners=False)
        out.append(f.view(b, t, *f.shape[1:]))
    return torch.cat(out, dim=2)


# ---------------------------------------------------------------------------------------------
# Diffusion: cosine schedule, x0-parameterisation, DDIM
# ---------------------------------------------------------------------------------------------


def alpha_bar(t: torch.Tensor) -> torch.Tensor:
    """Cosine schedule (Nichol & Dhariwal): abar(t) = cos^2(pi/2 (t + s)/(1 + s)) / cos^2(pi/2 s/(1+s)),
    t in [0, 1]; abar(1) = 0, so x_1 is pure noise (the highest noise level t' of the paper)."""
    s = 0.008
    f = torch.cos((t + s) / (1 + s) * math.pi / 2) ** 2 / math.cos(s / (1 + s) * math.pi / 2) ** 2
    return f.clamp(0.0, 0.9999)


def add_noise(x0: torch.Tensor, t: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
    """x_t = sqrt(abar_t) x_0 + sqrt(1 - abar_t) eps; x0, eps (B, T, C, h, w), t (B,)."""
    ab = alpha_bar(t).view(-1, *([1] * (x0.ndim - 1)))
    return ab.sqrt() * x0 + (1 - ab).sqrt() * eps


def diffusion_loss(
    unet: VideoUNet, x0, z0, ctx, ctx_mask, generator: torch.Generator | None = None, *, t=None, eps=None
) -> torch.Tensor:
    """Paper eq. 1: E || V(x_t, l_emb, s_0) - x_0 ||^2 with t ~ U(0, 1) and eps ~ N(0, I).

    ``t`` (B,) and ``eps`` (like x0) are drawn from ``generator`` unless given (the trainer draws
    a global batch's and passes each rank its rows). The squared error is taken in float32."""
    g_dev = generator.device if generator is not None else x0.device  # draws on the generator's device
    if t is None:
        t = torch.rand(x0.shape[0], generator=generator, device=g_dev).to(x0.device)
    if eps is None:
        eps = torch.randn(x0.shape, generator=generator, device=g_dev).to(x0.device)
    return F.mse_loss(unet(add_noise(x0, t, eps), t, z0, ctx, ctx_mask).float(), x0)


@torch.no_grad()
def ddim_sample(unet: VideoUNet, z0, ctx, ctx_mask, steps: int, noise: torch.Tensor) -> torch.Tensor:
    """Deterministic DDIM (eta = 0) from x_1 = noise in ``steps`` model calls, x0-parameterised::

        x0_hat = V(x_t, t), eps_hat = (x_t - sqrt(abar_t) x0_hat) / sqrt(1 - abar_t)
        x_s = sqrt(abar_s) x0_hat + sqrt(1 - abar_s) eps_hat,     t = 1 > s > ... > 0

    The first call (t = 1) is exactly the one-step forward of ``VideoModel.features``. (B, T, 4, h, w)
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    times = torch.linspace(1.0, 0.0, steps + 1, device=noise.device)
    x = noise
    x0_hat = noise
    for i in range(steps):
        t, s = times[i], times[i + 1]
        x0_hat = unet(x, t.expand(x.shape[0]), z0, ctx, ctx_mask)
        ab_t, ab_s = alpha_bar(t), alpha_bar(s)
        eps_hat = (x - ab_t.sqrt() * x0_hat) / (1 - ab_t).sqrt()
        x = ab_s.sqrt() * x0_hat + (1 - ab_s).sqrt() * eps_hat
    return x0_hat


# ---------------------------------------------------------------------------------------------
# The public model
# ---------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=2)
def shared_text_encoder(max_length: int):
    """The frozen MiniLM (trivla_min.core.text.TextEncoder), loaded once per process (5-15 s)."""

    return TextEncoder(max_length=max_length)


class VideoModel(nn.Module):
    """System 3: autoencoder + VideoUNet + cached l_emb. Images are uint8 (B, 3, H, W).

    F_p = model.features(images, ["open the drawer"])          # (B, T, sum C_m, H_p, W_p)
    clip = model.predict(images, texts)                        # (B, T, 3, H, W) float, N steps
    coarse = model.one_step_prediction(images, texts)          # decoded x0_hat of the one step
    """

    def __init__(self, cfg: VideoConfig):
        super().__init__()
        self.cfg = cfg
        self.autoencoder = Autoencoder(cfg.autoencoder)
        self.unet = VideoUNet(cfg.unet)
        self._text_cache: dict[str, torch.Tensor] = {}  # instruction -> (L, D) MiniLM token states
        ls = cfg.autoencoder.latent_size
        g = torch.Generator().manual_seed(cfg.feature_noise_seed)
        shape = (cfg.unet.frames, cfg.unet.latent_channels, ls, ls)
        self.register_buffer("feature_noise", torch.randn(shape, generator=g), persistent=False)

    # --- language -------------------------------------------------------------------------
    def text_tokens(self, text: str) -> torch.Tensor:
        """(L, 384) MiniLM last-layer token states of one instruction, computed once per string."""
        if text not in self._text_cache:
            h, mask = shared_text_encoder(self.cfg.max_text_tokens).token_states([text])
            self._text_cache[text] = h[0, mask[0]].float()
        return self._text_cache[text]

    def language(self, texts) -> tuple[torch.Tensor, torch.Tensor]:
        """l_emb for a batch: list of strings, or (ctx (B, L, D), mask (B, L)), or ctx alone."""
        if isinstance(texts, str):
            texts = [texts]
        if isinstance(texts, torch.Tensor):
            return texts, torch.ones(texts.shape[:2], dtype=torch.bool, device=texts.device)
        if isinstance(texts, tuple) and len(texts) == 2 and isinstance(texts[0], torch.Tensor):
            return texts
        toks = [self.text_tokens(s) for s in texts]
        L = max(len(t) for t in toks)
        dev = self.feature_noise.device  # MiniLM runs on the CPU; its states go to the model's device
        ctx = torch.zeros(len(toks), L, self.cfg.unet.text_dim, device=dev)
        mask = torch.zeros(len(toks), L, dtype=torch.bool, device=dev)
        for i, tk in enumerate(toks):
            ctx[i, : len(tk)], mask[i, : len(tk)] = tk, True
        return ctx, mask

    # --- one step ---------------------------------------------------------------------------
    def _prepare(self, images: torch.Tensor, texts, noise):
        ctx, mask = self.language(texts)
        b = images.shape[0]
        if ctx.shape[0] == 1 and b > 1:
            ctx, mask = ctx.expand(b, -1, -1), mask.expand(b, -1)
        if ctx.shape[0] != b:
            raise ValueError(f"{ctx.shape[0]} instructions for {b} images")
        z0 = self.autoencoder.encode(images)  # (B, 4, h, w)
        if noise is None:
            noise = self.feature_noise.expand(b, *self.feature_noise.shape)
        elif isinstance(noise, torch.Generator):  # drawn on the generator's device, then moved
            noise = torch.randn((b, *self.feature_noise.shape), generator=noise, device=noise.device)
        return z0, ctx.to(z0.device), mask.to(z0.device), noise.to(z0.device)

    @torch.no_grad()
    def features(self, images: torch.Tensor, texts, noise=None, blocks: tuple[int, ...] | None = None):
        """F_p (B, T, sum C_m, H_p, W_p) of one view: ONE UNet pass at t' = cfg.feature_t (1: x_{t'} =
        noise; below 1: the current frame's latent repeated over T, noised to t').

        ``noise``: None = the model's frozen noise (deterministic features), a torch.Generator, or
        a (B, T, 4, h, w) tensor. ``blocks`` overrides cfg.unet.feature_blocks."""
        blocks = tuple(blocks if blocks is not None else self.cfg.unet.feature_blocks)
        z0, ctx, mask, noise = self._prepare(images, texts, noise)
        t = torch.full((images.shape[0],), float(self.cfg.feature_t), device=z0.device)
        x = noise if self.cfg.feature_t == 1 else add_noise(z0[:, None].expand_as(noise), t, noise)
        feats = self.unet(x, t, z0, ctx, mask, feature_blocks=blocks)
        return interpolate_features(feats, blocks, self.cfg.unet.feature_size)

    def views_inputs(self, views: dict[str, torch.Tensor], texts) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The batched pass's inputs for several views: images (V B, 3, H, W) stacked view by view,
        l_emb tokens and mask (V B, L, D), (V B, L)."""
        names = list(views)
        b = views[names[0]].shape[0]
        ctx, mask = self.language(texts)
        if ctx.shape[0] == 1:
            ctx, mask = ctx.expand(b, -1, -1), mask.expand(b, -1)
        images = torch.cat([views[v] for v in names], 0)
        return images, ctx.repeat(len(names), 1, 1), mask.repeat(len(names), 1)

    @torch.no_grad()
    def features_from(self, images: torch.Tensor, ctx: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """:meth:`features` with the frozen noise on l_emb tokens already built: tensors only, the
        inference path that ``trivla_min.core.tracing`` traces (images uint8 (B, 3, H, W), ctx
        (B, L, D), mask (B, L) -> F_p)."""
        return self.features(images, (ctx, mask))

    @torch.no_grad()
    def features_views(self, views: dict[str, torch.Tensor], texts, noise=None) -> dict[str, torch.Tensor]:
        """F_p^view for several views (e.g. static and wrist) in one batched pass: {view: F_p}."""
        images, ctx, mask = self.views_inputs(views, texts)
        return per_view(views, self.features(images, (ctx, mask), noise=noise))

    def traced(self) -> TracedVideoModel:
        """This model for inference with its one-step feature pass as a frozen trace (same F_p)."""
        return TracedVideoModel(self)

    @torch.no_grad()
    def one_step_prediction(self, images: torch.Tensor, texts, noise=None) -> torch.Tensor:
        """The decoded x0_hat of the same one step (paper Fig. "vp", red): (B, T, 3, H, W) float."""
        z0, ctx, mask, noise = self._prepare(images, texts, noise)
        x0 = self.unet(noise, torch.ones(images.shape[0], device=z0.device), z0, ctx, mask)
        return self.autoencoder.decode(x0)

    @torch.no_grad()
    def predict(self, images: torch.Tensor, texts, steps: int | None = None, noise=None) -> torch.Tensor:
        """Full N-step DDIM prediction of the future clip (Fig. "vp", blue): (B, T, 3, H, W) float."""
        z0, ctx, mask, noise = self._prepare(images, texts, noise)
        x0 = ddim_sample(self.unet, z0, ctx, mask, steps or self.cfg.sample_steps, noise)
        return self.autoencoder.decode(x0)


def per_view(views: dict, f: torch.Tensor) -> dict[str, torch.Tensor]:
    """Split a batched pass's output (V B, ...), stacked as :meth:`VideoModel.views_inputs` stacks
    the views, back into {view: (B, ...)}."""
    return dict(zip(views, f.split(f.shape[0] // len(views), 0)))


class TracedVideoModel:
    """``VideoModel.features_views`` for inference with the one UNet pass (:meth:`VideoModel.features_from`:
    autoencoder, UNet to the last feature block, interpolation) run as a frozen trace
    (trivla_min.core.tracing: one graph per instruction length, each checked against the module
    once); l_emb is looked up eagerly. Fresh noise draws (``noise`` given) run the module itself."""

    def __init__(self, model: VideoModel):
        self.model, self.cfg = model, model.cfg
        self.graph = TracedCall(model, "system3", method="features_from")

    def features_views(self, views: dict[str, torch.Tensor], texts, noise=None) -> dict[str, torch.Tensor]:
        if noise is not None:
            return self.model.features_views(views, texts, noise=noise)
        images, ctx, mask = self.model.views_inputs(views, texts)
        return per_view(views, self.graph(images, ctx, mask))


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
