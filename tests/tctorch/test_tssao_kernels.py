"""Temporal SSAO's compiled passes (tctorch/core/csrc/tssao_body.h): the invalidation loop and the
convergence filter give the torch passes' bits, for every ISA variant, both float dtypes, perspective
(jittered) and orthographic cameras, B = 1 and 2; bad input and the fallbacks to torch."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from test_ssao import _one_thread  # noqa: F401 (an autouse fixture)
from test_tssao import Feed

from tctorch import Camera
from tctorch.core import kernels, window
from tctorch.core.camera import look_at
from tctorch.techniques import tssao
from tctorch.techniques.ssao import prepare_frame, sample_kernel
from tctorch.techniques.tssao import TemporalSSAO, TSSAOSettings, convergence_filter, invalidation_confidence

from analytic import AnalyticScene, Plane, Sphere, camera_at

W, H = 32, 24


@pytest.fixture(autouse=True)
def _built():
    if not kernels.available():
        pytest.skip("the compiled kernels are not built")


def _scene(still: bool = False) -> AnalyticScene:
    """A floor, a back wall and a sphere moving along x near them (``still``: the sphere stands still)."""
    return AnalyticScene([Plane((0.0, 1.0, 0.0), (0.0, -1.0, 0.0), 0), Plane((0.0, 0.0, 12.0), (0.0, 0.0, -1.0), 1),
                          Sphere((-0.3, 0.5, 10.6), 0.5, 2, velocity=(0.0 if still else 0.5, 0.0, 0.0))])


def _cameras(frame: int, b: int, orthographic: bool):
    """The ``b`` cameras of frame ``frame`` (moving sideways), one Camera (stacked for b = 2)."""
    dx = 0.05 * frame
    if orthographic:
        cams = [Camera.orthographic_from_extent(5.0, W, H, look_at((dx + o, -1.5, 8.0), (o, 0.5, 11.5), (0, -1, 0)))
                for o in (0.0, 0.3)[:b]]
    else:
        cams = [camera_at((dx, -1.5, 8.0), (0.0, 0.5, 11.5), width=W, height=H, jitter=(0.2, -0.3)),
                camera_at((dx + 0.3, -1.2, 8.0), (0.1, 0.5, 11.5), width=W, height=H)][:b]
    return cams[0] if b == 1 else Camera.stack(cams)


def _frames(n: int, b: int, orthographic: bool, dtype, hole: bool = False):
    """``[(gbuffer, camera)]`` of ``n`` frames: the sphere moves 0.25 per frame; ``hole``: a patch of
    background (+inf depth) in the first view of every frame."""
    sc, out = _scene(), []
    for f in range(n):
        cam, prev = _cameras(f, b, orthographic), _cameras(max(f - 1, 0), b, orthographic)
        gb = sc.render(cam, 0.25 * f, prev=(prev, 0.25 * max(f - 1, 0)), dtype=dtype)
        if hole:
            for name in ("depth", "prev_depth"):
                getattr(gb, name)[0, 0, 3:7, 5:11] = math.inf
            gb.hit[0, 0, 3:7, 5:11] = False
        out.append((gb, cam))
    return out


def _spy(monkeypatch, name):
    """Record the results of ``kernels.<name>`` (True / False, or None for the filter)."""
    calls, real = [], getattr(kernels, name)

    def spy(*a, **k):
        calls.append(real(*a, **k))
        return calls[-1]

    monkeypatch.setattr(kernels, name, spy)
    return calls


def _run(frames, on: bool, **kw):
    old = kernels.set_enabled(on)
    try:
        t = Feed(TemporalSSAO(samples=4, radius=1.0, normal="shading", **kw))
        out = []
        for g, c in frames:
            ao = t(g, c)
            out.append((ao, t.ao, t.samples, t.confidence))
        return out
    finally:
        kernels.set_enabled(old)


def _equal(a, b) -> bool:
    return all((x is None and y is None) or torch.equal(x, y) for x, y in zip(a, b))


CASES = [(1, False), (2, False), (1, True), (2, True)]  # (B, orthographic)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("case", range(len(CASES)))
def test_tssao_compiled_passes_are_the_torch_passes(isa, dtype, case, monkeypatch):
    """TemporalSSAO with the compiled invalidation and filter gives the torch passes' AO, history, counts
    and confidence bit for bit, frame for frame, with a moving object (the invalidation runs with and
    without the previous frame's moving mask) and a patch of background."""
    b, ortho = CASES[case]
    frames = _frames(4, b, ortho, dtype, hole=True)
    inv, filt = _spy(monkeypatch, "tssao_confidence"), _spy(monkeypatch, "tssao_filter")
    ref = _run(frames, False)
    assert not inv and not filt
    got = _run(frames, True)
    assert len(inv) == 3 and all(inv) and len(filt) == 4
    for r, g in zip(ref, got):
        assert g[0].dtype == dtype and _equal(r, g)
    conf = got[-1][3]
    assert conf is not None and float(conf.min()) < 1.0 and len(torch.unique(conf)) > 2  # the pass did work
    assert float(got[0][0][0, 0, 3:7, 5:11].abs().max()) == 0.0


def _pair(b=1, orthographic=False, dtype=torch.float32, camera_only=False):
    """This and the previous frame of the moving sphere prepared, with the invalidation's inputs;
    ``camera_only``: the sphere stands still (only the camera moves)."""
    if camera_only:
        sc = _scene(still=True)
        c0, c1 = _cameras(0, b, orthographic), _cameras(1, b, orthographic)
        g0, g1 = sc.render(c0, 0.0, prev=(c0, 0.0), dtype=dtype), sc.render(c1, 0.0, prev=(c0, 0.0), dtype=dtype)
    else:
        (g0, c0), (g1, c1) = _frames(2, b, orthographic, dtype)
    s = TSSAOSettings(samples=4, radius=1.0, invalidation_samples=3)
    fr, prev = prepare_frame(g1.depth, c1, g1.normal, s.tile), prepare_frame(g0.depth, c0, g0.normal, s.tile)
    kern = sample_kernel(s.samples, frame=1, dtype=torch.float64)
    moving = tssao._padded_flat(g1.object_id == 2), tssao._padded_flat(g0.object_id == 2)
    return fr, prev, g1, kern, s, moving


@pytest.mark.parametrize("masks", ["none", "current", "both"])
def test_invalidation_kernel_with_and_without_masks(isa, masks, monkeypatch):
    """invalidation_confidence by the kernel equals the torch loop without moving masks (any pixel may
    move), with the current frame's only, and with both."""
    fr, prev, g1, kern, s, moving = _pair()
    moving = {"none": (None, None), "current": (moving[0], None), "both": moving}[masks]
    calls = _spy(monkeypatch, "tssao_confidence")
    outs = []
    for on in (False, True):
        old = kernels.set_enabled(on)
        try:
            outs.append(invalidation_confidence(fr, prev, g1.motion, g1.prev_depth, kern, s, moving=moving))
        finally:
            kernels.set_enabled(old)
    assert calls == [True] and torch.equal(outs[0], outs[1])
    assert float(outs[1].min()) < 1.0


def _confidence_both(fr, prev, motion, prev_depth, kern, s, moving, where=None):
    """invalidation_confidence with the kernels off (the torch path) and on."""
    outs = []
    for on in (False, True):
        old = kernels.set_enabled(on)
        try:
            outs.append(invalidation_confidence(fr, prev, motion, prev_depth, kern, s, where=where, moving=moving))
        finally:
            kernels.set_enabled(old)
    return outs


def test_invalidation_kernel_bad_coordinates_and_fallbacks(monkeypatch):
    """A NaN pixel coordinate: the kernel hands back to the torch path (False, ``out`` untouched); +inf
    coordinates: the torch path's bits. Gradients recorded, kernels off or mixed dtypes: the kernel is not
    called."""
    fr, prev, g1, kern, s, moving = _pair()
    b, n = fr.valid.shape
    sel, ok = tssao.compact_rows(fr.valid)
    offsets = kern[:3].to(torch.float64) * 1.0
    out = torch.ones(b, n)
    bad = dataclasses.replace(fr, hpoints=fr.hpoints.clone())
    bad.hpoints[0, 0, 5] = math.nan
    assert not tssao._invalidation_native(bad, prev, g1.motion, g1.prev_depth, sel, ok, offsets, s, moving, out)
    assert torch.equal(out, torch.ones(b, n))
    inf_cur = dataclasses.replace(fr, points=fr.points.clone(), hpoints=fr.hpoints.clone())
    inf_cur.points[0, 0, :4] = math.inf
    inf_cur.hpoints[2, 0, 6] = math.inf
    ref, got = _confidence_both(inf_cur, prev, g1.motion, g1.prev_depth, kern, s, moving)
    assert torch.equal(got, ref)
    calls = _spy(monkeypatch, "tssao_confidence")
    with torch.enable_grad():
        grad = dataclasses.replace(fr, points=fr.points.clone().requires_grad_(True))
        assert not tssao._invalidation_native(grad, prev, g1.motion, g1.prev_depth, sel, ok, offsets, s, moving, out)
    old = kernels.set_enabled(False)
    try:
        assert not tssao._invalidation_native(fr, prev, g1.motion, g1.prev_depth, sel, ok, offsets, s, moving, out)
    finally:
        kernels.set_enabled(old)
    mixed = dataclasses.replace(prev, planes=prev.planes.double())
    assert not tssao._invalidation_native(fr, mixed, g1.motion, g1.prev_depth, sel, ok, offsets, s, moving, out)
    assert not calls and torch.equal(out, torch.ones(b, n))


def _filter_inputs(case, dtype, seed: int, low: int):
    """A prepared frame of CASES[case] (with a background patch), TSSAO settings (k = 4), random AO and
    counts drawn from [low, 200)."""
    b, ortho = CASES[case]
    g, cam = _frames(1, b, ortho, dtype, hole=True)[0]
    fr = prepare_frame(g.depth, cam, g.normal)
    gen = torch.Generator().manual_seed(seed)
    ao = torch.rand(g.depth.shape, generator=gen, dtype=dtype)
    return fr, TSSAOSettings(samples=4, radius=1.0), ao, torch.randint(low, 200, g.depth.shape, generator=gen).to(dtype)


def _filter_both(fr, ao, samples, s):
    """convergence_filter with the kernels off (the torch passes) and on."""
    outs = []
    for on in (False, True):
        old = kernels.set_enabled(on)
        try:
            outs.append(convergence_filter(fr, ao, samples, s))
        finally:
            kernels.set_enabled(old)
    return outs


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("case", range(len(CASES)))
def test_filter_kernel_is_the_torch_passes(isa, dtype, case, monkeypatch):
    """convergence_filter by the kernel equals the torch passes on varied AO and counts (every radius
    from the full one to converged), with background and image borders."""
    fr, s, ao, samples = _filter_inputs(case, dtype, 3, 4)
    calls = _spy(monkeypatch, "tssao_filter")
    outs = _filter_both(fr, ao, samples, s)
    assert len(calls) == 1 and outs[1].dtype == dtype and torch.equal(outs[0], outs[1])
    assert not torch.equal(outs[1], ao)  # it filtered


def test_filter_kernel_fallbacks_and_background(monkeypatch):
    """Kernels off or a gradient recorded: the torch passes run; an all-background frame and B = 0 go
    through TemporalSSAO with the compiled passes unchanged (zeros)."""
    g, cam = _frames(1, 1, False, torch.float32)[0]
    fr = prepare_frame(g.depth, cam, g.normal)
    s = TSSAOSettings(samples=4, radius=1.0)
    ao, samples = torch.full(g.depth.shape, 0.3), torch.full(g.depth.shape, 4.0)
    calls = _spy(monkeypatch, "tssao_filter")
    ref = convergence_filter(fr, ao, samples, s)
    assert len(calls) == 1
    with torch.enable_grad():
        assert torch.equal(convergence_filter(fr, ao.clone().requires_grad_(True), samples, s), ref)
    old = kernels.set_enabled(False)
    try:
        assert torch.equal(convergence_filter(fr, ao, samples, s), ref)
    finally:
        kernels.set_enabled(old)
    assert len(calls) == 1
    frames = _frames(3, 1, False, torch.float32)
    for gb, _ in frames:
        for name in ("depth", "prev_depth"):
            getattr(gb, name).fill_(math.inf)
        gb.hit.fill_(False)
    for ao, *_ in _run(frames, True):
        assert float(ao.abs().max()) == 0.0 and not torch.isnan(ao).any()
    empty = [(gb[:0], cam) for gb, cam in _frames(2, 1, False, torch.float32)]
    assert _run(empty, True)[-1][0].shape == (0, 1, H, W)


def test_min_filter_is_max_pool():
    """The confidence pool: the minimum over 5 x 5 squares, as -max_pool2d(-x) (image borders, +inf)."""
    x = torch.rand(2, 1, 13, 17, generator=torch.Generator().manual_seed(1))
    x[0, 0, 2, 3] = math.inf
    x[1, 0, :, 0] = 0.0
    for r in (0, 1, 2, 3, 6, 20):  # windows of every doubling remainder, one wider than the image
        assert torch.equal(window.min_filter(x, r), -torch.nn.functional.max_pool2d(-x, 2 * r + 1, 1, r)), r


def test_orthonormal_basis_channel_first():
    """orthonormal_basis(n, dim=0) (what prepare_frame calls) is the (..., 3) frame moved to dim 0, bit for
    bit; a dimension without 3 components is refused."""
    from tctorch.core.camera import orthonormal_basis
    from tctorch.core.errors import SettingsError, ShapeError

    n = torch.nn.functional.normalize(torch.randn(3, 2, 50, generator=torch.Generator().manual_seed(2)), dim=0)
    n[:, 0, :2] = torch.tensor([[0.0, 0.0], [0.0, 0.0], [1.0, -1.0]])  # the charts' poles
    t1, t2 = orthonormal_basis(n, dim=0)
    r1, r2 = orthonormal_basis(n.movedim(0, -1))
    assert t1.is_contiguous() and torch.equal(t1, r1.movedim(-1, 0)) and torch.equal(t2, r2.movedim(-1, 0))
    with pytest.raises(ShapeError):
        orthonormal_basis(n, dim=1)
    with pytest.raises(SettingsError):
        orthonormal_basis(n, dim=3)
