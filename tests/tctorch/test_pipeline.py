"""tctorch.pipeline: the skips decided from the frame's inputs, the shared taps, the shade mask and the
cache's masked blend, against the techniques run by hand."""

from __future__ import annotations

import math

import pytest
import torch

from tctorch import GBuffer
from tctorch.core.accumulate import AccumulateSettings
from tctorch.core.cache import ReprojectionCache
from tctorch.core.errors import DTypeError, NonFiniteError, SettingsError
from tctorch.core.frame import FrameStream
from tctorch.pipeline import FramePipeline, PipelineSettings, refresh_mask
from tctorch.techniques.tssao import TemporalSSAO
from tctorch.utils.shading import checker

from analytic import camera_at, default_scene

ACC = AccumulateSettings(alpha=0.2, max_length=8.0)


def _shade(gb):
    return checker(gb.position.double(), 3.0, hit=gb.hit).float()


def _frames(kind: str, n: int = 5, size=(48, 32)):
    """``[(gbuffer, camera)]`` of default_scene at ``size`` (width, height): ``static`` (nothing moves),
    ``orbit`` (the camera slides, objects still) or ``moving`` (the camera still, a sphere moving)."""
    sc = default_scene(moving=kind == "moving")
    out = []
    for f in range(n):
        eye = (0.05 * f, -1.0, 0.0) if kind == "orbit" else (0.0, -1.0, 0.0)
        pf = max(f - 1, 0)
        peye = (0.05 * pf, -1.0, 0.0) if kind == "orbit" else eye
        cam, pcam = camera_at(eye, (0.0, 0.5, 8.0), *size), camera_at(peye, (0.0, 0.5, 8.0), *size)
        out.append((sc.render(cam, 0.1 * f, prev=(pcam, 0.1 * pf)), cam))
    return out


def _flat(h=6, w=8):
    """A G-buffer of a fully hit, motionless image (no depth test layers needed)."""
    return GBuffer(hit=torch.ones(1, 1, h, w, dtype=torch.bool), motion=torch.zeros(1, 2, h, w))


FLAT_RS = dict(depth=False, normal=False, object_id=False)


def _flat_cache():
    from tctorch.core.reproject import ReprojectSettings
    return ReprojectionCache(reproject=ReprojectSettings(**FLAT_RS), accumulate=ACC)


def test_refresh_mask_reaches_every_pixel_once_per_period():
    for fraction in (1.0, 0.25, 0.1, 1 / 16):
        period = math.ceil(1 / fraction)
        count = sum(refresh_mask((2, 9, 13), t, fraction).int() for t in range(5, 5 + period))
        assert bool((count == 1).all())
        share = float(refresh_mask((1, 64, 64), 3, fraction).float().mean())
        assert abs(share - 1 / period) < 0.05
    with pytest.raises(SettingsError):
        refresh_mask((1, 2, 2), 0, 0.0)


def test_static_scene_converges_then_shades_only_the_refresh_fraction():
    pipe = FramePipeline(cache=_flat_cache(), refresh_fraction=0.25)
    gb = _flat()
    value = torch.full((1, 3, 6, 8), 0.5)
    for f in range(20):
        mask = pipe.begin(gb)
        out = torch.full_like(value, float("nan"))  # nothing is read outside the mask
        out = torch.where(mask, value, out)
        res = pipe.finish(out)["cache"]
        assert torch.equal(res, value)
        rec = pipe.record
        if f >= 8:  # the history is at its cap (8) with no variance: converged
            assert torch.equal(mask, refresh_mask((1, 6, 8), f, 0.25))
            assert rec.shaded == int(mask.sum()) and rec.converged == 48 - rec.shaded and rec.misses == 0
            assert "converged pixels" in rec.skipped
        else:
            assert bool(mask.all())
    assert pipe.cache.length.min().item() == 8.0


def test_a_changed_light_gets_in_within_one_refresh_period():
    fraction = 0.125
    pipe = FramePipeline(cache=_flat_cache(), refresh_fraction=fraction)
    gb = _flat()
    for _ in range(12):
        pipe.finish(torch.full((1, 3, 6, 8), 0.5) if pipe.begin(gb) is not None else None)
    seen = torch.zeros(1, 1, 6, 8, dtype=torch.bool)
    for _ in range(math.ceil(1 / fraction)):
        seen |= pipe.begin(gb)
        pipe.finish(torch.full((1, 3, 6, 8), 0.8))
    assert bool(seen.all())  # every pixel saw the new light within 1 / fraction frames
    for _ in range(60):
        pipe.begin(gb)
        pipe.finish(torch.full((1, 3, 6, 8), 0.8))
    assert float((pipe.cache.mean - 0.8).abs().max()) < 1e-3


def test_masked_update_keeps_the_reprojected_history_where_not_shaded():
    frames = _frames("orbit")
    cache, ref = ReprojectionCache(accumulate=ACC), ReprojectionCache(accumulate=ACC)
    stream, stream_r = FrameStream(), FrameStream()
    g = torch.Generator().manual_seed(0)
    for f, (gb, cam) in enumerate(frames):
        sample = _shade(gb) + 0.01 * torch.randn(gb.depth.shape, generator=g)
        frame, frame_r = stream.next(gb, cam), stream_r.next(gb, cam)
        if f == 0:
            cache.update(frame, sample)
            ref.update(frame_r, sample)
            continue
        rep = ref.lookup(frame_r)
        hist = ref.fetched_state()
        hist = [t.clone() for t in (hist.mean, hist.second_moment, hist.length, hist.weight_sq)]
        full = ref.update(frame_r, sample).clone()
        cache.lookup(frame)
        shaded = ~rep.valid | (torch.rand(rep.valid.shape, generator=g) < 0.5)
        out = cache.update(frame, torch.where(shaded, sample, float("inf")), shaded)
        keep = rep.valid & ~shaded
        # slow reference: per pixel, the blended value where shaded, the fetched history elsewhere
        for b, i, j in torch.cartesian_prod(*(torch.arange(n) for n in keep[:, 0].shape)).tolist():
            if keep[b, 0, i, j]:
                assert torch.equal(out[b, :, i, j], hist[0][b, :, i, j])
                assert cache.length[b, 0, i, j] == hist[2][b, 0, i, j]
                assert cache.alpha[b, 0, i, j] == 0.0
            else:
                assert torch.equal(out[b, :, i, j], full[b, :, i, j])
        ref._state.copy_(cache._state)  # both go on from the same history
    with pytest.raises(SettingsError, match="shade every miss"):
        cache.update(FrameStream().next(gb, cam), sample, torch.zeros_like(shaded))


def test_masked_update_checks_only_the_shaded_pixels():
    cache = _flat_cache()
    stream = FrameStream()
    cache.update(stream.next(_flat()), torch.ones(1, 1, 6, 8))
    shaded = torch.zeros(1, 1, 6, 8, dtype=torch.bool)
    shaded[0, 0, 2, 3] = True
    s = torch.full((1, 1, 6, 8), float("nan"))
    frame = stream.next(_flat())
    with pytest.raises(NonFiniteError):
        cache.update(frame, s, shaded)
    s[0, 0, 2, 3] = 3.0
    out = cache.update(frame, s, shaded)  # the refused frame, given again
    assert out[0, 0, 2, 3] == 2.0 and bool((out[~shaded[:, :1].expand_as(out)] == 1.0).all())
    with pytest.raises(DTypeError):
        cache.update(stream.next(_flat()), s, shaded.float())


@pytest.mark.parametrize("kind, static, moving, why", [
    ("static", True, False, "static frame: camera and objects still"),
    ("orbit", False, False, "only the camera moved"),
    ("moving", False, True, None),
])
def test_skips_are_decided_from_the_frame_and_recorded(kind, static, moving, why):
    tssao = TemporalSSAO(samples=4, radius=0.5, normal="shading")
    pipe = FramePipeline({"ao": tssao}, cache=ReprojectionCache(accumulate=ACC))
    for f, (gb, cam) in enumerate(_frames(kind, 4)):
        pipe.begin(gb, cam)
        pipe.finish(_shade(gb))
        rec = pipe.record
        assert rec.ran == ["cache", "ao"] and set(rec.seconds) == {"decide", "cache", "ao"}
        if f == 0:
            assert rec.scene_static is None and rec.tap_sets == 0 and "reprojection" in rec.skipped
            continue
        assert rec.static is static and rec.objects_moving is moving
        assert rec.scene_static is (None if moving else True)
        assert rec.skipped.get("invalidation") == why
        assert rec.tap_sets == 1 and rec.tap_settings == 1  # the cache and TSSAO share one set of taps
        if moving:
            assert tssao.confidence is not None  # the invalidation ran
        else:
            assert tssao.confidence is None
    assert len(pipe.records) == 4


@pytest.mark.parametrize("kind", ["static", "orbit", "moving"])
def test_pipeline_equals_the_techniques_run_by_hand(kind):
    """With the converged skip off (every pixel shaded), the pipeline's outputs are those of the
    techniques driven by hand on one stream (the scene flag as the pipeline decided it)."""
    mk = lambda: (ReprojectionCache(accumulate=ACC), TemporalSSAO(samples=4, radius=0.5, normal="shading"))  # noqa: E731
    cache, tssao = mk()
    pipe = FramePipeline({"ao": mk()[1]}, cache=mk()[0], converged=False)
    stream = FrameStream()
    for gb, cam in _frames(kind, 4):
        pipe.begin(gb, cam)
        got = pipe.finish(_shade(gb))
        frame = stream.next(gb, cam, scene_static=pipe.frame.scene_static)
        frame.taps(cache.reproject_settings)  # shared with TSSAO: the cache reads them (not its compiled step)
        assert torch.equal(got["cache"], cache.update(frame, _shade(gb)))
        assert torch.equal(got["ao"], tssao.update(frame))


def test_skips_off_give_the_same_output_on_a_static_scene():
    def run(**kw):
        pipe = FramePipeline({"ao": TemporalSSAO(samples=4, radius=0.5, normal="shading")},
                             cache=ReprojectionCache(accumulate=ACC), **kw)
        outs = []
        for gb, cam in _frames("static", 4):
            pipe.begin(gb, cam)
            outs.append(pipe.finish(_shade(gb)))
        return outs, pipe.records
    on, rec_on = run()
    off, rec_off = run(static=False, camera_only=False, converged=False)
    assert rec_off[-1].scene_static is False and "static test" in rec_off[-1].skipped
    for a, b in zip(on, off):
        assert torch.equal(a["cache"], b["cache"])
        assert float((a["ao"] - b["ao"]).abs().max()) < 1e-6


def test_pipeline_bad_input():
    with pytest.raises(SettingsError):
        PipelineSettings(refresh_fraction=0.0)
    with pytest.raises(SettingsError):
        PipelineSettings(converged_error=float("inf"))
    with pytest.raises(SettingsError):
        FramePipeline(PipelineSettings(), refresh=0.5)
    with pytest.raises(DTypeError):
        FramePipeline({"x": object()})
    with pytest.raises(SettingsError, match="cache="):
        FramePipeline({"c": ReprojectionCache()})
    with pytest.raises(SettingsError, match="moments"):
        FramePipeline(cache=ReprojectionCache(accumulate=AccumulateSettings(moments=False)))
    pipe = FramePipeline(cache=_flat_cache())
    with pytest.raises(SettingsError, match="begin"):
        pipe.finish(torch.ones(1, 1, 6, 8))
    pipe.begin(_flat())
    with pytest.raises(SettingsError, match="sample"):
        pipe.finish()
    with pytest.raises(SettingsError, match="no technique named"):
        pipe.finish(torch.ones(1, 1, 6, 8), inputs={"nope": ()})
    with pytest.raises(SettingsError, match="without a cache"):
        p2 = FramePipeline()
        p2.begin(_flat())
        p2.finish(torch.ones(1, 1, 6, 8))


def test_shade_runs_the_shader_on_the_mask_only():
    pipe = FramePipeline(cache=_flat_cache(), refresh_fraction=0.5)
    gb = _flat()
    calls = []
    for _ in range(12):
        pipe.begin(gb)
        out = torch.zeros(1, 1, 6, 8)

        def shader(rows, pix):
            calls.append(pix.shape[0])
            return torch.full((pix.shape[0], 1), 0.25)

        pipe.shade(shader, out)
        pipe.finish(out)
    assert calls[0] == 48 and calls[-1] == 24  # converged: half the pixels refreshed per frame
    assert float((pipe.cache.mean - 0.25).abs().max()) == 0.0


def test_tssao_static_frames_reuse_capped_pixels_and_moving_frames_are_unchanged():
    """A static frame keeps the AO of the pixels at the sample cap (no new samples) and samples the
    rest exactly as without the reuse; a moving frame is the same with and without it."""
    frames = _frames("static", 5)
    kw = dict(samples=4, max_samples=8, radius=0.5, normal="shading", filter=False)
    on, off = TemporalSSAO(**kw), TemporalSSAO(**kw, static_reuse=False)
    s_on, s_off = FrameStream(), FrameStream()
    prev = None
    for f, (gb, cam) in enumerate(frames):
        if f == 3:  # some pixels lose their history: they are sampled, the others kept
            for t in (on, off):
                t._state = t._state._replace(length=t._state.length.clone())
                t._state.length[..., :8] = 1.0
        a = on.update(s_on.next(gb, cam, scene_static=True))
        b = off.update(s_off.next(gb, cam, scene_static=True))
        hit = gb.hit
        if f >= 2:  # the count reached the cap (2 frames) on the previous frame
            kept = hit.clone()
            if f == 3:
                kept[..., :8] = False
            assert on.reused == int(kept.sum())
            assert torch.equal(torch.where(kept, a, 0.0), torch.where(kept, prev, 0.0))
            assert torch.equal(torch.where(~kept, on.ao, 0.0), torch.where(~kept, off.ao, 0.0))
            on._state = off._state  # both go on from the same history
        else:
            assert on.reused == 0 and torch.equal(a, b)
        prev = b.clone()  # on goes on from off's history
    outs = []
    for reuse in (True, False):  # moving frames: bit-equal outputs
        t, stream = TemporalSSAO(**kw, static_reuse=reuse), FrameStream()
        outs.append([t.update(stream.next(gb, cam)) for gb, cam in _frames("orbit", 4)])
        assert t.reused == 0
    assert all(torch.equal(x, y) for x, y in zip(*outs))
    with pytest.raises(SettingsError):
        TemporalSSAO(static_reuse=1)


def test_tssao_still_frames_repeat_the_kept_frame_exactly():
    """After a frame that kept every hit pixel, a frame told scene_static=True with the same depth and valid
    history returns the same AO without a pass (the state untouched); scene_static=None takes the full
    path on the same frames: equal outputs, equal states and counts. A depth change anywhere, or a state
    changed from outside, makes the frame take the full path again."""
    from dataclasses import replace

    frames = _frames("static", 7)
    kw = dict(samples=4, max_samples=8, radius=0.5, normal="shading", filter=False)
    fast, full = TemporalSSAO(**kw), TemporalSSAO(**kw)
    s_fast, s_full = FrameStream(), FrameStream()
    for f, (gb, cam) in enumerate(frames):
        if f == 4:  # one depth moves by a hair (still within the depth test): the full path again
            gb = replace(gb, depth=gb.depth.clone(), prev_depth=gb.prev_depth)
            gb.depth.view(-1)[int(gb.hit.view(-1).nonzero()[0])] *= 1.0 + 1e-6
        state_before = fast._state
        a = fast.update(s_fast.next(gb, cam, scene_static=True))
        b = full.update(s_full.next(gb, cam))
        assert torch.equal(a, b) and fast.reused == full.reused
        assert all(torch.equal(x, y) for x, y in zip(fast._state, full._state) if x is not None)
        repeated = fast._state is state_before and state_before is not None
        # frame 2 kept every pixel first; frame 4's depth differs from 3's, frame 5's from 4's
        assert repeated == (f in (3, 6)), f
    # a state replaced from outside: the full path (it sees the new counts)
    gb, cam = frames[-1]
    fast._state = fast._state._replace(length=torch.ones_like(fast._state.length))
    full._state = fast._state
    a = fast.update(s_fast.next(gb, cam, scene_static=True))
    b = full.update(s_full.next(gb, cam))
    assert torch.equal(a, b) and fast.reused == full.reused == 0


def _with_sky(gb):
    """The G-buffer with its top 4 rows turned into background (no hit, infinite depth)."""
    from dataclasses import replace
    sky = torch.zeros_like(gb.hit)
    sky[..., :4, :] = True
    inf = torch.tensor(float("inf"))
    return replace(gb, hit=gb.hit & ~sky, depth=torch.where(sky, inf, gb.depth),
                   prev_depth=torch.where(sky, inf, gb.prev_depth))


def test_pipeline_never_shades_background_and_records_reuse():
    frames = [(_with_sky(gb), cam) for gb, cam in _frames("static", 4)]
    pipe = FramePipeline({"ao": TemporalSSAO(samples=4, max_samples=8, radius=0.5, normal="shading")},
                         cache=ReprojectionCache(accumulate=ACC))
    for f, (gb, cam) in enumerate(frames):
        mask = pipe.begin(gb, cam)
        assert not bool((mask & ~gb.hit).any())
        out = torch.where(gb.hit, _shade(gb), float("nan"))  # background: nothing shaded there
        res = pipe.finish(out)
        rec = pipe.record
        assert rec.background == int((~gb.hit).sum()) > 0 and rec.shaded == int(mask.sum())
        assert bool((res["cache"][~gb.hit.expand_as(res["cache"])] == 0).all())
        if f >= 2:
            assert rec.reused == {"ao": int(gb.hit.sum())} and "ao samples" in rec.skipped
    with pytest.raises(SettingsError, match="converged_test"):
        PipelineSettings(converged_test="nope")


def test_change_test_is_the_expected_move_of_one_more_sample():
    """converged_test="change": a capped pixel is converged when a * sqrt(var + se^2) < bound, against
    a per-pixel loop."""
    from tctorch.pipeline import _small_change
    g = torch.Generator().manual_seed(4)
    acc = AccumulateSettings(alpha=0.1, max_length=8.0)
    from tctorch.core.accumulate import Accumulation
    mean = torch.rand(1, 2, 3, 4, generator=g)
    st = Accumulation(mean, mean ** 2 + 1e-4 * torch.rand(1, 2, 3, 4, generator=g),
                      torch.tensor([8.0, 7.0, 8.0, 8.0]).expand(1, 1, 3, 4).clone(),
                      torch.full((1, 1, 3, 4), 0.06), torch.zeros(1, 1, 3, 4))
    got = _small_change(st, acc, 1e-3)
    var = st.variance()
    for i in range(3):
        for j in range(4):
            a = 0.125  # max(alpha, 1 / max_length)
            ok = st.length[0, 0, i, j] >= 7.5 and all(
                a * math.sqrt(float(var[0, c, i, j]) * 1.06) < 1e-3 for c in range(2))
            assert bool(got[0, 0, i, j]) == ok


def test_blur_test_reshades_textured_pixels_of_a_moving_frame_only():
    """converged_blur: on a moving frame a converged pixel whose resampling error times blur_frames
    reaches the bound is reshaded (a per-pixel loop over the same quantities); static frames and the
    switch off keep the plain convergence test."""
    from tctorch.core.accumulate import resampling_error
    from tctorch.pipeline import blur_frames
    h, w = 6, 10
    x = torch.arange(w, dtype=torch.float32).view(1, 1, 1, w).expand(1, 3, h, w)
    signal = 0.5 + 0.4 * torch.sin(1.3 * x)  # a textured signal, constant in y
    motion = torch.zeros(1, 2, h, w)
    motion[:, 0] = -0.5  # half a pixel: the largest resampling blur
    still, moving = _flat(h, w), GBuffer(hit=torch.ones(1, 1, h, w, dtype=torch.bool), motion=motion)
    masks = {}
    for blur in (True, False):
        pipe = FramePipeline(cache=_flat_cache(), converged_blur=blur, converged_error=0.05, refresh_fraction=0.25)
        for _ in range(10):  # held still: converges (the signal has no noise)
            pipe.begin(still)
            pipe.finish(signal)
        assert pipe.record.converged > 0
        masks[blur] = pipe.begin(moving).clone()
        state = pipe.cache.fetched_state()
        pipe.finish(signal)
    err = resampling_error(state.mean, motion) * blur_frames(0.25)
    for i in range(h):
        for j in range(w):
            base = bool(masks[False][0, 0, i, j])
            blurred = any(float(err[0, c, i, j]) >= 0.05 for c in range(3))
            assert bool(masks[True][0, 0, i, j]) == (base or blurred)
    assert bool(masks[True].sum() > masks[False].sum())
    # a static frame: the blur test changes nothing
    pipe = FramePipeline(cache=_flat_cache(), converged_error=0.05, refresh_fraction=0.25)
    for _ in range(10):
        m = pipe.begin(still)
        pipe.finish(signal)
    assert int(m.sum()) == pipe.record.refreshed


def test_blur_frames_is_the_rms_kept_run():
    from tctorch.pipeline import blur_frames
    for period in (1, 4, 16):
        n = torch.arange(1, period + 1, dtype=torch.float64)
        assert math.isclose(blur_frames(1.0 / period), float((n ** 2).mean().sqrt()), rel_tol=1e-12)
    with pytest.raises(SettingsError):
        blur_frames(0.0)
    with pytest.raises(SettingsError):
        PipelineSettings(converged_blur=1)


@pytest.mark.parametrize("kind", ["orbit", "moving"])
@pytest.mark.parametrize("compiled", [True, False])
def test_the_cache_publishes_the_taps_its_compiled_step_computes(kind, compiled):
    """Skips off (the cache's fused step runs): the taps the step computes inside are published for
    TSSAO, bit for bit what reprojection_taps makes, so the frame computes no second set; with the
    kernels off the cache reads the frame's shared set instead. The outputs are the same either way."""
    from tctorch.core import kernels
    from tctorch.core.reproject import reprojection_taps, tap_sets_computed
    if compiled and not kernels.available():
        pytest.skip("the compiled kernels are not built")
    outs = []
    for publish in (True, False):
        old = kernels.set_enabled(compiled)
        try:
            pipe = FramePipeline({"ao": TemporalSSAO(samples=4, radius=0.5, normal="shading")},
                                 cache=ReprojectionCache(accumulate=ACC), converged=False)
            rs = pipe.cache.reproject_settings
            got = []
            for f, (gb, cam) in enumerate(_frames(kind, 4)):
                pipe.begin(gb, cam)
                if not publish and f:
                    pipe.frame.taps(rs)  # the shared set made first: the cache reads it
                sets = tap_sets_computed()
                got.append(pipe.finish(_shade(gb)))
                made = tap_sets_computed() - sets
                rec = pipe.record
                if f == 0:
                    continue
                assert rec.tap_sets == 1 and rec.own_tap_sets == {}
                assert made == (0 if publish and compiled else 1 if publish else 0)
                frame = pipe.frame
                ref = reprojection_taps(gb, frame.previous.gbuffer, rs, cam, frame.previous.camera)
                mine = frame.taps(rs)
                for name in ("index", "weight", "valid", "coords"):
                    assert torch.equal(getattr(mine, name), getattr(ref, name)), name
                assert mine.identity == ref.identity and mine.source_size == ref.source_size
        finally:
            kernels.set_enabled(old)
        outs.append(got)
    for a, b in zip(*outs, strict=True):
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("kind,size", [("orbit", (48, 32)), ("moving", (48, 32)), ("orbit", (600, 6))])
@pytest.mark.parametrize("moments", [False, True])
def test_the_cache_lookup_computes_fetches_and_publishes_in_one_pass(kind, size, moments, isa):
    """lookup() of a moving frame without shared taps yet (the compiled lookup_step: taps, fetch and
    their publication in one pass) gives the values, hits, taps and then the update of the frame's
    shared taps made first and fetched (the two passes); 600 px rows: two groups of chunks."""
    from tctorch.core import kernels
    from tctorch.core.reproject import tap_sets_computed
    if not kernels.available():
        pytest.skip("the compiled kernels are not built")
    acc = AccumulateSettings(alpha=0.2, max_length=8.0, moments=moments)
    caches, streams = [ReprojectionCache(accumulate=acc) for _ in range(2)], [FrameStream(), FrameStream()]
    for f, (gb, cam) in enumerate(_frames(kind, 4, size)):
        got = []
        for k, (cache, stream) in enumerate(zip(caches, streams, strict=True)):
            frame = stream.next(gb, cam)
            if k == 1 and f:
                frame.taps(cache.reproject_settings)  # made first: the lookup reads them
            sets = tap_sets_computed()
            look = cache.lookup(frame)
            assert tap_sets_computed() - sets == 0  # one pass in the first cache, none left in the second
            shaded = ~look.valid  # every miss shaded, and some hits
            shaded[..., ::2, :] = True
            sample = torch.where(shaded, _shade(gb), 0.0)
            got.append((look, frame, cache.update(frame, sample, shaded).clone()))
        (la, fa, oa), (lb, fb, ob) = got
        assert torch.equal(oa, ob)
        if f == 0:
            continue
        assert fa.has_taps(caches[0].reproject_settings)
        assert torch.equal(la.values, lb.values) and torch.equal(la.valid, lb.valid)
        for name in ("index", "weight", "valid", "coords"):
            assert torch.equal(getattr(la.taps, name), getattr(lb.taps, name)), name
        assert la.taps.identity == lb.taps.identity and la.taps.source_size == lb.taps.source_size


@pytest.mark.parametrize("filt", ["bilinear", "nearest"])
def test_published_taps_of_a_batch_equal_reprojection_taps(filt):
    """B = 2 (two sequences in one batch), bilinear and nearest: the taps the cache's compiled lookup and
    step publish are reprojection_taps' bits."""
    from tctorch import Camera
    from tctorch.core import kernels
    from tctorch.core.reproject import ReprojectSettings, reprojection_taps, tap_sets_computed
    if not kernels.available():
        pytest.skip("the compiled kernels are not built")
    a, b = _frames("orbit", 4), _frames("moving", 4)
    rs = ReprojectSettings(filter=filt)
    for lookup in (True, False):
        cache, stream = ReprojectionCache(reproject=rs, accumulate=ACC), FrameStream()
        for (ga, ca), (gb, cb) in zip(a, b, strict=True):
            gbuf, cam = GBuffer.cat([ga, gb]), Camera.stack([ca, cb])
            frame = stream.next(gbuf, cam)
            sample = torch.cat([_shade(ga), _shade(gb)])
            if frame.previous is not None and not lookup:
                frame.request_taps(rs)
            sets = tap_sets_computed()
            if lookup:
                look = cache.lookup(frame)
                cache.update(frame, sample, torch.ones_like(look.valid))
            else:
                cache.update(frame, sample)
            if frame.previous is None:
                continue
            assert frame.has_taps(rs) and tap_sets_computed() == sets  # published by the compiled pass
            ref = reprojection_taps(gbuf, frame.previous.gbuffer, rs, cam, frame.previous.camera)
            mine = frame.taps(rs)
            for name in ("index", "weight", "valid", "coords"):
                assert torch.equal(getattr(mine, name), getattr(ref, name)), (name, lookup)


def test_a_cache_publishes_taps_only_when_asked():
    from tctorch.core import kernels
    if not kernels.available():
        pytest.skip("the compiled kernels are not built")
    for ask in (False, True):
        cache, stream = ReprojectionCache(accumulate=ACC), FrameStream()
        for f, (gb, cam) in enumerate(_frames("orbit", 3)):
            frame = stream.next(gb, cam)
            if ask and f:
                frame.request_taps(cache.reproject_settings)
                assert frame.taps_requested(cache.reproject_settings)
            cache.update(frame, _shade(gb))
            assert frame.has_taps(cache.reproject_settings) is (ask and f > 0)
            assert not frame.taps_requested(cache.reproject_settings)


def test_supersampler_takes_the_cache_output_and_its_own_taps_are_counted():
    """``CACHED`` hands the supersampler this frame's cache output; its updates equal the supersampler
    run by hand on that output, and the tap sets it computes itself (its jitter-shifted motion) are
    recorded, the shared set still computed once."""
    from tctorch.pipeline import CACHED
    from tctorch.techniques.supersample import AmortizedSupersampler, subpixel_jitter

    sc = default_scene(moving=True)
    pipe = FramePipeline({"ao": TemporalSSAO(samples=4, radius=0.5, normal="shading"),
                          "supersample": AmortizedSupersampler()}, cache=ReprojectionCache(accumulate=ACC))
    by_hand = AmortizedSupersampler()
    stream = FrameStream()
    for f in range(6):
        eye = (0.05 * f, -1.0, 0.0)
        cam = camera_at(eye, (0.0, 0.5, 8.0), jitter=subpixel_jitter(f, 1.0))
        assert subpixel_jitter(f, 1.0) == by_hand.next_jitter()
        pcam = camera_at((0.05 * max(f - 1, 0), -1.0, 0.0), (0.0, 0.5, 8.0))
        gb = sc.render(cam, 0.1 * f, prev=(pcam, 0.1 * max(f - 1, 0)))
        pipe.begin(gb, cam)
        out = torch.zeros(1, 3, *gb.shape[1:])
        pipe.shade(lambda rows, pix: checker(rows["position"].double(), 3.0).float().expand(-1, 3), out,
                   layers=("position",))
        res = pipe.finish(out, {"supersample": (CACHED,)})
        frame = stream.next(gb, cam)
        want = by_hand.update(frame, res["cache"])
        assert torch.equal(res["supersample"], want)
        rec = pipe.record
        assert rec.tap_sets == (1 if f else 0)
        if f:
            assert rec.own_tap_sets.get("supersample", 0) >= 1 and set(rec.own_tap_sets) == {"supersample"}
        else:
            assert rec.own_tap_sets == {}
    with pytest.raises(SettingsError, match="no cache"):
        p2 = FramePipeline({"supersample": AmortizedSupersampler()})
        p2.begin(gb, cam)
        p2.finish(None, {"supersample": (CACHED,)})


def _noisy(gb, f: int):
    g = torch.Generator().manual_seed(f)
    return _shade(gb).expand(-1, 3, -1, -1) + 0.002 * torch.randn(1, 3, *gb.shape[1:], generator=g)


@pytest.mark.parametrize("test", ["error", "change"])
@pytest.mark.parametrize("kind", ["static", "orbit", "moving"])
def test_compiled_decision_is_the_torch_decision(isa, kind, test, monkeypatch):
    """The compiled per-pixel decision (kernels.converged_decide) gives the torch path's shade masks,
    counts and outputs, per ISA variant (the torch path taken where the cache offers no packed buffer);
    the bound sits among the pixels' errors, so both sides of the comparisons occur."""
    from tctorch.core import kernels
    if not kernels.available():
        pytest.skip("the compiled kernels are not built")
    packed = ReprojectionCache.fetched_buffer

    def run(compiled: bool):
        monkeypatch.setattr(ReprojectionCache, "fetched_buffer", packed if compiled else lambda self: None)
        pipe = FramePipeline(cache=ReprojectionCache(accumulate=AccumulateSettings(alpha=0.2, max_length=4.0)),
                             converged_test=test, converged_error=4e-4 if kind != "orbit" else 2e-3,
                             refresh_fraction=0.25)
        masks, outs = [], []
        for f, (gb, cam) in enumerate(_frames(kind, 8)):
            masks.append(pipe.begin(gb, cam).clone())
            outs.append(pipe.finish(_noisy(gb, f))["cache"].clone())
        return masks, outs, [(r.shaded, r.misses, r.refreshed, r.converged) for r in pipe.records]

    m1, o1, r1 = run(True)
    m0, o0, r0 = run(False)
    assert r1 == r0
    for a, b in zip(m1 + o1, m0 + o0):
        assert torch.equal(a, b)
    kept = sum(r[3] for r in r0[2:])
    unconverged = sum(r[0] - r[1] - r[2] for r in r0[2:])
    assert kept > 0 and unconverged > 0


def test_compiled_identity_fetch_reads_no_miss(isa):
    """The identity fetch into ``out`` (kernels.masked_copy) is the history at hits and 0 at misses, also
    where the history holds NaN / inf; the torch path gives the same."""
    from tctorch.core import kernels
    from tctorch.core.reproject import ReprojectionTaps, fetch
    if not kernels.available():
        pytest.skip("the compiled kernels are not built")
    g = torch.Generator().manual_seed(3)
    for dtype in (torch.float32, torch.float64):
        hist = torch.randn(2, 5, 7, 9, generator=g, dtype=dtype)
        valid = torch.rand(2, 1, 7, 9, generator=g) > 0.3
        hist[~valid.expand_as(hist)] = float("nan")
        hist[0, 1][~valid[0, 0]] = float("inf")
        taps = ReprojectionTaps(None, None, valid, None, True, (7, 9))
        got = fetch(hist, taps, out=torch.empty_like(hist))
        want = torch.where(valid, hist, 0.0)
        assert torch.equal(got, want)
        old = kernels.set_enabled(False)
        try:
            assert torch.equal(fetch(hist, taps, out=torch.full_like(hist, 7.0)), want)
        finally:
            kernels.set_enabled(old)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_decision_kernel_is_the_torch_expression(isa, dtype):
    """kernels.converged_decide against the torch path's expressions on random states, B = 2, C = 3:
    lengths on both sides of the cap, errors on both sides of the bound, NaN / inf entries, the blur
    test of a moving frame (non-finite motion among it) and the refresh phase."""
    from tctorch.core import kernels
    from tctorch.core.accumulate import (
        LENGTH_CAP_SLACK,
        VARIANCE_DENOM_MIN,
        Accumulation,
        refresh_phase,
        resampling_error,
    )
    from tctorch.pipeline import _change_bound2, _small_change, blur_frames
    if not kernels.available():
        pytest.skip("the compiled kernels are not built")
    g = torch.Generator().manual_seed(9)
    b, c, h, w = 2, 3, 19, 23
    mean = 0.5 + 0.001 * torch.rand(b, c, h, w, generator=g, dtype=dtype)
    mean[..., 5:9, 3:12] += 0.2 * torch.rand(b, c, 4, 9, generator=g, dtype=dtype)  # a textured patch
    m2 = mean * mean + torch.rand(b, c, h, w, generator=g, dtype=dtype) * 1e-4
    length = torch.where(torch.rand(b, 1, h, w, generator=g) < 0.7, 8.0, 3.0).to(dtype)
    wsq = (torch.rand(b, 1, h, w, generator=g, dtype=dtype) * 0.3).to(dtype)
    wsq.view(-1)[:5] = 1.0  # a single sample: variance 0
    m2.view(-1)[7] = float("nan")
    mean.view(-1)[11] = float("inf")
    state = torch.cat((mean, m2, length, wsq), 1).contiguous()
    valid = torch.rand(b, 1, h, w, generator=g) < 0.9
    hit = torch.rand(b, 1, h, w, generator=g) < 0.9
    motion = (torch.rand(b, 2, h, w, generator=g, dtype=dtype) - 0.5) * 7.0
    motion.view(-1)[3], motion.view(-1)[40] = float("nan"), float("inf")
    acc = AccumulateSettings(alpha=0.1, max_length=8.0)
    phase, period = refresh_phase(h, w, 0.25)
    st = Accumulation(mean, m2, length, wsq, torch.ones_like(length))
    factor = blur_frames(0.25)
    for kind, bound in ((0, 2e-3), (1, 2e-3)):
        for mo in (None, motion):
            for index in (0, 1, 2):
                target = (-index) % period
                conv = st.converged(acc.max_length, bound) if kind == 0 else _small_change(st, acc, bound)
                if mo is not None:
                    conv = conv & (resampling_error(mean, mo) * factor < bound).all(1, keepdim=True)
                conv = conv & valid
                refresh = (phase == target).expand(b, 1, h, w) & conv
                want = (~conv | refresh) & hit
                code_want = torch.where(~hit, 0, torch.where(~valid, 1, torch.where(~conv, 2,
                                                                                 torch.where(refresh, 3, 4))))
                mask, code = kernels.converged_decide(state, c, kind, valid, hit, phase, target,
                                                      acc.max_length - LENGTH_CAP_SLACK,
                                                      bound ** 2 if kind == 0 else _change_bound2(acc, bound),
                                                      VARIANCE_DENOM_MIN, mo, factor, bound)
                assert torch.equal(mask, want)
                assert torch.equal(code.long(), code_want.long())
                assert 0 < int((code == 4).sum()) and 0 < int((code == 2).sum()) and 0 < int((code == 3).sum())
            if mo is not None:  # the blur test decided some pixels
                conv_plain = st.converged(acc.max_length, bound) if kind == 0 else _small_change(st, acc, bound)
                assert bool((conv_plain & valid & hit & ~conv).any())
