"""TemporalAA: against a per-pixel loop, the properties of clipping and blending, the protocol, bad input."""

import itertools

import pytest
import torch

from tctorch import FrameStream, GBuffer, ReprojectSettings
from tctorch.core.errors import DTypeError, NonFiniteError, SettingsError, ShapeError
from tctorch.techniques.taa import (
    TAASettings,
    TemporalAA,
    clip_to_box,
    neighbourhood_box,
    rgb_to_ycocg,
    ycocg_to_rgb,
)

NO_TESTS = ReprojectSettings(depth=False, normal=False, object_id=False)


def _gb(b=1, h=5, w=6, dx=0.0):
    motion = torch.zeros(b, 2, h, w, dtype=torch.float64)
    motion[:, 0] = dx
    return GBuffer(hit=torch.ones(b, 1, h, w, dtype=torch.bool), motion=motion)


def _loop_reference(sample, history, alpha, clip, gamma, ycocg):
    """Per pixel and channel, plain Python: the box of the 3x3 (edge-replicated) samples, the clip of
    the history toward its centre, the blend."""
    b, c, h, w = sample.shape
    m = torch.tensor([[0.25, 0.5, 0.25], [0.5, 0.0, -0.5], [-0.25, 0.5, -0.25]], dtype=torch.float64)
    mi = torch.linalg.inv(m)
    out = torch.empty_like(sample)
    for bi, i, j in itertools.product(range(b), range(h), range(w)):
        def px(t, y, x, bi=bi):
            v = t[bi, :, min(max(y, 0), h - 1), min(max(x, 0), w - 1)]
            return m @ v if ycocg else v
        nb = torch.stack([px(sample, i + di, j + dj) for di in (-1, 0, 1) for dj in (-1, 0, 1)])
        if clip == "minmax":
            lo, hi = nb.min(0).values, nb.max(0).values
        else:
            mu = nb.mean(0)
            sd = (nb * nb).mean(0).sub(mu * mu).clamp_min(0).sqrt()
            lo, hi = mu - gamma * sd, mu + gamma * sd
        hv = px(history, i, j)
        centre, ext = (lo + hi) / 2, (hi - lo) / 2 + 1e-7
        k = max(float(abs(hv[q] - centre[q]) / ext[q]) for q in range(c))
        if k > 1:
            hv = centre + (hv - centre) / k
        if ycocg:
            hv = mi @ hv
        out[bi, :, i, j] = hv + alpha * (sample[bi, :, i, j] - hv)
    return out


@pytest.mark.parametrize("clip,gamma,ycocg", [("variance", 1.0, True), ("variance", 0.5, False),
                                              ("minmax", 1.0, True), ("minmax", 1.0, False)])
def test_matches_the_per_pixel_loop(clip, gamma, ycocg):
    g = torch.Generator().manual_seed(3)
    x0, x1 = (torch.rand(2, 3, 5, 6, generator=g, dtype=torch.float64) for _ in range(2))
    taa = TemporalAA(alpha=0.2, clip=clip, gamma=gamma, color_space="ycocg" if ycocg else "rgb", reproject=NO_TESTS)
    s = FrameStream()
    assert torch.equal(taa.update(s.next(_gb(2)), x0), x0)  # first frame: the sample
    got = taa.update(s.next(_gb(2)), x1)
    torch.testing.assert_close(got, _loop_reference(x1, x0, 0.2, clip, gamma, ycocg), rtol=1e-12, atol=1e-12)


def test_ycocg_round_trip_and_luma():
    x = torch.rand(2, 3, 4, 5, dtype=torch.float64)
    torch.testing.assert_close(ycocg_to_rgb(rgb_to_ycocg(x)), x, rtol=0, atol=1e-15)
    grey = torch.full((1, 3, 1, 1), 0.7, dtype=torch.float64)
    assert torch.allclose(rgb_to_ycocg(grey)[0, :, 0, 0], torch.tensor([0.7, 0.0, 0.0], dtype=torch.float64))


def test_neighbourhood_box_is_the_per_pixel_reference():
    """Both boxes against a loop over each pixel's 3x3 neighbours (the edge repeats its border pixels)."""
    g = torch.Generator().manual_seed(7)
    x = torch.rand(2, 3, 5, 6, generator=g, dtype=torch.float64)
    b, c, h, w = x.shape
    want = {k: torch.empty_like(x) for k in ("min", "max", "lo", "hi")}
    for i in range(h):
        for j in range(w):
            nb = torch.stack([x[:, :, min(max(i + dy, 0), h - 1), min(max(j + dx, 0), w - 1)]
                              for dy in (-1, 0, 1) for dx in (-1, 0, 1)], -1)  # (B, C, 9)
            mu = nb.mean(-1)
            sd = ((nb - mu[..., None]) ** 2).mean(-1).sqrt()
            want["min"][:, :, i, j], want["max"][:, :, i, j] = nb.amin(-1), nb.amax(-1)
            want["lo"][:, :, i, j], want["hi"][:, :, i, j] = mu - 1.5 * sd, mu + 1.5 * sd
    lo, hi = neighbourhood_box(x, "minmax")
    assert torch.equal(lo, want["min"]) and torch.equal(hi, want["max"])  # exact: no arithmetic
    lo, hi = neighbourhood_box(x, "variance", 1.5)
    torch.testing.assert_close(lo, want["lo"], rtol=0, atol=1e-14)
    torch.testing.assert_close(hi, want["hi"], rtol=0, atol=1e-14)


def test_clip_properties():
    g = torch.Generator().manual_seed(5)
    x = torch.rand(1, 3, 6, 7, generator=g)
    lo, hi = neighbourhood_box(x, "minmax")
    assert bool((lo <= x).all() and (x <= hi).all())  # the pixel itself is in its box
    inside = lo + (hi - lo) * 0.5
    assert torch.equal(clip_to_box(inside, lo, hi), inside)  # inside: unchanged
    far = x + 10.0 * torch.randn(x.shape, generator=g)
    c = clip_to_box(far, lo, hi)
    assert bool(((c >= lo - 1e-5) & (c <= hi + 1e-5)).all())  # outside: onto the box
    centre = (lo + hi) / 2
    # on the segment from the centre toward the history: the same direction, shorter
    d0, d1 = far - centre, c - centre
    cos = (d0 * d1).sum(1) / (d0.norm(dim=1) * d1.norm(dim=1)).clamp_min(1e-12)
    assert bool((cos > 0.9999).all())
    flat = torch.full((1, 3, 4, 4), 0.3)
    lo, hi = neighbourhood_box(flat, "variance")
    assert torch.allclose(clip_to_box(flat + 1.0, lo, hi), flat, atol=1e-6)  # a flat box: its value


def test_blend_properties_static_and_moving():
    x = torch.rand(1, 3, 5, 6, dtype=torch.float64)
    # alpha 1: the sample itself every frame
    t, s = TemporalAA(alpha=1.0, reproject=NO_TESTS), FrameStream()
    for _ in range(3):
        y = torch.rand_like(x)
        assert torch.equal(t.update(s.next(_gb()), y), y)
    # a constant image held still stays the constant
    t, s = TemporalAA(reproject=NO_TESTS), FrameStream()
    c = torch.full_like(x, 0.4)
    for _ in range(4):
        out = t.update(s.next(_gb()), c)
    torch.testing.assert_close(out, c, rtol=0, atol=1e-12)
    # clip "none" is plain reprojection: the EMA of the history fetched 1 px to the left
    t, s = TemporalAA(clip="none", alpha=0.25, reproject=NO_TESTS), FrameStream()
    t.update(s.next(_gb()), x)
    y = torch.rand_like(x)
    out = t.update(s.next(_gb(dx=-1.0)), y)
    expect = y.clone()
    expect[..., 1:] = x[..., :-1] + 0.25 * (y[..., 1:] - x[..., :-1])
    torch.testing.assert_close(out, expect, rtol=0, atol=1e-12)
    assert not bool(t.last_valid[..., 0].any()) and bool(t.last_valid[..., 1:].all())  # the left column misses


def test_clip_removes_a_ghost():
    """A history value far from every current sample (a ghost) is pulled into the neighbourhood."""
    t, s = TemporalAA(alpha=0.1, clip="minmax", reproject=NO_TESTS), FrameStream()
    t.update(s.next(_gb()), torch.ones(1, 3, 5, 6))
    out = t.update(s.next(_gb()), torch.zeros(1, 3, 5, 6))
    assert float(out.abs().max()) < 1e-6  # plain EMA would keep 0.9


def test_protocol_cut_skip_shared_taps_and_shape():
    t, s = TemporalAA(reproject=NO_TESTS), FrameStream()
    x = torch.rand(1, 3, 5, 6)
    t.update(s.next(_gb()), x)
    f = s.next(_gb())
    t.update(f, torch.zeros_like(x))
    assert f.has_taps(NO_TESTS)  # through the frame's shared taps
    y = torch.rand_like(x)
    assert torch.equal(t.update(s.next(_gb(), cut=True), y), y)  # a cut: the sample
    assert t.next_jitter() != (0.0, 0.0)
    with pytest.raises(ShapeError):
        t.update(s.next(_gb(h=4)), torch.rand(1, 3, 4, 6))
    t.reset()
    assert t.update(s.next(_gb(h=4)), torch.rand(1, 3, 4, 6)).shape == (1, 3, 4, 6)


def test_bad_input():
    with pytest.raises(SettingsError):
        TAASettings(alpha=0.0)
    with pytest.raises(SettingsError):
        TAASettings(clip="box")
    with pytest.raises(SettingsError):
        TAASettings(gamma=-1.0)
    with pytest.raises(SettingsError):
        TemporalAA(TAASettings(), alpha=0.5)
    t = TemporalAA()
    with pytest.raises(DTypeError):
        t.update(_gb(), torch.rand(1, 3, 5, 6))
    with pytest.raises(ShapeError):
        t.update(FrameStream().next(_gb()), torch.rand(1, 3, 4, 6))
    with pytest.raises(DTypeError):
        t.update(FrameStream().next(_gb()), torch.ones(1, 3, 5, 6, dtype=torch.int64))


def test_non_finite_sample_is_refused_before_the_state_changes():
    """The rule of every temporal technique: a NaN / Inf sample raises NonFiniteError, the history stays
    as it was, and the frame given again with a finite sample carries on (no NaN spreads through the
    bilinear taps to later frames)."""
    t, s = TemporalAA(reproject=NO_TESTS), FrameStream()
    g = torch.Generator().manual_seed(1)
    t.update(s.next(_gb()), torch.rand(1, 3, 5, 6, generator=g))
    for k in range(4):
        f = s.next(_gb())
        x = torch.rand(1, 3, 5, 6, generator=g)
        if k == 1:
            before = t._output.clone()
            for v in (float("nan"), float("inf")):
                bad = x.clone()
                bad[0, 0, 2, 3] = v
                with pytest.raises(NonFiniteError):
                    t.update(f, bad)
                assert torch.equal(t._output, before)
        assert bool(torch.isfinite(t.update(f, x)).all())
