"""Tests of tctorch.core.cache: ReprojectionCache on the frame protocol, its compiled step, shade_misses."""

from __future__ import annotations

import math

import pytest
import torch

from tctorch import CacheSettings, Frame, FrameStream, GBuffer, ReprojectionCache
from tctorch.core import cache as cache_module
from tctorch.core import frame as frame_module
from tctorch.core import kernels
from tctorch.core.accumulate import AccumulateSettings, accumulate, reproject_accumulation
from tctorch.core.cache import shade_misses
from tctorch.core.errors import DTypeError, SettingsError, ShapeError, StaleInputError
from tctorch.core.reproject import ReprojectSettings, native_available, reprojection_taps, set_native

from analytic import camera_at, default_scene
from conftest import assert_close

NO_GEOMETRY = ReprojectSettings(depth=False, normal=False, object_id=False)


def _frames(n=4, w=32, h=24):
    sc = default_scene()
    cams = [camera_at((0.1 * k, -1.0, 0.05 * k), (0.1 * k, 0.0, 8.0), w, h) for k in range(n)]
    gbs = [sc.render(cams[0], 0.0)] + [sc.render(cams[k], float(k), prev=(cams[k - 1], k - 1.0)) for k in range(1, n)]
    return cams, gbs


def _samples(gbs, seed, c=3, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    b, h, w = gbs[0].shape
    return [torch.rand(b, c, h, w, generator=g).to(dtype) for _ in gbs]


def _assert_runs_agree(a_run, b_run):
    """Two :func:`_run` results: equal valid masks, every other tensor close."""
    for a, b in zip(a_run, b_run):
        assert torch.equal(a[1], b[1])
        for x, y in zip(a, b):
            if x is not None and x.dtype != torch.bool:
                assert_close(x, y)


def _run(cache, gbs, cams, samples, stream=None):
    """Every frame through ``cache`` on its own stream: (mean, valid, length, weight_sq, alpha, m2) clones."""
    stream = FrameStream() if stream is None else stream
    out = []
    for gb, cam, smp in zip(gbs, cams, samples):
        m = cache.update(stream.next(gb, cam), smp).clone()
        m2 = cache.second_moment
        out.append((m, cache.valid.clone(), cache.length.clone(), cache.weight_sq.clone(), cache.alpha.clone(),
                    None if m2 is None else m2.clone()))
    return out


# ------------------------------------------------------------------------------- settings, construction
def test_settings_and_overrides():
    a = ReprojectionCache(accumulate=AccumulateSettings(alpha=0.1))
    assert a.settings == CacheSettings(accumulate=AccumulateSettings(alpha=0.1))
    assert a.accumulate_settings.alpha == 0.1 and a.reproject_settings == ReprojectSettings()
    assert ReprojectionCache(CacheSettings(reproject=NO_GEOMETRY)).reproject_settings == NO_GEOMETRY
    with pytest.raises(SettingsError):
        ReprojectionCache(bogus=1)
    with pytest.raises(SettingsError):
        ReprojectionCache(CacheSettings(), accumulate=AccumulateSettings())  # settings or keywords
    with pytest.raises(SettingsError):
        CacheSettings(reproject=AccumulateSettings())
    with pytest.raises(SettingsError):
        CacheSettings(accumulate=0.1)
    with pytest.raises(DTypeError):
        ReprojectionCache(dtype=torch.int32)
    with pytest.raises(SettingsError):  # no buffers before the first sample
        ReprojectionCache().mean


def test_cache_constant_signal_does_not_drift():
    s = torch.full((1, 3, 4, 4), 0.7312)
    cache = ReprojectionCache(reproject=NO_GEOMETRY)
    gb = GBuffer(hit=torch.ones(1, 1, 4, 4, dtype=torch.bool), motion=torch.zeros(1, 2, 4, 4))
    stream = FrameStream()
    for _ in range(10_000):
        out = cache.update(stream.next(gb), s)
    assert (out - s).abs().max() < 1e-5
    assert cache.length.max() == 256.0


# ------------------------------------------------------------------------------- against the functional core
def test_cache_matches_functional_core():
    cams, gbs = _frames()
    samples = _samples(gbs, 2)
    st = AccumulateSettings(alpha=0.2)
    cache = ReprojectionCache(accumulate=st)
    stream = FrameStream()
    acc, prev = None, None
    for k, (gb, smp) in enumerate(zip(gbs, samples)):
        out = cache.update(stream.next(gb, cams[k]), smp)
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
    cache = ReprojectionCache(accumulate=AccumulateSettings(alpha=0.0, max_length=math.inf))
    stream = FrameStream()
    total = torch.zeros(1, 1, 12, 16, dtype=torch.float64)
    for _ in range(30):
        smp = torch.rand(1, 1, 12, 16, generator=g)
        total += smp
        out = cache.update(stream.next(gb, cam), smp)
    assert_close(out, (total / 30).float(), scale=10)
    assert cache.valid.all()
    cache.reset()
    frame = stream.next(gb, cam)
    rep = cache.lookup(frame)
    assert not rep.valid.any() and rep.taps is None
    smp = torch.rand(1, 1, 12, 16, generator=g)
    assert torch.equal(cache.update(frame, smp), smp)
    assert (cache.length == 1).all()


def test_cache_shade_misses_workflow():
    cams, gbs = _frames(3)
    cache = ReprojectionCache()
    stream = FrameStream()
    calls = []

    def shader(rows, pix):
        calls.append(pix.shape[0])
        return rows["depth"]

    for k, gb in enumerate(gbs):
        frame = stream.next(gb, cams[k])
        rep = cache.lookup(frame)
        # before the first sample the cache does not know its channel count: no values yet
        out = torch.zeros(1, 1, 24, 32) if rep.values is None else rep.values.clone()
        shade_misses(shader, rep.valid, gb, out, layers=["depth"])
        miss = ~rep.valid
        assert torch.equal(out[miss], gb.depth[miss])
        cache.update(frame, torch.nan_to_num(gb.depth, posinf=0.0))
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


# ------------------------------------------------------------------------------- the frame protocol
def _counting(monkeypatch):
    """Count the reprojections (frame taps) and the history fetches of the cache (a compiled fetch and
    blend in one pass on shared taps, ``kernels.fetch_blend``, counts as a fetch)."""
    counts = {"taps": 0, "fetch": 0}
    taps, fetch, fetch_blend = frame_module.reprojection_taps, cache_module.fetch, kernels.fetch_blend

    def counted_taps(*a, **k):
        counts["taps"] += 1
        return taps(*a, **k)

    def counted_fetch(*a, **k):
        counts["fetch"] += 1
        return fetch(*a, **k)

    monkeypatch.setattr(frame_module, "reprojection_taps", counted_taps)
    def counted_fetch_blend(*a, **k):
        counts["fetch"] += 1
        return fetch_blend(*a, **k)

    monkeypatch.setattr(cache_module, "fetch", counted_fetch)
    monkeypatch.setattr(kernels, "fetch_blend", counted_fetch_blend)
    return counts


@pytest.mark.parametrize("native,size", [(True, None), (False, None), (True, (600, 6))])
def test_lookup_then_update_shares_taps_with_another_technique(native, size, monkeypatch):
    """Another technique asks the frame's taps first; lookup + update reuse them and the fetch (one
    reprojection and one fetch per frame, however many calls), a second cache with the same settings
    shares the taps too, and the results equal a cache driven by update alone (600 px rows: the
    compiled passes' two groups of chunks)."""
    if native and not native_available():
        pytest.skip("native kernels unavailable")
    cams, gbs = _frames(4) if size is None else _frames(4, *size)
    samples = _samples(gbs, 5)
    st = AccumulateSettings(alpha=0.15)
    old = set_native(native)
    try:
        ref = _run(ReprojectionCache(accumulate=st), gbs, cams, samples)
        counts = _counting(monkeypatch)
        cache, other = ReprojectionCache(accumulate=st), ReprojectionCache(accumulate=st)
        stream = FrameStream()
        for k, (gb, smp) in enumerate(zip(gbs, samples)):
            frame = stream.next(gb, cams[k])
            shared = frame.taps(cache.reproject_settings)  # the other technique, first
            rep = cache.lookup(frame)
            assert rep.taps is shared
            assert torch.equal(rep.valid, shared.valid if shared is not None else torch.zeros_like(gb.hit))
            mean = cache.update(frame, smp)
            other_mean = other.update(frame, smp)
            assert torch.equal(mean, other_mean)
            m, valid, length, wsq, alpha, m2 = ref[k]
            assert torch.equal(cache.valid, valid)
            for x, y in ((mean, m), (cache.length, length), (cache.weight_sq, wsq), (cache.alpha, alpha),
                         (cache.second_moment, m2)):
                assert_close(x, y)
            if k > 0:
                # one reprojection per frame; one fetch by lookup + update, one by the other cache
                assert counts == {"taps": k, "fetch": 2 * k}, (k, counts)
    finally:
        set_native(old)


def test_lookup_leaves_no_pending_state():
    """lookup() without update() changes nothing the next frame depends on; lookup() of a frame the
    history does not belong to reports misses everywhere."""
    cams, gbs = _frames(4)
    samples = _samples(gbs, 6)
    ref = _run(ReprojectionCache(), gbs, cams, samples)
    cache = ReprojectionCache()
    stream = FrameStream()
    frames = [stream.next(gb, cam) for gb, cam in zip(gbs[:2], cams[:2])]
    cache.update(frames[0], samples[0])
    orphan = Frame(gbs[2], cams[2], previous=Frame(gbs[1], cams[1]))  # a chain the cache never saw
    assert not cache.lookup(orphan).valid.any()
    cache.lookup(frames[1])
    assert torch.equal(cache.update(frames[1], samples[1]), ref[1][0])


def test_cut_restarts_the_history():
    cams, gbs = _frames(4)
    samples = _samples(gbs, 7)
    cache = ReprojectionCache()
    stream = FrameStream()
    for k in range(2):
        cache.update(stream.next(gbs[k], cams[k]), samples[k])
    assert cache.valid.any()
    frame = stream.next(gbs[2], cams[2], cut=True)
    assert frame.previous is None
    assert torch.equal(cache.update(frame, samples[2]), samples[2])
    assert not cache.valid.any() and (cache.length == 1).all() and (cache.alpha == 1).all()
    cache.update(stream.next(gbs[3], cams[3]), samples[3])  # and the history holds again
    assert cache.valid.float().mean() > 0.5 and cache.length.max() == 2


def test_skipped_frame_restarts_the_history():
    """A frame whose previous the cache did not process (it skipped one) starts afresh."""
    cams, gbs = _frames(4)
    samples = _samples(gbs, 8)
    cache = ReprojectionCache()
    stream = FrameStream()
    cache.update(stream.next(gbs[0], cams[0]), samples[0])
    stream.next(gbs[1], cams[1])  # not given to the cache
    frame = stream.next(gbs[2], cams[2])
    assert not cache.lookup(frame).valid.any()
    assert torch.equal(cache.update(frame, samples[2]), samples[2])
    assert not cache.valid.any() and (cache.length == 1).all() and cache.frames == 1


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
def test_stream_copy_equals_and_stale_input_is_detected(native):
    """Frames hold the caller's tensors: an in-place change of a layer of a frame still needed raises
    StaleInputError (at the stream's next frame, and at lookup / update of a hand-built chain);
    FrameStream(copy=True) copies them, so a renderer may reuse its tensors, with the same results."""
    if native and not native_available():
        pytest.skip("native kernels unavailable")
    cams, gbs = _frames(4)
    samples = _samples(gbs, 21)
    old = set_native(native)
    try:
        ref, cpy = ReprojectionCache(), ReprojectionCache()
        s_ref, s_cpy = FrameStream(), FrameStream(copy=True)
        for k, (gb, reused, smp) in enumerate(zip(gbs, _renders_into_same_tensors(gbs), samples)):
            a = ref.update(s_ref.next(gb, cams[k]), smp)
            b = cpy.update(s_cpy.next(reused, cams[k]), smp)
            assert torch.equal(a, b) and torch.equal(ref.valid, cpy.valid) and torch.equal(ref.alpha, cpy.alpha)
            assert torch.equal(ref.weight_sq, cpy.weight_sq) and torch.equal(ref.second_moment, cpy.second_moment)
        assert 0.5 < float(ref.valid.float().mean()) < 1.0
        with pytest.raises(StaleInputError):  # without copy=True the reused tensors are caught
            stream = FrameStream()
            for gb in _renders_into_same_tensors(gbs):
                stream.next(gb)
        for layer in ("depth", "hit", "normal", "object_id"):
            for step in ("stream", "update", "lookup"):
                cache, stream = ReprojectionCache(), FrameStream()
                gb0 = GBuffer(**{k: v.clone(memory_format=torch.contiguous_format) for k, v in gbs[0].layers().items()})
                f0 = stream.next(gb0, cams[0])
                cache.update(f0, samples[0])
                t = getattr(gb0, layer)
                t.copy_(t.flip(-1))
                f1 = Frame(gbs[1], cams[1], previous=f0)
                with pytest.raises(StaleInputError, match=layer):
                    if step == "stream":
                        stream.next(gbs[1], cams[1])
                    elif step == "update":
                        cache.update(f1, samples[1])
                    else:
                        cache.lookup(f1)
                cache.reset()  # forgets the previous frame: no error any more
                cache.update(f1, samples[1])
    finally:
        set_native(old)


def test_shape_change_needs_reset():
    cams, gbs = _frames(2, 32, 24)
    small_cams, small = _frames(2, 16, 12)
    cache = ReprojectionCache()
    stream = FrameStream()
    cache.update(stream.next(gbs[0], cams[0]), torch.rand(1, 3, 24, 32))
    with pytest.raises(ShapeError, match="reset"):  # another size
        cache.update(stream.next(small[1], small_cams[1]), torch.rand(1, 3, 12, 16))
    cache.update(stream.next(gbs[0], cams[0], cut=True), torch.rand(1, 3, 24, 32))
    with pytest.raises(ShapeError, match="reset"):  # another channel count, the history going on
        cache.update(stream.next(gbs[1], cams[1]), torch.rand(1, 2, 24, 32))
    x = torch.rand(1, 2, 24, 32)  # after a cut (a fresh start, as after reset()) another channel count is fine
    assert torch.equal(cache.update(stream.next(gbs[0], cams[0], cut=True), x), x)
    with pytest.raises(ShapeError):  # a sample that does not fit its frame
        cache.update(stream.next(gbs[0], cams[0], cut=True), torch.rand(1, 3, 12, 16))
    cache.reset()
    frame = stream.next(small[0], small_cams[0], cut=True)
    assert cache.lookup(frame).values is None  # no buffers of this size yet
    smp = torch.rand(1, 2, 12, 16)
    assert torch.equal(cache.update(frame, smp), smp)
    assert cache.shape == (1, 2, 12, 16) and cache.mean.shape == (1, 2, 12, 16)
    cache.update(stream.next(small[1], small_cams[1]), torch.rand(1, 2, 12, 16))
    assert cache.valid.float().mean() > 0.5


def test_bad_input():
    s = torch.rand(1, 3, 4, 4)
    cache = ReprojectionCache()
    with pytest.raises(DTypeError):
        cache.update(GBuffer(hit=torch.ones(1, 1, 4, 4, dtype=torch.bool)), s)  # a frame, not a G-buffer
    with pytest.raises(DTypeError):
        cache.lookup(None)
    gb = GBuffer(hit=torch.ones(1, 1, 4, 4, dtype=torch.bool), motion=torch.zeros(1, 2, 4, 4))
    with pytest.raises(SettingsError):  # the depth test needs depth: the next frame could not test it
        cache.lookup(Frame(gb))
    with pytest.raises(SettingsError):
        cache.update(Frame(gb), s)
    geo = ReprojectionCache(reproject=NO_GEOMETRY)
    with pytest.raises(DTypeError):
        geo.update(Frame(gb), s.long())
    with pytest.raises(ShapeError):
        geo.update(Frame(gb), torch.rand(1, 3, 5, 4))


def test_empty_frames():
    cache = ReprojectionCache(reproject=NO_GEOMETRY)
    gb = GBuffer(hit=torch.ones(1, 1, 0, 4, dtype=torch.bool), motion=torch.zeros(1, 2, 0, 4))
    stream = FrameStream()
    assert cache.update(stream.next(gb), torch.zeros(1, 3, 0, 4)).shape == (1, 3, 0, 4)
    assert cache.update(stream.next(gb), torch.zeros(1, 3, 0, 4)).shape == (1, 3, 0, 4)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32, torch.float64])
def test_cache_dtypes(dtype):
    cams, gbs = _frames(3, 16, 12)
    cache = ReprojectionCache(dtype=dtype)
    stream = FrameStream()
    for k, gb in enumerate(gbs):
        out = cache.update(stream.next(gb.to(dtype=dtype), cams[k]), torch.rand(1, 2, 12, 16).to(dtype))
    assert out.dtype == dtype and torch.isfinite(out).all()
    assert torch.isfinite(cache.variance()).all()


# ------------------------------------------------------------------------------- the compiled step
@pytest.mark.parametrize("moments", [True, False])
@pytest.mark.parametrize("filt", ["bilinear", "nearest"])
def test_cache_fused_kernel_equals_torch_path(moments, filt, isa):
    """The compiled fused frame step (general and static frames) matches the torch path."""
    if not native_available():
        pytest.skip("native kernels unavailable")
    cams, gbs = _frames(4)
    gbs = gbs + [gbs[-1].__class__(**{**gbs[-1].layers(), "motion": torch.zeros_like(gbs[-1].motion),
                                      "prev_depth": gbs[-1].depth})]  # a static frame at the end
    cams = cams + [cams[-1]]
    samples = _samples(gbs, 9)
    settings = CacheSettings(ReprojectSettings(filter=filt), AccumulateSettings(alpha=0.15, moments=moments))
    out = {}
    for native in (True, False):
        old = set_native(native)
        try:
            out[native] = _run(ReprojectionCache(settings), gbs, cams, samples)
        finally:
            set_native(old)
    _assert_runs_agree(out[True], out[False])
    assert out[True][-1][1].float().mean() > 0.9  # the static frame hits almost everywhere


@pytest.mark.parametrize("channels,moments", [(5, True), (9, False)])
def test_compiled_passes_read_more_planes_than_one_group(channels, moments, isa):
    """More state planes than one group of the kernels' multi-plane reads (TAKE_M = 8: 5 channels with moments
    are 12 planes, 9 without 11): the cache step, its lookup and fetch of a many-channel history equal the torch
    path, on rows of a full chunk and a partial one (72 px)."""
    if not native_available():
        pytest.skip("native kernels unavailable")
    from tctorch.core.reproject import fetch

    cams, gbs = _frames(3, 72, 10)
    samples = _samples(gbs, 5, c=channels)
    settings = CacheSettings(ReprojectSettings(), AccumulateSettings(alpha=0.2, moments=moments))
    out, looked, fetched = {}, {}, {}
    hist = torch.rand(1, 11, 10, 72, generator=torch.Generator().manual_seed(3))
    for native in (True, False):
        old = set_native(native)
        try:
            cache = ReprojectionCache(settings)
            stream = FrameStream()
            out[native] = _run(cache, gbs[:2], cams[:2], samples[:2], stream)
            r = cache.lookup(stream.next(gbs[2], cams[2]))
            looked[native] = (r.values.clone(), r.valid.clone())
            taps = reprojection_taps(gbs[2], gbs[1], ReprojectSettings(), cams[2], cams[1])
            fetched[native] = fetch(hist, taps)
        finally:
            set_native(old)
    _assert_runs_agree(out[True], out[False])
    assert torch.equal(looked[True][1], looked[False][1])
    assert_close(looked[True][0], looked[False][0])
    assert_close(fetched[True], fetched[False])
    assert out[True][1][1].float().mean() > 0.5  # the second frame reads history through its taps


@pytest.mark.parametrize("rs", [ReprojectSettings(), ReprojectSettings(background=False),
                                ReprojectSettings(depth_slope=0.0),
                                ReprojectSettings(object_id=False), ReprojectSettings(normal=False, depth=False),
                                ReprojectSettings(filter="nearest", background=False)])
def test_cache_fused_kernel_equals_torch_path_per_test(rs, isa):
    """The fused step, with all tests and with single tests switched off (the previous hits then
    travel apart from the slope map, or there is no slope map), matches the torch path, float32
    and float64, over image widths that exercise the kernel's chunking."""
    if not native_available():
        pytest.skip("native kernels unavailable")
    # widths: below one kernel chunk (64 px); two full chunks on 64-byte row boundaries; full
    # chunks, a 22-px tail and unaligned rows; a row of two chunk groups (8 chunks, then 1 and a tail)
    for (w, h), dtype in (((32, 24), torch.float32), ((32, 24), torch.float64), ((128, 24), torch.float32),
                          ((150, 20), torch.float32), ((150, 20), torch.float64), ((600, 6), torch.float32),
                          ((600, 6), torch.float64)):
        cams, gbs = _frames(4, w, h)
        gbs = [gb.to(dtype=dtype) for gb in gbs]
        samples = _samples(gbs, 19, dtype=dtype)
        res = {}
        for native in (True, False):
            old = set_native(native)
            try:
                cache = ReprojectionCache(reproject=rs, dtype=dtype,
                                          accumulate=AccumulateSettings(alpha=0.15, moments=False))
                res[native] = [(m, v) for m, v, *_ in _run(cache, gbs, cams, samples)]
            finally:
                set_native(old)
        for (ma, va), (mb, vb) in zip(res[True], res[False]):
            assert torch.equal(va, vb)
            assert_close(ma, mb)
        hit_rate = float(torch.stack([v for _, v in res[True][1:]]).float().mean())
        assert 0.3 < hit_rate < 1.0  # hits and misses both tested


@pytest.mark.parametrize("rs", [ReprojectSettings(), ReprojectSettings(background=False),
                                ReprojectSettings(object_id=False, filter="nearest")])
def test_slope_map_kept_on_the_frame(rs):
    """The compiled step leaves this frame's depth-slope map on the frame, bit for bit the map
    kernels.slope_map makes of it (sign bit: the misses, with the background test); the next
    frame reads it, and a cache that must make it itself (the previous frame came from another
    technique) gives the same bits."""
    if not native_available():
        pytest.skip("native kernels unavailable")
    cams, gbs = _frames(4)
    samples = _samples(gbs, 11)
    cache = ReprojectionCache(reproject=rs)
    key = cache._slope_key()
    stream = FrameStream()
    frames = []
    for gb, cam, smp in zip(gbs, cams, samples):
        frames.append(stream.next(gb, cam))
        cache.update(frames[-1], smp)
    last = frames[-1]
    assert last.known(key)
    z = last.gbuffer.depth.contiguous()
    ids = last.gbuffer.object_id.to(torch.int32).contiguous() if rs.object_id else None
    hit = last.gbuffer.hit if rs.background else None
    ref = kernels.slope_map(z, ids, rs.slope_scale, torch.empty_like(z), hit=hit)
    assert torch.equal(last.memo(key, lambda: None), ref)
    assert torch.equal(last.memo(key, lambda: None).signbit(), ~last.gbuffer.hit if rs.background else
                       torch.zeros_like(last.gbuffer.hit))
    # a previous frame that carries no slope map (another technique asked its taps first, so the
    # cache took the torch path there): the next compiled step makes it, with the same bits
    base, again = ReprojectionCache(reproject=rs), ReprojectionCache(reproject=rs)
    g1, f1 = Frame(gbs[1], cams[1]), Frame(gbs[1], cams[1])
    base.update(g1, samples[1])
    again.update(f1, samples[1])
    g2, f2 = g1.next(gbs[2], cams[2]), f1.next(gbs[2], cams[2])
    base.update(g2, samples[2])
    f2.taps(rs)
    again.update(f2, samples[2])
    assert g2.known(key) and not f2.known(key)
    again.update(f2.next(gbs[3], cams[3]), samples[3])
    base.update(g2.next(gbs[3], cams[3]), samples[3])
    assert torch.equal(f2.memo(key, lambda: None), g2.memo(key, lambda: None))
    assert torch.equal(again.valid, base.valid)


@pytest.mark.parametrize("mode", ["shared", "lookup"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("acc", [AccumulateSettings(alpha=0.15, max_length=5.0),
                                 AccumulateSettings(alpha=0.3, use_length=False, moments=False)])
def test_cache_compiled_blend_equals_torch_blend(mode, dtype, acc, isa, monkeypatch):
    """The compiled blend on taps shared with another technique (fetch and blend in one pass) or
    over a history fetched by a lookup before a partial shading matches the torch fetch and blend,
    every field, and keeps the unshaded hits' fetched history exactly."""
    if not native_available():
        pytest.skip("native kernels unavailable")
    cams, gbs = _frames(5, 150, 20)  # a 22-px tail after two 64-px chunks
    gbs.insert(3, GBuffer(**{**gbs[2].layers(), "motion": torch.zeros_like(gbs[2].motion), "prev_depth": gbs[2].depth}))
    cams.insert(3, cams[2])  # a static frame: identity taps
    gbs = [gb.to(dtype=dtype) for gb in gbs]
    samples = _samples(gbs, 31, dtype=dtype)
    calls = []

    def counted(real):
        return lambda *a: calls.append(1) or real(*a)

    for name in ("blend_step", "fetch_blend"):
        monkeypatch.setattr(kernels, name, counted(getattr(kernels, name)))
    res = {}
    for compiled in (True, False):
        cache = ReprojectionCache(accumulate=acc, dtype=dtype)
        if not compiled:
            monkeypatch.setattr(cache, "_blend_compiled", lambda sample, shaded: False)
        stream, out, g = FrameStream(), [], torch.Generator().manual_seed(5)
        for k, (gb, cam, smp) in enumerate(zip(gbs, cams, samples)):
            frame = stream.next(gb, cam)
            shaded = kept = None
            if k and mode == "shared":
                frame.taps(cache.reproject_settings)
            elif k:
                rep = cache.lookup(frame)
                shaded = ~rep.valid | (torch.rand(rep.valid.shape, generator=g) < 0.5)
                kept = cache.fetched_state().mean.clone()
            m = cache.update(frame, smp, shaded).clone()
            if kept is not None:
                keep = (cache.valid & ~shaded).expand_as(m)
                assert torch.equal(m[keep], kept[keep]) and bool(keep.any())
            out.append((m, cache.valid.clone(), cache._state.clone(), cache.alpha.clone()))
        res[compiled] = out
        assert (len(calls) > 0) == compiled
        calls.clear()
    for a, b in zip(res[True], res[False]):
        assert torch.equal(a[1], b[1])
        for x, y in zip(a[::2] + a[3:], b[::2] + b[3:]):
            assert_close(x, y)


def test_cache_fused_kernel_threads_bands(isa):
    """A frame tall enough to be cut into bands (run by two threads, handed out as they come free)
    gives the same bits as one thread, and matches the torch path."""
    if not native_available():
        pytest.skip("native kernels unavailable")
    w, h = 40, 300
    cams, gbs = _frames(3, w, h)
    samples = _samples(gbs, 23)
    threads = torch.get_num_threads()
    res = {}
    try:
        for key, (native, n) in {"one": (True, 1), "two": (True, 2), "torch": (False, 1)}.items():
            torch.set_num_threads(n)
            old = set_native(native)
            try:
                cache = ReprojectionCache(accumulate=AccumulateSettings(alpha=0.2))
                res[key] = [(m, v, wsq) for m, v, _, wsq, *_ in _run(cache, gbs, cams, samples)]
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


def test_shade_misses_any_strides_same_rows_and_writes():
    # channels-last layers and output, a transposed layer: the same rows in the same (raster) order and the
    # same writes as on contiguous tensors; pixels outside the misses untouched
    g = torch.Generator().manual_seed(2)
    valid = torch.rand(2, 1, 5, 6, generator=g) < 0.6
    normal = torch.randn(2, 3, 5, 6, generator=g)
    depth = torch.randn(2, 1, 6, 5, generator=g).transpose(2, 3)  # (2, 1, 5, 6), not contiguous

    def shader(rows, pix):
        return torch.cat((rows["normal"], rows["depth"]), 1) + pix[:, :1].to(torch.float32)

    want = torch.full((2, 4, 5, 6), 7.0)
    shade_misses(shader, valid, {"normal": normal, "depth": depth.contiguous()}, want)
    got = torch.full((2, 4, 5, 6), 7.0).to(memory_format=torch.channels_last)
    shade_misses(shader, valid, {"normal": normal.to(memory_format=torch.channels_last), "depth": depth}, got)
    assert torch.equal(got, want)
    miss = ~valid.expand_as(want)
    assert torch.equal(want[~miss], torch.full_like(want[~miss], 7.0))
    b, i, j = (~valid[:, 0]).nonzero().unbind(1)
    assert torch.equal(want[b, :3, i, j], normal[b, :, i, j] + b[:, None].float())


@pytest.mark.parametrize("moments", [True, False])
def test_static_lookup_in_place_equals_the_copying_fetch(moments, isa, monkeypatch):
    """A static frame's lookup leaves the history in place (its misses zeroed, no copy): the lookup's
    values, the update's mean and state, with a shade mask and without, equal those of the fetch that
    copies the history (the path before) bit for bit, over still frames with background and a depth
    change; a lookup repeated on the same frame, and one not followed by an update, change nothing."""
    from dataclasses import replace

    from tctorch.core.reproject import fetch

    sc = default_scene()
    cam = camera_at((0.0, -1.0, 0.0), (0.0, 0.5, 8.0), 32, 24)
    gb = sc.render(cam, 0.0, prev=(cam, 0.0))
    moved = replace(gb, prev_depth=gb.prev_depth.clone())
    moved.prev_depth[..., 3:7, 10:20] *= 0.9  # the previous frame saw something else there: misses
    gbs = [gb, gb, moved, gb, gb, gb]
    samples = _samples(gbs, 9)
    acc = AccumulateSettings(moments=moments)

    def copying_fetch(self, frame):
        taps = frame.taps(self.reproject_settings)
        fetch(self._state, taps, out=self._fetched)
        self._valid.copy_(taps.valid)
        self._in_place = False
        return taps

    runs = []
    for in_place in (True, False):
        if not in_place:
            monkeypatch.setattr(ReprojectionCache, "_fetch", copying_fetch)
        g = torch.Generator().manual_seed(4)
        cache, stream, out, used = ReprojectionCache(accumulate=acc), FrameStream(), [], []
        for k, (x, smp) in enumerate(zip(gbs, samples)):
            frame = stream.next(x, cam)
            rep = cache.lookup(frame)
            if k == 3:
                rep = cache.lookup(frame)  # twice: the same
            used.append(cache._in_place)
            values = None if rep.values is None else rep.values.clone()
            if values is not None:
                assert not values[~rep.valid.expand_as(values)].any()  # 0 at misses
            shaded = None if k % 2 else (torch.rand(x.hit.shape, generator=g) < 0.5) | ~rep.valid
            if k == 4:  # whole rows that keep their history (the in-place blend leaves them unread)
                shaded = ~rep.valid.clone()
                shaded[..., 14:, :] = True
            before = cache._state
            m = cache.update(frame, smp, shaded).clone()
            if used[-1] and kernels.enabled():
                assert cache._state is before  # the compiled blend wrote the history where it lay
            out.append((values, m, *(t.clone() for t in cache.state() if t is not None), cache.valid.clone()))
        # a lookup of the next frame without its update: the update after it carries on the same
        nxt = stream.next(gb, cam)
        cache.lookup(nxt)
        out.append((cache.update(nxt, samples[0]).clone(),))
        assert any(used) == in_place
        runs.append(out)
    for a, b in zip(*runs):
        for x, y in zip(a, b):
            assert (x is None and y is None) or torch.equal(x, y)


def test_zero_misses_kernel_equals_where(isa):
    """kernels.zero_misses: in place, ``where(valid, buf, 0)`` for a batch of two, a plane size that is not a
    multiple of its 64-pixel blocks or 4096-pixel units, all-hit and all-miss blocks, float32 and float64."""
    from tctorch.core import kernels

    if not native_available():
        pytest.skip("native kernels unavailable")
    g = torch.Generator().manual_seed(8)
    h, w = 67, 71  # 4757 pixels: one full unit of 4096 and a ragged one
    valid = torch.rand(2, 1, h, w, generator=g) < 0.7
    valid[0, :, :30] = True  # whole blocks of hits (left unread)
    valid[1, :, 40:] = False  # whole blocks of misses
    for dtype in (torch.float32, torch.float64):
        buf = torch.randn(2, 5, h, w, generator=g, dtype=dtype)
        want = torch.where(valid, buf, torch.zeros((), dtype=dtype))
        out = kernels.zero_misses(buf, valid)
        assert out is buf and torch.equal(buf, want)


def test_jittered_still_camera_keeps_its_history():
    """A still camera jittered over the pixel (Halton, as a TAA or supersampling schedule does) keeps its
    history at nearly every hit, slopes included, on the compiled step and the torch path alike (the pairs
    take the general taps at zero motion, not the identity)."""
    from tctorch.core.camera import halton_jitter
    from tctorch.core.reproject import set_native

    sc = default_scene(moving=False)
    cam = camera_at((0.0, -1.0, 0.0), (0.0, 0.5, 8.0), 48, 32)
    cams = [cam.with_jitter(list(halton_jitter(k))) for k in range(5)]
    frames = [sc.render(c, 0.0, prev=(cams[max(k - 1, 0)], 0.0)) for k, c in enumerate(cams)]
    samples = _samples(frames, 3)
    means = []
    for native in (True, False):
        old = set_native(native)
        try:
            cache, stream = ReprojectionCache(), FrameStream()
            for k, (g, c, smp) in enumerate(zip(frames, cams, samples)):
                m = cache.update(stream.next(g, c), smp)
                if k:  # (the identity's slope-free test kept 47-48 % of these hits)
                    assert float(cache.valid[g.hit].float().mean()) > 0.95
            means.append(m.clone())
        finally:
            set_native(old)
    assert_close(means[0], means[1])  # (the fused step's sums in its own order, as for every moving frame)
