"""The same one-step feature API over diffusers' ``UNetSpatioTemporalConditionModel`` (SVD's UNet).

For a GPU user with real Stable Video Diffusion (or VPP) weights in a local directory laid out
as diffusers saves SVD (``unet/``, ``vae/``, ``image_encoder/``, ``feature_extractor/``)::

    fx = DiffusersVideoFeatures.from_pretrained("/path/to/svd", feature_blocks=(0, 1)).to("cuda")
    F_p = fx.features(images_uint8, instructions)     # (B, T, sum C_m, H_p, W_p): the policy's call

One step as VPP does it, in SVD's EDM parameterisation (Karras et al.; diffusers'
EulerDiscreteScheduler with SVD's settings): at the highest noise level sigma_max,

    x = sigma_max * eps,    c_in = 1 / sqrt(sigma_max^2 + 1),    c_noise = 0.25 log(sigma_max)
    input = [c_in x ; z(s_0) repeated over T]   (B, T, 8, h, w),   timestep = c_noise

one UNet forward; forward hooks on ``up_blocks[m]`` catch L_m (diffusers flattens frames into
the batch: (B*T, C_m, H_m, W_m) -> (B, T, ...)); the pass stops after the last chosen block;
F_p = concat_m Interp(L_m). ``added_time_ids`` are SVD's (fps, motion bucket, noise augmentation).

The conditioning sequence ``encoder_hidden_states`` (B, L, cross_attention_dim), made explicit
by ``condition`` (tested in tests/test_video.py):

- ``"image"`` (default, what SVD was trained on): ONE token, the CLIP image embedding of the
  current frame s_0, ``image_encoder(CLIP-normalised s_0).image_embeds[:, None]`` (B, 1, 1024
  for SVD), as diffusers' StableVideoDiffusionPipeline computes it. SVD never saw text, so the
  instruction is *not* fed to the UNet: language reaches the policy through its own instruction
  token and System 2's Q_vl. Feeding an SVD UNet text embeddings would be out of distribution.
- ``"text"``: a UNet fine-tuned on language (VPP's) takes instruction tokens: pass
  ``text_encoder(instructions) -> (B, L, cross_attention_dim)``.
- ``"none"``: a single zero token (a UNet with no image encoder at hand; unconditional).

Nothing here downloads: ``from_pretrained`` reads a local directory only (``local_files_only``).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from trivla_min.core.images import to_unit_range
from trivla_min.core.utils import atomic_write_json
from trivla_min.system3.video import interpolate_features


class _Stop(Exception):
    """Raised by the last feature hook to end the forward pass early."""


CONDITIONS = ("image", "text", "none")
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)  # CLIPImageProcessor's defaults (SVD's feature_extractor)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


class DiffusersVideoFeatures(nn.Module):
    """One-step F_p from a diffusers SVD UNet, its VAE encoder for z(s_0) and its CLIP image encoder.

    unet            UNetSpatioTemporalConditionModel
    vae             optional AutoencoderKL(-TemporalDecoder): s_0 latent = vae.encode(x).latent_dist.mode()
                    (SVD's pipeline does not scale the conditioning latent); without it, pass latents
    image_encoder   optional CLIPVisionModelWithProjection (needed by ``condition="image"``)
    condition       "image" | "text" | "none": what ``encoder_hidden_states`` is (module docstring)
    text_encoder    callable list[str] -> (B, L, cross_attention_dim), for ``condition="text"``
    feature_blocks  up-block indices m (VPP: 0 and 1)
    feature_size    H_p = W_p; None = the largest H_m of the chosen blocks
    resolution      side the images are resized to before the VAE (None: as given; SVD was
                    trained at 576 x 1024, our simulator renders 64 px)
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
        image_encoder: nn.Module | None = None,
        condition: str = "image",
        text_encoder=None,
        image_mean: tuple[float, ...] = CLIP_MEAN,
        image_std: tuple[float, ...] = CLIP_STD,
        resolution: int | None = None,
    ):
        super().__init__()
        n_up = len(unet.up_blocks)
        if not feature_blocks or any(not 0 <= m < n_up for m in feature_blocks):
            raise ValueError(f"feature_blocks {feature_blocks} must be up-block indices in [0, {n_up})")
        if sigma_max <= 0:
            raise ValueError(f"sigma_max must be > 0, got {sigma_max}")
        if condition not in CONDITIONS:
            raise ValueError(f"condition must be one of {CONDITIONS}, got {condition!r}")
        if condition == "image" and image_encoder is None:
            raise ValueError("condition='image' needs the CLIP image_encoder (SVD's image_encoder/ directory); "
                             "pass one, or condition='none' / 'text'")  # fmt: skip
        if condition == "text" and text_encoder is None:
            raise ValueError("condition='text' needs text_encoder(instructions) -> (B, L, cross_attention_dim)")
        self.unet, self.vae = unet.eval(), (vae.eval() if vae is not None else None)
        self.image_encoder = image_encoder.eval() if image_encoder is not None else None
        self.condition, self.text_encoder = condition, text_encoder
        self.feature_blocks = tuple(feature_blocks)
        self.feature_size = feature_size
        self.sigma_max = float(sigma_max)
        self.added_time_ids = tuple(float(v) for v in added_time_ids)
        self.num_frames = int(num_frames or unet.config.num_frames)
        self.resolution = resolution
        self.register_buffer("image_mean", torch.tensor(image_mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("image_std", torch.tensor(image_std).view(1, 3, 1, 1), persistent=False)

    @classmethod
    def from_pretrained(
        cls, path: str | os.PathLike, dtype: torch.dtype = torch.float32, **kwargs
    ) -> DiffusersVideoFeatures:
        """Load ``path/unet`` (or ``path`` itself) and, if present, ``path/vae``, ``path/image_encoder``
        and ``path/feature_extractor`` (CLIP normalisation) from local files. Without an image encoder
        the conditioning defaults to ``"none"``."""
        from diffusers import AutoencoderKLTemporalDecoder, UNetSpatioTemporalConditionModel

        path = Path(path)
        unet_dir = path / "unet" if (path / "unet" / "config.json").is_file() else path
        if not (unet_dir / "config.json").is_file():
            raise FileNotFoundError(f"no UNet config.json in {path} or {path / 'unet'}")
        local = dict(local_files_only=True, torch_dtype=dtype, low_cpu_mem_usage=False)  # no accelerate needed
        unet = UNetSpatioTemporalConditionModel.from_pretrained(str(unet_dir), **local)
        vae = None
        if (path / "vae" / "config.json").is_file():
            vae = AutoencoderKLTemporalDecoder.from_pretrained(str(path / "vae"), **local)
        encoder = None
        if (path / "image_encoder" / "config.json").is_file():
            from transformers import CLIPVisionModelWithProjection

            encoder = CLIPVisionModelWithProjection.from_pretrained(str(path / "image_encoder"),
                                                                    local_files_only=True, dtype=dtype)  # fmt: skip
        pre = path / "feature_extractor" / "preprocessor_config.json"
        if pre.is_file():
            p = json.loads(pre.read_text())
            kwargs.setdefault("image_mean", tuple(p.get("image_mean", CLIP_MEAN)))
            kwargs.setdefault("image_std", tuple(p.get("image_std", CLIP_STD)))
        kwargs.setdefault("condition", "image" if encoder is not None else "none")
        return cls(unet, vae, image_encoder=encoder, **kwargs)

    def _param(self, module: nn.Module) -> torch.Tensor:
        return next(module.parameters())

    def _resize(self, x: torch.Tensor, size: int) -> torch.Tensor:
        if x.shape[-1] == size and x.shape[-2] == size:
            return x
        return F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False, antialias=True)

    @torch.no_grad()
    def encode_image(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (B, 3, H, W) -> z(s_0) (B, 4, H/8, W/8) with the VAE's mode."""
        if self.vae is None:
            raise ValueError("no VAE loaded: pass latents (B, 4, h, w) float instead of uint8 images")
        _check_images(images)
        p = self._param(self.vae)
        x = to_unit_range(images.to(p.device))
        if self.resolution:
            x = self._resize(x, self.resolution)
        return self.vae.encode(x.to(p.dtype)).latent_dist.mode()

    @torch.no_grad()
    def encoder_hidden_states(self, images: torch.Tensor | None, instructions: list[str] | None) -> torch.Tensor:
        """The UNet's conditioning (B, L, cross_attention_dim) for ``self.condition`` (module docstring)."""
        p = self._param(self.unet)
        d = self.unet.config.cross_attention_dim
        if self.condition == "text":
            ctx = self.text_encoder(list(instructions))
        elif self.condition == "image":
            if images is None or images.dtype != torch.uint8:
                raise ValueError("condition='image' needs the uint8 images (B, 3, H, W) to embed with CLIP")
            q = self._param(self.image_encoder)
            x = (images.to(q.device).float() / 255.0 - self.image_mean.to(q.device)) / self.image_std.to(q.device)
            x = self._resize(x, self.image_encoder.config.image_size)  # 224 for SVD's CLIP ViT-H/14
            ctx = self.image_encoder(pixel_values=x.to(q.dtype)).image_embeds[:, None]  # (B, 1, 1024)
        else:
            b = images.shape[0] if images is not None else len(instructions)
            ctx = torch.zeros(b, 1, d, device=p.device, dtype=p.dtype)
        if ctx.dim() != 3 or ctx.shape[-1] != d:
            raise ValueError(f"encoder_hidden_states must be (B, L, {d}) for this UNet, got {tuple(ctx.shape)}")
        return ctx.to(p.device, p.dtype)

    @torch.no_grad()
    def features(
        self,
        images: torch.Tensor,
        instructions: list[str] | None = None,
        noise: torch.Tensor | torch.Generator | None = None,
        blocks: tuple[int, ...] | None = None,
        encoder_hidden_states: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """F_p (B, T, sum C_m, H_p, W_p): images uint8 (B, 3, H, W) or latents float (B, 4, h, w);
        instructions (B strings; used only by ``condition="text"``); noise (B, T, 4, h, w), a
        generator or None (a fixed seed-0 draw on the CPU, so features are deterministic and the
        same on every device); ``encoder_hidden_states`` overrides :meth:`encoder_hidden_states`."""
        blocks = tuple(blocks if blocks is not None else self.feature_blocks)
        if encoder_hidden_states is None:
            encoder_hidden_states = self.encoder_hidden_states(images if images.dtype == torch.uint8 else None,
                                                               instructions)  # fmt: skip
        z0 = self.encode_image(images) if images.dtype == torch.uint8 else images
        p = self._param(self.unet)
        z0 = z0.to(p.device, p.dtype)
        b, c, h, w = z0.shape
        shape = (b, self.num_frames, self.unet.config.out_channels, h, w)
        if noise is None:
            noise = torch.Generator().manual_seed(0)
        if isinstance(noise, torch.Generator):
            noise = torch.randn(shape, generator=noise, device=noise.device)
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

    @torch.no_grad()
    def features_views(self, views: dict[str, torch.Tensor], texts: list[str], noise=None) -> dict[str, torch.Tensor]:
        """F_p of several views (static, wrist) in one batched UNet pass: {view: F_p}."""
        names = list(views)
        b = views[names[0]].shape[0]
        f = self.features(torch.cat([views[v] for v in names], 0), list(texts) * len(names), noise=noise)
        return dict(zip(names, f.split(b, 0)))

    @torch.no_grad()
    def feature_dims(self, image_size: int) -> dict:
        """{frames T, feature_channels C, feature_size H_p} of F_p for images of ``image_size`` px,
        from one probe pass (what the policy's Video Former is sized from)."""
        dev = self._param(self.unet).device
        f = self.features(torch.zeros(1, 3, image_size, image_size, dtype=torch.uint8, device=dev), ["probe"])
        return {"frames": int(f.shape[1]), "feature_channels": int(f.shape[2]), "feature_size": int(f.shape[3])}


def _check_images(images: torch.Tensor) -> None:
    if images.dtype != torch.uint8 or images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"images must be uint8 (B, 3, H, W), got {images.dtype} {tuple(images.shape)}")


def save_tiny_random(path: str | os.PathLike, seed: int = 0, num_frames: int = 3) -> Path:
    """Write a random tiny SVD in diffusers' layout (unet/, vae/, image_encoder/, feature_extractor/):
    UNet widths (32, 64), a 2x VAE, a 2-layer CLIP ViT of 32 px. For tests and scripts/gpu_check.sh:
    the same loading code as real SVD weights, with nothing downloaded."""
    from diffusers import AutoencoderKLTemporalDecoder, UNetSpatioTemporalConditionModel
    from transformers import CLIPVisionConfig, CLIPVisionModelWithProjection

    path = Path(path)
    torch.manual_seed(seed)
    UNetSpatioTemporalConditionModel(
        sample_size=8, in_channels=8, out_channels=4,
        down_block_types=("CrossAttnDownBlockSpatioTemporal", "DownBlockSpatioTemporal"),
        up_block_types=("UpBlockSpatioTemporal", "CrossAttnUpBlockSpatioTemporal"),
        block_out_channels=(32, 64), addition_time_embed_dim=8, projection_class_embeddings_input_dim=24,
        layers_per_block=1, cross_attention_dim=32, num_attention_heads=(2, 4), num_frames=num_frames,
    ).save_pretrained(path / "unet")  # fmt: skip
    AutoencoderKLTemporalDecoder(
        block_out_channels=(32, 32), down_block_types=("DownEncoderBlock2D",) * 2, latent_channels=4,
        layers_per_block=1,
    ).save_pretrained(path / "vae")  # fmt: skip
    clip = CLIPVisionConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                            image_size=32, patch_size=8, projection_dim=32)  # fmt: skip
    CLIPVisionModelWithProjection(clip).save_pretrained(path / "image_encoder")

    (path / "feature_extractor").mkdir(parents=True, exist_ok=True)
    pre = {"image_mean": list(CLIP_MEAN), "image_std": list(CLIP_STD), "crop_size": 32}
    atomic_write_json(path / "feature_extractor" / "preprocessor_config.json", pre)
    atomic_write_json(path / "model_index.json", {"_class_name": "StableVideoDiffusionPipeline"})
    return path
