"""The policy as evaluation and the benchmarks run it: :class:`TriVLAPolicy` plus traced inference
and a latency timer, both wrapped around the model from outside.

Tracing wraps the model from outside, here: ``DeployedPolicy.set_tracing(True)`` runs the head's
K Euler steps, the Video Former and System 2/3 (ours: :class:`TracedVLM`, :class:`TracedVideoModel`)
as frozen TorchScript graphs (trivla_min.core.tracing: one per input shape, each checked against
the eager module on its first call), in eval mode and float32 only (training and bfloat16 run
eagerly). The same actions, less per-operator overhead (docs/POLICY.md, "Traced inference").
Weights are frozen into the graphs, so ``load_state_dict`` and ``attach_sources`` trace again.

Timing: ``policy.timer`` (trivla_min.system1.latency.Timer) records, while enabled, each
``predict_action_chunk`` ("chunk") and its parts: the image encoder, the instruction (l_emb and
W), System 3, the Video Former, System 2, the state encoder, the history token and the head's K
Euler steps ("head"), each with CUDA synchronised at its ends; forward hooks and wrappers, so
the policy's code is untouched.

    policy = load_policy_with_sources(run)     # a DeployedPolicy (trivla_min.system1.checkpoint)
    policy.set_tracing(True)                   # then predict_action_chunk / select_action as usual
"""

from __future__ import annotations

import torch
from torch import nn

from trivla_min.core.tracing import TracedCall
from trivla_min.system1.latency import Timer
from trivla_min.system1.policy import TriVLAPolicy
from trivla_min.system2.vlm import VLM
from trivla_min.system3.video import VideoModel, per_view


class TracedVLM:
    """``VLM.__call__`` for inference with the vision tower (:meth:`VLM.encode_images`) and the LM
    (:meth:`VLM.run_lm`) run as frozen traces (one graph per sequence length); the sequence is
    built eagerly. The LM's graph is of an unpadded sequence (one instruction, as at inference):
    a padded batch runs the LM eagerly."""

    def __init__(self, vlm: VLM):
        self.vlm, self.cfg = vlm, vlm.cfg
        self.images = TracedCall(vlm, "system2 vision", method="encode_images")
        self.layers = TracedCall(vlm, "system2 LM", method="run_lm")

    def __call__(self, static: torch.Tensor, wrist: torch.Tensor, instructions: list[str]):
        e, mask = self.vlm.embed(self.images(static, wrist), instructions)
        lm = self.layers if bool(mask.all()) else self.vlm.run_lm
        return lm(e, mask).float(), mask


class _OnePass(nn.Module):
    """:meth:`VideoModel.features` with the frozen noise, on tensors only (images uint8 (B, 3, H, W),
    l_emb tokens (B, L, D) and mask (B, L) -> F_p): the form a trace takes."""

    def __init__(self, model: VideoModel):
        super().__init__()
        self.model = model

    def forward(self, images: torch.Tensor, ctx: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return self.model.features(images, (ctx, mask))


class TracedVideoModel:
    """``VideoModel.features_views`` for inference with the one UNet pass (autoencoder, UNet to the
    last feature block, interpolation) run as a frozen trace (one graph per instruction length);
    l_emb is looked up eagerly. Fresh noise draws (``noise`` given) run the module itself."""

    def __init__(self, model: VideoModel):
        self.model, self.cfg = model, model.cfg
        self.graph = TracedCall(_OnePass(model), "system3")

    def features_views(self, views: dict[str, torch.Tensor], texts, noise=None) -> dict[str, torch.Tensor]:
        if noise is not None:
            return self.model.features_views(views, texts, noise=noise)
        images, ctx, mask = self.model.views_inputs(views, texts)
        return per_view(views, self.graph(images, ctx, mask))


class _TimedSource:
    """A System 2/3 source whose one call per chunk (``vlm(...)``, or ``features_views``: both
    views at once, one call per view for a source without it) is timed as one section."""

    def __init__(self, src, timer: Timer, name: str):
        self.src, self.timer, self.name = src, timer, name

    def __call__(self, *args, **kw):
        with self.timer.section(self.name):
            return self.src(*args, **kw)

    def features_views(self, views: dict, texts, **kw) -> dict:
        with self.timer.section(self.name):
            if hasattr(self.src, "features_views"):
                return self.src.features_views(views, texts, **kw)
            return {k: self.src.features(v, texts, **kw) for k, v in views.items()}

    def __getattr__(self, attr: str):
        return getattr(self.src, attr)


class _TimedCall:
    """``fn`` whose calls begin section ``name`` of ``timer`` (a module's forward hook ends it)."""

    def __init__(self, fn, timer: Timer, name: str):
        self.fn, self.timer, self.name = fn, timer, name

    def __call__(self, *args, **kw):
        self.timer.begin(self.name)
        return self.fn(*args, **kw)

    def __getattr__(self, attr: str):
        return getattr(self.fn, attr)


def traced_source(src):
    """The traced form of a System 2/3 source of ours; any other source (Hugging Face, stand-ins) as it is."""
    if isinstance(src, VLM):
        return TracedVLM(src)
    if isinstance(src, VideoModel):
        return TracedVideoModel(src)
    return src


SECTIONS = {"video": "system3", "vlm": "system2"}  # the timer's names of the sources' sections
HOOKED = ("image_encoder", "video_former", "state_encoder", "history_encoder")  # modules timed by their name


class DeployedPolicy(TriVLAPolicy):
    """:class:`TriVLAPolicy` with :meth:`set_tracing` and ``timer`` (module docstring); the same
    math and weights."""

    def __init__(self, config):
        super().__init__(config)
        self.graphs: dict | None = None  # traced inference (set_tracing); None = eager
        self._traced = False  # True inside predict_action_chunk while the graphs are in use
        self.timer = Timer()
        for name in HOOKED:
            if hasattr(self, name):
                self.timer.hook(getattr(self, name), "history" if name == "history_encoder" else name)
        if "instruction" in config.encoders:  # from the l_emb lookup to the end of W l_emb
            self.instructions = _TimedCall(self.instructions, self.timer, "instruction")
            self.timer.hook(self.instruction_proj, "instruction", begin=False)

    def set_tracing(self, on: bool = True) -> DeployedPolicy:
        """Traced inference on (module docstring) or off; returns the policy."""
        self.graphs = None
        if not on:
            return self
        cfg = self.config
        names = ("q_s", "cond", "cond_mask", "noise")
        self.graphs = {"head": TracedCall(self.head, "head", method="sample", names=names, embodiment=cfg.embodiment)}
        if "video" in cfg.encoders:
            self.graphs["video_former"] = TracedCall(self.video_former, "video former")
        for name, src in self.sources.items():
            self.graphs[name] = traced_source(src)
        return self

    def predict_action_chunk(self, obs: dict, instruction: str | None = None):
        with self.timer.section("chunk"):
            return self._predict(obs, instruction)

    def _predict(self, obs: dict, instruction: str | None):
        # the graphs serve inference only: an eval-mode float32 policy's predict_action_chunk
        if self.graphs is None or self.training or self.compute_dtype != "float32":
            return super().predict_action_chunk(obs, instruction)
        vf = self.graphs.get("video_former")
        self._traced = True
        if vf is not None:  # the policy calls self.video_former(...): its graph, for this call only
            self.video_former.forward = vf
        try:
            return super().predict_action_chunk(obs, instruction)
        finally:
            self._traced = False
            if vf is not None:
                del self.video_former.forward  # the class's forward again

    def _source(self, name: str):
        src = super()._source(name)
        src = self.graphs.get(name, src) if self._traced else src
        return _TimedSource(src, self.timer, SECTIONS[name]) if self.timer.enabled else src

    def sample_actions(self, q_s, cond, cond_mask):
        with self.timer.section("head"):
            if not self._traced:
                return super().sample_actions(q_s, cond, cond_mask)
            noise = self.head.initial_noise(cond.shape[0], self.config.embodiment, self.generator, cond.device)
            return self.graphs["head"](q_s, cond, cond_mask, noise)

    def attach_sources(self, video=None, vlm=None) -> DeployedPolicy:
        super().attach_sources(video=video, vlm=vlm)
        return self.set_tracing(self.graphs is not None)  # the new sources' graphs

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        out = super().load_state_dict(state_dict, strict=strict, assign=assign)
        self.set_tracing(self.graphs is not None)  # graphs hold the old weights
        return out
