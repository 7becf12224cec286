"""Tests of tctorch.utils.metrics against numpy/scipy references, masks, gradients and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.ndimage import correlate1d

from tctorch.core.errors import DTypeError, NonFiniteError, SettingsError, ShapeError
from tctorch.core.gbuffer import GBuffer
from tctorch.core.reproject import ReprojectSettings, reproject
from tctorch.utils.metrics import mse, psnr, rmse, ssim, temporal_flicker, warped_flicker

from conftest import assert_close

DTYPES = [torch.float32, torch.float64]


def images(b=2, c=3, h=20, w=24, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(b, c, h, w, generator=g, dtype=torch.float64)
    y = (x + 0.1 * torch.randn(b, c, h, w, generator=g, dtype=torch.float64)).clamp(0, 1)
    m = torch.rand(b, 1, h, w, generator=g) > 0.3
    return x.to(dtype), y.to(dtype), m


def np_masked_mean(v, m):
    """v (B,C,H,W), m (B,1,H,W) -> pooled and per-image mean over masked pixels, plain numpy."""
    mm = np.broadcast_to(m, v.shape)
    pooled = v[mm].mean()
    per = np.array([v[i][mm[i]].mean() for i in range(v.shape[0])])
    return pooled, per


# ------------------------------------------------------------------------------- mse/rmse/psnr
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("b", [1, 3])
def test_mse_rmse_psnr_vs_numpy(dtype, b):
    x, y, m = images(b=b, dtype=dtype)
    xn, yn, mn = x.double().numpy(), y.double().numpy(), m.numpy()
    sq = (xn - yn) ** 2
    assert_close(mse(x, y), sq.mean())
    assert_close(mse(x, y, reduction="none"), sq.reshape(b, -1).mean(1))
    pooled, per = np_masked_mean(sq, mn)
    assert_close(mse(x, y, m), pooled)
    assert_close(mse(x, y, m, reduction="none"), per)
    assert_close(rmse(x, y, m), math.sqrt(pooled))
    assert_close(rmse(x, y, m, reduction="none"), np.sqrt(per))
    assert_close(psnr(x, y, m), 10 * np.log10(1.0 / pooled))
    assert_close(psnr(x * 255, y * 255, m, data_range=255.0, reduction="none"), 10 * np.log10(1.0 / per), scale=10)
    assert mse(x, y).dtype == dtype and mse(x, y).shape == ()
    assert mse(x, y, reduction="none").shape == (b,)


def test_psnr_known_values_and_equal_images():
    x = torch.zeros(2, 3, 8, 8)
    assert_close(psnr(x + 0.1, x), 20.0, scale=10)
    assert_close(psnr(x + 0.01, x), 40.0, scale=10)
    assert_close(psnr(x + 2.0, x, data_range=2.0), 0.0, scale=10)
    assert torch.isinf(psnr(x, x)) and psnr(x, x) > 0


def test_mask_ignores_non_finite_invalid_pixels():
    x, y, m = images()
    xb, yb = x.clone(), y.clone()
    xb[~m.expand_as(x)] = float("nan")
    yb[~m.expand_as(y)] = float("inf")
    for f in (mse, rmse, psnr, ssim):
        v = f(xb, yb, m)
        assert torch.isfinite(v)
        assert_close(v, f(x, y, m))


def test_mask_all_true_equals_no_mask():
    x, y, _ = images()
    m = torch.ones(2, 1, 20, 24, dtype=torch.bool)
    for f in (mse, psnr, ssim):
        assert_close(f(x, y, m), f(x, y))
        assert_close(f(x, y, m, reduction="none"), f(x, y, reduction="none"))


def test_empty_mask_raises():
    x, y, m = images()
    with pytest.raises(ShapeError, match="no valid pixel"):
        mse(x, y, torch.zeros_like(m))
    m2 = m.clone()
    m2[1] = False
    mse(x, y, m2)  # pooled: image 0 still has valid pixels
    with pytest.raises(ShapeError, match=r"images \[1\] have no valid pixel"):
        mse(x, y, m2, reduction="none")


def test_half_inputs_compute_in_float32():
    x, y, m = images(dtype=torch.float32)
    for dt in (torch.float16, torch.bfloat16):
        v = mse(x.to(dt), y.to(dt), m)
        assert v.dtype == torch.float32
        assert_close(v, mse(x.to(dt).float(), y.to(dt).float(), m))


def test_non_contiguous_and_gradients():
    x, y, m = images()
    xt = x.transpose(2, 3).contiguous().transpose(2, 3)
    assert not xt.is_contiguous()
    assert_close(mse(xt, y, m), mse(x, y, m))
    xs, ys, ms = (t[:, :, :6, :7].contiguous() for t in (x, y, m))
    xs.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a: mse(a, ys, ms), (xs,))
    assert torch.autograd.gradcheck(lambda a: psnr(a, ys, ms, reduction="none"), (xs,))
    assert torch.autograd.gradcheck(lambda a: rmse(a, ys), (xs,))
    # gradient of masked MSE is 2 (x - y) / (count * C) at valid pixels and 0 elsewhere
    a = x.clone().requires_grad_(True)
    mse(a, y, m).backward()
    want = torch.where(m, 2 * (x - y), torch.zeros(())) / (int(m.sum()) * 3)
    assert_close(a.grad, want)


# ---------------------------------------------------------------------------------------- ssim
def np_ssim_map(x, y, data_range, window=11, sigma=1.5):
    """Reference SSIM map (Wang et al. 2004) with scipy, mirror (= torch 'reflect') borders."""
    r = window // 2
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()

    def blur(a):
        a = correlate1d(a, k, axis=-1, mode="mirror")
        return correlate1d(a, k, axis=-2, mode="mirror")

    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    mx, my = blur(x), blur(y)
    sxx, syy, sxy = blur(x * x) - mx * mx, blur(y * y) - my * my, blur(x * y) - mx * my
    return ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))


@pytest.mark.parametrize("dtype", DTYPES)
def test_ssim_vs_scipy_reference(dtype):
    x, y, m = images(dtype=dtype)
    ref = np_ssim_map(x.double().numpy(), y.double().numpy(), 1.0)
    assert_close(ssim(x, y), ref.mean(), scale=100)
    # with a mask: invalid pixels are 0 in both images, the map is averaged over valid pixels
    mn = m.numpy()
    ref = np_ssim_map(x.double().numpy() * mn, y.double().numpy() * mn, 1.0)
    pooled, per = np_masked_mean(ref, mn)
    assert_close(ssim(x, y, m), pooled, scale=100)
    assert_close(ssim(x, y, m, reduction="none"), per, scale=100)
    ref7 = np_ssim_map(x.double().numpy() * 4, y.double().numpy() * 4, 4.0, window=7)
    assert_close(ssim(x * 4, y * 4, data_range=4.0, window_size=7), ref7.mean(), scale=100)


def test_ssim_properties():
    x, y, _ = images()
    assert_close(ssim(x, x), 1.0)
    assert_close(ssim(x, y), ssim(y, x))
    assert float(ssim(x, y)) < float(ssim(x, 0.5 * x + 0.5 * y)) < 1.0
    assert float(ssim(x, 1 - x)) < 0  # anti-correlated
    # flat black images are equal: exactly 1 (no eps bias)
    z = torch.zeros(1, 1, 12, 12, dtype=torch.float64)
    assert float(ssim(z, z)) == 1.0


def test_ssim_gradcheck():
    x, y, m = images(b=1, c=1, h=7, w=8)
    xs = x.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a: ssim(a, y, m, window_size=5), (xs,))


def test_ssim_bad_input():
    x, y, _ = images()
    for ws in (4, 1, 0, 11.0, True):
        with pytest.raises(SettingsError, match="window_size"):
            ssim(x, y, window_size=ws)
    with pytest.raises(ShapeError, match="window_size // 2"):
        ssim(x[:, :, :5], y[:, :, :5])


# ------------------------------------------------------------------------------- bad input, all
@pytest.mark.parametrize("f", [mse, rmse, psnr, ssim])
def test_bad_input(f):
    x, y, m = images()
    with pytest.raises(ShapeError, match=r"target: dim 3 \('W'\) must be 24"):
        f(x, y[..., :-1])
    with pytest.raises(ShapeError, match=r"pred: expected shape \(B, C, H, W\)"):
        f(x[0], y[0])
    with pytest.raises(DTypeError, match="target: expected dtype torch.float64"):
        f(x, y.float())
    with pytest.raises(DTypeError, match="pred: expected a floating tensor"):
        f((x * 255).to(torch.uint8), y)
    with pytest.raises(DTypeError, match="mask: expected dtype"):
        f(x, y, m.float())
    with pytest.raises(ShapeError, match="mask: expected size 1 at dim 1"):
        f(x, y, m.expand(2, 3, 20, 24))
    with pytest.raises(ShapeError, match="non-empty"):
        f(x[:0], y[:0])
    with pytest.raises(SettingsError, match="reduction"):
        f(x, y, reduction="sum")
    bad = x.clone()
    bad[0, 0, 0, 0] = float("nan")
    with pytest.raises(NonFiniteError, match="pred: expected finite"):
        f(bad, y)
    with pytest.raises(DTypeError, match="expected a torch.Tensor"):
        f(x.numpy(), y)


@pytest.mark.parametrize("f", [psnr, ssim])
@pytest.mark.parametrize("r", [0.0, -1.0, float("nan")])
def test_bad_data_range(f, r):
    x, y, _ = images()
    with pytest.raises(SettingsError, match="data_range"):
        f(x, y, data_range=r)


# ----------------------------------------------------------------------------------- flicker
def np_flicker(f, m=None, g=None):
    d = f[1:] - f[:-1]
    if g is not None:
        d = d - (g[1:] - g[:-1])
    a = np.abs(d)
    if m is None:
        return a.mean(), a.reshape(a.shape[0], -1).mean(1)
    return np_masked_mean(a, m[1:] & m[:-1])


@pytest.mark.parametrize("dtype", DTYPES)
def test_temporal_flicker_vs_numpy(dtype):
    f, g, m = images(b=5, dtype=dtype)
    fn, gn, mn = f.double().numpy(), g.double().numpy(), m.numpy()
    pooled, per = np_flicker(fn)
    assert_close(temporal_flicker(f), pooled)
    assert_close(temporal_flicker(f, reduction="none"), per)
    pooled, per = np_flicker(fn, mn)
    assert_close(temporal_flicker(f, m), pooled)
    assert_close(temporal_flicker(f, m, reduction="none"), per)
    pooled, per = np_flicker(fn, mn, gn)
    assert_close(temporal_flicker(f, m, reference=g), pooled)
    assert_close(temporal_flicker(f, m, reference=g, reduction="none"), per)


def test_temporal_flicker_properties():
    static = torch.rand(1, 3, 8, 8).expand(4, 3, 8, 8)
    assert float(temporal_flicker(static)) == 0.0
    ramp = torch.arange(4.0).view(4, 1, 1, 1).expand(4, 2, 5, 5)
    assert_close(temporal_flicker(ramp), 1.0)
    assert_close(temporal_flicker(ramp, reference=ramp), 0.0)  # the change the reference has too
    # alternating frames flicker by their difference
    alt = torch.stack([torch.zeros(3, 4, 4), torch.ones(3, 4, 4)] * 2)
    assert_close(temporal_flicker(alt, reduction="none"), [1.0, 1.0, 1.0])


def test_temporal_flicker_gradcheck_and_bad_input():
    f = torch.rand(3, 2, 4, 5, dtype=torch.float64, requires_grad=True)
    m = torch.rand(3, 1, 4, 5) > 0.2
    g = torch.rand(3, 2, 4, 5, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda a: temporal_flicker(a, m, reference=g), (f,))
    with pytest.raises(ShapeError, match="T >= 2"):
        temporal_flicker(f[:1])
    with pytest.raises(ShapeError, match=r"frames: expected shape \(T, C, H, W\)"):
        temporal_flicker(f[0])
    with pytest.raises(ShapeError, match="mask"):
        temporal_flicker(f, m[:2])
    with pytest.raises(ShapeError, match="reference"):
        temporal_flicker(f, reference=g[:2])
    with pytest.raises(ShapeError, match="non-empty"):
        temporal_flicker(f[:, :0])
    bad = f.detach().clone()
    bad[1, 0, 0, 0] = float("inf")
    with pytest.raises(NonFiniteError, match="frames"):
        temporal_flicker(bad)
    mm = torch.ones(3, 1, 4, 5, dtype=torch.bool)
    mm[1, 0, 0, 0] = False
    assert torch.isfinite(temporal_flicker(bad, mm))


# ------------------------------------------------------------------------------ warped flicker
def moving_sequence(t=4, shift=1, h=10, w=12, seed=0):
    """A pattern moving ``shift`` px right per frame: frame t = roll(base, t * shift) in x."""
    base = torch.rand(1, 3, h, w, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return torch.cat([torch.roll(base, k * shift, dims=3) for k in range(t)])


def test_warped_flicker_precomputed_and_function():
    f = moving_sequence()
    assert float(temporal_flicker(f)) > 0.1  # plain flicker counts the motion
    warped = torch.roll(f[:-1], 1, dims=3)
    assert float(warped_flicker(f, warped)) == 0.0
    assert float(warped_flicker(f, lambda t, prev: (torch.roll(prev, 1, dims=3), None))) == 0.0
    # a wrong warp shows up, and per-pair matches the plain difference of the warped frames
    per = warped_flicker(f, f[:-1], reduction="none")
    assert_close(per, temporal_flicker(f, reduction="none"))
    # valid masks exclude pixels
    noisy = warped.clone()
    noisy[:, :, :, 0] += 1.0  # wrong in column 0 only
    valid = torch.ones(3, 1, 10, 12, dtype=torch.bool)
    valid[..., 0] = False
    assert float(warped_flicker(f, noisy, valid)) == 0.0
    assert_close(warped_flicker(f, noisy), 3 * 10 / (3 * 10 * 12))


def test_warped_flicker_with_reproject():
    # backward motion of a pattern moving +1 px in x: the point at p was at p - (1, 0)
    f = moving_sequence(t=3)
    b, h, w = 1, 10, 12
    motion = torch.zeros(b, 2, h, w, dtype=torch.float64)
    motion[:, 0] = -1.0
    gb = GBuffer(hit=torch.ones(b, 1, h, w, dtype=torch.bool), motion=motion)
    s = ReprojectSettings(depth=False, normal=False, object_id=False)

    def warp(t, prev):
        r = reproject(prev, gb, gb, s)
        return r.values, r.valid

    v = warped_flicker(f, warp)
    assert float(v) < 1e-12  # column 0 misses (outside) and is excluded; the rest is exact
    pooled, per = warped_flicker(f, warp), warped_flicker(f, warp, reduction="none")
    assert per.shape == (2,) and torch.isfinite(pooled)


def test_warped_flicker_gradcheck():
    f = torch.rand(3, 2, 4, 5, dtype=torch.float64, requires_grad=True)
    valid = torch.rand(2, 1, 4, 5) > 0.3
    assert torch.autograd.gradcheck(
        lambda a: warped_flicker(a, lambda t, p: (0.5 * torch.roll(p, 1, 3), valid[t - 1:t])), (f,))
    wp = torch.rand(2, 2, 4, 5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: warped_flicker(a, b, valid), (f, wp))


def test_warped_flicker_bad_input():
    f = moving_sequence()
    with pytest.raises(ShapeError, match=r"expected 3 frames \(T - 1\)"):
        warped_flicker(f, f)
    with pytest.raises(ShapeError, match="warped_previous"):
        warped_flicker(f, f[:3, :2])
    with pytest.raises(SettingsError, match="valid"):
        warped_flicker(f, lambda t, p: (p, None), valid=torch.ones(3, 1, 10, 12, dtype=torch.bool))
    with pytest.raises(DTypeError, match="tuple"):
        warped_flicker(f, lambda t, p: p)
    with pytest.raises(ShapeError, match=r"warped_previous\(1, ...\)\[0\]"):
        warped_flicker(f, lambda t, p: (p[..., :-1], None))
    with pytest.raises(DTypeError, match=r"warped_previous\(1, ...\)\[1\]"):
        warped_flicker(f, lambda t, p: (p, torch.ones(1, 1, 10, 12)))
    with pytest.raises(ShapeError, match="T >= 2"):
        warped_flicker(f[:1], f[:0])
    with pytest.raises(DTypeError, match="mask"):
        warped_flicker(f, f[:-1], valid=torch.ones(3, 1, 10, 12))
    with pytest.raises(SettingsError, match="reduction"):
        warped_flicker(f, f[:-1], reduction="max")
