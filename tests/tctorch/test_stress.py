"""Long runs through ReprojectionCache in float32 that can fail: noise (the EMA's steady variance,
against a float64 recurrence of the same samples) and a slowly changing signal (against the EMA's
closed-form steady-state response). benchmarks/stress.py runs the 10,000-frame versions."""

from __future__ import annotations

import cmath
import math

import pytest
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


# ------------------------------------------------------------------ degenerate inputs (benchmarks/stress.py has
# the Embree versions: far from the origin, degenerate cameras, 3840 x 2160)
def _pan(n, b=1, h=12, w=16, shift=0.0):
    """``[(gbuffer, camera)]`` of a tilted plane seen by a camera sliding sideways (motion from the cameras)."""
    from tctorch import Camera, look_at
    from tctorch.core.reproject import motion_from_depth
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    depth = (6.0 + 0.05 * v + 0.02 * u)[None, None]
    cams = [Camera.from_fov(60.0, w, h, look_at((0.05 * f + shift, -1.0, 0.0), (shift, 0.5, 8.0), up=(0.0, -1.0, 0.0)))
            for f in range(n)]
    out = []
    for f, cam in enumerate(cams):
        motion, pz = motion_from_depth(depth, cam, cams[max(f - 1, 0)])
        normal = torch.zeros(1, 3, h, w)
        normal[:, 2] = -1.0
        out.append((GBuffer(hit=torch.ones(1, 1, h, w, dtype=torch.bool), depth=depth, motion=motion, prev_depth=pz,
                            normal=normal, object_id=torch.zeros(1, 1, h, w, dtype=torch.int32)), cam))
    return out


def _pattern(h, w, b=1):
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    return (0.5 + 0.4 * torch.sin(0.3 * u + 0.2 * v)).expand(b, 3, h, w).contiguous()


def test_batch_of_three_equals_three_single_runs():
    from tctorch import Camera
    from tctorch.techniques.tssao import TemporalSSAO
    seqs = [_pan(2, shift=0.1 * i) for i in range(3)]  # B = 8 in benchmarks/stress.py

    def run(frames):
        cache, ao, stream, outs = ReprojectionCache(), TemporalSSAO(samples=2, normal="shading"), FrameStream(), []
        for gb, cam in frames:
            frame = stream.next(gb, cam)
            outs.append((cache.update(frame, _pattern(12, 16, gb.shape[0])).clone(), ao.update(frame).clone()))
        return outs

    singles = [run(seq) for seq in seqs]
    def stacked(f):
        layers = {k: torch.cat([getattr(seq[f][0], k) for seq in seqs]) for k, _ in seqs[0][f][0].items()}
        return GBuffer(**layers), Camera.stack([seq[f][1] for seq in seqs])

    batched = run([stacked(f) for f in range(2)])
    for f in range(2):
        for i in range(2):
            assert torch.equal(batched[f][i], torch.cat([s[f][i] for s in singles]))


def test_motion_far_outside_the_image_and_a_cut_restart_the_history():
    from dataclasses import replace

    from tctorch.pipeline import FramePipeline
    frames = _pan(3)
    cache, stream = ReprojectionCache(), FrameStream()
    for gb, cam in frames[:2]:
        cache.update(stream.next(gb, cam), _pattern(12, 16))
    gb, cam = frames[2]
    smp = _pattern(12, 16) * 0.5
    out = cache.update(stream.next(replace(gb, motion=torch.full_like(gb.motion, 1000.0)), cam), smp)
    assert torch.equal(out, smp) and not bool(cache.valid.any())  # every pixel missed: the sample itself
    pipe = FramePipeline(cache=ReprojectionCache())
    for f, (gb, cam) in enumerate(frames):
        pipe.begin(gb, cam, cut=f == 2)
        res = pipe.finish(_pattern(12, 16) * (1 + f))
    assert torch.equal(res["cache"], _pattern(12, 16) * 3) and "reprojection" in pipe.record.skipped


def test_empty_and_one_pixel_inputs():
    from tctorch.core.errors import ShapeError
    from tctorch.techniques.supersample import AmortizedSupersampler
    b, h, w = 0, 4, 6
    gb = GBuffer(hit=torch.ones(b, 1, h, w, dtype=torch.bool), motion=torch.zeros(b, 2, h, w))
    cache = ReprojectionCache(reproject=ReprojectSettings(depth=False, normal=False, object_id=False))
    stream = FrameStream()
    for _ in range(2):
        assert cache.update(stream.next(gb), torch.zeros(b, 3, h, w)).shape == (0, 3, h, w)
    with pytest.raises(ShapeError):
        AmortizedSupersampler().update(FrameStream().next(gb), torch.zeros(b, 3, h, w))
    one = _pan(3, h=1, w=1)
    cache, stream = ReprojectionCache(), FrameStream()
    for gb, cam in one:
        out = cache.update(stream.next(gb, cam), torch.full((1, 3, 1, 1), 0.25))
        assert torch.equal(out, torch.full((1, 3, 1, 1), 0.25))
