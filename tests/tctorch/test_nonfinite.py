"""The non-finite rule of every temporal technique (checks.check_finite_sample), and non-finite or huge
motion and depth: refused with NonFiniteError before any state changes, or a miss at that pixel only.
No pixel of any later frame may become NaN / Inf."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from tctorch.core.cache import ReprojectionCache
from tctorch.core.checks import check_finite_sample
from tctorch.core.errors import NonFiniteError
from tctorch.core.frame import FrameStream
from tctorch.core.reproject import ReprojectSettings
from tctorch.techniques.supersample import AmortizedSupersampler
from tctorch.techniques.tssao import TemporalSSAO
from tctorch.utils.shading import checker

from analytic import camera_at, default_scene

BAD_VALUES = [float("nan"), float("inf"), -float("inf")]
BAD_MOTION = [float("nan"), float("inf"), -float("inf"), 1e30]
PIXEL = (0, 14, 20)  # (b, row, column): on the moving sphere of default_scene in these views


def _frames(n=7, jitter=None):
    """``[(gbuffer, camera, sample)]`` of default_scene seen by a camera sliding sideways (float32)."""
    sc = default_scene()
    cams = [camera_at((0.05 * f, -1.0, 0.0), (0.0, 0.5, 8.0)) for f in range(n)]
    out = []
    for f, c in enumerate(cams):
        if jitter is not None:
            c = c.with_jitter(jitter(f))
        gb = sc.render(c, 0.1 * f, prev=(cams[max(f - 1, 0)], 0.1 * max(f - 1, 0)))
        out.append((gb, c, checker(gb.position.double(), 3.0, hit=gb.hit).float()))
    return out


def _with(t: torch.Tensor, value: float, channel: int | None = None) -> torch.Tensor:
    b, i, j = PIXEL
    t = t.clone()
    if channel is None:
        t[b, :, i, j] = value
    else:
        t[b, channel, i, j] = value
    return t


@pytest.fixture(params=["compiled", "torch"])
def cache_path(request, monkeypatch):
    if request.param == "torch":
        monkeypatch.setenv("TCTORCH_NATIVE", "0")
    return request.param


def test_check_finite_sample_names_the_pixel():
    x = torch.zeros(2, 3, 4, 5)
    assert check_finite_sample(x, "T") is x
    assert check_finite_sample(torch.zeros(0, 3, 4, 5), "T").numel() == 0
    x[1, 2, 3, 4] = float("nan")
    with pytest.raises(NonFiniteError, match=r"T: sample.*1 NaN/Inf.*b=1, c=2, row 3, column 4"):
        check_finite_sample(x, "T")
    # finite values whose sum overflows are finite
    big = torch.full((1, 1, 2, 2), 3e38)
    assert check_finite_sample(big, "T") is big
    # with a mask: only the pixels it marks count (NaN / Inf elsewhere is not looked at), named as before
    where = torch.ones(2, 1, 4, 5, dtype=torch.bool)
    where[1, :, 3, 4] = False
    assert check_finite_sample(x, "T", where=where) is x
    x[0, 0, 0, 1] = float("inf")
    with pytest.raises(NonFiniteError, match=r"T: sample.*1 NaN/Inf.*b=0, c=0, row 0, column 1"):
        check_finite_sample(x, "T", where=where)
    assert check_finite_sample(torch.zeros(2, 3, 4, 5), "T", where=where) is not None


@pytest.mark.parametrize("bad", BAD_VALUES)
def test_cache_refuses_a_non_finite_sample_and_keeps_its_history(bad, cache_path):
    frames = _frames()
    stream, cache = FrameStream(), ReprojectionCache()
    clean, stream_c = ReprojectionCache(), FrameStream()
    for f, (gb, cam, smp) in enumerate(frames):
        ref = clean.update(stream_c.next(gb, cam), smp).clone()
        frame = stream.next(gb, cam)
        if f == 3:
            before = cache.mean.clone()
            with pytest.raises(NonFiniteError, match="ReprojectionCache: sample"):
                cache.update(frame, _with(smp, bad, channel=1))
            assert torch.equal(cache.mean, before)
        out = cache.update(frame, smp)
        assert bool(torch.isfinite(out).all())
        # the refused frame changed nothing: the run equals the clean one bit for bit
        assert torch.equal(out, ref)


@pytest.mark.parametrize("bad", BAD_VALUES)
def test_supersampler_refuses_a_non_finite_sample_and_keeps_its_buffers(bad):
    ss, ref_ss = AmortizedSupersampler(), AmortizedSupersampler()
    frames = _frames(jitter=lambda f: ss.next_jitter())
    stream, stream_r = FrameStream(), FrameStream()
    for f, (gb, cam, smp) in enumerate(frames):
        ref = ref_ss.update(stream_r.next(gb, cam), smp)
        frame = stream.next(gb, cam)
        if f == 2:
            before = ss.buffers.clone()
            with pytest.raises(NonFiniteError, match="AmortizedSupersampler: sample"):
                ss.update(frame, _with(smp, bad))
            assert torch.equal(ss.buffers, before)
        out = ss.update(frame, smp)
        assert bool(torch.isfinite(out).all())
        assert torch.equal(out, ref)


def _bad_motion(gb, value):
    return replace(gb, motion=_with(gb.motion, value, channel=0))


@pytest.mark.parametrize("bad", BAD_MOTION)
def test_cache_bad_motion_is_a_miss_at_that_pixel_only(bad, cache_path):
    frames = _frames()
    stream, cache = FrameStream(), ReprojectionCache()
    stream_c, clean = FrameStream(), ReprojectionCache()
    b, i, j = PIXEL
    for f, (gb, cam, smp) in enumerate(frames):
        ref = clean.update(stream_c.next(gb, cam), smp).clone()
        g = _bad_motion(gb, bad) if f == 3 else gb
        out = cache.update(stream.next(g, cam), smp)
        assert bool(torch.isfinite(out).all())
        if f == 3:
            assert not bool(cache.valid[b, 0, i, j])
            assert torch.equal(out[b, :, i, j], smp[b, :, i, j])
            changed = (out != ref).any(1)
            assert int(changed.sum()) == 1 and bool(changed[b, i, j])


@pytest.mark.parametrize("bad", BAD_MOTION)
def test_supersampler_bad_motion_stays_finite(bad):
    ss = AmortizedSupersampler()
    frames = _frames(jitter=lambda f: ss.next_jitter())
    stream = FrameStream()
    for f, (gb, cam, smp) in enumerate(frames):
        g = _bad_motion(gb, bad) if f == 3 else gb
        out = ss.update(stream.next(g, cam), smp)
        assert bool(torch.isfinite(out).all()), f


TSSAO_RS = ReprojectSettings(normal=False, object_id=False)


@pytest.mark.parametrize("bad", BAD_MOTION)
@pytest.mark.parametrize("static", [None, False])
def test_tssao_bad_motion_is_a_miss_not_an_overflow(bad, static):
    t = TemporalSSAO(samples=4, radius=0.5, normal="shading", reproject=TSSAO_RS)
    stream = FrameStream()
    b, i, j = PIXEL
    for f, (gb, cam, _) in enumerate(_frames()):
        g = _bad_motion(gb, bad) if f == 3 else gb
        ao = t.update(stream.next(g, cam, scene_static=static))
        assert bool(torch.isfinite(ao).all()) and bool(torch.isfinite(t.samples).all()), f
        if f == 3:
            assert float(t.samples[b, 0, i, j]) == 4.0  # a miss: this frame's own samples only


@pytest.mark.parametrize("bad", [float("nan"), -1.0])
def test_tssao_refuses_a_bad_depth_and_keeps_its_history(bad):
    t = TemporalSSAO(samples=4, radius=0.5, normal="shading", reproject=TSSAO_RS)
    stream = FrameStream()
    for f, (gb, cam, _) in enumerate(_frames(5)):
        frame = stream.next(gb, cam)
        if f == 2:
            before = t.ao.clone()
            bad_frame = FrameStream().next(replace(gb, depth=_with(gb.depth, bad)), cam)
            with pytest.raises(NonFiniteError, match="depth"):
                t.update(bad_frame)
            assert torch.equal(t.ao, before)
        ao = t.update(frame)
        assert bool(torch.isfinite(ao).all())
    assert t.frames == 5  # the refused frame did not restart the history
