"""Tests of tctorch.core.accumulate: EMA, history length, moments, alpha bounds (the cache: test_cache.py)."""

from __future__ import annotations

import math

import pytest
import torch

from tctorch.core.accumulate import (
    AccumulateSettings,
    Accumulation,
    Accumulator,
    accumulate,
    alpha_blur_bound,
    alpha_signal_bound,
    blur_variance,
    blur_variance_table,
    blur_weight,
    ema,
    equivalent_samples,
    history_alpha,
    signal_residual,
    simulate_blur_variance,
)
from tctorch.core.errors import DTypeError, SettingsError, ShapeError

from conftest import assert_close

G = torch.Generator().manual_seed(1234)


def _rand(*shape, dtype=torch.float32):
    return torch.rand(*shape, generator=G, dtype=torch.float64).to(dtype)


# ------------------------------------------------------------------------------- ema
def test_equivalent_samples_values():
    assert equivalent_samples(0.2) == pytest.approx(9.0)
    assert equivalent_samples(0.1) == pytest.approx(19.0)
    assert equivalent_samples(0.05) == pytest.approx(39.0)
    assert equivalent_samples(1.0) == 1.0
    assert_close(equivalent_samples(torch.tensor([0.2, 0.5])), [9.0, 3.0])
    with pytest.raises(SettingsError):
        equivalent_samples(0.0)


@pytest.mark.parametrize("alpha", [0.05, 0.2, 0.5])
def test_ema_variance_of_iid_noise_matches_n_alpha(alpha):
    """Steady-state variance of an EMA of iid noise is Var / N_alpha, within 3 %, over many pixels."""
    g = torch.Generator().manual_seed(7)
    pixels = 200_000
    f = torch.randn(pixels, generator=g, dtype=torch.float64)
    warm = int(20 / alpha)  # (1 - a)^(2 warm) < 1e-17: the start value is forgotten
    for _ in range(warm):
        ema(f.view(1, 1, 1, -1), torch.randn(1, 1, 1, pixels, generator=g, dtype=torch.float64), alpha,
            out=f.view(1, 1, 1, -1))
    var = float(f.var())
    assert var == pytest.approx(1.0 / equivalent_samples(alpha), rel=0.03)


def test_ema_constant_signal_does_not_drift():
    h = torch.full((1, 3, 4, 4), 0.7312)
    s = h.clone()
    for _ in range(10_000):
        ema(h, s, 0.1, out=h)
    assert (h - s).abs().max() < 1e-5  # the cache's history-length path: test_cache.py


def test_ema_alpha_limits():
    h, s = _rand(1, 2, 3, 3), _rand(1, 2, 3, 3)
    assert torch.equal(ema(h, s, 1.0), s)
    assert torch.equal(ema(h, s, 0.0), h)
    tiny = h.clone()
    for _ in range(1000):
        ema(tiny, s, 1e-6, out=tiny)
    assert torch.isfinite(tiny).all()
    assert ((tiny - h).abs() <= (s - h).abs() * 2e-3 + 1e-6).all()  # moved ~1e-3 of the way
    acc = accumulate(s, Accumulation(h, h * h, torch.ones(1, 1, 3, 3), torch.ones(1, 1, 3, 3), torch.ones(1, 1, 3, 3)),
                     None, AccumulateSettings(alpha=1e-6, use_length=False))
    assert torch.isfinite(acc.mean).all() and torch.isfinite(acc.variance()).all()


def test_ema_misses_take_sample_and_ignore_nan():
    h, s = _rand(1, 3, 4, 4), _rand(1, 3, 4, 4)
    valid = torch.ones(1, 1, 4, 4, dtype=torch.bool)
    valid[..., 0, :] = False
    h[..., 0, :] = float("nan")
    f = ema(h, s, 0.3, valid)
    assert torch.equal(f[..., 0, :], s[..., 0, :])
    assert_close(f[..., 1:, :], torch.lerp(h[..., 1:, :], s[..., 1:, :], 0.3))


def test_history_alpha_and_running_mean():
    """alpha = 0 with use_length gives the exact running mean (equal weights, a = 1/t)."""
    samples = [_rand(1, 2, 3, 3, dtype=torch.float64) for _ in range(12)]
    st = AccumulateSettings(alpha=0.0, max_length=math.inf)
    acc = None
    for t, smp in enumerate(samples):
        acc = accumulate(smp, acc, None if acc is None else torch.ones(1, 1, 3, 3, dtype=torch.bool), st)
        assert_close(acc.mean, torch.stack(samples[:t + 1]).mean(0))
        assert_close(acc.weight_sq, torch.full((1, 1, 3, 3), 1.0 / (t + 1), dtype=torch.float64))
        assert_close(acc.alpha, torch.full((1, 1, 3, 3), 1.0 / (t + 1), dtype=torch.float64))
    m2 = torch.stack(samples).pow(2).mean(0)
    assert_close(acc.second_moment, m2)
    ref_var = torch.stack(samples).var(0, unbiased=True)
    assert_close(acc.variance(), ref_var, scale=100)
    assert_close(acc.standard_error(), (ref_var / 12).sqrt(), scale=100)
    assert_close(history_alpha(torch.tensor([1.0, 2.0, 50.0]), 0.1), [1.0, 0.5, 0.1])


def test_history_length_resets_on_miss_and_caps():
    st = AccumulateSettings(alpha=0.2, max_length=5.0)
    s = torch.ones(1, 1, 2, 2)
    acc = accumulate(s, None, None, st)
    valid = torch.tensor([[[[True, False], [True, True]]]])
    for _ in range(8):
        acc = accumulate(s, acc, valid, st)
    assert acc.length[0, 0, 0, 1] == 1 and acc.alpha[0, 0, 0, 1] == 1
    assert acc.length[0, 0, 0, 0] == 5 and acc.alpha[0, 0, 0, 0] == pytest.approx(0.2)


def test_standard_error_of_iid_noise():
    """The per-pixel standard error predicts the spread of the accumulated mean."""
    g = torch.Generator().manual_seed(3)
    px = 20000
    st = AccumulateSettings(alpha=0.1)
    acc = None
    for _ in range(80):
        smp = torch.randn(1, 1, 1, px, generator=g, dtype=torch.float64) * 2.0
        acc = accumulate(smp, acc, None if acc is None else torch.ones(1, 1, 1, px, dtype=torch.bool), st)
    assert float(acc.mean.std()) == pytest.approx(float(acc.standard_error().mean()), rel=0.05)
    assert float(acc.variance().mean()) == pytest.approx(4.0, rel=0.05)


# ------------------------------------------------------------------------------- alpha bounds
@pytest.mark.parametrize("v", [(0.5, 0.0), (0.25, 0.0), (0.3, 0.7), (0.1, 0.1)])
@pytest.mark.parametrize("alpha", [0.1, 0.3])
def test_simulated_blur_matches_formula(v, alpha):
    sim = simulate_blur_variance(v, alpha)
    assert sim == pytest.approx(blur_variance(v, alpha), rel=0.02, abs=1e-6)


def test_blur_integral_velocity_no_blur_and_table():
    assert simulate_blur_variance((1.0, 0.0), 0.2) == pytest.approx(0.0, abs=1e-9)
    t = blur_variance_table([0.25, 0.5], [0.2, 0.5])
    assert len(t["simulated_x"]) == 2 and len(t["simulated_x"][0]) == 2
    for key in ("x", "xy"):
        for rs, rf in zip(t["simulated_" + key], t["formula_" + key]):
            for a, b in zip(rs, rf):
                assert a == pytest.approx(b, rel=0.02)


def test_alpha_blur_bound_keeps_blur_under_tolerance():
    m = torch.tensor([0.5, 0.3, 1.0, 2.25]).view(1, 1, 1, 4).expand(1, 2, 1, 4).contiguous()
    tau = 0.3
    a = alpha_blur_bound(m, tau)
    assert a[0, 0, 0, 2] == 0  # integral motion: no resampling blur
    for k in (0, 1, 3):
        ak = float(a[0, 0, 0, k])
        v = float(m[0, 0, 0, k])
        assert blur_variance((v, v), ak) == pytest.approx(tau, rel=1e-5)
        assert blur_variance((v, v), min(1.0, ak * 1.1)) < tau
    assert (alpha_blur_bound(m, 0.1, base_variance=0.2) == 1).all()
    assert_close(blur_weight(m)[0, 0, 0], [0.25, 0.21, 0.0, 0.1875])


def test_alpha_signal_bound():
    s = torch.zeros(1, 3, 8, 8)
    h = torch.zeros(1, 3, 8, 8)
    s[..., :, 4:] = 1.0  # the right half changed by 1
    a = alpha_signal_bound(s, h, 0.1, radius=1)
    assert (a[..., :, :3] == 0).all()
    assert a[..., :, 5:].min() == pytest.approx(0.9)
    # lag error after blending with the bound is within tolerance
    f = torch.lerp(h, s, a)
    assert ((f - s).abs()[..., :, 5:] <= 0.1 + 1e-6).all()
    # zero-mean noise is blurred away
    g = torch.Generator().manual_seed(0)
    noise = (torch.rand(1, 1, 32, 32, generator=g) - 0.5) * 0.2
    assert signal_residual(noise, torch.zeros_like(noise), radius=3).max() < 0.06
    # misses contribute nothing
    valid = torch.zeros(1, 1, 8, 8, dtype=torch.bool)
    assert (alpha_signal_bound(s, h, 0.1, valid) == 0).all()


def test_accumulate_with_bounds_raises_alpha():
    s, h = torch.ones(1, 1, 4, 4), torch.zeros(1, 1, 4, 4)
    hist = Accumulation(h, h, torch.full((1, 1, 4, 4), 100.0), torch.full((1, 1, 4, 4), 0.05), h)
    motion = torch.full((1, 2, 4, 4), 0.5)
    base = accumulate(s, hist, None, AccumulateSettings(alpha=0.05))
    blur = accumulate(s, hist, None, AccumulateSettings(alpha=0.05, blur_tolerance=0.5), motion=motion)
    sig = accumulate(s, hist, None, AccumulateSettings(alpha=0.05, signal_tolerance=0.2))
    assert_close(base.alpha, torch.full_like(base.alpha, 0.05))
    assert_close(blur.alpha, torch.full_like(base.alpha, 1 / 3))
    assert_close(sig.alpha, torch.full_like(base.alpha, 0.8))
    with pytest.raises(SettingsError):
        accumulate(s, hist, None, AccumulateSettings(blur_tolerance=0.5))


# ------------------------------------------------------------------------------- gradients
def test_gradcheck_ema_and_accumulate():
    h = _rand(1, 2, 3, 3, dtype=torch.float64).requires_grad_()
    s = _rand(1, 2, 3, 3, dtype=torch.float64).requires_grad_()
    a = torch.tensor(0.3, dtype=torch.float64, requires_grad=True)
    valid = torch.tensor([[[[True, False, True], [True, True, True], [False, True, True]]]])
    assert torch.autograd.gradcheck(lambda hh, ss, aa: ema(hh, ss, aa, valid), (h, s, a))
    am = _rand(1, 1, 3, 3, dtype=torch.float64).requires_grad_()
    assert torch.autograd.gradcheck(lambda hh, ss, aa: ema(hh, ss, aa), (h, s, am))
    n = torch.full((1, 1, 3, 3), 50.0, dtype=torch.float64)

    def f(hh, ss, aa):
        hist = Accumulation(hh, hh * hh + 0.1, n, n / 1000, n)
        acc = accumulate(ss, hist, valid, AccumulateSettings(alpha=0.1), alpha=aa)
        return acc.mean, acc.second_moment, acc.weight_sq

    assert torch.autograd.gradcheck(f, (h, s, a))


# ------------------------------------------------------------------------------- shapes, dtypes, bad input
@pytest.mark.parametrize("b", [1, 2, 3])
def test_accumulate_batched(b):
    s, h = _rand(b, 3, 4, 5), _rand(b, 3, 4, 5)
    hist = Accumulation(h, h * h, torch.full((b, 1, 4, 5), 3.0), torch.full((b, 1, 4, 5), 0.3), torch.ones(b, 1, 4, 5))
    valid = torch.rand(b, 1, 4, 5, generator=G) > 0.3
    acc = accumulate(s, hist, valid)
    for k in range(b):
        hk = Accumulation(*(t[k:k + 1] for t in hist))
        ak = accumulate(s[k:k + 1], hk, valid[k:k + 1])
        assert_close(acc.mean[k:k + 1], ak.mean)


def test_non_contiguous_and_empty():
    s = _rand(1, 4, 5, 3).permute(0, 3, 1, 2)
    h = _rand(1, 4, 5, 3).permute(0, 3, 1, 2)
    assert_close(ema(h, s, 0.25), ema(h.contiguous(), s.contiguous(), 0.25))
    for shape in [(0, 3, 4, 4), (1, 3, 0, 4)]:
        z = torch.zeros(shape)
        acc = accumulate(z, None, None)
        assert acc.mean.shape == shape
        acc2 = accumulate(z, acc, None, AccumulateSettings(signal_tolerance=0.1))
        assert acc2.mean.shape == shape


def test_bad_input():
    s = torch.rand(1, 3, 4, 4)
    with pytest.raises(ShapeError):
        ema(torch.rand(1, 2, 4, 4), s, 0.1)
    with pytest.raises(DTypeError):
        ema(s.long(), s, 0.1)
    with pytest.raises(SettingsError):
        ema(s, s, 1.5)
    with pytest.raises(DTypeError):
        ema(s, s, 0.1, valid=torch.ones(1, 1, 4, 4))
    with pytest.raises(SettingsError):
        AccumulateSettings(alpha=-0.1)
    with pytest.raises(SettingsError):
        AccumulateSettings(alpha=0.0, use_length=False)
    with pytest.raises(SettingsError):
        AccumulateSettings(signal_radius=-1)
    with pytest.raises(DTypeError):
        accumulate(s, (s, s), None)
    with pytest.raises(SettingsError):
        Accumulator(alpha=0.1, bogus=2)


def test_module_equals_function():
    s, h = _rand(1, 3, 4, 4), _rand(1, 3, 4, 4)
    hist = Accumulation(h, h * h, torch.full((1, 1, 4, 4), 2.0), torch.full((1, 1, 4, 4), 0.5), torch.ones(1, 1, 4, 4))
    st = AccumulateSettings(alpha=0.15, signal_tolerance=0.3)
    a = Accumulator(st)(s, hist, None)
    b = accumulate(s, hist, None, st)
    for x, y in zip(a, b):
        assert torch.equal(x, y)
    assert Accumulator(alpha=0.15, signal_tolerance=0.3).settings == st




def test_resampling_error_is_the_bilinear_fetch_error_of_a_quadratic():
    """For a quadratic signal the second-order formula is exact: the error a real bilinear fetch by a
    fractional motion makes (away from the border) equals resampling_error; integral motion: 0."""
    from tctorch.core.accumulate import resampling_error
    from tctorch.core.gbuffer import GBuffer
    from tctorch.core.reproject import ReprojectSettings, fetch, reprojection_taps
    h, w = 9, 12
    y, x = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    f = (0.3 * x ** 2 - 0.2 * y ** 2 + 0.1 * x * y + x).view(1, 1, h, w)
    for mx, my in ((0.3, 0.0), (-0.5, 0.25), (1.7, -2.4), (2.0, -1.0)):
        motion = torch.tensor([mx, my], dtype=torch.float64).view(1, 2, 1, 1).expand(1, 2, h, w).contiguous()
        gb = GBuffer(hit=torch.ones(1, 1, h, w, dtype=torch.bool), motion=motion)
        taps = reprojection_taps(gb, gb, ReprojectSettings(depth=False, normal=False, object_id=False))
        got = fetch(f, taps)
        yy, xx = y + my, x + mx
        exact = 0.3 * xx ** 2 - 0.2 * yy ** 2 + 0.1 * xx * yy + xx  # f at the reprojected point
        inner = (slice(3, -3), slice(3, -3))
        err = resampling_error(f, motion)[0, 0][inner]
        assert torch.allclose((got[0, 0] - exact)[inner].abs(), err, atol=1e-9)
        if float(mx).is_integer() and float(my).is_integer():
            assert float(err.abs().max()) == 0.0
    assert resampling_error(torch.zeros(1, 2, 0, 3), torch.zeros(1, 2, 0, 3)).shape == (1, 2, 0, 3)
    bad = torch.full((1, 2, 2, 2), float("nan"))
    assert torch.isfinite(resampling_error(torch.ones(1, 1, 2, 2), bad)).all()


def test_refresh_mask_names_a_wrong_shape():
    from tctorch.core.accumulate import refresh_mask

    assert refresh_mask((1, 4, 8), 0, 0.25).shape == (1, 1, 4, 8)
    for bad in ((1, 1, 4, 8), (4, 8), "148", (1.0, 4, 8)):
        with pytest.raises(ShapeError, match="shape"):
            refresh_mask(bad, 0, 0.25)
