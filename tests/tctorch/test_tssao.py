"""Tests of tctorch.techniques.tssao: temporal SSAO against analytic AO, invalidation, filter, the frame protocol."""

from __future__ import annotations

import math

import pytest
import torch
from test_ssao import _one_thread, corner_scene, corner_view  # noqa: F401 (_one_thread: an autouse fixture)

from tctorch import Camera, GBuffer
from tctorch.core.errors import DTypeError, SettingsError, ShapeError
from tctorch.core.frame import Frame, FrameStream
from tctorch.core.reproject import ReprojectSettings
from tctorch.techniques.ssao import prepare_frame, ssao
from tctorch.techniques.tssao import TemporalSSAO, TSSAOSettings, convergence_filter

from analytic import AnalyticScene, Plane, Sphere, camera_at
from conftest import assert_close


class Feed:
    """A :class:`TemporalSSAO` fed the frames of one :class:`FrameStream`: ``feed(gbuffer, camera, static)``
    is ``update(stream.next(gbuffer, camera, scene_static=static))``; other attributes are the technique's."""

    def __init__(self, technique: TemporalSSAO):
        self.technique, self.stream = technique, FrameStream()

    def __call__(self, gbuffer, camera, static=None):
        return self.technique.update(self.stream.next(gbuffer, camera, scene_static=static))

    def __getattr__(self, name):
        return getattr(self.technique, name)


# ------------------------------------------------------------------------------------ TSSAO
def corner_exact(gb, radius: float) -> torch.Tensor:
    """Analytic hemisphere/shell AO of every pixel of the corner scene, ``(H, W)`` float64."""
    pos, oid = gb.position[0].double(), gb.object_id[0, 0]
    c = (torch.where(oid == 0, 12.0 - pos[2], 1.0 - pos[1]) / radius).clamp(0.0, 1.0)  # floor / wall
    return torch.where(c < 1, (torch.acos(c) - c * (1 - c * c).clamp(min=0).sqrt()) / math.pi, 0.0)


def _rmse(a, b):
    return float(((a[0, 0].double() - b) ** 2).mean().sqrt())


def test_tssao_static_view_converges_below_ssao32():
    sc, cam, _ = corner_view()
    gb = sc.render(cam, 0.0, prev=(cam, 0.0))
    exact = corner_exact(gb, 1.0)
    ssao32 = _rmse(ssao(gb.depth, cam, gb.normal, samples=32, radius=1.0), exact)
    t = Feed(TemporalSSAO(samples=4, radius=1.0, normal="shading"))
    errs = [_rmse(t(gb, cam), exact) for _ in range(24)]
    raw = Feed(TemporalSSAO(samples=4, radius=1.0, normal="shading", filter=False))
    errs_raw = [_rmse(raw(gb, cam), exact) for _ in range(24)]
    # the accumulated estimate converges; the filter hides most of the start-up noise
    assert errs_raw[-1] < 0.6 * errs_raw[0] and sum(errs_raw[-4:]) < sum(errs_raw[4:8])
    assert errs[0] < 0.6 * errs_raw[0] and errs[-1] < errs[0]
    assert errs[-1] < ssao32 and errs_raw[-1] < ssao32
    assert float(t.samples.max()) == 4 * 24 and t.confidence is None  # static: no invalidation pass
    # without the filter the accumulated value is the running mean of the frames' samples
    u = Feed(TemporalSSAO(samples=4, radius=1.0, normal="shading", filter=False))
    frames = [u(gb, cam) for _ in range(3)]
    mean3 = sum(ssao(gb.depth, cam, gb.normal, samples=4, radius=1.0, frame=f) for f in range(3)) / 3
    assert_close(frames[-1], mean3, scale=10.0)
    assert_close(u.ao, mean3, scale=10.0)


@pytest.mark.parametrize("variant", ["hemisphere", "sphere"])
def test_tssao_open_plane_with_moving_camera(variant):
    sc = AnalyticScene([Plane((0.0, 1.0, 0.0), (0.0, -1.0, 0.0), 0)])
    t = Feed(TemporalSSAO(samples=4, radius=0.7, variant=variant, normal="shading"))
    prev = None
    for f in range(5):
        cam = camera_at((0.1 * f, -2.0, 0.05 * f), (0.0, 1.0, 9.0), width=40, height=30)
        gb = sc.render(cam, 0.0, prev=(prev or cam, 0.0))
        ao = t(gb, cam)
        assert torch.isfinite(ao).all() and float(ao.abs().max()) == 0.0
        prev = cam
    assert t.confidence is None  # only the camera moved: the invalidation pass was skipped


def _moving_sphere_run(velocity, frames_still=4, frames_moving=2, **kw):
    """Floor + a sphere resting near it; a fixed camera; the sphere still, then moving along x."""
    sc = AnalyticScene([Plane((0.0, 1.0, 0.0), (0.0, -1.0, 0.0), 0),
                        Sphere((0.0, 0.55, 10.0), 0.4, 1, velocity=velocity)])
    cam = camera_at((0.0, -2.0, 6.5), (0.0, 1.0, 10.0), width=64, height=48)
    t = Feed(TemporalSSAO(samples=4, radius=0.5, normal="shading", **kw))
    times = [0.0] * frames_still + [0.5 * (i + 1) for i in range(frames_moving)]
    prev_t = times[0]
    gbs = []
    for time in times:
        gbs.append(sc.render(cam, time, prev=(cam, prev_t)))
        t(gbs[-1], cam)
        prev_t = time
    return sc, cam, gbs, t, times


def test_tssao_invalidation_near_moving_object_only():
    sc, cam, gbs, t, times = _moving_sphere_run((0.4, 0.0, 0.0))
    gb = gbs[-1]
    n = t.samples[0, 0]
    assert t.confidence is not None  # object motion detected: invalidation ran
    pos = gb.position[0].double()
    floor = gb.object_id[0, 0] == 0
    r, rho = 0.5, 0.4
    dists = []
    for time in times[-2:]:
        c = torch.tensor([0.4 * time, 0.55, 10.0], dtype=torch.float64)
        dists.append((pos - c[:, None, None]).norm(dim=0) - rho)
    near = floor & (torch.minimum(*dists) < 0.5 * r)
    # far: > 3 R from the sphere in the world, and > 10 px from its image in both frames (the
    # samples' footprint, ~5 px, plus the invalidation's 5x5 neighbourhood; screen-space AO
    # does see a foreground object within its footprint, e.g. the floor just behind the sphere)
    seen = torch.stack([g.object_id[0, 0] == 1 for g in gbs[-2:]]).any(0).float()[None, None]
    close_on_screen = torch.nn.functional.max_pool2d(seen, 21, 1, 10)[0, 0] > 0
    far = floor & (torch.minimum(*dists) > 3.0 * r) & ~close_on_screen
    full = 4.0 * len(times)
    assert near.sum() > 10 and far.sum() > 100
    assert float(n[near].mean()) < 0.5 * full  # reset (smoothly) in the neighbourhood
    assert float(n[far].min()) == full  # untouched far away
    conf = t.confidence[0, 0]
    assert float(conf[far].min()) == 1.0 and float(conf[near].min()) == 0.0


def test_tssao_still_object_is_static_and_flag_skips():
    sc, cam, gbs, t, _ = _moving_sphere_run((0.4, 0.0, 0.0), frames_still=3, frames_moving=0)
    assert t.confidence is None and float(t.samples.min()) == 12.0
    # static=True skips the pass even though the object moves; static=False forces it
    for flag, ran in ((True, False), (False, True)):
        sc, cam, gbs, t, _ = _moving_sphere_run((0.4, 0.0, 0.0), frames_still=2, frames_moving=1)
        gb2 = sc.render(cam, 1.0, prev=(cam, 0.5))
        t(gb2, cam, static=flag)
        assert (t.confidence is not None) == ran
    sc, cam, gbs, t, _ = _moving_sphere_run((0.4, 0.0, 0.0), frames_moving=1, invalidation=False)
    assert t.confidence is None


def test_tssao_reset_and_camera_only_motion_without_motion_layer():
    sc, cam, gb = corner_view(32, 24)
    t = Feed(TemporalSSAO(samples=4, radius=1.0, normal="shading"))
    plain = GBuffer(hit=gb.hit, depth=gb.depth, normal=gb.normal, object_id=gb.object_id)
    for _ in range(3):
        t(plain, cam)  # motion/prev_depth derived from the (equal) cameras
    assert float(t.samples.min()) == 12.0
    t.reset()
    assert t.samples is None and t.ao is None and t.frames == 0
    t(plain, cam)
    assert float(t.samples.max()) == 4.0


def test_convergence_filter_keeps_edges_and_converged_pixels():
    sc = AnalyticScene([Plane((0.0, 0.0, 12.0), (0.0, 0.0, -1.0), 0), Sphere((0.0, 0.0, 8.0), 1.5, 1)])
    cam = camera_at((0.0, 0.0, 0.0), (0.0, 0.0, 10.0), width=64, height=48)
    gb = sc.render(cam, 0.0)
    s = TSSAOSettings(samples=4, radius=1.0, filter_radius=4.0, filter_samples=64)
    fr = prepare_frame(gb.depth, cam, gb.normal)
    g = torch.Generator().manual_seed(0)
    on_sphere = gb.object_id == 1
    ao = torch.where(on_sphere, 0.8, 0.2) + 0.1 * torch.randn(gb.depth.shape, generator=g)
    n = torch.full_like(ao, 4.0)
    out = convergence_filter(fr, ao, n, s)
    # no blur across the silhouette: each side keeps its own level
    inner = on_sphere[0, 0] & (torch.nn.functional.max_pool2d((~on_sphere).float(), 5, 1, 2)[0, 0] == 0)
    assert abs(float(out[0, 0][on_sphere[0, 0]].mean()) - 0.8) < 0.02
    assert abs(float(out[0, 0][~on_sphere[0, 0]].mean()) - 0.2) < 0.02
    assert float(out[0, 0][inner].std()) < 0.5 * float(ao[0, 0][inner].std())  # the noise is smoothed
    # converged pixels are left alone
    n2 = torch.where(on_sphere, 64.0, 4.0)
    out2 = convergence_filter(fr, ao, n2, s)
    assert torch.equal(out2[on_sphere], ao[on_sphere])
    assert not torch.equal(out2[~on_sphere], ao[~on_sphere])


def test_tssao_bad_input():
    sc, cam, gb = corner_view(16, 12)
    t = TemporalSSAO(samples=4)
    with pytest.raises(DTypeError):
        t.update(gb.depth)
    with pytest.raises(SettingsError):
        t.update(Frame(GBuffer(hit=gb.hit), cam))
    with pytest.raises(SettingsError, match="camera"):
        t.update(Frame(gb))
    with pytest.raises(SettingsError):
        FrameStream().next(gb, cam, scene_static="yes")
    with pytest.raises(SettingsError):
        TemporalSSAO(normal="geometric").update(Frame(GBuffer(hit=gb.hit, depth=gb.depth), cam))
    with pytest.raises(ShapeError):
        t.update(Frame(gb, corner_view(8, 6)[1]))
    assert t.frames == 0 and t.samples is None  # rejected calls change nothing
    t.update(FrameStream().next(gb, cam))
    for kw in (dict(samples=8, max_samples=4), dict(normal="bent"), dict(reproject={"depth": False}),
               dict(filter="yes"), dict(invalidation_threshold=0.0), dict(filter_radius=-1.0),
               dict(samples=0), dict(tile=0), dict(speed=1)):
        with pytest.raises(SettingsError):
            TemporalSSAO(**kw)
    with pytest.raises(SettingsError, match="not both"):  # the frame protocol: settings or keywords
        TemporalSSAO(TSSAOSettings(samples=6), radius=2.0)
    assert TemporalSSAO(TSSAOSettings(samples=6)).settings.samples == 6


def test_tssao_shape_is_kept_until_a_fresh_start():
    sc, cam, gb = corner_view(16, 12)
    _, small_cam, small = corner_view(8, 6)
    t, stream = TemporalSSAO(samples=4), FrameStream()
    t.update(stream.next(gb, cam))
    with pytest.raises(ShapeError, match=r"reset\(\)"):  # linked to the history
        t.update(stream.next(small, small_cam))
    assert t.frames == 1 and t.samples.shape == (1, 1, 12, 16)
    # a cut (a new stream) starts afresh as reset() does: another size is fine
    assert t.update(FrameStream().next(small, small_cam)).shape == (1, 1, 6, 8) and t.frames == 1
    t.reset()
    assert t.update(FrameStream().next(gb, cam)).shape == (1, 1, 12, 16) and t.frames == 1


def _orbit_frames(n=5, **layers):
    """``[(gbuffer, camera)]``: the corner seen by a camera moving sideways, G-buffers with motion."""
    sc = corner_scene()
    cams = [camera_at((0.06 * f, -1.5, 8.5), (0.0, 1.0, 11.5), width=32, height=24) for f in range(n)]
    return [(sc.render(c, 0.0, prev=(cams[max(f - 1, 0)], 0.0)), c) for f, c in enumerate(cams)]


def test_tssao_cut_and_skipped_frame_restart():
    """After a cut, or a frame the technique did not process, it starts afresh: the same output as
    a new TemporalSSAO given the frames from there on (the Halton index restarts with the history)."""
    seq = _orbit_frames()

    def make():
        return TemporalSSAO(samples=4, radius=1.0, normal="shading")

    t, stream = make(), FrameStream()
    outs = [t.update(stream.next(g, c, cut=(f == 3))) for f, (g, c) in enumerate(seq)]
    assert t.frames == 2
    fresh, stream2 = make(), FrameStream()
    for f in (3, 4):
        assert torch.equal(fresh.update(stream2.next(*seq[f])), outs[f])
    # skipped: frame 2 goes past this technique (another one processes it)
    t2, stream3 = make(), FrameStream()
    for f, (g, c) in enumerate(seq[:4]):
        frame = stream3.next(g, c)
        if f != 2:
            out = t2.update(frame)
    assert t2.frames == 1 and float(t2.samples.max()) == 4.0
    assert torch.equal(out, make().update(Frame(*seq[3])))


def test_tssao_shares_the_frame_taps_and_prepared_depth(monkeypatch):
    """Two techniques on one frame: one set of taps (Frame.taps, the same object) and one prepared
    depth buffer per normal layer; with camera-derived motion TSSAO makes its own taps."""
    from tctorch.core import frame as frame_module
    from tctorch.core.frame import TemporalTechnique
    from tctorch.techniques import tssao

    calls = {"taps": 0, "prepare": 0}
    used = []
    real_taps, real_prepare = frame_module.reprojection_taps, tssao.prepare_frame
    real_fetch = tssao.reproject_accumulation

    def counting_taps(*a, **k):
        calls["taps"] += 1
        return real_taps(*a, **k)

    def counting_prepare(*a, **k):
        calls["prepare"] += 1
        return real_prepare(*a, **k)

    def recording_fetch(state, taps):
        used.append(taps)
        return real_fetch(state, taps)

    monkeypatch.setattr(frame_module, "reprojection_taps", counting_taps)
    monkeypatch.setattr(tssao, "prepare_frame", counting_prepare)
    monkeypatch.setattr(tssao, "reproject_accumulation", recording_fetch)

    class TapsReader(TemporalTechnique):  # the smallest other technique: reads the frame's taps
        settings_class = ReprojectSettings

        def _reset_history(self):
            pass

        def _step(self, frame, previous):
            return frame.taps(self.settings)

    a = TemporalSSAO(samples=4, radius=1.0, normal="shading")
    b = TemporalSSAO(samples=2, radius=0.5, normal="shading")  # other sampler settings, the same taps
    other, stream = TapsReader(), FrameStream()
    for f, (g, c) in enumerate(_orbit_frames(3)):
        frame = stream.next(g, c)
        a.update(frame)
        b.update(frame)
        theirs = other.update(frame)
        if f > 0:
            assert used[-1] is used[-2] is theirs is frame.taps(ReprojectSettings())
    assert calls == {"taps": 2, "prepare": 3}  # per frame pair once; per frame once
    # without motion layers the taps come from the cameras: TSSAO's own, not the frame's
    c = TemporalSSAO(samples=4, radius=1.0, normal="shading")
    stream = FrameStream()
    for g, cam in _orbit_frames(2):
        frame = stream.next(GBuffer(hit=g.hit, depth=g.depth, normal=g.normal, object_id=g.object_id), cam)
        c.update(frame)
    assert not frame.known(("taps", ReprojectSettings())) and calls["taps"] == 2
    assert float(c.samples.max()) == 8.0


def test_tssao_batch_equals_single_views_and_float64():
    sc = corner_scene()
    cams = [camera_at((0.0, -1.5, 8.5), (0.0, 1.0, 11.5), width=32, height=24),
            camera_at((0.3, -1.2, 8.0), (0.0, 1.0, 11.5), width=32, height=24)]
    moved = [camera_at((0.05, -1.5, 8.5), (0.0, 1.0, 11.5), width=32, height=24),
             camera_at((0.35, -1.2, 8.0), (0.0, 1.0, 11.5), width=32, height=24)]
    singles = [Feed(TemporalSSAO(samples=4, radius=1.0, normal="shading")) for _ in cams]
    both = Feed(TemporalSSAO(samples=4, radius=1.0, normal="shading"))
    both64 = Feed(TemporalSSAO(samples=4, radius=1.0, normal="shading"))
    for step in range(3):
        now = cams if step < 2 else moved
        before = cams
        gbs = [sc.render(c, 0.0, prev=(p, 0.0)) for c, p in zip(now, before)]
        outs = [t(g, c) for t, g, c in zip(singles, gbs, now)]
        gb = GBuffer.cat(gbs)
        out = both(gb, Camera.stack(now))
        out64 = both64(gb.to(dtype=torch.float64), Camera.stack(now))
        assert_close(out, torch.cat(outs), scale=10.0)
        assert out64.dtype == torch.float64 and float((out64 - out.double()).abs().mean()) < 0.01


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_tssao_compiled_sampler_is_the_torch_path(isa, dtype, monkeypatch):
    """TemporalSSAO draws its samples through ssao.occluded: with the compiled sampler its AO, history and
    counts are those of the torch loop, frame for frame (moving camera, then held still), every ISA."""
    from tctorch.core import kernels

    if not kernels.available():
        pytest.skip("the compiled kernels are not built")
    frames = _orbit_frames(4)
    frames = [(g.to(dtype=dtype), c) for g, c in frames] + [(frames[-1][0].to(dtype=dtype), frames[-1][1])]
    calls = []
    real = kernels.ssao_occluded
    monkeypatch.setattr(kernels, "ssao_occluded", lambda *a, **k: calls.append(real(*a, **k)) or calls[-1])
    runs = []
    for on in (False, True):
        old = kernels.set_enabled(on)
        try:
            t = Feed(TemporalSSAO(samples=4, radius=1.0, normal="shading", max_samples=12))
            runs.append([(t(g, c).clone(), t.ao.clone(), t.samples.clone()) for g, c in frames])
        finally:
            kernels.set_enabled(old)
    assert len(calls) == len(frames) and all(calls)
    for a, b in zip(*runs):
        assert a[0].dtype == dtype and all(torch.equal(x, y) for x, y in zip(a, b))
    assert float(runs[1][-1][2].max()) == 12.0  # the history accumulated


def test_batch_element_is_independent_of_the_others_static_reuse():
    """A still element batched with a panning one: its AO equals its own run frame by frame, with the
    static reuse on (the batch's taps are not the identity; the still element decides alone whether its
    capped pixels keep their AO), and the panning element's equals its own too."""
    from tctorch.core.reproject import identity_elements

    h, w = 24, 32
    cam = Camera.from_fov(60.0, w, h)
    z = torch.full((1, 1, h, w), 4.0)
    z[..., 8:16, 10:20] = 3.0

    def gb(motion):
        return GBuffer(hit=torch.ones_like(z, dtype=torch.bool), depth=z, prev_depth=z, motion=motion)

    still, moving = gb(torch.zeros(1, 2, h, w)), gb(torch.full((1, 2, h, w), 0.5))

    def run(frames):
        s = FrameStream()
        t = TemporalSSAO(samples=8, max_samples=16, normal="depth",
                         reproject=ReprojectSettings(normal=False, object_id=False))
        out = [t.update(s.next(g, c)).clone() for g, c in frames]
        return out, t.reused

    alone, reused = run([(still, cam)] * 6)
    assert reused > 0  # the still element alone reached its cap and kept its pixels
    other, _ = run([(moving, cam)] * 6)
    batch, _ = run([(GBuffer.cat([still, moving]), Camera.stack([cam, cam]))] * 6)
    for a, o, b in zip(alone, other, batch):
        assert torch.equal(b[:1], a) and torch.equal(b[1:], o)
    both = Camera.stack([cam, cam.with_jitter([0.25, 0.0])])
    m = torch.cat((torch.zeros(1, 2, h, w), torch.zeros(1, 2, h, w)))
    m[1, 0, 3, 4] = float("nan")
    assert identity_elements(m, both, Camera.stack([cam, cam])).tolist() == [True, False]
    assert identity_elements(m[:1], cam, cam).tolist() == [True]
    assert identity_elements(m[:1], cam, cam.with_jitter([0.1, 0.0])).tolist() == [False]


def test_static_reuse_holds_for_a_jittered_still_camera():
    """A still camera whose jitter changes every frame (a TAA / supersampling schedule) is no identity pair
    (its taps are the general ones at zero motion), yet nothing moved: capped pixels keep their AO."""
    from tctorch.core.camera import halton_jitter

    sc, cam, _ = corner_view(32, 24)
    cams = [cam.with_jitter(list(halton_jitter(k))) for k in range(8)]
    frames = [(sc.render(c, 0.0, prev=(cams[max(k - 1, 0)], 0.0)), c) for k, c in enumerate(cams)]
    t, stream = TemporalSSAO(samples=8, max_samples=16), FrameStream()
    reused = []
    for g, c in frames:
        frame = stream.next(g, c, scene_static=True)
        t.update(frame)
        if frame.previous is not None:
            assert not frame.taps(t.settings.reproject).identity
        reused.append(t.reused)
    assert reused[0] == 0 and reused[-1] > 0.5 * int(frames[-1][0].hit.sum())


def test_tssao_batch_of_unequal_hit_counts_keeps_the_first_pixel():
    """As ssao's test: the element with fewer hit pixels keeps pixel 0's AO in a batch, frame after frame."""
    g = torch.Generator().manual_seed(1)
    cam = Camera.from_fov(60.0, 16, 12)
    z = 3.0 + torch.rand(2, 1, 12, 16, generator=g)
    z[1, :, -3:, :] = float("inf")
    hit = torch.isfinite(z)
    gbs = [GBuffer(hit=hit[k:k + 1], depth=z[k:k + 1], prev_depth=z[k:k + 1], motion=torch.zeros(1, 2, 12, 16))
           for k in range(2)]
    singles = [Feed(TemporalSSAO(samples=4, normal="depth", reproject=ReprojectSettings(normal=False, object_id=False)))
               for _ in gbs]
    both = Feed(TemporalSSAO(samples=4, normal="depth", reproject=ReprojectSettings(normal=False, object_id=False)))
    for _ in range(3):
        outs = [t(gb, cam) for t, gb in zip(singles, gbs)]
        out = both(GBuffer.cat(gbs), Camera.stack([cam, cam]))
        assert float(outs[1][0, 0, 0, 0]) > 0
        assert torch.equal(out, torch.cat(outs))
