"""Tests of tctorch.core.accumulate: EMA, history length, moments, alpha bounds, the cache."""

from __future__ import annotations

import math

import pytest
import torch

from analytic import camera_at, default_scene
from conftest import assert_close
from tctorch import GBuffer
from tctorch.core.accumulate import (AccumulateSettings, Accumulation, Accumulator, ReprojectionCache,
                                accumulate, alpha_blur_bound, alpha_signal_bound, blur_variance,
                                blur_variance_table, blur_weight, ema, equivalent_samples,
                                history_alpha, reproject_accumulation, shade_misses,
                                signal_residual, simulate_blur_variance)
from tctorch.core.errors import DTypeError, SettingsError, ShapeError, StaleInputError
from tctorch.core.reproject import ReprojectSettings, native_available, reprojection_taps, set_native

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
    assert (h - s).abs().max() < 1e-5
    # with the history-length path of the cache too
    cache = ReprojectionCache(3, 4, 4, reproject=ReprojectSettings(depth=False, normal=False, object_id=False))
    gb = GBuffer(hit=torch.ones(1, 1, 4, 4, dtype=torch.bool), motion=torch.zeros(1, 2, 4, 4))
    for _ in range(10_000):
        out = cache.update(s, gb)
    assert (out - s).abs().max() < 1e-5
    assert cache.length.max() == 256.0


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
    for t in range(80):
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


# ------------------------------------------------------------------------------- reprojected accumulation
def _frames(n=4, w=32, h=24):
    sc = default_scene()
    cams = [camera_at((0.1 * k, -1.0, 0.05 * k), (0.1 * k, 0.0, 8.0), w, h) for k in range(n)]
    gbs = [sc.render(cams[0], 0.0)] + [sc.render(cams[k], float(k), prev=(cams[k - 1], k - 1.0)) for k in range(1, n)]
    return cams, gbs


def test_cache_matches_functional_core():
    cams, gbs = _frames()
    g = torch.Generator().manual_seed(2)
    samples = [torch.rand(1, 3, 24, 32, generator=g) for _ in gbs]
    st = AccumulateSettings(alpha=0.2)
    cache = ReprojectionCache(3, 24, 32, accumulate=st)
    acc, prev = None, None
    for k, (gb, smp) in enumerate(zip(gbs, samples)):
        out = cache.update(smp, gb, cams[k])
        if prev is None:
            acc = accumulate(smp, None, None, st)
        else:
            taps = reprojection_taps(gb, prev, None, cams[k], cams[k - 1])
            acc = accumulate(smp, reproject_accumulation(acc, taps), taps.valid, st)
        prev = gb
        assert_close(out, acc.mean)
        assert_close(cache.second_moment, acc.second_moment)
        assert_close(cache.length, acc.length)
        assert_close(cache.weight_sq, acc.weight_sq)
        assert_close(cache.alpha, acc.alpha)
    assert 0.5 < cache.valid.float().mean() < 1.0


def test_cache_static_scene_converges_and_reset():
    sc = default_scene(moving=False)
    cam = camera_at((0, -1, 0), (0, 0, 8), 16, 12)
    gb = sc.render(cam, 0.0, prev=(cam, 0.0))
    g = torch.Generator().manual_seed(4)
    cache = ReprojectionCache(1, 12, 16, accumulate=AccumulateSettings(alpha=0.0, max_length=math.inf))
    total = torch.zeros(1, 1, 12, 16, dtype=torch.float64)
    for t in range(30):
        smp = torch.rand(1, 1, 12, 16, generator=g)
        total += smp
        out = cache.update(smp, gb, cam)
    assert_close(out, (total / 30).float(), scale=10)
    assert cache.valid.all()
    cache.reset()
    rep = cache.reproject(gb, cam)
    assert not rep.valid.any()
    smp = torch.rand(1, 1, 12, 16, generator=g)
    assert torch.equal(cache.accumulate(smp), smp)
    assert (cache.length == 1).all()


def test_cache_shade_misses_workflow():
    cams, gbs = _frames(3)
    cache = ReprojectionCache(1, 24, 32)
    calls = []

    def shader(rows, pix):
        calls.append(pix.shape[0])
        return rows["depth"]

    for k, gb in enumerate(gbs):
        rep = cache.reproject(gb, cams[k])
        out = rep.values.clone()
        shade_misses(shader, rep.valid, gb, out, layers=["depth"])
        miss = ~rep.valid
        assert torch.equal(out[miss], gb.depth[miss])
        cache.accumulate(torch.nan_to_num(gb.depth, posinf=0.0))
    assert calls[0] == 24 * 32 and 0 < calls[1] < 24 * 32


def test_shade_misses_rows_and_pixels():
    valid = torch.ones(2, 1, 3, 4, dtype=torch.bool)
    valid[1, 0, 2, 3] = False
    valid[0, 0, 0, 1] = False
    normal = torch.arange(2 * 3 * 3 * 4, dtype=torch.float32).reshape(2, 3, 3, 4)
    seen = {}

    def shader(rows, pix):
        seen["pix"] = pix
        seen["normal"] = rows["normal"]
        return rows["normal"][:, :2]

    out = torch.zeros(2, 2, 3, 4)
    shade_misses(shader, valid, {"normal": normal}, out)
    assert seen["pix"].tolist() == [[0, 0, 1], [1, 2, 3]]
    assert torch.equal(seen["normal"][1], normal[1, :, 2, 3])
    assert torch.equal(out[1, :, 2, 3], normal[1, :2, 2, 3]) and out.count_nonzero() == 4
    with pytest.raises(ShapeError):
        shade_misses(lambda r, p: torch.zeros(5, 2), valid, {"normal": normal}, out)
    with pytest.raises(SettingsError):
        shade_misses(shader, valid, {"normal": normal}, out, layers=["albedo"])
    called = []
    shade_misses(lambda r, p: called.append(1), torch.ones_like(valid), {"normal": normal}, out)
    assert not called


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


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32, torch.float64])
def test_cache_dtypes(dtype):
    cams, gbs = _frames(3, 16, 12)
    cache = ReprojectionCache(2, 12, 16, dtype=dtype)
    for k, gb in enumerate(gbs):
        out = cache.update(torch.rand(1, 2, 12, 16).to(dtype), gb.to(dtype=dtype), cams[k])
    assert out.dtype == dtype and torch.isfinite(out).all()
    assert torch.isfinite(cache.variance()).all()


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
    cache = ReprojectionCache(3, 0, 4, reproject=ReprojectSettings(depth=False, normal=False, object_id=False))
    gb = GBuffer(hit=torch.ones(1, 1, 0, 4, dtype=torch.bool), motion=torch.zeros(1, 2, 0, 4))
    assert cache.update(torch.zeros(1, 3, 0, 4), gb).shape == (1, 3, 0, 4)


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
    cache = ReprojectionCache(3, 4, 4)
    with pytest.raises(SettingsError):
        cache.accumulate(s)  # reproject first
    with pytest.raises(ShapeError):
        cache.reproject(GBuffer(hit=torch.ones(1, 1, 5, 4, dtype=torch.bool)))
    gb = GBuffer(hit=torch.ones(1, 1, 4, 4, dtype=torch.bool), motion=torch.zeros(1, 2, 4, 4))
    with pytest.raises(SettingsError):  # the depth test needs depth: the cache cannot store it
        cache.reproject(gb)
    with pytest.raises(SettingsError):
        ReprojectionCache(-1, 4, 4)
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


@pytest.mark.parametrize("moments", [True, False])
@pytest.mark.parametrize("filt", ["bilinear", "nearest"])
def test_cache_fused_kernel_equals_torch_path(moments, filt, isa):
    """The compiled fused frame step (general and static frames) matches the torch two-step path."""
    if not native_available():
        pytest.skip("native kernels unavailable")
    cams, gbs = _frames(4)
    gbs = gbs + [gbs[-1].__class__(**{**gbs[-1].layers(), "motion": torch.zeros_like(gbs[-1].motion),
                                      "prev_depth": gbs[-1].depth})]  # a static frame at the end
    cams = cams + [cams[-1]]
    g = torch.Generator().manual_seed(9)
    samples = [torch.rand(1, 3, 24, 32, generator=g) for _ in gbs]
    st = AccumulateSettings(alpha=0.15, moments=moments)
    rs = ReprojectSettings(filter=filt)
    out = {}
    for native in (True, False):
        old = set_native(native)
        try:
            cache = ReprojectionCache(3, 24, 32, reproject=rs, accumulate=st)
            res = []
            for k, (gb, smp) in enumerate(zip(gbs, samples)):
                m = cache.update(smp, gb, cams[k]).clone()
                res.append((m, cache.valid.clone(), cache.length.clone(), cache.weight_sq.clone(),
                            cache.alpha.clone(), None if not moments else cache.second_moment.clone()))
            out[native] = res
        finally:
            set_native(old)
    for a, b in zip(out[True], out[False]):
        assert torch.equal(a[1], b[1])
        for x, y in zip(a, b):
            if x is not None and x.dtype != torch.bool:
                assert_close(x, y)
    assert out[True][-1][1].float().mean() > 0.9  # the static frame hits almost everywhere


@pytest.mark.parametrize("rs", [ReprojectSettings(), ReprojectSettings(background=False), ReprojectSettings(depth_slope=0.0),
                                ReprojectSettings(object_id=False), ReprojectSettings(normal=False, depth=False),
                                ReprojectSettings(filter="nearest", background=False)])
def test_cache_fused_kernel_equals_torch_path_per_test(rs, isa):
    """The fused step, with all tests and with single tests switched off (the previous hits then
    travel apart from the slope map, or there is no slope map), matches the torch path, float32
    and float64, over image widths that exercise the kernel's chunking."""
    if not native_available():
        pytest.skip("native kernels unavailable")
    # widths: below one kernel chunk (64 px); two full chunks on 64-byte row boundaries; full
    # chunks, a 22-px tail and unaligned rows
    for (w, h), dtype in (((32, 24), torch.float32), ((32, 24), torch.float64), ((128, 24), torch.float32),
                          ((150, 20), torch.float32), ((150, 20), torch.float64)):
        cams, gbs = _frames(4, w, h)
        g = torch.Generator().manual_seed(19)
        samples = [torch.rand(1, 3, h, w, generator=g) for _ in gbs]
        res = {}
        for native in (True, False):
            old = set_native(native)
            try:
                cache = ReprojectionCache(3, h, w, reproject=rs, dtype=dtype,
                                          accumulate=AccumulateSettings(alpha=0.15, moments=False))
                res[native] = [(cache.update(smp.to(dtype), gb.to(dtype=dtype), cams[k]).clone(), cache.valid.clone())
                               for k, (gb, smp) in enumerate(zip(gbs, samples))]
            finally:
                set_native(old)
        for (ma, va), (mb, vb) in zip(res[True], res[False]):
            assert torch.equal(va, vb)
            assert_close(ma, mb)
        hit_rate = float(torch.stack([v for _, v in res[True][1:]]).float().mean())
        assert 0.3 < hit_rate < 1.0  # hits and misses both tested


def _renders_into_same_tensors(gbs):
    """Frames as a renderer that reuses its output tensors would hand them over (one GBuffer,
    written in place every frame; the first frame has no motion: the buffer keeps stale motion,
    which a frame without history never reads)."""
    buf = GBuffer(**{k: v.clone() for k, v in gbs[-1].layers().items()})
    for gb in gbs:
        for k, v in gb.layers().items():
            getattr(buf, k).copy_(v)
        yield buf


@pytest.mark.parametrize("native", [True, False])
def test_cache_references_previous_layers_copy_previous_equals(native):
    """By default the previous frame's layers are kept by reference: changing one in place raises
    StaleInputError at the next call (fused and two-step paths); copy_previous=True copies them,
    so a renderer may reuse its tensors, with the very same results."""
    if native and not native_available():
        pytest.skip("native kernels unavailable")
    cams, gbs = _frames(4)
    g = torch.Generator().manual_seed(21)
    samples = [torch.rand(1, 3, 24, 32, generator=g) for _ in gbs]
    old = set_native(native)
    try:
        ref = ReprojectionCache(3, 24, 32)
        cpy = ReprojectionCache(3, 24, 32, copy_previous=True)
        for k, (gb, reused, smp) in enumerate(zip(gbs, _renders_into_same_tensors(gbs), samples)):
            a = ref.update(smp, gb, cams[k])
            b = cpy.update(smp, reused, cams[k])
            assert torch.equal(a, b) and torch.equal(ref.valid, cpy.valid) and torch.equal(ref.alpha, cpy.alpha)
            assert torch.equal(ref.weight_sq, cpy.weight_sq) and torch.equal(ref.second_moment, cpy.second_moment)
        assert 0.5 < float(ref.valid.float().mean()) < 1.0
        # an in-place change of a held layer is detected, by update and by reproject
        for layer in ("depth", "hit", "normal", "object_id"):
            for step in ("update", "reproject"):
                cache = ReprojectionCache(3, 24, 32)
                gb0 = GBuffer(**{k: v.clone(memory_format=torch.contiguous_format) for k, v in gbs[0].layers().items()})
                cache.update(samples[0], gb0, cams[0])
                t = getattr(gb0, layer)
                t.copy_(t.flip(-1))
                with pytest.raises(StaleInputError, match=layer):
                    if step == "update":
                        cache.update(samples[1], gbs[1], cams[1])
                    else:
                        cache.reproject(gbs[1], cams[1])
                cache.reset()  # forgets the previous frame: no error any more
                cache.update(samples[1], gbs[1], cams[1])
        # a layer not held by reference (int64 ids are stored as an int32 copy, the renderer's
        # channels-last normals as a contiguous copy) may change freely
        gb64 = GBuffer(**{**gbs[0].layers(), "object_id": gbs[0].object_id.long(), "normal": gbs[0].normal.clone()})
        c64 = ReprojectionCache(3, 24, 32)
        c64.update(samples[0], gb64, cams[0])
        assert not gbs[0].normal.is_contiguous()
        gb64.object_id.fill_(7)
        gb64.normal.fill_(0.0)
        ref = ReprojectionCache(3, 24, 32)
        ref.update(samples[0], gbs[0], cams[0])
        assert torch.equal(c64.update(samples[1], gbs[1], cams[1]), ref.update(samples[1], gbs[1], cams[1]))
    finally:
        set_native(old)
    with pytest.raises(SettingsError):
        ReprojectionCache(3, 24, 32, copy_previous=1)


def test_cache_fused_kernel_threads_bands(isa):
    """A frame tall enough to be cut into bands (run by two threads, handed out as they come free)
    gives the same bits as one thread, and matches the torch path."""
    if not native_available():
        pytest.skip("native kernels unavailable")
    w, h = 40, 300
    cams, gbs = _frames(3, w, h)
    g = torch.Generator().manual_seed(23)
    samples = [torch.rand(1, 3, h, w, generator=g) for _ in gbs]
    threads = torch.get_num_threads()
    res = {}
    try:
        for key, (native, n) in {"one": (True, 1), "two": (True, 2), "torch": (False, 1)}.items():
            torch.set_num_threads(n)
            old = set_native(native)
            try:
                cache = ReprojectionCache(3, h, w, accumulate=AccumulateSettings(alpha=0.2))
                res[key] = [(cache.update(smp, gb, cams[k]).clone(), cache.valid.clone(), cache.weight_sq.clone())
                            for k, (gb, smp) in enumerate(zip(gbs, samples))]
            finally:
                set_native(old)
    finally:
        torch.set_num_threads(threads)
    for a, b, c in zip(res["one"], res["two"], res["torch"]):
        assert all(torch.equal(x, y) for x, y in zip(a, b))
        assert torch.equal(a[1], c[1])
        assert_close(a[0], c[0])
        assert_close(a[2], c[2])
    assert 0.3 < float(res["two"][-1][1].float().mean()) < 1.0
