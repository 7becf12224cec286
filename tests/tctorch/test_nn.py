"""tctorch.nn: reprojection, the tensor-alpha accumulation step and the recurrent cache.

Truth three ways: the stateful ReprojectionCache and a per-pixel loop as references, properties
(alpha = 1 gives the sample, two windows with a carried state equal one long window, truncation
cuts the gradient), bad input; plus float64 gradcheck, the meta device, CUDA where present and
torch.compile.
"""

from __future__ import annotations

import pytest
import torch
from torch import nn

from tctorch import FrameStream, GBuffer, ReprojectionCache, reproject
from tctorch.core.accumulate import AccumulateSettings
from tctorch.core.errors import DTypeError, SettingsError, ShapeError
from tctorch.core.reproject import ReprojectSettings
from tctorch.nn import (
    AlphaAccumulation,
    CacheState,
    CacheStep,
    HistoryReprojection,
    RecurrentCache,
    accumulate_step,
    as_gbuffer,
    gbuffer_window,
    recurrent_cache,
    reproject_history,
)

from analytic import camera_at, default_scene
from conftest import assert_close

DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(),
                                                                 reason="no CUDA device"))]
NO_TESTS = ReprojectSettings(depth=False, normal=False, object_id=False)  # motion, bounds and hits only


def _sequence(t_len=4, w=16, h=12, dtype=torch.float64):
    """A moving camera over the analytic scene: ``t_len`` G-buffers (B = 1) with exact motion."""
    sc = default_scene()
    cams = [camera_at((0.15 * k, -1.0 - 0.05 * k, 0.1 * k), (0.1 * k, 0.0, 8.0), w, h) for k in range(-1, t_len)]
    gbs = [sc.render(cams[k + 1], float(k), prev=(cams[k], float(k - 1)), dtype=dtype) for k in range(t_len)]
    return gbs, cams[1:]


def _window(gbs):
    """The G-buffers as a DataLoader-style mapping of (B, T, C, H, W) layers, plus a sample layer to ignore."""
    layers = {k: torch.stack([g.layers()[k] for g in gbs], 1) for k in gbs[0].layers()}
    layers["noisy"] = torch.zeros(1, len(gbs), 3, *gbs[0].shape[1:])
    return layers


def _toy(b=1, h=3, w=4, t_len=3, motion=0.3, dtype=torch.float64, device="cpu"):
    """G-buffers of a plane shifting by ``motion`` px per frame: every layer the default tests read."""
    def gb():
        return GBuffer(hit=torch.ones(b, 1, h, w, dtype=torch.bool, device=device),
                       depth=torch.ones(b, 1, h, w, dtype=dtype, device=device),
                       prev_depth=torch.ones(b, 1, h, w, dtype=dtype, device=device),
                       normal=torch.tensor([0.0, 0.0, -1.0], dtype=dtype, device=device).view(1, 3, 1, 1)
                       .expand(b, 3, h, w).contiguous(),
                       object_id=torch.zeros(b, 1, h, w, dtype=torch.int32, device=device),
                       motion=torch.full((b, 2, h, w), motion, dtype=dtype, device=device))
    return [gb() for _ in range(t_len)]


# ------------------------------------------------------------------------------------ G-buffer mappings
def test_as_gbuffer_and_window_take_the_gbuffer_layers_only():
    gbs, _ = _sequence(3)
    win = _window(gbs)
    frames = gbuffer_window(win)
    assert len(frames) == 3
    for g, f in zip(gbs, frames):
        assert f.layers().keys() == g.layers().keys()
        assert torch.equal(f.motion, g.motion)
    g = as_gbuffer({**gbs[1].layers(), "reference": torch.zeros(1, 3, 12, 16)})
    assert g.layers().keys() == gbs[1].layers().keys()
    assert as_gbuffer(gbs[0]) is gbs[0]
    with pytest.raises(SettingsError, match="hit"):
        as_gbuffer({"motion": gbs[1].motion})
    with pytest.raises(DTypeError):
        as_gbuffer([gbs[0]])
    with pytest.raises(SettingsError, match="hit"):
        gbuffer_window({"motion": win["motion"]})
    with pytest.raises(ShapeError):
        gbuffer_window({**win, "motion": win["motion"][:, :2]})


# ------------------------------------------------------------------------------------ reprojection
def test_reproject_history_equals_core_and_module():
    gbs, cams = _sequence(2)
    hist = torch.rand(1, 3, 12, 16, dtype=torch.float64)
    want = reproject(hist, gbs[1], gbs[0])
    got = reproject_history(hist, gbs[1].layers(), gbs[0].layers())
    assert torch.equal(got.values, want.values) and torch.equal(got.valid, want.valid)
    assert 0.5 < float(got.valid.double().mean()) < 1.0  # a real mix of hits and misses
    mod = HistoryReprojection(filter="nearest")
    assert torch.equal(mod(hist, gbs[1], gbs[0]).values,
                       reproject(hist, gbs[1], gbs[0], ReprojectSettings(filter="nearest")).values)
    with pytest.raises(SettingsError):
        HistoryReprojection(ReprojectSettings(), filter="nearest")


def test_reproject_history_gradients_to_history_and_motion():
    gen = torch.Generator().manual_seed(1)
    g = _toy(b=1, h=2, w=3, t_len=1)[0]
    # fractional motion away from the integer steps of the bilinear footprint
    motion = (0.2 + 0.6 * torch.rand(1, 2, 2, 3, dtype=torch.float64, generator=gen)).requires_grad_()
    hist = torch.rand(1, 2, 2, 3, dtype=torch.float64, generator=gen, requires_grad=True)

    def f(hist, motion):
        cur = GBuffer(**{**g.layers(), "motion": motion})
        return reproject_history(hist, cur, g, NO_TESTS).values

    assert torch.autograd.gradcheck(f, (hist, motion))
    # the compiled kernels serve a history with a gradient and a motion without one: values agree
    cur = GBuffer(**{**g.layers(), "motion": motion.detach()})
    assert_close(reproject_history(hist, cur, g, NO_TESTS).values, f(hist.detach(), motion.detach()))


# ------------------------------------------------------------------------------------ the step
def _loop_step(sample, history, alpha, valid, length, use_length, max_length):
    """Per pixel and channel, the obviously right step."""
    b, c, h, w = sample.shape
    mean = torch.empty_like(sample)
    n_out = torch.empty(b, 1, h, w, dtype=sample.dtype)
    a_full = alpha.expand(b, c, h, w)
    for bi in range(b):
        for i in range(h):
            for j in range(w):
                hit = bool(valid[bi, 0, i, j])
                n = min(float(length[bi, 0, i, j]) + 1.0, max_length) if hit else 1.0
                n_out[bi, 0, i, j] = n
                for ch in range(c):
                    a = float(a_full[bi, ch, i, j])
                    if use_length:
                        a = max(a, 1.0 / n)
                    if not hit:
                        a = 1.0
                    hv = float(history[bi, ch, i, j]) if hit else 0.0
                    mean[bi, ch, i, j] = a * float(sample[bi, ch, i, j]) + (1.0 - a) * hv
    return mean, n_out


@pytest.mark.parametrize("use_length", [True, False])
@pytest.mark.parametrize("per_channel", [True, False])
def test_accumulate_step_matches_a_pixel_loop(use_length, per_channel):
    gen = torch.Generator().manual_seed(2)
    b, c, h, w = 2, 3, 3, 4
    sample = torch.rand(b, c, h, w, dtype=torch.float64, generator=gen)
    history = torch.rand(b, c, h, w, dtype=torch.float64, generator=gen)
    alpha = torch.rand(b, c if per_channel else 1, h, w, dtype=torch.float64, generator=gen)
    valid = torch.rand(b, 1, h, w, generator=gen) > 0.3
    length = torch.randint(0, 6, (b, 1, h, w), generator=gen).double()
    history[~valid.expand_as(history)] = float("nan")  # never read at misses
    got = accumulate_step(sample, history, alpha, valid, length, use_length, max_length=4.0)
    want_mean, want_n = _loop_step(sample, history, alpha, valid, length, use_length, 4.0)
    assert_close(got.mean, want_mean)
    assert_close(got.length, want_n)
    assert got.alpha.shape == alpha.shape and bool((got.alpha[~valid.expand_as(got.alpha)] == 1).all())
    assert AlphaAccumulation(use_length, 4.0)(sample, history, alpha, valid, length).mean.equal(got.mean)


def test_accumulate_step_properties_and_bad_input():
    s, hst = torch.rand(1, 3, 2, 2), torch.rand(1, 3, 2, 2)
    assert torch.equal(accumulate_step(s, hst, 1.0).mean, s)  # alpha = 1: the sample
    assert torch.equal(accumulate_step(s, hst, torch.zeros(1, 1, 2, 2)).mean, hst)  # alpha = 0, no length
    assert torch.equal(accumulate_step(s, None, 0.3).mean, s)  # no history: every pixel misses
    assert accumulate_step(s, hst, 0.3).length is None
    assert accumulate_step(s, hst, 0.3, length=torch.zeros(1, 1, 2, 2)).alpha.eq(1.0).all()  # n = 1: the sample
    nc = torch.rand(1, 2, 2, 3).transpose(1, 3)  # non-contiguous (1, 3, 2, 2)
    assert_close(accumulate_step(nc, hst, 0.25).mean, accumulate_step(nc.contiguous(), hst, 0.25).mean)
    with pytest.raises(ShapeError):
        accumulate_step(s, hst, torch.rand(1, 2, 2, 2))  # 2 channels for 3
    with pytest.raises(ShapeError):
        accumulate_step(s, hst, torch.rand(2, 2))
    with pytest.raises(SettingsError):
        accumulate_step(s, hst, 1.5)
    with pytest.raises(DTypeError):
        accumulate_step(s, hst, 0.5, valid=torch.ones(1, 1, 2, 2))
    with pytest.raises(ShapeError):
        accumulate_step(s, hst[:, :2], 0.5)
    with pytest.raises(DTypeError):
        accumulate_step(s.long(), hst, 0.5)


def test_accumulate_step_gradcheck():
    gen = torch.Generator().manual_seed(3)

    def r(*shape):
        return torch.rand(*shape, dtype=torch.float64, generator=gen, requires_grad=True)

    valid = torch.tensor([[[[True, False, True], [True, True, False]]]])
    length = torch.full((1, 1, 2, 3), 2.0, dtype=torch.float64)
    # alpha away from the 1 / n kink of max(alpha, 1 / n) (n = 3 at the hits)
    alpha = (0.5 + 0.4 * torch.rand(1, 2, 2, 3, dtype=torch.float64, generator=gen)).requires_grad_()
    assert torch.autograd.gradcheck(lambda s, h, a: accumulate_step(s, h, a, valid, length).mean,
                                    (r(1, 2, 2, 3), r(1, 2, 2, 3), alpha))


# ------------------------------------------------------------------------------------ recurrent cache
def test_recurrent_cache_equals_the_reprojection_cache():
    gbs, cams = _sequence(5)
    gen = torch.Generator().manual_seed(4)
    samples = torch.rand(1, 5, 3, 12, 16, dtype=torch.float64, generator=gen)
    cache = ReprojectionCache(accumulate=AccumulateSettings(alpha=0.2, moments=False), dtype=torch.float64)
    stream = FrameStream()
    want = [cache.update(stream.next(g, c), samples[:, t]).clone() for t, (g, c) in enumerate(zip(gbs, cams))]
    means, state, alphas = recurrent_cache(samples, _window(gbs), 0.2, cameras=cams)
    assert_close(means, torch.stack(want, 1), scale=10)
    assert_close(state.length, cache.length, scale=10)
    assert_close(alphas[:, -1], cache.alpha)
    # the module, with the alpha given at construction or per call
    m2, _, _ = RecurrentCache(0.2)(samples, gbs, cameras=cams)
    assert torch.equal(m2, means)
    m3, _, _ = RecurrentCache()(samples, gbs, alpha=torch.full((1, 5, 1, 12, 16), 0.2, dtype=torch.float64),
                                cameras=cams)
    assert_close(m3, means)


def test_two_windows_with_the_carried_state_equal_one():
    gbs, _ = _sequence(6)
    samples = torch.rand(1, 6, 3, 12, 16, dtype=torch.float64)
    alpha = torch.rand(1, 6, 3, 12, 16, dtype=torch.float64)
    whole, _, _ = recurrent_cache(samples, gbs, alpha)
    first, state, _ = recurrent_cache(samples[:, :4], gbs[:4], alpha[:, :4])
    second, _, _ = recurrent_cache(samples[:, 4:], gbs[4:], alpha[:, 4:], state=state.detach())
    assert torch.equal(torch.cat((first, second), 1), whole)
    fresh, _, _ = recurrent_cache(samples[:, 4:], gbs[4:], alpha[:, 4:])  # no state: frame 4 misses
    assert torch.equal(fresh[:, 0], samples[:, 4])


def test_cut_resets_per_element():
    g = _toy(b=2, t_len=3)
    samples = torch.rand(2, 3, 1, 3, 4, dtype=torch.float64)
    cut = torch.tensor([[True, False, False], [True, False, True]])
    means, _, alphas = recurrent_cache(samples, g, 0.5, cut=cut)
    assert torch.equal(means[1, 2], samples[1, 2]) and bool((alphas[1, 2] == 1).all())
    assert not torch.equal(means[0, 2], samples[0, 2])


def test_truncation_and_detach_cut_the_gradient():
    g = _toy(t_len=6)
    samples = torch.rand(1, 6, 1, 3, 4, dtype=torch.float64, requires_grad=True)
    for truncate, reaches in ((None, True), (2, False)):
        means, _, _ = recurrent_cache(samples, g, 0.3, truncate=truncate, use_length=False)
        (grad,) = torch.autograd.grad(means[:, -1].sum(), samples)
        assert bool(grad[:, 0].abs().sum() > 0) == reaches  # frame 0 is 5 frames back
        assert bool(grad[:, 4].abs().sum() > 0)  # within the last truncation span
    hist = torch.rand(1, 1, 3, 4, dtype=torch.float64, requires_grad=True)
    state = CacheState(hist, torch.full((1, 1, 3, 4), 5.0, dtype=torch.float64), _first_frame(g[0]))
    means, _, _ = recurrent_cache(samples.detach()[:, :2], g[1:3], 0.3, state=state)
    assert means.requires_grad
    means, _, _ = recurrent_cache(samples.detach()[:, :2], g[1:3], 0.3, state=state.detach())
    assert not means.requires_grad


def _first_frame(gb):
    from tctorch import Frame
    return Frame(gb)


def test_recurrent_cache_gradcheck_samples_alpha_and_history():
    g = _toy(h=2, w=3, t_len=3, motion=0.35)
    gen = torch.Generator().manual_seed(5)
    samples = torch.rand(1, 3, 2, 2, 3, dtype=torch.float64, generator=gen, requires_grad=True)
    alpha = (0.3 + 0.4 * torch.rand(1, 3, 2, 2, 3, dtype=torch.float64, generator=gen)).requires_grad_()
    hist = torch.rand(1, 2, 2, 3, dtype=torch.float64, generator=gen, requires_grad=True)
    length = torch.full((1, 1, 2, 3), 4.0, dtype=torch.float64)
    prev = _first_frame(g[0])

    def f(samples, alpha, hist):
        return recurrent_cache(samples, g, alpha, state=CacheState(hist, length, prev), settings=NO_TESTS,
                               use_length=False)[0]

    assert torch.autograd.gradcheck(f, (samples, alpha, hist))


def test_alpha_network_is_a_submodule_and_learns():
    gbs, _ = _sequence(4)

    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = nn.Conv2d(4, 1, 1, dtype=torch.float64)
            self.steps = []

        def forward(self, step: CacheStep):
            self.steps.append(step.t)
            return torch.sigmoid(self.conv(torch.cat((step.sample - step.history, step.length), 1)))

    torch.manual_seed(0)
    net = Net()
    with torch.no_grad():  # alpha ~0.88 > 1/n from the second frame: max(alpha, 1/n) passes the gradient
        net.conv.bias.fill_(2.0)
    cache = RecurrentCache(net)
    assert [p for p in cache.parameters()] == [p for p in net.parameters()]
    samples = torch.rand(1, 4, 3, 12, 16, dtype=torch.float64)
    means, _, alphas = cache(samples, _window(gbs))
    assert net.steps == [0, 1, 2, 3] and alphas.shape == (1, 4, 1, 12, 16)
    means[:, 1:].square().mean().backward()
    assert net.conv.weight.grad is not None and bool(net.conv.weight.grad.abs().sum() > 0)


def test_recurrent_cache_bad_input():
    g = _toy(t_len=2)
    s = torch.rand(1, 2, 1, 3, 4, dtype=torch.float64)
    with pytest.raises(ShapeError):
        recurrent_cache(s, g[:1], 0.5)
    with pytest.raises(ShapeError):
        recurrent_cache(s[:, :, :, :2], g, 0.5)
    with pytest.raises(ShapeError):
        recurrent_cache(s[:, :0], [], 0.5)
    with pytest.raises(ShapeError):
        recurrent_cache(s, g, torch.rand(1, 3, 1, 3, 4))
    with pytest.raises(DTypeError):
        recurrent_cache(s, g, "0.5")
    with pytest.raises(DTypeError):
        recurrent_cache(s, g, 0.5, cut=torch.zeros(1, 2))
    with pytest.raises(SettingsError):
        recurrent_cache(s, g, 0.5, truncate=0)
    with pytest.raises(DTypeError):
        recurrent_cache(s, g, 0.5, state=(s[:, 0], s[:, 0]))
    with pytest.raises(DTypeError, match="no alpha"):
        RecurrentCache()(s, g)
    # a non-finite history never reaches a pixel that misses
    state = CacheState(torch.full((1, 1, 3, 4), float("nan"), dtype=torch.float64),
                       torch.ones(1, 1, 3, 4, dtype=torch.float64), _first_frame(g[0]))
    cut = torch.tensor([[True, False]])
    means, _, _ = recurrent_cache(s, g, 0.5, state=state, cut=cut)
    assert torch.isfinite(means).all()


# ------------------------------------------------------------------------------------ devices
@pytest.mark.parametrize("device", ["meta"] + DEVICES)
def test_shapes_and_devices_follow_the_inputs(device):
    dtype = torch.float32
    g = _toy(b=2, t_len=3, dtype=dtype, device=device)
    samples = torch.rand(2, 3, 3, 3, 4, dtype=dtype).to(device)
    alpha = torch.rand(2, 3, 3, 3, 4, dtype=dtype).to(device)
    means, state, alphas = RecurrentCache()(samples, g, alpha=alpha)
    assert means.shape == (2, 3, 3, 3, 4) and means.device.type == device and means.dtype == dtype
    assert alphas.shape == (2, 3, 3, 3, 4) and state.length.shape == (2, 1, 3, 4)
    rep = HistoryReprojection()(samples[:, 0], g[1], g[0])
    assert rep.values.shape == (2, 3, 3, 4) and rep.valid.device.type == device
    step = AlphaAccumulation()(samples[:, 0], rep.values, alpha[:, 0, :1], rep.valid, state.length)
    assert step.mean.shape == (2, 3, 3, 4) and step.mean.device.type == device
    if device != "meta":  # values on a real device agree with the CPU
        ref, _, _ = RecurrentCache()(samples.cpu(), _toy(b=2, t_len=3, dtype=dtype), alpha=alpha.cpu())
        assert_close(means.cpu(), ref)


# ------------------------------------------------------------------------------------ torch.compile
def test_torch_compile_of_the_layers():
    # aot_eager: dynamo's tracing and AOT autograd without code generation (inductor's C++ build
    # would cost tens of seconds); the taps run outside the graph (torch.compiler.disable)
    g = _toy(t_len=2)
    samples = torch.rand(1, 2, 2, 3, 4, dtype=torch.float64, requires_grad=True)
    alpha = torch.full((1, 2, 1, 3, 4), 0.4, dtype=torch.float64)
    eager = RecurrentCache()(samples, g, alpha=alpha)[0]
    compiled = torch.compile(RecurrentCache(), backend="aot_eager")(samples, g, alpha=alpha)[0]
    assert_close(compiled, eager)
    (ge,) = torch.autograd.grad(eager.sum(), samples)
    (gc,) = torch.autograd.grad(compiled.sum(), samples)
    assert_close(gc, ge)
    step = torch.compile(AlphaAccumulation(), backend="aot_eager", fullgraph=True)
    s, h = samples[:, 0].detach(), samples[:, 1].detach()
    assert_close(step(s, h, alpha[:, 0]).mean, accumulate_step(s, h, alpha[:, 0]).mean)
    with pytest.raises(Exception, match="(?i)disable|skip|unsupported"):  # documented: taps break a full graph
        torch.compile(HistoryReprojection(), backend="aot_eager", fullgraph=True)(s, g[1], g[0])
