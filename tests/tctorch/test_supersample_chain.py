"""The supersampler's chain step with its taps in the compiled pass (``kernels.ss_chain_taps``,
csrc/supersample_body.h: each pixel's taps computed chunk by chunk, the hit set at hits and the
background set elsewhere, used at once) gives the torch path's bits: moving sequences for every ISA
variant, B = 1 / 2, with and without background history, with and without the outside test, float32
and float64; the band split; the frames it leaves to the taps path (a static pair); the tap sets it
counts; bad input (a missing layer, motion that is not finite)."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from test_ssao import _one_thread  # noqa: F401 (an autouse fixture: one thread, the band split is tested below)
from test_supersample_kernels import FRAMES, H, W, _run, _sequence, _spy

from tctorch.core import kernels
from tctorch.core.errors import SettingsError
from tctorch.core.frame import FrameStream
from tctorch.core.gbuffer import GBuffer
from tctorch.core.reproject import ReprojectSettings, tap_sets_computed
from tctorch.techniques import supersample
from tctorch.techniques.supersample import AmortizedSupersampler


@pytest.fixture(autouse=True)
def _built():
    if not kernels.available():
        pytest.skip("the compiled kernels are not built")


def _with(seq, **layers):
    """``seq`` with G-buffer layers replaced (a name mapped to None drops the layer)."""
    out = []
    for gb, cam, s in seq:
        kept = {n: t for n, t in gb.items() if layers.get(n, t) is not None}
        kept.update({n: t for n, t in layers.items() if t is not None and not callable(t)})
        for n, f in layers.items():
            if callable(f):
                kept[n] = f(gb)
        out.append((GBuffer(**kept), cam, s))
    return out


def _both(seq, dtype, monkeypatch, **settings):
    """The torch path's and the compiled path's runs over ``seq`` (outputs, valid masks, buffers), the
    compiled one spied: how many fused chain steps, compiled chain steps on written-out taps, and sets of
    taps per fused step."""
    ref = _run_with(seq, False, dtype, settings)
    fused, taps_path = _spy(monkeypatch, "ss_chain_taps"), _spy(monkeypatch, "ss_chain")
    sets = []
    real = AmortizedSupersampler._chain_fused

    def spy(self, s, *a):
        sets.append(len(s))
        return real(self, s, *a)

    monkeypatch.setattr(AmortizedSupersampler, "_chain_fused", spy)
    got = _run_with(seq, True, dtype, settings)
    return ref, got, len(fused), len(taps_path), sets


def _run_with(seq, on, dtype, settings):
    if not settings:
        return _run(seq, on, dtype)
    old = kernels.set_enabled(on)
    try:
        ss, stream, outs = AmortizedSupersampler(dtype=dtype, **settings), FrameStream(), []
        for gb, cam, s in seq:
            outs.append((ss.update(stream.next(gb, cam), s), ss.last_valid.clone()))
        return outs, ss.buffers.clone()
    finally:
        kernels.set_enabled(old)


def _same(ref, got):
    (r_outs, r_buf), (g_outs, g_buf) = ref, got
    for (r, rv), (g, gv) in zip(r_outs, g_outs):
        assert torch.isfinite(g).all()
        assert torch.equal(r, g) and torch.equal(rv, gv)
    assert torch.equal(r_buf, g_buf)


CASES = {
    "background": {},  # background pixels chain over their own taps: two sets
    "no background history": {"background_history": False},  # one set, its misses at the background
    "no outside test": {"reproject": ReprojectSettings(occluder_weight=1.0, outside=False)},
    "nearest": {"reproject": ReprojectSettings(occluder_weight=1.0, filter="nearest")},  # one tap per set
}


@pytest.mark.parametrize("b", [1, 2])
@pytest.mark.parametrize("case", list(CASES))
def test_chain_with_taps_is_the_torch_path(isa, b, case, monkeypatch):
    """Frame for frame the fused chain gives the torch path's outputs, valid masks and buffers (jittered
    frames, a moving camera sliding the view over the image edge, four objects, background), and it is
    what the compiled path runs at every chain step (no taps written out)."""
    if isa == "avx512":
        pytest.skip("AVX-512 is exercised where the CPU has it; this suite's machine has not")
    seq = _sequence(b, 3, torch.float32)
    settings = CASES[case]
    ref, got, fused, taps_path, sets = _both(seq, torch.float32, monkeypatch, **settings)
    _same(ref, got)
    assert fused == FRAMES - 1 and taps_path == 0
    assert sets == [1 if case == "no background history" else 2] * (FRAMES - 1)


def test_chain_with_taps_float64_all_hit(monkeypatch):
    """float64, and frames whose every pixel hits (the background set is not made: one set)."""
    seq = _sequence(2, 1, torch.float64)
    ref, got, fused, taps_path, sets = _both(seq, torch.float64, monkeypatch)
    _same(ref, got)
    assert fused == FRAMES - 1 and taps_path == 0
    all_hit = _with(seq, hit=lambda gb: torch.ones_like(gb.hit))
    ref, got, fused, _, sets = _both(all_hit, torch.float64, monkeypatch)
    _same(ref, got)
    assert sets == [1] * (FRAMES - 1)


def test_bands_and_threads_change_no_bit(monkeypatch):
    """The chain's rows split over two threads give the one-thread bits."""
    seq = _sequence(1, 3, torch.float32)
    one = _run(seq[:4], True, torch.float32)
    monkeypatch.setattr(kernels, "ROWS_PER_TASK_MIN", 1)
    monkeypatch.setattr(kernels, "BAND_ROWS_MIN", 1)
    torch.set_num_threads(2)
    calls = _spy(monkeypatch, "ss_chain_taps")
    two = _run(seq[:4], True, torch.float32)
    assert len(calls) == 3
    _same(one, two)


def test_static_pair_is_left_to_the_taps_path():
    """A frame pair whose jitter-shifted motion is zero has the identity taps: not fused."""
    seq = _sequence(1, 3, torch.float32)
    ss, stream = AmortizedSupersampler(), FrameStream()
    frames = [stream.next(gb, cam) for gb, cam, _ in seq[:2]]
    ss.update(frames[0], seq[0][2])
    g, _ = ss._frame_layers(frames[1])
    prev, _ = ss._frame_layers(frames[0])
    sets = [(g, prev, dataclasses.replace(ss.settings.reproject, outside=False))]
    moving = g.motion + 0.3
    assert ss._fuse_taps(sets, moving, g.hit)
    assert not ss._fuse_taps(sets, torch.zeros_like(g.motion), g.hit)
    old = kernels.set_enabled(False)
    try:
        assert not ss._fuse_taps(sets, moving, g.hit)  # kernels off: the torch path
    finally:
        kernels.set_enabled(old)


def test_tap_sets_are_counted_as_reprojection_taps_counts_them():
    """Each fused chain step counts the sets it computes (tap_sets_computed), as the taps path does."""
    seq = _sequence(1, 3, torch.float32)
    counts = []
    for fuse in (True, False):
        ss, stream, n = AmortizedSupersampler(), FrameStream(), []
        if not fuse:
            ss._fuse_taps = lambda *a: False
        for gb, cam, s in seq[:3]:
            before = tap_sets_computed()
            ss.update(stream.next(gb, cam), s)
            n.append(tap_sets_computed() - before)
        counts.append(n)
    assert counts[0] == counts[1] == [0, 2, 2]


@pytest.mark.parametrize("on", [False, True])
def test_missing_layer_raises_as_reprojection_taps(on):
    """A G-buffer without a layer the reprojection tests read raises reprojection_taps' error on both paths."""
    seq = _with(_sequence(1, 3, torch.float32)[:2], normal=None)
    old = kernels.set_enabled(on)
    try:
        ss, stream = AmortizedSupersampler(), FrameStream()
        ss.update(stream.next(*seq[0][:2]), seq[0][2])
        with pytest.raises(SettingsError, match="'normal' test needs current.normal"):
            ss.update(stream.next(*seq[1][:2]), seq[1][2])
    finally:
        kernels.set_enabled(old)


def test_motion_not_finite_is_a_miss(monkeypatch):
    """Motion that is NaN or infinite at some pixels: those pixels' chains miss (their taps are invalid) and
    every output stays finite; the compiled and torch paths agree bit for bit."""
    seq = _sequence(1, 3, torch.float32)

    def bad(gb):
        m = gb.motion.clone()
        m[0, 0, 5, 3:9] = float("nan")
        m[0, 1, 20, 30:33] = float("inf")
        m[0, 0, H - 1, W - 4:] = -float("inf")
        return m

    seq = _with(seq, motion=bad)
    ref, got, fused, _, _ = _both(seq, torch.float32, monkeypatch)
    _same(ref, got)
    assert fused == FRAMES - 1
    ss, stream = AmortizedSupersampler(), FrameStream()
    for gb, cam, s in seq[:3]:
        ss.update(stream.next(gb, cam), s)
    others = [j for j in range(4) if j != supersample.SCHEDULE[2]]  # the buffer updated last holds the samples
    assert not bool(ss._reach[0, others, 0, 5, 3:9].any()) and torch.isfinite(ss._disp).all()


def test_kernel_entry_matches_the_written_out_taps():
    """kernels.ss_chain_taps against kernels.ss_chain on the taps reprojection_taps writes out, on one
    chain step of a supersampler mid-sequence (the state both read is the same)."""
    seq = _sequence(2, 3, torch.float32)
    ss, stream = AmortizedSupersampler(), FrameStream()
    frames = [stream.next(gb, cam) for gb, cam, _ in seq[:4]]
    for f, (_, _, s) in zip(frames[:3], seq[:3]):
        ss.update(f, s)
    g, ids = ss._frame_layers(frames[3])
    jitter = torch.tensor(ss.next_jitter())
    state = (ss._disp.clone(), ss._reach.clone(), ss._intact, ss._work.copy())
    outs = []
    for fuse in (True, False):
        ss._disp, ss._reach = state[0].clone(), state[1].clone()
        ss._fuse_taps = (lambda *a: True) if fuse else (lambda *a: False)
        valid = ss._chain(g, ids, jitter, frames[2])
        outs.append((ss._disp.clone(), ss._reach.clone(), ss._intact.clone(), valid.clone()))
    for a, b in zip(*outs):
        assert torch.equal(a, b)
    assert supersample.kernels is kernels


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("bc", [(1, 1), (2, 3)])
def test_output_kernel_is_the_torch_lines(isa, dtype, bc):
    """kernels.ss_output against update's torch lines (where, sum over the three buffers, + the updated
    entry, * 0.25) bit for bit, signed zeros included (a torch sum starts from +0), on random
    reconstructions and entries with some hits, every ISA variant."""
    if isa == "avx512":
        pytest.skip("AVX-512 is exercised where the CPU has it")
    b, c = bc
    h, w = 9, 21
    g = torch.Generator().manual_seed(3)
    fields = (torch.randn(c, b, 3, h, w, generator=g) * 4).to(dtype)
    fields[..., ::3] = -0.0
    vj = torch.rand(b, 3, h, w, generator=g) < 0.7
    planes = (torch.randn(2 * c + 2, b, 4, h + 2, w + 2, generator=g) * 4).to(dtype)
    planes[:, :, :, :, ::2] = -0.0
    k = 2
    mean = planes[:c, :, k, 1:-1, 1:-1].transpose(0, 1)
    rj = fields.clone().permute(1, 2, 0, 3, 4)
    want = torch.where(vj[:, :, None], rj, mean[:, None]).sum(1)
    want += mean
    want.mul_(0.25)
    got = torch.empty(b, c, h, w, dtype=dtype)
    kernels.ss_output(fields, vj, planes, k, got)
    assert torch.equal(got, want)
    bits = torch.int32 if dtype == torch.float32 else torch.int64
    assert torch.equal(got.view(bits), want.view(bits)) and bool((want == 0).any())


def test_update_output_runs_compiled(monkeypatch):
    """The compiled path computes update's output with kernels.ss_output (its bits: the sequence tests)."""
    seq = _sequence(1, 3, torch.float32)
    calls = _spy(monkeypatch, "ss_output")
    ref = _run(seq[:3], False, torch.float32)
    assert not calls
    got = _run(seq[:3], True, torch.float32)
    assert len(calls) == 3
    _same(ref, got)
