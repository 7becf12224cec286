"""TemporalSSAO on still frames whose jitter changes (a supersampling schedule): the work on the pixels it does
not keep only (the cut frame preparation, the running mean and the filter restricted to them) gives the bits
of the passes over the whole image (``TemporalSSAO._restrict_unkept = False``, the reference)."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from test_ssao import _one_thread  # noqa: F401 (an autouse fixture)

from tctorch import Camera, GBuffer
from tctorch.core import kernels
from tctorch.core.errors import DTypeError, ShapeError
from tctorch.core.frame import FrameStream
from tctorch.techniques.ssao import prepare_frame, subset_frame
from tctorch.techniques.supersample import subpixel_jitter
from tctorch.techniques.tssao import TemporalSSAO, convergence_filter

W, H, FRAMES = 64, 48, 10


def _render(name: str, frames: int, still: bool):
    from data_gen.raycast import Renderer
    from data_gen.scenes import get_scene

    scene = get_scene(name)
    renderer = Renderer(scene, threads=1)
    out = []
    for f in range(frames):
        g = 0 if still else f
        cam = scene.camera(g, W, H, subpixel_jitter(f, 1.0))
        prev = scene.camera(max(g - 1, 0), W, H)
        out.append((renderer.render(cam, scene.time(g), prev=(prev, scene.time(max(g - 1, 0)))), cam))
    return out


@pytest.fixture(scope="module")
def still_frames():
    """The ``static`` scene from a still camera, jittered by the supersampler's schedule (real Embree)."""
    return _render("static", FRAMES, still=True)


@pytest.fixture(scope="module")
def moving_frames():
    """The ``orbit`` scene along its camera path, jittered alike."""
    return _render("orbit", FRAMES, still=False)


def _frame_equal(a, b) -> None:
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, torch.Tensor):
            assert x.dtype == y.dtype and x.shape == y.shape and torch.equal(x, y), f.name
    assert torch.equal(a.planes_interleaved, b.planes_interleaved)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("normals", ["geometric", "depth"])
def test_cut_preparation_is_the_subset(still_frames, moving_frames, dtype, normals):
    """prepare_frame(where=) is subset_frame(prepare_frame()) field for field, bit for bit: one view, and a batch
    of two views of different hit counts (one view's first rows emptied, so that its padding entries repeat
    its first hit pixel) with an element that keeps no pixel and one with no hit at all."""
    (g0, c0), (g1, c1) = still_frames[3], moving_frames[5]
    gen = torch.Generator().manual_seed(0)

    def check(depth, cam, normal, where):
        _frame_equal(prepare_frame(depth, cam, normal, 4, where), subset_frame(prepare_frame(depth, cam, normal, 4),
                                                                               where))

    def normal_of(gb):
        return gb.geometric_normal.to(dtype) if normals == "geometric" else None

    check(g0.depth.to(dtype), c0, normal_of(g0), torch.rand(1, H * W, generator=gen) < 0.1)
    z1 = g1.depth.clone()
    z1[..., :7, :] = float("inf")
    empty = torch.full_like(z1, float("inf"))
    for third, keep_none in ((g1.depth, False), (empty, True)):
        depth = torch.cat([g0.depth, z1, third]).to(dtype)
        cams = Camera.stack([c0, c1, c1])
        nrm = None if normals == "depth" else torch.cat([g0.geometric_normal, g1.geometric_normal,
                                                         g1.geometric_normal]).to(dtype)
        where = torch.rand(3, H * W, generator=gen) < 0.05
        if keep_none:
            where[1] = False
        check(depth, cams, nrm, where)


def test_cut_preparation_bad_input(still_frames):
    g, c = still_frames[0]
    with pytest.raises(ShapeError):
        prepare_frame(g.depth, c, None, 4, torch.ones(1, H, W, dtype=torch.bool))
    with pytest.raises(DTypeError):
        prepare_frame(g.depth, c, None, 4, torch.ones(1, H * W))


def _run(frames, cut_at=None, **kw):
    """Both paths over ``frames`` ``[(gbuffer, camera)]``: per frame (output, ao, samples, reused) of each."""
    runs = []
    for restrict in (True, False):
        t, stream = TemporalSSAO(**kw), FrameStream()
        t._restrict_unkept = restrict
        out = []
        for f, (g, c) in enumerate(frames):
            frame = stream.next(g, c, cut=f == cut_at, scene_static=True if c.jitter.shape[0] == 1 else None)
            a = t.update(frame)
            out.append((a.clone(), t.ao.clone(), t.samples.clone(), t.reused))
        runs.append(out)
    return runs


def _assert_same(runs, hits) -> None:
    cut, ref = runs
    partial = 0
    for (a, ao, n, r), (a2, ao2, n2, r2) in zip(cut, ref, strict=True):
        assert torch.equal(a, a2) and torch.equal(ao, ao2) and torch.equal(n, n2) and r == r2
        assert bool(torch.isfinite(a).all())
        partial += 0 < r < hits
    assert partial >= 3  # frames that kept some but not all hit pixels: the restricted path ran


@pytest.mark.parametrize("kw", [dict(), dict(filter=False), dict(variant="sphere"), dict(max_samples=40)])
def test_still_jittered_frames_same_bits(still_frames, kw):
    """The frames of a still camera with a jitter schedule reach the cap (8 samples, cap 32) and keep most
    pixels; every output, the state and the reuse count equal the whole-image passes'."""
    frames = still_frames
    hits = int(frames[-1][0].hit.sum())
    _assert_same(_run(frames, samples=8, max_samples=kw.pop("max_samples", 32), filter_samples=32, **kw), hits)


def test_still_jittered_float64_and_nonfinite_normals(still_frames):
    """float64 depth, and normals with NaN / inf components (nan_to_num'd as prepare_frame documents): the same
    bits on both paths, finite outputs."""
    frames = []
    for g, c in still_frames:
        n = g.geometric_normal.clone()
        n[:, 0, 10:12, 20:30] = float("nan")
        n[:, 1, 30, 5:9] = float("inf")
        frames.append((dataclasses.replace(g, depth=g.depth.double(), geometric_normal=n), c))
    _assert_same(_run(frames, samples=8, max_samples=32, filter_samples=32), int(frames[-1][0].hit.sum()))


def test_batch_still_and_moving_and_a_cut(still_frames, moving_frames):
    """B = 2: a still jittered view beside a moving one (the still element keeps its capped pixels alone), with
    a cut in the middle (both restart); the same bits as the whole-image passes, and the still element the same
    as its own run."""
    frames = [(GBuffer.cat([a, b]), Camera.stack([ca, cb])) for (a, ca), (b, cb) in zip(still_frames, moving_frames)]
    hits = int(still_frames[-1][0].hit.sum())
    runs = _run(frames, cut_at=4, samples=8, max_samples=16, filter_samples=16)
    cut, ref = runs
    for (a, ao, n, r), (a2, ao2, n2, r2) in zip(cut, ref, strict=True):
        assert torch.equal(a, a2) and torch.equal(ao, ao2) and torch.equal(n, n2) and r == r2
    assert sum(0 < r < hits for *_, r in cut) >= 2
    alone = _run(still_frames, cut_at=4, samples=8, max_samples=16, filter_samples=16)[0]
    for (a, *_), (b, *_) in zip(cut, alone, strict=True):
        assert torch.equal(a[:1], b)


def test_filter_where_is_the_filter_at_those_pixels(still_frames):
    """convergence_filter(where=): the filter's value at the pixels of ``where`` it filters, ``ao`` elsewhere;
    with kernels on and off."""
    from tctorch.techniques.tssao import TSSAOSettings

    g, c = still_frames[2]
    fr = prepare_frame(g.depth, c, g.geometric_normal, 4)
    gen = torch.Generator().manual_seed(1)
    ao = torch.rand(1, 1, H, W, generator=gen)
    n = torch.where(torch.rand(1, 1, H, W, generator=gen) < 0.3, 8.0, 128.0)
    where = torch.rand(1, H * W, generator=gen) < 0.5
    s = TSSAOSettings(samples=8, max_samples=128)
    for on in (True, False):
        kernels.set_enabled(on)
        try:
            full = convergence_filter(fr, ao, n, s)
            cut = convergence_filter(fr, ao, n, s, where=where)
        finally:
            kernels.set_enabled(True)
        inside = where.view(1, 1, H, W)
        assert torch.equal(cut[inside], full[inside]) and torch.equal(cut[~inside], ao[~inside])
        assert not torch.equal(full, ao)  # some pixel was filtered


# --------------------------------------------------------------------------- AmortizedSupersampler, still view
def _shade(gb) -> torch.Tensor:
    """A deterministic sample per pixel (position-dependent texture, 0 at background)."""
    p = gb.position
    tex = 0.5 + 0.25 * torch.sin(3.0 * p[:, :1]) * torch.cos(2.0 * p[:, 2:3]) + 0.1 * p[:, 1:2].tanh()
    return torch.where(gb.hit, tex.expand(-1, 3, -1, -1), 0.0)


def _supersample(frames, cut_at=None, **kw):
    """Per frame (output, tap sets computed during the update) of an AmortizedSupersampler over ``frames``."""
    from tctorch.core.reproject import tap_sets_computed
    from tctorch.techniques.supersample import AmortizedSupersampler

    ss, stream, out = AmortizedSupersampler(**kw), FrameStream(), []
    for f, (g, c) in enumerate(frames):
        frame = stream.next(g, c, cut=f == cut_at)
        n0 = tap_sets_computed()
        out.append((ss.update(frame, _shade(g)).clone(), tap_sets_computed() - n0))
    return out, ss


def test_supersampler_still_chain_keeps_the_state(still_frames):
    """A still view (jitter schedule only): with still_chain the chain computes no taps and every buffer's
    displacement stays 0 and its reach grows only (no silhouette dropped by a half-pixel jitter shift); without
    it the chain's taps run each frame and drop some history. Outputs finite either way."""
    on, ss_on = _supersample(still_frames)
    off, ss_off = _supersample(still_frames, still_chain=False)
    assert all(n == 0 for _, n in on) and all(n > 0 for _, n in off[1:])
    assert bool((ss_on._disp == 0).all()) and bool(ss_on._reach.all())
    assert not bool(ss_off._reach.all())  # the taps at a jitter shift broke chains at silhouettes
    for (a, _), (b, _) in zip(on, off, strict=True):
        assert bool(torch.isfinite(a).all()) and bool(torch.isfinite(b).all())
    assert not all(torch.equal(a, b) for (a, _), (b, _) in zip(on, off))


def test_supersampler_still_chain_changes_nothing_in_motion(still_frames, moving_frames):
    """A moving view, and a batch of a still view and a moving one (the batch is not still), with a cut: the
    same bits with still_chain on and off."""
    batch = [(GBuffer.cat([a, b]), Camera.stack([ca, cb])) for (a, ca), (b, cb) in zip(still_frames, moving_frames)]
    for frames in (moving_frames, batch):
        on, _ = _supersample(frames, cut_at=5)
        off, _ = _supersample(frames, cut_at=5, still_chain=False)
        for (a, _), (b, _) in zip(on, off, strict=True):
            assert torch.equal(a, b)


def test_supersampler_still_chain_setting():
    from tctorch.core.errors import SettingsError
    from tctorch.techniques.supersample import SupersampleSettings

    assert SupersampleSettings().still_chain is True
    with pytest.raises(SettingsError):
        SupersampleSettings(still_chain=1)
