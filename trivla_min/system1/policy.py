"""The TriVLA policy (System 1 + pluggable condition encoders) and its public API.

One class, three ablations of the paper's Table 4 as configs (``variant``)::

    policy_only   cond = [CNN(s^static) ; CNN(s^wrist) ; W l_emb]          trained end to end
    s3            cond = policy_only + Q_p,  Q_p = VideoFormer(F_p^static, F_p^wrist)   (System 3)
    s2s3          cond = s3 + W Q_vl                                        (System 2 too)
    full          cond = [W Q_vl ; Q_p]: the paper's figure, no CNN and no sentence token
    a_{t..t+H-1} = DiT(Q_s, cond)  with K Euler steps of the flow head (trivla_min.system1.action_head)

Every conditioning token has width D (``width``). ``encoders`` lists which encoders build cond;
the variant sets the default (additive, so each system's gain is measured on top of the last);
the paper's full system, which has no separate image CNN, is the variant ``full``
(``encoders=("video", "vlm")``).
System 2 and 3 are frozen and live outside this module: they are attached with
:meth:`TriVLAPolicy.attach_sources` and never saved in the policy's checkpoint. Their outputs
may also come precomputed in the batch (keys ``F_p_static``, ``F_p_wrist``, ``Q_vl``): that is the
hook for a per-frame condition cache at training time.

Source interfaces (duck-typed; trivla_min.system1.standins has stand-ins with the same call
signatures, for tests and latency budgets only)::

    video.features(image uint8 (B, 3, H, W), instructions list[str]) -> F_p (B, T, C, H_p, W_p)
    vlm(static uint8 (B, 3, H, W), wrist uint8 (B, 3, H, W), instructions list[str])
        -> Q_vl (B, N, D_vl) or (Q_vl, mask (B, N) bool)       (trivla_min.system2.vlm.VLM returns both)

Public API (LeRobot-style): :meth:`reset`, :meth:`predict_action_chunk` -> (H, 4) un-normalised
actions clipped to [-1, 1], :meth:`select_action` -> (4,) (executes chunks, re-plans every
``n_action_steps``), :meth:`forward` (batch) -> loss.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from functools import lru_cache
from typing import ClassVar

import numpy as np
import torch
from torch import nn

from trivla_min.core.config import Presets, check_positive
from trivla_min.core.distributed import autocast
from trivla_min.core.images import random_shift, to_unit_range
from trivla_min.core.text import TextEncoder
from trivla_min.system1.action_head import DiTActionHead, DiTConfig
from trivla_min.system1.state_encoder import StateEncoder
from trivla_min.system1.video_former import VideoFormer, VideoFormerConfig

VARIANTS = {
    "policy_only": ("images", "instruction"),
    "s3": ("images", "instruction", "video"),
    "s2s3": ("images", "instruction", "video", "vlm"),
    # the paper's own System 1: Q_s, Q_vl and Q_p only (no image CNN, no extra sentence token;
    # the instruction reaches the policy through System 2's tokens and System 3's conditioning)
    "full": ("video", "vlm"),
}
ENCODERS = ("images", "instruction", "video", "vlm")
DROPPABLE = ("video", "vlm")  # the encoders condition dropout may replace by a null token (System 3, System 2)
VIEWS = ("static", "wrist")


def _head_sizes(preset: str, **changes) -> dict:
    """The action head's sizes of DiT preset ``preset`` that the policy does not set itself (the
    policy's width D is the head's width and its conditioning width)."""
    sizes = {k: v for k, v in DiTConfig.PRESETS[preset].items() if k not in ("width", "cond_dim")}
    return {**sizes, **changes}


@dataclass
class PolicyConfig(Presets):
    """Everything that defines a policy; saved with every checkpoint.

    ``head`` and ``video_former`` are the sub-configs' fields (resolved and checked at
    construction, so the saved config is complete). The policy decides three of them: the head's
    width and conditioning width are D (``width``), its embodiments (``embodiment``), and the Video
    Former's output width ``out_dim`` is D (the Video Former keeps its own width and projects)."""

    variant: str = "policy_only"  # policy_only | s3 | s2s3 (Table 4 of the paper) | full (the paper's figure)
    encoders: tuple[str, ...] = ()  # () = the variant's default; see VARIANTS
    embodiment: str = "sawyer"  # chooses the head's state/action encoder and decoder
    image_size: int = 64  # side of both views (the dataset's image_size)
    width: int = 128  # D of every conditioning token and of the head
    cnn_channels: tuple[int, ...] = (16, 32, 64, 128)  # stride-2 stages: 64 px -> 4 x 4 tokens per view
    instruction_dim: int = 384  # all-MiniLM-L6-v2 sentence embedding (trivla_min.core.text)
    vl_dim: int = 384  # width of Q_vl from System 2 (projected to D)
    n_action_steps: int = 5  # actions executed per chunk before re-planning; 5 >= 8, 10 on MT10 (docs/POLICY.md)
    shift_augment: int = 4  # random shift of +-k pixels at training (DrQ; diffusion_policy crops)
    # episodic context (an option, not the paper's code): the last k executed actions as one more
    # conditioning token, kept across the subtasks of a chain; 0 = none (docs/CHAINS.md)
    action_history: int = 0
    # condition dropout (an option, not the paper's code): at training, each sample's System 3
    # tokens (Q_p) and, independently, its System 2 tokens (Q_vl) are replaced by a learned null
    # token with this probability, so the head also learns to act without them; inference never
    # drops. 0 = none (the paper). docs/POLICY.md, "Condition dropout"
    condition_dropout: float = 0.0
    head: dict = field(default_factory=dict)  # DiTConfig fields (defaults: the cpu sizes)
    video_former: dict = field(default_factory=dict)  # VideoFormerConfig fields (defaults: the cpu sizes)

    # tiny: tests, seconds; cpu: trained here; paper: the published sizes (construct only): the
    # GR00T N1 head (16 blocks, width 1536) with TriVLA's chunk of 10, VPP's Video Former (width
    # 384), Eagle-2's 2048-wide tokens
    PRESETS: ClassVar[dict] = {
        "tiny": dict(width=32, cnn_channels=(8, 16, 16, 16), head=_head_sizes("tiny"),
                     video_former=VideoFormerConfig.PRESETS["tiny"]),
        "cpu": dict(),
        "paper": dict(width=1536, cnn_channels=(64, 128, 256, 512), vl_dim=2048, head=_head_sizes("paper", chunk=10),
                      video_former=VideoFormerConfig.PRESETS["paper"]),
    }  # fmt: skip

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise ValueError(f"PolicyConfig.variant must be one of {sorted(VARIANTS)}, got {self.variant!r}")
        self.encoders = tuple(self.encoders) or VARIANTS[self.variant]
        bad = [e for e in self.encoders if e not in ENCODERS]
        if bad:
            raise ValueError(f"PolicyConfig.encoders has unknown names {bad}; known: {ENCODERS}")
        if self.image_size % (2 ** len(self.cnn_channels)):
            raise ValueError(f"image_size {self.image_size} is not divisible by 2^{len(self.cnn_channels)}")
        check_positive(self, "width", "instruction_dim", "vl_dim", "n_action_steps")
        if not isinstance(self.action_history, int) or self.action_history < 0:
            raise ValueError(f"PolicyConfig.action_history must be an int >= 0, got {self.action_history!r}")
        if not (isinstance(self.condition_dropout, (int, float)) and 0 <= self.condition_dropout < 1):
            raise ValueError(f"PolicyConfig.condition_dropout must be in [0, 1), got {self.condition_dropout!r}")
        if self.condition_dropout and not set(DROPPABLE) & set(self.encoders):
            raise ValueError(f"PolicyConfig.condition_dropout needs a System 2/3 encoder {DROPPABLE}; "
                             f"{self.variant!r} has {self.encoders}")  # fmt: skip
        if not 0 <= self.shift_augment < self.image_size // 4:
            raise ValueError(
                f"PolicyConfig.shift_augment must be in [0, {self.image_size // 4}), got {self.shift_augment}"
            )
        # resolve sub-configs now so the saved config is complete and checked
        self.head = dict(vars(self.head_config()))
        self.video_former = dict(vars(self.video_former_config()))
        if self.n_action_steps > self.head["chunk"]:
            raise ValueError(f"n_action_steps {self.n_action_steps} exceeds the chunk H = {self.head['chunk']}")

    def head_config(self) -> DiTConfig:
        h = {"cond_dim": self.width, "width": self.width, "embodiments": (self.embodiment,), **dict(self.head)}
        h["embodiments"] = tuple(h["embodiments"])
        return DiTConfig(**h)

    def video_former_config(self) -> VideoFormerConfig:
        return VideoFormerConfig(**{**dict(self.video_former), "out_dim": self.width})


# ---------------------------------------------------------------------------------------------
# Condition encoders
# ---------------------------------------------------------------------------------------------


class ConvImageEncoder(nn.Module):
    """Both views through one small CNN: (B, 3, H, W) x 2 -> (B, 2 (H/8)(W/8), D) tokens."""

    def __init__(self, channels: tuple[int, ...], width: int, image_size: int):
        super().__init__()
        layers, c_in = [], 3
        for i, c in enumerate(channels):
            layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), nn.GroupNorm(min(8, c), c), nn.SiLU()]
            if i >= len(channels) - 2:  # one more 3x3 conv at the two coarsest stages (cheap there)
                layers += [nn.Conv2d(c, c, 3, padding=1), nn.GroupNorm(min(8, c), c), nn.SiLU()]
            c_in = c
        self.net = nn.Sequential(*layers)
        self.proj = nn.Conv2d(c_in, width, 1)
        side = image_size // 2 ** len(channels)
        self.pos = nn.Parameter(torch.randn(1, len(VIEWS), side * side, width) * 0.02)  # view + position

    def forward(self, static: torch.Tensor, wrist: torch.Tensor) -> torch.Tensor:
        b = static.shape[0]
        x = torch.cat([static, wrist], dim=0)  # (2B, 3, H, W) float
        f = self.proj(self.net(x)).flatten(2).transpose(1, 2)  # (2B, h w, D)
        f = f.view(2, b, *f.shape[1:]).transpose(0, 1) + self.pos  # (B, 2, h w, D)
        return f.flatten(1, 2)  # (B, 2 h w, D)


@lru_cache(maxsize=1)
def _text_encoder():
    return TextEncoder()


class InstructionEmbeddings:
    """Frozen MiniLM sentence embeddings l_emb (384,), cached per string (instructions repeat)."""

    def __init__(self):
        self._cache: dict[str, torch.Tensor] = {}

    def __call__(self, texts: list[str]) -> torch.Tensor:
        missing = sorted({t for t in texts if t not in self._cache})
        if missing:
            for t, e in zip(missing, _text_encoder().sentence_embedding(missing)):
                self._cache[t] = e
        return torch.stack([self._cache[t] for t in texts])  # (B, 384)


def video_features(src, static: torch.Tensor, wrist: torch.Tensor, texts: list[str], noise=None):
    """(F_p^static, F_p^wrist) from a System 3 source: one batched UNet pass over both views
    when the source has ``features_views`` (trivla_min.system3.video.VideoModel), else one call per view.
    ``noise``: None (the source's frozen x_{t'}, as at inference) or a torch.Generator for a fresh
    draw (the condition cache's augmented draws)."""
    kw = {} if noise is None else {"noise": noise}
    if hasattr(src, "features_views"):
        f = src.features_views({"static": static, "wrist": wrist}, texts, **kw)
        return f["static"], f["wrist"]
    return src.features(static, texts, **kw), src.features(wrist, texts, **kw)


# ---------------------------------------------------------------------------------------------
# The policy
# ---------------------------------------------------------------------------------------------


class TriVLAPolicy(nn.Module):
    """System 1 over pluggable condition encoders; see the module docstring for the API."""

    def __init__(self, config: PolicyConfig):
        super().__init__()
        self.config = cfg = config
        d = cfg.width
        self.head = DiTActionHead(cfg.head_config())
        self.state_encoder = StateEncoder(d, {cfg.embodiment: self.head.io[cfg.embodiment].state_dim})
        if "images" in cfg.encoders:
            self.image_encoder = ConvImageEncoder(tuple(cfg.cnn_channels), d, cfg.image_size)
        if "instruction" in cfg.encoders:
            self.instruction_proj = nn.Sequential(nn.Linear(cfg.instruction_dim, d), nn.LayerNorm(d))
        if "video" in cfg.encoders:
            self.video_former = VideoFormer(cfg.video_former_config())
        if "vlm" in cfg.encoders:
            self.vl_proj = nn.Sequential(nn.Linear(cfg.vl_dim, d), nn.LayerNorm(d))
        if cfg.action_history:  # k past actions and their validity flags -> one token
            a_dim = self.head.io[cfg.embodiment].action_dim
            self.history_encoder = nn.Sequential(nn.Linear(cfg.action_history * (a_dim + 1), d), nn.SiLU(),
                                                 nn.Linear(d, d), nn.LayerNorm(d))  # fmt: skip
        if cfg.condition_dropout:  # one learned null token per droppable source, broadcast over its tokens
            self.null_tokens = nn.ParameterDict({e: nn.Parameter(0.02 * torch.randn(1, 1, d))
                                                 for e in DROPPABLE if e in cfg.encoders})  # fmt: skip
        self._history: deque = deque(maxlen=max(1, cfg.action_history))  # executed actions, normalised
        self.instructions = InstructionEmbeddings()
        self.sources: dict = {}  # frozen System 2 / 3, NOT registered (not in the state dict)
        self.state_norm = None  # dataset.Normalizer for q_t and actions, set by training / loading
        self.action_norm = None
        self.generator = torch.Generator().manual_seed(0)  # on the CPU by design: same noise on any device
        self.compute_dtype = "float32"  # inference precision; "bfloat16" = autocast (trivla_min.core.distributed)
        self._queue: deque = deque()

    # -- wiring ----------------------------------------------------------------------------

    def attach_sources(self, video=None, vlm=None) -> TriVLAPolicy:
        """Plug in System 3 (``video.features``) and System 2 (``vlm(...)``); frozen, eval mode."""
        for name, src in (("video", video), ("vlm", vlm)):
            if src is not None:
                if isinstance(src, nn.Module):
                    src.eval()
                self.sources[name] = src
        return self

    @property
    def device(self) -> torch.device:
        """Where the policy's weights are (inputs are moved there; results come back to the CPU)."""
        return self.head.pos.device

    def set_normalizers(self, state_norm, action_norm) -> None:
        self.state_norm, self.action_norm = state_norm, action_norm

    # -- conditioning ------------------------------------------------------------------------

    def encode(self, batch: dict, train: bool = False):
        """batch -> (Q_s (B, 1, D), cond (B, N, D), cond mask (B, N) bool or None). Keys: static,
        wrist uint8 (B, 3, H, W), state (B, 4) normalised, instruction list[str]; optional
        precomputed F_p_static, F_p_wrist (B, T, C, H_p, W_p), Q_vl (B, N, D_vl), Q_vl_mask."""
        cfg = self.config
        tokens, masks = [], []  # masks[i]: None or (B, N_i) bool, for variable-length Q_vl
        static, wrist = batch["static"], batch["wrist"]
        dev = static.device
        if "images" in cfg.encoders:
            s, w = to_unit_range(static), to_unit_range(wrist)
            if train and cfg.shift_augment:
                shift = batch.get("shift")  # (B, 2 views, 2) offsets drawn for the global batch
                s = random_shift(s, cfg.shift_augment, self.generator, None if shift is None else shift[:, 0])
                w = random_shift(w, cfg.shift_augment, self.generator, None if shift is None else shift[:, 1])
            tokens.append(self.image_encoder(s, w))
            masks.append(None)
        if "instruction" in cfg.encoders:
            emb = self.instructions(list(batch["instruction"])).to(dev)  # W l_emb; MiniLM runs on the CPU
            tokens.append(self.instruction_proj(emb).unsqueeze(1))
            masks.append(None)
        if "video" in cfg.encoders:  # Q_p = VideoFormer(F_p^static, F_p^wrist)
            if "F_p_static" in batch:
                f_static, f_wrist = batch["F_p_static"], batch["F_p_wrist"]
            else:
                with torch.no_grad():
                    f_static, f_wrist = video_features(self._source("video"), static, wrist, list(batch["instruction"]))
            q_p = self.video_former(f_static, f_wrist)
            tokens.append(self._dropped(q_p, "video", batch, train))
            masks.append(None)
        if "vlm" in cfg.encoders:  # W Q_vl
            if "Q_vl" in batch:
                q_vl, vl_mask = batch["Q_vl"], batch.get("Q_vl_mask")
            else:
                with torch.no_grad():
                    q_vl = self._source("vlm")(static, wrist, list(batch["instruction"]))
                q_vl, vl_mask = q_vl if isinstance(q_vl, tuple) else (q_vl, None)  # VLM returns (Q_vl, mask)
            tokens.append(self._dropped(self.vl_proj(q_vl.to(dev).float()), "vlm", batch, train))
            masks.append(None if vl_mask is None else vl_mask.to(dev))
        if cfg.action_history:
            tokens.append(self._history_token(batch, dev))
            masks.append(None)
        q_s = self.state_encoder(batch["state"].float(), cfg.embodiment)
        cond = torch.cat(tokens, dim=1)
        if not any(m is not None for m in masks):
            return q_s, cond, None
        full = [torch.ones(t.shape[:2], dtype=torch.bool, device=dev) if m is None else m.bool()
                for t, m in zip(tokens, masks)]  # fmt: skip
        return q_s, cond, torch.cat(full, dim=1)

    def _dropped(self, tok: torch.Tensor, name: str, batch: dict, train: bool) -> torch.Tensor:
        """``tok`` (B, N, D) with the samples drawn for condition dropout replaced by the null
        token of ``name``; unchanged unless training with ``condition_dropout`` > 0. The draw is
        the batch's ``cond_drop`` (B, len(DROPPABLE)) bool (train.step_draws, for the global batch),
        else the policy's generator."""
        p = self.config.condition_dropout
        if not (train and p):
            return tok
        drop = batch.get("cond_drop")
        d = drop[:, DROPPABLE.index(name)] if drop is not None else torch.rand(len(tok), generator=self.generator) < p
        return torch.where(d.to(tok.device)[:, None, None], self.null_tokens[name].to(tok.dtype).expand_as(tok), tok)

    def _history_token(self, batch: dict, dev) -> torch.Tensor:
        """(B, 1, D) from past_actions (B, k, D_a) normalised and past_mask (B, k) bool."""
        if "past_actions" not in batch or "past_mask" not in batch:
            raise KeyError(f"action_history = {self.config.action_history} needs 'past_actions' and 'past_mask' in "
                           "the batch (DemoWindows with WindowConfig(history=k))")  # fmt: skip
        past, valid = batch["past_actions"].to(dev).float(), batch["past_mask"].to(dev).float()
        if past.shape[1] != self.config.action_history:
            raise ValueError(
                f"past_actions holds {past.shape[1]} actions, the policy takes {self.config.action_history}"
            )
        x = torch.cat([past * valid[..., None], valid[..., None]], dim=-1).flatten(1)
        return self.history_encoder(x).unsqueeze(1)

    def _source(self, name: str):
        if name not in self.sources:
            what = {"video": "System 3 (video.features)", "vlm": "System 2 (vlm)"}[name]
            raise RuntimeError(
                f"variant {self.config.variant!r} needs {what}: call policy.attach_sources({name}=...) "
                f"or put its precomputed outputs in the batch"
            )
        return self.sources[name]

    # -- training ----------------------------------------------------------------------------

    def forward(self, batch: dict) -> torch.Tensor:
        """Flow-matching loss of a training batch (DemoWindows items, normalised actions)."""
        q_s, cond, cond_mask = self.encode(batch, train=self.training)
        return self.head.loss(
            batch["actions"].float(), q_s, cond, cond_mask, action_mask=batch.get("action_mask"),
            embodiment=self.config.embodiment, generator=self.generator, noise=batch.get("noise"),
            tau=batch.get("tau"), denominator=batch.get("loss_denominator"),
        )  # fmt: skip

    # -- inference ---------------------------------------------------------------------------

    def reset(self, seed: int | None = None, new_episode: bool = True) -> None:
        """Start an episode: empty the action queue; ``seed`` seeds the flow noise. With
        ``new_episode=False`` (the next subtask of a chain, in the same scene) the executed-action
        history is kept, as the robot's past in that scene."""
        self._queue.clear()
        if new_episode:
            self._history.clear()
        if seed is not None:
            self.generator.manual_seed(int(seed))

    def _check_obs(self, obs: dict) -> None:
        s = self.config.image_size
        for key in VIEWS:
            if key not in obs:
                raise KeyError(f"observation is missing {key!r} (keys: {sorted(obs)})")
            a = obs[key]
            if not isinstance(a, np.ndarray) or a.dtype != np.uint8 or a.shape != (s, s, 3):
                got = f"{getattr(a, 'dtype', type(a).__name__)} {getattr(a, 'shape', '')}"
                raise ValueError(f"observation {key!r}: expected uint8 ({s}, {s}, 3), got {got}")
        if "state" not in obs:
            raise KeyError(f"observation is missing 'state' (keys: {sorted(obs)})")
        st = obs["state"]
        dim = self.state_encoder.state_dims[self.config.embodiment]
        if not isinstance(st, np.ndarray) or st.dtype != np.float32 or st.shape != (dim,):
            got = f"{getattr(st, 'dtype', type(st).__name__)} {getattr(st, 'shape', '')}"
            raise ValueError(f"observation 'state': expected float32 ({dim},), got {got}")

    @torch.no_grad()
    def predict_action_chunk(self, obs: dict, instruction: str | None = None) -> np.ndarray:
        """One chunk a_{t..t+H-1} (H, D_a): un-normalised, clipped to [-1, 1]."""
        self._check_obs(obs)
        instruction = instruction if instruction is not None else obs.get("instruction")
        if not isinstance(instruction, str) or not instruction.strip():
            raise ValueError(f"instruction must be a non-empty string, got {instruction!r}")
        if self.state_norm is None or self.action_norm is None:
            raise RuntimeError("policy has no normalisation statistics: train it or load a checkpoint")
        was_training = self.training
        self.eval()
        dev = self.device
        state = torch.as_tensor(self.state_norm.normalize(obs["state"]), dtype=torch.float32)[None].to(dev)
        batch = {
            "static": torch.from_numpy(np.ascontiguousarray(obs["static"].transpose(2, 0, 1)))[None].to(dev),
            "wrist": torch.from_numpy(np.ascontiguousarray(obs["wrist"].transpose(2, 0, 1)))[None].to(dev),
            "state": state,
            "instruction": [instruction],
        }
        if self.config.action_history:
            batch.update({k: v.to(dev) for k, v in self._past().items()})

        with autocast(dev, self.compute_dtype):
            q_s, cond, cond_mask = self.encode(batch)
            a = self.sample_actions(q_s, cond, cond_mask)
        self.train(was_training)
        a = self.action_norm.unnormalize(a[0].float().cpu().numpy())  # to the CPU before NumPy
        return np.clip(a, -1.0, 1.0).astype(np.float32)

    def sample_actions(self, q_s: torch.Tensor, cond: torch.Tensor, cond_mask: torch.Tensor | None) -> torch.Tensor:
        """a_{t..t+H-1} (B, H, D_a), normalised: K Euler steps of the head from eps ~ N(0, I), drawn
        from the policy's generator."""
        emb = self.config.embodiment
        noise = self.head.initial_noise(cond.shape[0], emb, self.generator, cond.device)
        return self.head.sample(q_s, cond, cond_mask, emb, noise=noise)

    def _past(self) -> dict:
        """past_actions (1, k, D_a) and past_mask (1, k) of the actions executed since the episode
        began (oldest first, right-aligned as DemoWindows has them)."""
        k, have = self.config.action_history, list(self._history)
        a_dim = self.head.io[self.config.embodiment].action_dim
        past, valid = torch.zeros(1, k, a_dim), torch.zeros(1, k, dtype=torch.bool)
        if have:
            past[0, k - len(have) :] = torch.as_tensor(np.stack(have), dtype=torch.float32)
            valid[0, k - len(have) :] = True
        return {"past_actions": past, "past_mask": valid}

    def select_action(self, obs: dict, instruction: str | None = None) -> np.ndarray:
        """The next action (D_a,): pops the current chunk; re-plans every ``n_action_steps``. The
        action returned is taken as executed: with ``action_history`` it joins the history."""
        if not self._queue:
            chunk = self.predict_action_chunk(obs, instruction)
            self._queue.extend(chunk[: self.config.n_action_steps])
        action = self._queue.popleft()
        if self.config.action_history:
            self._history.append(self.action_norm.normalize(action).astype(np.float32))
        return action
