"""Tests of tctorch.techniques.supersample: jitter schedule, dilation, static convergence, motion, batches,
fast paths vs plain references, the frame protocol (cuts, skipped frames, shapes), bad input."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from tctorch import Camera, GBuffer, look_at
from tctorch.core.errors import DTypeError, SettingsError, ShapeError
from tctorch.core.frame import Frame, FrameStream
from tctorch.techniques import supersample
from tctorch.techniques.supersample import (
    FINE_SPACING,
    MIN_TENT_WEIGHT,
    MIX_MOTION_TOLERANCE,
    NO_ID,
    SCHEDULE,
    SUBPIXEL_OFFSETS,
    UNWRITTEN,
    AmortizedSupersampler,
    SupersampleSettings,
    dilate_background,
    subpixel_jitter,
)
from tctorch.utils.metrics import rmse
from tctorch.utils.shading import checker

from analytic import AnalyticScene, Plane, Sphere, camera_at, default_scene
from conftest import assert_close

W, H = 32, 24
FREQ = 3.0  # checker cells per unit: 2-5 px cells in these views


def shade(gb):
    return checker(gb.position.double(), FREQ, hit=gb.hit)


def grid(n):
    return [((a + 0.5) / n - 0.5, (b + 0.5) / n - 0.5) for b in range(n) for a in range(n)]


def supersampled(scene, cam, time, n):
    """n x n regular supersampling: the mean of n^2 renders at the strata centres."""
    return sum(shade(scene.render(cam.with_jitter(o), time)) for o in grid(n)) / (n * n)


def run(ss, scene, cam_at, frames, time_at=lambda t: 0.0, dtype=torch.float64, stream=None):
    """Render ``frames`` frames with the supersampler's jitter; return the outputs (a new stream
    unless ``stream`` is given)."""
    stream = FrameStream() if stream is None else stream
    outs = []
    for t in range(frames):
        c = cam_at(t).with_jitter(ss.next_jitter())
        gb = scene.render(c, time_at(t), prev=(cam_at(t - 1), time_at(t - 1)), dtype=dtype)
        outs.append(ss.update(stream.next(gb, c), shade(gb)))
    return outs


def allocated(ss, shape):
    """``ss`` with its buffers allocated for samples of ``shape`` (B, C, H, W), as a first update does."""
    ss._allocate(shape, torch.device("cpu"))
    return ss


# ----------------------------------------------------------------------------- jitter schedule
def test_subpixel_jitter_schedule():
    js = [subpixel_jitter(t) for t in range(8)]
    assert js[:4] == [SUBPIXEL_OFFSETS[k] for k in SCHEDULE] and js[4:] == js[:4]
    assert sorted(SCHEDULE) == [0, 1, 2, 3]
    assert sorted(SUBPIXEL_OFFSETS) == sorted((x, y) for x in (-0.25, 0.25) for y in (-0.25, 0.25))
    # in-quadrant jitter stays in the quadrant and does not repeat
    for q in (0.5, 1.0):
        pts = [subpixel_jitter(t, q) for t in range(64)]
        for t, (x, y) in enumerate(pts):
            cx, cy = SUBPIXEL_OFFSETS[SCHEDULE[t % 4]]
            assert abs(x - cx) <= q * FINE_SPACING / 2 and abs(y - cy) <= q * FINE_SPACING / 2
            assert -0.5 <= x < 0.5 and -0.5 <= y < 0.5
        assert len(set(pts)) == 64
    with pytest.raises(SettingsError, match="quadrant_jitter"):
        subpixel_jitter(0, 1.5)


# ---------------------------------------------------------------------------------- dilation
def test_dilate_background():
    hit = torch.zeros(1, 1, 4, 5, dtype=torch.bool)
    hit[0, 0, 1, 1] = hit[0, 0, 1, 2] = True
    depth = torch.full((1, 1, 4, 5), float("inf"))
    depth[0, 0, 1, 1], depth[0, 0, 1, 2] = 2.0, 3.0
    motion = torch.zeros(1, 2, 4, 5)
    motion[0, 0, 1, 1], motion[0, 0, 1, 2] = 1.5, -2.0
    oid = torch.where(hit, torch.tensor(7, dtype=torch.int32), torch.tensor(-1, dtype=torch.int32))
    gb = GBuffer(hit=hit, depth=depth, motion=motion, object_id=oid)
    d = dilate_background(gb)
    # hits unchanged; neighbours take the nearest-depth neighbour (depth 2 beats 3)
    assert torch.equal(d.depth[hit], gb.depth[hit]) and torch.equal(d.motion[:, :, 1, 1], motion[:, :, 1, 1])
    assert float(d.depth[0, 0, 0, 0]) == 2.0 and float(d.motion[0, 0, 0, 0]) == 1.5
    assert float(d.depth[0, 0, 0, 3]) == 3.0 and float(d.motion[0, 0, 0, 3]) == -2.0
    assert float(d.depth[0, 0, 2, 2]) == 2.0  # both neighbours: the nearer one
    assert int(d.object_id[0, 0, 2, 0]) == 7 and bool(d.hit[0, 0, 2, 0])
    # pixels with no hit in their 3x3 neighbourhood stay background
    assert not bool(d.hit[0, 0, 3, 4]) and math.isinf(float(d.depth[0, 0, 3, 4])) and int(d.object_id[0, 0, 3, 4]) == -1
    assert int(d.hit.sum()) == 12  # the 3x4 block around the two hits
    for k, v in d.items():
        assert v.dtype == gb.layers()[k].dtype and v.shape == gb.layers()[k].shape
    # nothing to dilate: the same object back
    full = GBuffer(hit=torch.ones(1, 1, 2, 2, dtype=torch.bool), depth=torch.ones(1, 1, 2, 2))
    assert dilate_background(full) is full
    with pytest.raises(SettingsError, match="depth"):
        dilate_background(GBuffer(hit=hit))
    with pytest.raises(DTypeError, match="GBuffer"):
        dilate_background(hit)


# ------------------------------------------------------------------------------ convergence
def static_view():
    scene = default_scene(moving=False)
    cam = camera_at((0.0, -0.5, 0.0), (0.0, 0.5, 6.0), W, H)
    return scene, cam


@pytest.mark.parametrize("dilate", [False, True])  # default off; the dilated path must converge too
def test_static_scene_converges_to_2x2_supersampling(dilate):
    scene, cam = static_view()
    want = supersampled(scene, cam, 0.0, 2)
    ss = AmortizedSupersampler(quadrant_jitter=0.0, dilate=dilate, dtype=torch.float64)
    outs = run(ss, scene, lambda t: cam, 10)
    assert not torch.allclose(outs[2], want)  # three of four buffers are not enough
    for out in outs[3:]:  # after one full cycle, every frame is the 2x2 supersampled image
        assert_close(out, want, scale=1e3)
    assert bool(ss.last_valid.all())
    assert ss.frames == 10
    # the four buffers hold the four renders at the sub-pixel offsets
    for k, o in enumerate(SUBPIXEL_OFFSETS):
        assert_close(ss.buffers[:, k], shade(scene.render(cam.with_jitter(o), 0.0)), scale=1e3)


def test_static_scene_with_quadrant_jitter_converges_past_4x4():
    scene, cam = static_view()
    gt = supersampled(scene, cam, 0.0, 8)
    e2 = float(rmse(supersampled(scene, cam, 0.0, 2), gt))
    e4 = float(rmse(supersampled(scene, cam, 0.0, 4), gt))
    ss = AmortizedSupersampler(dtype=torch.float64)  # defaults: in-quadrant Halton jitter
    outs = run(ss, scene, lambda t: cam, 48)
    errs = [float(rmse(o, gt)) for o in outs]
    assert errs[-1] < e4 < e2  # 48 frames = 12 samples per quadrant, 48 per pixel
    assert errs[-1] < 0.8 * errs[7]  # still converging after two cycles


def spheres_view():
    """Two overlapping spheres against the background: silhouettes between objects and background."""
    scene = AnalyticScene([Sphere((-0.4, 0.0, 6.0), 1.0, 0), Sphere((0.7, 0.3, 5.0), 0.7, 1)])
    return scene, camera_at((0.0, 0.0, 0.0), (0.0, 0.0, 6.0), W, H)


def test_static_silhouettes_converge_to_the_mean_of_their_samples():
    """Held still, every pixel (silhouettes and background included) is the plain mean of its samples."""
    scene, cam = spheres_view()
    frames = 32
    ss, stream = AmortizedSupersampler(signal_tolerance=None, dtype=torch.float64), FrameStream()
    raw = 0.0
    for _ in range(frames):
        gb = scene.render(cam.with_jitter(ss.next_jitter()), 0.0, prev=(cam, 0.0), dtype=torch.float64)
        x = shade(gb)
        out = ss.update(stream.next(gb), x)
        raw = raw + x
    raw = raw / frames
    assert not bool(gb.hit.all()) and bool(gb.hit.any())
    exact = ((out - raw).abs() <= 1e-9).all(1)
    assert float(exact.double().mean()) >= 0.99  # a rim sample whose taps all lie off its sphere restarts
    gt = supersampled(scene, cam, 0.0, 8)
    assert float(rmse(out, gt)) <= 1.05 * float(rmse(raw, gt))
    # with the signal bound on (defaults), edge aliasing is mostly not taken for a change
    # (measured 1.14x the plain mean's error: some rim entries still restart)
    ss = AmortizedSupersampler(dtype=torch.float64)
    outs = run(ss, scene, lambda t: cam, frames)
    assert float(rmse(outs[-1], gt)) <= 1.25 * float(rmse(raw, gt))


@pytest.mark.parametrize("textured", [False, True])
def test_signal_change_is_followed(textured):
    """The shading halves after 32 still frames: the residual bound drops the stale history.

    Flat-shaded objects follow at once; on the checker only entries whose samples agree (inside
    a cell) may call the residual a change: at an edge the quadrant's own sample spread (the
    edge contrast) hides it, so the gain there is smaller (measured: 0.050 vs 0.058).
    """
    scene, cam = spheres_view()

    def sh(gb):
        return shade(gb) if textured else torch.where(gb.hit, 0.8, 0.0).double().expand(-1, 3, -1, -1)

    results = {}
    for name, kw in (("bound", {}), ("no_bound", dict(signal_tolerance=None))):
        ss, stream = AmortizedSupersampler(dtype=torch.float64, **kw), FrameStream()
        for t in range(40):
            gb = scene.render(cam.with_jitter(ss.next_jitter()), 0.0, prev=(cam, 0.0), dtype=torch.float64)
            out = ss.update(stream.next(gb), sh(gb) * (1.0 if t < 32 else 0.5))
        want = 0.5 * sum(sh(scene.render(cam.with_jitter(o), 0.0)) for o in grid(8)) / 64
        results[name] = float(rmse(out, want))
    if textured:
        assert results["bound"] < 0.9 * results["no_bound"]
    else:
        assert results["bound"] < 0.5 * results["no_bound"]


def test_no_trail_behind_a_moving_object():
    """A flat square moving 1 px/frame over the background leaves no trail: the pixels it left
    read neither its entries (another object, another motion) in the update nor in the output."""
    h, w, size = 16, 32, 6
    ss, stream = AmortizedSupersampler(signal_tolerance=None, dtype=torch.float64), FrameStream()
    for t in range(14):
        x0 = 2 + t
        sq = torch.zeros(1, 1, h, w, dtype=torch.bool)
        sq[..., 5:5 + size, x0:x0 + size] = True
        depth = torch.where(sq, 2.0, float("inf")).double()
        motion = torch.zeros(1, 2, h, w, dtype=torch.float64)
        motion[:, 0] = torch.where(sq[:, 0], -1.0, 0.0)  # backward: it was 1 px to the left
        gb = GBuffer(hit=sq, depth=depth, prev_depth=depth, motion=motion,
                     normal=torch.where(sq, torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64).view(1, 3, 1, 1), 0.0),
                     object_id=torch.where(sq, 0, -1).int())
        out = ss.update(stream.next(gb), sq.double())
    behind = out[..., 5:5 + size, :x0]
    assert float(behind.abs().max()) <= 1e-12
    assert_close(out[..., 6:4 + size, x0 + 1:x0 + size - 1], torch.ones(1, 1, size - 2, size - 2, dtype=torch.float64))


def test_moving_scene_beats_one_sample():
    scene = default_scene(moving=True)

    def cam_at(t):
        return camera_at((0.04 * t, -0.5, 0.03 * t), (0.0, 0.5, 6.0), W, H)

    def time_at(t):
        return 0.1 * t

    frames = 16
    ss = AmortizedSupersampler()
    outs = run(ss, scene, cam_at, frames, time_at, dtype=torch.float32)
    e_ss, e_1 = [], []
    for t in range(8, frames):
        gt = supersampled(scene, cam_at(t), time_at(t), 4)
        e_ss.append(float(rmse(outs[t].double(), gt)))
        e_1.append(float(rmse(shade(scene.render(cam_at(t), time_at(t))), gt)))
    assert sum(e_ss) < 0.75 * sum(e_1)
    for o in outs:
        assert o.dtype == torch.float32 and torch.isfinite(o).all()


def test_pan_reprojects_exactly():
    """An orthographic pan by half a pixel per frame keeps every sample on the 2x2 grid: exact."""
    scene = AnalyticScene([Plane((0.0, 0.0, 5.0), (0.0, 0.0, -1.0), 0)])
    ext = 4.0  # H / ext = 6 px per world unit

    def cam_at(t, j=(0.0, 0.0)):
        x = 0.5 * t / (H / ext)
        return Camera.orthographic_from_extent(ext, W, H, look_at((x, 0.0, 0.0), (x, 0.0, 5.0), up=(0.0, -1.0, 0.0)),
                                               jitter=j)

    ss = AmortizedSupersampler(quadrant_jitter=0.0, dtype=torch.float64)
    outs = run(ss, scene, cam_at, 12)
    want = supersampled(scene, cam_at(11), 0.0, 2)
    inner = (slice(None), slice(None), slice(None), slice(0, W - 4))  # new content enters on the right
    assert_close(outs[-1][inner], want[inner], scale=1e3)


# ----------------------------------------------------------------------- batches, dtypes, reset
def test_batch_equals_separate_runs():
    scene = default_scene(moving=True)
    cams = [lambda t: camera_at((0.04 * t, -0.5, 0.0), (0.0, 0.5, 6.0), W, H),
            lambda t: camera_at((-0.5, -0.6 - 0.02 * t, 0.05 * t), (0.3, 0.5, 6.0), W, H)]

    def both(t):
        return Camera.stack([cams[0](t), cams[1](t)])

    ss = AmortizedSupersampler(dtype=torch.float64)
    batched = run(ss, scene, both, 6, lambda t: 0.1 * t)
    for b in range(2):
        single = run(AmortizedSupersampler(dtype=torch.float64), scene, cams[b], 6, lambda t: 0.1 * t)
        for t in range(6):
            assert_close(batched[t][b:b + 1], single[t])


def test_reset_restarts_the_cycle():
    scene, cam = static_view()
    ss = AmortizedSupersampler(dtype=torch.float64)
    first = run(ss, scene, lambda t: cam, 3)
    run(ss, scene, lambda t: cam, 5)
    ss.reset()
    assert ss.frames == 0 and ss.next_jitter() == subpixel_jitter(0, ss.settings.quadrant_jitter)
    again = run(ss, scene, lambda t: cam, 3)
    for a, b in zip(first, again):
        assert torch.equal(a, b)
    # the first frame after a reset is the sample itself
    ss.reset()
    c = cam.with_jitter(ss.next_jitter())
    gb = scene.render(c, 0.0, prev=(cam, 0.0))
    assert_close(ss.update(FrameStream().next(gb, c), shade(gb)), shade(gb))


def test_channels_and_float32_buffers():
    scene, cam = static_view()
    ss, stream = AmortizedSupersampler(), FrameStream()
    for _ in range(5):
        c = cam.with_jitter(ss.next_jitter())
        gb = scene.render(c, 0.0, prev=(cam, 0.0))
        out = ss.update(stream.next(gb, c), shade(gb)[:, :1].double())  # samples are cast to the buffers' dtype
    assert out.shape == (1, 1, H, W) and out.dtype == torch.float32
    assert ss.buffers.shape == (1, 4, 1, H, W)


def test_no_object_id_layer_and_no_dilation():
    scene, cam = static_view()
    want = supersampled(scene, cam, 0.0, 2)
    s = SupersampleSettings(quadrant_jitter=0.0, dilate=False)
    ss = AmortizedSupersampler(settings=replace(s, reproject=replace(s.reproject, object_id=False)),
                               dtype=torch.float64)
    stream = FrameStream()
    for _ in range(6):
        c = cam.with_jitter(ss.next_jitter())
        gb = scene.render(c, 0.0, prev=(cam, 0.0))
        out = ss.update(stream.next(replace(gb, object_id=None), c), shade(gb))
    # without ids a crease (floor meets wall) can miss on a few pixels: they show the current sample
    same = ((out - want).abs().amax(1) < 1e-9).float().mean()
    assert float(same) > 0.99


# ------------------------------------------------------------ fast paths vs plain references
def random_state(ss, seed=0):
    """Fill ``ss``'s buffers, displacements and reach with random values (codes -2..2, a quarter
    of the displacements on the quarter-pixel grid: tents and cells exactly on their edges)."""
    g = torch.Generator().manual_seed(seed)
    b, c, h, w = ss.shape
    ss._buf.copy_(torch.randn(ss._buf.shape, generator=g, dtype=ss.dtype))
    ss._buf[-1] = torch.randint(-2, 3, ss._buf[-1].shape, generator=g).to(ss.dtype)
    d = torch.rand(ss._disp.shape, generator=g, dtype=ss.dtype) * 6 - 3
    d[..., ::2, ::2] = torch.round(d[..., ::2, ::2] * 4) / 4
    ss._disp.copy_(d)
    ss._reach.copy_(torch.rand(ss._reach.shape, generator=g) < 0.8)
    return g


def reference_reconstruct(ss, targets, allowed, free=None):
    """Tent reconstruction as first written: all four buffers and fields, one gather, bool masks."""
    b, c, h, w = ss.shape
    t = len(targets)
    buf = ss._buf.permute(1, 2, 0, 3, 4)  # (B, 4, 2C+2, H, W)
    off = ss._offsets.view(1, 1, 4, 2, 1, 1)
    base = ss._centres[:, None, None] + ss._offsets[targets].view(1, t, 1, 2, 1, 1)
    z = base + ss._disp[:, None] - off
    cell = torch.floor(z)
    u = z - cell - 0.5
    tent = (1.0 - u.abs() / FINE_SPACING).prod(3, keepdim=True)
    lim = torch.tensor([w - 1, h - 1], dtype=ss.dtype).view(1, 1, 1, 2, 1, 1)
    inside = ((cell >= 0) & (cell <= lim)).all(3, keepdim=True)
    ci = torch.minimum(cell.clamp_min(0), lim).to(torch.int64)
    idx = ((torch.arange(4) * (h * w)).view(1, 1, 4, 1, 1) + ci[:, :, :, 1] * w + ci[:, :, :, 0]).reshape(b, 1, -1)
    nc = buf.shape[2]
    src = buf.transpose(1, 2).reshape(b, nc, -1)
    got = torch.gather(src, 2, idx.expand(b, nc, idx.shape[2])).reshape(b, nc, t, 4, 1, h, w)
    got = got.permute(0, 2, 3, 1, 4, 5, 6)[:, :, :, :, 0]  # (B, T, 4, 2C+2, H, W)
    code = got[:, :, :, -1:]
    match = (code == allowed[:, None, None]).any(3, keepdim=True)
    ok = ss._reach[:, None] & inside & (code != UNWRITTEN) & (match if free is None else match | free[:, None])
    wk = torch.where(ok, tent, 0.0)
    wsum = wk.sum(2)
    valid = wsum >= MIN_TENT_WEIGHT
    out = torch.where(valid, (got[:, :, :, :-1] * wk).sum(2) / torch.where(valid, wsum, 1.0), 0.0)
    return out, valid[:, :, 0]  # (B, T, 2C+1, H, W), (B, T, H, W)


@pytest.mark.parametrize("band", [None, 250])
def test_reconstruct_matches_reference(monkeypatch, band):
    if band is not None:  # many bands, the last overlapping the one before
        monkeypatch.setattr(supersample, "BAND_PIXELS", band)
    ss = allocated(AmortizedSupersampler(dtype=torch.float64), (2, 2, 13, 11))
    g = random_state(ss)
    b, c, h, w = ss.shape
    allowed = torch.randint(-1, 3, (b, 2, h, w), generator=g).double()
    allowed[:, 1][torch.rand(b, h, w, generator=g) < 0.7] = NO_ID
    free = torch.rand(b, 4, 1, h, w, generator=g) < 0.5
    for k in range(4):
        fields, valid = ss._reconstruct([k], [0, 1, 2, 3], 2 * c + 1, allowed)
        want, want_valid = reference_reconstruct(ss, [k], allowed)
        assert torch.equal(valid, want_valid)
        assert_close(fields.permute(1, 2, 0, 3, 4), want)
        # the output reads only the other three buffers: the updated one (displacement 0,
        # reachable, written) sits on the tent zeros of their positions
        ss._disp[:, k] = 0.0
        ss._reach[:, k] = True
        ss._buf[-1, :, k] = torch.randint(-1, 3, (b, h, w), generator=g).double()
        others = [j for j in range(4) if j != k]
        values, valid = ss._reconstruct(others, others, c, allowed, free)
        want, want_valid = reference_reconstruct(ss, others, allowed, free)
        assert torch.equal(valid, want_valid)
        assert_close(values.permute(1, 2, 0, 3, 4), want[:, :, :c])


def test_allowed_codes_are_the_neighbourhood_set():
    b, h, w = 2, 9, 12
    ss = allocated(AmortizedSupersampler(dtype=torch.float64), (b, 1, h, w))
    g = torch.Generator().manual_seed(1)
    ids = torch.randint(-1, 4, (b, 1, h, w), generator=g).double()
    motion = torch.randint(0, 3, (b, 2, h, w), generator=g).double() * 0.08  # steps of 0.08: alike or not
    motion[0, 0, 4, 5], motion[1, 1, 0, 0] = float("nan"), float("inf")
    got = ss._allowed_codes(ids, motion)
    most = 0
    for i in range(b):
        for y in range(h):
            for x in range(w):
                want = {float(ids[i, 0, y + dy, x + dx])
                        for dy in (-1, 0, 1) for dx in (-1, 0, 1)
                        if 0 <= y + dy < h and 0 <= x + dx < w and
                        float((motion[i, :, y + dy, x + dx] - motion[i, :, y, x]).abs().max()) <= MIX_MOTION_TOLERANCE}
                have = {float(v) for v in got[i, :, y, x] if float(v) != NO_ID}
                assert have == want, (i, y, x)
                assert float(got[i, 0, y, x]) == (float(ids[i, 0, y, x]) if want else NO_ID)
                most = max(most, len(want))
    assert got.shape == (b, most, h, w) and most >= 3  # a few pixels see three objects


@pytest.mark.parametrize("compiled", [False, True])
def test_still_frame_has_no_cover(compiled):
    """The update skips the silhouette cover on a still frame (is_static): there every neighbour moves alike, so
    each pixel's allowed codes name all its neighbours' and the cover finds no lender. Checked on a random state:
    the cover leaves its outputs as they were."""
    from tctorch.core import kernels
    from tctorch.core.reproject import STATIC_MOTION_TOLERANCE

    assert 2 * STATIC_MOTION_TOLERANCE <= MIX_MOTION_TOLERANCE  # two still pixels always move alike
    b, c, h, w = 2, 3, 9, 12
    ss = allocated(AmortizedSupersampler(dtype=torch.float64), (b, c, h, w))
    g = random_state(ss, seed=4)
    ids = torch.randint(-1, 4, (b, 1, h, w), generator=g).double()  # -1: background
    motion = (torch.rand(b, 2, h, w, generator=g, dtype=torch.float64) * 2 - 1) * STATIC_MOTION_TOLERANCE
    hit = ids >= 0
    was = kernels.set_enabled(compiled)
    try:
        allowed = ss._allowed_codes(ids, motion)
        others = [1, 2, 3]
        rj = torch.rand(b, 3, c, h, w, generator=g, dtype=torch.float64)
        vj = torch.rand(b, 3, h, w, generator=g) < 0.5
        want_rj, want_vj = rj.clone(), vj.clone()
        ss._intact = ss._reach & hit[:, None]
        ss._cover(others, allowed, ids, hit, rj, vj)
    finally:
        kernels.set_enabled(was)
    assert torch.equal(rj, want_rj) and torch.equal(vj, want_vj)
    # the same state with one object moving: the cover has lenders (the test can fail)
    moved = motion.clone()
    moved[:, 0][ids[:, 0] == 2] = 1.0
    rj2, vj2 = want_rj.clone(), want_vj.clone()
    ss._cover(others, ss._allowed_codes(ids, moved), ids, hit, rj2, vj2)
    assert not (torch.equal(rj2, want_rj) and torch.equal(vj2, want_vj))


def test_repair_matches_reference():
    b, h, w = 2, 10, 9
    ss = allocated(AmortizedSupersampler(dtype=torch.float64), (b, 1, h, w))
    g = random_state(ss, seed=2)
    ids = torch.randint(0, 3, (b, 1, h, w), generator=g).double()
    motion = torch.randint(0, 3, (b, 2, h, w), generator=g).double() * 0.08
    ok = torch.rand(b, 4, 1, h, w, generator=g) < 0.6
    ok[:, 3] = False  # a buffer with no intact chain lends nothing
    disp = ss._disp.clone()
    want_disp, want_ok = disp.clone(), ok.clone()
    for (dy, dx) in ((-1, 0), (0, -1), (0, 1), (1, 0), (-1, -1), (-1, 1), (1, -1), (1, 1)):  # first lender wins
        for i in range(b):
            for y in range(h):
                for x in range(w):
                    ny, nx = y + dy, x + dx
                    if not (0 <= ny < h and 0 <= nx < w) or float(ids[i, 0, ny, nx]) != float(ids[i, 0, y, x]):
                        continue
                    if float((motion[i, :, ny, nx] - motion[i, :, y, x]).abs().max()) > MIX_MOTION_TOLERANCE:
                        continue
                    for k in range(4):
                        if not want_ok[i, k, 0, y, x] and ok[i, k, 0, ny, nx]:
                            want_disp[i, k, :, y, x] = disp[i, k, :, ny, nx]
                            want_ok[i, k, 0, y, x] = True
    ss._repair(disp, ok, ids, motion)
    assert torch.equal(ok, want_ok) and torch.equal(disp, want_disp)


# ----------------------------------------------------------------------------------- bad input
def test_settings_validation():
    for kw, match in ((dict(alpha=0.0), "alpha"), (dict(alpha=1.5), "alpha"), (dict(max_length=0.5), "max_length"),
                      (dict(blur_tolerance=0.0), "blur_tolerance"), (dict(signal_tolerance=-1.0), "signal_tolerance"),
                      (dict(signal_radius=-1), "signal_radius"),
                      (dict(signal_sigma=float("inf")), "signal_sigma"), (dict(signal_sigma=True), "signal_sigma"),
                      (dict(signal_tolerance=float("inf")), "signal_tolerance"), (dict(dilate=1), "dilate"),
                      (dict(quadrant_jitter=2.0), "quadrant_jitter"), (dict(reproject=None), "reproject")):
        with pytest.raises(SettingsError, match=match):
            SupersampleSettings(**kw)
    acc = SupersampleSettings(blur_tolerance=0.05).accumulate_settings()
    assert acc.blur_tolerance == pytest.approx(0.05 / FINE_SPACING ** 2) and acc.moments is True
    assert SupersampleSettings(blur_tolerance=None).accumulate_settings().blur_tolerance is None
    with pytest.raises(SettingsError, match="unknown field"):
        AmortizedSupersampler(alhpa=0.1)
    with pytest.raises(SettingsError, match="not both"):
        AmortizedSupersampler(settings=SupersampleSettings(), alpha=0.1)
    with pytest.raises(TypeError):  # the shape comes from the first sample, not from the constructor
        AmortizedSupersampler(3, H, W)
    with pytest.raises(DTypeError, match="dtype"):
        AmortizedSupersampler(dtype=torch.float16)


def test_update_bad_input():
    scene, cam = static_view()
    c = cam.with_jitter(subpixel_jitter(0))
    gb = scene.render(c, 0.0, prev=(cam, 0.0))
    s = shade(gb).float()
    ss = AmortizedSupersampler()
    frame = Frame(gb, c)
    with pytest.raises(ShapeError, match="sample"):
        ss.update(frame, s[..., :-1])
    with pytest.raises(ShapeError, match="sample"):
        ss.update(frame, s[:, :0])
    with pytest.raises(ShapeError, match="sample"):
        ss.update(frame, s[0])
    with pytest.raises(DTypeError, match="sample"):
        ss.update(frame, s.int())
    with pytest.raises(DTypeError, match="Frame"):
        ss.update(gb, s)
    with pytest.raises(ShapeError, match=r"gbuffer: expected \(B, H, W\)"):
        ss.update(Frame(GBuffer.cat([gb, gb])), s)
    with pytest.raises(SettingsError, match="'motion' layer"):
        ss.update(Frame(replace(gb, motion=None)), s)
    with pytest.raises(SettingsError, match="'depth' layer"):
        ss.update(Frame(replace(gb, depth=None)), s)
    assert ss.frames == 0 and ss.shape is None and ss.buffers is None  # rejected calls change nothing
    stream = FrameStream()
    ss.update(stream.next(gb, c), s)
    # a miss test whose layers are missing is reported by the reprojection
    with pytest.raises(SettingsError, match="prev_depth"):
        ss.update(stream.next(replace(gb, prev_depth=None)), s)


# ------------------------------------------------------------------------- the frame protocol
def frames_of(scene, cam_at, jitters, time_at=lambda t: 0.0):
    """``[(gbuffer, camera, sample)]`` of frames ``t`` rendered with ``jitters[t]``."""
    out = []
    for t, j in enumerate(jitters):
        c = cam_at(t).with_jitter(j)
        gb = scene.render(c, time_at(t), prev=(cam_at(t - 1), time_at(t - 1)), dtype=torch.float64)
        out.append((gb, c, shade(gb)))
    return out


def test_cut_and_skipped_frame_restart_the_buffers():
    """A cut, or a frame whose previous is not the last one updated, empties the buffers (the jitter
    schedule goes on: those frames were rendered with it); reset() restarts the schedule too."""
    scene = default_scene(moving=True)

    def cam_at(t):
        return camera_at((0.04 * t, -0.5, 0.03 * t), (0.0, 0.5, 6.0), W, H)

    jitters = [subpixel_jitter(t, 1.0) for t in range(8)]
    seq = frames_of(scene, cam_at, jitters, lambda t: 0.1 * t)
    ss, stream = AmortizedSupersampler(dtype=torch.float64), FrameStream()
    outs = [ss.update(stream.next(gb, c, cut=(t == 5)), x) for t, (gb, c, x) in enumerate(seq)]
    assert ss.frames == 3 and ss.next_jitter() == subpixel_jitter(8, 1.0)
    # after the cut: as a supersampler whose schedule starts at frame 5, fed frames 5.. alone
    fresh = AmortizedSupersampler(dtype=torch.float64)
    fresh._jitter_index = 5
    stream2 = FrameStream()
    for t in range(5, 8):
        gb, c, x = seq[t]
        assert torch.equal(fresh.update(stream2.next(gb, c), x), outs[t])
    assert torch.equal(outs[5], seq[5][2])  # the first frame after the cut is its sample
    # a skipped frame: frame 2 is processed by another technique only; frame 3's previous is frame 2
    ss2, stream3 = AmortizedSupersampler(dtype=torch.float64), FrameStream()
    for t in range(4):
        gb, c, x = seq[t]
        frame = stream3.next(gb, c)
        if t != 2:
            out = ss2.update(frame, x)
    assert ss2.frames == 1 and torch.equal(out, x)


def test_shape_is_set_by_the_first_sample_and_a_fresh_start_frees_it():
    scene, cam = static_view()
    ss, stream = AmortizedSupersampler(dtype=torch.float64), FrameStream()
    (gb, c, x), = frames_of(scene, lambda t: cam, [ss.next_jitter()])
    ss.update(stream.next(gb, c), x)
    assert ss.shape == (1, 3, H, W) and ss.buffers.shape == (1, 4, 3, H, W)
    with pytest.raises(ShapeError, match=r"reset\(\)"):  # fewer channels, the history going on
        ss.update(stream.next(gb, c), x[:, :2])
    assert ss.frames == 1
    # a cut (here a new stream) starts afresh as reset() does: another image size is fine, and the
    # jitter schedule goes on
    small = camera_at((0.0, -0.5, 0.0), (0.0, 0.5, 6.0), W // 2, H // 2)
    index = ss._jitter_index
    (g2, c2, bad), = frames_of(scene, lambda t, small=small: small, [ss.next_jitter()])
    out = ss.update(FrameStream().next(g2, c2), bad)
    assert ss.shape == (1, 3, H // 2, W // 2) and torch.equal(out, bad) and ss._jitter_index == index + 1
    ss.reset()
    ss.update(FrameStream().next(gb, c), x[:, :2])
    assert ss.shape == (1, 2, H, W) and ss.buffers.shape == (1, 4, 2, H, W)


def test_tent_matches_reconstruct():
    """The sparse tent of the silhouette cover (:meth:`_tent`, unnormalised) is the banded output
    reconstruction's at the pixels it is asked for."""
    ss = allocated(AmortizedSupersampler(dtype=torch.float64), (2, 2, 9, 7))
    g = random_state(ss, seed=3)
    b, c, h, w = ss.shape
    allowed = torch.randint(-1, 3, (b, 2, h, w), generator=g).double()
    allowed[:, 1][torch.rand(b, h, w, generator=g) < 0.7] = NO_ID
    free = torch.rand(b, 4, 1, h, w, generator=g) < 0.5
    others = [0, 1, 3]
    values, valid = ss._reconstruct(others, others, c, allowed, free)
    px = torch.arange(b * h * w)
    codes = allowed.view(b, 2, h * w)[px // (h * w), :, px % (h * w)]
    num, wsum = ss._tent(px, px, others, lambda code: (code[..., None] == codes[:, None, None]).any(-1),
                         ss._reach, free)
    ok = wsum >= MIN_TENT_WEIGHT
    got = num / wsum.clamp_min(MIN_TENT_WEIGHT) * ok  # (C, N, T)
    assert torch.equal(ok.T.reshape(3, b, h, w).transpose(0, 1), valid)
    assert_close(got.permute(2, 0, 1).reshape(3, c, b, h, w).permute(2, 0, 1, 3, 4), values.permute(1, 2, 0, 3, 4))


def moving_square_edges(cover: bool, speed: float, frames: int = 24):
    """A flat square (value 1) moving ``speed`` px/frame to the right over a background of 0, hit
    masks at the jittered sample positions; returns the mean error against the exact coverage over
    the partly covered pixels whose centre is outside the square (the last 8 frames)."""
    h, w, size, y0 = 14, 48, 8.0, 3.0
    ss, stream = AmortizedSupersampler(dtype=torch.float64, cover_silhouettes=cover), FrameStream()
    i = torch.arange(h, dtype=torch.float64).view(1, 1, h, 1)
    j = torch.arange(w, dtype=torch.float64).view(1, 1, 1, w)

    def overlap(a0, a1, b0, b1):
        return (torch.minimum(a1, torch.as_tensor(b1)) - torch.maximum(a0, torch.as_tensor(b0))).clamp_min(0.0)

    total, count = 0.0, 0
    for t in range(frames):
        x0 = 4.0 + speed * t
        jx, jy = ss.next_jitter()
        sx, sy = j + 0.5 + jx, i + 0.5 + jy
        sq = ((sx >= x0) & (sx < x0 + size) & (sy >= y0) & (sy < y0 + size)).expand(1, 1, h, w)
        depth = torch.where(sq, 2.0, float("inf")).double()
        motion = torch.zeros(1, 2, h, w, dtype=torch.float64)
        motion[:, 0] = torch.where(sq[:, 0], -speed, 0.0)
        normal = torch.where(sq, torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64).view(1, 3, 1, 1), 0.0)
        gb = GBuffer(hit=sq, depth=depth, prev_depth=depth, motion=motion, normal=normal,
                     object_id=torch.where(sq, 0, -1).int())
        out = ss.update(stream.next(gb), sq.double())
        cover_px = overlap(j, j + 1, x0, x0 + size) * overlap(i, i + 1, y0, y0 + size)
        cx, cy = j + 0.5, i + 0.5
        outside = ~((cx >= x0) & (cx < x0 + size) & (cy >= y0) & (cy < y0 + size))
        edge = (cover_px > 0) & outside
        if t >= frames - 8:  # (none at a frame where the square's edges fall on pixel edges)
            total += float((out - cover_px)[edge].sum())
            count += int(edge.sum())
    return total / count


@pytest.mark.parametrize("speed", [0.37, 0.8, 1.3])
def test_moving_silhouette_keeps_its_coverage(speed):
    """Background samples next to a moving object read its entries through its chain: the pixels it
    partly covers keep their coverage (without the cover they erode toward the background)."""
    with_cover = moving_square_edges(True, speed)
    without = moving_square_edges(False, speed)
    assert abs(with_cover) < 0.15
    assert abs(with_cover) < abs(without)


def test_cover_changes_nothing_held_still():
    """Held still, the object's entries lie outside the tent of a background pixel's targets."""
    scene, cam = static_view()
    outs = {}
    for cover in (True, False):
        outs[cover] = run(AmortizedSupersampler(cover_silhouettes=cover), scene, lambda t: cam, 12)[-1]
    assert torch.equal(outs[True], outs[False])
