"""The flow-matching convention (trivla_min.system1.flow) and the DiT head / Video Former contracts."""

from __future__ import annotations

import pytest
import torch

from trivla_min.core.utils import torch_threads
from trivla_min.system1 import flow
from trivla_min.system1.action_head import DiTActionHead, DiTConfig
from trivla_min.system1.video_former import VideoFormer, VideoFormerConfig


@pytest.fixture(autouse=True)
def _one_thread():
    # two intra-op threads on a shared, busy 2-core machine spin-wait: 10-100x slower
    with torch_threads(1):
        yield


def test_interpolant_hits_its_endpoints():
    g = torch.Generator().manual_seed(0)
    a, eps = torch.randn(3, 10, 4, generator=g), torch.randn(3, 10, 4, generator=g)
    torch.testing.assert_close(flow.interpolate(a, eps, torch.zeros(3)), eps)  # tau = 0: noise
    torch.testing.assert_close(flow.interpolate(a, eps, torch.ones(3)), a)  # tau = 1: data


def test_target_velocity_is_the_time_derivative_of_the_path():
    g = torch.Generator().manual_seed(1)
    a, eps = torch.randn(2, 10, 4, generator=g), torch.randn(2, 10, 4, generator=g)
    tau, h = torch.tensor([0.3, 0.7]), 1e-3
    fd = (flow.interpolate(a, eps, tau + h) - flow.interpolate(a, eps, tau - h)) / (2 * h)
    torch.testing.assert_close(fd, flow.target_velocity(a, eps), atol=1e-3, rtol=1e-3)


def test_constant_velocity_field_integrates_exactly():
    x0, c = torch.randn(4, 10, 4), torch.randn(1, 10, 4)
    for k in (1, 4, 7):
        x1 = flow.euler_integrate(lambda x, tau: c.expand_as(x), x0, k)
        torch.testing.assert_close(x1, x0 + c)


def test_euler_with_true_velocity_reaches_the_data():
    # along a straight path v = a - eps is constant, so Euler from eps lands exactly on a
    a, eps = torch.randn(5, 10, 4), torch.randn(5, 10, 4)
    torch.testing.assert_close(flow.euler_integrate(lambda x, tau: a - eps, eps, 4), a)


def test_euler_time_grid_runs_from_noise_to_data():
    seen = []
    flow.euler_integrate(lambda x, tau: seen.append(float(tau[0])) or torch.zeros_like(x), torch.zeros(1, 2), 4)
    assert seen == [0.0, 0.25, 0.5, 0.75]
    with pytest.raises(ValueError, match="Euler steps"):
        flow.euler_times(0)


def test_loss_is_zero_for_the_true_velocity_and_respects_the_mask():
    a, eps = torch.randn(2, 10, 4), torch.randn(2, 10, 4)
    assert flow.flow_matching_loss(a - eps, a, eps).item() == 0.0
    mask = torch.ones(2, 10, dtype=torch.bool)
    mask[:, 5:] = False
    v = a - eps
    v[:, 5:] += 100.0  # errors on padded steps do not count
    assert flow.flow_matching_loss(v, a, eps, mask).item() == 0.0
    assert flow.flow_matching_loss(v, a, eps).item() > 1.0


def test_tau_sampling_law():
    tau = flow.sample_tau(200_000, torch.Generator().manual_seed(0))
    assert 0.0 <= tau.min() and tau.max() <= 1.0
    # u ~ Beta(1.5, 1) has mean 0.6, so tau = (0.999 - u) / 0.999 has mean about 0.399
    assert abs(tau.mean().item() - (0.999 - 0.6) / 0.999) < 0.01
    assert (tau < 0.5).float().mean() > 0.5  # leans to the noisy end


def _head(**kw) -> DiTActionHead:
    torch.manual_seed(0)
    return DiTActionHead(DiTConfig.preset("tiny", **kw)).eval()


def test_head_shapes_and_kv_cache_matches_recomputation():
    head = _head()
    b, cond = 3, torch.randn(3, 7, 32)
    q_s = torch.randn(b, 1, 32)
    x, tau = torch.randn(b, 10, 4), torch.rand(b)
    cache = head.condition(cond)
    v = head.velocity(x, tau, q_s, cache)
    assert v.shape == (b, 10, 4)
    # the cached keys/values give the same velocity as fresh ones at every step
    torch.testing.assert_close(v, head.velocity(x, tau, q_s, head.condition(cond)))
    noise = torch.randn(b, 10, 4)
    out = head.sample(q_s, cond, noise=noise)
    manual = flow.euler_integrate(lambda x, t: head.velocity(x, t, q_s, head.condition(cond)), noise, 4)
    torch.testing.assert_close(out, manual)


def test_head_depends_on_condition_and_mask():
    head = _head()
    for p in head.parameters():  # adaLN-Zero starts as identity; perturb so the test can fail
        torch.nn.init.normal_(p, std=0.2)
    q_s, x, tau = torch.randn(2, 1, 32), torch.randn(2, 10, 4), torch.rand(2)
    c1, c2 = torch.randn(2, 6, 32), torch.randn(2, 6, 32)
    v1, v2 = head.velocity(x, tau, q_s, head.condition(c1)), head.velocity(x, tau, q_s, head.condition(c2))
    assert (v1 - v2).abs().max() > 1e-4
    mask = torch.ones(2, 6, dtype=torch.bool)
    mask[:, 3:] = False
    c3 = c1.clone()
    c3[:, 3:] = 99.0  # masked-out tokens change nothing
    torch.testing.assert_close(
        head.velocity(x, tau, q_s, head.condition(c1, mask)), head.velocity(x, tau, q_s, head.condition(c3, mask))
    )


def test_head_loss_trains_on_a_fixed_chunk():
    head = _head()
    head.train()
    opt = torch.optim.Adam(head.parameters(), lr=3e-3)
    a, cond, q_s = torch.rand(16, 10, 4) * 2 - 1, torch.randn(16, 5, 32), torch.randn(16, 1, 32)
    losses = []
    for _ in range(40):  # the same (eps, tau) every step: a fixed regression target
        loss = head.loss(a, q_s, cond, generator=torch.Generator().manual_seed(0))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.3 * losses[0]


def test_head_errors_name_the_problem():
    head = _head()
    with pytest.raises(ValueError, match=r"x must be \(B, 10, 4\)"):
        head.velocity(torch.randn(2, 9, 4), torch.rand(2), torch.randn(2, 1, 32), head.condition(torch.randn(2, 3, 32)))
    with pytest.raises(ValueError, match="cond must be"):
        head.condition(torch.randn(2, 3, 31))
    with pytest.raises(KeyError, match="embodiment 'franka'"):
        head.sample(None, torch.randn(2, 3, 32), embodiment="franka")
    with pytest.raises(ValueError, match="Q_s must be"):
        head.sample(torch.randn(2, 1, 31), torch.randn(2, 3, 32))
    with pytest.raises(ValueError, match="divisible"):
        DiTConfig(width=30, heads=4)
    with pytest.raises(ValueError, match="unknown embodiments"):
        DiTConfig(embodiments=("franka",))


def test_paper_preset_constructs():
    cfg = DiTConfig.preset("paper")
    assert (cfg.width, cfg.blocks, cfg.chunk) == (1536, 16, 16)


def test_video_former_shapes_and_frame_locality():
    torch.manual_seed(0)
    cfg = VideoFormerConfig.preset("tiny")  # T=2 frames, L=2 queries, C=8, 4x4
    vf = VideoFormer(cfg).eval()
    fs, fw = torch.randn(3, 2, 8, 4, 4), torch.randn(3, 2, 8, 4, 4)
    q_p = vf(fs, fw)
    assert q_p.shape == (3, cfg.frames * cfg.queries, cfg.width)
    # batch elements are independent
    torch.testing.assert_close(vf(fs[:1], fw[:1]), q_p[:1])
    # changing frame 1's features changes Q_p (both frames mix through temporal attention)
    fs2 = fs.clone()
    fs2[:, 1] += 1.0
    assert (vf(fs2, fw) - q_p).abs().max() > 1e-4
    with pytest.raises(ValueError, match=r"F_p\^wrist must be"):
        vf(fs, torch.randn(3, 2, 8, 5, 5))
    # a Video Former narrower than the policy projects its tokens to the policy's width
    wide = VideoFormer(VideoFormerConfig.preset("tiny", out_dim=48)).eval()
    assert wide(fs, fw).shape == (3, cfg.frames * cfg.queries, 48)


def test_video_former_without_temporal_mixing_is_frame_local():
    # with one layer the spatial block of frame 0 sees only frame 0; the temporal block then
    # mixes. Zeroing the temporal output projection makes Q_p[frame 0] independent of frame 1.
    torch.manual_seed(0)
    vf = VideoFormer(VideoFormerConfig.preset("tiny")).eval()
    for layer in vf.layers:
        torch.nn.init.zeros_(layer.temporal.out.weight)
        torch.nn.init.zeros_(layer.temporal.out.bias)
    fs, fw = torch.randn(1, 2, 8, 4, 4), torch.randn(1, 2, 8, 4, 4)
    fs2 = fs.clone()
    fs2[:, 1] += 3.0
    nq = vf.cfg.queries
    torch.testing.assert_close(vf(fs, fw)[:, :nq], vf(fs2, fw)[:, :nq])
    assert (vf(fs, fw)[:, nq:] - vf(fs2, fw)[:, nq:]).abs().max() > 1e-4
