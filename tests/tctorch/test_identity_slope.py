"""The still pair whose jitter changed (``taps_kind`` "still", ``still_taps``): static, sampled at other points of
each pixel, so it needs the general depth test's slope allowance; its taps are made without a gather (the
identity's pass with the slope terms, ``identity_slope`` in csrc/reproject_body.h, and its torch reference) and
are the general taps at zero motion bit for bit: index, weight, valid and coords, for every ISA variant, float32
and float64 (float16 / bfloat16 layers on the torch path), bilinear and nearest, each test on and off, the slope
allowance on and off, B = 1 and 2. Downstream the same bits: the fetch, the cache (lookup + masked blend, the
fused step with and without publishing, the shared-taps step) and a whole frame pipeline (cache, TSSAO,
pixel-correct shadows, the supersampler; compiled and torch) on Embree frames held still with a changing jitter,
its records included, and AlternateFrameDissolve's compiled pass. Properties: a rendered orbit frame held still
keeps >= 97 % of its history, equal jitters give the identity, the allowance matters (the identity's test
refuses what the still taps keep). Bad input: NaN motion (not static: the general taps, as before), a motion
recording a gradient, a malformed mask."""

from __future__ import annotations

import contextlib
import dataclasses

import pytest
import torch

from tctorch import Camera, GBuffer
from tctorch.core import cache as cache_mod
from tctorch.core import kernels
from tctorch.core import reproject as rp
from tctorch.core.accumulate import AccumulateSettings
from tctorch.core.cache import ReprojectionCache
from tctorch.core.errors import DTypeError, ShapeError
from tctorch.core.frame import FrameStream
from tctorch.core.reproject import (
    ReprojectSettings,
    fetch,
    reprojection_taps,
    set_native,
    still_taps,
    taps_kind,
)
from tctorch.techniques import lod as lod_mod

JA, JB = (0.3, -0.2), (-0.25, 0.35)  # the two frames' sub-pixel jitters, pixels
SETTINGS = {
    "default": ReprojectSettings(),
    "nearest": ReprojectSettings(filter="nearest"),
    "no-slope": ReprojectSettings(depth_slope=0.0),
    "no-depth": ReprojectSettings(depth=False),
    "no-normal-id": ReprojectSettings(normal=False, object_id=False),
    "no-background": ReprojectSettings(background=False),
    "no-outside": ReprojectSettings(outside=False, occluder_weight=0.0),
    "nearest-no-id": ReprojectSettings(filter="nearest", object_id=False, background=False),
    "none": ReprojectSettings(depth=False, normal=False, object_id=False, background=False),
}


@pytest.fixture
def _built():
    if not kernels.available():
        pytest.skip("the compiled kernels are not built")


def _still_pair(b: int, h: int, w: int, dtype, seed: int = 3):
    """``(current, previous)`` G-buffers of a still pair: zero motion, each frame's depth a set of sloped
    planes (three ids) with steps, background, NaN / inf depths; the current frame's ``prev_depth`` off the
    previous depth by up to ~2 % (beyond the 1 % tolerance, often within the slope allowance), some normals
    turned, ids changed, hits lost."""
    g = torch.Generator().manual_seed(seed)
    yy, xx = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64),
                            indexing="ij")
    ids = ((xx // 9 + yy // 4) % 3).to(torch.int32).expand(b, 1, h, w).contiguous()
    z = 4.0 + 0.04 * xx * (1 + ids) + 0.05 * yy + 0.01 * torch.rand(b, 1, h, w, generator=g, dtype=torch.float64)
    hit = torch.rand(b, 1, h, w, generator=g) < 0.93
    z = torch.where(hit, z, torch.inf)
    ratio = 1 + (torch.rand(b, 1, h, w, generator=g, dtype=torch.float64) - 0.5) * 0.04
    ze = torch.where(torch.rand(b, 1, h, w, generator=g) < 0.15, z, z * ratio)
    ze = torch.where(torch.rand(b, 1, h, w, generator=g) < 0.03, z * 1.3, ze)  # disocclusions
    ze.view(-1)[:3] = torch.tensor([float("nan"), float("inf"), -float("inf")], dtype=torch.float64)
    zp = z.clone()
    zp.view(-1)[5] = float("nan")
    n = torch.nn.functional.normalize(torch.randn(b, 3, h, w, generator=g, dtype=torch.float64) * 0.2
                                      + torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64).view(1, 3, 1, 1), dim=1)
    pn = torch.where(torch.rand(b, 1, h, w, generator=g) < 0.05, -n, n)
    pids = torch.where(torch.rand(b, 1, h, w, generator=g) < 0.05, ids + 1, ids)
    phit = hit & (torch.rand(b, 1, h, w, generator=g) < 0.97)
    cur = GBuffer(hit=hit, depth=z.to(dtype), prev_depth=ze.to(dtype), normal=n.to(dtype), object_id=ids,
                  motion=torch.zeros(b, 2, h, w, dtype=dtype))
    prev = GBuffer(hit=phit, depth=zp.to(dtype), normal=pn.to(dtype), object_id=pids)
    return cur, prev


def _cameras(h: int, w: int):
    """``(current, previous, moved)``: a still camera at two jitters, and one of another focal length (its
    pair is not static: the general taps, of the same zero motion)."""
    cam = Camera.from_fov(60.0, w, h)
    return cam.with_jitter(list(JA)), cam.with_jitter(list(JB)), Camera.from_fov(61.0, w, h)


def _assert_same_taps(got, want):
    for f in ("index", "weight", "valid", "coords"):
        a, b = getattr(got, f), getattr(want, f)
        assert a.dtype == b.dtype and a.shape == b.shape, f
        assert torch.equal(a, b), f
        if a.is_floating_point():  # the same bits (signed zeros included)
            assert torch.equal(torch.signbit(a), torch.signbit(b)), f
    assert tuple(got.source_size) == tuple(want.source_size)


@contextlib.contextmanager
def _general_taps():
    """Send the still pairs to the general taps, as before their fast path (the reference of the downstream
    tests): ``taps_kind`` answers "general" where it would answer "still"."""
    real = rp.taps_kind

    def general(motion, camera=None, prev_camera=None):
        kind = real(motion, camera, prev_camera)
        return "general" if kind == "still" else kind

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(rp, "taps_kind", general)
        mp.setattr(cache_mod, "taps_kind", general)
        mp.setattr(lod_mod, "taps_kind", general)
        yield


# ------------------------------------------------------------------------------------------- the taps
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_still_taps_are_the_general_taps_at_zero_motion(_built, isa, dtype):
    """Bit for bit, compiled (each ISA variant) and torch, for every settings case, B = 1 and 2, rows of
    full and partial chunks; the allowance keeps pixels the identity's test refuses."""
    h, w = 5, 150
    a, b, moved = _cameras(h, w)
    kept = 0
    for bs in (1, 2):
        cur, prev = _still_pair(bs, h, w, dtype, seed=bs)
        assert taps_kind(cur.motion, a, b) == "still"
        for name, s in SETTINGS.items():
            got = {}
            for native in (True, False):
                old = set_native(native)
                try:
                    t = reprojection_taps(cur, prev, s, a, b)
                    ref = reprojection_taps(cur, prev, s, a, moved)
                    ident = reprojection_taps(cur, prev, s, a, a)
                finally:
                    set_native(old)
                assert t.still and not t.identity and not ref.still and not ref.identity and ident.identity
                _assert_same_taps(t, ref)
                got[native] = t
                kept += int((t.valid & ~ident.valid).sum())
                if not s.depth or s.slope_scale == 0:  # no slope term: the identity's decision
                    assert torch.equal(t.valid, ident.valid), name
            _assert_same_taps(got[True], got[False])
            assert 0 < int(got[True].valid.sum()) < got[True].valid.numel() or name == "none", name
    assert kept > 100  # the slope allowance decides many of these pixels


def test_fetch_through_still_taps_is_the_general_fetch(_built):
    """fetch: the same values (misses 0 whatever the history holds there), into ``out`` (contiguous or not) or
    a new tensor, compiled and torch; the gradient w.r.t. the history the same too."""
    h, w = 6, 70
    a, b, moved = _cameras(h, w)
    for dtype in (torch.float32, torch.float64):
        cur, prev = _still_pair(2, h, w, dtype)
        hist = torch.randn(2, 5, h, w, dtype=dtype)
        for native in (True, False):
            old = set_native(native)
            try:
                t, ref = reprojection_taps(cur, prev, None, a, b), reprojection_taps(cur, prev, None, a, moved)
                assert t.still and 0 < int((~t.valid).sum())
                hist = torch.where(t.valid, hist, float("nan"))  # at the misses: never read
                want = fetch(hist, ref)
                assert torch.equal(fetch(hist, t), want)
                out = torch.full((2, 5, h, w), 7.0, dtype=dtype)
                assert fetch(hist, t, out=out) is out and torch.equal(out, want)
                nc = torch.full((2, w, 5, h), 7.0, dtype=dtype).permute(0, 2, 3, 1)
                assert fetch(hist, t, out=nc) is nc and torch.equal(nc, want)
                hg = hist.nan_to_num().requires_grad_(True)
                (fetch(hg, t) * torch.arange(5, dtype=dtype).view(1, 5, 1, 1)).sum().backward()
                g1 = hg.grad.clone()
                hg.grad = None
                (fetch(hg, ref) * torch.arange(5, dtype=dtype).view(1, 5, 1, 1)).sum().backward()
                assert torch.equal(g1, hg.grad)
            finally:
                set_native(old)


# -------------------------------------------------------------------------------------- downstream
def _cache_run(mode: str, frames, cams, dtype):
    """The cache over the frames (still, the jitter changing): its mean, packed state, valid and alpha after
    each frame, and the taps the frame holds; ``mode``: "lookup" (lookup, then update with a shade mask),
    "fused" (update alone: the compiled step), "publish" (the fused step asked to publish its taps), "shared"
    (another technique's taps first: the shared-taps step)."""
    cache = ReprojectionCache(accumulate=AccumulateSettings(alpha=0.2, max_length=4.0, moments=True), dtype=dtype)
    stream = FrameStream()
    g = torch.Generator().manual_seed(9)
    out = []
    for gb, cam in zip(frames, cams):
        frame = stream.next(gb, cam)
        sample = torch.rand(gb.shape[0], 3, *gb.shape[1:], generator=g, dtype=torch.float64).to(dtype)
        rs = cache.reproject_settings
        kind = None if frame.previous is None else cache._fused_mode(frame, frame.previous, sample)
        if mode == "lookup":
            look = cache.lookup(frame)
            shaded = ~look.valid | (torch.rand(look.valid.shape, generator=g) < 0.5)
            mean = cache.update(frame, sample, shaded)
        else:
            if mode == "publish" and frame.previous is not None:
                frame.request_taps(rs)
            if mode == "shared" and frame.previous is not None:
                frame.taps(rs)
            mean = cache.update(frame, sample)
        taps = frame.taps(rs) if frame.previous is not None and mode != "fused" else None
        out.append((mean.clone(), cache._state.clone(), cache._valid.clone(), cache._alpha.clone(), taps, kind))
    return out


@pytest.mark.parametrize("mode", ["lookup", "fused", "publish", "shared"])
def test_cache_on_still_taps_is_the_cache_on_general_taps(_built, isa, mode):
    h, w = 7, 80
    a, b, _ = _cameras(h, w)
    for dtype in (torch.float32, torch.float64):
        frames = [_still_pair(2, h, w, dtype, seed=s)[k] for s, k in ((1, 1), (2, 0), (3, 0), (4, 0))]
        frames = [dataclasses.replace(f, motion=torch.zeros(2, 2, h, w, dtype=dtype),
                                      prev_depth=f.depth if f.prev_depth is None else f.prev_depth) for f in frames]
        cams = [a, b, a, b]
        fast = _cache_run(mode, frames, cams, dtype)
        with _general_taps():
            slow = _cache_run(mode, frames, cams, dtype)
        for f, (x, y) in enumerate(zip(fast, slow)):
            for i in range(4):
                assert torch.equal(x[i], y[i]), (mode, dtype, f, i)
            if f:
                assert (x[5], y[5]) == ("still", "general")
            if x[4] is not None:
                assert x[4].still and not y[4].still
                _assert_same_taps(x[4], y[4])
        # the still taps decided: some history kept, some refused
        assert 0 < int(fast[-1][2].sum()) < fast[-1][2].numel()


def _embree_frames(scene_name: str, n: int, w: int, h: int, jitters, times=None):
    """``[(G-buffer, camera, shadow map)]`` rendered by Embree: frame ``f`` at ``times[f]`` (default: every
    frame at 0, the scene held still) with the camera of frame 0 and the jitter ``jitters[f]``."""
    pytest.importorskip("embreex")
    from data_gen.raycast import Renderer
    from data_gen.scenes import get_scene
    from tctorch.techniques.shadows import map_jitter

    scene = get_scene(scene_name)
    renderer = Renderer(scene, threads=1)
    sun = scene.lights[0]
    times = [scene.time(0)] * n if times is None else times
    out = []
    for f in range(n):
        cam = scene.camera(0, w, h, jitters[f])
        prev = scene.camera(0, w, h, jitters[max(f - 1, 0)])
        t_prev = times[max(f - 1, 0)]
        smap = renderer.shadow_map(sun, times[f], 128, jitter=map_jitter(f), moved_since=t_prev)
        out.append((renderer.render(cam, times[f], prev=(prev, t_prev)), cam, smap))
    return out


def _pipeline_run(frames):
    from tctorch.pipeline import CACHED, FramePipeline
    from tctorch.techniques.shadows import PixelCorrectShadows
    from tctorch.techniques.supersample import AmortizedSupersampler
    from tctorch.techniques.tssao import TemporalSSAO

    # the shadows' settled pixels under a jitter change are a still-taps skip of their own (settle_jitter: tested
    # below); here every technique must see the same frames on both kinds of taps
    pipe = FramePipeline({"ao": TemporalSSAO(samples=4, max_samples=16, filter_samples=16),
                          "shadows": PixelCorrectShadows(settle_jitter=False), "supersample": AmortizedSupersampler()},
                         cache=ReprojectionCache(accumulate=AccumulateSettings(alpha=0.2, max_length=4.0,
                                                                               moments=True)),
                         converged_error=0.05)
    results = []
    for f, (gb, cam, smap) in enumerate(frames):
        pipe.begin(gb, cam)
        pos = gb.position.double()
        shade = (torch.sin(3.0 * pos).sum(-3, keepdim=True).expand(-1, 3, -1, -1) * 0.1 + 0.5 + 0.01 * f).float()
        sample = torch.where(pipe.mask, shade, torch.full_like(shade, 123.0))  # unshaded pixels are not read
        res = pipe.finish(sample, {"shadows": (smap,), "supersample": (CACHED,)})
        rec = dataclasses.replace(pipe.record, seconds={})
        still = f > 0 and pipe.frame.taps(pipe.cache.reproject_settings).still
        results.append(({k: v.clone() for k, v in res.items()}, rec, still))
    return results


@pytest.mark.parametrize("native", [True, False])
def test_pipeline_on_still_taps_is_the_pipeline_on_general_taps(_built, native):
    """A whole frame pipeline on Embree frames held still, the jitter changing each frame: every output and
    every record field but the timings the same as with the general taps (compiled passes, and torch)."""
    from tctorch.techniques.supersample import subpixel_jitter

    frames = _embree_frames("static", 7, 48, 32, [subpixel_jitter(f, 1.0) for f in range(7)])
    assert taps_kind(frames[2][0].motion, frames[2][1], frames[1][1]) == "still"
    old = set_native(native)
    try:
        fast = _pipeline_run(frames)
        with _general_taps():
            slow = _pipeline_run(frames)
    finally:
        set_native(old)
    for f, ((ro, rr, rs), (so, sr, ss)) in enumerate(zip(fast, slow)):
        assert rs == (f > 0) and not ss  # the shared taps: still ones, general ones
        assert ro.keys() == so.keys()
        for k in ro:
            assert torch.equal(ro[k], so[k]), (f, k)
        assert rr == sr, f
    assert fast[-1][1].tap_sets == 1 and fast[-1][1].static
    assert fast[-1][1].converged > 0  # the history was kept and converged on this still sequence


@pytest.mark.parametrize("native", [True, False])
def test_shadows_keep_settled_pixels_under_a_jitter_change(_built, native):
    """PixelCorrectShadows held still while the camera's jitter changes (still taps): with ``settle_jitter`` the
    settled pixels are kept untested from the frame their streaks reach ``settle_frames``, every pixel the jitter
    made hit is tested, every background pixel shows 0, and the output stays within a few pixels of the run that
    tests every pixel, and as close to the ray-traced shadow."""
    from data_gen.raycast import Renderer
    from data_gen.reference import hard_shadow
    from data_gen.scenes import get_scene
    from tctorch.pipeline import FramePipeline
    from tctorch.techniques.shadows import PixelCorrectShadows
    from tctorch.techniques.supersample import subpixel_jitter

    n = 14
    frames = _embree_frames("static", n, 64, 48, [subpixel_jitter(f, 1.0) for f in range(n)])
    old = set_native(native)
    try:
        pipes = {on: FramePipeline({"shadows": PixelCorrectShadows(settle_jitter=on)}) for on in (True, False)}
        outs, reused = {True: [], False: []}, []
        for f, (gb, cam, smap) in enumerate(frames):
            for on, pipe in pipes.items():
                pipe.begin(gb, cam)
                outs[on].append(pipe.finish(None, {"shadows": (smap,)})["shadows"].clone())
            sh = pipes[True].techniques["shadows"]
            reused.append(sh.reused)
            if f and sh.tested is not None:
                prev_hit = frames[f - 1][0].hit
                assert bool(sh.tested[gb.hit & ~prev_hit].all())  # what the jitter uncovered is tested
            assert bool((outs[True][-1][~gb.hit] == 0).all())
    finally:
        set_native(old)
    assert all(r == 0 for r in reused[:8]) and reused[-1] > 0.5 * int(frames[-1][0].hit.sum())
    assert pipes[False].techniques["shadows"].reused == 0
    gb = frames[-1][0]
    differ = (outs[True][-1] != outs[False][-1]) & gb.hit
    assert int(differ.sum()) <= 0.01 * int(gb.hit.sum())
    scene = get_scene("static")
    truth = hard_shadow(Renderer(scene, threads=1), gb, scene.lights[0], scene.time(0))
    err = {on: float((outs[on][-1] - truth).abs()[gb.hit].mean()) for on in (True, False)}
    assert err[True] <= err[False] + 0.005, err


# -------------------------------------------------------------------------------------- properties
def test_rendered_orbit_frame_held_still_keeps_its_history(_built):
    """An Embree orbit frame held still, its jitter changed (the supersampler's first two): >= 97 % of its
    surface pixels keep their history at 128x96 (what misses lies along silhouettes, a larger share of a
    smaller image: 96 % at 64x48); the identity's slope-free test keeps far fewer; with equal jitters the
    pair is the identity itself."""
    from tctorch.techniques.supersample import subpixel_jitter

    frames = _embree_frames("orbit", 2, 128, 96, [subpixel_jitter(0, 1.0), subpixel_jitter(1, 1.0)])
    (g0, c0, _), (g1, c1, _) = frames
    assert taps_kind(g1.motion, c1, c0) == "still"
    hit = g1.hit & g0.hit
    for native in (True, False):
        old = set_native(native)
        try:
            t = reprojection_taps(g1, g0, None, c1, c0)
            ident = reprojection_taps(g1, g0, None, c1, c1)  # the same pair taken for sampled alike
            same = reprojection_taps(g0, g0, None, c0, c0)
        finally:
            set_native(old)
        assert t.still and ident.identity and same.identity and not same.still
        kept = float(t.valid[hit].float().mean())
        assert kept >= 0.97, kept
        assert float(ident.valid[hit].float().mean()) < kept - 0.1
        assert bool(t.valid[ident.valid].all())  # the allowance only adds hits
        assert bool(same.valid[g0.hit].all())


def test_still_taps_kind_and_sharing():
    """taps_kind: identity with equal (or unknown) jitters, still with different ones, general when anything
    moves; a frame's still taps are computed once and shared (Frame.taps)."""
    h, w = 4, 6
    a, b, moved = _cameras(h, w)
    cur, prev = _still_pair(1, h, w, torch.float32)
    m = cur.motion
    assert taps_kind(m) == "identity" and taps_kind(m, a, a) == "identity" and taps_kind(m, a, b) == "still"
    assert taps_kind(m, a, moved) == "general" and taps_kind(m + 0.5, a, b) == "general"
    stream = FrameStream()
    stream.next(prev, b)
    frame = stream.next(cur, a)
    n = rp.tap_sets_computed()
    t = frame.taps(None)
    assert t.still and frame.taps(None) is t and rp.tap_sets_computed() == n + 1


# -------------------------------------------------------------------------------------- bad input
def test_nan_motion_is_not_static_and_takes_the_general_taps(_built):
    """One NaN motion vector: the pair is not static (general taps, as before); that pixel misses, every other
    pixel's taps are the still taps' bits."""
    h, w = 5, 70
    a, b, _ = _cameras(h, w)
    for dtype in (torch.float32, torch.float64):
        cur, prev = _still_pair(2, h, w, dtype)
        bad = dataclasses.replace(cur, motion=cur.motion.clone())
        bad.motion[1, 0, 2, 40] = float("nan")
        assert taps_kind(bad.motion, a, b) == "general"
        for native in (True, False):
            old = set_native(native)
            try:
                t, still = reprojection_taps(bad, prev, None, a, b), reprojection_taps(cur, prev, None, a, b)
            finally:
                set_native(old)
            assert not t.still and still.still and not bool(t.valid[1, 0, 2, 40])
            other = torch.ones(2, 1, h, w, dtype=torch.bool)
            other[1, 0, 2, 40] = False
            assert torch.equal(t.valid[other], still.valid[other])
            for f in ("index", "weight"):
                x, y = getattr(t, f), getattr(still, f)
                assert torch.equal(x[other.expand_as(x)], y[other.expand_as(y)])


def test_motion_with_a_gradient_takes_the_general_taps():
    h, w = 4, 5
    a, b, _ = _cameras(h, w)
    cur, prev = _still_pair(1, h, w, torch.float64)
    m = cur.motion.clone().requires_grad_(True)
    assert taps_kind(m, a, b) == "general"
    t = reprojection_taps(dataclasses.replace(cur, motion=m), prev, None, a, b)
    assert not t.still and t.weight.requires_grad
    with torch.no_grad():
        assert taps_kind(m, a, b) == "still"


def test_still_taps_bad_input():
    v = torch.ones(1, 1, 3, 4, dtype=torch.bool)
    with pytest.raises(DTypeError):
        still_taps(v.float())
    with pytest.raises(ShapeError):
        still_taps(v[0])
    with pytest.raises(DTypeError):
        still_taps(v, "bilinear")
    with pytest.raises(DTypeError):
        still_taps(v, None, torch.float16)
    t = still_taps(torch.zeros(2, 1, 0, 4, dtype=torch.bool), ReprojectSettings(filter="nearest"))
    assert t.still and t.weight.shape == (2, 1, 0, 4) and t.index.shape == (2, 1, 0, 4)


@pytest.mark.parametrize("case", [(1, {}),
                                  (2, dict(reproject=ReprojectSettings(object_id=False, depth_tolerance=0.02))),
                                  (1, dict(reproject=ReprojectSettings(filter="nearest", normal=False)))])
def test_lod_dissolve_on_still_taps_is_the_torch_path_and_the_general_taps(_built, isa, case):
    """AlternateFrameDissolve's compiled pass (its taps computed inside: the still mode of the argument block)
    on level buffers held still, the jitter changing: the torch path's bits (the frame's still taps), and
    those of the pass on the general taps."""
    from test_lod import _moving_levels

    from tctorch.techniques.lod import AlternateFrameDissolve

    b, kw = case
    seq = [(dataclasses.replace(gb, motion=torch.zeros_like(gb.motion)), c) for gb, c in _moving_levels(b=b, seed=7)]
    h, w = seq[0][0].shape[1:]
    a, bcam, _ = _cameras(h, w)
    ts = [torch.tensor([0.1 + 0.13 * k, 0.6][:b]) for k in range(len(seq))]

    modes = []
    real_args = kernels.reprojection_args

    def spy(*args, **kwargs):
        modes.append(kwargs.get("still", False))
        return real_args(*args, **kwargs)

    def run(compiled: bool):
        old = kernels.set_enabled(compiled)
        try:
            tech, stream, outs = AlternateFrameDissolve(**kw), FrameStream(), []
            for k, ((gb, colour), t) in enumerate(zip(seq, ts)):
                frame = stream.next(gb, a if k % 2 else bcam)
                outs.append(tech.update(frame, colour, t, tech.side_for(k)))
        finally:
            kernels.set_enabled(old)
        return outs

    assert taps_kind(seq[1][0].motion, a, bcam) == "still"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(kernels, "reprojection_args", spy)
        got = run(True)
        assert modes and all(modes)  # every frame's pass in the still mode
        modes.clear()
        with _general_taps():
            general, general_torch = run(True), run(False)
        assert modes and not any(modes)
    ref = run(False)
    for k, (x, y, z, zt) in enumerate(zip(got, ref, general, general_torch)):
        assert torch.equal(x, y) and torch.equal(x, z) and torch.equal(x, zt), k
    assert any(bool((o != c).any()) for o, (_, c) in zip(got[1:], seq[1:]))  # the other level shows


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_layers_are_the_general_taps_too(dtype):
    """Layers of float16 / bfloat16: the tests run in the geometry dtype (float32), as the general taps' do."""
    h, w = 5, 70
    a, b, moved = _cameras(h, w)
    cur, prev = _still_pair(2, h, w, dtype)
    for s in (SETTINGS["default"], SETTINGS["nearest"]):
        t, ref = reprojection_taps(cur, prev, s, a, b), reprojection_taps(cur, prev, s, a, moved)
        assert t.still and t.weight.dtype == torch.float32
        _assert_same_taps(t, ref)


def test_pair_tests_name_a_bad_motion():
    """is_static / identity_pair / taps_kind refuse a motion of another shape or dtype with the project's errors
    (before, a (B, H, W) motion was answered as if it were a field)."""
    from tctorch.core.errors import DTypeError, ShapeError
    from tctorch.core.reproject import identity_pair, is_static, taps_kind
    for fn in (is_static, identity_pair, taps_kind):
        with pytest.raises(ShapeError):
            fn(torch.zeros(1, 3, 3))
        with pytest.raises(ShapeError):
            fn(torch.zeros(1, 3, 4, 4))
        with pytest.raises(DTypeError):
            fn(torch.zeros(1, 2, 4, 4, dtype=torch.int32))
        with pytest.raises(DTypeError):
            fn([[0.0]])
