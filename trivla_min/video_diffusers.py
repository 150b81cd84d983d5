"""The same one-step feature API over diffusers' ``UNetSpatioTemporalConditionModel`` (SVD's UNet).

For a GPU user with real Stable Video Diffusion (or VPP) weights in a local directory::

    fx = DiffusersVideoFeatures.from_pretrained("/path/to/svd", feature_blocks=(0, 1))
    F_p = fx.features(images_uint8, l_emb)     # (B, T, sum C_m, H_p, W_p)

One step as VPP does it, in SVD's EDM parameterisation (Karras et al.; diffusers'
EulerDiscreteScheduler with SVD's settings): at the highest noise level sigma_max,

    x = sigma_max * eps,    c_in = 1 / sqrt(sigma_max^2 + 1),    c_noise = 0.25 log(sigma_max)
    input = [c_in x ; z(s_0) repeated over T]   (B, T, 8, h, w),   timestep = c_noise

one UNet forward; forward hooks on ``up_blocks[m]`` catch L_m (diffusers flattens frames into
the batch: (B*T, C_m, H_m, W_m) -> (B, T, ...)); the pass stops after the last chosen block;
F_p = concat_m Interp(L_m). ``encoder_hidden_states`` is the conditioning token sequence
(SVD: one CLIP image token of width 1024; VPP: language tokens of width 1024) and
``added_time_ids`` are SVD's (fps, motion bucket, noise augmentation).

Nothing here downloads: ``from_pretrained`` reads a local directory only (``local_files_only``).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import torch
from torch import nn

from trivla_min.video import interpolate_features


class _Stop(Exception):
    """Raised by the last feature hook to end the forward pass early."""


class DiffusersVideoFeatures(nn.Module):
    """One-step F_p from a diffusers SVD UNet (and optionally its VAE encoder for s_0).

    unet            UNetSpatioTemporalConditionModel
    vae             optional AutoencoderKL(-TemporalDecoder): s_0 latent = vae.encode(x).latent_dist.mode()
                    (SVD's pipeline does not scale the conditioning latent); without it, pass latents
    feature_blocks  up-block indices m (VPP: 0 and 1)
    feature_size    H_p = W_p; None = the largest H_m of the chosen blocks
    """

    def __init__(
        self,
        unet: nn.Module,
        vae: nn.Module | None = None,
        feature_blocks: tuple[int, ...] = (0, 1),
        feature_size: int | None = None,
        sigma_max: float = 700.0,
        added_time_ids: tuple[float, float, float] = (6.0, 127.0, 0.02),
        num_frames: int | None = None,
    ):
        super().__init__()
        n_up = len(unet.up_blocks)
        if not feature_blocks or any(not 0 <= m < n_up for m in feature_blocks):
            raise ValueError(f"feature_blocks {feature_blocks} must be up-block indices in [0, {n_up})")
        if sigma_max <= 0:
            raise ValueError(f"sigma_max must be > 0, got {sigma_max}")
        self.unet, self.vae = unet.eval(), (vae.eval() if vae is not None else None)
        self.feature_blocks = tuple(feature_blocks)
        self.feature_size = feature_size
        self.sigma_max = float(sigma_max)
        self.added_time_ids = tuple(float(v) for v in added_time_ids)
        self.num_frames = int(num_frames or unet.config.num_frames)

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, **kwargs) -> DiffusersVideoFeatures:
        """Load ``path/unet`` (or ``path`` itself) and, if present, ``path/vae`` from local files."""
        from diffusers import AutoencoderKLTemporalDecoder, UNetSpatioTemporalConditionModel

        path = Path(path)
        unet_dir = path / "unet" if (path / "unet" / "config.json").is_file() else path
        if not (unet_dir / "config.json").is_file():
            raise FileNotFoundError(f"no UNet config.json in {path} or {path / 'unet'}")
        unet = UNetSpatioTemporalConditionModel.from_pretrained(str(unet_dir), local_files_only=True)
        vae = None
        if (path / "vae" / "config.json").is_file():
            vae = AutoencoderKLTemporalDecoder.from_pretrained(str(path / "vae"), local_files_only=True)
        return cls(unet, vae, **kwargs)

    @torch.no_grad()
    def encode_image(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (B, 3, H, W) -> z(s_0) (B, 4, H/8, W/8) with the VAE's mode."""
        if self.vae is None:
            raise ValueError("no VAE loaded: pass latents (B, 4, h, w) float instead of uint8 images")
        if images.dtype != torch.uint8 or images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be uint8 (B, 3, H, W), got {images.dtype} {tuple(images.shape)}")
        p = next(self.vae.parameters())
        x = (images.float() / 127.5 - 1).to(p.device, p.dtype)
        return self.vae.encode(x).latent_dist.mode()

    @torch.no_grad()
    def features(
        self,
        images: torch.Tensor,
        encoder_hidden_states: torch.Tensor,
        noise: torch.Tensor | torch.Generator | None = None,
        blocks: tuple[int, ...] | None = None,
    ) -> torch.Tensor:
        """F_p (B, T, sum C_m, H_p, W_p): images uint8 (B, 3, H, W) or latents float (B, 4, h, w);
        encoder_hidden_states (B, L, cross_attention_dim); noise (B, T, 4, h, w), a generator or None
        (a fixed seed-0 draw, so features are deterministic)."""
        blocks = tuple(blocks if blocks is not None else self.feature_blocks)
        z0 = self.encode_image(images) if images.dtype == torch.uint8 else images
        p = next(self.unet.parameters())
        z0 = z0.to(p.device, p.dtype)
        b, c, h, w = z0.shape
        shape = (b, self.num_frames, self.unet.config.out_channels, h, w)
        if noise is None:
            noise = torch.Generator().manual_seed(0)
        if isinstance(noise, torch.Generator):
            noise = torch.randn(shape, generator=noise)
        if tuple(noise.shape) != shape:
            raise ValueError(f"noise must be {shape}, got {tuple(noise.shape)}")
        s = self.sigma_max
        x = noise.to(p.device, p.dtype) * s / math.sqrt(s * s + 1)  # c_in * sigma_max * eps
        sample = torch.cat([x, z0[:, None].expand(b, self.num_frames, c, h, w)], dim=2)  # (B, T, 8, h, w)
        timestep = torch.full((b,), 0.25 * math.log(s), device=p.device, dtype=p.dtype)
        time_ids = torch.tensor([self.added_time_ids], device=p.device, dtype=p.dtype).expand(b, 3)
        feats, last = {}, max(blocks)

        def hook(m):
            def fn(_module, _inp, out):
                out = out[0] if isinstance(out, tuple) else out
                feats[m] = out.view(b, self.num_frames, *out.shape[1:])  # L_m (B, T, C_m, H_m, W_m)
                if m == last:
                    raise _Stop

            return fn

        handles = [self.unet.up_blocks[m].register_forward_hook(hook(m)) for m in blocks]
        try:
            self.unet(sample, timestep, encoder_hidden_states.to(p.device, p.dtype), time_ids, return_dict=False)
        except _Stop:
            pass
        finally:
            for hd in handles:
                hd.remove()
        size = self.feature_size or max(feats[m].shape[-1] for m in blocks)
        return interpolate_features(feats, blocks, size)
