"""Tests of tctorch.core.frame: Frame (taps once per settings, memo), FrameStream, TemporalTechnique."""

from __future__ import annotations

from dataclasses import dataclass

import pytest
import torch

from tctorch import Frame, FrameStream, GBuffer, TemporalTechnique
from tctorch.core.errors import DTypeError, SettingsError, StaleInputError
from tctorch.core.reproject import ReprojectSettings, reprojection_taps

from analytic import camera_at, default_scene


def _gbuffers(n=3, w=16, h=12):
    sc = default_scene()
    cams = [camera_at((0.1 * k, -1.0, 0.05 * k), (0.1 * k, 0.0, 8.0), w, h) for k in range(n)]
    gbs = [sc.render(cams[0], 0.0)] + [sc.render(cams[k], float(k), prev=(cams[k - 1], k - 1.0)) for k in range(1, n)]
    return cams, gbs


def _flat(h=2, w=3):
    return GBuffer(hit=torch.ones(1, 1, h, w, dtype=torch.bool), motion=torch.zeros(1, 2, h, w))


# ------------------------------------------------------------------------------- Frame
def test_frame_validates_its_inputs():
    gb = _flat()
    with pytest.raises(DTypeError):
        Frame(gb.hit)
    with pytest.raises(DTypeError):
        Frame(gb, camera="cam")
    with pytest.raises(DTypeError):
        Frame(gb, previous=gb)
    with pytest.raises(SettingsError):
        Frame(gb, scene_static=1)
    f = Frame(gb, index=4, scene_static=True)
    assert f.shape == (1, 2, 3) and f.index == 4 and f.scene_static and f.previous is None
    assert "index=4" in repr(f)


def test_frame_taps_once_per_settings():
    cams, gbs = _gbuffers(2)
    f0 = Frame(gbs[0], cams[0])
    assert f0.taps() is None  # no previous frame
    f1 = f0.next(gbs[1], cams[1])
    assert f1.previous is f0 and f1.index == 1
    t = f1.taps()
    assert f1.taps() is t and f1.taps(ReprojectSettings()) is t  # equal settings share one set
    ref = reprojection_taps(gbs[1], gbs[0], ReprojectSettings(), cams[1], cams[0])
    assert torch.equal(t.valid, ref.valid) and torch.equal(t.index, ref.index) and torch.equal(t.weight, ref.weight)
    near = f1.taps(ReprojectSettings(filter="nearest"))
    assert near is not t and near.index.shape[1] == 1
    with pytest.raises(DTypeError):
        f1.taps("bilinear")


def test_frame_memo_remember_known():
    f = Frame(_flat())
    calls = []
    assert not f.known("x")
    assert f.memo("x", lambda: calls.append(1) or 7) == 7
    assert f.memo("x", lambda: calls.append(1) or 8) == 7 and calls == [1]
    f.remember(("y", 2), "v")
    assert f.known(("y", 2)) and f.memo(("y", 2), lambda: None) == "v"


def test_frame_detects_in_place_changes():
    gb = _flat()
    f = Frame(gb)
    f.check_unchanged()
    gb.motion.add_(1.0)
    with pytest.raises(StaleInputError, match="motion"):
        f.check_unchanged()
    with pytest.raises(StaleInputError):
        f.next(_flat())


# ------------------------------------------------------------------------------- FrameStream
def test_stream_links_cuts_and_resets():
    stream = FrameStream()
    f0 = stream.next(_flat())
    f1 = stream.next(_flat())
    f2 = stream.next(_flat())
    assert (f0.index, f1.index, f2.index) == (0, 1, 2)
    assert f2.previous is f1 and f1.previous is None  # only the last two stay referenced
    f3 = stream.next(_flat(), cut=True)
    assert f3.previous is None and f3.index == 3 and f2.previous is None
    assert stream.next(_flat()).previous is f3
    stream.reset()
    f0b = stream.next(_flat())
    assert f0b.previous is None and f0b.index == 0
    with pytest.raises(DTypeError):
        stream.next(_flat().hit)
    with pytest.raises(SettingsError):
        stream.next(_flat(), cut=1)
    with pytest.raises(SettingsError):
        FrameStream(copy="yes")


def test_stream_copy():
    gb = _flat()
    plain, copying = FrameStream(), FrameStream(copy=True)
    a, b = plain.next(gb), copying.next(gb)
    assert a.gbuffer.motion is gb.motion
    assert b.gbuffer.motion is not gb.motion and torch.equal(b.gbuffer.motion, gb.motion)
    gb.motion.add_(1.0)  # the renderer reuses its tensors
    copying.next(gb)  # fine: the copy is unchanged
    with pytest.raises(StaleInputError):
        plain.next(gb)


# ------------------------------------------------------------------------------- TemporalTechnique
@dataclass(frozen=True)
class CountSettings:
    step: int = 1

    def __post_init__(self):
        if self.step < 1:
            raise SettingsError(f"step: expected >= 1, got {self.step}")


class Count(TemporalTechnique):
    """Counts the frames of its history; records what the protocol hands it."""

    settings_class = CountSettings

    def __init__(self, settings=None, **overrides):
        super().__init__(settings, **overrides)
        self.resets = 0
        self.count = 0
        self.seen = []

    def _reset_history(self):
        self.resets += 1
        self.count = 0

    def _step(self, frame, previous, extra=None):
        self.seen.append((frame.index, None if previous is None else previous.index, extra))
        self.count += self.settings.step
        return self.count


def test_technique_settings():
    assert Count().settings == CountSettings()
    assert Count(step=2).settings.step == 2
    assert Count(CountSettings(3)).settings.step == 3
    with pytest.raises(SettingsError):
        Count(CountSettings(3), step=2)
    with pytest.raises(SettingsError):
        Count(bogus=1)
    with pytest.raises(SettingsError):
        Count(step=0)
    assert "CountSettings(step=2)" in repr(Count(step=2))


def test_technique_history_follows_the_frames():
    t = Count()
    stream = FrameStream()
    f0 = stream.next(_flat())
    assert t.update(f0, "a") == 1 and t.seen[-1] == (0, None, "a")
    f1 = stream.next(_flat())
    assert t.update(f1) == 2 and t.seen[-1] == (1, 0, None) and t.history_frame is f1
    assert t.resets == 0 and t.frames == 2
    stream.next(_flat())  # skipped by the technique
    f3 = stream.next(_flat())
    assert t.update(f3) == 1 and t.seen[-1] == (3, None, None) and t.resets == 1  # started afresh
    assert t.update(stream.next(_flat(), cut=True)) == 1 and t.resets == 2  # a cut
    t.reset()
    assert t.history_frame is None and t.frames == 0 and t.resets == 3
    with pytest.raises(DTypeError):
        t.update(_flat())


def test_technique_detects_a_stale_previous_frame():
    t = Count()
    gb = _flat()
    f0 = Frame(gb)
    t.update(f0)
    f1 = Frame(_flat(), previous=f0)  # a hand-built chain: no stream to check it
    gb.hit.logical_not_()
    with pytest.raises(StaleInputError, match="hit"):
        t.update(f1)


def test_moving_objects_kernel_equals_torch(isa):
    """Frame.moving_objects in one compiled pass decides as the torch comparisons: motion within and
    beyond the tolerance of the camera's own, NaN / inf motion, NaN / inf / negative / zero depth, a batch
    of two, float32 and float64."""
    from tctorch.core.reproject import STATIC_MOTION_TOLERANCE, set_native

    tol = STATIC_MOTION_TOLERANCE
    cam0 = camera_at((0.0, -1.0, 0.0), (0.0, 0.5, 8.0), 37, 13)
    cam1 = camera_at((0.05, -1.0, 0.0), (0.0, 0.5, 8.0), 37, 13)
    g = torch.Generator().manual_seed(5)
    for dtype in (torch.float32, torch.float64):
        depth = (torch.rand(2, 1, 13, 37, generator=g, dtype=dtype) * 9 + 1)
        depth.view(-1)[:5] = torch.tensor([float("nan"), float("inf"), -1.0, 0.0, -float("inf")], dtype=dtype)
        prev = GBuffer(hit=torch.ones(2, 1, 13, 37, dtype=torch.bool), depth=depth)
        f0 = Frame(prev, cam0)
        cam_motion, _ = Frame(GBuffer(hit=prev.hit, depth=depth), cam1, f0).camera_motion()
        step = torch.tensor([0.0, tol / 2, tol, 2 * tol, -2 * tol], dtype=dtype)
        offset = step[torch.randint(0, 5, (2, 2, 13, 37), generator=g)]
        motion = cam_motion + offset
        motion.view(-1)[7:10] = torch.tensor([float("nan"), float("inf"), -float("inf")], dtype=dtype)
        gb = GBuffer(hit=prev.hit, depth=depth, motion=motion)
        got = Frame(gb, cam1, f0).moving_objects()
        old = set_native(False)
        want = Frame(gb, cam1, f0).moving_objects()
        set_native(old)
        assert got.dtype == torch.bool and got.shape == (2, 1, 13, 37)
        assert torch.equal(got, want), dtype
        assert 0 < int(want.sum()) < want.numel()


def test_frame_checks_its_camera_against_the_gbuffer():
    """A camera of another image size or batch would project every technique's pixels wrongly: refused
    when the frame is made, naming the camera."""
    from tctorch import Camera
    from tctorch.core.errors import ShapeError

    gb = GBuffer(hit=torch.ones(2, 1, 6, 8, dtype=torch.bool))
    one = Camera.from_fov(45.0, 8, 6)
    assert Frame(gb, one).camera is one and FrameStream().next(gb, Camera.stack([one, one])).camera is not None
    for bad in (Camera.from_fov(45.0, 10, 10), Camera.stack([one, one, one])):
        with pytest.raises(ShapeError, match="camera"):
            FrameStream().next(gb, bad)
        with pytest.raises(ShapeError, match="camera"):
            Frame(gb, bad)
