"""Long runs through ReprojectionCache in float32 that can fail: noise (the EMA's steady variance,
against a float64 recurrence of the same samples) and a slowly changing signal (against the EMA's
closed-form steady-state response). benchmarks/stress.py runs the 10,000-frame versions."""

from __future__ import annotations

import cmath
import math

import torch

from tctorch import GBuffer
from tctorch.core.accumulate import AccumulateSettings, equivalent_samples
from tctorch.core.cache import ReprojectionCache
from tctorch.core.frame import FrameStream
from tctorch.core.reproject import ReprojectSettings

ALPHA = 0.1
N = 32
BURN_IN = 300  # frames: 0.9^300 ~ 2e-14, the start-up is gone


def _run(signal, frames):
    gb = GBuffer(hit=torch.ones(1, 1, N, N, dtype=torch.bool), motion=torch.zeros(1, 2, N, N))
    cache = ReprojectionCache(reproject=ReprojectSettings(depth=False, normal=False, object_id=False),
                              accumulate=AccumulateSettings(alpha=ALPHA))
    stream = FrameStream()
    for t in range(frames):
        smp = signal(t)
        yield t, smp, cache.update(stream.next(gb), smp)


def test_float32_noise_drift_and_steady_variance():
    g = torch.Generator().manual_seed(3)
    ref, s1, s2, count = None, 0.0, 0.0, 0
    for t, smp, out in _run(lambda t: 0.5 + 0.1 * torch.randn(1, 3, N, N, generator=g), 1500):
        a = max(ALPHA, 1.0 / (t + 1))  # the start-up running mean, then the EMA
        ref = smp.double() if ref is None else torch.lerp(ref, smp.double(), a)
        assert abs(float((out.double() - ref).mean())) < 1e-5
        assert float((out.double() - ref).abs().max()) < 1e-5
        if t >= BURN_IN:
            d = out.double() - 0.5
            s1, s2, count = s1 + float(d.sum()), s2 + float((d * d).sum()), count + d.numel()
    var = (s2 / count - (s1 / count) ** 2) / 0.01
    assert abs(var * equivalent_samples(ALPHA) - 1.0) < 0.02  # Var = sigma^2 alpha / (2 - alpha)


def test_float32_slow_signal_follows_the_closed_form_ema():
    w = 2 * math.pi / 500.0
    h = ALPHA / (1 - (1 - ALPHA) * cmath.exp(-1j * w))
    for t, _, out in _run(lambda t: torch.full((1, 3, N, N), 0.5 + 0.4 * math.sin(w * t)), 1500):
        if t >= BURN_IN:
            exact = 0.5 + 0.4 * abs(h) * math.sin(w * t + cmath.phase(h))
            assert float((out.double() - exact).abs().max()) < 1e-5


def test_half_histories_of_a_slowly_drifting_signal_stay_unbiased():
    """float16 histories, and bfloat16 requests (kept in float32 inside), against the float64
    recurrence of the same rounded samples: bias <= 1e-3 per channel."""
    const = torch.tensor([0.7, 0.3, 0.05]).view(1, 3, 1, 1)
    gb = GBuffer(hit=torch.ones(1, 1, 8, 8, dtype=torch.bool), motion=torch.zeros(1, 2, 8, 8))
    for dtype in (torch.float16, torch.bfloat16):
        cache = ReprojectionCache(reproject=ReprojectSettings(depth=False, normal=False, object_id=False),
                                  accumulate=AccumulateSettings(alpha=ALPHA), dtype=dtype)
        stream, ref, total = FrameStream(), None, torch.zeros(3, dtype=torch.float64)
        for t in range(600):
            smp = (const + 0.02 * math.sin(2 * math.pi * t / 400.0)).expand(1, 3, 8, 8).to(dtype)
            out = cache.update(stream.next(gb), smp)
            assert out.dtype == dtype
            a = max(ALPHA, 1.0 / (t + 1))
            ref = smp.double() if ref is None else torch.lerp(ref, smp.double(), a)
            if t >= BURN_IN:
                total += (out.double() - ref).mean((0, 2, 3))
        assert float((total / (600 - BURN_IN)).abs().max()) <= 1e-3, dtype
