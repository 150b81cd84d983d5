"""Traced inference (trivla_min.core.tracing): the graphs give the modules' outputs, one graph per
input signature, and a graph that differs from its module is caught and replaced by the module."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from trivla_min.core.tracing import TracedCall
from trivla_min.data.dataset import Normalizer
from trivla_min.system1.deploy import DeployedPolicy
from trivla_min.system1.policy import PolicyConfig
from trivla_min.system2.vlm import VLM, VLMConfig
from trivla_min.system3 import video


class _Toy(nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(4, 3)

    def forward(self, x, mask=None):
        y = self.lin(x)
        return y if mask is None else y * mask[..., None]


def test_traced_call_matches_the_module_with_one_graph_per_signature():
    torch.manual_seed(0)
    m = _Toy().eval()
    fast = TracedCall(m, "toy", names=("x", "mask"))
    for n in (5, 7, 5):
        x = torch.randn(2, n, 4)
        torch.testing.assert_close(fast(x, None), m(x))
    mask = torch.tensor([[1.0, 0.0, 1.0, 1.0, 0.0]] * 2)
    x = torch.randn(2, 5, 4)
    torch.testing.assert_close(fast(x, mask), m(x, mask))
    assert len(fast.graphs) == 3 and fast.failed is None  # (5, None), (7, None), (5, mask)
    graph = next(iter(fast.graphs.values()))
    assert isinstance(graph, torch.jit.ScriptModule)


class _Drifting(nn.Module):
    """Each call scales by its call number: a trace freezes one number, so the graph is wrong."""

    def __init__(self):
        super().__init__()
        self.calls = 0

    def forward(self, x):
        self.calls += 1
        return x * float(self.calls)


def test_a_graph_that_differs_from_its_module_is_replaced_by_the_module():
    m = _Drifting()
    fast = TracedCall(m, "drifting")
    x = torch.ones(3)
    with pytest.warns(RuntimeWarning, match="traced drifting: .*differs .*running it eagerly"):
        first = fast(x)
    assert torch.equal(first, torch.ones(3))  # the eager result of the first call
    assert fast.failed and not fast.graphs
    again = fast(x)
    assert torch.equal(again, torch.full((3,), float(m.calls)))  # the module runs from then on


def _norm():
    return Normalizer(np.full(4, -1, np.float32), np.ones(4, np.float32))


def _obs(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {"static": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
            "wrist": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
            "state": rng.uniform(-1, 1, 4).astype(np.float32)}  # fmt: skip


@pytest.mark.parametrize("variant", ["s2s3", "full"])
def test_traced_policy_gives_the_eager_actions(variant):
    torch.manual_seed(0)
    vm = video.VideoModel(video.VideoConfig.preset("tiny")).eval()
    vlm = VLM(VLMConfig.preset("tiny")).eval()
    f = vm.features(torch.zeros(1, 3, 64, 64, dtype=torch.uint8), ["x"])
    vf = {"frames": f.shape[1], "feature_channels": f.shape[2], "feature_size": f.shape[3]}
    p = DeployedPolicy(PolicyConfig.preset("tiny", variant=variant, video_former=vf, vl_dim=vlm.cfg.lm_width))
    p.attach_sources(video=vm, vlm=vlm).eval()
    p.set_normalizers(_norm(), _norm())
    cases = [
        (_obs(0), "open the drawer"),
        (_obs(1), "push the puck to the goal position"),
        (_obs(2), "open the drawer"),
    ]
    eager = []
    for i, (obs, text) in enumerate(cases):
        p.reset(seed=i)
        eager.append(p.predict_action_chunk(obs, text))
    p.set_tracing(True)
    for i, (obs, text) in enumerate(cases):
        p.reset(seed=i)
        np.testing.assert_allclose(p.predict_action_chunk(obs, text), eager[i], atol=1e-5)
    g = p.graphs
    assert not any(c.failed for c in (g["head"], g["video_former"], g["video"].graph, g["vlm"].layers))
    assert len(g["vlm"].layers.graphs) == 2 and len(g["video"].graph.graphs) == 2  # two instruction lengths
    p.set_tracing(False)
    p.reset(seed=0)
    np.testing.assert_allclose(p.predict_action_chunk(*cases[0]), eager[0], atol=0)  # eager again
    assert "forward" not in vars(p.video_former)  # the graph served the traced calls only


@pytest.mark.parametrize("trace", [False, True])
def test_timer_times_each_part_once_per_chunk_from_outside(trace):
    from trivla_min.system1.standins import RandomVideoFeatures

    vlm = VLM(VLMConfig.preset("tiny")).eval()
    vm = RandomVideoFeatures(frames=2, channels=8, size=4)  # features() only: timed as one call too
    vf = {"frames": 2, "feature_channels": 8, "feature_size": 4}
    cfg = PolicyConfig.preset("tiny", variant="s2s3", video_former=vf, vl_dim=vlm.cfg.lm_width, action_history=2)
    p = DeployedPolicy(cfg).attach_sources(video=vm, vlm=vlm).eval().set_tracing(trace)
    p.set_normalizers(_norm(), _norm())
    p.predict_action_chunk(_obs(0), "open the drawer")  # untimed (and traced)
    assert not p.timer.samples
    p.timer.enabled = True
    for _ in range(2):
        p.predict_action_chunk(_obs(0), "open the drawer")
    parts = ["image_encoder", "instruction", "system3", "video_former", "system2", "history", "state_encoder",
             "head", "chunk"]  # fmt: skip
    assert sorted(p.timer.samples) == sorted(parts)
    assert all(len(v) == 2 and min(v) > 0 for v in p.timer.samples.values())
    assert sum(p.timer.samples[k][0] for k in parts[:-1]) < p.timer.samples["chunk"][0]
