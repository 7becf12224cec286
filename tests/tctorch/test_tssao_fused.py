"""Temporal SSAO's fused invalidation (``tssao_confidence_pre`` / ``_post`` in tctorch/core/csrc/tssao_body.h):
the torch path, whose rotations are restated as fixed-order elementwise sums (``tssao._rotate``), agrees with
the old ``bmm`` formulation within rounding, and the compiled passes give the torch path's bits for every ISA
variant, both float dtypes, B = 1 and 2, perspective and orthographic cameras, moving objects and camera-only
motion, and the non-finite motion / previous-depth rows the stress suite feeds."""

from __future__ import annotations

import math

import pytest
import torch
from test_ssao import _one_thread  # noqa: F401 (an autouse fixture)
from test_tssao_kernels import (
    CASES,
    _cameras,
    _confidence_both,
    _filter_both,
    _filter_inputs,
    _frames,
    _pair,
    _scene,
    _spy,
)

from tctorch.core import kernels
from tctorch.core.frame import FrameStream
from tctorch.techniques import tssao
from tctorch.techniques.tssao import TemporalSSAO, TSSAOSettings, invalidation_confidence

W, H = 32, 24


def _bmm_rotate(mat, x):
    """The old formulation of ``tssao._rotate``: ``(B, 3, 3) @ (3, B, M)`` by ``torch.bmm`` (the slow reference)."""
    return torch.bmm(mat, x.permute(1, 0, 2)).permute(1, 0, 2)


def test_rotate_is_bmm_within_rounding():
    """The fixed-order rotation and torch.bmm agree within the rounding of a 3-term dot product, float32 and
    float64 (both are within 2 eps |M| |x| of the exact product)."""
    gen = torch.Generator().manual_seed(5)
    for dtype in (torch.float32, torch.float64):
        mat = torch.randn(2, 3, 3, generator=gen, dtype=torch.float64)
        x = torch.randn(3, 2, 500, generator=gen, dtype=torch.float64) * 10.0
        exact = _bmm_rotate(mat, x)
        bound = 3.0 * torch.finfo(dtype).eps * _bmm_rotate(mat.abs(), x.abs())
        for got in (tssao._rotate(mat.to(dtype), x.to(dtype)), _bmm_rotate(mat.to(dtype), x.to(dtype))):
            assert got.dtype == dtype and bool(((got.double() - exact).abs() <= bound).all())


@pytest.mark.parametrize("case", range(len(CASES)))
def test_restated_reference_matches_the_bmm_formulation(case, monkeypatch):
    """invalidation_confidence's torch path with the restated rotations against the old bmm formulation
    (kernels off in both): the confidences agree within float32 rounding (float64 lists as the check)."""
    b, ortho = CASES[case]
    fr, prev, g1, kern, s, moving = _pair(b, ortho, torch.float32)
    old = kernels.set_enabled(False)
    try:
        new = invalidation_confidence(fr, prev, g1.motion, g1.prev_depth, kern, s, moving=moving)
        monkeypatch.setattr(tssao, "_rotate", _bmm_rotate)
        ref = invalidation_confidence(fr, prev, g1.motion, g1.prev_depth, kern, s, moving=moving)
    finally:
        kernels.set_enabled(old)
    assert float(ref.min()) < 1.0  # the pass did work
    # the confidence is a continuous function of the distances away from the lookups' discrete tests, so a
    # rounding of the rotated bases moves it by a few ulp of the relative change
    assert float((new - ref).abs().max()) <= 1e-4


@pytest.fixture
def _built():
    if not kernels.available():
        pytest.skip("the compiled kernels are not built")


MOTIONS = ["moving", "camera", "nonfinite"]


@pytest.mark.parametrize("motion", MOTIONS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("case", range(len(CASES)))
def test_fused_invalidation_is_the_torch_path(_built, isa, dtype, case, motion, monkeypatch):
    """The compiled invalidation gives the torch path's confidence bit for bit: a moving sphere (with both
    frames' moving masks, the current one's only, none), camera-only motion (no masks: any pixel may move),
    and rows of NaN / +-inf motion, +inf / 0 / negative / NaN previous depth (no previous position: 1) and
    motion far outside the image; with and without a ``where`` region."""
    b, ortho = CASES[case]
    fr, prev, g1, kern, s, moving = _pair(b, ortho, dtype, camera_only=motion == "camera")
    mv, pz = g1.motion.clone(), g1.prev_depth.clone()
    if motion == "nonfinite":
        mv[:, 0, 2, :] = math.nan
        mv[:, 1, 3, :5] = math.inf
        mv[:, 0, 4, 5:9] = -math.inf
        mv[:, :, 5, 10:14] = 1e30  # far outside the image: the distances overflow
        mv[:, 1, 6, 14:20] = 3.0e3
        pz[:, 0, 7, :6] = math.inf
        pz[:, 0, 7, 6:9] = 0.0
        pz[:, 0, 7, 9:12] = -2.0
        pz[:, 0, 8, :] = math.nan
    calls = _spy(monkeypatch, "tssao_confidence")
    masks = [(None, None)] if motion == "camera" else [moving, (moving[0], None), (None, None)]
    where = torch.rand(fr.valid.shape, generator=torch.Generator().manual_seed(2)) < 0.6
    for m in masks:
        for w in (None, where):
            ref, got = _confidence_both(fr, prev, mv, pz, kern, s, m, where=w)
            assert got.dtype == dtype and torch.equal(ref, got), (m[0] is None, m[1] is None, w is None)
            assert not torch.isnan(got).any()
    assert calls == [True] * (2 * len(masks))
    if motion != "camera":
        assert float(got.min()) < 1.0


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_tssao_camera_only_frames_compiled_is_torch(_built, isa, dtype, monkeypatch):
    """TemporalSSAO over frames where only the camera moves and ``scene_static`` is False (the invalidation
    runs everywhere, no previous mask): the compiled passes give the torch path's AO, counts and confidence."""
    sc = _scene(still=True)
    frames = []
    for f in range(3):
        cam, pc = _cameras(f, 2, False), _cameras(max(f - 1, 0), 2, False)
        frames.append((sc.render(cam, 0.0, prev=(pc, 0.0), dtype=dtype), cam))
    calls = _spy(monkeypatch, "tssao_confidence")
    outs = []
    for on in (False, True):
        old = kernels.set_enabled(on)
        try:
            t, stream, res = TemporalSSAO(samples=4, radius=1.0, normal="shading"), FrameStream(), []
            for g, c in frames:
                res.append((t.update(stream.next(g, c, scene_static=False)), t.samples, t.confidence))
            outs.append(res)
        finally:
            kernels.set_enabled(old)
    assert calls == [True, True]
    for r, g in zip(*outs):
        assert all((x is None and y is None) or torch.equal(x, y) for x, y in zip(r, g))
    assert outs[1][-1][2] is not None


def test_fused_invalidation_empty_selection_and_batch(_built):
    """No selected entry (an empty ``where``) and B = 0: all ones, the kernel not needed."""
    fr, prev, g1, kern, s, moving = _pair(1, False, torch.float32)
    out = invalidation_confidence(fr, prev, g1.motion, g1.prev_depth, kern, s, where=torch.zeros_like(fr.valid),
                                  moving=moving)
    assert torch.equal(out, torch.ones_like(out))
    sel = torch.zeros(1, 0, dtype=torch.int64)
    ok = torch.zeros(1, 0, dtype=torch.bool)
    out = torch.ones(fr.valid.shape)
    offsets = kern[:3] * 1.0
    assert tssao._invalidation_native(fr, prev, g1.motion, g1.prev_depth, sel, ok, offsets, s, moving, out)
    assert torch.equal(out, torch.ones_like(out))


def _region_reference(moving, motion, depth, camera, settings):
    """The old formulation of invalidation_region (boolean indexing, a float max filter, repeat_interleave)."""
    from tctorch.core import window

    b, _, h, w = moving.shape
    if not bool(moving.any()):
        return moving.clone()
    r = float(settings.radius)
    z_min = float(depth[moving].min())
    f = float(camera.intrinsics[:, :2, :2].abs().amax())
    if camera.orthographic:
        reach = r * f
    elif z_min - 2.0 * r > tssao.INVALIDATION_FLOOR * r:
        reach = r * f / (z_min - 2.0 * r)
    else:
        return torch.ones_like(moving)
    speed = motion.abs().amax(1, keepdim=True)[moving]
    speed = speed[torch.isfinite(speed)]
    reach += (float(speed.max()) if speed.numel() else 0.0) + tssao.INVALIDATION_POOL + 1.0
    if not reach < h + w:
        return torch.ones_like(moving)
    blk = tssao.REGION_BLOCK
    coarse = torch.nn.functional.max_pool2d(moving.to(torch.float32), blk, blk, ceil_mode=True)
    coarse = window.max_filter(coarse, int(math.ceil(reach / blk)))
    return coarse.repeat_interleave(blk, 2).repeat_interleave(blk, 3)[:, :, :h, :w] > 0


@pytest.mark.parametrize("on", [False, True])
@pytest.mark.parametrize("case", range(len(CASES)))
def test_invalidation_region_is_the_old_formulation(isa, case, on):
    """invalidation_region by masked torch reductions (kernels off) and by the compiled reductions
    (tssao_region_stats) equals its old formulation, with non-finite and fast motion, an empty mask, image
    sizes not a multiple of the block, near objects."""
    from tctorch.techniques.tssao import invalidation_region

    b, ortho = CASES[case]
    (_, _), (g, cam) = _frames(2, b, ortho, torch.float32)
    s = TSSAOSettings(samples=4, radius=0.3)
    moving = g.object_id == 2
    gen = torch.Generator().manual_seed(4)
    partial = False
    for trial in range(7):
        mv, z = g.motion.clone(), g.depth
        m = moving
        if trial == 1:
            mv[:, 0][moving[:, 0]] = math.nan
        elif trial == 2:
            mv[:, 1, 10:, :] = math.inf
            mv[:, 0, :, 3] = 4.0
        elif trial == 3:
            m = torch.zeros_like(moving)
        elif trial == 4:
            m = torch.rand(moving.shape, generator=gen) < 0.02
        elif trial == 5:
            mv = mv * 40.0  # reaches every pixel
        elif trial == 6:  # a larger image, one slow moving pixel: a region of a few blocks
            m = torch.zeros(b, 1, 90, 125, dtype=torch.bool)
            m[:, :, 40, 60] = True
            z, mv = torch.full(m.shape, 10.0), torch.zeros(b, 2, 90, 125)
            mv[:, 0, 40, 60] = 1.5
        for r in (0.3, 2.0):
            s = TSSAOSettings(samples=4, radius=r)
            old = kernels.set_enabled(on)
            try:
                got = invalidation_region(m, mv, z, cam, s)
            finally:
                kernels.set_enabled(old)
            ref = _region_reference(m, mv, z, cam, s)
            assert got.shape == ref.shape and got.dtype == torch.bool and torch.equal(got, ref), (trial, r)
            partial |= bool(got.any()) and not bool(got.all())
    assert partial  # some region is neither empty nor the whole image


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("case", range(len(CASES)))
def test_filter_radii_compiled_are_torch(_built, isa, dtype, case, monkeypatch):
    """convergence_filter with the compiled radii (tssao_filter_radius) gives the torch passes' bits on counts
    of every radius and odd ones (0, below k, huge), background included; converged everywhere: the
    AO unchanged (a copy) on both paths."""
    fr, s, ao, samples = _filter_inputs(case, dtype, 6, 0)
    samples[:, :, 0, :5] = 1e38 if dtype == torch.float32 else 1e300
    samples[:, :, 1, :5] = 1e30
    samples[:, :, 2, :5] = 0.0
    samples[:, :, 3, :5] = 2.5
    radius = _spy(monkeypatch, "tssao_filter_radius")
    for counts in (samples, torch.full_like(samples, 500.0)):
        outs = _filter_both(fr, ao, counts, s)
        assert outs[1].dtype == ao.dtype and torch.equal(outs[0], outs[1])
    assert len(radius) == 2 and radius[0][0] is not None and radius[1][0] is None
    assert torch.equal(outs[1], ao)  # all converged
