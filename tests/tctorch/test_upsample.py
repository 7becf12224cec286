"""Joint bilateral upsampling and the spatio-temporal upsampler (tctorch.techniques.upsample)."""

from __future__ import annotations

import math

import pytest
import torch

from tctorch import Camera, GBuffer
from tctorch.core import kernels
from tctorch.core.errors import DTypeError, NonFiniteError, SettingsError, ShapeError
from tctorch.core.frame import FrameStream
from tctorch.techniques import upsample as up_module
from tctorch.techniques.upsample import (
    JointBilateralSettings,
    JointBilateralUpsample,
    SpatioTemporalSettings,
    SpatioTemporalUpsampler,
    joint_bilateral_upsample,
    joint_bilateral_weights,
    low_camera,
    nearest_upsample,
    phase_jitter,
    resize_upsample,
    sample_phase,
    sample_phases,
)

from conftest import assert_close


# ------------------------------------------------------------------------------ scenes
def _regions(b, h, w, seed=0):
    """Piecewise-constant guides on an (h, w) grid: a few rectangles of their own id, depth and normal."""
    g = torch.Generator().manual_seed(seed)
    ids = torch.zeros(b, 1, h, w, dtype=torch.int32)
    for bi in range(b):
        for r in range(3):
            y0, x0 = int(torch.randint(0, h, (1,), generator=g)), int(torch.randint(0, w, (1,), generator=g))
            ids[bi, 0, y0:y0 + h // 2, x0:x0 + w // 3] = r + 1
    depth = (1.0 + ids.double()).to(torch.float64) * 2.0
    normals = torch.nn.functional.normalize(torch.randn(5, 3, generator=g, dtype=torch.float64), dim=1)
    normal = normals[ids[:, 0].long()].permute(0, 3, 1, 2).contiguous()
    hit = ids >= 0
    return ids, depth, normal, hit


def _gb(ids, depth, normal, hit=None):
    hit = torch.ones_like(ids, dtype=torch.bool) if hit is None else hit
    return GBuffer(hit=hit, depth=depth, normal=normal, object_id=ids)


def _decimate_gb(gb: GBuffer, f: int, phase=(0, 0)) -> GBuffer:
    a, c = phase
    return GBuffer(**{k: v[:, :, a::f, c::f].contiguous() for k, v in gb.items()})


def _smooth_guides(b, h, w, dtype=torch.float64, seed=1):
    g = torch.Generator().manual_seed(seed)
    depth = 2.0 + torch.rand(b, 1, h, w, generator=g, dtype=dtype)
    normal = torch.nn.functional.normalize(torch.randn(b, 3, h, w, generator=g, dtype=dtype)
                                           + torch.tensor([0, 0, 3.0], dtype=dtype)[:, None, None], dim=1)
    ids = torch.randint(0, 2, (b, 1, h, w), generator=g, dtype=torch.int32)
    hit = torch.rand(b, 1, h, w, generator=g) > 0.1
    depth = torch.where(hit, depth, torch.full_like(depth, math.inf))
    normal = torch.where(hit, normal, torch.zeros_like(normal))
    ids = torch.where(hit, ids, torch.full_like(ids, -1))
    return GBuffer(hit=hit, depth=depth, normal=normal, object_id=ids)


# ----------------------------------------------------------------------- slow reference
def _slow(low, lg, hg, f, jl, jh, s: JointBilateralSettings):
    """Per pixel, per tap: Kopf's weights written out with Python floats."""
    b, c, h, w = low.shape
    H, W = f * h, f * w
    k = s.taps
    out = torch.zeros(b, c, H, W, dtype=torch.float64)

    def cls(g, bi, y, x):
        if not bool(g.hit[bi, 0, y, x]):
            return -1
        return max(int(g.object_id[bi, 0, y, x]), 0) if s.object_id else 0

    for bi in range(b):
        for I in range(H):  # noqa: E741 (full-resolution row, as in the paper)
            for J in range(W):
                uy = (I + 0.5 + float(jh[bi, 1])) / f - 0.5 - float(jl[bi, 1])
                ux = (J + 0.5 + float(jh[bi, 0])) / f - 0.5 - float(jl[bi, 0])
                sy, sx = math.ceil(uy - k / 2), math.ceil(ux - k / 2)
                cp = cls(hg, bi, I, J)
                zp = float(hg.depth[bi, 0, I, J])
                zp_ok = bool(hg.hit[bi, 0, I, J]) and math.isfinite(zp) and zp > 0
                zero3 = torch.zeros(3, dtype=torch.float64)
                npv = hg.normal[bi, :, I, J].double() if bool(hg.hit[bi, 0, I, J]) else zero3
                taps = []
                for ty in range(k):
                    for tx in range(k):
                        qy, qx = sy + ty, sx + tx
                        if not (0 <= qy < h and 0 <= qx < w):
                            continue
                        ws = math.exp(-((uy - qy) ** 2 + (ux - qx) ** 2) / (2 * s.sigma_spatial ** 2))
                        wr = 1.0 if cls(lg, bi, qy, qx) == cp else 0.0
                        if s.depth:
                            zq = float(lg.depth[bi, 0, qy, qx])
                            zq_ok = bool(lg.hit[bi, 0, qy, qx]) and math.isfinite(zq) and zq > 0
                            r = (zq if zq_ok else 0.0) * (1.0 / zp if zp_ok else 0.0) - 1.0
                            wr *= math.exp(-0.5 * r * r / s.sigma_depth ** 2)
                        if s.normal:
                            nq = lg.normal[bi, :, qy, qx].double() if bool(lg.hit[bi, 0, qy, qx]) else zero3
                            e = 1.0 - float((npv * nq).sum())
                            wr *= math.exp(-e / s.sigma_normal)
                        taps.append((ws, wr, low[bi, :, qy, qx].double()))
                den = sum(a * r for a, r, _ in taps)
                if den > 0:
                    out[bi, :, I, J] = sum(a * r * v for a, r, v in taps) / den
                else:
                    out[bi, :, I, J] = sum(a * v for a, _, v in taps) / sum(a for a, _, _ in taps)
    return out


# ----------------------------------------------------------------------------- the filter
@pytest.mark.parametrize("f,k", [(2, 2), (3, 2), (4, 2), (2, 3), (4, 4), (3, 3)])
def test_matches_slow_loop(f, k):
    b, h, w = 2, 4, 5
    lg = _smooth_guides(b, h, w, seed=2)
    hg = _smooth_guides(b, f * h, f * w, seed=3)
    low = torch.randn(b, 2, h, w, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    g = torch.Generator().manual_seed(5)
    jl = torch.rand(b, 2, generator=g, dtype=torch.float64) - 0.5
    jh = torch.rand(b, 2, generator=g, dtype=torch.float64) - 0.5
    s = JointBilateralSettings(taps=k, sigma_depth=0.3, sigma_normal=0.5, sigma_spatial=0.8)
    got = joint_bilateral_upsample(low, lg, hg, f, jl, jh, s)
    want = _slow(low, lg, hg, f, jl, jh, s)
    assert_close(got, want)


@pytest.fixture
def torch_path():
    """The torch reference path of the filter (the compiled kernel switched off)."""
    old = kernels.set_enabled(False)
    yield
    kernels.set_enabled(old)


@pytest.mark.parametrize("f,k", [(3, 2), (2, 3)])
def test_torch_path_matches_slow_loop(f, k, torch_path):
    b, h, w = 1, 3, 4
    lg, hg = _smooth_guides(b, h, w, seed=12), _smooth_guides(b, f * h, f * w, seed=13)
    low = torch.randn(b, 2, h, w, dtype=torch.float64, generator=torch.Generator().manual_seed(14))
    # (no pixel halfway between two windows: there either window is "the k nearest")
    jl, jh = torch.tensor([[0.13, -0.27]], dtype=torch.float64), torch.tensor([[-0.07, 0.31]], dtype=torch.float64)
    s = JointBilateralSettings(taps=k, sigma_depth=0.3, sigma_normal=0.5, sigma_spatial=0.8)
    assert_close(joint_bilateral_upsample(low, lg, hg, f, jl, jh, s), _slow(low, lg, hg, f, jl, jh, s))


def _both_paths(*args, **kw):
    old = kernels.set_enabled(False)
    try:
        ref = joint_bilateral_upsample(*args, **kw)
    finally:
        kernels.set_enabled(old)
    return joint_bilateral_upsample(*args, **kw), ref


@pytest.mark.skipif(not kernels.available(), reason="compiled kernels not built")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("f,k,terms", [(2, 2, (True, True, True)), (3, 2, (True, False, True)),
                                       (4, 2, (False, True, False)), (4, 3, (True, True, True)),
                                       (2, 4, (False, False, True)), (5, 8, (True, True, True))])
def test_kernel_equals_torch_path(dtype, f, k, terms):
    b, h, w = 2, 5, 7
    lg, hg = _smooth_guides(b, h, w, seed=8), _smooth_guides(b, f * h, f * w, seed=9)
    # a few full-resolution ids no sample has (the spatial fallback) and background on both sides
    hg.object_id[:, :, :f, :2 * f] = 7
    low = torch.rand(b, 3, h, w, dtype=torch.float64, generator=torch.Generator().manual_seed(10)).to(dtype)
    g = torch.Generator().manual_seed(11)
    jl = torch.rand(b, 2, generator=g, dtype=torch.float64) - 0.5
    jh = torch.rand(b, 2, generator=g, dtype=torch.float64) - 0.5
    s = JointBilateralSettings(taps=k, depth=terms[0], normal=terms[1], object_id=terms[2], sigma_depth=0.2)
    got, ref = _both_paths(low, lg, hg, f, jl, jh, s)
    assert got.dtype == dtype and bool(torch.isfinite(got).all())
    # float32: within a few roundings of each other (both shift by the pixel's exact best tap)
    assert_close(got, ref, atol=1e-12 if dtype == torch.float64 else 2e-6, rtol=0)


@pytest.mark.skipif(not kernels.available(), reason="compiled kernels not built")
def test_kernel_small_images_and_threads():
    for h, w, f in ((1, 1, 4), (1, 3, 2), (70, 3, 2)):  # smaller than a block; more rows than one band
        lg, hg = _smooth_guides(1, h, w, seed=15), _smooth_guides(1, f * h, f * w, seed=16)
        low = torch.rand(1, 2, h, w, dtype=torch.float64)
        before = torch.get_num_threads()
        torch.set_num_threads(2)
        try:
            got, ref = _both_paths(low, lg, hg, f, phase_jitter((f - 1, 0), f))
        finally:
            torch.set_num_threads(before)
        assert_close(got, ref, atol=1e-12, rtol=0)


def test_kernel_not_used_for_gradients(monkeypatch):
    calls = []
    monkeypatch.setattr(up_module, "_native_upsample", lambda *a: calls.append(1))
    lg, hg = _smooth_guides(1, 3, 4), _smooth_guides(1, 6, 8)
    low = torch.rand(1, 1, 3, 4, dtype=torch.float64, requires_grad=True)
    joint_bilateral_upsample(low, lg, hg, 2).sum().backward()
    assert not calls and low.grad is not None


def test_matches_slow_loop_without_optional_terms():
    b, h, w, f = 1, 3, 4, 3
    lg, hg = _smooth_guides(b, h, w, seed=6), _smooth_guides(b, f * h, f * w, seed=7)
    low = torch.randn(b, 1, h, w, dtype=torch.float64)
    s = JointBilateralSettings(depth=False, normal=False, object_id=False, taps=3)
    jl = torch.tensor([[0.1, -0.3]], dtype=torch.float64)
    assert_close(joint_bilateral_upsample(low, lg, hg, f, jl, None, s), _slow(low, lg, hg, f, jl, torch.zeros(1, 2), s))
    lg2 = GBuffer(hit=lg.hit)  # the terms that are off need no layers
    hg2 = GBuffer(hit=hg.hit)
    want = _slow(low, lg, hg, f, jl, torch.zeros(1, 2), s)
    assert_close(joint_bilateral_upsample(low, lg2, hg2, f, jl, None, s), want)


@pytest.mark.parametrize("f", [2, 3, 4])
def test_constant_stays_constant(f):
    b, h, w = 2, 5, 6
    lg, hg = _smooth_guides(b, h, w, torch.float32, 8), _smooth_guides(b, f * h, f * w, torch.float32, 9)
    low = torch.full((b, 3, h, w), 0.37)
    out = joint_bilateral_upsample(low, lg, hg, f, phase_jitter(sample_phase(3, f), f))
    assert out.shape == (b, 3, f * h, f * w)
    assert_close(out, torch.full_like(out, 0.37))


@pytest.mark.parametrize("f,k", [(2, 2), (4, 2), (4, 4), (3, 3)])
def test_weights_sum_to_one_and_are_the_filter(f, k):
    b, h, w = 2, 4, 4
    lg, hg = _smooth_guides(b, h, w, seed=10), _smooth_guides(b, f * h, f * w, seed=11)
    jl = torch.tensor([[0.2, -0.1], [-0.4, 0.3]], dtype=torch.float64)
    wts, idx = joint_bilateral_weights(lg, hg, f, jl, None, taps=k, dtype=torch.float64)
    assert wts.shape == idx.shape == (b, k * k, f * h, f * w)
    assert_close(wts.sum(1), torch.ones(b, f * h, f * w, dtype=torch.float64))
    assert bool((wts[idx < 0] == 0).all())
    low = torch.randn(b, 3, h, w, dtype=torch.float64)
    flat = low.reshape(b, 3, 1, h * w)
    gathered = torch.stack([flat[bi][:, 0][:, idx[bi].clamp_min(0)] for bi in range(b)])  # (B, 3, K, H, W)
    want = (gathered * wts[:, None]).sum(2)
    assert_close(joint_bilateral_upsample(low, lg, hg, f, jl, None, taps=k), want)


@pytest.mark.parametrize("f", [2, 3, 4])
def test_no_bleeding_across_edges(f):
    """Sampled from a full-resolution image constant per region of constant guides: reproduced inside the regions."""
    b, h, w = 2, 8, 9
    ids, depth, normal, hit = _regions(b, f * h, f * w, seed=f)
    hg = _gb(ids, depth, normal, hit)
    values = torch.randn(5, 3, dtype=torch.float64)
    full = values[ids[:, 0].long()].permute(0, 3, 1, 2)
    for phase in sample_phases(f):
        lg = _decimate_gb(hg, f, phase)
        low = full[:, :, phase[0]::f, phase[1]::f]
        out = joint_bilateral_upsample(low, lg, hg, f, phase_jitter(phase, f), object_id=True)
        # a pixel whose taps include a sample of its own region is exact (weights elsewhere are 0)
        wts, idx = joint_bilateral_weights(lg, hg, f, phase_jitter(phase, f), dtype=torch.float64)
        lid = lg.object_id.reshape(b, -1)
        own = torch.stack([(lid[bi][idx[bi].clamp_min(0)] == ids[bi, 0]) & (idx[bi] >= 0) for bi in range(b)])
        inside = own.any(1, keepdim=True).expand_as(out)
        assert bool(inside.float().mean() > 0.9)
        assert_close(out[inside], full[inside])
        # and with only the depth test (ids off): the depths differ by a factor >= 1.5 between regions
        out_d = joint_bilateral_upsample(low, lg, hg, f, phase_jitter(phase, f), object_id=False, normal=False,
                                         sigma_depth=0.02)
        assert_close(out_d[inside], full[inside], atol=1e-9, rtol=1e-9)


def test_factor_one_is_identity():
    lg = _smooth_guides(2, 5, 6, torch.float32)
    low = torch.rand(2, 3, 5, 6)
    assert joint_bilateral_upsample(low, lg, lg, 1) is low
    with pytest.raises(ShapeError):
        joint_bilateral_upsample(low, lg, _smooth_guides(2, 10, 12, torch.float32), 1)


def test_exact_phase_hits_the_sample():
    """A pixel with a sample at its centre and no range penalty anywhere: the nearest weight dominates."""
    f, h, w = 4, 3, 3
    hg = GBuffer(hit=torch.ones(1, 1, f * h, f * w, dtype=torch.bool))
    lg = GBuffer(hit=torch.ones(1, 1, h, w, dtype=torch.bool))
    low = torch.randn(1, 1, h, w, dtype=torch.float64)
    s = JointBilateralSettings(depth=False, normal=False, object_id=False, sigma_spatial=0.1)
    for phase in sample_phases(f):
        out = joint_bilateral_upsample(low, lg, hg, f, phase_jitter(phase, f), None, s)
        assert_close(out[:, :, phase[0]::f, phase[1]::f], low)
        assert_close(nearest_upsample(low, f, phase_jitter(phase, f))[:, :, phase[0]::f, phase[1]::f], low)


def test_background_stays_background():
    f, h, w = 2, 6, 6
    hg = _smooth_guides(1, f * h, f * w, seed=12)
    lg = _decimate_gb(hg, f)
    low = torch.where(lg.hit, torch.rand(1, 3, h, w, dtype=torch.float64), torch.zeros(()))
    out = joint_bilateral_upsample(low, lg, hg, f, phase_jitter((0, 0), f))
    assert bool(torch.isfinite(out).all())
    bg = ~hg.hit.expand_as(out)
    _, idx = joint_bilateral_weights(lg, hg, f, phase_jitter((0, 0), f))
    low_bg = (~lg.hit).reshape(-1)
    own_bg = (low_bg[idx.clamp_min(0)] & (idx >= 0)).any(1, keepdim=True)  # a background sample in the window
    assert bool(own_bg.any())
    assert bool((out[bg & own_bg.expand_as(out)] == 0).all())


def test_gradcheck_and_batch_and_noncontiguous():
    f, h, w = 2, 3, 4
    lg, hg = _smooth_guides(2, h, w, seed=13), _smooth_guides(2, f * h, f * w, seed=14)
    low = torch.randn(2, 2, h, w, dtype=torch.float64, requires_grad=True)
    jl = torch.tensor([[0.1, 0.2], [-0.3, 0.4]], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda x: joint_bilateral_upsample(x, lg, hg, f, jl), (low,))
    out = joint_bilateral_upsample(low, lg, hg, f, jl)
    for bi in range(2):
        one = joint_bilateral_upsample(low[bi:bi + 1], lg[bi], hg[bi], f, jl[bi])
        assert_close(out[bi:bi + 1], one)
    nc = low.detach().transpose(2, 3).contiguous().transpose(2, 3)
    assert not nc.is_contiguous() or nc.shape == low.shape
    assert_close(joint_bilateral_upsample(nc, lg, hg, f, jl), out.detach())
    m = JointBilateralUpsample(f, taps=2)
    assert_close(m(low, lg, hg, jl), out)
    assert "factor=2" in repr(m)


def test_gradcheck_with_nan_elsewhere():
    f, h, w = 2, 3, 3
    lg, hg = _smooth_guides(1, h, w, seed=15), _smooth_guides(1, f * h, f * w, seed=16)
    base = torch.randn(1, 1, h, w, dtype=torch.float64)
    base[0, 0, 0, 0] = math.nan
    mask = torch.ones_like(base)
    mask[0, 0, 0, 0] = 0

    def fn(x):
        out = joint_bilateral_upsample(torch.where(mask > 0, x, base), lg, hg, f)
        return torch.nan_to_num(out)

    assert torch.autograd.gradcheck(fn, (torch.randn(1, 1, h, w, dtype=torch.float64, requires_grad=True),))


def test_nan_stays_where_it_is():
    f, h, w = 4, 6, 7
    lg, hg = _smooth_guides(1, h, w, torch.float32, 17), _smooth_guides(1, f * h, f * w, torch.float32, 18)
    low = torch.rand(1, 3, h, w)
    low[0, 1, 2, 3] = math.nan
    low[0, 0, 4, 4] = math.inf
    jl = phase_jitter((1, 2), f)
    out = joint_bilateral_upsample(low, lg, hg, f, jl)
    near = nearest_upsample(low, f, jl)
    bad = ~torch.isfinite(near)
    assert bool((torch.isnan(out) == torch.isnan(near)).all())
    assert bool((torch.isinf(out) == torch.isinf(near)).all())
    assert bool(torch.isfinite(out[~bad]).all())
    # the other channels and pixels equal the filter of the finite samples alone (the bad ones weigh 0)
    clean = low.clone()
    clean[0, 1, 2, 3] = 0.0
    clean[0, 0, 4, 4] = 0.0
    assert_close(out[:, 2], joint_bilateral_upsample(clean, lg, hg, f, jl)[:, 2])


def test_bad_input():
    lg, hg = _smooth_guides(1, 3, 4, torch.float32), _smooth_guides(1, 6, 8, torch.float32)
    low = torch.rand(1, 3, 3, 4)
    for bad in (0, 2.0, True, -1):
        with pytest.raises(SettingsError):
            joint_bilateral_upsample(low, lg, hg, bad)
    with pytest.raises(ShapeError):
        joint_bilateral_upsample(low, lg, hg, 3)
    with pytest.raises(ShapeError):
        joint_bilateral_upsample(low, hg, hg, 2)
    with pytest.raises(ShapeError):
        joint_bilateral_upsample(torch.rand(3, 3, 4), lg, hg, 2)
    with pytest.raises(DTypeError):
        joint_bilateral_upsample(low.half(), lg, hg, 2)
    with pytest.raises(DTypeError):
        joint_bilateral_upsample(low.int(), lg, hg, 2)
    with pytest.raises(DTypeError):
        joint_bilateral_upsample(low, low, hg, 2)
    with pytest.raises(SettingsError):
        joint_bilateral_upsample(low, GBuffer(hit=lg.hit), hg, 2)  # depth term needs depth
    with pytest.raises(SettingsError):
        joint_bilateral_upsample(low, lg, hg, 2, taps=1)
    with pytest.raises(SettingsError):
        joint_bilateral_upsample(low, lg, hg, 2, sigma_depth=0.0)
    with pytest.raises(SettingsError):
        joint_bilateral_upsample(low, lg, hg, 2, unknown=1)
    with pytest.raises(ShapeError):
        joint_bilateral_upsample(low, lg, hg, 2, torch.zeros(3))
    with pytest.raises(SettingsError):
        joint_bilateral_upsample(low, lg, hg, 2, torch.tensor([math.nan, 0.0]))
    cam = Camera.from_fov(60, 5, 5)
    with pytest.raises(ShapeError):
        joint_bilateral_upsample(low, lg, hg, 2, cam)
    # empty images and batches: empty results
    e = _smooth_guides(0, 3, 4, torch.float32)
    e2 = _smooth_guides(0, 6, 8, torch.float32)
    assert joint_bilateral_upsample(torch.rand(0, 3, 3, 4), e, e2, 2).shape == (0, 3, 6, 8)
    z = GBuffer(hit=torch.ones(1, 1, 0, 4, dtype=torch.bool), depth=torch.ones(1, 1, 0, 4),
                normal=torch.ones(1, 3, 0, 4), object_id=torch.zeros(1, 1, 0, 4, dtype=torch.int32))
    z2 = GBuffer(hit=torch.ones(1, 1, 0, 8, dtype=torch.bool), depth=torch.ones(1, 1, 0, 8),
                 normal=torch.ones(1, 3, 0, 8), object_id=torch.zeros(1, 1, 0, 8, dtype=torch.int32))
    assert joint_bilateral_upsample(torch.rand(1, 2, 0, 4), z, z2, 2).shape == (1, 2, 0, 8)


def test_all_rejected_falls_back_to_spatial():
    """A full-resolution object that no sample sees: finite, the spatial weights alone."""
    f, h, w = 4, 4, 4
    hid = torch.zeros(1, 1, f * h, f * w, dtype=torch.int32)
    hid[..., 5:7, 5:7] = 3
    hg = GBuffer(hit=torch.ones_like(hid, dtype=torch.bool), object_id=hid)
    lg = GBuffer(hit=torch.ones(1, 1, h, w, dtype=torch.bool), object_id=torch.zeros(1, 1, h, w, dtype=torch.int32))
    low = torch.rand(1, 1, h, w, dtype=torch.float64)
    s = JointBilateralSettings(depth=False, normal=False)
    out = joint_bilateral_upsample(low, lg, hg, f, None, None, s)
    plain = joint_bilateral_upsample(low, lg, GBuffer(hit=hg.hit, object_id=torch.zeros_like(hid)), f, None, None, s)
    assert_close(out, plain)


# ------------------------------------------------------------------------------ phases
@pytest.mark.parametrize("f", [1, 2, 3, 4, 5])
def test_phases_tile_the_block(f):
    p = sample_phases(f)
    assert sorted(p) == [(a, c) for a in range(f) for c in range(f)]
    assert [sample_phase(k, f) for k in range(2 * f * f)] == list(p) * 2


def test_low_camera_samples_pixel_centres():
    cam = Camera.from_fov(50, 16, 12, jitter=(0.1, -0.2))
    for phase in sample_phases(4):
        lc = low_camera(cam, 4, phase)
        assert (lc.width, lc.height) == (4, 3)
        jl = lc.jitter[0]
        # low pixel (i, j)'s ray goes through full-resolution x = 4 (j + 0.5 + jx): pixel 4 j + column's centre
        assert_close(4 * (0.5 + jl[0]) - 0.5 - 0.1, float(phase[1]))
        assert_close(4 * (0.5 + jl[1]) - 0.5 + 0.2, float(phase[0]))
        ray_low = lc.ray_directions_view(dtype=torch.float64)[0, 1, 2]
        ray_high = cam.ray_directions_view(dtype=torch.float64)[0, 4 + phase[0], 8 + phase[1]]
        assert_close(ray_low, ray_high)
    with pytest.raises(ShapeError):
        low_camera(cam, 5, (0, 0))
    with pytest.raises(SettingsError):
        phase_jitter((0, 4), 4)


# ------------------------------------------------------------------------------ temporal
def _static_scene(f, h, w, seed=20):
    g = torch.Generator().manual_seed(seed)
    H, W = f * h, f * w
    ids, depth, normal, hit = _regions(1, H, W, seed)
    gb = GBuffer(hit=hit, depth=depth, normal=normal, object_id=ids, motion=torch.zeros(1, 2, H, W),
                 prev_depth=depth.clone())
    shade = torch.rand(1, 3, H, W, generator=g, dtype=torch.float64)  # view independent: fixed per pixel
    return gb, shade


@pytest.mark.parametrize("f", [2, 3, 4])
@pytest.mark.parametrize("spatial", [True, False])
def test_held_still_converges_to_full_resolution(f, spatial):
    gb, shade = _static_scene(f, 5, 6)
    up = SpatioTemporalUpsampler(factor=f, spatial_filter=spatial)
    stream = FrameStream()
    for k in range(f * f):
        frame = stream.next(gb)
        a, c = sample_phase(k, f)
        low = shade[:, :, a::f, c::f]
        out = up.update(frame, low, _decimate_gb(gb, f, (a, c)), phase_jitter((a, c), f))
        assert bool(torch.isfinite(out).all())
        if k < f * f - 1:
            assert not torch.equal(out, shade)
    assert_close(out, shade)
    assert bool((up.confidence == 1).all())
    # and it stays there
    for k in range(f * f, f * f + 3):
        a, c = sample_phase(k, f)
        out = up.update(stream.next(gb), shade[:, :, a::f, c::f], _decimate_gb(gb, f, (a, c)),
                        phase_jitter((a, c), f))
        assert_close(out, shade)
    assert float(up.gradient.abs().max()) == 0.0


def _converged(gb, shade, f):
    """An upsampler and its stream after the ``f * f`` frames that give every pixel its sample."""
    up = SpatioTemporalUpsampler(factor=f)
    stream = FrameStream()
    for k in range(f * f):
        a, c = sample_phase(k, f)
        up.update(stream.next(gb), shade[:, :, a::f, c::f], _decimate_gb(gb, f, (a, c)), phase_jitter((a, c), f))
    return up, stream


def test_change_hands_over_to_spatial_and_cut_restarts():
    f = 2
    gb, shade = _static_scene(f, 4, 4)
    up, stream = _converged(gb, shade, f)
    new = shade + 2.0  # the lighting changed everywhere (by more than gradient_scale, relative)
    a, c = sample_phase(4, f)
    lg = _decimate_gb(gb, f, (a, c))
    out = up.update(stream.next(gb), new[:, :, a::f, c::f], lg, phase_jitter((a, c), f))
    spatial = joint_bilateral_upsample(new[:, :, a::f, c::f], lg, gb, f, phase_jitter((a, c), f))
    assert float(up.gradient.min()) == 1.0  # the relative change > gradient_scale everywhere
    on = torch.zeros_like(out, dtype=torch.bool)
    on[:, :, a::f, c::f] = True
    assert_close(out[~on], spatial[~on])  # no confidence left off the new samples
    assert_close(out[on], new[:, :, a::f, c::f].flatten())  # the new samples at their pixels
    # a cut: no history, the spatial estimate (the exact samples at their pixels)
    out = up.update(stream.next(gb, cut=True), new[:, :, a::f, c::f], lg, phase_jitter((a, c), f))
    assert_close(out[:, :, a::f, c::f], new[:, :, a::f, c::f])
    assert_close(out, torch.lerp(spatial, out, up.confidence))


def test_measured_errors_decide_the_blend():
    f = 2
    gb, _ = _static_scene(f, 4, 6)
    flat = torch.full((1, 3, 8, 12), 0.5, dtype=torch.float64)
    up, stream = _converged(gb, flat, f)
    # a small change (well below gradient_scale): the cache keeps its confidence, but its measured
    # error is 0.02^2 while the spatial estimate of a constant has none, so the spatial one wins
    new = flat + 0.02
    a, c = sample_phase(4, f)
    lg = _decimate_gb(gb, f, (a, c))
    out = up.update(stream.next(gb), new[:, :, a::f, c::f], lg, phase_jitter((a, c), f))
    assert float(up.confidence.min()) > 0.9
    assert_close(out, new, atol=1e-9, rtol=0)
    # (textured shading whose cache is exact keeps the cache: the held-still tests)


def test_leave_one_out_matches_loop():
    lg = _smooth_guides(1, 4, 5, seed=30)
    low = torch.rand(1, 2, 4, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(31))
    low[0, 1, 2, 2] = math.nan
    s = JointBilateralSettings(sigma_depth=0.3, sigma_normal=0.5)
    pred, has = up_module._leave_one_out(low, lg, s)

    def cls(y, x):
        return max(int(lg.object_id[0, 0, y, x]), 0) if bool(lg.hit[0, 0, y, x]) else -1

    def z(y, x):
        v = float(lg.depth[0, 0, y, x])
        return v if math.isfinite(v) and v > 0 else 0.0

    for y in range(4):
        for x in range(5):
            ok = bool(torch.isfinite(low[0, :, y, x]).all())
            taps = []
            for dy in (-1, 0, 1):
                for dx in (-1, 0, 1):
                    qy, qx = y + dy, x + dx
                    if (dy, dx) == (0, 0) or not (0 <= qy < 4 and 0 <= qx < 5):
                        continue
                    if not bool(torch.isfinite(low[0, :, qy, qx]).all()):
                        continue
                    ws = math.exp(-(dy * dy + dx * dx) / (2 * s.sigma_spatial ** 2))
                    e = 1.0 - float((lg.normal[0, :, y, x] * lg.normal[0, :, qy, qx]).sum())
                    r = z(qy, qx) * (1.0 / z(y, x) if z(y, x) > 0 else 0.0) - 1.0
                    wr = (cls(qy, qx) == cls(y, x)) * math.exp(-e / s.sigma_normal - 0.5 * r * r / s.sigma_depth ** 2)
                    taps.append((ws, wr, low[0, :, qy, qx]))
            assert bool(has[0, 0, y, x]) == (ok and bool(taps))
            if not has[0, 0, y, x]:
                continue
            den = sum(a * r for a, r, _ in taps)
            want = (sum(a * r * v for a, r, v in taps) / den if den > 0
                    else sum(a * v for a, _, v in taps) / sum(a for a, _, _ in taps))
            assert_close(pred[0, :, y, x], want)


def test_error_settings_are_checked():
    for bad in (dict(spatial_error_scale=0.0), dict(error_power=-1.0), dict(error_window=4),
                dict(error_window=0), dict(error_window=2.0)):
        with pytest.raises(SettingsError):
            SpatioTemporalUpsampler(**bad)


def test_disocclusion_falls_back_to_spatial():
    f = 2
    gb, shade = _static_scene(f, 4, 6)
    up, stream = _converged(gb, shade, f)
    # everything is disoccluded: the previous depth no longer matches
    gb2 = GBuffer(**{**gb.layers(), "prev_depth": gb.depth * 3.0})
    a, c = sample_phase(4, f)
    lg = _decimate_gb(gb2, f, (a, c))
    low = shade[:, :, a::f, c::f]
    out = up.update(stream.next(gb2), low, lg, phase_jitter((a, c), f))
    spatial = joint_bilateral_upsample(low, lg, gb2, f, phase_jitter((a, c), f))
    miss = up.confidence < 1
    assert bool(miss.any())
    assert_close(out[miss.expand_as(out)], spatial[miss.expand_as(out)])


def test_temporal_bad_input_and_nan():
    f = 2
    gb, shade = _static_scene(f, 4, 4)
    up = SpatioTemporalUpsampler(factor=f)
    stream = FrameStream()
    lg = _decimate_gb(gb, f)
    low = shade[:, :, ::f, ::f]
    with pytest.raises(SettingsError):  # samples between pixel centres
        up.update(stream.next(gb), low, lg, torch.tensor([0.1, 0.0]))
    with pytest.raises(ShapeError):
        up.update(stream.next(gb), low[:, :, :3], lg, phase_jitter((0, 0), f))
    with pytest.raises(SettingsError):
        SpatioTemporalUpsampler(factor=0)
    with pytest.raises(SettingsError):
        SpatioTemporalUpsampler(gradient_scale=0.0)
    with pytest.raises(SettingsError):
        SpatioTemporalUpsampler(SpatioTemporalSettings(), factor=2)
    with pytest.raises(ShapeError):
        SpatioTemporalUpsampler(factor=3).update(stream.next(gb), low, lg, None)
    bad = low.clone()
    bad[0, 0, 1, 1] = math.nan
    for k in range(3):
        a, c = sample_phase(k, f)
        x = shade[:, :, a::f, c::f]
        if k == 1:  # the rule of every temporal technique: refused before the state changes
            before = up._state.clone()
            for v in (math.nan, math.inf):
                bad = x.clone()
                bad[0, 0, 1, 1] = v
                with pytest.raises(NonFiniteError):
                    up.update(stream.next(gb), bad, _decimate_gb(gb, f, (a, c)), phase_jitter((a, c), f))
            assert torch.equal(up._state, before)
        out = up.update(stream.next(gb), x, _decimate_gb(gb, f, (a, c)), phase_jitter((a, c), f))
    assert bool(torch.isfinite(up._state).all()) and bool(torch.isfinite(out).all())


# ------------------------------------------------------------------------------ resize baseline
def test_resize_puts_samples_at_their_positions():
    f = 4
    low = torch.randn(2, 3, 5, 6, dtype=torch.float64)
    for phase in sample_phases(f):
        jl = phase_jitter(phase, f)
        for mode in ("bilinear", "bicubic", "nearest"):
            out = resize_upsample(low, f, jl, None, mode)
            assert out.shape == (2, 3, 20, 24)
            assert_close(out[:, :, phase[0]::f, phase[1]::f], low)  # a pixel on a sample takes it
    # a linear ramp stays linear inside (bilinear), whatever the phase and the full-resolution jitter
    ramp = torch.arange(6, dtype=torch.float64).expand(1, 1, 5, 6)
    jl, jh = torch.tensor([[0.3, -0.2]], dtype=torch.float64), torch.tensor([[-0.1, 0.4]], dtype=torch.float64)
    out = resize_upsample(ramp, f, jl, jh)
    xs = (torch.arange(24, dtype=torch.float64) + 0.5 - 0.1) / f - 0.3 - 0.5
    inside = (xs >= 0) & (xs <= 5)
    assert_close(out[0, 0, :, inside], xs[inside].expand(20, -1))
    x = low.clone().requires_grad_(True)
    small = x[:1, :1, :3, :3].detach().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: resize_upsample(t, 2, jl), (small,))
    with pytest.raises(SettingsError):
        resize_upsample(low, 2, mode="area")
    assert resize_upsample(torch.rand(0, 3, 4, 4), 2).shape == (0, 3, 8, 8)


# ------------------------------------------------------------- background in thin gaps, held still
GAP_COLUMNS = ((0, 10, 0), (11, 18, 1), (20, 26, 2), (29, 32, 3))  # (first, end, id): gaps of 1, 2 and 3 px
GAP_HOLE = (12, 14)  # a one-pixel background hole inside object 1


def _gap_scene(background: str, b: int = 1, f: int = 4, h: int = 6, w: int = 8, seed=40):
    """``f h x f w`` float32 still scene: four full-height objects (own id, depth and normal) with
    background gaps of 1, 2 and 3 full-resolution pixels between them, thinner than the ``f``-pixel
    low-resolution grid, and a one-pixel hole; shading random per hit pixel, 0 ("black", the
    shaders' background) or random per pixel ("sky", a fixed environment) at background."""
    g = torch.Generator().manual_seed(seed)
    H, W = f * h, f * w
    ids = torch.full((b, 1, H, W), -1, dtype=torch.int32)
    for x0, x1, i in GAP_COLUMNS:
        ids[..., x0:x1] = i
    ids[..., GAP_HOLE[0], GAP_HOLE[1]] = -1
    hit = ids >= 0
    depth = torch.where(hit, 2.0 + 0.5 * ids.float(), torch.full((), math.inf))
    normals = torch.nn.functional.normalize(torch.tensor([[0.2, 0.1, -1.0], [-0.3, 0.0, -1.0], [0.0, 0.4, -1.0],
                                                          [0.1, -0.2, -1.0]]), dim=1)
    normal = torch.where(hit, normals[ids[:, 0].clamp_min(0).long()].permute(0, 3, 1, 2), torch.zeros(()))
    gb = GBuffer(hit=hit, depth=depth, normal=normal.contiguous(), object_id=ids, motion=torch.zeros(b, 2, H, W),
                 prev_depth=depth.clone())
    shade = torch.rand(b, 3, H, W, generator=g)
    if background == "black":
        shade = torch.where(hit, shade, torch.zeros(()))
    return gb, shade


def _hold(gb, shade, frames, f=4, camera=None, cameras=None, moved=None):
    """The upsampler's outputs over ``frames`` frames of ``gb`` (the phase cycling); ``cameras``: a
    camera per frame (else ``camera`` or none); ``moved``: a G-buffer used from frame 1 on instead."""
    up, stream, outs = SpatioTemporalUpsampler(factor=f), FrameStream(), []
    for k in range(frames):
        cam = cameras[k] if cameras is not None else camera
        g = gb if moved is None or k == 0 else moved
        a, c = sample_phase(k, f)
        jl = phase_jitter((a, c), f) if cam is None else low_camera(cam, f, (a, c))
        outs.append(up.update(stream.next(g, cam), shade[:, :, a::f, c::f], _decimate_gb(g, f, (a, c)), jl))
    return up, outs


@pytest.mark.parametrize("background", ["black", "sky"])
@pytest.mark.parametrize("with_camera", [False, True])
def test_held_still_converges_in_thin_background_gaps(background, with_camera):
    f = 4
    gb, shade = _gap_scene(background)
    # the gaps' windows lack a background sample at most phases: the spatial estimate alone misses there
    assert not torch.equal(joint_bilateral_upsample(shade[:, :, ::f, ::f], _decimate_gb(gb, f), gb, f,
                                                    phase_jitter((0, 0), f))[..., 10], shade[..., 10])
    cam = Camera.from_fov(60, 32, 24) if with_camera else None
    up, outs = _hold(gb, shade, f * f + 3, f, cam)
    for k in range(f * f - 1, f * f + 3):  # every pixel, hit or background, once all phases were sampled
        assert_close(outs[k], shade, atol=1e-6, rtol=0)
    for k in range(f * f, f * f + 3):  # and no flicker
        assert torch.equal(outs[k], outs[k - 1])
    assert bool((up.confidence == 1).all())


def test_background_history_kept_while_objects_move_and_dropped_when_the_view_turns():
    f = 4
    gb, shade = _gap_scene("sky")
    # object 3 (uniformly shaded) slides along itself by half a pixel per frame, so the taps leave
    # the identity; the camera holds still, so the background's rays are the same and its history
    # stays: every pixel converges
    shade[..., 29:] = torch.where(gb.hit[..., 29:], torch.tensor([0.3, 0.6, 0.2])[:, None, None], shade[..., 29:])
    motion = torch.zeros_like(gb.motion)
    motion[:, 1, :, 29:] = 0.5
    moved = GBuffer(**{**gb.layers(), "motion": motion})
    cam = Camera.from_fov(60, 32, 24)
    up, outs = _hold(gb, shade, f * f + 2, f, cam, moved=moved)
    assert_close(outs[-1], shade, atol=1e-6, rtol=0)
    assert torch.equal(outs[-1][..., :29], outs[-2][..., :29])  # (the sliding object's bilinear fetch rounds)
    # the view turns a little at every frame: background rays change, so background history is refused
    turn = [Camera.from_fov(60, 32, 24, view_from_world=torch.tensor(
        [[math.cos(a), 0.0, math.sin(a), 0.0], [0.0, 1.0, 0.0, 0.0], [-math.sin(a), 0.0, math.cos(a), 0.0],
         [0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)) for a in (0.001 * k for k in range(f * f))]
    up, _ = _hold(gb, shade, f * f, f, cameras=turn, moved=moved)
    a, c = sample_phase(f * f - 1, f)
    fresh = torch.zeros_like(gb.hit)
    fresh[:, :, a::f, c::f] = True
    assert bool((up.confidence[~gb.hit & ~fresh] == 0).all())
    assert bool((up.confidence[~gb.hit & fresh] == 1).all())


def test_background_history_is_decided_per_batch_element():
    f = 4
    gb, shade = _gap_scene("sky", b=2)
    shade[..., 29:] = torch.where(gb.hit[..., 29:], torch.tensor([0.3, 0.6, 0.2])[:, None, None], shade[..., 29:])
    motion = torch.zeros_like(gb.motion)
    motion[1, 1, :, 29:] = 0.5  # element 1 moves (no cameras: its motion says so), element 0 holds still
    moved = GBuffer(**{**gb.layers(), "motion": motion})
    _, outs = _hold(gb, shade, f * f + 1, f, moved=moved)
    for i in range(2):
        _, one = _hold(gb[i], shade[i:i + 1], f * f + 1, f, moved=moved[i])
        assert_close(outs[-1][i:i + 1], one[-1], atol=1e-6, rtol=0)
    bg = ~gb.hit[:1].expand_as(shade[:1])
    assert_close(outs[-1][:1][bg], shade[:1][bg], atol=1e-6, rtol=0)
