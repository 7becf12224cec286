"""The amortized supersampler's compiled update and allowed codes (tctorch/core/csrc/supersample_body.h:
``ss_residual`` + ``ss_update``, ``ss_allowed``) give the torch path's bits: random buffer states and
reconstructions (misses in blocks and scattered, lengths around MIN_SIGNAL_SAMPLES and the cap, negative
variances, displacements on the half-pixel grid and not finite) for every ISA variant the CPU runs, both
float dtypes, B = 1 / 2, C = 1 / 3 / 5, every branch of the settings (signal bound off, no sigma,
radius 0 and 2, no blur bound); the restated channel mean against tctorch.core.accumulate's; the bands."""

from __future__ import annotations

import pytest
import torch
from test_ssao import _one_thread  # noqa: F401 (an autouse fixture: one thread, the band split is tested below)
from test_supersample import allocated, random_state

from tctorch.core import kernels
from tctorch.core.accumulate import signal_residual
from tctorch.techniques import supersample
from tctorch.techniques.supersample import MIN_SIGNAL_SAMPLES, NO_ID, AmortizedSupersampler

H, W = 13, 17


@pytest.fixture(autouse=True)
def _built():
    if not kernels.available():
        pytest.skip("the compiled kernels are not built")


def _inputs(ss, seed: int, k: int):
    """A random update of buffer ``k``: ``(sample (B, C, H, W), fields (2C + 1, B, 1, H, W), valid
    (B, 1, H, W) bool, ids (B, 1, H, W))`` as :meth:`AmortizedSupersampler._reconstruct` gives them (0 at
    misses), with a block of misses (background), lengths 0..70 (the cap 64, MIN_SIGNAL_SAMPLES 4), a
    fifth of the variances negative; buffer ``k``'s displacements partly on the half-pixel grid (no
    blur) and a few not finite."""
    g = random_state(ss, seed)
    b, c, h, w = ss.shape
    dt = ss.dtype
    sample = torch.rand(b, c, h, w, generator=g, dtype=dt) * 2 - 0.5
    valid = torch.rand(b, 1, h, w, generator=g) < 0.75
    valid[:, :, 2:6, 3:9] = False
    mean = torch.rand(b, c, h, w, generator=g, dtype=dt)
    m2 = mean * mean + torch.rand(b, c, h, w, generator=g, dtype=dt) * 0.2 - 0.04
    length = torch.randint(0, 71, (b, 1, h, w), generator=g).to(dt)
    length[:, :, ::3] = torch.randint(2, 7, (b, 1, (h + 2) // 3, w), generator=g).to(dt)
    fields = torch.cat([mean, m2, length], 1) * valid  # (B, 2C+1, H, W)
    fields = fields.transpose(0, 1)[:, :, None].contiguous()
    d = ss._disp[:, k]
    d[:, :, ::2] = torch.round(d[:, :, ::2] * 2) / 2
    d[:, 0, 1, 1] = float("inf")
    d[:, 1, 4, 2] = float("nan")
    ids = torch.randint(-1, 3, (b, 1, h, w), generator=g).to(dt)
    return sample, fields, valid, ids


SETTINGS = [{}, {"signal_tolerance": None}, {"signal_sigma": 0.0}, {"signal_radius": 0}, {"signal_radius": 2},
            {"blur_tolerance": None, "max_length": 8.0}]


def _both(ss, args, k):
    """Buffer ``k``'s planes after the torch and the compiled update from the same state."""
    start = ss._planes.clone()
    ss._update_torch(*args, k)
    ref = ss._planes.clone()
    ss._planes.copy_(start)
    ss._update_compiled(*args, k)
    return ref, ss._planes.clone()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("bc", [(1, 3), (2, 1), (1, 5)])
@pytest.mark.parametrize("fields", range(len(SETTINGS)), ids=lambda i: ",".join(SETTINGS[i]) or "default")
def test_update_compiled_is_the_torch_path(isa, dtype, bc, fields, monkeypatch):
    """The compiled update writes the torch path's bits into the buffer (and nothing else), finite."""
    b, c = bc
    ss = allocated(AmortizedSupersampler(dtype=dtype, **SETTINGS[fields]), (b, c, H, W))
    calls = []
    real = kernels.ss_update
    monkeypatch.setattr(kernels, "ss_update", lambda *a: (calls.append(1), real(*a)))
    for seed, k in ((0, 2), (1, 0)):
        ref, got = _both(ss, _inputs(ss, seed + 10 * fields, k), k)
        assert torch.isfinite(got[:, :, k]).all()
        assert torch.equal(ref, got)
    assert len(calls) == 2


def test_update_bands_and_threads_change_no_bit(monkeypatch):
    """Rows split over two threads (the box reads the neighbouring bands' residuals) give the one-thread bits."""
    ss = allocated(AmortizedSupersampler(), (2, 3, 61, 37))
    args = _inputs(ss, 3, 1)
    start = ss._planes.clone()
    ss._update_compiled(*args, 1)
    one = ss._planes.clone()
    ss._planes.copy_(start)
    monkeypatch.setattr(kernels, "ROWS_PER_TASK_MIN", 1)
    monkeypatch.setattr(kernels, "BAND_ROWS_MIN", 1)
    torch.set_num_threads(2)
    ss._update_compiled(*args, 1)
    assert torch.equal(one, ss._planes)


@pytest.mark.parametrize("c", [1, 3, 4, 5, 8])
def test_restated_residual_is_signal_residual(c):
    """The supersampler's residual (a channel mean in channel order) is tctorch.core.accumulate's within
    rounding, and its bits for C <= 4 (where torch's mean sums in channel order too)."""
    g = torch.Generator().manual_seed(c)
    s, h = torch.rand(2, c, 40, 30, generator=g), torch.rand(2, c, 40, 30, generator=g)
    valid = torch.rand(2, 1, 40, 30, generator=g) < 0.7
    for radius in (0, 1, 2):
        ref = signal_residual(s, h, valid, radius)
        got = supersample._signal_residual(s, h, valid, radius)
        torch.testing.assert_close(got, ref, rtol=4e-6, atol=1e-7)
        if c <= 4:
            assert torch.equal(got, ref)
        assert torch.equal(got == 0, ref == 0) and not bool(got[~valid].any())
    assert MIN_SIGNAL_SAMPLES == 4.0  # the lengths of _inputs straddle it


def _codes_case(b, dtype, seed):
    """Ids in blocks with silhouettes of up to four codes, motions alike in groups, a few not finite."""
    g = torch.Generator().manual_seed(seed)
    ids = torch.randint(-1, 4, (b, 1, 7, 9), generator=g).repeat_interleave(3, 2).repeat_interleave(2, 3)
    ids[:, :, ::5, ::4] = torch.randint(-1, 6, ids[:, :, ::5, ::4].shape, generator=g)
    motion = (torch.randint(0, 3, (b, 2, 21, 18), generator=g) * 0.07).to(dtype)
    motion[0, 0, 3, 3] = float("nan")
    motion[-1, 1, 10, 5] = float("inf")
    return ids.to(dtype), motion


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("b", [1, 2])
def test_allowed_codes_compiled_is_the_torch_path(isa, dtype, b):
    """The compiled allowed codes are the torch path's (the same D, codes and order), also where no pixel
    has another code (D = 1) and where motions are not finite."""
    ss = allocated(AmortizedSupersampler(dtype=dtype), (b, 3, 21, 18))
    for seed in range(3):
        ids, motion = _codes_case(b, dtype, seed)
        for i, m in ((ids, motion), (torch.zeros_like(ids), motion), (ids, torch.zeros_like(motion))):
            res = []
            for on in (False, True):
                old = kernels.set_enabled(on)
                try:
                    res.append(ss._allowed_codes(i, m))
                finally:
                    kernels.set_enabled(old)
            assert res[0].shape == res[1].shape and torch.equal(res[0], res[1])
            if i is ids and m is motion:  # several codes per pixel, and a non-finite motion
                assert res[1].shape[1] > 2 and bool((res[1][:, 0] == NO_ID).any())
            else:
                assert (res[1].shape[1] > 1) == (i is ids)  # one code everywhere: D = 1
